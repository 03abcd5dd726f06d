//! `lockstep`: one process, fixed order, seeded.

use serde_json::Value;
use system_tests::*;

fn lockstep(seed: u64) -> Value {
    system_tests::lockstep(&fixture().config, 15, seed)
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

/// Lockstep runs the production replay path: every batch the learner used
/// went through the replay server's credits and its rate limiter (a
/// lockstep that sampled the table directly would leave the limiter's
/// counters at zero), and the actor's link delivered every transition.
#[test]
fn lockstep_batches_pass_the_rate_limiter_and_the_credits() {
    let a = lockstep(7);
    let steps = field(&a, "learner_steps");
    let batches = field(&a, "batches_sampled");
    // The learner holds up to 2 credits: at most 2 batches beyond its steps.
    assert!(
        batches >= steps && batches <= steps + 2,
        "{batches} batches for {steps} steps"
    );
    let out = std::process::Command::new(bin("learner"))
        .args(["config-get", "--config"])
        .arg(&fixture().config)
        .arg("d4pg.batch_size")
        .output()
        .unwrap();
    let batch_size: u64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    assert_eq!(field(&a, "rate_limiter_samples"), batches * batch_size);
    assert_eq!(
        field(&a, "rate_limiter_inserts"),
        field(&a, "items_inserted")
    );
    assert!(field(&a, "items_inserted") > 0);
    assert_eq!(field(&a, "transitions_dropped"), 0);
}
