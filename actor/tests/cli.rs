//! The real `actor` binary: record-demos, render, eval, export-policy and
//! bad arguments.

use demos::{DemoReader, Split};
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn actor() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_actor"));
    command.env("RUST_LOG", "warn");
    command
}

fn run(args: &[&str]) -> Output {
    actor().args(args).output().expect("the actor binary runs")
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// The last stdout line, parsed as JSON.
fn last_json_line(output: &Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&output.stdout);
    let line = stdout.lines().last().expect("stdout has a line");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("not JSON ({e}): {line}"))
}

#[test]
fn record_demos_writes_a_dataset_the_reader_loads() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("train.mcap");
    let output = run(&[
        "record-demos",
        "--task",
        "stack",
        "--split",
        "train",
        "--episodes",
        "2",
        "--seed",
        "40",
        "--image-size",
        "32",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    let summary = last_json_line(&output);
    let keys: Vec<&str> = summary
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    assert_eq!(keys.len(), 4, "{summary}");
    for key in ["episodes", "successes", "frames", "seconds"] {
        assert!(summary.get(key).is_some(), "{key} missing: {summary}");
    }
    assert_eq!(summary["episodes"], 2);

    let reader = DemoReader::open(&out).unwrap();
    assert!(reader.recovery().is_none());
    assert_eq!(reader.info().task, "stack");
    assert_eq!((reader.info().width, reader.info().height), (32, 32));
    assert_eq!(reader.info().action_dim, 9);
    let episodes = reader.episodes();
    assert_eq!(episodes.len(), 2);
    assert_eq!(
        episodes
            .iter()
            .map(|e| (e.index, e.seed))
            .collect::<Vec<_>>(),
        [(0, 40), (1, 41)]
    );
    assert!(episodes.iter().all(|e| e.split == Split::Train));
    let successes = episodes.iter().filter(|e| e.success).count();
    assert_eq!(summary["successes"], successes);
    assert_eq!(summary["frames"], reader.frame_count());

    for record in episodes {
        assert!(record.length >= 1 && record.length <= 500);
        let frames = reader.load_frames(record.index).unwrap();
        assert_eq!(frames.count, record.length as usize);
        // The scene moves: the last frame differs from the first.
        assert_ne!(frames.frame(0), frames.frame(frames.count - 1));
        let steps = reader.load_steps(record.index).unwrap();
        assert!(steps.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
        assert_eq!(steps.block_poses[0].len(), 2, "orange and pink");
        // A successful demonstration ends at the final reward stage.
        if record.success {
            assert_eq!(*steps.dense_rewards.last().unwrap(), 1.25);
        }
    }
}

#[test]
fn a_recording_killed_mid_way_keeps_its_complete_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("killed.mcap");
    let mut child = actor()
        .args([
            "record-demos",
            "--task",
            "stack",
            "--split",
            "non-expert",
            "--episodes",
            "1000",
            "--image-size",
            "16",
            "--max-steps",
            "20",
            "--out",
            out.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wait (bounded) until at least two episodes are on disk.
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let complete = DemoReader::open(&out)
            .map(|r| r.episodes().len())
            .unwrap_or(0);
        if complete >= 2 {
            break;
        }
        assert!(child.try_wait().unwrap().is_none(), "recorder exited early");
        assert!(Instant::now() < deadline, "no episode written in 300 s");
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap(); // SIGKILL: no summary, no footer
    child.wait().unwrap();

    let reader = DemoReader::open(&out).unwrap();
    assert!(reader.episodes().len() >= 2);
    assert!(
        reader.recovery().is_some(),
        "a killed recording has no footer"
    );
    for (i, record) in reader.episodes().iter().enumerate() {
        assert_eq!(record.index as usize, i);
        assert_eq!(record.length, 20);
        assert_eq!(record.split, Split::NonExpert);
        assert_eq!(reader.load_frames(record.index).unwrap().count, 20);
    }
}

fn read_png(path: &Path) -> (png::OutputInfo, Vec<u8>) {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut reader = png::Decoder::new(file).read_info().unwrap();
    let mut data = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut data).unwrap();
    data.truncate(info.buffer_size());
    (info, data)
}

#[test]
fn render_writes_a_png_of_the_agent_view() {
    let dir = tempfile::tempdir().unwrap();
    for (task, size, expected) in [("stack", Some("48"), 48), ("walker", None, 64)] {
        let out = dir.path().join(format!("{task}.png"));
        let mut args = vec![
            "render",
            "--task",
            task,
            "--seed",
            "3",
            "--out",
            out.to_str().unwrap(),
        ];
        if let Some(size) = size {
            args.extend(["--image-size", size]);
        }
        let output = run(&args);
        assert!(output.status.success(), "{task}: {}", stderr(&output));
        assert_eq!(last_json_line(&output)["width"], expected);

        let (info, data) = read_png(&out);
        assert_eq!((info.width, info.height), (expected, expected));
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        assert_eq!(data.len(), (expected * expected * 3) as usize);
        let distinct: std::collections::HashSet<&[u8]> = data.chunks(3).collect();
        assert!(distinct.len() > 4, "{task}: the frame is nearly uniform");
    }

    // Another seed moves the blocks: a different frame.
    let a = dir.path().join("a.png");
    let b = dir.path().join("b.png");
    for (seed, path) in [("1", &a), ("2", &b)] {
        let output = run(&[
            "render",
            "--task",
            "stack",
            "--seed",
            seed,
            "--image-size",
            "48",
            "--out",
            path.to_str().unwrap(),
        ]);
        assert!(output.status.success(), "{}", stderr(&output));
    }
    assert_ne!(read_png(&a).1, read_png(&b).1);
}

#[test]
fn bad_arguments_fail_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.mcap");
    let out = out.to_str().unwrap();
    let cases: [(&[&str], &str); 5] = [
        (
            &[
                "record-demos",
                "--task",
                "stack",
                "--split",
                "bogus",
                "--episodes",
                "1",
                "--out",
                out,
            ],
            "bogus",
        ),
        (
            &[
                "record-demos",
                "--task",
                "walker",
                "--split",
                "train",
                "--episodes",
                "1",
                "--out",
                out,
            ],
            "scripted expert",
        ),
        (
            &[
                "record-demos",
                "--task",
                "stack",
                "--split",
                "train",
                "--episodes",
                "0",
                "--out",
                out,
            ],
            "--episodes",
        ),
        (
            &[
                "record-demos",
                "--task",
                "stack",
                "--split",
                "train",
                "--episodes",
                "1",
                "--out",
                "/nonexistent-dir/x.mcap",
            ],
            "/nonexistent-dir",
        ),
        (
            &[
                "render",
                "--task",
                "stack",
                "--image-size",
                "3",
                "--out",
                out,
            ],
            "image-size",
        ),
    ];
    for (args, needle) in cases {
        let output = run(args);
        assert!(!output.status.success(), "{args:?} succeeded");
        let message = stderr(&output);
        let first = message.lines().next().unwrap_or_default();
        assert!(
            first.contains(needle),
            "{args:?}: first line {first:?} lacks {needle:?}"
        );
    }
    assert!(!Path::new(out).exists());
}

#[test]
fn the_same_seed_records_the_same_frames() {
    let dir = tempfile::tempdir().unwrap();
    let record = |name: &str, seed: &str| {
        let out = dir.path().join(name);
        let output = run(&[
            "record-demos",
            "--task",
            "stack",
            "--split",
            "validation",
            "--episodes",
            "1",
            "--seed",
            seed,
            "--image-size",
            "24",
            "--max-steps",
            "60",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(output.status.success(), "{}", stderr(&output));
        let reader = DemoReader::open(&out).unwrap();
        (
            reader.load_frames(0).unwrap(),
            reader.load_steps(0).unwrap(),
        )
    };
    let first = record("a.mcap", "7");
    let again = record("b.mcap", "7");
    let other = record("c.mcap", "8");
    assert_eq!(first, again);
    assert_ne!(first.0, other.0);
}

/// A walker-from-state config with small networks, and an (untrained)
/// checkpoint of its learner.
fn walker_policy(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let config_path = dir.join("walker.toml");
    std::fs::write(
        &config_path,
        "[env]\ntask = \"walker\"\nobservation = \"state\"\nepisode_steps = 15\n\
         target_speed = 1.0\n[network]\nfeature_dim = 16\nhead_hidden = [16]\n\
         [d4pg]\nbatch_size = 4\natoms = 11\n[imitation]\nreward = \"dense\"\n",
    )
    .unwrap();
    let checkpoint = dir.join("checkpoint");
    save_checkpoint(&config_path, &checkpoint);
    (config_path, checkpoint)
}

/// A learner checkpoint of `config_path`'s networks after one update on a
/// zero batch (nearly their initialisation) in `checkpoint`.
fn save_checkpoint(config_path: &Path, checkpoint: &Path) {
    let config = protocol::Config::from_file(config_path).unwrap();
    let mut learner = agent::Learner::new(&config).unwrap();
    // One update first: the learner checkpoints only after updates (its
    // Adam state exists from the first one on).
    let mut batch = agent::BatchBuffers::zeros(&config);
    batch.steps.iter_mut().for_each(|k| *k = 1);
    let expert = vec![0u8; config.d4pg.batch_size * config.observation_len()];
    learner.update(&batch.as_batch(), &expert, &[]).unwrap();
    learner.save_checkpoint(checkpoint).unwrap();
}

#[test]
fn record_demos_of_the_walker_runs_its_state_policy() {
    let dir = tempfile::tempdir().unwrap();
    let (config, checkpoint) = walker_policy(dir.path());
    let record = |out: &Path| {
        run(&[
            "record-demos",
            "--task",
            "walker",
            "--split",
            "train",
            "--episodes",
            "2",
            "--seed",
            "9",
            "--image-size",
            "32",
            "--policy",
            checkpoint.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let out = dir.path().join("walker.mcap");
    let output = record(&out);
    assert!(output.status.success(), "{}", stderr(&output));
    let summary = last_json_line(&output);
    assert_eq!(summary["episodes"], 2);
    assert_eq!(
        summary["frames"], 30,
        "env.episode_steps of the config: {summary}"
    );
    assert!(summary["mean_velocity"].as_f64().is_some(), "{summary}");
    assert!(
        summary["mean_return"].as_f64().is_some_and(|r| r > 0.0),
        "{summary}"
    );
    let reader = DemoReader::open(&out).unwrap();
    assert_eq!(reader.info().task, "walker");
    assert_eq!((reader.info().width, reader.info().height), (32, 32));
    assert_eq!(reader.info().action_dim, 6);
    let episodes: Vec<_> = reader.episodes().to_vec();
    assert_eq!(episodes.len(), 2);
    for e in &episodes {
        assert_eq!(e.length, 15);
        assert_eq!(e.split, Split::Train);
        let frames = reader.load_frames(e.index).unwrap();
        assert_eq!(frames.data.len(), 15 * 32 * 32 * 3);
        // The camera follows a moving body: frames change over the episode.
        assert_ne!(frames.data[..32 * 32 * 3], frames.data[14 * 32 * 32 * 3..]);
    }
    // The policy is deterministic and so is the physics: the same seeds
    // record the same frames.
    let again = dir.path().join("again.mcap");
    assert!(record(&again).status.success());
    let other = DemoReader::open(&again).unwrap();
    for e in &episodes {
        assert_eq!(
            reader.load_frames(e.index).unwrap().data,
            other.load_frames(e.index).unwrap().data
        );
    }

    // Without --policy the walker has nothing to record.
    let output = run(&[
        "record-demos",
        "--task",
        "walker",
        "--split",
        "train",
        "--episodes",
        "1",
        "--config",
        config.to_str().unwrap(),
        "--out",
        dir.path().join("none.mcap").to_str().unwrap(),
    ]);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("--policy"), "{}", stderr(&output));
}

fn smoke_config() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml")
}

#[test]
fn eval_runs_a_checkpoint_policy_and_its_exported_policy_alike() {
    let dir = tempfile::tempdir().unwrap();
    let config = smoke_config();
    let checkpoint = dir.path().join("checkpoint");
    save_checkpoint(&config, &checkpoint);
    let eval = |checkpoint: &Path, extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--episodes",
            "2",
            "--seed",
            "5",
        ];
        args.extend_from_slice(extra);
        run(&args)
    };
    let output = eval(&checkpoint, &["--json"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let summary = last_json_line(&output);
    assert_eq!(summary["episodes"], 2, "{summary}");
    assert_eq!(summary["seed"], 5);
    assert_eq!(summary["learner_step"], 1);
    assert_eq!(summary["task"], "stack");
    assert_eq!(summary["observation"], "pixels");
    assert_eq!(
        summary["episode_steps"], 40,
        "eval.episode_steps: {summary}"
    );
    let rate = summary["success_rate"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&rate), "{summary}");
    assert!(summary["mean_return"].as_f64().unwrap().is_finite());
    assert!(summary["mean_dense_stage"].as_f64().is_some(), "{summary}");
    assert!(summary["mean_velocity"].is_null(), "Jaco: {summary}");
    // Each episode's figures, in order: the means are theirs.
    let episodes = summary["per_episode"].as_array().expect("per_episode");
    assert_eq!(episodes.len(), 2, "{summary}");
    for (i, e) in episodes.iter().enumerate() {
        assert_eq!(
            e["seed"].as_u64(),
            Some(actor::run::eval_episode_seed(5, i as u64)),
            "episode {i}: {summary}"
        );
    }
    let of = |key: &str| -> Vec<f64> {
        episodes
            .iter()
            .map(|e| e[key].as_f64().unwrap_or_else(|| panic!("{key}: {e}")))
            .collect()
    };
    let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
    assert_eq!(
        mean(of("dense_stage")),
        summary["mean_dense_stage"].as_f64().unwrap()
    );
    assert_eq!(mean(of("return")), summary["mean_return"].as_f64().unwrap());
    let successes = episodes.iter().filter(|e| e["success"] == true).count();
    assert_eq!(successes as f64 / 2.0, rate, "{summary}");
    assert!(
        episodes.iter().all(|e| e["mean_velocity"].is_null()),
        "Jaco: {summary}"
    );
    assert!(
        summary["checkpoint"]
            .as_str()
            .unwrap()
            .ends_with("step-000000000001"),
        "the newest checkpoint of the directory: {summary}"
    );
    // The policy and the physics are deterministic.
    assert_eq!(last_json_line(&eval(&checkpoint, &["--json"])), summary);
    // Episode i is the same episode whatever the count: per_episode is in order.
    let one = run(&[
        "eval",
        "--config",
        config.to_str().unwrap(),
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--episodes",
        "1",
        "--seed",
        "5",
        "--json",
    ]);
    assert!(one.status.success(), "{}", stderr(&one));
    let first = last_json_line(&one);
    assert_eq!(first["per_episode"][0], episodes[0], "{first}");

    // The policy alone: a fraction of the checkpoint, the same episodes.
    let policy = dir.path().join("policy");
    let output = run(&[
        "export-policy",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--out",
        policy.to_str().unwrap(),
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    let export = last_json_line(&output);
    assert_eq!(export["learner_step"], 1, "{export}");
    let blob_bytes = std::fs::metadata(policy.join("policy.blob")).unwrap().len();
    assert_eq!(export["bytes"], blob_bytes);
    let params_bytes = std::fs::metadata(
        checkpoint
            .join("step-000000000001")
            .join("params.safetensors"),
    )
    .unwrap()
    .len();
    assert!(
        blob_bytes * 2 < params_bytes,
        "policy {blob_bytes} bytes, checkpoint parameters {params_bytes}"
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(policy.join("policy.json")).unwrap()).unwrap();
    assert_eq!(manifest["learner_step"], 1);
    let output = eval(&policy, &["--json"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let mut from_policy = last_json_line(&output);
    assert_eq!(from_policy["checkpoint"], policy.to_str().unwrap());
    from_policy["checkpoint"] = summary["checkpoint"].clone();
    assert_eq!(from_policy, summary);

    // Without --json: one readable line.
    let output = eval(&policy, &[]);
    assert!(output.status.success(), "{}", stderr(&output));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert_eq!(stdout.lines().count(), 1, "{stdout}");
    assert!(stdout.contains("success rate"), "{stdout}");
    assert!(stdout.contains("learner step 1"), "{stdout}");
}

/// `configs/smoke.toml` at 64x64 with D on the committed CPC model's
/// features (`docs/experiments/cpc-jaco-convs1/`: 128 values, where the
/// torso has 32) and, with `condition_k > 0`, the policy and critic
/// conditioned on `W_k c_t`: the cpc and cpc-condition arms of
/// experiments/fig4-jaco.toml in small.
fn cpc_config(dir: &Path, condition_k: usize) -> std::path::PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let text = std::fs::read_to_string(smoke_config())
        .unwrap()
        .replace("image_size = 32", "image_size = 64");
    let cpc = root.join("docs/experiments/cpc-jaco-convs1/checkpoint");
    let path = dir.join(format!("cpc-k{condition_k}.toml"));
    std::fs::write(
        &path,
        format!(
            "{text}\n[imitation]\nreward = \"sparse-imitation\"\nfeatures = \"cpc\"\n\
             cpc_checkpoint = {:?}\ncpc_condition_k = {condition_k}\n",
            cpc.to_str().unwrap()
        ),
    )
    .unwrap();
    path
}

#[test]
fn eval_and_export_policy_run_policies_trained_on_cpc_features() {
    // D's head on CPC features is wider than on the torso's: a policy
    // built with value features refused the checkpoint (its
    // discriminator.fc0.weight is [1, 128], not [1, 32]).
    let dir = tempfile::tempdir().unwrap();
    for k in [0, 5] {
        let config = cpc_config(dir.path(), k);
        let checkpoint = dir.path().join(format!("checkpoint-k{k}"));
        save_checkpoint(&config, &checkpoint);
        let eval = |checkpoint: &Path| {
            let output = run(&[
                "eval",
                "--config",
                config.to_str().unwrap(),
                "--checkpoint",
                checkpoint.to_str().unwrap(),
                "--episodes",
                "1",
                "--seed",
                "3",
                "--json",
            ]);
            assert!(output.status.success(), "k = {k}: {}", stderr(&output));
            last_json_line(&output)
        };
        let summary = eval(&checkpoint);
        assert_eq!(summary["episodes"], 1, "{summary}");
        assert_eq!(summary["learner_step"], 1, "{summary}");
        let policy = dir.path().join(format!("policy-k{k}"));
        let output = run(&[
            "export-policy",
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--out",
            policy.to_str().unwrap(),
        ]);
        assert!(output.status.success(), "k = {k}: {}", stderr(&output));
        // The policy keeps the frozen CPC encoder D reads (cpc.encoder.*).
        let blob = std::fs::read(policy.join("policy.blob")).unwrap();
        let name = b"cpc.encoder.fc.weight";
        assert!(
            blob.windows(name.len()).any(|w| w == name),
            "k = {k}: the policy blob names no CPC encoder tensor"
        );
        let mut from_policy = eval(&policy);
        from_policy["checkpoint"] = summary["checkpoint"].clone();
        assert_eq!(from_policy, summary, "k = {k}");
    }
}

#[test]
fn eval_writes_its_episodes_as_a_video_foxglove_plays() {
    let dir = tempfile::tempdir().unwrap();
    let config = smoke_config();
    let checkpoint = dir.path().join("checkpoint");
    save_checkpoint(&config, &checkpoint);
    let video = dir.path().join("eval.mcap");
    let output = run(&[
        "eval",
        "--config",
        config.to_str().unwrap(),
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--episodes",
        "2",
        "--seed",
        "3",
        "--json",
        "--video",
        video.to_str().unwrap(),
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    let summary = last_json_line(&output);
    let reader = DemoReader::open(&video).unwrap();
    assert!(reader.recovery().is_none());
    assert_eq!(reader.info().task, "stack");
    assert_eq!((reader.info().width, reader.info().height), (32, 32));
    assert_eq!(reader.info().action_dim, 9);
    let episodes = reader.episodes().to_vec();
    assert_eq!(episodes.len(), 2);
    let successes = episodes.iter().filter(|e| e.success).count() as f64;
    assert_eq!(summary["success_rate"].as_f64().unwrap(), successes / 2.0);
    for e in &episodes {
        assert_eq!(e.split, Split::NonExpert);
        assert_eq!(e.length, 40, "eval.episode_steps frames");
        assert!(
            e.seed >= 1 << 63,
            "an evaluation seed, never a training one"
        );
        let frames = reader.load_frames(e.index).unwrap();
        assert_eq!(frames.data.len(), 40 * 32 * 32 * 3);
        assert!(frames.data.iter().any(|&p| p != 0), "rendered frames");
        let steps = reader.load_steps(e.index).unwrap();
        assert_eq!(steps.actions.len(), 40 * 9);
        assert!(steps.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
    }
    assert_ne!(episodes[0].seed, episodes[1].seed);
}

#[test]
fn eval_errors_name_the_checkpoint_file() {
    let dir = tempfile::tempdir().unwrap();
    let config = smoke_config();
    let eval = |config: &Path, checkpoint: &Path| {
        run(&[
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--episodes",
            "1",
        ])
    };
    let missing = dir.path().join("nothing-here");
    let output = eval(&config, &missing);
    assert!(!output.status.success());
    let text = stderr(&output);
    assert!(text.contains("nothing-here"), "{text}");
    assert!(text.contains("no such directory"), "{text}");
    assert_eq!(text.lines().count(), 1, "one line: {text}");

    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let text = stderr(&eval(&config, &empty));
    assert!(text.contains("empty") && text.contains("LATEST"), "{text}");

    // A checkpoint of other networks than the config's.
    let checkpoint = dir.path().join("checkpoint");
    save_checkpoint(&config, &checkpoint);
    let policy = dir.path().join("policy");
    assert!(
        run(&[
            "export-policy",
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--out",
            policy.to_str().unwrap(),
        ])
        .status
        .success()
    );
    let wider = dir.path().join("wider.toml");
    let text = std::fs::read_to_string(&config)
        .unwrap()
        .replace("feature_dim = 32", "feature_dim = 24");
    std::fs::write(&wider, text).unwrap();
    let output = eval(&wider, &checkpoint);
    assert!(!output.status.success());
    let text = stderr(&output);
    assert!(text.contains("params.safetensors"), "{text}");
    assert!(text.contains("shape"), "{text}");
    let output = eval(&wider, &policy);
    assert!(!output.status.success());
    let text = stderr(&output);
    assert!(
        text.contains(policy.join("policy.blob").to_str().unwrap()),
        "{text}"
    );
    assert!(text.contains("shape"), "{text}");
}
