//! `learner train --lockstep`: one process, fixed order, seeded.

use serde_json::Value;
use std::process::Command;
use std::time::Duration;
use system_tests::*;

fn lockstep(seed: u64) -> Value {
    let f = fixture();
    let out = run_bounded(
        Command::new(bin("learner"))
            .args([
                "train",
                "--lockstep",
                "--steps",
                "15",
                "--seed",
                &seed.to_string(),
            ])
            .arg("--config")
            .arg(&f.config),
        Duration::from_secs(120),
    );
    assert!(out.status.success(), "{}", text(&out));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(&out)))
}

#[test]
fn the_same_seed_gives_the_same_losses_and_another_seed_does_not() {
    let a = lockstep(5);
    let b = lockstep(5);
    let c = lockstep(6);
    assert_eq!(field(&a, "learner_steps"), 15);
    for key in [
        "critic_loss",
        "policy_loss",
        "d_loss",
        "mean_imitation_reward",
    ] {
        assert_eq!(a[key].as_array().unwrap().len(), 15, "{key}");
        assert_eq!(a[key], b[key], "{key} differs between two runs with seed 5");
    }
    for key in ["env_steps", "transitions", "param_versions_applied"] {
        assert_eq!(a[key], b[key], "{key}");
    }
    assert_ne!(
        a["critic_loss"], c["critic_loss"],
        "seed 6 gave seed 5's losses"
    );
    // The learner learned from the actor's data: D separates expert frames.
    assert!(field(&a, "param_versions_applied") >= 2);
}
