//! The real `actor` binary: record-demos, render and bad arguments.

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
