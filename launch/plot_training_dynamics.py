#!/usr/bin/env python3
"""The paper's Figure 7b (training dynamics with early termination) from a run.

Usage:
    python3 launch/plot_training_dynamics.py RUN_DIR OUT.png [--json OUT.json] [--window N]

Reads every `RUN_DIR/actor-<k>.episodes.jsonl` (one line per training
episode, written by `actor run --episode-log`; launch/local.sh passes it),
orders the episodes of all training actors by the time they ended, and
plots against the episode count: the episode length (with the share of
episodes D ended early), the task reward per step (sparse return / length)
and the imitation reward per step (the actors' mean D(s')), each as a
moving mean over N episodes (default 200). The JSON holds the same series
at 50 points and the totals.
"""

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def load_episodes(run_dir: Path) -> list[dict]:
    files = sorted(run_dir.glob("actor-*.episodes.jsonl"))
    if not files:
        sys.exit(f"plot_training_dynamics: {run_dir} has no actor-*.episodes.jsonl (actor run --episode-log)")
    episodes = []
    for path in files:
        with open(path) as f:
            for n, line in enumerate(f, 1):
                line = line.strip()
                if not line:
                    continue
                try:
                    episodes.append(json.loads(line))
                except json.JSONDecodeError as e:
                    # A line cut by a kill at the end of the file is skipped.
                    print(f"plot_training_dynamics: {path}:{n}: skipped ({e})", file=sys.stderr)
    episodes.sort(key=lambda e: e["unix_s"])
    return episodes


def moving_mean(xs: list[float], window: int) -> list[float]:
    out, total, vals = [], 0.0, []
    for x in xs:
        vals.append(x)
        total += x
        if len(vals) > window:
            total -= vals[-window - 1]
        out.append(total / min(len(vals), window))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--json", type=Path, help="also write the series as JSON")
    p.add_argument("--window", type=int, default=200, help="episodes per moving mean (default 200)")
    a = p.parse_args()
    if a.window < 1:
        sys.exit("plot_training_dynamics: --window must be at least 1")
    eps = load_episodes(a.run_dir)
    if not eps:
        sys.exit(f"plot_training_dynamics: no episodes in {a.run_dir}")
    w = a.window
    length = moving_mean([float(e["steps"]) for e in eps], w)
    early = moving_mean([1.0 if e["early_terminated"] else 0.0 for e in eps], w)
    task = moving_mean([e["sparse_return"] / max(e["steps"], 1) for e in eps], w)
    scored = [e for e in eps if e.get("mean_d_score") is not None]
    imitation = moving_mean([e["mean_d_score"] for e in scored], w) if scored else []
    x = list(range(1, len(eps) + 1))

    fig, (ax_len, ax_rew) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax_len.plot(x, length, color="tab:blue", label="episode length")
    ax_len.set_xlabel("training episodes")
    ax_len.set_ylabel(f"steps (mean of {w} episodes)")
    ax_early = ax_len.twinx()
    ax_early.plot(x, early, color="tab:red", alpha=0.6, label="ended early by D")
    ax_early.set_ylim(0, 1.05)
    ax_early.set_ylabel("share ended by D(s') < beta")
    ax_len.set_title("episode length", fontsize=10)
    lines = ax_len.get_lines() + ax_early.get_lines()
    ax_len.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="upper right")
    ax_rew.plot(x, task, color="tab:green", label="task reward per step")
    if scored:
        xi = [i + 1 for i, e in enumerate(eps) if e.get("mean_d_score") is not None]
        ax_rew.plot(xi, imitation, color="tab:purple", label="imitation reward D(s') per step")
    ax_rew.set_ylim(0, 1.05)
    ax_rew.set_xlabel("training episodes")
    ax_rew.set_title("rewards (scaled to [0, 1])", fontsize=10)
    ax_rew.legend(fontsize=8)
    fig.suptitle(f"{a.run_dir}: {len(eps)} training episodes", fontsize=9)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"plot_training_dynamics: {a.out} ({len(eps)} episodes)")

    if a.json:
        idx = sorted({min(len(eps) - 1, round(i * (len(eps) - 1) / 49)) for i in range(50)})
        summary = {
            "run_dir": str(a.run_dir),
            "episodes": len(eps),
            "env_steps": sum(e["steps"] for e in eps),
            "early_terminated": sum(bool(e["early_terminated"]) for e in eps),
            "window": w,
            "series": [
                {
                    "episode": i + 1,
                    "param_version": eps[i]["param_version"],
                    "mean_length": length[i],
                    "share_early": early[i],
                    "task_reward_per_step": task[i],
                }
                for i in idx
            ],
        }
        if scored:
            summary["mean_d_score_last_window"] = imitation[-1]
        a.json.write_text(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    main()
