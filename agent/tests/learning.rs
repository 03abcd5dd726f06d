//! Integration tests of the learning step on small networks: gradient
//! checks of the full losses, the discriminator on a separable toy set,
//! checkpoint restore, the NaN stop and the acting blob.

use agent::learning::frame_len;
use agent::{ActingNetworks, AgentError, BatchBuffers, Learner};
use protocol::config::{Config, FeatureKind, RewardKind};
use rand::{Rng, SeedableRng};

/// A tiny profile: 8x8 frames, one block of 4 channels, features of 6.
fn tiny_config() -> Config {
    let mut c = Config::default();
    c.env.image_size = 8;
    c.network.encoder_channels = vec![4];
    c.network.convs_per_block = 3;
    c.network.feature_dim = 6;
    c.network.head_hidden = vec![10, 10];
    c.d4pg.batch_size = 4;
    c.d4pg.n_step = 3;
    c.d4pg.atoms = 11;
    c.d4pg.v_max = 10.0;
    c.d4pg.discount = 0.9;
    c
}

fn random_batch(c: &Config, seed: u64) -> BatchBuffers {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut b = BatchBuffers::zeros(c);
    b.obs.iter_mut().for_each(|x| *x = rng.random());
    b.next_obs.iter_mut().for_each(|x| *x = rng.random());
    b.actions
        .iter_mut()
        .for_each(|x| *x = rng.random_range(-1.0..1.0));
    b.sparse_rewards
        .iter_mut()
        .for_each(|x| *x = rng.random_range(0.0..1.0));
    b.dense_rewards
        .iter_mut()
        .for_each(|x| *x = rng.random_range(0.0..1.0));
    b.importance_weights
        .iter_mut()
        .for_each(|x| *x = rng.random_range(0.3..1.0));
    // One sequence cut by a terminal state after 2 steps, one by a time limit after 1.
    b.steps[1] = 2;
    b.bootstrap_discount[1] = 0.0;
    b.steps[2] = 1;
    b.bootstrap_discount[2] = c.d4pg.discount;
    b
}

fn random_frames(c: &Config, seed: u64) -> Vec<u8> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..c.d4pg.batch_size * frame_len(c))
        .map(|_| rng.random())
        .collect()
}

/// Finite-difference check of `loss` with respect to the parameters whose
/// name starts with `prefix`, against the gradients `gradients` left.
fn check_gradients(
    learner: &mut Learner,
    batch: &BatchBuffers,
    expert: &[u8],
    goal: &[u8],
    prefix: &str,
    loss: fn(&agent::UpdateMetrics) -> f32,
) -> f32 {
    learner.gradients(&batch.as_batch(), expert, goal).unwrap();
    let mut analytic: Vec<(String, usize, f32)> = Vec::new();
    learner.visit_params(&mut |p| {
        if p.name.starts_with(prefix) && p.trainable {
            let stride = (p.len() / 12).max(1);
            for i in (0..p.len()).step_by(stride) {
                analytic.push((p.name.clone(), i, p.grad[i]));
            }
        }
    });
    assert!(!analytic.is_empty(), "no parameters named {prefix}*");
    let eps = 3e-3f32;
    let mut worst = 0.0f32;
    for (name, i, g) in analytic {
        let mut eval = |delta: f32| {
            learner.visit_params_mut(&mut |p| {
                if p.name == name {
                    p.value[i] += delta;
                }
            });
            let m = learner.gradients(&batch.as_batch(), expert, goal).unwrap();
            learner.visit_params_mut(&mut |p| {
                if p.name == name {
                    p.value[i] -= delta;
                }
            });
            f64::from(loss(&m))
        };
        let numeric = ((eval(eps) - eval(-eps)) / (2.0 * f64::from(eps))) as f32;
        let err = (g - numeric).abs() / g.abs().max(numeric.abs()).max(1e-2);
        worst = worst.max(err);
        assert!(err < 5e-2, "{name}[{i}]: analytic {g}, numeric {numeric}");
    }
    worst
}

#[test]
fn critic_loss_gradient_matches_finite_differences() {
    let mut c = tiny_config();
    // Sparse reward: the target does not depend on the online parameters.
    c.imitation.reward = RewardKind::Sparse;
    let mut learner = Learner::new(&c).unwrap();
    let batch = random_batch(&c, 1);
    let expert = random_frames(&c, 2);
    for prefix in ["critic.", "encoder."] {
        check_gradients(&mut learner, &batch, &expert, &[], prefix, |m| {
            m.critic_loss
        });
    }
}

#[test]
fn policy_loss_gradient_matches_finite_differences() {
    let mut c = tiny_config();
    c.imitation.reward = RewardKind::Sparse;
    let mut learner = Learner::new(&c).unwrap();
    let batch = random_batch(&c, 3);
    let expert = random_frames(&c, 4);
    check_gradients(&mut learner, &batch, &expert, &[], "policy.", |m| {
        m.policy_loss
    });
    // The policy loss never reaches the critic's parameters: with only the
    // policy loss changing, the critic gradient is the critic loss's alone,
    // which the critic check above verifies.
}

#[test]
fn discriminator_loss_gradient_matches_finite_differences() {
    for (features, layers) in [(FeatureKind::Value, 1), (FeatureKind::Pixels, 2)] {
        let mut c = tiny_config();
        c.imitation.features = features;
        c.imitation.discriminator_layers = layers;
        c.imitation.discriminator_hidden = 5;
        let mut learner = Learner::new(&c).unwrap();
        let batch = random_batch(&c, 5);
        let expert = random_frames(&c, 6);
        check_gradients(&mut learner, &batch, &expert, &[], "discriminator.", |m| {
            m.d_loss
        });
        if features == FeatureKind::Pixels {
            check_gradients(
                &mut learner,
                &batch,
                &expert,
                &[],
                "discriminator_encoder.",
                |m| m.d_loss,
            );
        }
    }
}

#[test]
fn discriminator_gradient_reaches_the_torso_only_when_asked() {
    let mut c = tiny_config();
    // A reward with D in it (with a task-only reward D is not trained),
    // weighted so that the critic's target does not depend on D(s') (the
    // finite differences below would see it; the target is a constant to
    // the gradient).
    c.imitation.reward = RewardKind::SparseImitation;
    c.imitation.alpha = 1.0;
    let batch = random_batch(&c, 7);
    let expert = random_frames(&c, 8);
    let torso_grad = |c: &Config| {
        let mut l = Learner::new(c).unwrap();
        l.gradients(&batch.as_batch(), &expert, &[]).unwrap();
        let mut g = Vec::new();
        l.visit_params(&mut |p| {
            if p.name.starts_with("encoder.") {
                g.extend_from_slice(&p.grad);
            }
        });
        g
    };
    let detached = torso_grad(&c);
    c.imitation.discriminator_grad_to_torso = true;
    let attached = torso_grad(&c);
    assert_ne!(detached, attached);
    // With the switch on, d_loss's gradient w.r.t. the torso is checked too.
    let mut learner = Learner::new(&c).unwrap();
    check_gradients(
        &mut learner,
        &batch,
        &expert,
        &[],
        "encoder.block0.conv2",
        |m| m.critic_loss + m.d_loss,
    );
}

/// Frames, each dark with a bright patch on its left (`side = 0`), right
/// (`1`) or bottom (`2`) half, plus noise. Instance norm removes overall
/// brightness, so the classes differ in layout, as block positions do.
fn patch_frames(c: &Config, side: u8, rng: &mut impl Rng) -> Vec<u8> {
    let s = c.env.image_size as usize;
    let mut out = vec![0u8; c.d4pg.batch_size * frame_len(c)];
    for (i, px) in out.iter_mut().enumerate() {
        let pixel = (i / 3) % (s * s);
        let (y, x) = (pixel / s, pixel % s);
        let lit = match side {
            0 => x < s / 2,
            1 => x >= s / 2,
            _ => y >= s / 2,
        };
        *px = if lit { 200 } else { 30 } + rng.random_range(0..30);
    }
    out
}

#[test]
fn discriminator_separates_expert_frames_from_agent_frames() {
    for features in [FeatureKind::Value, FeatureKind::Random, FeatureKind::Pixels] {
        let mut c = tiny_config();
        c.d4pg.batch_size = 16;
        c.imitation.features = features;
        c.imitation.reward = RewardKind::SparseImitation;
        c.imitation.discriminator_lr = 1e-2;
        let mut learner = Learner::new(&c).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut batch = BatchBuffers::zeros(&c);
        let mut first = None;
        let mut last = Default::default();
        for _ in 0..200 {
            batch.obs = patch_frames(&c, 0, &mut rng);
            batch.next_obs = (0..c.d4pg.n_step)
                .flat_map(|_| patch_frames(&c, 0, &mut rng))
                .collect();
            let expert = patch_frames(&c, 1, &mut rng);
            let m = learner.update(&batch.as_batch(), &expert, &[]).unwrap();
            first.get_or_insert(m);
            last = m;
        }
        let first = first.unwrap();
        assert!(
            last.d_loss < 0.5 * first.d_loss,
            "{features:?}: {} -> {}",
            first.d_loss,
            last.d_loss
        );
        assert!(
            last.d_accuracy_agent > 0.9 && last.d_accuracy_expert > 0.9,
            "{features:?}: {last:?}"
        );
        // Agent states now look unlike the expert: low imitation reward.
        assert!(
            last.mean_imitation_reward < 0.3,
            "{features:?}: {}",
            last.mean_imitation_reward
        );
        let mut scores = vec![0.0; 16];
        learner
            .discriminator_scores(&patch_frames(&c, 1, &mut rng), &mut scores)
            .unwrap();
        assert!(scores.iter().all(|&s| s > 0.5), "{features:?}: {scores:?}");
    }
}

#[test]
fn goal_discriminator_learns_goal_frames() {
    let mut c = tiny_config();
    c.d4pg.batch_size = 16;
    c.imitation.reward = RewardKind::GoalImitation;
    c.imitation.discriminator_lr = 1e-2;
    let mut learner = Learner::new(&c).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(10);
    let mut batch = BatchBuffers::zeros(&c);
    let mut m = Default::default();
    for _ in 0..200 {
        batch.obs = patch_frames(&c, 0, &mut rng);
        batch.next_obs = (0..c.d4pg.n_step)
            .flat_map(|_| patch_frames(&c, 0, &mut rng))
            .collect();
        let expert = patch_frames(&c, 1, &mut rng);
        let goal = patch_frames(&c, 2, &mut rng);
        m = learner.update(&batch.as_batch(), &expert, &goal).unwrap();
    }
    let m: agent::UpdateMetrics = m;
    assert!(m.goal_d_accuracy_expert > 0.9, "{m:?}");
    assert!(m.goal_d_loss < 0.7, "{m:?}");
    // Eq. 6 with no task reward: the reward is alpha * D_goal + (1 - alpha) * D, both low here.
    assert!(m.mean_reward < 0.3, "{m:?}");
}

fn all_params(l: &Learner) -> Vec<f32> {
    let mut v = Vec::new();
    l.visit_params(&mut |p| v.extend_from_slice(&p.value));
    v
}

#[test]
fn checkpoint_restore_gives_an_identical_next_update() {
    let mut c = tiny_config();
    c.d4pg.target_update_period = 2;
    let dir = tempfile::tempdir().unwrap();
    let batches: Vec<_> = (0..4).map(|i| random_batch(&c, 20 + i)).collect();
    let expert = random_frames(&c, 30);
    let mut a = Learner::new(&c).unwrap();
    for b in &batches[..3] {
        a.update(&b.as_batch(), &expert, &[]).unwrap();
    }
    a.save_checkpoint(dir.path()).unwrap();
    let next_a = a.update(&batches[3].as_batch(), &expert, &[]).unwrap();

    let mut other = c.clone();
    other.run.seed = 99; // different initial weights: all must come from the checkpoint
    let mut b = Learner::new(&other).unwrap();
    assert_eq!(b.restore(dir.path()).unwrap(), 3);
    assert_eq!(b.step(), 3);
    let next_b = b.update(&batches[3].as_batch(), &expert, &[]).unwrap();
    assert_eq!(next_a, next_b);
    assert_eq!(all_params(&a), all_params(&b));
    assert_eq!(a.priorities(), b.priorities());
}

#[test]
fn interrupted_checkpoint_keeps_the_last_good_one() {
    let c = tiny_config();
    let dir = tempfile::tempdir().unwrap();
    let batch = random_batch(&c, 40);
    let expert = random_frames(&c, 41);
    let mut a = Learner::new(&c).unwrap();
    a.update(&batch.as_batch(), &expert, &[]).unwrap();
    let good = a.save_checkpoint(dir.path()).unwrap();
    let saved = all_params(&a);
    a.update(&batch.as_batch(), &expert, &[]).unwrap();
    // A crash mid-write leaves a half-written temporary directory behind.
    let tmp = dir.path().join(".tmp-step-000000000002");
    std::fs::create_dir(&tmp).unwrap();
    std::fs::write(tmp.join("params.safetensors"), b"garbage").unwrap();
    assert_eq!(
        agent::checkpoint::latest_checkpoint(dir.path()).unwrap(),
        good
    );
    let mut b = Learner::new(&c).unwrap();
    assert_eq!(b.restore(dir.path()).unwrap(), 1);
    assert_eq!(all_params(&b), saved);
    // Saving again succeeds over the leftover and prunes to two.
    for _ in 0..3 {
        a.update(&batch.as_batch(), &expert, &[]).unwrap();
        a.save_checkpoint(dir.path()).unwrap();
    }
    let kept = std::fs::read_dir(dir.path())
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .starts_with("step-")
        })
        .count();
    assert_eq!(kept, 2);
}

#[test]
fn non_finite_loss_stops_with_its_name_and_changes_nothing() {
    let c = tiny_config();
    let mut learner = Learner::new(&c).unwrap();
    let expert = random_frames(&c, 50);
    let mut batch = random_batch(&c, 51);
    batch.sparse_rewards[0] = f32::NAN;
    let before = all_params(&learner);
    let err = learner.update(&batch.as_batch(), &expert, &[]).unwrap_err();
    assert!(
        matches!(
            err,
            AgentError::NonFinite {
                loss: "critic_loss",
                step: 0,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("critic_loss"));
    assert_eq!(all_params(&learner), before);
    assert_eq!(learner.step(), 0);
    let mut batch = random_batch(&c, 52);
    batch.importance_weights[3] = f32::INFINITY;
    let err = learner.update(&batch.as_batch(), &expert, &[]).unwrap_err();
    assert!(
        matches!(
            err,
            AgentError::NonFinite {
                loss: "critic_loss",
                ..
            }
        ),
        "{err}"
    );
    assert_eq!(all_params(&learner), before);
}

#[test]
fn bad_batch_shapes_are_named() {
    let c = tiny_config();
    let mut learner = Learner::new(&c).unwrap();
    let mut batch = random_batch(&c, 60);
    batch.actions.pop();
    let err = learner
        .update(&batch.as_batch(), &random_frames(&c, 61), &[])
        .unwrap_err();
    assert!(
        matches!(
            err,
            AgentError::LengthMismatch {
                name: "batch.actions",
                ..
            }
        ),
        "{err}"
    );
    let mut batch = random_batch(&c, 60);
    batch.steps[0] = 0;
    assert!(
        learner
            .update(&batch.as_batch(), &random_frames(&c, 61), &[])
            .is_err()
    );
}

#[test]
fn acting_networks_from_the_blob_match_the_learner() {
    for features in [FeatureKind::Value, FeatureKind::Pixels] {
        let mut c = tiny_config();
        c.imitation.features = features;
        let mut learner = Learner::new(&c).unwrap();
        let batch = random_batch(&c, 70);
        let expert = random_frames(&c, 71);
        learner.update(&batch.as_batch(), &expert, &[]).unwrap();
        let mut blob = vec![0u8; learner.blob_len()];
        assert_eq!(learner.write_blob(&mut blob).unwrap(), blob.len());
        let mut acting = ActingNetworks::from_blob(&blob, &c).unwrap();
        assert_eq!(acting.param_version(), 1);
        let frames = random_frames(&c, 72);
        let mut actions = vec![0.0; 4 * 9];
        let mut scores = vec![0.0; 4];
        learner.policy_actions(&frames, &mut actions).unwrap();
        learner.discriminator_scores(&frames, &mut scores).unwrap();
        let fl = frame_len(&c);
        for i in 0..4 {
            let frame = &frames[i * fl..(i + 1) * fl];
            let a = acting.act(frame).unwrap().to_vec();
            for (x, y) in a.iter().zip(&actions[i * 9..(i + 1) * 9]) {
                assert!((x - y).abs() < 1e-4, "{features:?} action {x} vs {y}");
                assert!(x.abs() <= 1.0);
            }
            let s = acting.discriminator_score(frame).unwrap();
            assert!(
                (s - scores[i]).abs() < 1e-4,
                "{features:?} D {s} vs {}",
                scores[i]
            );
        }
        // A blob of another layout version is refused.
        let mut old = blob.clone();
        old[8..12].copy_from_slice(&(agent::PARAM_BLOB_VERSION + 1).to_le_bytes());
        assert!(matches!(
            acting.load(&old),
            Err(AgentError::Blob(
                agent::blob::BlobError::VersionMismatch { .. }
            ))
        ));
        // A blob of other networks is refused with the tensor named.
        let mut wide = c.clone();
        wide.network.feature_dim = 7;
        let err = ActingNetworks::from_blob(&blob, &wide).err().unwrap();
        assert!(err.to_string().contains("encoder.fc"), "{err}");
    }
}

#[test]
fn random_features_stay_frozen_and_targets_follow_the_period() {
    let mut c = tiny_config();
    c.imitation.features = FeatureKind::Random;
    c.d4pg.target_update_period = 2;
    let mut learner = Learner::new(&c).unwrap();
    let snapshot = |l: &Learner, prefix: &str| {
        let mut v = Vec::new();
        l.visit_params(&mut |p| {
            if p.name.starts_with(prefix) {
                v.extend_from_slice(&p.value);
            }
        });
        v
    };
    let frozen = snapshot(&learner, "discriminator_encoder.");
    let target0 = snapshot(&learner, "target_critic.");
    assert_eq!(target0, snapshot(&learner, "critic."));
    let expert = random_frames(&c, 80);
    learner
        .update(&random_batch(&c, 81).as_batch(), &expert, &[])
        .unwrap();
    assert_eq!(
        snapshot(&learner, "target_critic."),
        target0,
        "no copy after 1 step"
    );
    assert_ne!(snapshot(&learner, "critic."), target0);
    learner
        .update(&random_batch(&c, 82).as_batch(), &expert, &[])
        .unwrap();
    assert_eq!(
        snapshot(&learner, "target_critic."),
        snapshot(&learner, "critic.")
    );
    assert_eq!(
        snapshot(&learner, "target_encoder."),
        snapshot(&learner, "encoder.")
    );
    assert_eq!(snapshot(&learner, "discriminator_encoder."), frozen);
}

/// Counts heap allocations made on threads that opted in.
mod counting {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;
    use std::sync::atomic::{AtomicUsize, Ordering};

    pub struct Counting;
    pub static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
    thread_local! {
        pub static COUNTING: Cell<bool> = const { Cell::new(false) };
    }

    // SAFETY: forwards every call to the system allocator unchanged; the
    // counter is a side effect only.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            if COUNTING.with(|c| c.get()) {
                ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
            }
            // SAFETY: the caller's layout contract is passed on as is.
            unsafe { System.alloc(layout) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: ptr was allocated by System with this layout.
            unsafe { System.dealloc(ptr, layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            if COUNTING.with(|c| c.get()) {
                ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
            }
            // SAFETY: as for alloc and dealloc.
            unsafe { System.realloc(ptr, layout, new_size) }
        }
    }
}

#[global_allocator]
static ALLOCATOR: counting::Counting = counting::Counting;

/// After the first, an update allocates nothing on this process's heap,
/// on faer and (where the library is) on oneDNN, whose inference runs the
/// next states' batch a few samples at a time, the last chunk short.
#[test]
fn steady_state_update_allocates_nothing() {
    use std::sync::atomic::Ordering;
    let mut backends = vec![(nn::Backend::Faer, nn::Precision::F32)];
    match nn::onednn_available() {
        Ok(_) => backends.push((nn::Backend::OneDnn, nn::Precision::Bf16)),
        Err(e) => eprintln!("oneDNN part skipped: {e}"),
    }
    for (backend, precision) in backends {
        for (features, reward) in [
            (FeatureKind::Value, RewardKind::SparseImitation),
            (FeatureKind::Pixels, RewardKind::GoalImitation),
        ] {
            let mut c = tiny_config();
            c.imitation.features = features;
            c.imitation.reward = reward;
            c.d4pg.target_update_period = 1; // the target copy runs every step too
            nn::set_threads(1);
            nn::with_backend(backend, precision, || {
                let mut learner = Learner::new(&c).unwrap();
                let batch = random_batch(&c, 90);
                let expert = random_frames(&c, 91);
                let goal = random_frames(&c, 92);
                learner.update(&batch.as_batch(), &expert, &goal).unwrap();
                counting::COUNTING.with(|f| f.set(true));
                let probe = counting::ALLOCATIONS.load(Ordering::Relaxed);
                drop(std::hint::black_box(Vec::<u8>::with_capacity(8)));
                assert!(
                    counting::ALLOCATIONS.load(Ordering::Relaxed) > probe,
                    "the counter counts"
                );
                let before = counting::ALLOCATIONS.load(Ordering::Relaxed);
                for _ in 0..3 {
                    learner.update(&batch.as_batch(), &expert, &goal).unwrap();
                }
                let allocations = counting::ALLOCATIONS.load(Ordering::Relaxed) - before;
                counting::COUNTING.with(|f| f.set(false));
                assert_eq!(
                    allocations,
                    0,
                    "{} {}, {features:?}: {allocations} allocations in 3 steady-state updates",
                    backend.name(),
                    precision.name()
                );
            })
            .unwrap();
        }
    }
}

/// The full update's losses and gradients against PyTorch (double precision)
/// on the same parameters and batch: see
/// `examples/export_update_fixture.rs` and `learner/pytorch/make_update_fixture.py`.
#[test]
fn update_matches_pytorch() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures");
    let (inputs, meta) = nn::read_tensors(format!("{dir}/update_inputs.safetensors")).unwrap();
    let (torch, _) = nn::read_tensors(format!("{dir}/update_torch.safetensors")).unwrap();
    let c: Config = serde_json::from_str(&meta["config"]).unwrap();
    let mut learner = Learner::new(&c).unwrap();
    let mut loaded = 0;
    learner.visit_params_mut(&mut |p| {
        let t = &inputs[&p.name];
        assert_eq!(t.shape, p.shape, "{}", p.name);
        p.value.copy_from_slice(&t.data);
        loaded += 1;
    });
    assert!(loaded > 20);
    let bytes = |name: &str| {
        inputs[name]
            .data
            .iter()
            .map(|&x| x as u8)
            .collect::<Vec<u8>>()
    };
    let floats = |name: &str| inputs[name].data.clone();
    let batch = BatchBuffers {
        obs: bytes("batch.obs"),
        actions: floats("batch.actions"),
        sparse_rewards: floats("batch.sparse_rewards"),
        dense_rewards: floats("batch.dense_rewards"),
        next_obs: bytes("batch.next_obs"),
        steps: inputs["batch.steps"]
            .data
            .iter()
            .map(|&x| x as u32)
            .collect(),
        bootstrap_discount: floats("batch.bootstrap_discount"),
        importance_weights: floats("batch.importance_weights"),
        actor_scores: vec![f32::NAN; c.d4pg.batch_size * c.d4pg.n_step],
        conditions: Vec::new(),
    };
    let m = learner
        .gradients(&batch.as_batch(), &bytes("expert"), &[])
        .unwrap();
    let close = |what: &str, ours: f32, theirs: f32| {
        assert!(
            (ours - theirs).abs() <= 1e-4 + 1e-3 * theirs.abs(),
            "{what}: ours {ours}, PyTorch {theirs}"
        );
    };
    close("critic_loss", m.critic_loss, torch["critic_loss"].data[0]);
    close("policy_loss", m.policy_loss, torch["policy_loss"].data[0]);
    close("d_loss", m.d_loss, torch["d_loss"].data[0]);
    for (i, (&o, &t)) in learner
        .priorities()
        .iter()
        .zip(&torch["priorities"].data)
        .enumerate()
    {
        close(&format!("priority {i}"), o, t);
    }
    for (i, (&o, &t)) in learner
        .imitation_rewards()
        .iter()
        .zip(&torch["d_next"].data)
        .enumerate()
    {
        close(&format!("D(s') {i}"), o, t);
    }
    let mut checked = 0;
    learner.visit_params(&mut |p| {
        let Some(t) = torch.get(&format!("grad.{}", p.name)) else {
            return;
        };
        let scale = t.data.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-3);
        for (i, (&o, &r)) in p.grad.iter().zip(&t.data).enumerate() {
            assert!(
                (o - r).abs() <= 2e-3 * scale,
                "grad {}[{i}]: ours {o}, PyTorch {r} (largest {scale})",
                p.name
            );
        }
        checked += 1;
    });
    assert!(checked > 20, "only {checked} gradients compared");
}

/// End to end through the distributional critic: one-step terminal
/// transitions rewarded when the first action coordinate is positive. The
/// critic learns Q(s, a) ~ [a_0 > 0], and the deterministic policy gradient
/// through it moves the policy's first action coordinate positive.
#[test]
fn policy_learns_the_rewarded_action_through_the_critic() {
    let mut c = tiny_config();
    c.imitation.reward = RewardKind::Sparse;
    c.d4pg.batch_size = 32;
    c.d4pg.n_step = 1;
    c.d4pg.v_max = 2.0;
    c.d4pg.critic_lr = 3e-3;
    c.d4pg.actor_lr = 3e-3;
    c.d4pg.target_update_period = 10;
    let mut learner = Learner::new(&c).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(100);
    let expert = random_frames(&c, 101);
    let frames = random_frames(&c, 102);
    let mut batch = BatchBuffers::zeros(&c);
    batch.obs.copy_from_slice(&frames);
    batch.bootstrap_discount.iter_mut().for_each(|d| *d = 0.0);
    let mut actions = vec![0.0; 32 * 9];
    learner.policy_actions(&frames, &mut actions).unwrap();
    let start: f32 = actions.chunks(9).map(|a| a[0]).sum::<f32>() / 32.0;
    let mut last = Default::default();
    for _ in 0..400 {
        batch
            .actions
            .iter_mut()
            .for_each(|x| *x = rng.random_range(-1.0..1.0));
        for (s, a) in batch.actions.chunks(9).enumerate() {
            batch.sparse_rewards[s] = f32::from(u8::from(a[0] > 0.0));
        }
        last = learner.update(&batch.as_batch(), &expert, &[]).unwrap();
    }
    let last: agent::UpdateMetrics = last;
    learner.policy_actions(&frames, &mut actions).unwrap();
    let end: f32 = actions.chunks(9).map(|a| a[0]).sum::<f32>() / 32.0;
    assert!(end > 0.5 && end > start, "mean a_0: {start} -> {end}");
    // Q(s, pi(s)) is then close to the reward 1 of the positive half.
    assert!(last.mean_q > 0.7, "{last:?}");
}

/// A stand-in for the CPC encoder: a frozen network of our own layers.
struct TinyExtractor(nn::Sequential);

impl nn::Module for TinyExtractor {
    fn forward(&mut self, input: &nn::Tensor) -> &nn::Tensor {
        self.0.forward(input)
    }
    fn backward(&mut self, grad_output: &nn::Tensor) -> &nn::Tensor {
        self.0.backward(grad_output)
    }
    fn visit_params(&self, f: &mut dyn FnMut(&nn::Param)) {
        self.0.visit_params(f)
    }
    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut nn::Param)) {
        self.0.visit_params_mut(f)
    }
}

impl agent::FeatureExtractor for TinyExtractor {
    fn feature_dim(&self) -> usize {
        5
    }
}

fn tiny_extractor(seed: u64) -> Box<TinyExtractor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    Box::new(TinyExtractor(nn::Sequential::new(vec![
        Box::new(nn::Flatten::new()),
        Box::new(nn::Linear::new("cpc.fc", 8 * 8 * 3, 5, &mut rng)),
        Box::new(nn::Tanh::new()),
    ])))
}

#[test]
fn cpc_features_plug_in_through_the_extension_point() {
    let mut c = tiny_config();
    c.imitation.features = FeatureKind::Cpc;
    assert!(matches!(
        Learner::new(&c),
        Err(AgentError::MissingFeatureExtractor)
    ));
    let mut learner = Learner::with_feature_extractor(&c, tiny_extractor(1)).unwrap();
    let frozen = {
        let mut v = Vec::new();
        learner.visit_params(&mut |p| {
            if p.name.starts_with("cpc.") {
                assert!(!p.trainable);
                v.extend_from_slice(&p.value);
            }
        });
        v
    };
    assert_eq!(frozen.len(), 8 * 8 * 3 * 5 + 5);
    let expert = random_frames(&c, 110);
    for i in 0..3 {
        learner
            .update(&random_batch(&c, 111 + i).as_batch(), &expert, &[])
            .unwrap();
    }
    let mut after = Vec::new();
    learner.visit_params(&mut |p| {
        if p.name.starts_with("cpc.") {
            after.extend_from_slice(&p.value);
        }
    });
    assert_eq!(
        after, frozen,
        "D's loss must not train the pretrained features"
    );
    // The actor rebuilds the extractor (other weights) and loads it from the blob.
    let mut blob = vec![0u8; learner.blob_len()];
    learner.write_blob(&mut blob).unwrap();
    let mut acting = ActingNetworks::with_feature_extractor(&blob, &c, tiny_extractor(2)).unwrap();
    let frames = random_frames(&c, 120);
    let mut scores = vec![0.0; 4];
    learner.discriminator_scores(&frames, &mut scores).unwrap();
    let s = acting
        .discriminator_score(&frames[..frame_len(&c)])
        .unwrap();
    assert!((s - scores[0]).abs() < 1e-5, "{s} vs {}", scores[0]);
}

/// A reward with no discriminator (dense, sparse) runs no D pass at all:
/// D's parameters are untouched by updates, its loss is 0, and an update
/// costs fewer FLOPs than the same update with `sparse-imitation` (no
/// expert-frame features, no D(s') on the next states).
#[test]
fn a_reward_without_a_discriminator_runs_no_discriminator() {
    let mut c = tiny_config();
    c.imitation.reward = RewardKind::Dense;
    let batch = random_batch(&c, 3);
    let expert = random_frames(&c, 4);
    let mut l = Learner::new(&c).unwrap();
    let disc = |l: &Learner| {
        let mut v = Vec::new();
        l.visit_params(&mut |p| {
            if p.name.starts_with("discriminator.") {
                v.extend_from_slice(&p.value)
            }
        });
        v
    };
    let before = disc(&l);
    assert!(!before.is_empty());
    let f0 = nn::flops();
    let m = l.update(&batch.as_batch(), &expert, &expert).unwrap();
    let dense_flops = nn::flops() - f0;
    l.update(&batch.as_batch(), &expert, &expert).unwrap();
    assert_eq!(disc(&l), before);
    assert_eq!(m.d_loss, 0.0);

    c.imitation.reward = RewardKind::SparseImitation;
    let mut l = Learner::new(&c).unwrap();
    let f0 = nn::flops();
    l.update(&batch.as_batch(), &expert, &expert).unwrap();
    assert!(nn::flops() - f0 > dense_flops);
    assert_ne!(disc(&l), before);
}

/// `imitation.reward_from_actor_scores` (a deviation, off by default): the
/// imitation reward of an item is the actors' own D(s') when each of its
/// steps has one, and is recomputed as without the option, for that item
/// alone, when one is missing (NaN).
#[test]
fn actor_scores_replace_the_recomputed_reward_of_the_items_that_have_them() {
    let mut c = tiny_config();
    c.imitation.reward = RewardKind::Imitation;
    let mut batch = random_batch(&c, 5);
    let expert = random_frames(&c, 6);
    let (b, n) = (c.d4pg.batch_size, c.d4pg.n_step);
    for (i, s) in batch.actor_scores.iter_mut().enumerate() {
        // Around 0.2, far from an untrained D's 0.5.
        *s = 0.05 + 0.3 * ((i * 7) % 11) as f32 / 10.0;
    }
    let mut learner = Learner::new(&c).unwrap();
    let recomputed = learner
        .gradients(&batch.as_batch(), &expert, &[])
        .unwrap()
        .mean_imitation_reward;
    let recomputed_rows = learner.imitation_rewards().to_vec();
    c.imitation.reward_from_actor_scores = true;
    let mean_over_steps = |scores: &[f32]| {
        let (mut sum, mut count) = (0.0f64, 0usize);
        for s in 0..b {
            for k in 0..batch.steps[s] as usize {
                sum += f64::from(scores[s * n + k]);
                count += 1;
            }
        }
        sum / count as f64
    };
    let from_actors = Learner::new(&c)
        .unwrap()
        .gradients(&batch.as_batch(), &expert, &[])
        .unwrap()
        .mean_imitation_reward;
    assert!((f64::from(from_actors) - mean_over_steps(&batch.actor_scores)).abs() < 1e-5);
    assert!((from_actors - recomputed).abs() > 1e-3);

    // One valid step of item 0 unscored: item 0 alone is recomputed.
    assert!(b >= 2 && batch.steps[0] >= 1);
    batch.actor_scores[0] = f32::NAN;
    let mut learner = Learner::new(&c).unwrap();
    let mixed = learner
        .gradients(&batch.as_batch(), &expert, &[])
        .unwrap()
        .mean_imitation_reward;
    let rows = learner.imitation_rewards();
    for k in 0..batch.steps[0] as usize {
        assert!(
            (rows[k] - recomputed_rows[k]).abs() < 1e-5,
            "item 0 step {k}: {} against {}",
            rows[k],
            recomputed_rows[k]
        );
    }
    assert_eq!(rows[n..], batch.actor_scores[n..]);
    let mut expected = batch.actor_scores.clone();
    expected[..n].copy_from_slice(&recomputed_rows[..n]);
    assert!((f64::from(mixed) - mean_over_steps(&expected)).abs() < 1e-5);
    assert!((mixed - from_actors).abs() > 1e-6);
}

/// k-step conditioning (`imitation.cpc_condition_k`): the heads read the
/// vector of `s_t` and of each item's bootstrap state from the batch (and
/// nothing past an item's steps); the critic gradient still matches finite
/// differences; the acting policy takes the same vector.
#[test]
fn conditioned_heads_read_the_vectors_of_s_t_and_the_bootstrap_state() {
    let mut c = tiny_config();
    c.imitation.reward = RewardKind::Sparse;
    c.imitation.cpc_condition_k = 2;
    c.imitation.cpc_dim = 3;
    // The learner reads no checkpoint: it uses what the batch carries.
    c.imitation.cpc_checkpoint = "unused".into();
    let (b, n, cl) = (c.d4pg.batch_size, c.d4pg.n_step, 3);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(90);
    let mut batch = random_batch(&c, 91);
    assert_eq!(batch.conditions.len(), b * (n + 1) * cl);
    batch
        .conditions
        .iter_mut()
        .for_each(|x| *x = rng.random_range(-1.0..1.0));
    let expert = random_frames(&c, 92);
    let metrics = |batch: &BatchBuffers| {
        let mut learner = Learner::new(&c).unwrap();
        learner.gradients(&batch.as_batch(), &expert, &[]).unwrap()
    };
    let base = metrics(&batch);
    // Item 2 has 1 step: its entries j = 2, 3 are padding.
    let mut padded = batch.clone();
    for j in 2..=n {
        let at = (2 * (n + 1) + j) * cl;
        padded.conditions[at..at + cl].fill(9.0);
    }
    let same = metrics(&padded);
    assert_eq!(
        (same.critic_loss, same.policy_loss),
        (base.critic_loss, base.policy_loss)
    );
    // Its bootstrap state's vector (j = 1) moves the target, so the critic
    // loss, not the policy loss.
    let mut bootstrap = batch.clone();
    let at = (2 * (n + 1) + 1) * cl;
    bootstrap.conditions[at..at + cl].fill(5.0);
    let moved = metrics(&bootstrap);
    assert_ne!(moved.critic_loss, base.critic_loss);
    assert_eq!(moved.policy_loss, base.policy_loss);
    // s_t's vector moves both.
    let mut now = batch.clone();
    now.conditions[..cl].fill(5.0);
    let moved = metrics(&now);
    assert_ne!(moved.critic_loss, base.critic_loss);
    assert_ne!(moved.policy_loss, base.policy_loss);

    let mut learner = Learner::new(&c).unwrap();
    for prefix in ["critic.", "encoder."] {
        check_gradients(&mut learner, &batch, &expert, &[], prefix, |m| {
            m.critic_loss
        });
    }
    let mut short = batch.clone();
    short.conditions.pop();
    let err = learner
        .gradients(&short.as_batch(), &expert, &[])
        .err()
        .unwrap();
    assert!(err.to_string().contains("batch.conditions"), "{err}");

    learner.update(&batch.as_batch(), &expert, &[]).unwrap();
    let mut blob = vec![0u8; learner.blob_len()];
    learner.write_blob(&mut blob).unwrap();
    let mut acting = ActingNetworks::from_blob(&blob, &c).unwrap();
    let frame = &random_frames(&c, 93)[..frame_len(&c)];
    let a0 = acting.act_with(frame, &[0.0, 0.0, 0.0]).unwrap().to_vec();
    let a1 = acting.act_with(frame, &[1.0, -1.0, 0.5]).unwrap().to_vec();
    assert_ne!(a0, a1, "the action depends on the condition");
    let err = acting.act(frame).err().unwrap();
    assert!(err.to_string().contains("condition"), "{err}");
}
