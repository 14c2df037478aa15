#!/bin/sh
# Processing host: calibration, navigation and the recorder, connected to the router.
#
#   deploy/multi-host/processing-host.sh ROUTER_ADDRESS [DATA_DIR]
#
# DATA_DIR (default ./magstep-data) receives calibration.sqlite, mcap/ and one log per service
# in logs/. Stops all three on SIGINT or SIGTERM. ROUTER_ADDRESS as for sensor-host.sh.
# SERVICES: which to run (default "calibration navigation recorder").
set -eu
. "$(dirname "$0")/common.sh"
connect_to_router "ROUTER_ADDRESS [DATA_DIR]" "$@"

data=${2:-./magstep-data}
mkdir -p "$data/logs" "$data/mcap"

pids=""
stop() {
    trap - INT TERM
    [ -n "$pids" ] && kill -TERM $pids 2>/dev/null
    wait
    exit 0
}
trap stop INT TERM

for service in ${SERVICES:-calibration navigation recorder}; do
    case $service in
        calibration) set -- calib serve --store "$data/calibration.sqlite" ;;
        navigation) set -- navigate serve --mag ;;
        recorder) set -- record --out "$data/mcap" ;;
        *) echo "$0: unknown service $service" >&2; stop ;;
    esac
    $MAGSTEP "$@" --config "$config" --connect "$endpoint" >"$data/logs/$service.log" 2>&1 &
    pids="$pids $!"
    echo "started $service pid=$! log=$data/logs/$service.log"
done
wait
