//! A learner-host bridge refuses an actor host of another protocol version
//! or run id, and the actor host's error names both sides' values; a
//! matching peer gets the run's config and its first free actor id.

use bridge::ChildGuard;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_owned()
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn hello(endpoint: &str, run_id: &str, extra: &[&str]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_bridge"));
    c.args([
        "hello",
        "--connect",
        endpoint,
        "--run-id",
        run_id,
        "--host",
        "b",
        "--timeout",
        "20",
    ])
    .args(extra);
    let start = Instant::now();
    let out = c.output().unwrap();
    assert!(start.elapsed() < Duration::from_secs(60));
    out
}

#[test]
fn a_peer_of_another_version_or_run_id_is_refused_naming_both() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let run_id = format!("t{}-bridge-refusal", std::process::id());
    let config = repo().join("configs/smoke.toml");
    let learner = ChildGuard(
        Command::new(env!("CARGO_BIN_EXE_bridge"))
            .args(["learner-host", "--config"])
            .arg(&config)
            .args(["--run-id", &run_id, "--run-dir"])
            .arg(dir.path())
            .args(["--listen", &endpoint, "--local-actors", "1", "--host", "a"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );

    let ok = hello(
        &endpoint,
        &run_id,
        &[
            "--write-config",
            dir.path().join("got.toml").to_str().unwrap(),
        ],
    );
    let stdout = String::from_utf8_lossy(&ok.stdout);
    assert!(
        ok.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let answer: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(answer["local_actors"], 1);
    assert_eq!(answer["run_id"], run_id.as_str());
    assert_eq!(
        std::fs::read_to_string(dir.path().join("got.toml")).unwrap(),
        std::fs::read_to_string(&config).unwrap(),
        "the actor host gets the learner host's config text"
    );

    let other_run = hello(&endpoint, "another-run", &[]);
    let e = String::from_utf8_lossy(&other_run.stderr);
    assert!(!other_run.status.success());
    assert!(
        e.contains("`another-run`") && e.contains(&format!("`{run_id}`")),
        "{e}"
    );

    let old = hello(&endpoint, &run_id, &["--claim-version", "999"]);
    let e = String::from_utf8_lossy(&old.stderr);
    assert!(!old.status.success());
    let ours = protocol::PROTOCOL_VERSION.to_string();
    assert!(
        e.contains("protocol version 999") && e.contains(&ours),
        "{e}"
    );
    drop(learner);
}

#[test]
fn no_learner_host_is_an_error_naming_the_endpoint() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let out = Command::new(env!("CARGO_BIN_EXE_bridge"))
        .args([
            "hello",
            "--connect",
            &endpoint,
            "--run-id",
            "r",
            "--timeout",
            "2",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(e.contains(&endpoint), "{e}");
}
