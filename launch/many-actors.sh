#!/usr/bin/env bash
# Many actor processes on one host (issue 12, item 4): a short run of N
# actors (default 32) on the smoke config through launch/local.sh, then one
# JSON line: whether every actor published and applied parameters, whether
# the counters reconcile, the aggregate env steps/s, and memory per actor
# process (RSS, and PSS: shared pages divided among the processes that map
# them) sampled half way through.
#
#   launch/many-actors.sh [--actors N] [--minutes M] [--config FILE] [--out DIR] [--no-build]
#
# Exits 1 when an actor did not publish or apply parameters, or the
# counters do not reconcile.
set -uo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
actors=32
minutes=3
config="$repo/configs/smoke.toml"
out=""
build=(--no-build)
while [ $# -gt 0 ]; do
    case "$1" in
    --actors) actors=${2:?--actors needs a number}; shift 2 ;;
    --minutes) minutes=${2:?--minutes needs a number}; shift 2 ;;
    --config) config=${2:?--config needs a file}; shift 2 ;;
    --out) out=${2:?--out needs a directory}; shift 2 ;;
    --no-build) shift ;;
    --build) build=(); shift ;;
    *) echo "usage: launch/many-actors.sh [--actors N] [--minutes M] [--config FILE] [--out DIR] [--build]" >&2; exit 2 ;;
    esac
done
[[ "$actors" =~ ^[1-9][0-9]*$ ]] || { echo "many-actors.sh: --actors must be a positive whole number, got \`$actors\`" >&2; exit 2; }
[[ "$minutes" =~ ^[0-9]*\.?[0-9]+$ ]] || { echo "many-actors.sh: --minutes must be a number, got \`$minutes\`" >&2; exit 2; }
run_id="many-$$"
out=${out:-$(mktemp -d /tmp/vima-many.XXXXXX)}
mkdir -p "$out" || exit 1

bash "$repo/launch/local.sh" --config "$config" --actors "$actors" --run-dir "$out" --run-id "$run_id" \
    --minutes "$minutes" --status-every 0 "${build[@]}" >"$out/many-actors.log" 2>&1 &
local_pid=$!
trap 'kill -INT "$local_pid" 2>/dev/null; wait "$local_pid"' INT TERM

# Memory half way through: the processes of this run id only.
sleep "$(python3 -c "print(max(5.0, float('$minutes') * 30.0))")"
mem=$(for p in $(pgrep -f -- "--run-id $run_id"); do
    args=$(tr '\0' ' ' <"/proc/$p/cmdline" 2>/dev/null) || continue
    case "$args" in
    *"actor run"*) kind=actor ;;
    *"learner train"*) kind=learner ;;
    *replay-server*) kind=replay ;;
    *) continue ;;
    esac
    awk -v k="$kind" '/^Rss:/ {r=$2} /^Pss:/ {p=$2} END {if (r) print k, r, p}' "/proc/$p/smaps_rollup" 2>/dev/null
done)
wait "$local_pid"
status=$?
trap - INT TERM

python3 - "$out/summary.json" "$actors" "$status" "$out" <<EOF
import json, sys
summary_path, actors, status, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
mem = [line.split() for line in """$mem""".splitlines() if line.strip()]
try:
    s = json.load(open(summary_path))
except (OSError, ValueError) as e:
    print(json.dumps({"error": f"no summary: {e}", "local_sh_status": status, "out": out}))
    sys.exit(1)
ids = [str(k) for k in range(actors)]
applied = s.get("param_version_applied_per_actor", {})
per = s.get("replay", {}).get("per_actor", {})
publishing = sum(1 for k in ids if per.get(k, {}).get("received", 0) > 0)
applying = sum(1 for k in ids if applied.get(k, 0) > 0)
actor_mem = [(int(r), int(p)) for kind, r, p in mem if kind == "actor"]
def mib(kb): return round(kb / 1024.0, 1)
other = {kind: mib(int(r)) for kind, r, _ in mem if kind != "actor"}
figures = {
    "actors": actors,
    "actors_publishing": publishing,
    "actors_applying_params": applying,
    "oldest_param_version_applied": min((applied.get(k, 0) for k in ids), default=0),
    "learner_steps": s.get("learner_steps"),
    "reconciled": s.get("reconciled"),
    "actor_restarts": s.get("actor_restarts"),
    "spontaneous_exits": s.get("spontaneous_exits"),
    "duration_s": s.get("duration_s"),
    "env_steps_per_s": round(s.get("actor_steps", 0) / max(s.get("duration_s") or 1.0, 1e-9), 1),
    "actor_processes_sampled": len(actor_mem),
    "actor_rss_mib_mean": mib(sum(r for r, _ in actor_mem) / len(actor_mem)) if actor_mem else None,
    "actor_pss_mib_mean": mib(sum(p for _, p in actor_mem) / len(actor_mem)) if actor_mem else None,
    "actor_pss_mib_total": mib(sum(p for _, p in actor_mem)) if actor_mem else None,
    "learner_rss_mib": other.get("learner"),
    "replay_rss_mib": other.get("replay"),
    "local_sh_status": status,
    "out": out,
}
print(json.dumps(figures))
ok = status == 0 and publishing == actors and applying == actors and s.get("reconciled") is True
sys.exit(0 if ok else 1)
EOF
