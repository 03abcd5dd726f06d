//! From the replay server's batch layout to the agent's [`Batch`](agent::Batch).
//!
//! The replay server writes each item's frames contiguously
//! (`s_t, s_{t+1} .. s_{t+N}`, see `protocol::replay_to_learner`); the
//! agent takes `s_t` of every item in one array and the next states in
//! another. [`fill`] copies the shared-memory sample into preallocated
//! [`BatchBuffers`] (one memcpy per frame, no allocation; of the next
//! states of an item only its bootstrap frame when the update reads no other,
//! `agent::learning::scores_item`) and computes the bootstrap
//! discount `gamma^k * prod_{i<k} d_i` of every item.

use super::TrainError;
use agent::BatchBuffers;
use protocol::Config;
use protocol::replay_to_learner::BatchView;

/// Checks that a batch has the shape the config (and so the learner)
/// expects: frames of `env.frame_stack` stacked frames each.
pub fn check_shape(view: &BatchView<'_>, config: &Config) -> Result<(), TrainError> {
    let l = &view.layout;
    let checks = [
        ("batch_size", config.d4pg.batch_size, l.batch_size),
        ("n_step", config.d4pg.n_step, l.n_step),
        (
            "action_dim",
            agent::networks::action_dim(config.env.task),
            l.action_dim,
        ),
        (
            "frame_bytes",
            config.stacked_observation_len(),
            l.frame_bytes,
        ),
        ("condition_len", config.condition_len(), l.condition_len),
    ];
    for (field, expected, got) in checks {
        if expected != got {
            return Err(TrainError::BatchShape {
                field,
                expected,
                got,
            });
        }
    }
    Ok(())
}

/// Copies `view` into `out` (shaped by `BatchBuffers::zeros` for `config`;
/// [`check_shape`] first). Of an item's next states, only the bootstrap
/// frame is copied when the update will read no other of it
/// (`agent::learning::scores_item`); its other slots keep what they held.
pub fn fill(view: &BatchView<'_>, config: &Config, out: &mut BatchBuffers) {
    let l = &view.layout;
    let (b, n, f) = (l.batch_size, l.n_step, l.frame_bytes);
    let gamma = config.d4pg.discount;
    for item in 0..b {
        let k = (view.steps[item] as usize).clamp(1, n);
        let discounts = &view.discounts[item * n..item * n + k];
        let survive: f32 = discounts.iter().product();
        out.bootstrap_discount[item] = gamma.powi(k as i32) * survive;
        out.steps[item] = k as u32;
    }
    out.actions
        .copy_from_slice(&view.actions[..b * l.action_dim]);
    out.sparse_rewards
        .copy_from_slice(&view.sparse_rewards[..b * n]);
    out.dense_rewards
        .copy_from_slice(&view.dense_rewards[..b * n]);
    out.importance_weights.copy_from_slice(&view.weights[..b]);
    out.actor_scores.copy_from_slice(&view.d_scores[..b * n]);
    out.conditions
        .copy_from_slice(&view.conditions[..b * (n + 1) * l.condition_len]);
    for item in 0..b {
        out.obs[item * f..(item + 1) * f].copy_from_slice(view.frame(item, 0));
        let k = out.steps[item] as usize;
        let scores = &out.actor_scores[item * n..(item + 1) * n];
        let every_next = agent::learning::scores_item(config, k as u32, scores);
        // Past the item's k steps the replay server sends zeros; the agent
        // ignores those entries, but repeat the bootstrap frame as its docs
        // suggest.
        let js = if every_next { 0..n } else { k - 1..k };
        for j in js {
            let src = view.frame(item, (j + 1).min(k));
            let at = (item * n + j) * f;
            out.next_obs[at..at + f].copy_from_slice(src);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::replay_to_learner::{AlignedBuffer, BatchHeader, BatchLayout, BatchViewMut};

    #[test]
    fn frames_rewards_and_bootstrap_discounts_land_where_the_agent_reads_them() {
        let mut config = Config::default();
        config.env.image_size = 8;
        config.network.encoder_channels = vec![4];
        config.d4pg.batch_size = 2;
        config.d4pg.n_step = 3;
        let f = 8 * 8 * 3;
        let layout = BatchLayout::new(2, 3, 9, f);
        let mut buf = AlignedBuffer::new(layout.total_bytes);
        {
            let mut v = BatchViewMut::new(layout, buf.as_bytes_mut()).unwrap();
            v.steps.copy_from_slice(&[3, 2]);
            // Item 1 ends in a terminal state at its second step.
            v.discounts.copy_from_slice(&[1.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
            v.sparse_rewards
                .copy_from_slice(&[0.0, 0.0, 1.0, 0.5, 0.25, 0.0]);
            v.weights.copy_from_slice(&[1.0, 0.5]);
            for item in 0..2 {
                for j in 0..=3 {
                    if j <= v.steps[item] as usize {
                        v.frame_mut(item, j).fill((10 * item + j) as u8);
                    }
                }
            }
        }
        let header = BatchHeader {
            batch_size: 2,
            n_step: 3,
            action_dim: 9,
            frame_width: 8,
            frame_height: 8,
            ..Default::default()
        };
        let view = BatchView::new(&header, buf.as_bytes()).unwrap();
        check_shape(&view, &config).unwrap();
        let mut out = BatchBuffers::zeros(&config);
        config.d4pg.discount = 0.9;
        fill(&view, &config, &mut out);
        assert!(out.obs[..f].iter().all(|&p| p == 0));
        assert!(out.obs[f..].iter().all(|&p| p == 10));
        let next = |item: usize, j: usize| out.next_obs[(item * 3 + j) * f];
        assert_eq!([next(0, 0), next(0, 1), next(0, 2)], [1, 2, 3]);
        // Item 1 has 2 steps: its padding repeats the bootstrap frame.
        assert_eq!([next(1, 0), next(1, 1), next(1, 2)], [11, 12, 12]);
        assert!((out.bootstrap_discount[0] - 0.729).abs() < 1e-6);
        assert_eq!(out.bootstrap_discount[1], 0.0);
        assert_eq!(out.steps, vec![3, 2]);
        assert_eq!(out.importance_weights, vec![1.0, 0.5]);
        assert_eq!(out.sparse_rewards[2], 1.0);

        // A reward without D: the update reads each item's bootstrap frame
        // alone, and only that one is copied.
        config.imitation.reward = protocol::config::RewardKind::Dense;
        let mut out = BatchBuffers::zeros(&config);
        fill(&view, &config, &mut out);
        let next = |item: usize, j: usize| out.next_obs[(item * 3 + j) * f];
        assert_eq!([next(0, 0), next(0, 1), next(0, 2)], [0, 0, 3]);
        assert_eq!([next(1, 0), next(1, 1), next(1, 2)], [0, 12, 0]);
        assert!(out.obs[f..].iter().all(|&p| p == 10));
        assert!((out.bootstrap_discount[0] - 0.729).abs() < 1e-6);

        // The actors' scores: an item scored at each of its steps reads its
        // bootstrap frame alone, whatever lies past its steps (item 1 has 2).
        config.imitation.reward = protocol::config::RewardKind::Imitation;
        config.imitation.reward_from_actor_scores = true;
        let mut fill_scored = |scores: [f32; 6]| {
            BatchViewMut::new(layout, buf.as_bytes_mut())
                .unwrap()
                .d_scores
                .copy_from_slice(&scores);
            let view = BatchView::new(&header, buf.as_bytes()).unwrap();
            let mut out = BatchBuffers::zeros(&config);
            fill(&view, &config, &mut out);
            out
        };
        let next =
            |out: &BatchBuffers, item: usize| [0, 1, 2].map(|j| out.next_obs[(item * 3 + j) * f]);
        let out = fill_scored([0.2, 0.3, 0.4, 0.5, 0.6, f32::NAN]);
        assert_eq!(next(&out, 0), [0, 0, 3]);
        assert_eq!(next(&out, 1), [0, 12, 0]);
        // An unscored step within item 1's steps: all of its frames.
        let out = fill_scored([0.2, 0.3, 0.4, 0.5, f32::NAN, f32::NAN]);
        assert_eq!(next(&out, 0), [0, 0, 3]);
        assert_eq!(next(&out, 1), [11, 12, 12]);
        assert_eq!(out.actor_scores[..4], [0.2, 0.3, 0.4, 0.5]);
    }

    #[test]
    fn stacked_frames_are_the_expected_frame_bytes() {
        let mut config = Config::default();
        config.env.frame_stack = 3;
        let header = |channels: u32| BatchHeader {
            batch_size: 64,
            n_step: 5,
            action_dim: 9,
            frame_width: 64,
            frame_height: 64,
            frame_channels: channels,
            ..Default::default()
        };
        for (channels, ok) in [(9, true), (3, false)] {
            let h = header(channels);
            let buf = AlignedBuffer::new(h.layout().total_bytes);
            let view = BatchView::new(&h, buf.as_bytes()).unwrap();
            assert_eq!(
                check_shape(&view, &config).is_ok(),
                ok,
                "{channels} channels"
            );
        }
    }

    #[test]
    fn a_batch_of_another_shape_is_refused_by_name() {
        let config = Config::default();
        let layout = BatchLayout::new(3, 5, 9, 64 * 64 * 3);
        let buf = AlignedBuffer::new(layout.total_bytes);
        let header = BatchHeader {
            batch_size: 3,
            n_step: 5,
            action_dim: 9,
            frame_width: 64,
            frame_height: 64,
            ..Default::default()
        };
        let view = BatchView::new(&header, buf.as_bytes()).unwrap();
        let err = check_shape(&view, &config).unwrap_err();
        assert!(err.to_string().contains("batch_size"), "{err}");
    }
}
