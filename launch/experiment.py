#!/usr/bin/env python3
"""The experiment runner behind launch/experiment.sh (see its header for usage).

An experiment file (TOML) names a base config, the arms (key overrides in
the syntax of `learner config-set`), the seeds and a budget per run. Runs go
one after another through launch/local.sh, each in DIR/<arm>/seed-<k>/ (an
ordinary run directory), and are resumable across sittings: a finished run
(result.json present) is skipped; an interrupted one resumes from its
checkpoint (the learner does that by itself when RUN_DIR/checkpoint holds
one) with what is left of its wall-time cap. A finished run's final
checkpoint is evaluated by `actor eval` over `eval_episodes` episodes on
evaluation seeds (never a training seed), and so is the other checkpoint
the learner kept (`kept`, pooled with the final one: one checkpoint alone
is a noisy score of where a run ended). After every run DIR/results.json
and DIR/results.png are rewritten, so results can be committed as they come.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

try:
    import tomllib
except ImportError:  # Python < 3.11
    sys.exit("experiment.sh: needs Python 3.11 or newer (tomllib), found " + sys.version.split()[0])

REPO = Path(__file__).resolve().parent.parent
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
EXPERIMENT_KEYS = {
    "name": str,
    "description": str,
    "plan": str,
    "base": str,
    "seeds": list,
    "learner_steps": int,
    "max_minutes": (int, float),
    "eval_episodes": int,
    "eval_seed": int,
    "actors": int,
    "overrides": list,
    "baselines": list,
}
ARM_KEYS = {"name": str, "overrides": list, "seeds": list, "description": str}
BINARIES = ("actor", "learner", "replay-server")
# A run whose wall cap has less than this left counts as finished.
MIN_SITTING_S = 10.0


class ExperimentError(Exception):
    pass


def log(msg: str) -> None:
    print(f"[experiment.sh {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def load1() -> float:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except OSError:
        return float("nan")


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "unknown"


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_json(path: Path, value) -> None:
    """Write through a temporary file, so a crash never leaves half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(value, indent=2) + "\n")
    os.replace(tmp, path)


def check_table(table: dict, allowed: dict, where: str) -> None:
    for key, value in table.items():
        if key not in allowed:
            raise ExperimentError(f"{where}: unknown key `{key}` (known: {', '.join(sorted(allowed))})")
        if not isinstance(value, allowed[key]) or isinstance(value, bool):
            raise ExperimentError(f"{where}: `{key}` has the wrong type ({type(value).__name__})")


def check_overrides(values: list, where: str) -> list[str]:
    for v in values:
        if not isinstance(v, str) or "=" not in v:
            raise ExperimentError(f"{where}: override {v!r} is not a `section.key=TOML-value` string")
    return list(values)


def check_baselines(values: list, where: str) -> list[dict]:
    """`baselines = ["NAME=PATH", ...]`: reference lines for the figure, each an
    `actor eval --json` result (PATH relative to the repository), such as the
    behaviour-cloning policy's final evaluation. Read when the experiment is
    loaded, so a missing or malformed file stops the runner before any run."""
    out = []
    for v in values:
        if not isinstance(v, str) or "=" not in v:
            raise ExperimentError(f"{where}: baseline {v!r} is not a `NAME=PATH` string "
                                  "(PATH: an `actor eval --json` result)")
        name, file = v.split("=", 1)
        if not NAME_RE.match(name):
            raise ExperimentError(f"{where}: baseline name `{name}` may hold only letters, digits, _ . -")
        if any(b["name"] == name for b in out):
            raise ExperimentError(f"{where}: two baselines are named `{name}`")
        try:
            r = json.loads((REPO / file).read_text())
        except OSError as e:
            raise ExperimentError(f"{where}: baseline `{name}`: cannot read {file}: {e.strerror}") from e
        except ValueError as e:
            raise ExperimentError(f"{where}: baseline `{name}`: {file} is not JSON: {e}") from e
        if not isinstance(r, dict) or not isinstance(r.get("episodes"), int):
            raise ExperimentError(f"{where}: baseline `{name}`: {file} is not an `actor eval --json` "
                                  "result (no whole `episodes`)")
        entry = {"name": name, "file": file}
        for key in ("episodes", "seed", "success_rate", "mean_dense_stage", "mean_return", "mean_velocity",
                    "checkpoint", "learner_step"):
            entry[key] = r.get(key)
        out.append(entry)
    return out


def check_seeds(values: list, where: str) -> list[int]:
    if not values or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in values):
        raise ExperimentError(f"{where}: `seeds` must be a non-empty list of whole numbers")
    if len(set(values)) != len(values):
        raise ExperimentError(f"{where}: `seeds` repeats a seed")
    return list(values)


def load_experiment(path: Path) -> dict:
    try:
        doc = tomllib.loads(path.read_text())
    except OSError as e:
        raise ExperimentError(f"cannot read experiment file {path}: {e.strerror}") from e
    except tomllib.TOMLDecodeError as e:
        raise ExperimentError(f"{path}: not valid TOML: {e}") from e
    for key in doc:
        if key not in ("experiment", "arm"):
            raise ExperimentError(f"{path}: unknown table `{key}` (expected [experiment] and [[arm]])")
    exp = doc.get("experiment")
    if not isinstance(exp, dict):
        raise ExperimentError(f"{path}: no [experiment] table")
    check_table(exp, EXPERIMENT_KEYS, f"{path}: [experiment]")
    for key in ("name", "base", "learner_steps"):
        if key not in exp:
            raise ExperimentError(f"{path}: [experiment] needs `{key}`")
    if not NAME_RE.match(exp["name"]):
        raise ExperimentError(f"{path}: [experiment] name `{exp['name']}` may hold only letters, digits, _ . -")
    if exp["learner_steps"] <= 0:
        raise ExperimentError(f"{path}: [experiment] learner_steps must be positive")
    e = {
        "file": path,
        "name": exp["name"],
        "description": exp.get("description", ""),
        "plan": exp.get("plan", ""),
        "base": exp["base"],
        "seeds": check_seeds(exp.get("seeds", [0]), f"{path}: [experiment]"),
        "learner_steps": exp["learner_steps"],
        "max_minutes": float(exp.get("max_minutes", 60.0)),
        "eval_episodes": exp.get("eval_episodes", 50),
        "eval_seed": exp.get("eval_seed", 20261216),
        "actors": exp.get("actors"),
        "overrides": check_overrides(exp.get("overrides", []), f"{path}: [experiment]"),
        "baselines": check_baselines(exp.get("baselines", []), f"{path}: [experiment]"),
    }
    if e["max_minutes"] <= 0:
        raise ExperimentError(f"{path}: [experiment] max_minutes must be positive")
    if e["eval_episodes"] <= 0:
        raise ExperimentError(f"{path}: [experiment] eval_episodes must be positive")
    if not (REPO / e["base"]).is_file():
        raise ExperimentError(f"{path}: [experiment] base config `{e['base']}` not found")
    arms = doc.get("arm")
    if not isinstance(arms, list) or not arms:
        raise ExperimentError(f"{path}: no [[arm]] tables")
    e["arms"] = []
    for i, arm in enumerate(arms):
        where = f"{path}: arm {i + 1}"
        check_table(arm, ARM_KEYS, where)
        name = arm.get("name")
        if not name or not NAME_RE.match(name):
            raise ExperimentError(f"{where}: needs a `name` of letters, digits, _ . -")
        where = f"{path}: arm `{name}`"
        if any(a["name"] == name for a in e["arms"]):
            raise ExperimentError(f"{where}: two arms have this name")
        e["arms"].append(
            {
                "name": name,
                "description": arm.get("description", ""),
                "overrides": check_overrides(arm.get("overrides", []), where),
                "seeds": check_seeds(arm["seeds"], where) if "seeds" in arm else e["seeds"],
            }
        )
    return e


class Runner:
    def __init__(self, exp: dict, out: Path, bin_dir: Path, publish_to: Path | None = None):
        self.publish_to = publish_to
        self.exp = exp
        self.out = out
        self.bin = bin_dir
        self.child: subprocess.Popen | None = None
        self.stop = False
        self.commit = git("rev-parse", "--short", "HEAD") or "unknown"
        if git("status", "--porcelain", "--untracked-files=no"):
            self.commit += "+modified"

    # ------------------------------------------------------------ configs
    def run_config(self, arm: dict, seed: int, out: Path) -> None:
        """`learner config-set` of the base with the experiment's, the arm's and the seed's overrides."""
        assignments = self.exp["overrides"] + arm["overrides"] + [f"run.seed={seed}"]
        r = self.config_set(REPO / self.exp["base"], out, assignments)
        if r.returncode != 0:
            msg = r.stderr.strip().removeprefix("learner: error: ")
            raise ExperimentError(f"{self.exp['file']}: arm `{arm['name']}`: {msg}")

    def config_set(self, config: Path, out: Path, assignments: list[str]) -> subprocess.CompletedProcess:
        """`learner config-set --config CONFIG --out OUT ASSIGNMENTS...`, its output captured."""
        return subprocess.run(
            [str(self.bin / "learner"), "config-set", "--config", str(config), "--out", str(out), *assignments],
            capture_output=True,
            text=True,
            cwd=REPO,
        )

    def same_config(self, old: Path, fresh: Path) -> bool:
        """Whether `old` (a run's config.toml, perhaps written by an older build) says what `fresh` says:
        `old` read and written again by this build's `learner config-set` (keys this build added take
        their defaults) is the same text."""
        if old.read_text() == fresh.read_text():
            return True
        again = old.with_name(".config.again.toml")
        r = self.config_set(old, again, [])
        same = r.returncode == 0 and again.read_text() == fresh.read_text()
        again.unlink(missing_ok=True)
        if same:
            log(f"  {old}: written again by this build (only keys it adds, at their defaults, differ)")
        return same

    def config_get(self, config: Path, *keys: str) -> list[str]:
        r = subprocess.run(
            [str(self.bin / "learner"), "config-get", "--config", str(config), *keys],
            capture_output=True,
            text=True,
            cwd=REPO,
        )
        if r.returncode != 0:
            raise ExperimentError(r.stderr.strip())
        return r.stdout.splitlines()

    def validate(self) -> None:
        """Every arm's config, before anything runs: a typo fails in seconds, not after hours."""
        tmp = self.out / ".check.toml"
        for arm in self.exp["arms"]:
            self.run_config(arm, arm["seeds"][0], tmp)
            self.config_get(tmp, "run.seed")
        tmp.unlink(missing_ok=True)

    # ------------------------------------------------------------ runs
    def run_dir(self, arm: dict, seed: int) -> Path:
        return self.out / arm["name"] / f"seed-{seed}"

    def run_all(self, only: set[str] | None, seeds: set[int] | None = None) -> int:
        # Seed-major: the first seed of every arm, then the second, so that
        # an experiment cut short still compares every arm.
        arms = [a for a in self.exp["arms"] if only is None or a["name"] in only]
        if self.publish_to is not None:
            self.adopt_published(self.publish_to)
        todo = [(a, a["seeds"][k]) for k in range(max(len(a["seeds"]) for a in arms)) for a in arms if k < len(a["seeds"])]
        todo = [(a, s) for a, s in todo if seeds is None or s in seeds]
        n_done = sum((self.run_dir(a, s) / "result.json").exists() for a, s in todo)
        log(
            f"experiment {self.exp['name']}: {len(todo)} runs ({n_done} finished before), "
            f"budget {self.exp['learner_steps']} learner steps or {self.exp['max_minutes']:g} min each, "
            f"commit {self.commit}, load {loadavg()}"
        )
        for i, (arm, seed) in enumerate(todo):
            if self.stop:
                break
            d = self.run_dir(arm, seed)
            if (d / "result.json").exists():
                log(f"[{i + 1}/{len(todo)}] {arm['name']} seed {seed}: finished before, skipped")
                res = read_json(d / "result.json")
                if res is not None and "kept" not in res and kept_checkpoints(d / "checkpoint"):
                    # Finished by a runner older than the kept-checkpoint scoring:
                    # score them now, once (the checkpoints are still here).
                    kept = self.score_kept(d)
                    if kept:
                        write_json(d / "result.json", {**res, **kept})
                continue
            log(f"[{i + 1}/{len(todo)}] {arm['name']} seed {seed}: {d}")
            status = self.run_one(arm, seed, d)
            self.write_results()
            if self.publish_to is not None:
                self.publish(self.publish_to)
            if status != 0:
                return status
        self.write_results()
        if self.publish_to is not None:
            # Also when every run had finished before (a re-publish).
            self.publish(self.publish_to)
        if self.stop:
            log("interrupted: start the same command again to resume")
            return 130
        log(f"done: {self.out / 'results.json'}")
        return 0

    def run_one(self, arm: dict, seed: int, d: Path) -> int:
        d.mkdir(parents=True, exist_ok=True)
        config = d / "config.toml"
        fresh = d / ".config.new.toml"
        self.run_config(arm, seed, fresh)
        if config.exists() and not self.same_config(config, fresh):
            fresh.unlink()
            raise ExperimentError(
                f"{d}: its config.toml differs from what {self.exp['file']} now gives for arm "
                f"`{arm['name']}` seed {seed}; remove the run directory to start it again"
            )
        os.replace(fresh, config)
        sittings_path = d / "sittings.json"
        sittings = read_json(sittings_path) or []
        # A sitting the runner could not close (it was killed): its wall time
        # is what the learner's stats file last recorded.
        for s in sittings:
            if s.get("end_unix") is None:
                st = read_json(d / "learner.stats.json") or {}
                s["end_unix"] = s["start_unix"] + float(st.get("uptime_s", 0.0))
                s["wall_s"] = s["end_unix"] - s["start_unix"]
                s["reason"] = "runner killed; wall time from learner.stats.json"
        write_json(sittings_path, sittings)
        budget = self.exp["learner_steps"]
        cap_s = self.exp["max_minutes"] * 60.0
        wall_spent = sum(s["wall_s"] for s in sittings)
        steps = learner_steps(d)
        if steps < budget and cap_s - wall_spent >= MIN_SITTING_S:
            status = self.sitting(d, config, sittings, steps, cap_s - wall_spent)
            if status != 0 or self.stop:
                return status
        return self.finish(arm, seed, d, sittings)

    def sitting(self, d: Path, config: Path, sittings: list, steps: int, left_s: float) -> int:
        run_id = f"exp-{os.getpid()}-{len(sittings)}"
        resumed = steps > 0 or (d / "checkpoint").exists()
        log(
            f"  {'resuming at learner step ' + str(steps) if resumed else 'starting'}: "
            f"until {self.exp['learner_steps']} steps or {left_s / 60:.1f} more minutes; load {loadavg()}"
        )
        # local.sh restores the replay table from the snapshot its replay
        # server wrote at the end of the last sitting (a snapshot it cannot
        # restore stops the sitting with the replay server's error).
        replay_restored = resumed and (d / "replay.snapshot").exists()
        if resumed and not replay_restored:
            log("  no replay snapshot: the replay table starts empty and the resumed run refills it first")
        elif resumed:
            log("  the replay table is restored from replay.snapshot")
        s = {
            "commit": self.commit,
            "start_unix": time.time(),
            "end_unix": None,
            "wall_s": 0.0,
            "wall_before_s": sum(x["wall_s"] for x in sittings),
            "steps_before": steps,
            "resumed_at_step": None,
            "replay_restored": replay_restored,
            "load_start": loadavg(),
            "load1_samples": [],
            # Sittings of one run may land on different machines (a fresh
            # checkout resumes a published run): say which CPU each had.
            "cpu_model": cpu_model(),
        }
        sittings.append(s)
        write_json(d / "sittings.json", sittings)
        cmd = [
            str(self.out / ".frozen/launch/local.sh"),
            "--config",
            str(config),
            "--run-dir",
            str(d),
            "--run-id",
            run_id,
            "--learner-steps",
            str(self.exp["learner_steps"]),
            "--minutes",
            f"{left_s / 60.0:.4f}",
            "--no-build",
        ]
        if self.exp["actors"] is not None:
            cmd += ["--actors", str(self.exp["actors"])]
        env = {k: v for k, v in os.environ.items() if k != "CARGO_TARGET_DIR"}
        with open(d / "local.log", "a") as logf:
            self.child = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=logf, stderr=subprocess.STDOUT)
            last_report = time.time()
            last_sample = 0.0
            while self.child.poll() is None:
                time.sleep(1.0)
                now = time.time()
                if now - last_sample >= 30.0:
                    s["load1_samples"].append(round(load1(), 2))
                    last_sample = now
                if now - last_report >= 60.0:
                    last_report = now
                    log(f"  {progress(d, s, self.exp['learner_steps'])}")
            status = self.child.returncode
            self.child = None
        s["end_unix"] = time.time()
        s["wall_s"] = s["end_unix"] - s["start_unix"]
        s["load_end"] = loadavg()
        s["exit_status"] = status
        st = read_json(d / "learner.stats.json") or {}
        s["resumed_at_step"] = st.get("resumed_from_step") if resumed else None
        s["steps_after"] = learner_steps(d)
        s["math_backend"] = math_backend(d / "learner.log")
        tail = (d / "local.log").read_text().splitlines()[-1:] if (d / "local.log").exists() else []
        s["reason"] = tail[0] if tail else ""
        write_json(d / "sittings.json", sittings)
        log(f"  sitting ended after {s['wall_s'] / 60:.1f} min at learner step {s['steps_after']} ({s['reason']})")
        if self.stop:
            return 130
        if status != 0:
            log(f"  local.sh exited with status {status}: see {d / 'local.log'}")
            return 1
        return 0

    def finish(self, arm: dict, seed: int, d: Path, sittings: list) -> int:
        ckpt = d / "checkpoint"
        if not ckpt.exists():
            log(f"  no checkpoint in {d}: nothing to evaluate")
            return 1
        n = self.exp["eval_episodes"]
        log(f"  final evaluation: actor eval, {n} episodes, seed {self.exp['eval_seed']}")
        t0 = time.time()
        final = self.eval_checkpoint(d, ckpt, "final_eval.log")
        if final is None:
            return 1
        write_json(d / "final_eval.json", final)
        # The policy-only checkpoint (encoder and policy, a few MB): what
        # `actor eval` needs, small enough to commit.
        r = subprocess.run(
            [str(self.bin / "actor"), "export-policy", "--checkpoint", str(ckpt), "--out", str(d / "policy")],
            capture_output=True,
            text=True,
            cwd=REPO,
        )
        if r.returncode != 0:
            log(f"  actor export-policy failed (status {r.returncode}): {r.stderr.strip()}")
            return 1
        shutil.copy2(d / "config.toml", d / "policy" / "config.toml")
        result = {
            "seed": seed,
            "learner_steps": learner_steps(d),
            "wall_s": round(sum(s["wall_s"] for s in sittings), 1),
            "final_episodes": final.get("episodes"),
            "final_success_rate": final.get("success_rate"),
            "final_mean_dense_stage": final.get("mean_dense_stage"),
            "final_mean_return": final.get("mean_return"),
            "final_mean_velocity": final.get("mean_velocity"),
            "final_eval_seed": self.exp["eval_seed"],
            "final_eval_s": round(time.time() - t0, 1),
            "sittings": len(sittings),
            "resumed_at_step": [s["resumed_at_step"] for s in sittings[1:]],
            "replay_restored": [s["replay_restored"] for s in sittings[1:]],
            "commits": sorted({s["commit"] for s in sittings}),
            "load": [s.get("load_start") for s in sittings] + [sittings[-1].get("load_end")] if sittings else [],
        }
        result.update(self.score_kept(d))
        write_json(d / "result.json", result)
        # The replay snapshot serves a resume only (and may be hundreds of MB).
        (d / "replay.snapshot").unlink(missing_ok=True)
        log(
            "  final: "
            + ", ".join(f"{k.removeprefix('final_')} {v:.3f}" for k, v in result.items() if k.startswith("final_m") and v is not None)
            + f", success {result['final_success_rate']}"
        )
        return 0

    def eval_checkpoint(self, d: Path, ckpt: Path, log_name: str) -> dict | None:
        """`actor eval` of one checkpoint over the experiment's evaluation episodes and seed."""
        r = subprocess.run(
            [str(self.bin / "actor"), "eval", "--config", str(d / "config.toml"), "--checkpoint", str(ckpt),
             "--episodes", str(self.exp["eval_episodes"]), "--seed", str(self.exp["eval_seed"]), "--json"],
            capture_output=True,
            text=True,
            cwd=REPO,
        )
        (d / log_name).write_text(r.stderr)
        if r.returncode != 0:
            log(f"  actor eval of {ckpt.name} failed (status {r.returncode}): see {d / log_name}")
            return None
        return json.loads(r.stdout.strip().splitlines()[-1])

    def score_kept(self, d: Path) -> dict:
        """Every checkpoint the run's learner kept (its last two, `checkpoint_every` steps apart),
        evaluated like the final one and pooled: a steadier end-of-run figure than one checkpoint.
        Empty where the checkpoints are gone (a run adopted from a published copy has its policy only)."""
        kept = []
        try:
            latest = (d / "checkpoint" / "LATEST").read_text().strip()
        except OSError:
            latest = None
        for ckpt in kept_checkpoints(d / "checkpoint"):
            # The newest is the one the final evaluation scored, on the same episodes.
            ev = read_json(d / "final_eval.json") if ckpt.name == latest else None
            if ev is None:
                log(f"  kept checkpoint {ckpt.name}: actor eval, {self.exp['eval_episodes']} episodes")
                ev = self.eval_checkpoint(d, ckpt, f"kept_eval_{step_of(ckpt.name)}.log")
            if ev is None:
                return {}
            kept.append({"learner_step": int(step_of(ckpt.name)), "episodes": ev.get("episodes"),
                         **{k: ev.get(k) for k in POOLED}})
        if not kept:
            return {}
        pooled = pool(kept)
        log("  kept checkpoints: " + ", ".join(f"step {k['learner_step']} {headline(k)}" for k in kept) + f"; pooled {headline(pooled)}")
        return {"kept": kept, **{"kept_" + k: v for k, v in pooled.items()}}

    # ------------------------------------------------------------ results
    def write_results(self) -> None:
        arms = []
        for arm in self.exp["arms"]:
            runs = []
            for seed in arm["seeds"]:
                d = self.run_dir(arm, seed)
                res = read_json(d / "result.json")
                if res is None:
                    runs.append({"seed": seed, "status": "started" if d.exists() else "pending",
                                 "learner_steps": learner_steps(d) if d.exists() else 0})
                    continue
                res["status"] = "finished"
                res["machines"] = machines(d)
                res["curve"] = curve(d)
                res["last_tenth"] = last_tenth(res["curve"], res["learner_steps"])
                runs.append(res)
            done = [r for r in runs if r["status"] == "finished"]
            entry = {"name": arm["name"], "description": arm["description"], "overrides": arm["overrides"], "runs": runs}
            for key in ("final_success_rate", "final_mean_dense_stage", "final_mean_return", "final_mean_velocity"):
                vals = [r[key] for r in done if r.get(key) is not None]
                entry["mean_" + key] = sum(vals) / len(vals) if vals else None
            for key in ("success_rate", "mean_dense_stage", "mean_return", "mean_velocity"):
                vals = [r["last_tenth"][key] for r in done if r["last_tenth"][key] is not None]
                entry["mean_last_tenth_" + key] = sum(vals) / len(vals) if vals else None
                # Over the seeds whose kept checkpoints were scored (see score_kept).
                vals = [r["kept_" + key] for r in done if r.get("kept_" + key) is not None]
                entry["mean_kept_" + key] = sum(vals) / len(vals) if vals else None
            entry["seeds_kept_scored"] = sum("kept" in r for r in done)
            entry["seeds_finished"] = len(done)
            arms.append(entry)
        base = REPO / self.exp["base"]
        results = {
            "experiment": self.exp["name"],
            "file": str(Path(self.exp["file"]).resolve().relative_to(REPO)) if Path(self.exp["file"]).resolve().is_relative_to(REPO) else str(self.exp["file"]),
            "description": self.exp["description"],
            "plan": self.exp["plan"],
            "base": self.exp["base"],
            "overrides": self.exp["overrides"],
            "budget": {"learner_steps": self.exp["learner_steps"], "max_minutes": self.exp["max_minutes"]},
            "eval_episodes": self.exp["eval_episodes"],
            "provenance": {
                "commit": self.commit,
                "config_sha256": hashlib.sha256(base.read_bytes()).hexdigest(),
                "experiment_sha256": hashlib.sha256(Path(self.exp["file"]).read_bytes()).hexdigest(),
                "cpu_model": cpu_model(),
                "cores": os.cpu_count(),
                "written_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            },
            "arms": arms,
            "baselines": self.exp["baselines"],
        }
        write_json(self.out / "results.json", results)
        plot = subprocess.run(
            [sys.executable, str(REPO / "launch/plot_experiment.py"), str(self.out / "results.json"), str(self.out / "results.png")],
            capture_output=True,
            text=True,
        )
        if plot.returncode != 0:
            log(f"  no PNG: {plot.stderr.strip().splitlines()[-1] if plot.stderr.strip() else 'plot failed'}")

    def adoptable(self, dest: Path, quiet: bool = False) -> list[tuple[dict, int, Path, str | None]]:
        """The runs published in DEST that `adopt_published` would copy back: those whose run
        directory is missing here, finished (result.json) or resumable (a checkpoint), with the
        config the experiment file now gives for their arm. Each is (arm, seed, published
        directory, None if finished else its checkpoint's step)."""
        found = []
        for arm in self.exp["arms"]:
            for seed in arm["seeds"]:
                d = self.run_dir(arm, seed)
                src = dest / arm["name"] / f"seed-{seed}"
                finished = (src / "result.json").is_file()
                resumable = (src / "checkpoint" / "LATEST").is_file()
                if d.exists() or not (finished or resumable) or not (src / "config.toml").is_file():
                    continue
                fresh = self.out / ".config.adopt.toml"
                self.run_config(arm, seed, fresh)
                same = self.same_config(src / "config.toml", fresh)
                fresh.unlink(missing_ok=True)
                if not same:
                    if not quiet:
                        log(f"{arm['name']} seed {seed}: the run published in {src} has another config than "
                            f"{self.exp['file']} now gives; not adopted (it runs again and its publish replaces it)")
                    continue
                step = None if finished else (src / "checkpoint" / "LATEST").read_text().strip()
                found.append((arm, seed, src, step))
        return found

    def adopt_published(self, dest: Path) -> None:
        """A fresh checkout has the published results but not the run directories
        (runs/ is not committed): a run published in DEST whose run directory is
        missing here is copied back. A finished one is then skipped and the
        results and the PNG keep it, rather than a new publish dropping it; an
        unfinished one resumes from its published checkpoint, with an empty
        replay table (the snapshot is not published). A published run whose
        config is not what the experiment file now gives for its arm, or an
        unfinished one without a checkpoint, is left alone (it runs again)."""
        for arm, seed, src, step in self.adoptable(dest):
            shutil.copytree(src, self.run_dir(arm, seed))
            if step is None:
                log(f"{arm['name']} seed {seed}: adopted the finished run published in {src}")
            else:
                log(f"{arm['name']} seed {seed}: adopted the unfinished run published in {src} "
                    f"(checkpoint {step}; it resumes there without its replay table)")

    def publish(self, dest: Path) -> None:
        """Copy what is worth committing: results.json, results.png, per finished
        run its result.json, final_eval.json, sittings.json, eval.jsonl and policy/,
        per unfinished run where it stands and its newest checkpoint."""
        dest.mkdir(parents=True, exist_ok=True)
        for name in ("results.json", "results.png"):
            if (self.out / name).exists():
                shutil.copy2(self.out / name, dest / name)
        for arm in self.exp["arms"]:
            for seed in arm["seeds"]:
                d = self.run_dir(arm, seed)
                if not d.exists():
                    continue
                finished = (d / "result.json").exists()
                t = dest / arm["name"] / f"seed-{seed}"
                t.mkdir(parents=True, exist_ok=True)
                # An unfinished run (to resume in a later sitting) publishes
                # where it stands: its sittings and evaluation rounds.
                names = ("result.json", "final_eval.json", "sittings.json", "eval.jsonl", "config.toml", "summary.json")
                partial = ("sittings.json", "eval.jsonl", "config.toml", "learner.stats.json")
                for name in names if finished else partial:
                    if (d / name).exists():
                        shutil.copy2(d / name, t / name)
                if finished:
                    # What an earlier sitting's publish left that a finished run does not
                    # keep (its learner.stats.json would still give that sitting's steps).
                    for name in set(partial) - set(names):
                        (t / name).unlink(missing_ok=True)
                # ... and its newest learner checkpoint (networks and Adam
                # state, not the replay snapshot), so that a fresh checkout
                # resumes it (adopt_published); a finished run drops it.
                published_ckpt = t / "checkpoint"
                if published_ckpt.exists():
                    shutil.rmtree(published_ckpt)
                latest = d / "checkpoint" / "LATEST"
                if not finished and latest.is_file():
                    step = latest.read_text().strip()
                    shutil.copytree(d / "checkpoint" / step, published_ckpt / step)
                    shutil.copy2(latest, published_ckpt / "LATEST")
                if finished and (d / "policy").is_dir():
                    shutil.copytree(d / "policy", t / "policy", dirs_exist_ok=True)
                if any(d.glob("actor-*.episodes.jsonl")):
                    # The paper's Figure 7b for the run: episode length, task and imitation reward.
                    r = subprocess.run(
                        [sys.executable, str(REPO / "launch/plot_training_dynamics.py"), str(d),
                         str(t / "training_dynamics.png"), "--json", str(t / "training_dynamics.json")],
                        capture_output=True, text=True,
                    )
                    if r.returncode != 0:
                        log(f"  training dynamics of {d} not plotted: {r.stderr.strip()[-300:]}")
        log(f"published into {dest}")

    def interrupt(self, signum, _frame) -> None:
        self.stop = True
        if self.child is not None and self.child.poll() is None:
            log(f"signal {signum}: stopping the run (the learner checkpoints; start again to resume)")
            self.child.send_signal(signal.SIGTERM)


def machines(d: Path) -> list[str]:
    """The CPU and math backend each sitting of the run in D ran on, in order of first use
    (`AMD EPYC (family 25, model 1), onednn f32`): a run resumed in a fresh checkout may have
    changed machines, and the learner's speed (and precision) with them. Sittings recorded
    before these fields existed are left out."""
    seen: list[str] = []
    for s in read_json(d / "sittings.json") or []:
        if s.get("cpu_model"):
            m = s["cpu_model"] + (f", {s['math_backend']}" if s.get("math_backend") else "")
            if m not in seen:
                seen.append(m)
    return seen


def step_of(checkpoint: str) -> str:
    """`step-000000015074` (a checkpoint's name, as LATEST gives it) as `15074`; any other name as it is."""
    digits = checkpoint.rsplit("-", 1)[-1]
    return str(int(digits)) if digits.isdigit() else checkpoint


def learner_steps(d: Path) -> int:
    st = read_json(d / "learner.stats.json") or {}
    return int(st.get("learner_steps", 0))


def progress(d: Path, s: dict, budget: int) -> str:
    steps = learner_steps(d)
    wall = s["wall_before_s"] + time.time() - s["start_unix"]
    msg = f"learner step {steps}/{budget}, {wall / 60:.1f} min, load {loadavg()}"
    rounds = curve(d)
    if rounds:
        last = rounds[-1]
        if last.get("mean_velocity") is not None:
            msg += f", last eval round {last['mean_velocity']:.2f} m/s"
        else:
            msg += f", last eval round dense stage {last['mean_dense_stage']:.2f}"
        msg += f" return {last['mean_return']:.1f}"
    return msg


def curve(d: Path) -> list[dict]:
    """Evaluation rounds of a run (episodes grouped by parameter version), on the run's own wall-time axis."""
    sittings = read_json(d / "sittings.json") or []
    rounds: list[dict] = []
    try:
        lines = (d / "eval.jsonl").read_text().splitlines()
    except OSError:
        return rounds
    episodes = []
    for line in lines:
        try:
            episodes.append(json.loads(line))
        except ValueError:
            continue  # a line cut by a kill
    groups: list[list[dict]] = []
    for ep in episodes:
        if groups and groups[-1][0]["param_version"] == ep["param_version"]:
            groups[-1].append(ep)
        else:
            groups.append([ep])
    for g in groups:
        t = max(ep.get("unix_s", 0.0) for ep in g)
        wall = None
        for s in sittings:
            end = s["end_unix"] if s.get("end_unix") is not None else time.time()
            if s["start_unix"] <= t <= end + 5.0:
                wall = s["wall_before_s"] + t - s["start_unix"]
        if wall is None:
            continue
        vel = [ep["mean_velocity"] for ep in g if ep.get("mean_velocity") is not None]
        rounds.append(
            {
                "learner_step": g[0]["param_version"],
                "wall_s": round(wall, 1),
                "episodes": len(g),
                "mean_return": sum(ep["dense_return"] for ep in g) / len(g),
                "mean_dense_stage": sum(ep["dense_stage"] for ep in g) / len(g),
                "success_rate": sum(bool(ep["success"]) for ep in g) / len(g),
                "mean_episode_steps": sum(ep["steps"] for ep in g) / len(g),
                "mean_velocity": sum(vel) / len(vel) if vel else None,
            }
        )
    return rounds


# The evaluation figures pooled over rounds or checkpoints, each weighted by its episodes.
POOLED = ("mean_return", "success_rate", "mean_dense_stage", "mean_velocity")


def pool(items: list[dict]) -> dict:
    """Episode-weighted means of POOLED over `items` (each with `episodes`); a key no item has is None."""
    out = {}
    for key in POOLED:
        vals = [(it[key], it["episodes"]) for it in items if it.get(key) is not None]
        w = sum(k for _, k in vals)
        out[key] = sum(v * k for v, k in vals) / w if w else None
    return out


def headline(ev: dict) -> str:
    """An evaluation's main figure for a log line: velocity on the walker, dense stage on Jaco."""
    if ev.get("mean_velocity") is not None:
        return f"{ev['mean_velocity']:.2f} m/s"
    stage = ev.get("mean_dense_stage")
    return f"dense stage {stage:.3f}" if stage is not None else "no figure"


def last_tenth(rounds: list[dict], steps: int) -> dict:
    """The evaluation rounds of a run's last tenth of learner steps, pooled by episode: the
    level the run ended at over many policies. The final evaluation scores one checkpoint, and
    a pixel walker's policy can swing between checkpoints 2,000 steps apart (1.30 against
    0.53 m/s in fig7a-walker-60k's value seed 0)."""
    start = 0.9 * steps
    late = [r for r in rounds if r["learner_step"] >= start]
    return {
        "from_learner_step": round(start),
        "rounds": len(late),
        "episodes": sum(r["episodes"] for r in late),
        **pool(late),
    }


def kept_checkpoints(ckpt: Path) -> list[Path]:
    """The complete checkpoints a learner's checkpoint directory keeps (its two newest), oldest
    first. A checkpoint being written lives in a hidden `.tmp-step-...` directory until renamed."""
    return sorted(p for p in ckpt.glob("step-*") if p.is_dir() and (p / "manifest.json").is_file())


def math_backend(log_path: Path) -> str | None:
    """The last `math backend` line of a learner log, as `backend precision`
    (e.g. `onednn bf16`): with `learner.backend = "auto"` and bf16 asked
    for, a CPU without bf16 units runs f32."""
    try:
        text = log_path.read_text(errors="replace")
    except OSError:
        return None
    text = re.sub(r"\x1b\[[0-9;]*m", "", text)  # tracing's colours
    found = re.findall(r'math backend backend="(\w+)" precision="(\w+)"', text)
    return " ".join(found[-1]) if found else None


def git(*args: str) -> str:
    r = subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True)
    return r.stdout.strip() if r.returncode == 0 else ""


def cpu_model() -> str:
    """The CPU's model name, with its family and model numbers: a virtual machine
    may name only the vendor line ("AMD EPYC"), and two CPUs so named can differ
    by 2-3x in learner speed (Zen 1, family 23 model 1, against later ones)."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, sep, value = line.partition(":")
            key = key.strip()
            if sep and key in ("model name", "cpu family", "model") and key not in fields:
                fields[key] = value.strip()
    except OSError:
        pass
    name = fields.get("model name", "unknown")
    if "cpu family" in fields and "model" in fields:
        name += f" (family {fields['cpu family']}, model {fields['model']})"
    return name


def freeze(out: Path, target: Path) -> Path:
    """Copy local.sh and the binaries into OUT/.frozen, so a rebuild beside a run never changes it."""
    frozen = out / ".frozen"
    if frozen.exists():
        shutil.rmtree(frozen)
    (frozen / "launch").mkdir(parents=True)
    (frozen / "target/release").mkdir(parents=True)
    shutil.copy2(REPO / "launch/local.sh", frozen / "launch/local.sh")
    for b in BINARIES:
        src = target / "release" / b
        if not src.exists():
            raise ExperimentError(f"{src} is missing (run without --no-build)")
        shutil.copy2(src, frozen / "target/release" / b)
    return frozen / "target/release"


def main() -> int:
    p = argparse.ArgumentParser(prog="launch/experiment.sh", description="Run an experiment file's arms and seeds, resumably.")
    p.add_argument("file", type=Path)
    p.add_argument("--out", type=Path, help="results directory (default runs/experiments/<name>)")
    p.add_argument("--only", help="comma-separated arm names to run (the results still list every arm)")
    p.add_argument("--seeds", help="comma-separated seeds to run (of those the file lists)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="one more override for every arm (after the file's), e.g. run.demos='\"other.mcap\"'")
    p.add_argument("--no-build", action="store_true", help="use the binaries in target/release as they are")
    p.add_argument("--dry-run", action="store_true", help="validate every arm's config and list the runs, run nothing")
    p.add_argument("--publish", type=Path, metavar="DEST",
                   help="after each run, copy results.json/png and each finished run's small files and policy to DEST")
    a = p.parse_args()
    try:
        exp = load_experiment(a.file)
        exp["overrides"] += check_overrides(a.set, "--set")
        only = None
        if a.only:
            only = set(a.only.split(","))
            unknown = only - {arm["name"] for arm in exp["arms"]}
            if unknown:
                raise ExperimentError(f"--only: {a.file} has no arm {', '.join(sorted(unknown))}")
        seeds = None
        if a.seeds:
            try:
                seeds = {int(x) for x in a.seeds.split(",")}
            except ValueError:
                raise ExperimentError(f"--seeds: {a.seeds!r} is not a comma-separated list of integers") from None
            listed = {s for arm in exp["arms"] for s in arm["seeds"]}
            if seeds - listed:
                raise ExperimentError(f"--seeds: {a.file} lists no seed {', '.join(map(str, sorted(seeds - listed)))}")
        out = (a.out or REPO / "runs/experiments" / exp["name"]).resolve()
        out.mkdir(parents=True, exist_ok=True)
        lock = out / ".runner.pid"
        other = lock.read_text().strip() if lock.exists() else ""
        if other and other.isdigit() and Path(f"/proc/{other}").exists() and int(other) != os.getpid():
            raise ExperimentError(f"another runner (pid {other}) is working in {out}")
        lock.write_text(str(os.getpid()))
        target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
        if not target.is_absolute():
            target = REPO / target
        if not a.no_build:
            log("building (cargo build --release -p actor -p learner -p replay-server)")
            if subprocess.run(["cargo", "build", "--release", "-q", "-p", "actor", "-p", "learner", "-p", "replay-server"], cwd=REPO).returncode != 0:
                raise ExperimentError("build failed")
        bin_dir = freeze(out, target)
        runner = Runner(exp, out, bin_dir, a.publish.resolve() if a.publish else None)
        runner.validate()
        if a.dry_run:
            # What a run would adopt from --publish is listed as such; nothing is copied.
            published = {}
            if runner.publish_to is not None:
                published = {(arm["name"], seed): (src, step) for arm, seed, src, step in runner.adoptable(runner.publish_to, quiet=True)}
            for arm in exp["arms"]:
                if only is None or arm["name"] in only:
                    for seed in [s for s in arm["seeds"] if seeds is None or s in seeds]:
                        d = runner.run_dir(arm, seed)
                        state = "finished" if (d / "result.json").exists() else f"at step {learner_steps(d)}" if d.exists() else "pending"
                        if (arm["name"], seed) in published:
                            src, step = published[(arm["name"], seed)]
                            rel = os.path.relpath(src, REPO) if src.is_relative_to(REPO) else str(src)
                            state = (f"finished (published in {rel}; adopted when run)" if step is None else
                                     f"at step {step_of(step)} (published checkpoint in {rel}; resumes without its replay table)")
                        print(f"{arm['name']}\tseed {seed}\t{state}\t{' '.join(exp['overrides'] + arm['overrides'])}")
            lock.unlink(missing_ok=True)
            return 0
        signal.signal(signal.SIGINT, runner.interrupt)
        signal.signal(signal.SIGTERM, runner.interrupt)
        try:
            return runner.run_all(only, seeds)
        finally:
            lock.unlink(missing_ok=True)
    except ExperimentError as e:
        print(f"experiment.sh: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
