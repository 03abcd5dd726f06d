//! Whole runs through `launch/local.sh`.

use serde_json::Value;
use std::path::Path;
use std::time::Duration;
use system_tests::*;

/// The summary of a finished run, with the checks every run must pass.
pub fn checked_summary(run_dir: &Path, run_id: &str) -> Value {
    let s = read_json(&run_dir.join("summary.json"))
        .unwrap_or_else(|| panic!("no summary.json in {}", run_dir.display()));
    assert_eq!(
        s["reconciled"],
        true,
        "counters do not reconcile: {}",
        serde_json::to_string_pretty(&s).unwrap()
    );
    let dropped = field(&s["transitions_dropped"], "total");
    assert_eq!(
        field(&s, "transitions_published"),
        field(&s, "transitions_stored") + dropped,
        "published = stored + dropped"
    );
    assert!(field(&s, "transitions_received") <= field(&s, "transitions_published"));
    assert_nothing_left(run_dir, run_id);
    s
}

#[test]
fn a_full_run_trains_and_ends_with_reconciled_counters() {
    let f = fixture();
    let id = run_id("full");
    let dir = f.dir.join(&id);
    let config = f.config.to_string_lossy().into_owned();
    let out = run_local(
        &[
            "--config",
            &config,
            "--actors",
            "2",
            "--run-id",
            &id,
            "--run-dir",
            dir.to_str().unwrap(),
            "--learner-steps",
            "20",
            "--final-eval",
            "2",
            "--status-every",
            "1",
        ],
        Duration::from_secs(240),
    );
    assert!(out.status.success(), "{}", text(&out));
    let s = checked_summary(&dir, &id);
    assert!(field(&s, "learner_steps") >= 20, "{s}");
    // The final policy's evaluation, apart from the run's average.
    assert_eq!(s["final_eval"]["episodes"], 2, "{s}");
    let sr = s["eval_success_rate"]
        .as_f64()
        .expect("the final policy's success rate");
    assert!((0.0..=1.0).contains(&sr), "{s}");
    // Status lines while it ran, and the headline figures at the end.
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("] learner "), "no status line: {log}");
    assert!(
        log.contains("final policy over 2 episodes"),
        "no headline figures: {log}"
    );
    assert!(field(&s, "actor_steps") > 0);
    assert!(
        field(&s, "transitions_stored") >= 32,
        "replay reached min_size: {s}"
    );
    assert!(
        field(&s, "param_versions_published") >= 4,
        "every 5 of 20 steps: {s}"
    );
    assert_eq!(field(&s, "actor_restarts"), 0);
    let applied = s["param_version_applied_per_actor"].as_object().unwrap();
    assert_eq!(applied.len(), 2, "{s}");
    // Metrics and a checkpoint were written.
    let metrics = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    assert!(metrics.lines().count() >= 20);
    assert!(dir.join("checkpoint/LATEST").is_file());
    for log in [
        "replay.log",
        "learner.log",
        "actor-0.log",
        "actor-1.log",
        "eval.log",
    ] {
        assert!(dir.join(log).is_file(), "{log}");
    }
}

#[test]
fn two_runs_with_different_ids_do_not_interfere() {
    let f = fixture();
    let config = f.config.to_string_lossy().into_owned();
    let ids = [run_id("iso-a"), run_id("iso-b")];
    let dirs: Vec<_> = ids.iter().map(|id| f.dir.join(id)).collect();
    let children: Vec<_> = ids
        .iter()
        .zip(&dirs)
        .map(|(id, dir)| {
            spawn_local(&[
                "--config",
                &config,
                "--actors",
                "1",
                "--run-id",
                id,
                "--run-dir",
                dir.to_str().unwrap(),
                "--learner-steps",
                "12",
                "--no-eval",
            ])
        })
        .collect();
    for child in children {
        let out = wait_output(child, Duration::from_secs(300), "launch/local.sh");
        assert!(out.status.success(), "{}", text(&out));
    }
    for (id, dir) in ids.iter().zip(&dirs) {
        let s = checked_summary(dir, id);
        let replay = &s["replay"];
        // One actor per run: a replay server that saw the other run's
        // actor would count two incarnations.
        assert_eq!(field(replay, "actor_incarnations"), 1, "{s}");
        // Everything this run's replay server received came from this
        // run's actor: exactly what that actor handed over.
        let d = &s["transitions_dropped"];
        assert_eq!(
            field(&s, "transitions_received"),
            field(&s, "transitions_published")
                - field(d, "no_receiver")
                - field(d, "backpressure")
                - field(d, "send_failed"),
            "{s}"
        );
        assert!(field(&s, "learner_steps") >= 12);
    }
}

#[test]
fn a_second_run_in_the_same_directory_resumes_from_the_checkpoint() {
    let f = fixture();
    let id = run_id("resume");
    let dir = f.dir.join(&id);
    let config = f.config.to_string_lossy().into_owned();
    // The second run also restores the replay table the first saved, so it
    // samples at once: enough updates that the actor pulls parameters. It
    // has one actor fewer: the first sitting's files must not count again.
    for (steps, actors) in [("10", "2"), ("60", "1")] {
        let out = run_local(
            &[
                "--config",
                &config,
                "--actors",
                actors,
                "--run-id",
                &id,
                "--run-dir",
                dir.to_str().unwrap(),
                "--learner-steps",
                steps,
                "--no-eval",
            ],
            Duration::from_secs(240),
        );
        assert!(out.status.success(), "{}", text(&out));
    }
    let replay_log = std::fs::read_to_string(dir.join("replay.log")).unwrap();
    assert!(
        replay_log.contains("replay snapshot restored"),
        "{replay_log}"
    );
    let learner = read_json(&dir.join("learner.stats.json")).unwrap();
    assert_eq!(field(&learner, "resumed_from_step"), 10, "{learner}");
    assert_eq!(field(&learner, "learner_steps"), 60, "{learner}");
    assert_eq!(field(&learner, "updates_this_run"), 50, "{learner}");
    // The resumed learner published at once, so the actor acted with the
    // restored policy.
    let s = checked_summary(&dir, &id);
    assert!(
        field(&s["param_version_applied_per_actor"], "0") >= 10,
        "{s}"
    );
    assert_eq!(field(&s, "actors"), 1, "{s}");
    // The first sitting's counters moved aside, kept.
    let sittings: Vec<_> = std::fs::read_dir(dir.join("sittings"))
        .expect("sittings/")
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(sittings.len(), 1, "{sittings:?}");
    for file in [
        "actor-1.r0.stats.json",
        "learner.stats.json",
        "summary.json",
    ] {
        assert!(sittings[0].join(file).is_file(), "{file} in {sittings:?}");
    }
    assert!(!dir.join("actor-1.r0.stats.json").exists());
}
