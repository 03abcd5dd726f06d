#!/usr/bin/env bash
# The experiment runner: one command per figure (issue 9).
#
# Usage:
#   launch/experiment.sh FILE.toml [--out DIR] [--only ARM[,ARM...]] [--set KEY=VALUE]...
#                         [--no-build] [--dry-run] [--publish DEST]
#
#   FILE.toml   an experiment file (experiments/*.toml): a base config, the
#               arms (key overrides in the syntax of `learner config-set`),
#               the seeds and a budget per run:
#
#                 [experiment]
#                 name = "fig7a-walker"
#                 base = "configs/walker-pixels.toml"
#                 seeds = [0, 1]
#                 learner_steps = 20_000   # budget: arms compare at equal updates
#                 max_minutes = 60         # wall-time cap per run, over all sittings
#                 eval_episodes = 50       # final `actor eval` of each run
#                 overrides = ['imitation.reward="imitation"']   # every arm
#                 [[arm]]
#                 name = "value"
#                 overrides = ['imitation.features="value"']
#                 seeds = [0, 1]           # optional: the experiment's seeds
#
#   --out DIR   results (default runs/experiments/<name>)
#   --only A,B  run only these arms (results.json still lists every arm)
#   --set K=V   one more override for every arm, after the file's (repeatable;
#               part of each run's config, so give it again when resuming)
#   --no-build  use target/release/* as they are
#   --dry-run   check every arm's config and list the runs with their state
#   --publish DEST  after each run, copy what is worth committing into DEST:
#               results.json, results.png and, per finished run, result.json,
#               final_eval.json, sittings.json, eval.jsonl, config.toml,
#               summary.json and policy/ (the policy-only checkpoint that
#               `actor eval` takes, a few MB)
#
# The runs go one after another (never two at once on 2 cores; the first
# seed of every arm, then the second, ...), each through
# launch/local.sh in DIR/<arm>/seed-<k>/ with binaries frozen into
# DIR/.frozen/. Resumable: a run with result.json is skipped; an interrupted
# run (Ctrl-C, SIGTERM, a crash) resumes from RUN_DIR/checkpoint with what is
# left of its wall-time cap, each sitting recorded in RUN_DIR/sittings.json
# (commit, load average, resumed_at_step). The replay table is not saved
# across sittings yet: a resumed run starts with an empty replay, and says so.
# A finished run's final checkpoint is evaluated by `actor eval` over
# eval_episodes episodes on evaluation seeds (top bit set: never a training
# seed) into RUN_DIR/final_eval.json and RUN_DIR/result.json, and exported
# as a policy-only checkpoint into RUN_DIR/policy/. After each run
# DIR/results.json (every arm, run, final figure, evaluation curve and the
# provenance) and DIR/results.png (a mean curve per arm with a band over
# seeds, against learner steps and wall time) are rewritten.
#
# Exit status: 0 when every run finished, 130 when interrupted (start the same
# command again to resume), 1 when a run failed, 2 for a bad experiment file
# (the message names the file, the arm and the key).
set -uo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
case "${1:-}" in -h | --help) awk 'NR > 1 && /^set -uo/ { exit } NR > 1 { print }' "${BASH_SOURCE[0]}"; exit 0 ;; esac

exec python3 "$repo/launch/experiment.py" "$@"
