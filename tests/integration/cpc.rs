//! `learner cpc` on the fixture's demonstrations: the checkpoint it writes
//! and the figures its JSON line gives; a lockstep run with D on its
//! features; k-step conditioning in lockstep and through local.sh; bad
//! arguments and checkpoints refused by name.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use system_tests::{bin, fixture, last_json_line, quote, run_bounded, text, write_config};

/// The fixture's config with `features = "cpc"` and `cpc_checkpoint = dir`.
fn cpc_config(dir: &Path, name: &str) -> PathBuf {
    let f = fixture();
    write_config(
        &f.dir,
        name,
        &[
            ("run.demos", &quote(&f.demos)),
            ("imitation.features", "\"cpc\""),
            ("imitation.cpc_checkpoint", &quote(dir)),
        ],
    )
}

#[test]
fn cpc_trains_on_the_demonstrations_and_writes_a_checkpoint() {
    let f = fixture();
    let out = f.dir.join("cpc");
    let o = run_bounded(
        Command::new(bin("learner"))
            .args(["cpc", "--config"])
            .arg(&f.config)
            .arg("--out")
            .arg(&out)
            .args([
                "--steps",
                "20",
                "--batch",
                "4",
                "--seq-len",
                "6",
                "--predict",
                "2",
                "--dim",
                "16",
                "--eval-every",
                "10",
            ]),
        Duration::from_secs(240),
    );
    assert!(o.status.success(), "{}", text(&o));
    let summary = last_json_line(&o);
    assert_eq!(summary["steps"], 20, "{summary}");
    for key in ["train_loss", "validation_loss"] {
        let v = summary[key].as_f64().unwrap_or(f64::NAN);
        assert!(v.is_finite() && v > 0.0, "{key}: {summary}");
    }
    let acc = summary["validation_accuracy"].as_array().expect("per k");
    let chance = summary["chance"].as_array().expect("per k");
    assert_eq!((acc.len(), chance.len()), (2, 2), "{summary}");
    // (6 - k) * 4 candidates per anchor.
    assert!(
        (chance[0].as_f64().unwrap() - 1.0 / 20.0).abs() < 1e-6,
        "{summary}"
    );
    for a in acc {
        let a = a.as_f64().unwrap();
        assert!((0.0..=1.0).contains(&a), "{summary}");
    }
    for file in ["cpc.safetensors", "cpc.json", "config.toml"] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("cpc.json")).unwrap()).unwrap();
    assert_eq!(manifest["dim"], 16);
    assert_eq!(manifest["steps"], 2);
    assert_eq!(manifest["trained_steps"], 20);

    // Figure 5's matrix on non-expert episodes of the same task.
    let non_expert = f.dir.join("smoke-non-expert.mcap");
    let r = run_bounded(
        Command::new(bin("actor"))
            .args(["record-demos", "--task", "stack", "--split", "non-expert"])
            .args([
                "--episodes",
                "1",
                "--seed",
                "2000",
                "--image-size",
                "32",
                "--out",
            ])
            .arg(&non_expert),
        Duration::from_secs(120),
    );
    assert!(r.status.success(), "{}", text(&r));
    let matrix_json = f.dir.join("cpc-matrix.json");
    let m = run_bounded(
        Command::new(bin("learner"))
            .args(["cpc-matrix", "--checkpoint"])
            .arg(&out)
            .arg("--non-expert")
            .arg(&non_expert)
            .args(["--seq-len", "6", "--windows", "5", "--out"])
            .arg(&matrix_json),
        Duration::from_secs(120),
    );
    assert!(m.status.success(), "{}", text(&m));
    let written: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&matrix_json).unwrap()).unwrap();
    let split = &written["splits"][0];
    assert_eq!(split["split"], "non-expert", "{written}");
    assert_eq!(split["windows"], 5, "{written}");
    let rows = split["matrix"].as_array().expect("rows");
    assert_eq!(rows.len(), 2, "{written}");
    for row in rows {
        let row: Vec<f64> = row
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(row.len(), 2);
        assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-4, "{written}");
    }
    let diag = split["diagonal_mass"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&diag), "{written}");

    // D on the frozen CPC features, in a lockstep run (learner and actor
    // both build them from the checkpoint).
    let config = cpc_config(&out, "smoke-cpc.toml");
    let run = system_tests::lockstep(&config, 6, 3);
    assert_eq!(run["learner_steps"], 6, "{run}");
    let d_loss = run["d_loss"].as_array().expect("d_loss per step");
    assert!(
        d_loss
            .iter()
            .all(|v| v.as_f64().is_some_and(f64::is_finite)),
        "{run}"
    );

    // k-step prediction conditioning (Figure 5c): the actor sends W_2 c_t
    // with every frame, the replay server stores and batches it, the
    // learner's heads take it. A transition of the wrong length would be
    // dropped as malformed and no batch would come: 6 updates mean every
    // process agreed on the payload.
    let f = fixture();
    let conditioned = write_config(
        &f.dir,
        "smoke-cpc-condition.toml",
        &[
            ("run.demos", &quote(&f.demos)),
            ("imitation.cpc_checkpoint", &quote(&out)),
            ("imitation.cpc_dim", "16"),
            ("imitation.cpc_condition_k", "2"),
        ],
    );
    let run = system_tests::lockstep(&conditioned, 6, 3);
    assert_eq!(run["learner_steps"], 6, "{run}");
    for key in ["critic_loss", "policy_loss"] {
        let losses = run[key].as_array().expect("per step");
        assert!(
            losses
                .iter()
                .all(|v| v.as_f64().is_some_and(f64::is_finite)),
            "{key}: {run}"
        );
    }
    // The same, distributed: local.sh with 2 actors and the evaluator, each
    // computing its own W_2 c_t; the replay server stores every transition
    // (none malformed), the learner trains on them, the counters reconcile
    // and the final evaluation (`actor eval`, conditioned too) runs.
    let id = system_tests::run_id("cpc-condition");
    let dir = f.dir.join(&id);
    let o = system_tests::run_local(
        &[
            "--config",
            conditioned.to_str().unwrap(),
            "--actors",
            "2",
            "--run-id",
            &id,
            "--run-dir",
            dir.to_str().unwrap(),
            "--learner-steps",
            "10",
            "--final-eval",
            "1",
        ],
        Duration::from_secs(240),
    );
    assert!(o.status.success(), "{}", text(&o));
    let s = crate::runs::checked_summary(&dir, &id);
    assert!(s["learner_steps"].as_u64().unwrap() >= 10, "{s}");
    assert_eq!(s["transitions_dropped"]["malformed"], 0, "{s}");
    assert!(s["transitions_stored"].as_u64().unwrap() > 0, "{s}");
    assert_eq!(s["final_eval"]["episodes"], 1, "{s}");

    // The checkpoint's width must be the config's.
    let wrong = write_config(
        &f.dir,
        "smoke-cpc-condition-dim.toml",
        &[
            ("run.demos", &quote(&f.demos)),
            ("imitation.cpc_checkpoint", &quote(&out)),
            ("imitation.cpc_dim", "32"),
            ("imitation.cpc_condition_k", "2"),
        ],
    );
    let o = run_bounded(
        Command::new(bin("lockstep"))
            .args(["--steps", "2", "--config"])
            .arg(&wrong),
        Duration::from_secs(60),
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("imitation.cpc_dim"), "{err}");
}

#[test]
fn a_missing_cpc_checkpoint_is_refused_naming_key_and_directory() {
    let f = fixture();
    let missing = f.dir.join("no-such-cpc");
    let config = cpc_config(&missing, "smoke-cpc-missing.toml");
    let o = run_bounded(
        Command::new(bin("lockstep"))
            .args(["--steps", "2", "--config"])
            .arg(&config),
        Duration::from_secs(60),
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("imitation.cpc_checkpoint"), "{err}");
    assert!(err.contains("no-such-cpc"), "{err}");
}

#[test]
fn cpc_refuses_windows_too_short_to_predict() {
    let f = fixture();
    let o = run_bounded(
        Command::new(bin("learner"))
            .args(["cpc", "--config"])
            .arg(&f.config)
            .arg("--out")
            .arg(f.dir.join("cpc-short"))
            .args(["--seq-len", "3", "--predict", "3"]),
        Duration::from_secs(60),
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--seq-len 3 must exceed --predict 3"), "{err}");
}
