#!/bin/sh
# Sensor host: the MTi on this machine's serial port, published to the router.
#
#   deploy/multi-host/sensor-host.sh ROUTER_ADDRESS [DEVICE [NAME]]
#
# ROUTER_ADDRESS: host, host:port or a full endpoint (tls/host:7447 with ZENOH_CONFIG set to a
# copy of client-tls.json5). DEVICE: serial:///dev/ttyUSB0 (default), a port path, a pyserial URL,
# `emulate` (an emulated MTi, to try the set-up without hardware) or replay:FILE.
# NAME: the device name in the keys (default: the MTi's DeviceID).
set -eu
. "$(dirname "$0")/common.sh"
connect_to_router "ROUTER_ADDRESS [DEVICE [NAME]]" "$@"

device=${2:-serial:///dev/ttyUSB0}
if [ $# -ge 3 ]; then
    exec $MAGSTEP acquire --config "$config" --connect "$endpoint" --device "$device" --name "$3"
fi
exec $MAGSTEP acquire --config "$config" --connect "$endpoint" --device "$device"
