//! Integration tests on real MuJoCo (and, for frames, the real wgpu renderer).

use std::io::Write;

use sim::expert::{Demonstrator, NonExpertBehaviour, ScriptedExpert, place_hand};
use sim::stack::{BLOCK_HALF, Block, BlockPose, EVAL_EPISODE_STEPS, stacked};
use sim::{Env, Model, ObjKind, SimError, StackEnv, WalkerEnv, make_env};

fn yaw_pose(pos: [f64; 3], yaw: f64) -> BlockPose {
    BlockPose {
        pos,
        quat: sim::math::yaw_quat(yaw),
    }
}

/// A state with both blocks and the hand placed by hand.
fn place(env: &mut StackEnv, orange: [f64; 3], pink: [f64; 3], grip: [f64; 3], fingers: f64) {
    env.reset(0);
    env.set_block_pose(Block::Orange, yaw_pose(orange, 0.0));
    env.set_block_pose(Block::Pink, yaw_pose(pink, 0.0));
    let err = place_hand(env, grip, 0.0, 300);
    assert!(err < 1e-3, "inverse kinematics missed {grip:?} by {err}");
    let mut q = env.arm_qpos();
    q[6..].fill(fingers);
    env.set_arm_qpos(&q);
    env.forward();
}

#[test]
fn missing_file_reports_mujoco_message() {
    let err = Model::from_file(std::path::Path::new("/nonexistent/dir/scene.xml")).unwrap_err();
    match &err {
        SimError::Load {
            source_name,
            message,
        } => {
            assert!(source_name.contains("/nonexistent/dir/scene.xml"));
            assert!(!message.is_empty(), "MuJoCo's message is carried");
        }
        other => panic!("expected a load error, got {other:?}"),
    }
    assert!(err.to_string().contains("scene.xml"));
}

#[test]
fn invalid_xml_reports_mujoco_message() {
    let err = Model::from_xml_str("broken.xml", "<mujoco><worldbody><body></mujoco>").unwrap_err();
    let text = err.to_string();
    assert!(text.contains("broken.xml"), "{text}");
    assert!(
        text.to_lowercase().contains("xml"),
        "MuJoCo's XML parser message: {text}"
    );

    let err = Model::from_xml_str(
        "bad_attr.xml",
        r#"<mujoco><worldbody><geom type="sphere" size="abc"/></worldbody></mujoco>"#,
    )
    .unwrap_err();
    assert!(matches!(err, SimError::Load { .. }), "{err:?}");

    // The same document from a user path on disk.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("broken.xml");
    std::fs::File::create(&path)
        .unwrap()
        .write_all(b"<mujoco><worldbody><body></mujoco>")
        .unwrap();
    let err = Model::from_file(&path).unwrap_err();
    assert!(err.to_string().to_lowercase().contains("xml"), "{err}");
}

#[test]
fn model_loads_from_a_user_path_and_names_resolve() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("jaco_stack.xml");
    std::fs::write(&path, sim::stack::JACO_STACK_XML).unwrap();
    let model = Model::from_file(&path).unwrap();
    assert_eq!(model.nu(), 9);
    // 6 arm + 3 finger hinges, two free joints (7 qpos each).
    assert_eq!(model.nq(), 9 + 14);
    assert_eq!(model.nv(), 9 + 12);
    let grip = model.id(ObjKind::Site, "grip").unwrap();
    assert_eq!(model.name(ObjKind::Site, grip).as_deref(), Some("grip"));
    assert!(model.id(ObjKind::Camera, "agent").is_ok());
    assert!(model.id(ObjKind::Actuator, "act_finger_3").is_ok());
    let err = model.id(ObjKind::Body, "no_such_body").unwrap_err();
    assert!(
        matches!(err, SimError::NameNotFound { kind: "body", .. }),
        "{err:?}"
    );
    assert_eq!(sim::mujoco::version(), sim::mujoco::EXPECTED_VERSION);

    // A user model runs the environment; one missing the scene's names is refused.
    let mut env = StackEnv::from_model(model, 32).unwrap();
    env.reset(1);
    env.step(&[0.0; 9]);
    let walker = sim::walker::load_model().unwrap();
    let err = StackEnv::from_model(walker, 32).err().unwrap();
    assert!(
        matches!(err, SimError::NameNotFound { kind: "joint", .. }),
        "{err:?}"
    );
}

#[test]
fn rewards_on_hand_placed_states() {
    let mut env = StackEnv::new(64).unwrap();
    let pink = [0.45, -0.12, BLOCK_HALF];

    // Initial state: nothing achieved.
    env.reset(5);
    let r = env.evaluate();
    assert_eq!(
        (r.sparse_reward, r.dense_reward, r.success),
        (0.0, 0.0, false)
    );

    // Reaching: grip at the orange block, fingers open.
    let orange = [0.42, 0.12, BLOCK_HALF];
    place(&mut env, orange, pink, orange, -0.4);
    let r = env.evaluate();
    assert!(!env.hand_touches(Block::Orange));
    assert_eq!(
        (r.sparse_reward, r.dense_reward, r.success),
        (0.0, 0.125, false)
    );

    // Lifting: the orange block held 8 cm above the table.
    let lifted = [0.42, 0.12, 0.11];
    place(&mut env, lifted, pink, lifted, 0.2);
    assert!(
        env.hand_touches(Block::Orange),
        "closed fingers touch the block"
    );
    let r = env.evaluate();
    assert_eq!(
        (r.sparse_reward, r.dense_reward, r.success),
        (0.0, 0.25, false)
    );

    // The same block in the air without the hand is not "lifting".
    place(&mut env, lifted, pink, [0.3, 0.0, 0.35], -0.4);
    assert_eq!(env.evaluate().dense_reward, 0.0);

    // Stacked, still held: sparse 1, dense 1, not a success.
    let on_pink = [pink[0], pink[1], pink[2] + 2.0 * BLOCK_HALF];
    place(&mut env, on_pink, pink, on_pink, 0.2);
    assert!(env.hand_touches(Block::Orange));
    let r = env.evaluate();
    assert_eq!(
        (r.sparse_reward, r.dense_reward, r.success),
        (1.0, 1.0, false)
    );

    // Stacked, released, hand just above: success, but not lifted away.
    place(
        &mut env,
        on_pink,
        pink,
        [on_pink[0], on_pink[1], on_pink[2] + 0.06],
        -0.4,
    );
    let r = env.evaluate();
    assert_eq!(
        (r.sparse_reward, r.dense_reward, r.success),
        (1.0, 1.0, true)
    );

    // Stacked, released, arm lifted away: the top stage.
    place(
        &mut env,
        on_pink,
        pink,
        [on_pink[0], on_pink[1], on_pink[2] + 0.2],
        -0.4,
    );
    let r = env.evaluate();
    assert_eq!(
        (r.sparse_reward, r.dense_reward, r.success),
        (1.0, 1.25, true)
    );

    // Beside the pink block, and on it but off-centre: not stacked.
    place(
        &mut env,
        [0.45, -0.05, BLOCK_HALF],
        pink,
        [0.3, 0.0, 0.35],
        -0.4,
    );
    assert_eq!(env.evaluate().sparse_reward, 0.0);
    let off = [pink[0] + 0.035, pink[1], pink[2] + 2.0 * BLOCK_HALF];
    place(&mut env, off, pink, [0.3, 0.0, 0.35], -0.4);
    let r = env.evaluate();
    assert_eq!((r.sparse_reward, r.success), (0.0, false));
}

#[test]
fn stacked_predicate_tolerances() {
    let pink = [0.5, 0.0, BLOCK_HALF];
    assert!(stacked([0.5, 0.0, 0.075], pink));
    assert!(stacked([0.515, 0.01, 0.078], pink));
    assert!(!stacked([0.53, 0.0, 0.075], pink));
    assert!(!stacked([0.5, 0.0, 0.09], pink));
    assert!(
        !stacked(pink, [0.5, 0.0, 0.075]),
        "pink on orange is not orange on pink"
    );
}

#[test]
fn fingers_grasp_and_lift_a_block() {
    let mut env = StackEnv::new(64).unwrap();
    env.reset(11);
    let mut expert = ScriptedExpert::new(Demonstrator::Primary, 11);
    let mut best_height_held = 0.0f64;
    for _ in 0..80 {
        let a = expert.act(&env);
        env.step(&a);
        if env.hand_touches(Block::Orange) {
            best_height_held = best_height_held.max(env.block_pose(Block::Orange).pos[2]);
        }
    }
    assert!(
        best_height_held > 0.10,
        "block held at most {best_height_held} m high"
    );
}

#[test]
fn primary_expert_stacks_on_seeded_episodes() {
    let mut env = StackEnv::new(64).unwrap();
    let seeds = 0..16u64;
    let mut successes = 0;
    for seed in seeds.clone() {
        env.reset(seed);
        let mut expert = ScriptedExpert::new(Demonstrator::Primary, seed);
        let mut last = Default::default();
        for _ in 0..EVAL_EPISODE_STEPS {
            let a = expert.act(&env);
            last = env.step(&a);
        }
        if last.success {
            successes += 1;
        }
        assert_eq!(env.steps(), EVAL_EPISODE_STEPS);
    }
    // Measured over 300 seeds: >= 98% (see the crate's report).
    assert!(successes >= 15, "{successes}/{} stacked", seeds.count());
}

#[test]
fn secondary_expert_differs_and_still_stacks() {
    let mut env = StackEnv::new(64).unwrap();
    let mut successes = 0;
    let mut differs = false;
    for seed in 0..6u64 {
        env.reset(seed);
        let mut primary = ScriptedExpert::new(Demonstrator::Primary, seed);
        let mut secondary = ScriptedExpert::new(Demonstrator::Secondary, seed);
        let a1 = primary.act(&env);
        let a2 = secondary.act(&env);
        differs |= a1 != a2;
        let mut last = Default::default();
        for _ in 0..EVAL_EPISODE_STEPS {
            let a = secondary.act(&env);
            last = env.step(&a);
        }
        successes += usize::from(last.success);
    }
    assert!(differs, "the two demonstrators act differently");
    assert!(successes >= 4, "secondary stacked {successes}/6");
}

#[test]
fn non_expert_behaviours_do_not_stack() {
    let mut env = StackEnv::new(64).unwrap();
    for seed in 0..4u64 {
        env.reset(seed);
        let mut expert = ScriptedExpert::new(Demonstrator::NonExpert, seed);
        let behaviour = expert.behaviour().unwrap();
        let start = env.block_pose(Block::Orange).pos;
        let mut ever = false;
        let mut highest = 0.0f64;
        for _ in 0..300 {
            let a = expert.act(&env);
            ever |= env.step(&a).success;
            highest = highest.max(env.block_pose(Block::Orange).pos[2]);
        }
        assert!(!ever, "{behaviour:?} stacked");
        let end = env.block_pose(Block::Orange).pos;
        let moved = ((end[0] - start[0]).powi(2) + (end[1] - start[1]).powi(2)).sqrt();
        match behaviour {
            NonExpertBehaviour::LiftAndDrop => {
                assert!(highest > 0.1, "lifted to {highest}");
                assert!(
                    end[2] < BLOCK_HALF + 0.01,
                    "dropped back to the table: {end:?}"
                );
            }
            NonExpertBehaviour::WrongPlace => {
                assert!(highest > 0.08, "carried at {highest}");
                assert!(
                    moved > 0.03 && end[2] < BLOCK_HALF + 0.01,
                    "placed elsewhere: {start:?} -> {end:?}"
                );
            }
            NonExpertBehaviour::RandomMotion | NonExpertBehaviour::WrongOrder => {}
        }
        if behaviour == NonExpertBehaviour::WrongOrder {
            let o = env.block_pose(Block::Orange).pos;
            let p = env.block_pose(Block::Pink).pos;
            assert!(p[2] > o[2] + 0.03, "pink ends above orange: {p:?} {o:?}");
        }
    }
}

#[test]
fn same_seed_same_states_and_clamped_actions() {
    let run = |seed: u64, scale: f32| {
        let mut env = StackEnv::new(64).unwrap();
        env.reset(seed);
        let mut expert = ScriptedExpert::new(Demonstrator::Secondary, seed);
        for _ in 0..60 {
            let mut a = expert.act(&env);
            // Scaling saturated commands beyond 1 must not change anything.
            for v in a.iter_mut() {
                if v.abs() >= 1.0 {
                    *v *= scale;
                }
            }
            env.step(&a);
        }
        env.physical_state()
    };
    let a = run(7, 1.0);
    let b = run(7, 1.0);
    assert_eq!(a, b);
    assert_eq!(a, run(7, 50.0), "actions are clamped to [-1, 1]");
    assert_ne!(a.block_poses, run(8, 1.0).block_poses);
    assert_eq!(a.block_poses.len(), 2);

    let mut env = StackEnv::new(64).unwrap();
    env.reset(3);
    let first = env.physical_state();
    env.step(&[0.5; 9]);
    env.reset(3);
    assert_eq!(env.physical_state(), first);
    assert_eq!(env.steps(), 0);
}

#[test]
fn block_starts_are_seeded_and_separated() {
    let mut env = StackEnv::new(64).unwrap();
    for seed in 0..50 {
        env.reset(seed);
        let o = env.block_pose(Block::Orange).pos;
        let p = env.block_pose(Block::Pink).pos;
        let d = ((o[0] - p[0]).powi(2) + (o[1] - p[1]).powi(2)).sqrt();
        assert!(d >= sim::stack::BLOCK_MIN_SEPARATION, "seed {seed}: {d}");
        for b in [o, p] {
            assert!((sim::stack::BLOCK_X_RANGE[0]..sim::stack::BLOCK_X_RANGE[1]).contains(&b[0]));
            assert!((b[2] - BLOCK_HALF).abs() < 1e-12);
        }
    }
}

#[test]
fn frames_change_when_a_block_moves_and_repeat_for_a_seed() {
    let size = 64u32;
    let n = (size * size * 3) as usize;
    let mut env = StackEnv::new(size).unwrap();
    env.reset(2);
    let mut a = vec![0u8; n];
    env.render(&mut a).unwrap();
    let distinct: std::collections::HashSet<[u8; 3]> =
        a.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    assert!(distinct.len() > 10, "a real picture, not a flat fill");

    // Same seed, fresh env: the same frame.
    let mut env2 = StackEnv::new(size).unwrap();
    env2.reset(2);
    let mut b = vec![0u8; n];
    env2.render(&mut b).unwrap();
    assert_eq!(a, b);

    // Move the orange block across the table: pixels change.
    let mut pose = env.block_pose(Block::Orange);
    pose.pos[1] = if pose.pos[1] > 0.0 {
        pose.pos[1] - 0.15
    } else {
        pose.pos[1] + 0.15
    };
    env.set_block_pose(Block::Orange, pose);
    env.forward();
    let mut c = vec![0u8; n];
    env.render(&mut c).unwrap();
    let changed = a
        .chunks_exact(3)
        .zip(c.chunks_exact(3))
        .filter(|(x, y)| x != y)
        .count();
    assert!(changed > 5, "{changed} pixels changed");

    // Wrong buffer size is an error, not a panic.
    let err = env.render(&mut [0u8; 10]).unwrap_err();
    assert!(matches!(err, SimError::BufferSize { expected, got: 10, .. } if expected == n));
}

#[test]
fn walker_steps_rewards_and_renders() {
    let mut env = WalkerEnv::new(sim::walker::DEFAULT_IMAGE_SIZE).unwrap();
    assert_eq!(env.action_dim(), 6);
    env.reset(1);
    let start = env.torso_pos();
    assert!(start[2] > 1.2);
    let mut total = 0.0;
    for _ in 0..100 {
        let r = env.step(&[0.0; 6]);
        assert!((0.0..=1.0).contains(&r.dense_reward));
        assert_eq!(r.sparse_reward, r.dense_reward);
        total += r.dense_reward;
    }
    // Limp, it collapses: the torso drops and the reward is below standing.
    assert!(
        env.torso_pos()[2] < start[2] - 0.2,
        "torso at {:?}",
        env.torso_pos()
    );
    assert!(total < 100.0 * (1.0 / 6.0) + 1e-3);
    let mut frame = vec![0u8; 64 * 64 * 3];
    env.render(&mut frame).unwrap();
    assert!(frame.iter().any(|&v| v != frame[0]));
    assert!(env.physical_state().block_poses.is_empty());

    let mut again = WalkerEnv::new(64).unwrap();
    again.reset(1);
    for _ in 0..100 {
        again.step(&[0.0; 6]);
    }
    assert_eq!(again.physical_state(), env.physical_state());
}

#[test]
fn make_env_builds_both_tasks() {
    use protocol::config::Task;
    let stack = make_env(Task::Stack, 32).unwrap();
    assert_eq!((stack.action_dim(), stack.image_size()), (9, 32));
    let walker = make_env(Task::Walker, 64).unwrap();
    assert_eq!((walker.action_dim(), walker.image_size()), (6, 64));
    assert!(matches!(
        make_env(Task::Stack, 0),
        Err(SimError::ImageSize { size: 0 })
    ));
}

#[test]
fn environments_can_move_between_threads() {
    fn assert_send<T: Send>() {}
    assert_send::<StackEnv>();
    assert_send::<WalkerEnv>();
    assert_send::<sim::Data>();
}

#[test]
fn zero_command_holds_the_arm_against_gravity() {
    let mut env = StackEnv::new(64).unwrap();
    env.reset(4);
    env.step(&[0.0; 9]);
    let start = env.grip_pos();
    for _ in 0..100 {
        env.step(&[0.0; 9]);
    }
    let drift = sim::math::norm(sim::math::sub(env.grip_pos(), start));
    assert!(drift < 0.005, "grip drifted {drift} m in 5 s");
    // A command of 1 on joint 1 turns the base at about its rated speed.
    let q0 = env.arm_qpos()[0];
    let mut a = [0.0f32; 9];
    a[0] = 1.0;
    for _ in 0..10 {
        env.step(&a);
    }
    let speed = (env.arm_qpos()[0] - q0) / 0.5;
    let rated = sim::stack::MAX_JOINT_SPEED[0];
    assert!(
        (speed - rated).abs() < 0.15 * rated,
        "joint 1 at {speed} rad/s"
    );
}

#[test]
fn walker_state_has_the_protocol_length_and_follows_the_body() {
    use protocol::config::{Task, WALKER_STATE_DIM, state_dim};
    let mut env = WalkerEnv::new(64).unwrap();
    env.reset(3);
    let mut s0 = vec![f32::NAN; state_dim(Task::Walker)];
    assert_eq!(s0.len(), WALKER_STATE_DIM);
    env.state(&mut s0);
    assert!(s0.iter().all(|v| v.is_finite()), "{s0:?}");
    // Orientation pairs (xx, xz) of unit-length rows of a rotation: the
    // torso leans by rooty only, so xx = cos(theta), and xx^2 + xz^2 = 1.
    for pair in s0[..14].chunks(2) {
        assert!(
            (pair[0].powi(2) + pair[1].powi(2) - 1.0).abs() < 1e-5,
            "{pair:?}"
        );
    }
    let torso_z = env.torso_pos()[2] as f32;
    assert_eq!(s0[14], torso_z, "height after the 14 orientations");
    // At reset the walker is at rest.
    assert!(s0[15..].iter().all(|&v| v == 0.0), "{:?}", &s0[15..]);
    assert_eq!(env.forward_velocity(), Some(0.0));

    // It falls and kicks: height, orientations and velocities change.
    for _ in 0..20 {
        env.step(&[1.0, -1.0, 0.5, -1.0, 1.0, -0.5]);
    }
    let mut s1 = vec![0.0f32; WALKER_STATE_DIM];
    env.state(&mut s1);
    assert_eq!(s1[14], env.torso_pos()[2] as f32);
    assert_ne!(s1[14], s0[14]);
    assert_ne!(s1[..14], s0[..14]);
    assert!(s1[15..].iter().filter(|&&v| v != 0.0).count() >= 6);
    let vx = env.forward_velocity().unwrap() as f32;
    assert_eq!(s1[16], vx, "qvel order: rootz, rootx, rooty, legs");

    // A seed gives the same state.
    let mut again = WalkerEnv::new(64).unwrap();
    again.reset(3);
    for _ in 0..20 {
        again.step(&[1.0, -1.0, 0.5, -1.0, 1.0, -0.5]);
    }
    let mut s2 = vec![0.0f32; WALKER_STATE_DIM];
    again.state(&mut s2);
    assert_eq!(s1, s2);
}

#[test]
fn stack_state_has_the_protocol_length_and_sees_the_blocks() {
    use protocol::config::{STACK_STATE_DIM, Task, state_dim};
    let mut env = StackEnv::new(32).unwrap();
    env.reset(5);
    let mut s = vec![f32::NAN; state_dim(Task::Stack)];
    assert_eq!(s.len(), STACK_STATE_DIM);
    env.state(&mut s);
    assert!(s.iter().all(|v| v.is_finite()));
    let arm = env.arm_qpos();
    for (got, want) in s[..9].iter().zip(arm) {
        assert_eq!(*got, want as f32);
    }
    let grip = env.grip_pos();
    assert_eq!(s[18..21], grip.map(|v| v as f32));
    let orange = env.block_pose(Block::Orange);
    assert_eq!(s[21..24], orange.pos.map(|v| v as f32));
    assert_eq!(s[24..28], orange.quat.map(|v| v as f32));
    let pink = env.block_pose(Block::Pink);
    assert_eq!(s[28..31], pink.pos.map(|v| v as f32));
    // Moving the orange block moves its entries only.
    env.set_block_pose(Block::Orange, yaw_pose([0.4, 0.1, 0.2], 0.3));
    env.forward();
    let mut moved = vec![0.0f32; STACK_STATE_DIM];
    env.state(&mut moved);
    assert_eq!(moved[21..24], [0.4f32, 0.1, 0.2]);
    assert_eq!(moved[..21], s[..21]);
    assert_eq!(moved[28..], s[28..]);
}

#[test]
fn walker_target_speed_comes_from_the_config_and_model_shape_is_checked() {
    use protocol::config::{EnvConfig, Task};
    let env_with = |speed: f64| {
        let c = EnvConfig {
            task: Task::Walker,
            target_speed: speed,
            ..EnvConfig::default()
        };
        sim::make_env_from_config(&c).unwrap()
    };
    let (mut walk, mut run) = (env_with(1.0), env_with(8.0));
    walk.reset(2);
    run.reset(2);
    let (mut walk_return, mut run_return) = (0.0, 0.0);
    let mut fastest = 0.0f64;
    for t in 0..60 {
        let a = if t % 10 < 5 { [1.0; 6] } else { [-1.0; 6] };
        let (rw, rr) = (walk.step(&a), run.step(&a));
        // The same physics; the move term of a lower target is never lower.
        assert_eq!(walk.forward_velocity(), run.forward_velocity());
        assert!(rw.dense_reward >= rr.dense_reward);
        walk_return += rw.dense_reward;
        run_return += rr.dense_reward;
        fastest = fastest.max(walk.forward_velocity().unwrap());
    }
    assert!(
        walk_return > run_return,
        "1 m/s target {walk_return}, 8 m/s {run_return} (fastest {fastest} m/s)"
    );
    // A model of another shape is refused, naming what differs.
    let err = WalkerEnv::from_model(sim::stack::load_model().unwrap(), 64)
        .err()
        .unwrap();
    assert!(
        matches!(
            err,
            SimError::ModelShape {
                scene: "walker",
                ..
            }
        ),
        "{err}"
    );
}
