#!/usr/bin/env bash
# Runs actors on this host for a run whose learner is on another host, and
# supervises them: a bridge (`bridge actor-host`) that connects to the
# learner host's bridge (`launch/local.sh --listen EP` there) and N actor
# processes, each with its own log file in the run directory.
#
# Usage:
#   launch/remote-actors.sh --connect tcp/HOST:PORT --run-id ID [--actors N]
#                           [--first-id K] [--run-dir DIR] [--host NAME]
#                           [--minutes M] [--no-build]
#
#   --connect EP     the learner host's bridge (the endpoint it listens on)
#   --run-id ID      the run's id (launch/local.sh --run-id on the learner host)
#   --actors N       actors to run here (default 1)
#   --first-id K     the first actor id (default: the learner host's number of
#                    local actors, which it tells in its answer); the ids
#                    K .. K+N-1 must lie below the run's run.actors
#                    (local.sh --remote-actors sizes it) and be used by no
#                    other host
#   --run-dir DIR    logs and stats here (default runs/<run-id>-<host>)
#   --host NAME      this host's name in the learner host's logs and files
#                    (default: hostname)
#   --minutes M      stop after M minutes (default: until Ctrl-C)
#   --no-build       use target/release/* as they are
#
# The config comes from the learner host (its bridge hands over the file its
# processes read), so the two sides cannot disagree on it; a peer of another
# protocol version or run id is refused, naming both. Stop this host before
# the learner host: what its actors send after the learner host's bridge
# stopped is lost (and counted).
#
# Exit status: 0 for a run that ended as asked, 1 when the learner host
# refused or could not be reached, 2 for bad arguments.
set -uo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
target_dir=${CARGO_TARGET_DIR:-$repo/target}
case "$target_dir" in /*) ;; *) target_dir="$repo/$target_dir" ;; esac
bin="$target_dir/release"

connect=""
run_id=""
actors=1
first_id=""
run_dir=""
host=$(hostname 2>/dev/null || echo actor-host)
minutes=""
build=1
grace_s=${LOCAL_GRACE_S:-15}
max_restarts=${LOCAL_MAX_RESTARTS:-20}

die_usage() {
    echo "remote-actors.sh: $1" >&2
    echo "usage: launch/remote-actors.sh --connect tcp/HOST:PORT --run-id ID [--actors N] [--first-id K] [--run-dir DIR] [--host NAME] [--minutes M] [--no-build]" >&2
    exit 2
}

while [ $# -gt 0 ]; do
    case "$1" in
    --connect) connect=${2:?--connect needs an endpoint}; shift 2 ;;
    --run-id) run_id=${2:?--run-id needs an id}; shift 2 ;;
    --actors) actors=${2:?--actors needs a number}; shift 2 ;;
    --first-id) first_id=${2:?--first-id needs a number}; shift 2 ;;
    --run-dir) run_dir=${2:?--run-dir needs a directory}; shift 2 ;;
    --host) host=${2:?--host needs a name}; shift 2 ;;
    --minutes) minutes=${2:?--minutes needs a number}; shift 2 ;;
    --no-build) build=0; shift ;;
    -h | --help) awk 'NR > 1 && /^set -uo/ { exit } NR > 1 { print }' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) die_usage "unknown argument \`$1\`" ;;
    esac
done
[ -n "$connect" ] || die_usage "--connect tcp/HOST:PORT is required"
[[ "$connect" =~ ^tcp/.+:[0-9]+$ ]] || die_usage "--connect must be a Zenoh endpoint tcp/HOST:PORT, got \`$connect\`"
[ -n "$run_id" ] || die_usage "--run-id is required (the learner host's run id)"
[[ "$actors" =~ ^[1-9][0-9]*$ ]] || die_usage "--actors must be a positive whole number, got \`$actors\`"
[ -n "$first_id" ] && ! [[ "$first_id" =~ ^[0-9]+$ ]] && die_usage "--first-id must be a whole number, got \`$first_id\`"
[ -n "$minutes" ] && ! [[ "$minutes" =~ ^[0-9]*\.?[0-9]+$ ]] && die_usage "--minutes must be a number, got \`$minutes\`"

log() { echo "[remote-actors.sh $(date +%H:%M:%S)] $*" >&2; }

if [ "$build" = 1 ]; then
    log "building (cargo build --release -p actor -p bridge)"
    (cd "$repo" && cargo build --release -q -p actor -p bridge) || { echo "remote-actors.sh: build failed" >&2; exit 1; }
fi
for b in actor bridge; do
    [ -x "$bin/$b" ] || { echo "remote-actors.sh: $bin/$b is missing (run without --no-build, or cargo build --release)" >&2; exit 1; }
done

run_dir=${run_dir:-runs/$run_id-$host}
mkdir -p "$run_dir" || exit 1
run_dir=$(cd "$run_dir" && pwd)
# A sitting's stats are its own (as local.sh does).
shopt -s nullglob
previous=("$run_dir"/*.stats.json)
shopt -u nullglob
if [ "${#previous[@]}" -gt 0 ]; then
    sitting_dir="$run_dir/sittings/$(date -u +%Y%m%dT%H%M%S.%NZ)"
    mkdir -p "$sitting_dir" && mv "${previous[@]}" "$sitting_dir"/
fi

# The learner host's answer: the run's config, the first free actor id.
log "asking the learner host at $connect for run $run_id"
if ! answer=$("$bin/bridge" hello --connect "$connect" --run-id "$run_id" --host "$host" \
    --write-config "$run_dir/config.toml" 2>"$run_dir/hello.log"); then
    cat "$run_dir/hello.log" >&2
    exit 1
fi
config="$run_dir/config.toml"
read -r local_actors run_actors < <(python3 -c 'import json,sys; a=json.loads(sys.argv[1]); print(a["local_actors"], a["run_actors"])' "$answer")
first_id=${first_id:-$local_actors}
if [ $((first_id + actors)) -gt "$run_actors" ]; then
    echo "remote-actors.sh: actor ids $first_id .. $((first_id + actors - 1)) do not fit the run's run.actors = $run_actors (start the learner host with --remote-actors, or pick --first-id)" >&2
    exit 2
fi
log "run $run_id: actors $first_id .. $((first_id + actors - 1)) of $run_actors; config $config"

declare -A pid_of=()
declare -A restarts=()
stopping=0

start() {
    local name=$1
    shift
    "$@" >>"$run_dir/$name.log" 2>&1 &
    pid_of[$name]=$!
    log "started $name (pid ${pid_of[$name]})"
}
start_bridge() {
    local r=${restarts[bridge]:-0}
    start bridge "$bin/bridge" actor-host --connect "$connect" --run-id "$run_id" --run-dir "$run_dir" \
        --host "$host" --stats "$run_dir/bridge-actor-host.r$r.stats.json"
    echo "${pid_of[bridge]}" >"$run_dir/bridge.pid"
}
start_actor() {
    local k=$1 r=${restarts[actor-$1]:-0}
    start "actor-$k" "$bin/actor" run --config "$config" --run-id "$run_id" --actor-id "$k" \
        --stats "$run_dir/actor-$k.r$r.stats.json" --episode-log "$run_dir/actor-$k.episodes.jsonl"
}
alive() { [ -n "${pid_of[$1]:-}" ] && kill -0 "${pid_of[$1]}" 2>/dev/null; }
stop_group() {
    local name deadline
    for name in "$@"; do alive "$name" && kill -TERM "${pid_of[$name]}" 2>/dev/null; done
    deadline=$(($(date +%s) + grace_s))
    for name in "$@"; do
        while alive "$name" && [ "$(date +%s)" -lt "$deadline" ]; do sleep 0.1; done
        alive "$name" && { log "$name did not stop within ${grace_s}s; SIGKILL"; kill -KILL "${pid_of[$name]}" 2>/dev/null; }
        [ -n "${pid_of[$name]:-}" ] && wait "${pid_of[$name]}" 2>/dev/null
        unset "pid_of[$name]"
    done
}
shutdown() {
    [ "$stopping" = 1 ] && return
    stopping=1
    trap '' INT TERM
    local names=() name
    for name in "${!pid_of[@]}"; do case "$name" in actor-*) names+=("$name") ;; esac; done
    log "stopping: actors"
    stop_group "${names[@]}"
    # The bridge forwards the actors' final stats before it exits.
    log "stopping: bridge"
    stop_group bridge
    log "stopped; actors restarted ${restarts_total:-0} times; logs in $run_dir"
}
trap 'log interrupted; shutdown; exit 130' INT TERM
trap shutdown EXIT

start_bridge
for ((k = first_id; k < first_id + actors; k++)); do start_actor "$k"; done

deadline=""
[ -n "$minutes" ] && deadline=$(awk -v now="$(date +%s%N)" -v m="$minutes" 'BEGIN { printf "%.0f", now + m * 60e9 }')
restarts_total=0
while :; do
    sleep 0.2
    if ! alive bridge; then
        wait "${pid_of[bridge]}" 2>/dev/null
        rc=$?
        restarts[bridge]=$((${restarts[bridge]:-0} + 1))
        log "bridge exited with status $rc; restarting it (restart ${restarts[bridge]}; see $run_dir/bridge.log)"
        start_bridge
    fi
    for ((k = first_id; k < first_id + actors; k++)); do
        name="actor-$k"
        if ! alive "$name"; then
            wait "${pid_of[$name]}" 2>/dev/null
            rc=$?
            restarts[$name]=$((${restarts[$name]:-0} + 1))
            restarts_total=$((restarts_total + 1))
            if [ "${restarts[$name]}" -gt "$max_restarts" ]; then
                echo "remote-actors.sh: $name died $max_restarts times (last status $rc); see $run_dir/$name.log" >&2
                exit 1
            fi
            log "$name exited with status $rc; restarting it (restart ${restarts[$name]})"
            start_actor "$k"
        fi
    done
    if [ -n "$deadline" ] && [ "$(date +%s%N)" -ge "$deadline" ]; then
        log "time limit of $minutes minutes reached"
        break
    fi
done
shutdown
trap - EXIT
exit 0
