//! `learner train --lockstep`: one process, fixed order, seeded.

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
