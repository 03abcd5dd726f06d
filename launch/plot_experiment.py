#!/usr/bin/env python3
"""Plot an experiment's results.json (launch/experiment.sh) in the style of the paper's figures.

Usage: python3 launch/plot_experiment.py RESULTS.json OUT.png

One mean curve per arm over its seeds' evaluation rounds with a band from
the lowest to the highest seed, against learner steps and against wall
time; the task's measure on top (mean torso velocity for the walker, the
dense stage reached for Jaco), the evaluation return below. Each seed's
curve is interpolated onto a common grid up to the shortest seed's last
round, so the band never mixes a missing seed in. The legend gives each
arm's finished seeds and mean final evaluation. Each of results.json's
`baselines` (one final evaluation, e.g. behaviour cloning) is a black
horizontal line.
"""

import json
import sys
from decimal import ROUND_HALF_UP, Decimal

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def final_text(final, walker):
    """A final figure for a legend: m/s with 2 decimals on the walker; the
    dense stage (0 to 1, arms often apart by thousandths) with 3, rounded
    half up from the decimal the JSON holds (0.0075 -> 0.008, as the docs
    write it, where binary float formatting gives 0.007)."""
    if walker:
        return f"{final:.2f} m/s"
    return str(Decimal(repr(final)).quantize(Decimal("0.001"), rounding=ROUND_HALF_UP))


def run_values(res, key):
    """The values of every run's list `key` (`commits`, `machines`), each once, in order of first use."""
    seen = []
    for arm in res.get("arms", []):
        for run in arm.get("runs", []):
            for v in run.get(key, []):
                if v not in seen:
                    seen.append(v)
    return seen


def machines_text(res):
    """The machines (CPU and math backend) the runs' sittings ran on, in order of
    first use (each run's `machines`); results.json's own CPU when no run names one."""
    seen = run_values(res, "machines")
    prov = res.get("provenance", {})
    if not seen:
        return f"written on {prov.get('cpu_model')} ({prov.get('cores')} cores)"
    return f"sittings on {'; '.join(seen)} (written on {prov.get('cores')} cores)"


def commits_text(res):
    """The commits the runs ran on (each run's `commits`, one per sitting),
    in order of first use; results.json's own provenance commit (the one
    that wrote it) only when no run names one. At most 4, then a count."""
    commits = run_values(res, "commits")
    if not commits:
        return f"commit {res.get('provenance', {}).get('commit')}"
    shown = ", ".join(commits[:4]) + (f" and {len(commits) - 4} more" if len(commits) > 4 else "")
    return f"{'commit' if len(commits) == 1 else 'commits'} {shown}"


def band(runs, x_key, y_key):
    curves = []
    for r in runs:
        pts = [(p[x_key], p[y_key]) for p in r.get("curve", []) if p.get(y_key) is not None]
        if len(pts) >= 2:
            curves.append(np.array(pts, dtype=float))
    if not curves:
        return None
    hi = min(c[-1, 0] for c in curves)
    lo = max(c[0, 0] for c in curves)
    if hi <= lo:
        c = curves[0]
        return c[:, 0], c[:, 1], c[:, 1], c[:, 1]
    grid = np.linspace(lo, hi, 100)
    ys = np.stack([np.interp(grid, c[:, 0], c[:, 1]) for c in curves])
    return grid, ys.mean(0), ys.min(0), ys.max(0)


def main():
    if len(sys.argv) != 3:
        sys.exit("usage: plot_experiment.py RESULTS.json OUT.png")
    res = json.load(open(sys.argv[1]))
    arms = res["arms"]
    walker = any(
        p.get("mean_velocity") is not None for a in arms for r in a["runs"] for p in r.get("curve", [])
    )
    measure, measure_label = ("mean_velocity", "evaluation mean velocity (m/s)") if walker else (
        "mean_dense_stage",
        "evaluation dense stage reached",
    )
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharey="row")
    for arm in arms:
        runs = [r for r in arm["runs"] if r.get("status") == "finished"]
        if not runs:
            continue
        final = arm.get("mean_final_mean_velocity") if walker else arm.get("mean_final_mean_dense_stage")
        label = f"{arm['name']} ({len(runs)} seed{'s' if len(runs) > 1 else ''}"
        if final is not None:
            label += f"; final {final_text(final, walker)}"
        # The curve's last tenth of learner steps (rounds pooled per run, then
        # the mean over seeds): many policies, where `final` scores one checkpoint.
        late = arm.get("mean_last_tenth_" + measure)
        if late is not None:
            label += f", last tenth {final_text(late, walker)}"
        # The run's kept checkpoints (its last two), each scored like the final one, pooled.
        kept = arm.get("mean_kept_" + measure)
        if kept is not None:
            label += f", last 2 checkpoints {final_text(kept, walker)}"
        label += ")"
        color = None
        for row, y_key in enumerate((measure, "mean_return")):
            for col, (x_key, scale) in enumerate((("learner_step", 1.0), ("wall_s", 1 / 60))):
                b = band(runs, x_key, y_key)
                if b is None:
                    continue
                x, mean, lo, hi = b
                ax = axes[row][col]
                (line,) = ax.plot(x * scale, mean, label=label if row == 0 and col == 0 else None, color=color)
                color = line.get_color()
                if len(runs) > 1:
                    ax.fill_between(x * scale, lo, hi, alpha=0.2, color=color)
    # Baselines (the experiment file's `baselines`, e.g. behaviour cloning):
    # one final evaluation each, drawn as a horizontal line across the panels.
    for i, b in enumerate(res.get("baselines", [])):
        style = ("--", ":", "-.")[i % 3]
        final = b.get(measure)
        label = f"{b['name']} (actor eval, {b.get('episodes')} episodes"
        if final is not None:
            label += f"; final {final_text(final, walker)}"
        label += ")"
        for row, y_key in enumerate((measure, "mean_return")):
            if b.get(y_key) is None:
                continue
            for col in range(2):
                axes[row][col].axhline(b[y_key], color="black", linestyle=style, linewidth=1.2,
                                       label=label if row == 0 and col == 0 else None)
    axes[0][0].set_ylabel(measure_label)
    axes[1][0].set_ylabel("evaluation return")
    for row in range(2):
        axes[row][0].set_xlabel("learner steps")
        axes[row][1].set_xlabel("wall time (min)")
        for col in range(2):
            axes[row][col].grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    prov = res.get("provenance", {})
    budget = res.get("budget", {})
    fig.suptitle(
        f"{res['experiment']}: {res.get('base', '')}, {budget.get('learner_steps')} learner steps or "
        f"{budget.get('max_minutes')} min per run; mean over seeds, band min-max\n"
        f"runs on {commits_text(res)}\n{machines_text(res)}",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(sys.argv[2], dpi=100)


if __name__ == "__main__":
    main()
