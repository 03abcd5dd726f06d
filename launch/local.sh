#!/usr/bin/env bash
# Starts one training run on this host and supervises it:
#   replay-server, learner, N actors and one evaluation actor, each its own
#   process with its own log file in the run directory.
#
# Usage:
#   launch/local.sh [--config FILE] [--actors N] [--run-dir DIR]
#                   [--minutes M] [--learner-steps S] [--run-id ID]
#                   [--demo-episodes E] [--no-learner] [--no-eval] [--no-build] [--status-every S]
#                   [--final-eval N] [--listen tcp/ADDR:PORT --remote-actors M]
#
#   --config FILE      run config (default configs/cpu.toml)
#   --actors N         training actors (default: run.actors of the config)
#   --run-dir DIR      logs, stats, checkpoints, summary.json (default runs/<run-id>)
#   --minutes M        stop after M minutes (may be fractional)
#   --learner-steps S  stop when the learner has done S updates (counting
#                      the updates before a resume from RUN_DIR/checkpoint)
#                      (both: whichever comes first; neither: until Ctrl-C)
#   --run-id ID        prefixes every shared-memory service (default: local-<pid>)
#   --demo-episodes E  episodes to record when run.demos is missing (default 20)
#   --no-learner       acting alone: replay server and actors only (scaling bench)
#   --no-eval          no evaluation actor
#   --no-build         use target/release/* as they are (tests use this; cargo
#                      holds its build lock while `cargo test` runs)
#   --status-every S   one status line every S seconds (default 30, or
#                      $LOCAL_STATUS_S; 0: none): learner steps and steps/s,
#                      env steps/s per actor, replay size and whether inserts
#                      are blocked, the last evaluation round, D's accuracy
#                      (`learner status`); at the end the run's headline
#                      figures (`learner status --final`)
#   --final-eval N     after a run that ended as asked (not on Ctrl-C or a
#                      signal), `actor eval` of its last checkpoint over N
#                      evaluation episodes into RUN_DIR/final_eval.json; the
#                      summary's eval_success_rate and eval_mean_dense_stage
#                      are then the final policy's (default 0: none; the
#                      evaluation actor's run averages are kept as
#                      eval_*_run_average either way)
#   --listen EP        also start a bridge (`bridge learner-host`) listening on
#                      the Zenoh endpoint EP (tcp/ADDR:PORT) for actors on
#                      other hosts (launch/remote-actors.sh --connect EP there);
#                      it is supervised like an actor, and the remote hosts'
#                      stats reach RUN_DIR through it (summary.json counts
#                      what a dropped link lost as lost_in_bridge)
#   --remote-actors M  actors the other hosts will run (ids N .. N+M-1 after
#                      this host's N): run.actors becomes N + M, which sizes
#                      the shared-memory services (default 0; needs --listen)
#
# Supervision: an actor that dies is restarted with the same id (counted as
# actor_restarts); a learner killed by a signal (SIGKILL, a crash) is
# restarted and resumes from its last checkpoint (learner_restarts, at most
# $LOCAL_MAX_LEARNER_RESTARTS = 5; the steps it lost are learner_steps_lost,
# its counters kept in learner.rN.stats.json); actors keep acting with their
# last parameters meanwhile, and the replay server keeps its table. A
# learner that exits with an error, or a replay server that dies, stops the
# run with a message naming its log. Every exit the launcher reaps is one line of
# RUN_DIR/exits.jsonl (process, kind, wait status, signal, phase run or
# shutdown); summary.json counts them per kind as spontaneous_exits (a
# non-zero status or a crash), killed_exits (SIGKILL, SIGTERM, SIGINT or
# SIGHUP from a test or the user) and clean_exits.
#
# Resuming: a run started again in the same RUN_DIR resumes the learner from
# RUN_DIR/checkpoint and the replay table from RUN_DIR/replay.snapshot, which
# the replay server writes when it stops (frames, items, priorities, the rate
# limiter's counters; $LOCAL_REPLAY_GRACE_S, default 120 s, to write it).
#
# On exit, Ctrl-C or the time limit every process gets SIGTERM (actors
# first, then the learner, then the replay server, which drains its queue),
# SIGKILL after a grace period, and is reaped; then the run's leftover
# shared memory is removed and RUN_DIR/summary.json written from the stats
# files every process writes when it stops.
#
# Exit status: 0 for a run that ended as asked, 1 when a learner or replay
# server died or a process could not start, 2 for bad arguments.
set -uo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
target_dir=${CARGO_TARGET_DIR:-$repo/target}
case "$target_dir" in /*) ;; *) target_dir="$repo/$target_dir" ;; esac
bin="$target_dir/release"

config="$repo/configs/cpu.toml"
actors=""
run_dir=""
minutes=""
learner_steps=""
run_id="local-$$"
demo_episodes=20
with_learner=1
with_eval=1
build=1
grace_s=${LOCAL_GRACE_S:-15}
# The replay server writes its snapshot at exit (about 1 s per 100 MB).
replay_grace_s=${LOCAL_REPLAY_GRACE_S:-120}
status_every_s=${LOCAL_STATUS_S:-30}
final_eval=0
final_eval_seed=20261216
listen=""
remote_actors=0
interrupted=0
max_restarts_per_actor=${LOCAL_MAX_RESTARTS:-20}
max_restarts_per_learner=${LOCAL_MAX_LEARNER_RESTARTS:-5}

die_usage() {
    echo "local.sh: $*" >&2
    echo "usage: launch/local.sh [--config FILE] [--actors N] [--run-dir DIR] [--minutes M] [--learner-steps S] [--run-id ID] [--demo-episodes E] [--no-learner] [--no-eval] [--no-build] [--status-every S] [--final-eval N] [--listen tcp/ADDR:PORT] [--remote-actors M]" >&2
    exit 2
}

while [ $# -gt 0 ]; do
    case "$1" in
    --config) config=${2:?--config needs a file}; shift 2 ;;
    --actors) actors=${2:?--actors needs a number}; shift 2 ;;
    --run-dir) run_dir=${2:?--run-dir needs a directory}; shift 2 ;;
    --minutes) minutes=${2:?--minutes needs a number}; shift 2 ;;
    --learner-steps) learner_steps=${2:?--learner-steps needs a number}; shift 2 ;;
    --run-id) run_id=${2:?--run-id needs an id}; shift 2 ;;
    --demo-episodes) demo_episodes=${2:?--demo-episodes needs a number}; shift 2 ;;
    --no-learner) with_learner=0; shift ;;
    --no-eval) with_eval=0; shift ;;
    --no-build) build=0; shift ;;
    --status-every) status_every_s=${2:?--status-every needs a number of seconds}; shift 2 ;;
    --final-eval) final_eval=${2:?--final-eval needs a number of episodes}; shift 2 ;;
    --listen) listen=${2:?--listen needs an endpoint tcp/ADDR:PORT}; shift 2 ;;
    --remote-actors) remote_actors=${2:?--remote-actors needs a number}; shift 2 ;;
    -h | --help) awk 'NR > 1 && /^set -uo/ { exit } NR > 1 { print }' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) die_usage "unknown argument \`$1\`" ;;
    esac
done

[[ "$final_eval" =~ ^[0-9]+$ ]] || die_usage "--final-eval must be a whole number of episodes, got \`$final_eval\`"
[[ "$status_every_s" =~ ^[0-9]+$ ]] || die_usage "--status-every must be a whole number of seconds, got \`$status_every_s\`"
[ -n "$actors" ] && ! [[ "$actors" =~ ^[0-9]+$ ]] && die_usage "--actors must be a whole number, got \`$actors\`"
[ -n "$learner_steps" ] && ! [[ "$learner_steps" =~ ^[1-9][0-9]*$ ]] && die_usage "--learner-steps must be a positive whole number, got \`$learner_steps\`"
[ -n "$minutes" ] && ! [[ "$minutes" =~ ^[0-9]*\.?[0-9]+$ ]] && die_usage "--minutes must be a number, got \`$minutes\`"
[ -n "$learner_steps" ] && [ "$with_learner" = 0 ] && die_usage "--learner-steps needs the learner"
[[ "$remote_actors" =~ ^[0-9]+$ ]] || die_usage "--remote-actors must be a whole number, got \`$remote_actors\`"
[ "$remote_actors" -gt 0 ] && [ -z "$listen" ] && die_usage "--remote-actors needs --listen (the bridge the remote actors reach this host through)"
[ -n "$listen" ] && ! [[ "$listen" =~ ^tcp/.+:[0-9]+$ ]] && die_usage "--listen must be a Zenoh endpoint tcp/ADDR:PORT, got \`$listen\`"
[ -f "$config" ] || { echo "local.sh: config file $config not found" >&2; exit 1; }

log() { echo "[local.sh $(date +%H:%M:%S)] $*" >&2; }

# ------------------------------------------------------------------ build
if [ "$build" = 1 ]; then
    # A no-op when the binaries are fresh; rebuilds what is stale.
    packages=(-p actor -p learner -p replay-server)
    [ -n "$listen" ] && packages+=(-p bridge)
    log "building (cargo build --release ${packages[*]})"
    (cd "$repo" && cargo build --release -q "${packages[@]}") || {
        echo "local.sh: build failed" >&2
        exit 1
    }
fi
binaries=(actor learner replay-server)
[ -n "$listen" ] && binaries+=(bridge)
for b in "${binaries[@]}"; do
    [ -x "$bin/$b" ] || { echo "local.sh: $bin/$b is missing (run without --no-build, or cargo build --release)" >&2; exit 1; }
done

# ------------------------------------------------------------------ config
# The learner's config parser validates the file (unknown keys, bad values:
# one line naming the file and the key) and prints the values we need.
if ! values=$("$bin/learner" config-get --config "$config" run.demos run.actors env.task env.image_size imitation.reward env.observation); then
    exit 1
fi
{ read -r demos; read -r config_actors; read -r task; read -r image_size; read -r reward; read -r observation; } <<<"$values"
actors=${actors:-$config_actors}
# Training actors of the whole run: this host's and the remote hosts'.
run_actors=$((actors + remote_actors))
run_dir=${run_dir:-runs/$run_id}
mkdir -p "$run_dir" || exit 1
run_dir=$(cd "$run_dir" && pwd)
config=$(cd "$(dirname "$config")" && pwd)/$(basename "$config")
# Every process reads run.actors (it sizes the run's shared-memory services
# and bounds the actor ids): with --actors N (+ --remote-actors M) other
# than the file's, they all read a copy that says N + M.
if [ "$run_actors" != "$config_actors" ]; then
    if ! "$bin/learner" config-set --config "$config" --out "$run_dir/local-config.toml" "run.actors=$run_actors" >/dev/null; then
        exit 1
    fi
    config="$run_dir/local-config.toml"
fi

if ! "$bin/learner" cleanup --run-id "$run_id" >/dev/null; then
    exit 1
fi

# ------------------------------------------------------------------ demos
# Only a reward with a discriminator reads demonstrations; the task rewards
# (dense, sparse: e.g. configs/walker.toml, the walker's expert from state)
# need none, and the learner does not open run.demos then.
case "$reward" in
dense | sparse) needs_demos=0 ;;
*) needs_demos=1 ;;
esac
if [ "$needs_demos" = 1 ] && [ ! -f "$demos" ]; then
    log "recording $demo_episodes demonstration episodes into $demos (run.demos is missing)"
    mkdir -p "$(dirname "$demos")"
    if ! "$bin/actor" record-demos --task "$task" --split train --episodes "$demo_episodes" \
        --seed 1000 --out "$demos.partial" --image-size "$image_size" >"$run_dir/record-demos.log" 2>&1; then
        echo "local.sh: recording demonstrations failed; see $run_dir/record-demos.log" >&2
        rm -f "$demos.partial"
        exit 1
    fi
    mv "$demos.partial" "$demos"
fi
# The first frame as the camera sees it, to check the scene at a glance
# (with env.observation = "state" the agent does not see it, but the
# walker's demonstrations will).
log "task $task, observation $observation, reward $reward"
if ! "$bin/actor" render --task "$task" --seed 0 --out "$run_dir/preview.png" \
    --image-size "$image_size" >/dev/null 2>"$run_dir/preview.log"; then
    log "could not render a preview frame; see $run_dir/preview.log"
fi

# ------------------------------------------------------------------ processes
declare -A pid_of=()     # name -> pid
declare -A restarts=()   # actor name -> restarts so far
stopping=0
exit_status=0
start_ns=$(date +%s%N)
exits_log="$run_dir/exits.jsonl"
# A sitting's counters are its own: the files a previous sitting in this
# RUN_DIR left (per-process stats, exits, its summary) move to
# RUN_DIR/sittings/<start time>/, so that a sitting with fewer actors or
# without the previous one's restarts does not count them again.
shopt -s nullglob
previous=("$run_dir"/*.stats.json "$run_dir"/exit[s].jsonl "$run_dir"/summar[y].json)
shopt -u nullglob
if [ "${#previous[@]}" -gt 0 ]; then
    sitting_dir="$run_dir/sittings/$(date -u +%Y%m%dT%H%M%S.%NZ)"
    mkdir -p "$sitting_dir" && mv "${previous[@]}" "$sitting_dir"/
fi
: >"$exits_log"

# record_exit NAME STATUS PHASE: one line of exits.jsonl for a reaped
# process (STATUS as `wait` gave it: 128 + N when signal N ended it).
record_exit() {
    local name=$1 status=$2 phase=$3 kind signal=null
    case "$name" in actor-*) kind=actor ;; *) kind=$name ;; esac
    if [ "$status" -gt 128 ]; then
        signal="\"$(kill -l $((status - 128)) 2>/dev/null || echo $((status - 128)))\""
    fi
    printf '{"process":"%s","kind":"%s","status":%d,"signal":%s,"phase":"%s"}\n' \
        "$name" "$kind" "$status" "$signal" "$phase" >>"$exits_log"
}

# start NAME STATS-FILE CMD...: one process, its output in RUN_DIR/NAME.log.
start() {
    local name=$1
    shift
    "$@" >>"$run_dir/$name.log" 2>&1 &
    pid_of[$name]=$!
    log "started $name (pid ${pid_of[$name]})"
}

start_actor() {
    local k=$1 r=${restarts[actor-$1]:-0}
    start "actor-$k" "$bin/actor" run --config "$config" --run-id "$run_id" --actor-id "$k" \
        --stats "$run_dir/actor-$k.r$r.stats.json" --episode-log "$run_dir/actor-$k.episodes.jsonl"
}

start_eval() {
    local r=${restarts[eval]:-0}
    start eval "$bin/actor" run --config "$config" --run-id "$run_id" --actor-id "$run_actors" --eval \
        --stats "$run_dir/eval.r$r.stats.json" --eval-log "$run_dir/eval.jsonl"
}

start_bridge() {
    local r=${restarts[bridge]:-0}
    start bridge "$bin/bridge" learner-host --config "$config" --run-id "$run_id" --run-dir "$run_dir" \
        --listen "$listen" --local-actors "$actors" --stats "$run_dir/bridge.r$r.stats.json"
}

alive() { [ -n "${pid_of[$1]:-}" ] && kill -0 "${pid_of[$1]}" 2>/dev/null; }

# stop_group NAME...: SIGTERM, wait up to the grace period, SIGKILL, reap.
stop_group() {
    local name deadline
    for name in "$@"; do alive "$name" && kill -TERM "${pid_of[$name]}" 2>/dev/null; done
    deadline=$(($(date +%s) + grace_s))
    for name in "$@"; do
        while alive "$name" && [ "$(date +%s)" -lt "$deadline" ]; do sleep 0.1; done
        if alive "$name"; then
            log "$name did not stop within ${grace_s}s; SIGKILL"
            kill -KILL "${pid_of[$name]}" 2>/dev/null
        fi
        if [ -n "${pid_of[$name]:-}" ]; then
            wait "${pid_of[$name]}" 2>/dev/null
            record_exit "$name" $? shutdown
        fi
        unset "pid_of[$name]"
    done
}

shutdown() {
    [ "$stopping" = 1 ] && return
    stopping=1
    trap '' INT TERM
    local actor_names=() name
    for name in "${!pid_of[@]}"; do
        case "$name" in actor-* | eval) actor_names+=("$name") ;; esac
    done
    log "stopping: actors"
    stop_group "${actor_names[@]}"
    if [ -n "${pid_of[bridge]:-}" ]; then
        log "stopping: bridge (stop the remote hosts first: what they send after this is lost)"
        stop_group bridge
    fi
    if [ -n "${pid_of[learner]:-}" ]; then
        log "stopping: learner"
        stop_group learner
    fi
    log "stopping: replay-server (it saves its table to replay.snapshot)"
    grace_s=$replay_grace_s stop_group replay
    "$bin/learner" cleanup --run-id "$run_id" >/dev/null || true
    if [ "$final_eval" -gt 0 ] && [ "$interrupted" = 0 ] && [ -d "$run_dir/checkpoint" ]; then
        log "final evaluation: actor eval of the last checkpoint, $final_eval episodes"
        if ! "$bin/actor" eval --config "$config" --checkpoint "$run_dir/checkpoint" \
            --episodes "$final_eval" --seed "$final_eval_seed" --json \
            >"$run_dir/final_eval.json.tmp" 2>"$run_dir/final_eval.log"; then
            log "the final evaluation failed; see $run_dir/final_eval.log"
            rm -f "$run_dir/final_eval.json.tmp"
        else
            tail -n 1 "$run_dir/final_eval.json.tmp" >"$run_dir/final_eval.json"
            rm -f "$run_dir/final_eval.json.tmp"
        fi
    fi
    local elapsed
    elapsed=$(awk -v a="$start_ns" -v b="$(date +%s%N)" 'BEGIN { printf "%.3f", (b - a) / 1e9 }')
    restart_total=0
    for name in "${!restarts[@]}"; do
        case "$name" in eval | learner | bridge) ;; *) restart_total=$((restart_total + restarts[$name])) ;; esac
    done
    if "$bin/learner" summarize --run-dir "$run_dir" --actor-restarts "$restart_total" \
        --learner-restarts "${restarts[learner]:-0}" \
        --duration-s "$elapsed" --actors "$run_actors" >"$run_dir/summarize.log" 2>&1; then
        log "summary: $run_dir/summary.json"
        "$bin/learner" status --run-dir "$run_dir" --final 2>/dev/null | while read -r line; do log "$line"; done
    else
        log "could not write the summary; see $run_dir/summarize.log"
        exit_status=1
    fi
}

on_signal() {
    log "interrupted"
    interrupted=1
    shutdown
    exit 130
}
trap on_signal INT TERM
trap 'shutdown' EXIT

# The replay table is saved at exit and restored when the learner resumes
# from a checkpoint (a run continued in a later sitting keeps its experience).
replay_args=(--snapshot "$run_dir/replay.snapshot")
if [ -d "$run_dir/checkpoint" ]; then
    replay_args+=(--restore)
    if [ -f "$run_dir/replay.snapshot" ]; then
        log "resuming: the replay server restores $run_dir/replay.snapshot"
    else
        log "resuming without a replay snapshot: the table starts empty"
    fi
fi
start replay "$bin/replay-server" --config "$config" --run-id "$run_id" --stats "$run_dir/replay.stats.json" "${replay_args[@]}"
learner_args=()
[ -n "$learner_steps" ] && learner_args+=(--max-steps "$learner_steps")
start_learner() {
    start learner "$bin/learner" train --config "$config" --run-id "$run_id" --run-dir "$run_dir" \
        --stats "$run_dir/learner.stats.json" "${learner_args[@]}"
}
[ "$with_learner" = 1 ] && start_learner
for ((k = 0; k < actors; k++)); do start_actor "$k"; done
[ "$with_eval" = 1 ] && start_eval
[ -n "$listen" ] && start_bridge

next_status=$(( $(date +%s) + status_every_s ))
deadline=""
if [ -n "$minutes" ]; then
    deadline=$(awk -v now="$(date +%s%N)" -v m="$minutes" 'BEGIN { printf "%.0f", now + m * 60e9 }')
fi

# ------------------------------------------------------------------ supervise
reason=""
while [ -z "$reason" ]; do
    sleep 0.2
    if ! alive replay; then
        wait "${pid_of[replay]}" 2>/dev/null
        rc=$?
        record_exit replay "$rc" run
        unset "pid_of[replay]"
        reason="replay-server exited with status $rc; see $run_dir/replay.log"
        exit_status=1
        break
    fi
    if [ "$with_learner" = 1 ] && ! alive learner; then
        wait "${pid_of[learner]}" 2>/dev/null
        rc=$?
        record_exit learner "$rc" run
        unset "pid_of[learner]"
        if [ "$rc" = 0 ]; then
            reason="learner finished (${learner_steps:-learner.max_steps} steps)"
            break
        elif [ "$rc" -gt 128 ] && [ "${restarts[learner]:-0}" -lt "$max_restarts_per_learner" ]; then
            # Killed (SIGKILL, a crash): start it again; it resumes from its
            # last checkpoint. Its predecessor's counters are kept apart.
            r=${restarts[learner]:-0}
            cp "$run_dir/learner.stats.json" "$run_dir/learner.r$r.stats.json" 2>/dev/null
            restarts[learner]=$((r + 1))
            log "learner ended by signal $((rc - 128)); restarting it from its last checkpoint (restart $((r + 1)))"
            start_learner
        else
            reason="learner exited with status $rc; see $run_dir/learner.log"
            exit_status=1
            break
        fi
    fi
    for ((k = 0; k < actors; k++)); do
        name="actor-$k"
        if ! alive "$name"; then
            wait "${pid_of[$name]}" 2>/dev/null
            rc=$?
            record_exit "$name" "$rc" run
            restarts[$name]=$((${restarts[$name]:-0} + 1))
            if [ "${restarts[$name]}" -gt "$max_restarts_per_actor" ]; then
                reason="$name died $max_restarts_per_actor times (last status $rc); see $run_dir/$name.log"
                exit_status=1
                break
            fi
            log "$name exited with status $rc; restarting it (restart ${restarts[$name]})"
            start_actor "$k"
        fi
    done
    if [ "$with_eval" = 1 ] && ! alive eval; then
        wait "${pid_of[eval]}" 2>/dev/null
        rc=$?
        record_exit eval "$rc" run
        restarts[eval]=$((${restarts[eval]:-0} + 1))
        log "evaluation actor exited with status $rc; restarting it"
        start_eval
    fi
    if [ -n "$listen" ] && ! alive bridge; then
        wait "${pid_of[bridge]}" 2>/dev/null
        rc=$?
        record_exit bridge "$rc" run
        restarts[bridge]=$((${restarts[bridge]:-0} + 1))
        log "bridge exited with status $rc; restarting it (see $run_dir/bridge.log)"
        start_bridge
    fi
    if [ -n "$deadline" ] && [ "$(date +%s%N)" -ge "$deadline" ]; then
        reason="time limit of $minutes minutes reached"
    fi
    if [ "$status_every_s" -gt 0 ] && [ "$(date +%s)" -ge "$next_status" ]; then
        next_status=$(( $(date +%s) + status_every_s ))
        log "$("$bin/learner" status --run-dir "$run_dir" 2>/dev/null)"
    fi
done

log "$reason"
[ "$exit_status" != 0 ] && echo "local.sh: $reason" >&2
shutdown
trap - EXIT
exit "$exit_status"
