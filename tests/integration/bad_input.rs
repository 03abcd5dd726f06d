//! Bad input: one line naming the problem, a non-zero exit, nothing left.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;
use system_tests::*;

fn one_line_error(out: &std::process::Output) -> String {
    assert!(!out.status.success(), "expected a failure: {}", text(out));
    let stderr = String::from_utf8_lossy(&out.stderr).trim().to_owned();
    assert_eq!(
        stderr.lines().count(),
        1,
        "one line expected: {}",
        text(out)
    );
    stderr
}

#[test]
fn a_malformed_config_is_refused_by_every_process_naming_key_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("typo.toml");
    std::fs::write(&bad, "[d4pg]\nbatch_sise = 3\n").unwrap();
    let id = run_id("badcfg");
    let commands: Vec<Command> = vec![
        {
            let mut c = Command::new(bin("actor"));
            c.args(["run", "--run-id", &id, "--actor-id", "0", "--config"])
                .arg(&bad);
            c
        },
        {
            let mut c = Command::new(bin("learner"));
            c.args(["train", "--run-id", &id, "--config"]).arg(&bad);
            c
        },
        {
            let mut c = Command::new(bin("replay-server"));
            c.args(["--run-id", &id, "--config"]).arg(&bad);
            c
        },
        {
            let mut c = Command::new("bash");
            c.arg(repo_root().join("launch/local.sh"))
                .args(["--no-build", "--run-id", &id, "--run-dir"])
                .arg(dir.path().join("run"))
                .arg("--config")
                .arg(&bad);
            c
        },
    ];
    for mut cmd in commands {
        let out = run_bounded(&mut cmd, Duration::from_secs(60));
        let line = one_line_error(&out);
        assert!(
            line.contains("batch_sise") && line.contains("typo.toml"),
            "{cmd:?}: {line}"
        );
    }
    assert!(!dir.path().join("run").exists(), "local.sh started a run");
}

#[test]
fn a_missing_demonstrations_file_is_named() {
    let f = fixture();
    let missing = f.dir.join("no-such-demos.mcap");
    let config = write_config(
        &f.dir,
        "missing-demos.toml",
        &[("run.demos", &quote(&missing))],
    );
    let id = run_id("nodemos");
    let out = run_bounded(
        Command::new(bin("learner"))
            .args(["train", "--run-id", &id, "--run-dir"])
            .arg(f.dir.join(&id))
            .arg("--config")
            .arg(&config),
        Duration::from_secs(60),
    );
    let line = one_line_error(&out);
    assert!(
        line.contains("no-such-demos.mcap") && line.contains("not found"),
        "{line}"
    );
    let out = run_bounded(
        Command::new(bin("lockstep"))
            .args(["--steps", "1", "--config"])
            .arg(&config),
        Duration::from_secs(60),
    );
    let line = one_line_error(&out);
    assert!(line.contains("no-such-demos.mcap"), "{line}");
    assert_nothing_left(&f.dir.join(&id), &id);
}

#[test]
fn a_protocol_version_mismatch_names_both_versions() {
    let f = fixture();
    let id = run_id("version");
    let mut peer = Command::new(env!("CARGO_BIN_EXE_old-protocol-peer"))
        .arg(&id)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut ready = String::new();
    BufReader::new(peer.stdout.take().unwrap())
        .read_line(&mut ready)
        .unwrap();
    assert_eq!(ready.trim(), "ready");
    let ours = protocol::PROTOCOL_VERSION;
    let theirs = ours + 1;
    let replay = run_bounded(
        Command::new(bin("replay-server"))
            .args(["--run-id", &id, "--max-seconds", "20", "--config"])
            .arg(&f.config),
        Duration::from_secs(60),
    );
    let actor = run_bounded(
        Command::new(bin("actor"))
            .args([
                "run",
                "--run-id",
                &id,
                "--actor-id",
                "1",
                "--max-steps",
                "5",
                "--config",
            ])
            .arg(&f.config),
        Duration::from_secs(60),
    );
    signal(peer.id(), "KILL");
    let _ = peer.wait();
    for out in [&replay, &actor] {
        let line = one_line_error(out);
        assert!(
            line.contains("protocol version mismatch")
                && line.contains(&format!("version {ours}"))
                && line.contains(&format!("version {theirs}")),
            "{line}"
        );
    }
}

/// An actor whose id is beyond the config's `run.actors` (which sizes the
/// run's shared-memory services) is refused at start, naming its id, the
/// number and the file; so is `local.sh --actors` above the most a run's
/// services are sized for.
#[test]
fn actors_beyond_run_actors_are_refused_at_start_with_the_number() {
    let f = fixture();
    let id = run_id("beyond");
    let file = f.config.file_name().unwrap().to_string_lossy().into_owned();
    // The fixture's run.actors is 2: ids 0 and 1 train, 2 evaluates.
    for (actor_id, eval) in [("2", false), ("7", false), ("1", true)] {
        let mut c = Command::new(bin("actor"));
        c.args(["run", "--run-id", &id, "--actor-id", actor_id])
            .args(["--max-steps", "5", "--config"])
            .arg(&f.config);
        if eval {
            c.arg("--eval");
        }
        let line = one_line_error(&run_bounded(&mut c, Duration::from_secs(60)));
        assert!(
            line.contains(&format!("--actor-id {actor_id}"))
                && line.contains("run.actors = 2")
                && line.contains(&file),
            "{line}"
        );
    }
    let dir = tempfile::tempdir().unwrap();
    let out = run_bounded(
        Command::new("bash")
            .arg(repo_root().join("launch/local.sh"))
            .args([
                "--no-build",
                "--run-id",
                &id,
                "--actors",
                "1025",
                "--run-dir",
            ])
            .arg(dir.path().join("run"))
            .arg("--config")
            .arg(&f.config),
        Duration::from_secs(60),
    );
    let line = one_line_error(&out);
    assert!(
        line.contains("run.actors") && line.contains("1025") && line.contains("at most 1024"),
        "{line}"
    );
}
