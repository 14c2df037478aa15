# Shared by router.sh, sensor-host.sh and processing-host.sh (sourced, not run).
#
# MAGSTEP       the magstep command (default: `magstep` on PATH, else this checkout's .venv)
# ZENOH_CONFIG  the zenoh config for the services (default deploy/zenoh/client.json5); the router
#               address given on the command line replaces its connect endpoints
# WAIT_S        seconds to wait for the router before giving up (default 60)

deploy_dir=$(cd "$(dirname "$0")/.." && pwd)
project_dir=$(dirname "$deploy_dir")

# find_magstep: MAGSTEP as given, else `magstep` on PATH, else this checkout's .venv; exit 1 if none.
find_magstep() {
    [ -n "${MAGSTEP:-}" ] && return
    if command -v magstep >/dev/null 2>&1; then
        MAGSTEP=magstep
    elif [ -x "$project_dir/.venv/bin/magstep" ]; then
        MAGSTEP=$project_dir/.venv/bin/magstep
    else
        echo "$0: no magstep command (install magstep or set MAGSTEP)" >&2
        exit 1
    fi
}

# router_endpoint ADDRESS: "host", "host:port" or a full endpoint "tls/host:port".
router_endpoint() {
    case $1 in
        */*) echo "$1" ;;
        \[*\]:*|*.*:*|*[!:]:[0-9]*) echo "tcp/$1" ;;
        *) echo "tcp/$1:7447" ;;
    esac
}

# wait_for_router ENDPOINT CONFIG: a client-mode service exits when no router answers, so wait.
wait_for_router() {
    deadline=$(( $(date +%s) + ${WAIT_S:-60} ))
    until $MAGSTEP status --config "$2" --connect "$1" >/dev/null 2>&1; do
        if [ "$(date +%s)" -ge "$deadline" ]; then
            echo "$0: no router at $1 after ${WAIT_S:-60} s" >&2
            exit 1
        fi
        sleep 1
    done
}

# connect_to_router USAGE ARG...: exit 2 printing USAGE unless ARG... starts with a router address;
# else set endpoint from it and config (ZENOH_CONFIG, default deploy/zenoh/client.json5), and wait
# for the router.
connect_to_router() {
    usage=$1
    shift
    if [ $# -lt 1 ]; then
        echo "usage: $0 $usage" >&2
        exit 2
    fi
    find_magstep
    endpoint=$(router_endpoint "$1")
    config=${ZENOH_CONFIG:-$deploy_dir/zenoh/client.json5}
    wait_for_router "$endpoint" "$config"
}
