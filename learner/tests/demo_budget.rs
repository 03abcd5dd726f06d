//! `imitation.max_demo_episodes`: the first K train episodes of a real
//! demonstrations file, in file order; more than it holds is an error that
//! names the file and the key.

use demos::{DatasetInfo, DemoStep, DemoWriter, Split};
use learner::train::{TrainError, load_expert_frames};
use std::path::Path;

const SIZE: u32 = 8;

fn write_demos(path: &Path, episodes: &[(Split, u32)]) {
    let mut w = DemoWriter::create(
        path,
        DatasetInfo {
            task: "stack".into(),
            width: SIZE,
            height: SIZE,
            action_dim: 9,
        },
    )
    .unwrap();
    for (index, &(split, length)) in episodes.iter().enumerate() {
        w.begin_episode(index as u32, split, index as u64).unwrap();
        for step in 0..length {
            let frame = vec![(index * 16 + step as usize) as u8; (SIZE * SIZE * 3) as usize];
            w.write_step(&DemoStep {
                frame: &frame,
                action: &[0.0; 9],
                qpos: &[0.0; 3],
                qvel: &[0.0; 3],
                block_poses: &[],
                sparse_reward: 0.0,
                dense_reward: 0.0,
            })
            .unwrap();
        }
        w.end_episode(true).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn the_first_k_train_episodes_are_used_and_more_than_the_file_holds_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("demos.mcap");
    // Train episodes of 3, 4 and 5 frames with a validation episode between them.
    write_demos(
        &path,
        &[
            (Split::Train, 3),
            (Split::Validation, 6),
            (Split::Train, 4),
            (Split::Train, 5),
        ],
    );
    let all = load_expert_frames(&path, SIZE, 0).unwrap();
    assert_eq!((all.episodes(), all.len()), (3, 12));
    let first_two = load_expert_frames(&path, SIZE, 2).unwrap();
    // 3 + 4 frames: the first two train episodes, not any other pair.
    assert_eq!((first_two.episodes(), first_two.len()), (2, 7));
    let one = load_expert_frames(&path, SIZE, 1).unwrap();
    assert_eq!((one.episodes(), one.len()), (1, 3));
    match load_expert_frames(&path, SIZE, 4) {
        Err(e @ TrainError::TooFewDemos { .. }) => {
            let msg = e.to_string();
            assert!(
                msg.contains("imitation.max_demo_episodes = 4")
                    && msg.contains("demos.mcap")
                    && msg.contains("only 3"),
                "{msg}"
            );
        }
        other => panic!("expected TooFewDemos, got {:?}", other.map(|f| f.len())),
    }
}
