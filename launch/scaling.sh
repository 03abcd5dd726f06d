#!/usr/bin/env bash
# Scaling bench: total environment steps/s, learner steps/s and transitions/s
# into replay, per number of actor processes, measured with launch/local.sh.
#
# Usage: launch/scaling.sh [--actors 1,2,4] [--minutes M] [--config FILE] [--out DIR]
#
# For each actor count two runs of M minutes (default 1):
#   acting alone   no learner, and the replay rate limiter opened
#                  (replay.samples_per_insert_tolerance = 1e12), so nothing
#                  throttles the actors: the env-steps scaling of acting
#   with learner   the full system with the config's rate limiter
# Prints a table, then one JSON line:
#   {"bench":"scaling", "acting_alone":[{"actors":N,"env_steps_per_s":..,
#    "transitions_per_s":..}..], "with_learner":[{"actors":N,
#    "env_steps_per_s":..,"learner_steps_per_s":..,"transitions_per_s":..}..],
#    "acting_alone_speedup_2_vs_1": ..}
# Figures come from each run's summary.json (rates over each process's time
# alive). Run directories stay under --out (default runs/scaling-<time>).
set -euo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
target_dir=${CARGO_TARGET_DIR:-$repo/target}
case "$target_dir" in /*) ;; *) target_dir="$repo/$target_dir" ;; esac
bin="$target_dir/release"
actors_list="1,2,4"
minutes=1
config="$repo/configs/cpu.toml"
out=""
while [ $# -gt 0 ]; do
    case "$1" in
    --actors) actors_list=${2:?}; shift 2 ;;
    --minutes) minutes=${2:?}; shift 2 ;;
    --config) config=${2:?}; shift 2 ;;
    --out) out=${2:?}; shift 2 ;;
    -h | --help) sed -n '2,21p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) echo "scaling.sh: unknown argument \`$1\`" >&2; exit 2 ;;
    esac
done
[[ "$actors_list" =~ ^[0-9]+(,[0-9]+)*$ ]] || { echo "scaling.sh: --actors takes a list like 1,2,4" >&2; exit 2; }
out=${out:-runs/scaling-$(date +%Y%m%d-%H%M%S)}
mkdir -p "$out"
out=$(cd "$out" && pwd)

(cd "$repo" && cargo build --release -q -p actor -p learner -p replay-server)
# The demonstrations (recorded once by local.sh if missing) are needed by
# the learner runs; acting-alone runs use a config with the limiter open.
"$bin/learner" config-set --config "$config" --out "$out/acting-alone.toml" \
    replay.samples_per_insert_tolerance=1e12

IFS=, read -r -a counts <<<"$actors_list"
for n in "${counts[@]}"; do
    echo "scaling.sh: $n actor(s), acting alone, $minutes min" >&2
    "$repo/launch/local.sh" --no-build --config "$out/acting-alone.toml" --actors "$n" \
        --no-learner --no-eval --minutes "$minutes" --run-id "scale-alone-$n-$$" \
        --run-dir "$out/alone-$n" >"$out/alone-$n.launcher.log" 2>&1 ||
        { echo "scaling.sh: run failed; see $out/alone-$n.launcher.log" >&2; exit 1; }
    echo "scaling.sh: $n actor(s), with learner, $minutes min" >&2
    "$repo/launch/local.sh" --no-build --config "$config" --actors "$n" --no-eval \
        --minutes "$minutes" --run-id "scale-learn-$n-$$" \
        --run-dir "$out/learner-$n" >"$out/learner-$n.launcher.log" 2>&1 ||
        { echo "scaling.sh: run failed; see $out/learner-$n.launcher.log" >&2; exit 1; }
done

python3 - "$out" "$actors_list" "$minutes" "$config" <<'PY'
import json, sys
out, counts, minutes, config = sys.argv[1], [int(c) for c in sys.argv[2].split(",")], float(sys.argv[3]), sys.argv[4]
def summary(kind, n):
    with open(f"{out}/{kind}-{n}/summary.json") as f:
        return json.load(f)
alone, learn = [], []
print(f"{'actors':>6} | {'acting alone: env steps/s':>26} {'transitions/s':>14} | {'with learner: env steps/s':>26} {'learner steps/s':>16} {'transitions/s':>14}")
for n in counts:
    a, l = summary("alone", n), summary("learner", n)
    alone.append({"actors": n, "env_steps_per_s": a["env_steps_per_s"], "transitions_per_s": a["transitions_per_s"], "reconciled": a["reconciled"]})
    learn.append({"actors": n, "env_steps_per_s": l["env_steps_per_s"], "learner_steps_per_s": l["learner_steps_per_s"], "transitions_per_s": l["transitions_per_s"], "reconciled": l["reconciled"]})
    print(f"{n:>6} | {a['env_steps_per_s']:>26.1f} {a['transitions_per_s']:>14.1f} | {l['env_steps_per_s']:>26.1f} {l['learner_steps_per_s']:>16.2f} {l['transitions_per_s']:>14.1f}")
rate = {r["actors"]: r["env_steps_per_s"] for r in alone}
speedup = rate[2] / rate[1] if 1 in rate and 2 in rate and rate[1] > 0 else None
print(json.dumps({"bench": "scaling", "config": config, "minutes": minutes, "acting_alone": alone, "with_learner": learn, "acting_alone_speedup_2_vs_1": speedup}))
PY
