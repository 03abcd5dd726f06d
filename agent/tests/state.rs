//! The agent on proprioceptive state (`env.observation = "state"`): the
//! walker's expert is trained this way (section 7.6).

use agent::learning::frame_len;
use agent::networks::state_to_bytes;
use agent::{ActingNetworks, BatchBuffers, Learner};
use protocol::config::{Config, Observation, RewardKind, Task, WALKER_STATE_DIM};
use rand::{Rng, SeedableRng};

fn state_config() -> Config {
    let mut c = Config::default();
    c.env.task = Task::Walker;
    c.env.observation = Observation::State;
    c.imitation.reward = RewardKind::Dense;
    c.network.feature_dim = 32;
    c.network.head_hidden = vec![64, 64];
    c.d4pg.batch_size = 32;
    c.d4pg.n_step = 1;
    c.d4pg.atoms = 51;
    c.d4pg.v_max = 10.0;
    c.d4pg.critic_lr = 1e-3;
    c.d4pg.actor_lr = 1e-3;
    c
}

fn random_states(c: &Config, n: usize, rng: &mut impl Rng) -> Vec<u8> {
    let mut out = vec![0u8; n * frame_len(c)];
    let mut state = vec![0.0f32; WALKER_STATE_DIM];
    for chunk in out.chunks_exact_mut(frame_len(c)) {
        state
            .iter_mut()
            .for_each(|x| *x = rng.random_range(-1.0..1.0));
        state_to_bytes(&state, chunk);
    }
    out
}

/// A one-step bandit: the reward grows along `+1, -1, +1, ...` in action
/// space, whatever the state. D4PG's policy must move that way in every
/// dimension.
#[test]
fn d4pg_on_state_learns_a_one_step_bandit() {
    let c = state_config();
    assert_eq!(frame_len(&c), 4 * WALKER_STATE_DIM);
    let b = c.d4pg.batch_size;
    let a = 6;
    let sign = |i: usize| if i.is_multiple_of(2) { 1.0f32 } else { -1.0 };
    let mut learner = Learner::new(&c).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let probe = random_states(&c, b, &mut rng);
    // Mean of sign_i * a_i under the policy: 1 at the optimum.
    let alignment = |learner: &mut Learner| {
        let mut actions = vec![0.0; b * a];
        learner.policy_actions(&probe, &mut actions).unwrap();
        let sum: f32 = actions
            .iter()
            .enumerate()
            .map(|(i, x)| sign(i % a) * x)
            .sum();
        sum / actions.len() as f32
    };
    let before = alignment(&mut learner);
    let no_expert = vec![0u8; b * frame_len(&c)];
    let mut batch = BatchBuffers::zeros(&c);
    for _ in 0..800 {
        batch.obs = random_states(&c, b, &mut rng);
        batch.next_obs = random_states(&c, b, &mut rng);
        for s in 0..b {
            let act = &mut batch.actions[s * a..(s + 1) * a];
            act.iter_mut()
                .for_each(|x| *x = rng.random_range(-1.0..1.0));
            let along: f32 = act
                .iter()
                .enumerate()
                .map(|(i, x)| sign(i) * x)
                .sum::<f32>();
            batch.dense_rewards[s] = 5.0 * (1.0 + along / a as f32);
            batch.bootstrap_discount[s] = 0.0;
        }
        let m = learner.update(&batch.as_batch(), &no_expert, &[]).unwrap();
        assert!(m.critic_loss.is_finite());
    }
    let after = alignment(&mut learner);
    assert!(
        before.abs() < 0.3 && after > 0.8,
        "alignment of the policy's actions went from {before} to {after}"
    );

    // The actor's networks from the blob act like the learner on states.
    let mut blob = vec![0u8; learner.blob_len()];
    learner.write_blob(&mut blob).unwrap();
    let mut acting = ActingNetworks::from_blob(&blob, &c).unwrap();
    let mut actions = vec![0.0; b * a];
    learner.policy_actions(&probe, &mut actions).unwrap();
    let fl = frame_len(&c);
    for i in 0..b {
        let got = acting.act(&probe[i * fl..(i + 1) * fl]).unwrap();
        for (x, y) in got.iter().zip(&actions[i * a..(i + 1) * a]) {
            assert!((x - y).abs() < 1e-4, "acting {x} vs learner {y}");
        }
    }
    // A frame-sized input is refused by state networks.
    let frame = vec![0u8; 64 * 64 * 3];
    assert!(acting.act(&frame).is_err());
}
