//! Crashes: a killed actor, a killed learner (restarted), a killed run's
//! leftovers, a learner that fails (the run stops); an actor that starts
//! before its replay server.

use crate::runs::checked_summary;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use system_tests::*;

#[test]
fn a_killed_actor_is_restarted_and_the_others_go_on() {
    let f = fixture();
    let id = run_id("kill9");
    let dir = f.dir.join(&id);
    let config = f.config.to_string_lossy().into_owned();
    let launcher = spawn_local(&[
        "--config",
        &config,
        "--actors",
        "2",
        "--run-id",
        &id,
        "--run-dir",
        dir.to_str().unwrap(),
        "--minutes",
        "4",
    ]);
    let first = dir.join("actor-0.r0.stats.json");
    let other = dir.join("actor-1.r0.stats.json");
    let learner = dir.join("learner.stats.json");
    let launcher = wait_or_stop(
        launcher,
        Duration::from_secs(120),
        "the run did not get going",
        || {
            read_json(&first).is_some_and(|v| field(&v, "published") >= 30)
                && read_json(&learner).is_some_and(|v| field(&v, "learner_steps") >= 1)
        },
    );
    let victim = field(&read_json(&first).unwrap(), "pid") as u32;
    let others_before = field(&read_json(&other).unwrap(), "published");
    let learner_before = field(&read_json(&learner).unwrap(), "learner_steps");
    signal(victim, "KILL");
    let restarted = dir.join("actor-0.r1.stats.json");
    let recovered = wait_until(Duration::from_secs(120), || {
        read_json(&restarted).is_some_and(|v| field(&v, "published") >= 10)
            && read_json(&other).is_some_and(|v| field(&v, "published") > others_before + 10)
            && read_json(&learner).is_some_and(|v| field(&v, "learner_steps") > learner_before)
    });
    signal(launcher.id(), "TERM");
    let out = wait_output(launcher, Duration::from_secs(90), "launch/local.sh");
    assert!(
        recovered,
        "no recovery after kill -9 of actor 0: {}",
        text(&out)
    );
    assert!(!pid_alive(victim));
    let s = checked_summary(&dir, &id);
    assert_eq!(field(&s, "actor_restarts"), 1, "{s}");
    assert_eq!(field(&s, "actor_incarnations_killed"), 1, "{s}");
    assert_eq!(
        field(&s["replay"], "actor_incarnations"),
        3,
        "2 actors and 1 restart (the evaluator publishes nothing): {s}"
    );
}

#[test]
fn a_learner_killed_with_sigkill_is_restarted_from_its_checkpoint() {
    let f = fixture();
    let id = run_id("killlearner");
    let dir = f.dir.join(&id);
    let config = f.config.to_string_lossy().into_owned();
    let launcher = spawn_local(&[
        "--config",
        &config,
        "--actors",
        "1",
        "--run-id",
        &id,
        "--run-dir",
        dir.to_str().unwrap(),
        "--learner-steps",
        "2500",
        "--minutes",
        "4",
    ]);
    let learner = dir.join("learner.stats.json");
    // Past its first checkpoints (every 20 steps in the smoke config).
    let launcher = wait_or_stop(
        launcher,
        Duration::from_secs(120),
        "the learner did not get going",
        || read_json(&learner).is_some_and(|v| field(&v, "learner_steps") >= 45),
    );
    let before = read_json(&learner).unwrap();
    let victim = field(&before, "pid") as u32;
    signal(victim, "KILL");
    let out = wait_output(launcher, Duration::from_secs(300), "launch/local.sh");
    assert!(out.status.success(), "{}", text(&out));
    assert!(!pid_alive(victim));
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(
        log.contains("restarting it from its last checkpoint"),
        "{log}"
    );

    let killed =
        read_json(&dir.join("learner.r0.stats.json")).expect("the killed learner's counters");
    let last = read_json(&learner).unwrap();
    let resumed = field(&last, "resumed_from_step");
    assert!(resumed >= 20, "resumed at a checkpoint: {last}");
    assert!(
        resumed <= field(&killed, "learner_steps") + 20,
        "{last} after {killed}"
    );
    assert!(field(&last, "learner_steps") >= 2500, "{last}");
    assert_ne!(field(&last, "incarnation"), field(&killed, "incarnation"));
    let s = checked_summary(&dir, &id);
    assert_eq!(field(&s, "learner_restarts"), 1, "{s}");
    assert_eq!(field(&s, "actor_restarts"), 0, "{s}");
    assert_eq!(
        field(&s, "learner_steps_lost"),
        field(&killed, "learner_steps").saturating_sub(resumed),
        "{s}"
    );
    assert_eq!(s["killed_exits"]["learner"], 1, "{s}");
    // The actor took the restarted learner's parameters, although their
    // versions started again below what it had applied.
    let actor = read_json(&dir.join("actor-0.r0.stats.json")).unwrap();
    assert_eq!(
        field(&actor, "learner_incarnation_applied"),
        field(&last, "incarnation"),
        "{actor}"
    );
}

#[test]
fn shared_memory_of_a_killed_run_is_cleaned_at_start() {
    let f = fixture();
    let id = run_id("stale");
    let dir = f.dir.join(&id);
    std::fs::create_dir_all(&dir).unwrap();
    // A run whose processes all die with SIGKILL.
    let replay_stats = dir.join("crashed-replay.json");
    let mut replay = spawn_replay_server(&f.config, &id, &replay_stats);
    let mut actor = Command::new(bin("actor"))
        .arg("run")
        .arg("--config")
        .arg(&f.config)
        .args(["--run-id", &id, "--actor-id", "0"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let receiving = wait_until(Duration::from_secs(60), || {
        read_json(&replay_stats).is_some_and(|v| field(&v, "transitions_received") > 0)
    });
    signal(actor.id(), "KILL");
    signal(replay.id(), "KILL");
    let _ = actor.wait();
    let _ = replay.wait();
    assert!(receiving, "the crashed run never moved a transition");
    // A new run with the same id starts, works and cleans up.
    let config = f.config.to_string_lossy().into_owned();
    let out = run_local(
        &[
            "--config",
            &config,
            "--actors",
            "1",
            "--run-id",
            &id,
            "--run-dir",
            dir.to_str().unwrap(),
            "--learner-steps",
            "10",
            "--no-eval",
        ],
        Duration::from_secs(240),
    );
    assert!(out.status.success(), "{}", text(&out));
    let s = checked_summary(&dir, &id);
    assert!(field(&s, "learner_steps") >= 10);
}

#[test]
fn a_dead_learner_stops_the_run_with_a_message() {
    let f = fixture();
    let id = run_id("deadlearner");
    let dir = f.dir.join(&id);
    std::fs::create_dir_all(&dir).unwrap();
    let garbage = dir.join("not-demos.mcap");
    std::fs::write(&garbage, b"this is not an MCAP file").unwrap();
    let config = write_config(
        &dir,
        "garbage-demos.toml",
        &[("run.demos", &quote(&garbage))],
    );
    let out = run_local(
        &[
            "--config",
            config.to_str().unwrap(),
            "--actors",
            "1",
            "--run-id",
            &id,
            "--run-dir",
            dir.to_str().unwrap(),
            "--learner-steps",
            "10",
        ],
        Duration::from_secs(120),
    );
    assert!(!out.status.success(), "{}", text(&out));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("local.sh: learner exited with status 1"),
        "{}",
        text(&out)
    );
    let log = std::fs::read_to_string(dir.join("learner.log")).unwrap();
    assert!(log.contains("not an MCAP file"), "{log}");
    assert_nothing_left(&dir, &id);
}

/// An actor started before its replay server (as beside a resumed run's,
/// which restores its table before it opens) waits for it and hands over
/// every transition; with a short wait and no replay server it acts
/// anyway, says so, and counts every transition as dropped.
#[test]
fn an_actor_started_before_its_replay_server_waits_and_loses_nothing() {
    let f = fixture();
    let id = run_id("early");
    let dir = f.dir.join(&id);
    std::fs::create_dir_all(&dir).unwrap();
    let actor = |stats: &Path, wait_s: &str| {
        let mut c = Command::new(bin("actor"));
        c.arg("run")
            .arg("--config")
            .arg(&f.config)
            .args(["--run-id", &id, "--actor-id", "0", "--max-steps", "40"])
            .args(["--wait-for-replay-s", wait_s, "--stats"])
            .arg(stats);
        c
    };
    // No replay server: after 1 s the actor acts, and all of it is lost.
    let alone = dir.join("alone.stats.json");
    let out = run_bounded(&mut actor(&alone, "1"), Duration::from_secs(60));
    assert!(out.status.success(), "{}", text(&out));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("no replay server after --wait-for-replay-s 1"),
        "{}",
        text(&out)
    );
    let a = read_json(&alone).unwrap();
    assert!(field(&a, "published") > 40, "{a}");
    assert_eq!(
        field(&a, "dropped_no_receiver"),
        field(&a, "published"),
        "{a}"
    );
    // The replay server starts 2 s after the actor: nothing is lost.
    let stats = dir.join("actor.stats.json");
    let early = actor(&stats, "60")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(2));
    if let Some(v) = read_json(&stats) {
        assert_eq!(
            field(&v, "published"),
            0,
            "acted before the replay server: {v}"
        );
    }
    let replay_stats = dir.join("replay.stats.json");
    let mut replay = spawn_replay_server(&f.config, &id, &replay_stats);
    let out = wait_output(early, Duration::from_secs(90), "actor");
    let received = wait_until(Duration::from_secs(30), || {
        read_json(&replay_stats).is_some_and(|v| field(&v, "transitions_received") > 40)
    });
    signal(replay.id(), "TERM");
    let _ = replay.wait();
    assert!(out.status.success(), "{}", text(&out));
    let a = read_json(&stats).unwrap();
    assert!(field(&a, "published") > 40, "{a}");
    assert_eq!(field(&a, "dropped_no_receiver"), 0, "{a}");
    assert_eq!(field(&a, "delivered"), field(&a, "published"), "{a}");
    assert!(received, "the replay server never received them");
    let r = read_json(&replay_stats).unwrap();
    assert_eq!(
        field(&r, "transitions_received"),
        field(&a, "published"),
        "{r}"
    );
}

/// A replay server of run `id` for at most 120 s, its counters in `stats`.
fn spawn_replay_server(config: &Path, id: &str, stats: &Path) -> Child {
    Command::new(bin("replay-server"))
        .arg("--config")
        .arg(config)
        .args(["--run-id", id, "--max-seconds", "120"])
        .arg("--stats")
        .arg(stats)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}
