#!/usr/bin/env bash
# A soak run (issue 10, item 5): launch/local.sh on a config for M minutes
# with N actors, every process's resident memory sampled every 10 seconds
# into OUT/soak.json, then two checks:
#   - no process grows by more than 5% after the warm-up (default 5 minutes;
#     the replay capacity is set so that the table fills before it ends:
#     --capacity, default 20,000 transitions): its largest RSS after the
#     warm-up against its RSS at the warm-up's end;
#   - after teardown no file of the run is left in /dev/shm or in
#     iceoryx2's directories (/tmp/iceoryx2): the sets of files there before
#     and after the run are the same.
#
# Usage: launch/soak.sh [--minutes M] [--actors N] [--config F] [--out DIR]
#                       [--warmup-minutes W] [--capacity C] [--every S] [--no-build]
#   defaults: 30 minutes, 4 actors, configs/cpu.toml, runs/soak-<pid>, 5, 20000, 10
# Prints the checks and soak.json's path; exits 1 when a check fails. Run it
# on a machine with nothing else running: other runs' shared memory would
# count as this run's leftovers.
set -uo pipefail
cd "$(dirname "$0")/.."
minutes=30 actors=4 config=configs/cpu.toml out="" warmup=5 capacity=20000 every=10 build=""
while [ $# -gt 0 ]; do
    case "$1" in
    --minutes) minutes=${2:?}; shift 2 ;;
    --actors) actors=${2:?}; shift 2 ;;
    --config) config=${2:?}; shift 2 ;;
    --out) out=${2:?}; shift 2 ;;
    --warmup-minutes) warmup=${2:?}; shift 2 ;;
    --capacity) capacity=${2:?}; shift 2 ;;
    --every) every=${2:?}; shift 2 ;;
    --no-build) build=--no-build; shift ;;
    *) echo "usage: launch/soak.sh [--minutes M] [--actors N] [--config F] [--out DIR] [--warmup-minutes W] [--capacity C] [--every S] [--no-build]" >&2; exit 2 ;;
    esac
done
num='^[0-9]*\.?[0-9]+$'
for v in "$minutes" "$warmup"; do [[ "$v" =~ $num ]] || { echo "soak.sh: not a number of minutes: $v" >&2; exit 2; }; done
for v in "$actors" "$capacity" "$every"; do [[ "$v" =~ ^[1-9][0-9]*$ ]] || { echo "soak.sh: not a positive whole number: $v" >&2; exit 2; }; done
python3 -c "import sys; sys.exit(0 if float(sys.argv[1]) < float(sys.argv[2]) else 1)" "$warmup" "$minutes" ||
    { echo "soak.sh: --warmup-minutes ($warmup) must be less than --minutes ($minutes)" >&2; exit 2; }
[ -f "$config" ] || { echo "soak.sh: config file $config not found" >&2; exit 2; }
out=${out:-runs/soak-$$}
# A run directory left by an earlier soak would resume from its checkpoint
# and replay snapshot (local.sh does that): a soak starts from nothing.
if [ -e "$out/run" ]; then
    echo "soak.sh: $out already holds a run ($out/run): choose another --out or remove it" >&2
    exit 2
fi
mkdir -p "$out" || exit 2
out=$(cd "$out" && pwd)
if [ -z "$build" ]; then
    cargo build --release -q -p actor -p learner -p replay-server || { echo "soak.sh: build failed" >&2; exit 2; }
fi
target/release/learner config-set --config "$config" --out "$out/config.toml" "replay.capacity=$capacity" >/dev/null || exit 2

list_files() { { ls -1 /dev/shm 2>/dev/null | grep '^iox2_'; find /tmp/iceoryx2 -mindepth 1 2>/dev/null; } | sort; }
list_files >"$out/files.before"

LOCAL_STATUS_S=0 launch/local.sh --config "$out/config.toml" --actors "$actors" --minutes "$minutes" \
    --run-dir "$out/run" --run-id "soak-$$" --no-build >"$out/local.log" 2>&1 &
run_pid=$!
trap 'kill -TERM "$run_pid" 2>/dev/null; wait "$run_pid" 2>/dev/null' INT TERM

# role of a process of the run, from its command line
role_of() {
    case "$1" in
    *replay-server*) echo replay-server ;;
    *"learner train"*) echo learner ;;
    *"actor run"*--eval*) echo eval ;;
    *"actor run"*) echo "actor-$(sed -n 's/.*--actor-id \([0-9]*\).*/\1/p' <<<"$1")" ;;
    esac
}
start=$(date +%s)
: >"$out/samples.jsonl"
while kill -0 "$run_pid" 2>/dev/null; do
    t=$(( $(date +%s) - start ))
    for pid in $(pgrep -P "$run_pid"); do
        # (a short-lived child may be gone by now)
        args=$({ tr '\0' ' ' <"/proc/$pid/cmdline"; } 2>/dev/null) || continue
        role=$(role_of "$args")
        [ -n "$role" ] || continue
        rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null)
        [ -n "$rss" ] && printf '{"t_s":%d,"process":"%s","pid":%d,"rss_kb":%d}\n' "$t" "$role" "$pid" "$rss" >>"$out/samples.jsonl"
    done
    sleep "$every"
done
wait "$run_pid"
run_status=$?
sleep 1
list_files >"$out/files.after"

python3 - "$out" "$warmup" "$minutes" "$actors" "$capacity" "$run_status" <<'EOF'
import json, sys
from pathlib import Path
out, warmup, minutes, actors, capacity, run_status = Path(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6])
samples = [json.loads(l) for l in (out / "samples.jsonl").read_text().splitlines() if l.strip()]
procs = {}
for s in samples:
    procs.setdefault(s["process"], []).append(s)
w = warmup * 60
report, failures = [], []
for name in sorted(procs):
    ss = procs[name]
    before = [s for s in ss if s["t_s"] <= w]
    after = [s for s in ss if s["t_s"] > w]
    row = {"process": name, "samples": len(ss), "pids": sorted({s["pid"] for s in ss}),
           "rss_kb_first": ss[0]["rss_kb"], "rss_kb_max": max(s["rss_kb"] for s in ss)}
    if before and after:
        base = before[-1]["rss_kb"]
        peak = max(s["rss_kb"] for s in after)
        row.update(rss_kb_at_warmup_end=base, rss_kb_max_after_warmup=peak, growth_after_warmup=round(peak / base - 1, 4))
        if len(row["pids"]) == 1 and peak > 1.05 * base:
            failures.append(f"{name} grew {100 * (peak / base - 1):.1f}% after the warm-up ({base} -> {peak} kB)")
    report.append(row)
before = set((out / "files.before").read_text().splitlines())
after = set((out / "files.after").read_text().splitlines())
left = sorted(after - before)
if left:
    failures.append(f"{len(left)} files left in /dev/shm or /tmp/iceoryx2 after teardown, e.g. {left[:3]}")
if run_status != 0:
    failures.append(f"local.sh exited with status {run_status} (see {out / 'local.log'})")
summary = {}
try:
    summary = json.loads((out / "run" / "summary.json").read_text())
except (OSError, ValueError) as e:
    failures.append(f"no summary.json: {e}")
stored = summary.get("replay", {}).get("items_in_table")
result = {
    "minutes": minutes, "warmup_minutes": warmup, "actors": actors, "replay_capacity": capacity,
    "replay_items_at_end": stored, "reconciled": summary.get("reconciled"),
    "spontaneous_exits": summary.get("spontaneous_exits"), "processes": report,
    "files_left": left, "failures": failures,
}
(out / "soak.json").write_text(json.dumps(result, indent=1) + "\n")
for row in report:
    g = row.get("growth_after_warmup")
    print(f"soak.sh: {row['process']:14s} RSS {row['rss_kb_first'] / 1024:7.1f} -> max {row['rss_kb_max'] / 1024:7.1f} MiB"
          + (f", after warm-up {100 * g:+.1f}%" if g is not None else ""))
print(f"soak.sh: replay items at the end {stored} (capacity {capacity}); files left {len(left)}; {out / 'soak.json'}")
for f in failures:
    print(f"soak.sh: FAILED: {f}", file=sys.stderr)
sys.exit(1 if failures else 0)
EOF
