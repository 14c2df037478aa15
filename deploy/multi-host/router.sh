#!/bin/sh
# Router host: the zenoh router that the sensor and processing hosts connect to.
#
#   deploy/multi-host/router.sh [LISTEN_ENDPOINT]
#
# LISTEN_ENDPOINT default tcp/0.0.0.0:7447 (every interface; open TCP 7447 in the firewall).
# ROUTER_CONFIG selects another router config, e.g. deploy/zenoh/router-acl.json5; its listen
# endpoints are replaced by LISTEN_ENDPOINT when one is given.
set -eu
. "$(dirname "$0")/common.sh"
find_magstep

config=${ROUTER_CONFIG:-$deploy_dir/zenoh/router.json5}
if [ $# -ge 1 ]; then
    exec $MAGSTEP router --config "$config" --listen "$1"
fi
exec $MAGSTEP router --config "$config"
