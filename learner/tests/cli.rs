//! The real `learner` binary on its script-facing commands: config-get,
//! config-set and bench, with good and bad input.
//!
//! Having an integration test here also makes `cargo test --workspace`
//! build `target/release/learner`, which the cross-process tests in
//! `tests/` start.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn learner(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_learner"))
        .env("RUST_LOG", "warn")
        .args(args)
        .output()
        .expect("the learner binary runs")
}

fn stdout(output: &Output) -> String {
    String::from_utf8_lossy(&output.stdout).into_owned()
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

fn smoke_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml")
}

#[test]
fn config_get_prints_the_values_of_the_file_and_the_defaults() {
    let config = smoke_config();
    let out = learner(&[
        "config-get",
        "--config",
        config.to_str().unwrap(),
        "env.image_size",
        "d4pg.batch_size",
        "run.actors",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let lines: Vec<String> = stdout(&out).lines().map(str::to_owned).collect();
    assert_eq!(lines, ["32", "8", "2"], "{}", stdout(&out));
}

#[test]
fn config_set_writes_a_copy_that_config_get_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("copy.toml");
    let config = smoke_config();
    let out = learner(&[
        "config-set",
        "--config",
        config.to_str().unwrap(),
        "--out",
        copy.to_str().unwrap(),
        "d4pg.batch_size=16",
        "run.actors=3",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let out = learner(&[
        "config-get",
        "--config",
        copy.to_str().unwrap(),
        "d4pg.batch_size",
        "run.actors",
        "env.image_size",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let lines: Vec<String> = stdout(&out).lines().map(str::to_owned).collect();
    assert_eq!(lines, ["16", "3", "32"]);
}

#[test]
fn a_bad_key_or_value_is_refused_naming_the_file_and_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[d4pg]\nbatch_sise = 8\n").unwrap();
    let out = learner(&["config-get", "--config", bad.to_str().unwrap(), "run.seed"]);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(err.contains("bad.toml"), "{err}");
    assert!(err.contains("batch_sise"), "{err}");

    let config = smoke_config();
    let copy = dir.path().join("copy.toml");
    let out = learner(&[
        "config-set",
        "--config",
        config.to_str().unwrap(),
        "--out",
        copy.to_str().unwrap(),
        "d4pg.batch_size=\"many\"",
    ]);
    assert!(!out.status.success(), "a string batch size was accepted");
    assert!(stderr(&out).contains("batch_size"), "{}", stderr(&out));
    assert!(!copy.exists(), "a refused config-set left a file behind");
}

#[test]
fn bench_on_the_smoke_profile_prints_figures() {
    let config = smoke_config();
    let out = learner(&[
        "bench",
        "--config",
        config.to_str().unwrap(),
        "--iters",
        "2",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    let line = text.lines().last().expect("a JSON line");
    let figures: serde_json::Value =
        serde_json::from_str(line).unwrap_or_else(|e| panic!("not JSON ({e}): {line}"));
    assert_eq!(figures["updates"], 2, "{figures}");
    assert_eq!(figures["batch_size"], 8, "{figures}");
    let update_ms = figures["update_ms"].as_f64().expect("update_ms");
    assert!(update_ms > 0.0 && update_ms.is_finite(), "{figures}");
    let loss = figures["last_critic_loss"]
        .as_f64()
        .expect("last_critic_loss");
    assert!(loss.is_finite(), "{figures}");
}
