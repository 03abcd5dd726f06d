//! The walker from proprioceptive state (`env.observation = "state"`,
//! dense reward): the walker's expert is trained this way. No
//! demonstrations are needed: `run.demos` points at a file that does not
//! exist.

use crate::runs::checked_summary;
use serde_json::Value;
use std::path::PathBuf;
use std::time::Duration;
use system_tests::*;

/// The smoke profile on the walker's state, with `run.demos` missing.
fn walker_config(name: &str) -> (PathBuf, PathBuf) {
    let f = fixture();
    let missing = f.dir.join(format!("{name}-no-demos.mcap"));
    let config = write_config(
        &f.dir,
        &format!("{name}.toml"),
        &[
            ("env.task", "\"walker\""),
            ("env.observation", "\"state\""),
            ("env.target_speed", "1.0"),
            ("imitation.reward", "\"dense\""),
            ("imitation.early_termination", "false"),
            ("run.demos", &quote(&missing)),
        ],
    );
    (config, missing)
}

#[test]
fn walker_state_lockstep_is_finite_and_reproducible_without_demos() {
    let (config, missing) = walker_config("walker-lockstep");
    let a = lockstep(&config, 12, 3);
    let b = lockstep(&config, 12, 3);
    assert_eq!(field(&a, "learner_steps"), 12);
    let critic = a["critic_loss"].as_array().unwrap();
    assert_eq!(critic.len(), 12);
    assert!(
        critic
            .iter()
            .all(|v| v.as_f64().is_some_and(f64::is_finite)),
        "{critic:?}"
    );
    assert!(
        critic.windows(2).any(|w| w[0] != w[1]),
        "the critic learns: {critic:?}"
    );
    for key in ["critic_loss", "policy_loss", "env_steps", "transitions"] {
        assert_eq!(a[key], b[key], "{key} differs between two runs with seed 3");
    }
    assert!(field(&a, "param_versions_applied") >= 2, "{a}");
    assert!(!missing.exists(), "nothing was recorded for a dense reward");
}

#[test]
fn walker_state_runs_distributed_and_evaluates_velocity() {
    let f = fixture();
    let (config, missing) = walker_config("walker-run");
    let id = run_id("walker");
    let dir = f.dir.join(&id);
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
            "30",
        ],
        Duration::from_secs(240),
    );
    assert!(out.status.success(), "{}", text(&out));
    let s = checked_summary(&dir, &id);
    assert!(field(&s, "learner_steps") >= 30, "{s}");
    assert_eq!(field(&s["transitions_dropped"], "malformed"), 0, "{s}");
    assert!(field(&s, "transitions_stored") >= 32, "{s}");
    assert!(!missing.exists(), "local.sh recorded no demonstrations");
    // Evaluation episodes (if the evaluator finished one in time) carry the
    // walker's mean velocity.
    let eval = std::fs::read_to_string(dir.join("eval.jsonl")).unwrap_or_default();
    for line in eval.lines() {
        let e: Value = serde_json::from_str(line).unwrap();
        assert!(
            e["mean_velocity"].as_f64().is_some_and(f64::is_finite),
            "{line}"
        );
    }
}
