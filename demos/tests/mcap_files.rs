//! Real MCAP files written to a temporary directory and read back.

use demos::{DatasetInfo, DemoError, DemoReader, DemoStep, DemoWriter, EpisodeRecord, Split};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const WIDTH: u32 = 16;
const HEIGHT: u32 = 12;
const ACTION_DIM: usize = 9;

fn info() -> DatasetInfo {
    DatasetInfo {
        task: "stack".to_string(),
        width: WIDTH,
        height: HEIGHT,
        action_dim: ACTION_DIM as u32,
    }
}

/// A frame that differs in every pixel between (episode, step) pairs.
fn frame(episode: u32, step: u32) -> Vec<u8> {
    (0..(WIDTH * HEIGHT * 3))
        .map(|i| (i.wrapping_mul(7) ^ (episode * 31 + step * 3)) as u8)
        .collect()
}

fn action(episode: u32, step: u32) -> Vec<f32> {
    (0..ACTION_DIM)
        .map(|j| ((episode * 100 + step) as f32 * 0.01 + j as f32 * 0.1).sin())
        .collect()
}

fn qpos(episode: u32, step: u32) -> Vec<f64> {
    (0..5)
        .map(|j| episode as f64 + step as f64 * 1e-3 + j as f64 * 0.125)
        .collect()
}

fn pose(step: u32) -> [f64; 7] {
    [0.1, -0.2, step as f64 * 0.01, 1.0, 0.0, 0.0, 0.0]
}

fn write_episode(writer: &mut DemoWriter, index: u32, split: Split, length: u32) {
    writer
        .begin_episode(index, split, 1000 + index as u64)
        .unwrap();
    write_steps(writer, index, length);
    writer.end_episode(index.is_multiple_of(2)).unwrap();
}

fn write_steps(writer: &mut DemoWriter, index: u32, length: u32) {
    for step in 0..length {
        let frame = frame(index, step);
        let action = action(index, step);
        let qpos = qpos(index, step);
        let qvel = [step as f64, -(step as f64)];
        let poses = [pose(step), pose(step + 1)];
        writer
            .write_step(&DemoStep {
                frame: &frame,
                action: &action,
                qpos: &qpos,
                qvel: &qvel,
                block_poses: &poses,
                sparse_reward: (step % 2) as f32,
                dense_reward: step as f32 * 0.125,
            })
            .unwrap();
    }
}

const LENGTHS: [u32; 3] = [7, 5, 9];

/// Writes three episodes and returns the file size after the writer was
/// created and after each episode ended.
fn write_dataset(path: &Path) -> Vec<u64> {
    let mut writer = DemoWriter::create(path, info()).unwrap();
    let mut sizes = vec![std::fs::metadata(path).unwrap().len()];
    for (index, &length) in LENGTHS.iter().enumerate() {
        write_episode(&mut writer, index as u32, Split::Train, length);
        sizes.push(std::fs::metadata(path).unwrap().len());
    }
    writer.finish().unwrap();
    sizes
}

fn expected_records() -> Vec<EpisodeRecord> {
    LENGTHS
        .iter()
        .enumerate()
        .map(|(index, &length)| EpisodeRecord {
            index: index as u32,
            split: Split::Train,
            seed: 1000 + index as u64,
            length,
            success: index.is_multiple_of(2),
        })
        .collect()
}

fn temp_file(dir: &tempfile::TempDir, name: &str) -> PathBuf {
    dir.path().join(name)
}

#[test]
fn frames_actions_and_records_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "train.mcap");
    write_dataset(&path);

    let reader = DemoReader::open(&path).unwrap();
    assert_eq!(reader.info(), &info());
    assert_eq!(reader.episodes(), &expected_records()[..]);
    assert!(reader.recovery().is_none());
    assert_eq!(reader.frame_count(), LENGTHS.iter().sum::<u32>() as usize);

    for record in reader.episodes() {
        let frames = reader.load_frames(record.index).unwrap();
        assert_eq!((frames.width, frames.height), (WIDTH, HEIGHT));
        assert_eq!(frames.count, record.length as usize);
        assert_eq!(frames.data.len(), frames.count * frames.frame_bytes());
        for step in 0..record.length {
            assert_eq!(frames.frame(step as usize), &frame(record.index, step)[..]);
        }

        let steps = reader.load_steps(record.index).unwrap();
        assert_eq!(steps.length, record.length as usize);
        let expected_actions: Vec<f32> = (0..record.length)
            .flat_map(|step| action(record.index, step))
            .collect();
        assert_eq!(steps.actions, expected_actions);
        for step in 0..record.length {
            let s = step as usize;
            assert_eq!(steps.qpos[s], qpos(record.index, step));
            assert_eq!(steps.qvel[s], vec![step as f64, -(step as f64)]);
            assert_eq!(steps.block_poses[s], vec![pose(step), pose(step + 1)]);
            assert_eq!(steps.sparse_rewards[s], (step % 2) as f32);
            assert_eq!(steps.dense_rewards[s], step as f32 * 0.125);
        }
    }

    let all = reader.load_all_frames().unwrap();
    assert_eq!(all.len(), 3);
    assert_eq!(all[2], reader.load_frames(2).unwrap());
    assert!(matches!(
        reader.load_frames(7),
        Err(DemoError::EpisodeNotFound { episode: 7, .. })
    ));
}

#[test]
fn truncated_copy_keeps_only_complete_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "full.mcap");
    let sizes = write_dataset(&path);
    let bytes = std::fs::read(&path).unwrap();

    // Cut in the middle of the third episode's chunk.
    let cut = temp_file(&dir, "cut.mcap");
    std::fs::write(&cut, &bytes[..((sizes[2] + sizes[3]) / 2) as usize]).unwrap();
    let reader = DemoReader::open(&cut).unwrap();
    assert_eq!(reader.episodes(), &expected_records()[..2]);
    let recovery = reader
        .recovery()
        .expect("a cut file reports what it dropped");
    assert_eq!(
        recovery.offset, sizes[2],
        "the cut chunk starts after episode 1"
    );
    assert_eq!(reader.load_frames(1).unwrap().frame(4), &frame(1, 4)[..]);

    // Cut exactly after an episode: everything before it is intact.
    std::fs::write(&cut, &bytes[..sizes[1] as usize]).unwrap();
    let reader = DemoReader::open(&cut).unwrap();
    assert_eq!(reader.episodes(), &expected_records()[..1]);
    assert!(reader.recovery().unwrap().reason.contains("DataEnd"));

    // Cut inside the first episode: nothing complete to keep.
    std::fs::write(&cut, &bytes[..((sizes[0] + sizes[1]) / 2) as usize]).unwrap();
    let error = DemoReader::open(&cut).unwrap_err();
    assert!(matches!(error, DemoError::Truncated { .. }), "{error}");
    assert!(error.to_string().contains("cut.mcap"), "{error}");
}

#[test]
fn recording_abandoned_mid_episode_is_readable() {
    // A writer that never finishes (its process died): no summary, no
    // footer, and an episode without its record.
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "killed.mcap");
    let mut writer = DemoWriter::create(&path, info()).unwrap();
    write_episode(&mut writer, 0, Split::NonExpert, 4);
    write_episode(&mut writer, 1, Split::NonExpert, 3);
    writer.begin_episode(2, Split::NonExpert, 9).unwrap();
    write_steps(&mut writer, 2, 6);
    std::mem::forget(writer);

    let reader = DemoReader::open(&path).unwrap();
    let lengths: Vec<u32> = reader.episodes().iter().map(|e| e.length).collect();
    assert_eq!(lengths, [4, 3]);
    assert_eq!(reader.episodes()[1].split, Split::NonExpert);
    assert!(reader.recovery().is_some());
    assert_eq!(reader.load_frames(1).unwrap().frame(2), &frame(1, 2)[..]);
}

#[test]
fn open_episode_at_finish_is_dropped_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "open.mcap");
    let mut writer = DemoWriter::create(&path, info()).unwrap();
    write_episode(&mut writer, 0, Split::Validation, 3);
    writer.begin_episode(1, Split::Validation, 5).unwrap();
    write_steps(&mut writer, 1, 2);
    assert!(matches!(
        writer.finish(),
        Err(DemoError::Sequence { call: "finish", .. })
    ));
    let reader = DemoReader::open(&path).unwrap();
    assert_eq!(reader.episodes().len(), 1);
    assert_eq!(reader.recovery().unwrap().frames_dropped, 2);
}

#[test]
fn garbage_and_missing_files_are_named_errors() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = temp_file(&dir, "garbage.mcap");
    std::fs::write(&garbage, b"this is not an mcap file at all, just text").unwrap();
    let error = DemoReader::open(&garbage).unwrap_err();
    assert!(matches!(error, DemoError::NotMcap { .. }), "{error}");
    assert!(error.to_string().contains("garbage.mcap"), "{error}");

    let empty = temp_file(&dir, "empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    assert!(matches!(
        DemoReader::open(&empty),
        Err(DemoError::NotMcap { .. })
    ));

    let missing = temp_file(&dir, "missing.mcap");
    let error = DemoReader::open(&missing).unwrap_err();
    assert!(matches!(error, DemoError::NotFound { .. }), "{error}");
    assert!(error.to_string().contains("missing.mcap"), "{error}");
}

#[test]
fn corrupt_chunk_in_a_finished_file_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "full.mcap");
    let sizes = write_dataset(&path);
    let mut bytes = std::fs::read(&path).unwrap();
    // Flip bytes inside the second episode's compressed chunk data.
    let middle = ((sizes[1] + sizes[2]) / 2) as usize;
    for byte in &mut bytes[middle..middle + 4] {
        *byte ^= 0x5a;
    }
    let bad = temp_file(&dir, "flipped.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let error = DemoReader::open(&bad).unwrap_err();
    match &error {
        DemoError::Corrupt { path, offset, .. } => {
            assert_eq!(path, &bad);
            assert!(*offset >= sizes[1] && *offset < sizes[2], "{error}");
        }
        other => panic!("expected Corrupt, got {other}"),
    }
}

/// Writes an MCAP file with the mcap crate directly: a foreign file, or a
/// deliberately inconsistent one.
fn write_raw_mcap(path: &Path, build: impl FnOnce(&mut mcap::Writer<std::fs::File>)) {
    let file = std::fs::File::create(path).unwrap();
    let mut writer = mcap::Writer::new(file).unwrap();
    build(&mut writer);
    writer.finish().unwrap();
}

fn message(channel_id: u16, log_time: u64) -> mcap::records::MessageHeader {
    mcap::records::MessageHeader {
        channel_id,
        sequence: 0,
        log_time,
        publish_time: log_time,
    }
}

#[test]
fn file_without_frame_channel_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "no_frames.mcap");
    write_raw_mcap(&path, |writer| {
        let schema = writer
            .add_schema("demo.Other", "jsonschema", b"{}")
            .unwrap();
        let channel = writer
            .add_channel(schema, "/other", "json", &BTreeMap::new())
            .unwrap();
        writer
            .write_to_known_channel(&message(channel, 1), b"{}")
            .unwrap();
    });
    let error = DemoReader::open(&path).unwrap_err();
    assert!(
        matches!(
            error,
            DemoError::NoFrameChannel {
                topic: "/camera/rgb",
                ..
            }
        ),
        "{error}"
    );
    assert!(error.to_string().contains("no_frames.mcap"), "{error}");
}

#[test]
fn frame_of_the_wrong_size_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "wrong_size.mcap");
    write_raw_mcap(&path, |writer| {
        let metadata = BTreeMap::from(
            [
                ("format", "1"),
                ("task", "stack"),
                ("width", "4"),
                ("height", "4"),
                ("action_dim", "9"),
            ]
            .map(|(k, v)| (k.to_string(), v.to_string())),
        );
        writer
            .write_metadata(&mcap::records::Metadata {
                name: demos::DATASET_METADATA.to_string(),
                metadata,
            })
            .unwrap();
        let descriptor = demos::protobuf::raw_image_descriptor_set();
        let schema = writer
            .add_schema("foxglove.RawImage", "protobuf", &descriptor)
            .unwrap();
        let channel = writer
            .add_channel(schema, "/camera/rgb", "protobuf", &BTreeMap::new())
            .unwrap();
        let mut image = Vec::new();
        demos::protobuf::encode_raw_image(&mut image, 0, "cam", 2, 2, &[0; 12]);
        writer
            .write_to_known_channel(&message(channel, 0), &image)
            .unwrap();
    });
    let error = DemoReader::open(&path).unwrap_err();
    match &error {
        DemoError::FrameSizeMismatch {
            expected,
            got,
            step,
            ..
        } => {
            assert!(expected.starts_with("4x4"), "{error}");
            assert!(got.starts_with("2x2"), "{error}");
            assert_eq!(*step, 0);
        }
        other => panic!("expected FrameSizeMismatch, got {other}"),
    }
}

#[test]
fn writer_rejects_misuse() {
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "misuse.mcap");
    let mut writer = DemoWriter::create(&path, info()).unwrap();
    let frame = frame(0, 0);
    let action = action(0, 0);
    let step = DemoStep {
        frame: &frame,
        action: &action,
        qpos: &[],
        qvel: &[],
        block_poses: &[],
        sparse_reward: 0.0,
        dense_reward: 0.0,
    };
    assert!(matches!(
        writer.write_step(&step),
        Err(DemoError::Sequence {
            call: "write_step",
            ..
        })
    ));
    writer.begin_episode(0, Split::Train, 0).unwrap();
    let short = DemoStep {
        frame: &frame[..10],
        ..step
    };
    assert!(matches!(
        writer.write_step(&short),
        Err(DemoError::LengthMismatch { field: "frame", expected, got: 10, .. })
            if expected == (WIDTH * HEIGHT * 3) as usize
    ));
    let bad_action = DemoStep {
        action: &action[..3],
        ..step
    };
    assert!(matches!(
        writer.write_step(&bad_action),
        Err(DemoError::LengthMismatch {
            field: "action",
            ..
        })
    ));
    writer.write_step(&step).unwrap();
    writer.end_episode(true).unwrap();
    assert!(matches!(
        writer.begin_episode(0, Split::Train, 0),
        Err(DemoError::DuplicateEpisode { index: 0, .. })
    ));
    writer.finish().unwrap();
    assert_eq!(DemoReader::open(&path).unwrap().episodes()[0].length, 1);
}

#[test]
fn official_python_mcap_library_reads_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "python.mcap");
    write_dataset(&path);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/check_mcap.py");
    let output = std::process::Command::new("python3")
        .arg(&script)
        .arg(&path)
        .output()
        .unwrap_or_else(|error| {
            panic!(
                "cannot run python3 ({error}): install Python 3 and \
                 `pip install mcap mcap-protobuf-support protobuf`"
            )
        });
    assert!(
        output.status.success(),
        "{} failed: {}\n(install the readers with `pip install mcap mcap-protobuf-support \
         protobuf`)",
        script.display(),
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let steps = LENGTHS.iter().sum::<u32>() as u64;
    for topic in ["/camera/rgb", "/action", "/physics", "/reward"] {
        assert_eq!(report["counts"][topic], steps, "{topic}: {report}");
    }
    assert_eq!(report["counts"]["/episode"], 3);
    assert_eq!(
        report["schemas"]["/camera/rgb"]["schema"],
        "foxglove.RawImage"
    );
    assert_eq!(
        report["schemas"]["/camera/rgb"]["schema_encoding"],
        "protobuf"
    );
    let image = &report["first_image"];
    assert_eq!(image["type"], "foxglove.RawImage");
    assert_eq!(image["width"], WIDTH);
    assert_eq!(image["height"], HEIGHT);
    assert_eq!(image["encoding"], "rgb8");
    assert_eq!(image["step"], 3 * WIDTH);
    assert_eq!(image["data_len"], WIDTH * HEIGHT * 3);
    assert_eq!(image["timestamp_ns"], 0);
    assert_eq!(report["episodes"][2]["length"], LENGTHS[2]);
    assert_eq!(report["episodes"][1]["split"], "train");
    assert_eq!(
        report["metadata"]["demos.dataset"]["width"],
        WIDTH.to_string()
    );
    assert_eq!(report["has_summary"], true);
}
