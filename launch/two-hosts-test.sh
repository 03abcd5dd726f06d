#!/usr/bin/env bash
# Two hosts on one machine (issue 12, item 2), as root: each "host" runs in
# its own mount namespace with a private /dev/shm and /tmp/iceoryx2 (tmpfs),
# so no shared memory is visible across them; they are joined only by the
# two bridges over TCP on 127.0.0.1 (Zenoh's scouting off: no packet leaves
# the machine).
#   host a: launch/local.sh --actors 1 --remote-actors 2 --listen tcp/127.0.0.1:PORT
#           (replay server, learner, actor 0, the evaluator, the learner-host bridge)
#   host b: launch/remote-actors.sh --connect tcp/127.0.0.1:PORT --actors 2
#           (actors 1 and 2, the actor-host bridge), whose bridge is killed
#           (SIGKILL) once mid-run and restarted by the script.
# Checks, from host a's summary.json and replay.stats.json: the replay
# server stored transitions of actors 1 and 2; both applied parameters the
# learner published; the counters reconcile across hosts, what the killed
# bridge lost counted as lost_in_bridge; the stats of host b's restarted
# bridge reached host a.
#
# Usage: launch/two-hosts-test.sh [--config F] [--minutes M] [--out DIR] [--no-build]
#   defaults: configs/smoke.toml, 1.5 minutes of host b inside 2.5 of host a
# Prints the checks and one JSON line; exits 1 when a check fails, 2 when it
# cannot run here (not root, no unshare).
set -uo pipefail
cd "$(dirname "$0")/.."
config=configs/smoke.toml minutes=1.5 out="" build=1
while [ $# -gt 0 ]; do
    case "$1" in
    --config) config=${2:?}; shift 2 ;;
    --minutes) minutes=${2:?}; shift 2 ;;
    --out) out=${2:?}; shift 2 ;;
    --no-build) build=0; shift ;;
    *) echo "two-hosts-test.sh: unknown argument \`$1\`" >&2; exit 2 ;;
    esac
done
[ "$(id -u)" = 0 ] || { echo "two-hosts-test.sh: needs root (mount namespaces)" >&2; exit 2; }
command -v unshare >/dev/null || { echo "two-hosts-test.sh: unshare (util-linux) is missing" >&2; exit 2; }
log() { echo "[two-hosts-test.sh $(date +%H:%M:%S)] $*" >&2; }
if [ "$build" = 1 ]; then
    cargo build --release -q -p actor -p learner -p replay-server -p bridge || exit 1
fi
out=${out:-$(mktemp -d /tmp/vima-two-hosts.XXXXXX)}
mkdir -p "$out"
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
endpoint="tcp/127.0.0.1:$port"
run_id="two-hosts-$$"
a_minutes=$(awk -v m="$minutes" 'BEGIN { print m + 1 }')

# host NAME CMD...: CMD in a new mount namespace with its own /dev/shm and
# /tmp/iceoryx2 (and the network of this machine).
host() {
    local name=$1
    shift
    unshare --mount --propagation private -- bash -c '
        mount -t tmpfs -o mode=1777 "vima-$0-shm" /dev/shm &&
        mkdir -p /tmp/iceoryx2 && mount -t tmpfs -o mode=0755 "vima-$0-iox2" /tmp/iceoryx2 &&
        exec "$@"' "$name" "$@"
}

log "host a: local.sh, 1 actor + 2 remote, listening on $endpoint (run $run_id, $out/a)"
host a launch/local.sh --config "$config" --actors 1 --remote-actors 2 --listen "$endpoint" \
    --run-id "$run_id" --run-dir "$out/a" --minutes "$a_minutes" --no-build --status-every 0 \
    >"$out/a.log" 2>&1 &
a_pid=$!
for _ in $(seq 1 600); do
    grep -q 'bridge (learner host) up' "$out/a/bridge.log" 2>/dev/null && break
    kill -0 "$a_pid" 2>/dev/null || break
    sleep 0.1
done
grep -q 'bridge (learner host) up' "$out/a/bridge.log" 2>/dev/null || {
    log "host a's bridge did not come up"; cat "$out/a.log" "$out/a/bridge.log" >&2 2>/dev/null
    kill -TERM "$a_pid" 2>/dev/null; wait "$a_pid"; exit 1
}

log "host b: remote-actors.sh, 2 actors, for $minutes minutes ($out/b)"
host b launch/remote-actors.sh --connect "$endpoint" --run-id "$run_id" --actors 2 \
    --run-dir "$out/b" --host b --minutes "$minutes" --no-build >"$out/b.log" 2>&1 &
b_pid=$!
# Kill host b's bridge once, a third of the way in (its supervisor restarts it).
sleep "$(awk -v m="$minutes" 'BEGIN { print m * 20 }')"
killed=false
if [ -f "$out/b/bridge.pid" ] && kill -KILL "$(cat "$out/b/bridge.pid")" 2>/dev/null; then
    killed=true
    log "killed host b's bridge (pid $(cat "$out/b/bridge.pid"))"
fi
wait "$b_pid"
b_status=$?
log "host b ended ($b_status); waiting for host a"
wait "$a_pid"
a_status=$?
log "host a ended ($a_status)"

python3 - "$out" "$a_status" "$b_status" "$killed" <<'EOF'
import json, pathlib, sys
out, a_status, b_status, killed = pathlib.Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "true"
fail = []
def load(p):
    try:
        return json.loads(p.read_text())
    except Exception as e:
        fail.append(f"cannot read {p}: {e}")
        return {}
s = load(out / "a" / "summary.json")
replay = load(out / "a" / "replay.stats.json")
per_actor = {str(k): v for k, v in (replay.get("per_actor") or {}).items()}
stored_remote = {k: per_actor.get(k, {}).get("received", 0) for k in ("1", "2")}
applied = s.get("param_version_applied_per_actor", {})
bridges = sorted(p.name for p in (out / "a").glob("bridge*.stats.json"))
dropped = s.get("transitions_dropped", {})
if a_status != 0: fail.append(f"host a exited with {a_status} (see {out}/a.log)")
if b_status != 0: fail.append(f"host b exited with {b_status} (see {out}/b.log)")
for k, n in stored_remote.items():
    if n <= 0: fail.append(f"the replay server received no transition of remote actor {k}")
for k in ("1", "2"):
    if applied.get(k, 0) <= 0: fail.append(f"remote actor {k} applied no parameters ({applied})")
if not s.get("reconciled"): fail.append(f"summary.json does not reconcile: unaccounted {s.get('unaccounted')}, dropped {dropped}, gaps {s.get('replay_sequence_gaps')}")
if killed and not any(b.startswith("bridge-b.r1") for b in bridges): fail.append(f"no stats of host b's restarted bridge reached host a ({bridges})")
result = {
    "ok": not fail, "killed_remote_bridge": killed,
    "remote_received": stored_remote, "param_version_applied_per_actor": applied,
    "transitions_published": s.get("transitions_published"), "transitions_stored": s.get("transitions_stored"),
    "lost_in_bridge": dropped.get("lost_in_bridge"), "replay_sequence_gaps": s.get("replay_sequence_gaps"),
    "reconciled": s.get("reconciled"), "bridge_files": bridges,
}
for f in fail: print("FAIL:", f, file=sys.stderr)
print(json.dumps(result))
sys.exit(1 if fail else 0)
EOF
