#!/usr/bin/env python3
"""Learning curves of launch/learning-curves.sh: PNGs and a JSON of final figures.

Usage:
    python3 launch/plot_curves.py --out DIR [--minutes M] [--last K] [--commit C] NAME=RUN_DIR...
    python3 launch/plot_curves.py --walker --target-speed V --out DIR [--minutes M]
                                  [--last-rounds R] [--commit C] [--load L] NAME=RUN_DIR

--walker (the walker's expert from state, configs/walker.toml): one run;
evaluation episodes are grouped into rounds (the episodes that ran the same
parameter version). Writes DIR/walker.png (round mean of the evaluation
return and of the torso's mean forward velocity against wall-clock minutes
and against learner steps, the target speed as a line, critic loss and
mean Q) and DIR/walker.json: learner and actor steps, best and final round
return, mean velocity over the last R rounds, and the minutes (and learner
step) at which a round's mean velocity first reached the target speed
(null if never).

Each RUN_DIR is a launch/local.sh run directory: eval.jsonl (one line per
evaluation episode: success, dense_stage, param_version = the learner step
of the parameters it ran, steps), metrics.jsonl (one line per learner
update: step, time_s, critic_loss, d_accuracy_agent, d_accuracy_expert,
mean_imitation_reward, ...), summary.json, and eval_times.tsv (written by
learning-curves.sh: wall seconds since the run started against the number
of eval.jsonl lines then), which dates each evaluation episode.

Writes DIR/curves_eval.png, DIR/curves_learner.png and DIR/curves.json, and
prints curves.json on one stdout line.
"""

import argparse
import json
import math
import os
import re
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

# Dense stages of the stack task (sim/src/stack.rs).
STAGES = [(0.0, "initial"), (0.125, "reach"), (0.25, "lift"), (1.0, "stacked"), (1.25, "released")]
COLOURS = {"sparse-imitation": "tab:blue", "sparse": "tab:orange"}


def read_jsonl(path):
    rows = []
    if not os.path.exists(path):
        return rows
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                # A line cut short by a process stopped mid-write.
                pass
    return rows


def read_eval_times(path):
    """[(wall_s, lines)] in increasing order."""
    out = []
    if not os.path.exists(path):
        return out
    with open(path) as f:
        next(f, None)
        for line in f:
            parts = line.split("\t")
            if len(parts) >= 2:
                try:
                    out.append((float(parts[0]), int(parts[1])))
                except ValueError:
                    pass
    return out


def episode_wall_times(n_episodes, samples, episodes):
    """Wall second at which each evaluation episode was first seen written.

    Falls back to the running sum of the episodes' own durations when the
    sampler did not see a line (for example a run directory made by hand)."""
    times = []
    j = 0
    for i in range(n_episodes):
        while j < len(samples) and samples[j][1] < i + 1:
            j += 1
        if j < len(samples):
            times.append(samples[j][0])
        else:
            times.append(None)
    if any(t is None for t in times):
        acc = 0.0
        for i, e in enumerate(episodes):
            acc += float(e.get("time_s", 0.0))
            if times[i] is None:
                times[i] = acc
    return times


def running_mean(values, window):
    out = []
    for i in range(len(values)):
        lo = max(0, i - window + 1)
        chunk = values[lo : i + 1]
        out.append(sum(chunk) / len(chunk))
    return out


def finite(x):
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


def load_variant(name, run_dir, last_k):
    episodes = read_jsonl(os.path.join(run_dir, "eval.jsonl"))
    metrics = read_jsonl(os.path.join(run_dir, "metrics.jsonl"))
    summary = {}
    sp = os.path.join(run_dir, "summary.json")
    if os.path.exists(sp):
        with open(sp) as f:
            summary = json.load(f)
    samples = read_eval_times(os.path.join(run_dir, "eval_times.tsv"))
    wall = episode_wall_times(len(episodes), samples, episodes)
    stages = [float(e.get("dense_stage", 0.0)) for e in episodes]
    success = [1.0 if e.get("success") else 0.0 for e in episodes]
    ever = [1.0 if e.get("ever_success") else 0.0 for e in episodes]
    tail = episodes[-last_k:] if last_k > 0 else episodes
    tail_stages = [float(e.get("dense_stage", 0.0)) for e in tail]
    learner_steps = summary.get("learner_steps")
    if learner_steps is None and metrics:
        learner_steps = metrics[-1].get("step")
    final = {
        "run_dir": run_dir,
        "learner_steps": learner_steps,
        "actor_steps": summary.get("actor_steps"),
        "duration_s": summary.get("duration_s"),
        "learner_steps_per_s": summary.get("learner_steps_per_s"),
        "env_steps_per_s": summary.get("env_steps_per_s"),
        "eval_episodes": len(episodes),
        "eval_env_steps": summary.get("eval_env_steps"),
        "last_episodes": len(tail),
        "last_param_version": tail[-1].get("param_version") if tail else None,
        "last_mean_dense_stage": sum(tail_stages) / len(tail_stages) if tail else None,
        "last_max_dense_stage": max(tail_stages) if tail else None,
        "last_success_rate": sum(1.0 for e in tail if e.get("success")) / len(tail) if tail else None,
        "success_rate": sum(success) / len(success) if success else None,
        "ever_success_rate": sum(ever) / len(ever) if ever else None,
        "max_dense_stage": max(stages) if stages else None,
        "stage_counts": {label: sum(1 for s in stages if abs(s - v) < 1e-6) for v, label in STAGES},
    }
    if metrics:
        m_tail = metrics[-min(len(metrics), 100) :]

        def mean_of(key):
            vals = [m[key] for m in m_tail if finite(m.get(key))]
            return sum(vals) / len(vals) if vals else None

        final["last100_critic_loss"] = mean_of("critic_loss")
        final["last100_mean_q"] = mean_of("mean_q")
        if name != "sparse" and name != "dense":
            final["last100_d_accuracy_agent"] = mean_of("d_accuracy_agent")
            final["last100_d_accuracy_expert"] = mean_of("d_accuracy_expert")
            final["last100_mean_imitation_reward"] = mean_of("mean_imitation_reward")
    return {
        "name": name,
        "dir": run_dir,
        "episodes": episodes,
        "wall_min": [t / 60.0 for t in wall],
        "stages": stages,
        "success": success,
        "metrics": metrics,
        "final": final,
    }


def stage_axis(ax):
    ax.set_yticks([v for v, _ in STAGES])
    ax.set_yticklabels([f"{v:g} {label}" for v, label in STAGES], fontsize=8)
    ax.set_ylim(-0.08, 1.35)
    ax.grid(True, alpha=0.3)


def plot_eval(variants, path, title):
    fig, axes = plt.subplots(1, 3, figsize=(17, 4.8))
    window = 10
    for v in variants:
        c = COLOURS.get(v["name"])
        n = len(v["stages"])
        if n == 0:
            continue
        steps = [e.get("param_version", 0) for e in v["episodes"]]
        axes[0].scatter(v["wall_min"], v["stages"], s=14, alpha=0.45, color=c)
        axes[0].plot(v["wall_min"], running_mean(v["stages"], window), color=c, lw=2,
                     label=f"{v['name']} (n={n}; line: mean of last {window})")
        axes[1].scatter(steps, v["stages"], s=14, alpha=0.45, color=c)
        axes[1].plot(steps, running_mean(v["stages"], window), color=c, lw=2, label=v["name"])
        axes[2].plot(v["wall_min"], running_mean(v["success"], window), color=c, lw=2,
                     label=v["name"])
    axes[0].set_xlabel("wall time (minutes since the run started)")
    axes[0].set_ylabel("dense stage reached in the episode")
    axes[0].set_title("evaluation: dense stage reached per episode")
    stage_axis(axes[0])
    axes[1].set_xlabel("learner steps (parameter version evaluated)")
    axes[1].set_title("evaluation: dense stage vs learner steps")
    stage_axis(axes[1])
    axes[2].set_xlabel("wall time (minutes)")
    axes[2].set_ylabel(f"success rate (running mean over {window} episodes)")
    axes[2].set_title("evaluation: success (stacked and released)")
    axes[2].set_ylim(-0.05, 1.05)
    axes[2].grid(True, alpha=0.3)
    for ax in axes:
        handles, _ = ax.get_legend_handles_labels()
        if handles:
            ax.legend(fontsize=8, loc="upper left")
        else:
            ax.text(0.5, 0.5, "no evaluation episodes", ha="center", va="center",
                    transform=ax.transAxes)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def smooth_series(metrics, key, window=25):
    xs = [m["step"] for m in metrics if finite(m.get(key)) and "step" in m]
    ys = [m[key] for m in metrics if finite(m.get(key)) and "step" in m]
    return xs, ys, running_mean(ys, window)


def plot_learner(variants, path, title):
    fig, axes = plt.subplots(1, 3, figsize=(17, 4.8))
    for v in variants:
        c = COLOURS.get(v["name"])
        m = v["metrics"]
        if not m:
            continue
        xs, ys, sm = smooth_series(m, "critic_loss")
        axes[0].plot(xs, ys, color=c, alpha=0.25, lw=0.8)
        axes[0].plot(xs, sm, color=c, lw=2, label=v["name"])
        if v["name"] in ("sparse", "dense"):
            continue
        xs, _, sm = smooth_series(m, "d_accuracy_agent")
        axes[1].plot(xs, sm, color=c, lw=2, label=f"{v['name']}: on agent (replay) frames")
        xs, _, sm = smooth_series(m, "d_accuracy_expert")
        axes[1].plot(xs, sm, color=c, lw=2, ls="--", label=f"{v['name']}: on expert frames")
        xs, ys, sm = smooth_series(m, "mean_imitation_reward")
        axes[2].plot(xs, ys, color=c, alpha=0.25, lw=0.8)
        axes[2].plot(xs, sm, color=c, lw=2, label=f"{v['name']}: mean D(s') on the batch")
    axes[0].set_xlabel("learner steps")
    axes[0].set_ylabel("critic loss (cross-entropy; running mean of 25)")
    axes[0].set_title("critic loss")
    axes[1].set_xlabel("learner steps")
    axes[1].set_ylabel("D accuracy (running mean of 25)")
    axes[1].set_ylim(-0.05, 1.05)
    axes[1].set_title("discriminator accuracy")
    axes[2].set_xlabel("learner steps")
    axes[2].set_ylabel("mean imitation reward D(s')")
    axes[2].set_ylim(-0.05, 1.05)
    axes[2].set_title("mean imitation reward")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        handles, _ = ax.get_legend_handles_labels()
        if handles:
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no learner metrics", ha="center", va="center",
                    transform=ax.transAxes)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def walker_rounds(v):
    """Evaluation rounds: consecutive episodes on one parameter version."""
    rounds = []
    for e, t in zip(v["episodes"], v["wall_min"]):
        version = e.get("param_version", 0)
        if not rounds or rounds[-1]["param_version"] != version:
            rounds.append({"param_version": version, "returns": [], "velocities": [],
                           "success": [], "wall_min": t})
        r = rounds[-1]
        r["returns"].append(float(e.get("dense_return", 0.0)))
        if finite(e.get("mean_velocity")):
            r["velocities"].append(float(e["mean_velocity"]))
        r["success"].append(1.0 if e.get("success") else 0.0)
        r["wall_min"] = t  # the round's last episode
    for r in rounds:
        r["n"] = len(r["returns"])
        r["mean_return"] = sum(r["returns"]) / r["n"]
        r["mean_velocity"] = (sum(r["velocities"]) / len(r["velocities"])
                              if r["velocities"] else None)
        r["success_rate"] = sum(r["success"]) / r["n"]
    return rounds


def walker_main(args, name, run_dir):
    v = load_variant(name, run_dir, 0)
    rounds = walker_rounds(v)
    target = args.target_speed
    # "Reaches the target velocity": a round whose mean velocity (over
    # whole episodes, the start from rest included) is at or above the
    # target; and, less strict, a round in which most episodes end at or
    # above the target while standing (the walker's success predicate).
    reached = next((r for r in rounds
                    if r["mean_velocity"] is not None and r["mean_velocity"] >= target), None)
    most_succeed = next((r for r in rounds if r["success_rate"] > 0.5), None)
    last = rounds[-args.last_rounds:] if rounds else []
    last_vel = [x for r in last for x in r["velocities"]]
    f = v["final"]
    episode_steps = max((e.get("steps", 0) for e in v["episodes"]), default=0)
    final = {
        "learner_steps": f["learner_steps"],
        "actor_steps": f["actor_steps"],
        "duration_s": f["duration_s"],
        "learner_steps_per_s": f["learner_steps_per_s"],
        "env_steps_per_s": f["env_steps_per_s"],
        "eval_episodes": len(v["episodes"]),
        "eval_rounds": len(rounds),
        "eval_episode_steps": episode_steps,
        "target_speed": target,
        "best_round_mean_return": max((r["mean_return"] for r in rounds), default=None),
        "best_episode_return": max((float(e.get("dense_return", 0.0)) for e in v["episodes"]),
                                   default=None),
        "final_round_mean_return": rounds[-1]["mean_return"] if rounds else None,
        "final_round_param_version": rounds[-1]["param_version"] if rounds else None,
        "last_rounds": len(last),
        "last_rounds_mean_return": (sum(r["mean_return"] for r in last) / len(last)
                                    if last else None),
        "last_rounds_mean_velocity": sum(last_vel) / len(last_vel) if last_vel else None,
        "last_rounds_success_rate": (sum(x for r in last for x in r["success"])
                                     / sum(r["n"] for r in last) if last else None),
        "best_round_mean_velocity": max((r["mean_velocity"] for r in rounds
                                         if r["mean_velocity"] is not None), default=None),
        "minutes_to_target_velocity": reached["wall_min"] if reached else None,
        "learner_steps_to_target_velocity": reached["param_version"] if reached else None,
        "minutes_to_most_episodes_ending_at_target": (most_succeed["wall_min"]
                                                      if most_succeed else None),
        "learner_steps_to_most_episodes_ending_at_target": (most_succeed["param_version"]
                                                            if most_succeed else None),
        "last100_critic_loss": f.get("last100_critic_loss"),
        "last100_mean_q": f.get("last100_mean_q"),
    }

    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    c = "tab:green"
    if rounds:
        wall = [r["wall_min"] for r in rounds]
        steps = [r["param_version"] for r in rounds]
        ret = [r["mean_return"] for r in rounds]
        vel = [r["mean_velocity"] if r["mean_velocity"] is not None else float("nan")
               for r in rounds]
        ep_wall = v["wall_min"]
        ep_ret = [float(e.get("dense_return", 0.0)) for e in v["episodes"]]
        ep_vel = [float(e["mean_velocity"]) if finite(e.get("mean_velocity")) else float("nan")
                  for e in v["episodes"]]
        axes[0][0].scatter(ep_wall, ep_ret, s=8, alpha=0.3, color=c, label="episodes")
        axes[0][0].plot(wall, ret, color=c, lw=2, label="round mean")
        axes[0][1].scatter(ep_wall, ep_vel, s=8, alpha=0.3, color="tab:blue", label="episodes")
        axes[0][1].plot(wall, vel, color="tab:blue", lw=2, label="round mean")
        axes[1][0].plot(steps, ret, color=c, lw=2, label="return (round mean)")
        ax2 = axes[1][0].twinx()
        ax2.plot(steps, vel, color="tab:blue", lw=1.5, label="velocity (round mean)")
        ax2.axhline(target, color="tab:red", ls="--", lw=1)
        ax2.set_ylabel("mean forward velocity (m/s)", color="tab:blue")
        if reached:
            for ax in (axes[0][0], axes[0][1]):
                ax.axvline(reached["wall_min"], color="tab:red", ls=":", lw=1)
    axes[0][1].axhline(target, color="tab:red", ls="--", lw=1, label=f"target {target:g} m/s")
    axes[0][0].set_xlabel("wall-clock minutes since the run started")
    axes[0][0].set_ylabel(f"evaluation return ({episode_steps} steps, no noise; max {episode_steps})")
    axes[0][0].set_title("evaluation return")
    axes[0][1].set_xlabel("wall-clock minutes since the run started")
    axes[0][1].set_ylabel("torso's mean forward velocity in the episode (m/s)")
    axes[0][1].set_title("evaluation velocity")
    axes[1][0].set_xlabel("learner steps (parameter version evaluated)")
    axes[1][0].set_ylabel("evaluation return (round mean)", color=c)
    axes[1][0].set_title("against learner steps")
    m = v["metrics"]
    if m:
        xs, ys, sm = smooth_series(m, "critic_loss", 200)
        axes[1][1].plot(xs, sm, color="tab:purple", lw=1.5, label="critic loss (mean of 200)")
        axes[1][1].set_ylabel("critic loss (cross-entropy)", color="tab:purple")
        axq = axes[1][1].twinx()
        xs, ys, sm = smooth_series(m, "mean_q", 200)
        axq.plot(xs, sm, color="tab:orange", lw=1.5)
        axq.set_ylabel("mean Q(s, pi(s)) on the batch", color="tab:orange")
    axes[1][1].set_xlabel("learner steps")
    axes[1][1].set_title("learner")
    for row in axes:
        for ax in row:
            ax.grid(True, alpha=0.3)
            handles, _ = ax.get_legend_handles_labels()
            if handles:
                ax.legend(fontsize=8, loc="upper left")
    mins = f"{args.minutes:g} min" if args.minutes is not None else ""
    # What the agent saw, from the run's own config.
    run_config = os.path.join(v["dir"], "config.toml") if "dir" in v else None
    observation = "state"
    if run_config and os.path.exists(run_config):
        if re.search(r'^\s*observation\s*=\s*"pixels"', open(run_config).read(), re.M):
            observation = "pixels"
    seen = "64x64 video" if observation == "pixels" else "proprioceptive state"
    title = (f"Walker from {seen} (D4PG, {args.config}, target "
             f"{target:g} m/s), {mins}")
    if args.commit:
        title += f", commit {args.commit}"
    if args.load:
        title += f", load at the end {args.load}"
    reached_text = (f"round mean velocity reached the target at {reached['wall_min']:.1f} min"
                    if reached else "round mean velocity never reached the target")
    reached_text += (f"; most episodes end at the target from {most_succeed['wall_min']:.1f} min"
                     if most_succeed else "; no round with most episodes ending at the target")
    fig.suptitle(f"{title}\n{final['learner_steps']} learner steps, {final['actor_steps']} "
                 f"actor steps; {reached_text}", fontsize=10)
    fig.tight_layout()
    png = os.path.join(args.out, "walker.png")
    fig.savefig(png, dpi=100)
    plt.close(fig)

    result = {
        "benchmark": "learning-curves --walker",
        "task": f"walker ({observation})",
        "config": args.config,
        "minutes": args.minutes,
        "commit": args.commit,
        "load_at_end": args.load,
        "png": png,
        "final": final,
        "rounds": [{"param_version": r["param_version"], "wall_min": round(r["wall_min"], 2),
                    "episodes": r["n"], "mean_return": round(r["mean_return"], 2),
                    "mean_velocity": (round(r["mean_velocity"], 3)
                                      if r["mean_velocity"] is not None else None),
                    "success_rate": r["success_rate"]} for r in rounds],
    }
    with open(os.path.join(args.out, "walker.json"), "w") as fh:
        json.dump(result, fh, indent=2)
        fh.write("\n")
    print(json.dumps({"benchmark": result["benchmark"], "final": final}, separators=(",", ":")))
    return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--walker", action="store_true",
                    help="the walker from state: one run, DIR/walker.png and DIR/walker.json")
    ap.add_argument("--target-speed", type=float, default=None,
                    help="--walker: env.target_speed of the run (m/s)")
    ap.add_argument("--last-rounds", type=int, default=3,
                    help="--walker: final figures over the last R evaluation rounds (default 3)")
    ap.add_argument("--load", default=None, help="load average to note in the title")
    ap.add_argument("--out", required=True)
    ap.add_argument("--minutes", type=float, default=None, help="wall time of each run (for the title)")
    ap.add_argument("--last", type=int, default=10,
                    help="final figures over the last K evaluation episodes (default 10: one round of eval.episodes)")
    ap.add_argument("--commit", default=None)
    ap.add_argument("--config", default="configs/walker.toml", help="the runs' config (for the title)")
    ap.add_argument("runs", nargs="+", metavar="NAME=RUN_DIR")
    args = ap.parse_args()

    if args.walker:
        if args.target_speed is None or len(args.runs) != 1:
            ap.error("--walker needs --target-speed and exactly one NAME=RUN_DIR")
        if "=" not in args.runs[0]:
            ap.error(f"expected NAME=RUN_DIR, got `{args.runs[0]}`")
        os.makedirs(args.out, exist_ok=True)
        name, run_dir = args.runs[0].split("=", 1)
        return walker_main(args, name, run_dir)

    variants = []
    for spec in args.runs:
        if "=" not in spec:
            ap.error(f"expected NAME=RUN_DIR, got `{spec}`")
        name, run_dir = spec.split("=", 1)
        variants.append(load_variant(name, run_dir, args.last))

    os.makedirs(args.out, exist_ok=True)
    mins = f"{args.minutes:g} min each" if args.minutes is not None else ""
    title = (f"Jaco stacking from 64x64 pixels (configs/cpu.toml): "
             f"{' vs '.join(v['name'] for v in variants)}, {mins}")
    if args.commit:
        title += f", commit {args.commit}"
    eval_png = os.path.join(args.out, "curves_eval.png")
    learner_png = os.path.join(args.out, "curves_learner.png")
    plot_eval(variants, eval_png, title)
    plot_learner(variants, learner_png, title)

    result = {
        "benchmark": "learning-curves",
        "task": "stack (pixels)",
        "minutes_per_variant": args.minutes,
        "last_k_episodes": args.last,
        "commit": args.commit,
        "pngs": [eval_png, learner_png],
        "variants": {v["name"]: v["final"] for v in variants},
    }
    with open(os.path.join(args.out, "curves.json"), "w") as f:
        json.dump(result, f, indent=2)
        f.write("\n")
    print(json.dumps(result, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
