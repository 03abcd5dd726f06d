//! `learner bc` on the fixture's demonstrations, then `actor eval` of the
//! policy-only checkpoint it writes (the LSTM state carried through each
//! episode).

use std::process::Command;
use std::time::Duration;
use system_tests::{bin, fixture, last_json_line, run_bounded, text};

#[test]
fn behaviour_cloning_trains_writes_a_policy_and_actor_eval_runs_it() {
    let f = fixture();
    let out = f.dir.join("bc-policy");
    let o = run_bounded(
        Command::new(bin("learner"))
            .args(["bc", "--config"])
            .arg(&f.config)
            .arg("--out")
            .arg(&out)
            .args([
                "--steps",
                "30",
                "--batch",
                "4",
                "--seq-len",
                "8",
                "--eval-every",
                "10",
            ]),
        Duration::from_secs(240),
    );
    assert!(o.status.success(), "{}", text(&o));
    let summary = last_json_line(&o);
    assert_eq!(summary["steps"], 30, "{summary}");
    for key in ["train_loss", "validation_loss"] {
        let v = summary[key].as_f64().unwrap_or(f64::NAN);
        assert!(v.is_finite() && v >= 0.0, "{key}: {summary}");
    }
    assert!(out.join("policy.blob").is_file() && out.join("policy.json").is_file());

    let e = run_bounded(
        Command::new(bin("actor"))
            .args(["eval", "--config"])
            .arg(&f.config)
            .arg("--checkpoint")
            .arg(&out)
            .args(["--episodes", "2", "--seed", "5", "--json"]),
        Duration::from_secs(240),
    );
    assert!(e.status.success(), "{}", text(&e));
    let eval = last_json_line(&e);
    assert_eq!(eval["episodes"], 2, "{eval}");
    assert!(eval["mean_return"].as_f64().is_some(), "{eval}");
}
