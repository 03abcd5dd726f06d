//! `launch/experiment.sh` on `experiments/smoke.toml`: every arm and seed
//! in results.json, a run interrupted in the middle resumed by a second
//! sitting, finished runs skipped, a fresh checkout of the published
//! results adopting them (an unfinished run resumed from its published
//! checkpoint), and a bad override named with its file and arm.

use serde_json::Value;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;
use system_tests::{fixture, quote, read_json, repo_root, signal, text, wait_output, wait_until};

fn runner(args: &[&str]) -> Command {
    let mut cmd = Command::new("bash");
    cmd.arg(repo_root().join("launch/experiment.sh"))
        .args(args)
        .arg("--no-build")
        .env("LOCAL_GRACE_S", "10")
        .process_group(0)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd
}

fn finished_runs(results: &Value) -> Vec<(String, u64)> {
    let mut out = Vec::new();
    for arm in results["arms"].as_array().expect("arms") {
        for run in arm["runs"].as_array().expect("runs") {
            if run["status"] == "finished" {
                out.push((
                    arm["name"].as_str().unwrap().to_owned(),
                    run["seed"].as_u64().unwrap(),
                ));
            }
        }
    }
    out
}

/// `learner_steps` of experiments/smoke.toml.
const BUDGET: u64 = 4000;

#[test]
fn the_runner_completes_every_arm_and_seed_over_two_sittings() {
    let f = fixture();
    let out = f.dir.join("experiment-smoke");
    let file = repo_root().join("experiments/smoke.toml");
    let demos = format!("run.demos={}", quote(&f.demos));
    let args = [
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--set",
        &demos,
    ];

    // First sitting: stopped (SIGTERM, as a user's Ctrl-C or a session's
    // end) in the middle of the second run: once its learner has recorded
    // some steps, well short of the budget (a fixed delay raced the
    // learner: on a fast machine the run had finished by then).
    let published = f.dir.join("experiment-smoke-published");
    let mut first_args = args.to_vec();
    first_args.extend(["--publish", published.to_str().unwrap()]);
    let child = runner(&first_args).spawn().expect("start experiment.sh");
    let pid = child.id();
    let second = out.join("sparse/seed-0/learner.stats.json");
    let started = wait_until(Duration::from_secs(240), || {
        read_json(&second)
            .and_then(|v| v["learner_steps"].as_u64())
            // The learner records its step after each checkpoint (every 20
            // steps in the smoke config) and every 2 s, so a record short of
            // the budget comes however fast the machine (1,250 steps/s on a
            // quiet Zen 5 VM).
            .is_some_and(|n| n > 0 && n < BUDGET)
    });
    if started {
        signal(pid, "TERM");
    }
    let first = wait_output(
        child,
        Duration::from_secs(240),
        "experiment.sh (first sitting)",
    );
    assert!(
        started,
        "the second run's learner never reported a step short of its budget: {}",
        text(&first)
    );
    assert_eq!(first.status.code(), Some(130), "{}", text(&first));
    let results =
        read_json(&out.join("results.json")).expect("results.json after the first sitting");
    let done = finished_runs(&results);
    assert!(done.contains(&("imitation".into(), 0)), "{results}");
    assert!(!done.contains(&("sparse".into(), 1)), "{results}");
    let first_result = std::fs::read_to_string(out.join("imitation/seed-0/result.json")).unwrap();
    // The interrupted run is published with its newest learner checkpoint
    // (what a fresh checkout resumes from), not its replay snapshot.
    let latest = published.join("sparse/seed-0/checkpoint/LATEST");
    let step =
        std::fs::read_to_string(&latest).expect("the unfinished run's checkpoint is published");
    assert!(
        published
            .join("sparse/seed-0/checkpoint")
            .join(step.trim())
            .join("params.safetensors")
            .is_file()
    );
    assert!(!published.join("sparse/seed-0/replay.snapshot").exists());

    // A fresh checkout of what was published (no run directories): the
    // unfinished run is adopted and resumes from the published checkpoint,
    // with an empty replay table.
    let checkout = f.dir.join("experiment-smoke-checkout");
    copy_dir(&published, &checkout);
    let checkout_out = f.dir.join("experiment-smoke-checkout-out");
    let mut checkout_args = args.to_vec();
    checkout_args[2] = checkout_out.to_str().unwrap();
    checkout_args.extend([
        "--only",
        "sparse",
        "--seeds",
        "0",
        "--publish",
        checkout.to_str().unwrap(),
    ]);
    // --dry-run lists the run as the published checkpoint's and copies nothing.
    let listed = dry_run(&checkout_args, "fresh checkout, unfinished run");
    let step: u64 = step
        .trim()
        .rsplit('-')
        .next()
        .and_then(|n| n.parse().ok())
        .expect("LATEST names step-<n>");
    assert!(
        listed.contains(&format!(
            "sparse\tseed 0\tat step {step} (published checkpoint in "
        )),
        "{listed}"
    );
    assert!(
        !checkout_out.join("sparse/seed-0").exists(),
        "--dry-run copied the published run"
    );
    let resumed = wait_output(
        runner(&checkout_args)
            .spawn()
            .expect("start experiment.sh in a fresh checkout"),
        Duration::from_secs(240),
        "experiment.sh (fresh checkout, unfinished run)",
    );
    assert!(resumed.status.success(), "{}", text(&resumed));
    let log = String::from_utf8_lossy(&resumed.stderr);
    assert!(
        log.contains("sparse seed 0: adopted the unfinished run"),
        "{log}"
    );
    resumed_mid_budget(&checkout_out.join("sparse/seed-0"), false);
    let result = read_json(&checkout_out.join("sparse/seed-0/result.json")).unwrap();
    assert!(
        result["learner_steps"].as_u64().unwrap() >= BUDGET,
        "{result}"
    );
    assert!(
        !checkout.join("sparse/seed-0/checkpoint").exists(),
        "a finished run keeps its published checkpoint"
    );

    // Second sitting: skips what finished, resumes the interrupted run,
    // completes, and publishes what is worth committing.
    let mut second_args = args.to_vec();
    second_args.extend(["--publish", published.to_str().unwrap()]);
    let second_out = wait_output(
        runner(&second_args)
            .spawn()
            .expect("start experiment.sh again"),
        Duration::from_secs(480),
        "experiment.sh (second sitting)",
    );
    assert!(second_out.status.success(), "{}", text(&second_out));
    let log = String::from_utf8_lossy(&second_out.stderr);
    assert!(
        log.contains("imitation seed 0: finished before, skipped"),
        "{log}"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("imitation/seed-0/result.json")).unwrap(),
        first_result,
        "a finished run was run again"
    );

    let results = read_json(&out.join("results.json")).expect("results.json");
    assert_eq!(results["experiment"], "smoke");
    let mut done = finished_runs(&results);
    done.sort();
    let expected: Vec<(String, u64)> = ["imitation", "sparse"]
        .iter()
        .flat_map(|a| [0, 1].map(|s| (a.to_string(), s)))
        .collect();
    assert_eq!(done, expected, "{results}");
    for arm in results["arms"].as_array().unwrap() {
        for run in arm["runs"].as_array().unwrap() {
            assert_eq!(run["final_episodes"], 50, "{run}");
            assert!(run["learner_steps"].as_u64().unwrap() >= BUDGET, "{run}");
            let sr = run["final_success_rate"]
                .as_f64()
                .expect("final_success_rate");
            assert!((0.0..=1.0).contains(&sr), "{run}");
            assert!(
                !run["curve"].as_array().unwrap().is_empty(),
                "no evaluation rounds: {run}"
            );
            // The last tenth of the curve, pooled by episode: the rounds from
            // 90% of the run's learner steps on.
            let from = 0.9 * run["learner_steps"].as_f64().unwrap();
            let late: Vec<&Value> = run["curve"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|r| r["learner_step"].as_f64().unwrap() >= from)
                .collect();
            let tenth = &run["last_tenth"];
            let episodes: f64 = late.iter().map(|r| r["episodes"].as_f64().unwrap()).sum();
            assert_eq!(tenth["rounds"].as_u64(), Some(late.len() as u64), "{run}");
            assert_eq!(tenth["episodes"].as_f64(), Some(episodes), "{run}");
            if episodes > 0.0 {
                let pooled = late
                    .iter()
                    .map(|r| r["mean_return"].as_f64().unwrap() * r["episodes"].as_f64().unwrap())
                    .sum::<f64>()
                    / episodes;
                let got = tenth["mean_return"]
                    .as_f64()
                    .expect("last_tenth.mean_return");
                assert!(
                    (got - pooled).abs() <= 1e-9 * pooled.abs().max(1.0),
                    "{run}"
                );
            }
            // The learner's two kept checkpoints, each scored on the final
            // evaluation's episodes: the newest is the final checkpoint itself,
            // and the pooled figure is their episode-weighted mean.
            let kept = run["kept"].as_array().expect("kept");
            assert_eq!(kept.len(), 2, "{run}");
            let (older, newest) = (&kept[0], &kept[1]);
            assert!(
                older["learner_step"].as_u64() < newest["learner_step"].as_u64(),
                "{run}"
            );
            let latest = std::fs::read_to_string(
                out.join(arm["name"].as_str().unwrap())
                    .join(format!("seed-{}", run["seed"]))
                    .join("checkpoint/LATEST"),
            )
            .expect("the run's checkpoint/LATEST");
            assert_eq!(
                newest["learner_step"].as_u64(),
                latest
                    .trim()
                    .rsplit('-')
                    .next()
                    .and_then(|n| n.parse().ok()),
                "{run}"
            );
            assert_eq!(
                newest["mean_dense_stage"], run["final_mean_dense_stage"],
                "{run}"
            );
            assert_eq!(older["episodes"], 50, "{run}");
            let stage = |k: &Value| k["mean_dense_stage"].as_f64().unwrap();
            let pooled = (stage(older) + stage(newest)) / 2.0;
            let got = run["kept_mean_dense_stage"]
                .as_f64()
                .expect("kept_mean_dense_stage");
            assert!((got - pooled).abs() <= 1e-12, "{run}");
        }
    }
    assert!(results["provenance"]["commit"].is_string());
    assert!(results["provenance"]["cpu_model"].is_string());
    // Each finished run names the machines its sittings ran on (CPU and the
    // learner's math backend), read from its sittings.json.
    for arm in results["arms"].as_array().unwrap() {
        for run in arm["runs"].as_array().unwrap() {
            let machines = run["machines"].as_array().expect("machines");
            assert!(!machines.is_empty(), "{run}");
            let sittings = read_json(
                &out.join(arm["name"].as_str().unwrap())
                    .join(format!("seed-{}", run["seed"]))
                    .join("sittings.json"),
            )
            .unwrap();
            let first = &sittings[0];
            let cpu = first["cpu_model"].as_str().unwrap();
            let expected = match first["math_backend"].as_str() {
                Some(backend) => format!("{cpu}, {backend}"),
                None => cpu.to_owned(),
            };
            assert_eq!(machines[0].as_str().unwrap(), expected, "{run}");
        }
    }
    // The experiment file's baseline, read from its `actor eval` result.
    let bc_file = "docs/experiments/bc-jaco/final_eval.json";
    let bc = read_json(&repo_root().join(bc_file)).unwrap();
    let baselines = results["baselines"].as_array().expect("baselines");
    assert_eq!(baselines.len(), 1, "{results}");
    assert_eq!(baselines[0]["name"], "bc");
    assert_eq!(baselines[0]["file"], bc_file);
    assert_eq!(baselines[0]["episodes"], bc["episodes"]);
    assert_eq!(baselines[0]["mean_dense_stage"], bc["mean_dense_stage"]);
    assert_eq!(baselines[0]["success_rate"], bc["success_rate"]);

    // The interrupted run: two sittings; the second resumed from the
    // checkpoint the first wrote at its SIGTERM, mid-budget.
    // ... with the replay table its replay server saved at that SIGTERM.
    resumed_mid_budget(&out.join("sparse/seed-0"), true);
    let replay_log = std::fs::read_to_string(out.join("sparse/seed-0/replay.log")).unwrap();
    assert!(
        replay_log.contains("replay snapshot restored"),
        "{replay_log}"
    );
    let result = read_json(&out.join("sparse/seed-0/result.json")).unwrap();
    assert_eq!(result["sittings"], 2, "{result}");
    assert!(
        !out.join("sparse/seed-0/replay.snapshot").exists(),
        "a finished run keeps its replay snapshot"
    );
    // launch/setup.sh installs matplotlib: the PNG is always there.
    assert!(out.join("results.png").is_file(), "no results.png");
    // Published: the results and, per run, its small files and policy.
    assert_eq!(
        read_json(&published.join("results.json")).unwrap()["experiment"],
        "smoke"
    );
    for (arm, seed) in &expected {
        let d = published.join(arm).join(format!("seed-{seed}"));
        for name in [
            "result.json",
            "final_eval.json",
            "eval.jsonl",
            "policy/policy.blob",
            // The training actors' episode logs, plotted as the paper's Figure 7b.
            "training_dynamics.png",
            "training_dynamics.json",
        ] {
            assert!(d.join(name).is_file(), "{} missing", d.join(name).display());
        }
        assert!(
            !d.join("checkpoint").exists(),
            "the learner checkpoint is not published"
        );
    }

    // A fresh checkout: the published runs but no run directories. The
    // runner adopts them (runs nothing) and a publish keeps every run.
    let fresh_out = f.dir.join("experiment-smoke-fresh-checkout");
    let mut third_args = second_args.clone();
    third_args[2] = fresh_out.to_str().unwrap();
    let listed = dry_run(&third_args, "fresh checkout");
    for (arm, seed) in &expected {
        assert!(
            listed.contains(&format!("{arm}\tseed {seed}\tfinished (published in ")),
            "{listed}"
        );
    }
    assert!(
        !fresh_out.join("imitation").exists(),
        "--dry-run copied a published run"
    );
    let third = wait_output(
        runner(&third_args)
            .spawn()
            .expect("start experiment.sh a third time"),
        Duration::from_secs(120),
        "experiment.sh (fresh checkout)",
    );
    assert!(third.status.success(), "{}", text(&third));
    let log = String::from_utf8_lossy(&third.stderr);
    for (arm, seed) in &expected {
        assert!(
            log.contains(&format!("{arm} seed {seed}: adopted the finished run")),
            "{log}"
        );
        assert!(
            log.contains(&format!("{arm} seed {seed}: finished before, skipped")),
            "{log}"
        );
    }
    assert!(!log.contains("starting:"), "a run was started: {log}");
    let finals = |r: &Value| -> Vec<(String, u64, Value, usize)> {
        let mut v = Vec::new();
        for arm in r["arms"].as_array().unwrap() {
            for run in arm["runs"].as_array().unwrap() {
                v.push((
                    arm["name"].as_str().unwrap().to_owned(),
                    run["seed"].as_u64().unwrap(),
                    run["final_mean_return"].clone(),
                    run["curve"].as_array().map_or(0, Vec::len),
                ));
            }
        }
        v
    };
    let republished = read_json(&published.join("results.json")).unwrap();
    assert_eq!(finals(&republished), finals(&results), "{republished}");
}

#[test]
fn an_unknown_key_in_an_arm_names_the_experiment_file_and_the_arm() {
    let f = fixture();
    let file = f.dir.join("bad-experiment.toml");
    std::fs::write(
        &file,
        "[experiment]\nname = \"bad\"\nbase = \"configs/smoke.toml\"\nlearner_steps = 10\n\n\
         [[arm]]\nname = \"fine\"\noverrides = ['imitation.reward=\"sparse\"']\n\n\
         [[arm]]\nname = \"typo\"\noverrides = ['imitation.featurez=\"value\"']\n",
    )
    .unwrap();
    let err = rejected(&file, &f.dir.join("bad-experiment-out"));
    assert!(err.contains("arm `typo`"), "{err}");
    assert!(err.contains("imitation.featurez"), "{err}");
}

/// Runs the runner on a bad experiment FILE and returns its stderr, after
/// checking that it exited with status 2, named FILE, and ran nothing (the
/// check comes before the first run: no run directory of the arm `fine`).
fn rejected(file: &Path, out: &Path) -> String {
    let o = wait_output(
        runner(&[file.to_str().unwrap(), "--out", out.to_str().unwrap()])
            .spawn()
            .unwrap(),
        Duration::from_secs(60),
        "experiment.sh",
    );
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(err.contains(&file.display().to_string()), "{err}");
    assert!(!out.join("fine").exists(), "a run started before the check");
    err
}

#[test]
fn a_baseline_that_is_not_an_eval_result_names_the_file_and_the_baseline() {
    let f = fixture();
    let out = f.dir.join("bad-baseline-out");
    for (baseline, says) in [
        ("bc=docs/experiments/no-such/final_eval.json", "cannot read"),
        ("bc=README.md", "is not JSON"),
        (
            "bc=docs/experiments/fig4-jaco/results.json",
            "is not an `actor eval --json` result",
        ),
        ("bc", "is not a `NAME=PATH` string"),
    ] {
        let file = f.dir.join("bad-baseline.toml");
        std::fs::write(
            &file,
            format!(
                "[experiment]\nname = \"bad\"\nbase = \"configs/smoke.toml\"\nlearner_steps = 10\n\
                 baselines = [\"{baseline}\"]\n\n[[arm]]\nname = \"fine\"\n"
            ),
        )
        .unwrap();
        let err = rejected(&file, &out);
        assert!(err.contains(says), "{baseline}: {err}");
        if let Some((_, path)) = baseline.split_once('=') {
            assert!(err.contains("baseline `bc`"), "{err}");
            assert!(err.contains(path), "{err}");
        }
    }
}

/// A run of two sittings, the second resumed at the step where the first
/// stopped, mid-budget, with its replay table restored or not; each
/// sitting names its CPU and the learner's math backend.
fn resumed_mid_budget(run_dir: &Path, replay_restored: bool) {
    let sittings = read_json(&run_dir.join("sittings.json")).unwrap();
    let sittings = sittings.as_array().unwrap();
    assert_eq!(sittings.len(), 2, "{sittings:?}");
    let before = sittings[0]["steps_after"].as_u64().unwrap();
    assert!(before > 0 && before < BUDGET, "{sittings:?}");
    for s in sittings {
        assert!(s["cpu_model"].is_string(), "{s}");
        let backend = s["math_backend"].as_str().unwrap_or_default();
        assert!(
            ["faer f32", "onednn f32", "onednn bf16"].contains(&backend),
            "{s}"
        );
    }
    assert_eq!(
        sittings[1]["resumed_at_step"].as_u64(),
        Some(before),
        "{sittings:?}"
    );
    assert_eq!(
        sittings[1]["replay_restored"], replay_restored,
        "{sittings:?}"
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// `experiment.sh ARGS --dry-run`, which must succeed: what it lists (stdout).
fn dry_run(args: &[&str], what: &str) -> String {
    let mut args = args.to_vec();
    args.push("--dry-run");
    let dry = wait_output(
        runner(&args)
            .spawn()
            .expect("start experiment.sh --dry-run"),
        Duration::from_secs(60),
        &format!("experiment.sh --dry-run ({what})"),
    );
    assert!(dry.status.success(), "{}", text(&dry));
    String::from_utf8_lossy(&dry.stdout).into_owned()
}
