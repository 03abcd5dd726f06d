#!/usr/bin/env bash
# "Show that it learns" (issue 3): part 2, Jaco block stacking from pixels,
# sparse + imitation (Eq. 5) against sparse task reward only, the same wall
# time each, one after the other; or with --walker, part 1, D4PG on the
# planar walker's proprioceptive state (configs/walker.toml, the walker's
# expert demonstrator). Then PNG learning curves and a JSON of the final
# figures. A benchmark, not a CI test.
#
# Usage:
#   launch/learning-curves.sh [--minutes M] [--actors N] [--out DIR]
#                             [--config FILE] [--variants LIST] [--no-build]
#   launch/learning-curves.sh --walker [--minutes M] [--out DIR] [--config FILE]
#
#   --walker         one run of configs/walker.toml (state, dense reward; the
#                    default --config then), its own rate limiter, actors not
#                    reniced (defaults: --variants dense --limiter-tolerance
#                    config --actor-nice 0 --eval-nice 0, each can still be
#                    given). Writes DIR/walker.png (evaluation return and
#                    mean torso velocity against wall-clock minutes and
#                    learner steps, critic loss) and DIR/walker.json (learner
#                    and actor steps, best and final evaluation return, mean
#                    velocity of the last evaluations, minutes to reach
#                    env.target_speed or null).
#
#   --minutes M      wall time of each variant (default 12; may be fractional)
#   --actors N       training actors per run (default: run.actors of the config)
#   --out DIR        where the runs, the PNGs and curves.json go (default runs/curves)
#   --config FILE    base config (default configs/cpu.toml); each variant is
#                    this file with only `imitation.reward` changed
#   --variants LIST  comma-separated rewards (default sparse-imitation,sparse)
#   --limiter-tolerance T
#                    replay.samples_per_insert_tolerance of both variants
#                    (default 1e9: the rate limiter never blocks; `config`
#                    keeps the base config's value). See "Why" below.
#   --actor-nice N   niceness of the training actors (default 19)
#   --eval-nice N    niceness of the evaluation actor (default 10); the
#                    learner and the replay server keep the caller's (0)
#   --no-build       use target/release/* as they are
#
# Why the rate limiter is opened by default: the replay server stops reading
# every actor's queue while the samples-per-insert limiter blocks inserts,
# the evaluation actor's included, although its transitions are only
# counted and dropped. With configs/cpu.toml (8 samples per insert, batch
# 64) and a learner at about 1 update/s on 2 cores, the evaluation actor then
# manages about 0.5 steps/s (each blocked send times out after 5 s), so a
# 500-step evaluation episode takes over 15 minutes and a run of a few
# minutes writes no eval.jsonl line at all. With the limiter open the actors
# act at full speed and the learner samples what is there (both variants
# alike). The actors are then reniced (training actors 19, the evaluation
# actor 10) so that the learner keeps the CPU on 2 cores: unthrottled, the
# actors step ~300 frames/s each and the learner gets fewer updates. Both
# variants get the same treatment; summary.json's actor_steps and
# learner_steps give the resulting samples-per-insert ratio.
#
# Each variant runs through launch/local.sh with its own run directory
# (DIR/<reward>/) and run id (curves-<reward>-<pid>). The binaries are
# copied once into DIR/.frozen/ first, so both variants run the same build
# even while others rebuild target/release/. Beside local.sh's own output a
# sampler records the wall time at which each evaluation episode was
# written (DIR/<reward>/eval_times.tsv: seconds since the run started, lines
# of eval.jsonl), because eval.jsonl holds each episode's own duration only.
#
# Output: DIR/curves_eval.png (dense stage reached per evaluation episode
# against wall time and against learner steps, success rate),
# DIR/curves_learner.png (critic loss, D accuracy, mean imitation reward),
# DIR/curves.json (final figures per variant), and that JSON as the last
# stdout line. Needs python3 with matplotlib (installed with pip if missing).
set -uo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
minutes=12
actors=""
out=""
config=""
variants=""
tolerance=""
actor_nice=""
eval_nice=""
build=1
walker=0

die_usage() {
    echo "learning-curves.sh: $*" >&2
    echo "usage: launch/learning-curves.sh [--minutes M] [--actors N] [--out DIR] [--config FILE] [--variants LIST] [--no-build]" >&2
    exit 2
}

while [ $# -gt 0 ]; do
    case "$1" in
    --minutes) minutes=${2:?--minutes needs a number}; shift 2 ;;
    --actors) actors=${2:?--actors needs a number}; shift 2 ;;
    --out) out=${2:?--out needs a directory}; shift 2 ;;
    --config) config=${2:?--config needs a file}; shift 2 ;;
    --variants) variants=${2:?--variants needs a list}; shift 2 ;;
    --limiter-tolerance) tolerance=${2:?--limiter-tolerance needs a number or \`config\`}; shift 2 ;;
    --actor-nice) actor_nice=${2:?--actor-nice needs a number}; shift 2 ;;
    --eval-nice) eval_nice=${2:?--eval-nice needs a number}; shift 2 ;;
    --no-build) build=0; shift ;;
    --walker) walker=1; shift ;;
    -h | --help) sed -n '2,67p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) die_usage "unknown argument \`$1\`" ;;
    esac
done
if [ "$walker" = 1 ]; then
    out=${out:-runs/curves-walker}
    config=${config:-configs/walker.toml}
    variants=${variants:-dense}
    tolerance=${tolerance:-config}
    actor_nice=${actor_nice:-0}
    eval_nice=${eval_nice:-0}
else
    out=${out:-runs/curves}
    config=${config:-configs/cpu.toml}
    variants=${variants:-sparse-imitation,sparse}
    tolerance=${tolerance:-1e9}
    actor_nice=${actor_nice:-19}
    eval_nice=${eval_nice:-10}
fi
[[ "$minutes" =~ ^[0-9]*\.?[0-9]+$ ]] || die_usage "--minutes must be a number, got \`$minutes\`"
[ "$tolerance" = config ] || [[ "$tolerance" =~ ^[0-9]*\.?[0-9]+([eE][0-9]+)?$ ]] || die_usage "--limiter-tolerance must be a number or \`config\`, got \`$tolerance\`"
[[ "$actor_nice" =~ ^[0-9]+$ ]] && [[ "$eval_nice" =~ ^[0-9]+$ ]] || die_usage "--actor-nice and --eval-nice must be whole numbers 0..19"
[ -n "$actors" ] && ! [[ "$actors" =~ ^[0-9]+$ ]] && die_usage "--actors must be a whole number, got \`$actors\`"

# Config paths inside the TOML (run.demos) are relative to the repository root.
cd "$repo" || exit 1
[ -f "$config" ] || { echo "learning-curves.sh: config file $config not found" >&2; exit 1; }
grep -qE '^[[:space:]]*reward[[:space:]]*=' "$config" || {
    echo "learning-curves.sh: $config has no \`reward = ...\` line under [imitation] to vary" >&2
    exit 1
}

log() { echo "[learning-curves.sh $(date +%H:%M:%S)] $*" >&2; }

mkdir -p "$out" || exit 1
out=$(cd "$out" && pwd)

# ------------------------------------------------------------------ python
if ! python3 -c 'import matplotlib' 2>/dev/null; then
    log "installing matplotlib (pip install matplotlib)"
    python3 -m pip install -q matplotlib >&2 || {
        echo "learning-curves.sh: could not install matplotlib" >&2
        exit 1
    }
fi

# ------------------------------------------------------------------ build
if [ "$build" = 1 ]; then
    log "building (cargo build --release -p actor -p learner -p replay-server)"
    cargo build --release -q -p actor -p learner -p replay-server || {
        echo "learning-curves.sh: build failed" >&2
        exit 1
    }
fi
frozen="$out/.frozen"
rm -rf "$frozen"
mkdir -p "$frozen/launch" "$frozen/target/release" || exit 1
cp "$repo/launch/local.sh" "$frozen/launch/local.sh" || exit 1
for b in actor learner replay-server; do
    cp "$repo/target/release/$b" "$frozen/target/release/$b" || {
        echo "learning-curves.sh: target/release/$b is missing (run without --no-build)" >&2
        exit 1
    }
done
commit=$(git -C "$repo" rev-parse --short HEAD 2>/dev/null || echo unknown)
dirty=$(git -C "$repo" status --porcelain --untracked-files=no 2>/dev/null | wc -l)
log "binaries of commit $commit ($dirty modified tracked files in the tree) frozen into $frozen"

# ------------------------------------------------------------------ runs
current_pid=""
on_signal() {
    log "interrupted"
    [ -n "$current_pid" ] && kill -TERM "$current_pid" 2>/dev/null && wait "$current_pid" 2>/dev/null
    exit 130
}
trap on_signal INT TERM

IFS=, read -r -a variant_list <<<"$variants"
plot_args=()
for v in "${variant_list[@]}"; do
    case "$v" in
    dense | sparse | sparse-imitation | goal-imitation | imitation) ;;
    *) die_usage "unknown reward \`$v\` in --variants" ;;
    esac
    run_dir="$out/$v"
    rm -rf "$run_dir"
    mkdir -p "$run_dir" || exit 1
    # Only the reward changes; the file keeps every other key of the base.
    sed -E "s/^([[:space:]]*reward[[:space:]]*=[[:space:]]*)\"[^\"]*\"/\1\"$v\"/" "$config" >"$run_dir/config.toml"
    grep -qE "^[[:space:]]*reward[[:space:]]*=[[:space:]]*\"$v\"" "$run_dir/config.toml" || {
        echo "learning-curves.sh: could not set reward = \"$v\" in $run_dir/config.toml" >&2
        exit 1
    }
    if [ "$tolerance" != config ]; then
        if grep -qE '^[[:space:]]*samples_per_insert_tolerance[[:space:]]*=' "$run_dir/config.toml"; then
            sed -i -E "s/^([[:space:]]*samples_per_insert_tolerance[[:space:]]*=[[:space:]]*)[0-9_.eE+-]+/\1$tolerance/" "$run_dir/config.toml"
        else
            sed -i -E "s/^\[replay\][[:space:]]*$/[replay]\nsamples_per_insert_tolerance = $tolerance/" "$run_dir/config.toml"
        fi
    fi
    "$frozen/target/release/learner" config-get --config "$run_dir/config.toml" \
        imitation.reward replay.samples_per_insert_tolerance >"$run_dir/config-check.txt" || {
        echo "learning-curves.sh: $run_dir/config.toml is not a valid config" >&2
        exit 1
    }
    run_id="curves-$v-$$"
    log "variant $v: $minutes minutes, run dir $run_dir, run id $run_id, load $(cut -d' ' -f1-3 /proc/loadavg)"
    local_args=(--config "$run_dir/config.toml" --run-dir "$run_dir" --run-id "$run_id" --minutes "$minutes" --no-build)
    [ -n "$actors" ] && local_args+=(--actors "$actors")
    start_ns=$(date +%s%N)
    env -u CARGO_TARGET_DIR "$frozen/launch/local.sh" "${local_args[@]}" >"$run_dir/local.log" 2>&1 &
    current_pid=$!
    # Wall time of each evaluation episode: sample eval.jsonl's line count.
    printf 'wall_s\teval_lines\tload1\n' >"$run_dir/eval_times.tsv"
    last=-1
    while kill -0 "$current_pid" 2>/dev/null; do
        sleep 2
        # The actors local.sh started (restarted ones get new pids: redo each round).
        while read -r pid args; do
            case "$args" in
            *" run "*"--eval"*) renice -n "$eval_nice" -p "$pid" >/dev/null 2>&1 ;;
            *"/actor run "*) renice -n "$actor_nice" -p "$pid" >/dev/null 2>&1 ;;
            esac
        done < <(ps -o pid=,args= --ppid "$current_pid" 2>/dev/null)
        n=0
        [ -f "$run_dir/eval.jsonl" ] && n=$(wc -l <"$run_dir/eval.jsonl")
        if [ "$n" != "$last" ]; then
            t=$(awk -v a="$start_ns" -v b="$(date +%s%N)" 'BEGIN { printf "%.1f", (b - a) / 1e9 }')
            printf '%s\t%s\t%s\n' "$t" "$n" "$(cut -d' ' -f1 /proc/loadavg)" >>"$run_dir/eval_times.tsv"
            last=$n
        fi
    done
    wait "$current_pid"
    rc=$?
    current_pid=""
    log "variant $v: local.sh exited with status $rc ($(tail -n 1 "$run_dir/local.log"))"
    [ "$rc" = 0 ] || log "variant $v: see $run_dir/local.log; plotting what it wrote"
    plot_args+=("$v=$run_dir")
done

# ------------------------------------------------------------------ plot
log "plotting into $out"
if [ "$walker" = 1 ]; then
    target_speed=$("$frozen/target/release/learner" config-get --config "$run_dir/config.toml" env.target_speed) || exit 1
    python3 "$repo/launch/plot_curves.py" --walker --target-speed "$target_speed" --out "$out" --config "$config" \
        --minutes "$minutes" --commit "$commit" --load "$(cut -d' ' -f1-3 /proc/loadavg)" "${plot_args[@]}"
else
    python3 "$repo/launch/plot_curves.py" --out "$out" --minutes "$minutes" --commit "$commit" "${plot_args[@]}"
fi
