//! `learner bench`: the time of one full learner update (critic, policy, D,
//! and D_goal when the reward uses it) at a profile's batch size, on a
//! synthetic batch of random frames. One warm-up update, then timed ones;
//! the figure is the median. `launch/bench-learner.sh` runs it beside the
//! PyTorch twin `learner/pytorch/bench_update.py`.

use agent::{BatchBuffers, Learner, PhaseTimes};
use protocol::Config;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::time::Instant;

/// Options of [`run_bench_with`].
#[derive(Debug, Clone, Default)]
pub struct BenchOptions {
    /// Profile name for the report (the config file's stem).
    pub profile: String,
    /// Print the report as one JSON line at the end.
    pub json: bool,
    /// Timed updates; `None` picks enough for about 10 s (3 to 20).
    pub iters: Option<usize>,
}

/// What `learner bench` measured.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub profile: String,
    pub batch_size: usize,
    pub image_size: u32,
    pub encoder_channels: Vec<usize>,
    pub convs_per_block: usize,
    pub feature_dim: usize,
    pub n_step: usize,
    pub threads: usize,
    /// Trainable parameters of the online critic (torso + head).
    pub critic_params: usize,
    /// Median milliseconds of one update.
    pub update_ms: f64,
    /// Fastest update.
    pub update_ms_min: f64,
    /// Timed updates.
    pub updates: usize,
    /// Critic loss of the last update (a sanity figure).
    pub last_critic_loss: f32,
    /// Mean time of each phase of the update over the timed updates.
    pub phases: PhaseTimes,
}

/// Times the update with the default options (profile `custom`).
pub fn run_bench(config: &Config, json: bool) -> anyhow::Result<BenchReport> {
    run_bench_with(
        config,
        &BenchOptions {
            profile: "custom".into(),
            json,
            iters: None,
        },
    )
}

/// Times the update; prints a human line per figure, and with
/// `options.json` one JSON line of the [`BenchReport`] at the end.
pub fn run_bench_with(config: &Config, options: &BenchOptions) -> anyhow::Result<BenchReport> {
    let backend = agent::select_backend(config, config.learner.threads)?;
    eprintln!("learner bench: backend {}", backend.detail);
    let mut learner = Learner::new(config)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(config.run.seed ^ 0xbe7c);
    let mut batch = BatchBuffers::zeros(config);
    batch.obs.iter_mut().for_each(|x| *x = rng.random());
    batch.next_obs.iter_mut().for_each(|x| *x = rng.random());
    batch
        .actions
        .iter_mut()
        .for_each(|x| *x = rng.random_range(-1.0..1.0));
    batch
        .sparse_rewards
        .iter_mut()
        .for_each(|x| *x = f32::from(rng.random_bool(0.1)));
    batch
        .dense_rewards
        .iter_mut()
        .for_each(|x| *x = rng.random_range(0.0..1.25));
    batch
        .importance_weights
        .iter_mut()
        .for_each(|x| *x = rng.random_range(0.2..1.0));
    let frame = agent::learning::frame_len(config);
    let b = config.d4pg.batch_size;
    let expert: Vec<u8> = (0..b * frame).map(|_| rng.random()).collect();
    let goal: Vec<u8> = (0..b * frame).map(|_| rng.random()).collect();

    let mut critic_params = 0;
    learner.visit_params(&mut |p| {
        if p.trainable && (p.name.starts_with("encoder.") || p.name.starts_with("critic.")) {
            critic_params += p.len();
        }
    });
    let warm = Instant::now();
    learner.update(&batch.as_batch(), &expert, &goal)?;
    let warm_ms = warm.elapsed().as_secs_f64() * 1e3;
    let iters = options
        .iters
        .unwrap_or_else(|| ((10_000.0 / warm_ms.max(1.0)) as usize).clamp(3, 20))
        .max(1);
    eprintln!(
        "learner bench: profile {}, batch {b}, {}x{} frames, {} threads, warm-up {warm_ms:.1} ms, timing {iters} updates",
        options.profile, config.env.image_size, config.env.image_size, config.learner.threads
    );
    let mut times = Vec::with_capacity(iters);
    let mut last = None;
    let mut phases = PhaseTimes::default();
    for _ in 0..iters {
        let t = Instant::now();
        last = Some(learner.update(&batch.as_batch(), &expert, &goal)?);
        times.push(t.elapsed().as_secs_f64() * 1e3);
        let p = learner.phase_times();
        for (sum, x) in [
            (&mut phases.next_state_scores_ms, p.next_state_scores_ms),
            (&mut phases.target_ms, p.target_ms),
            (&mut phases.expert_features_ms, p.expert_features_ms),
            (&mut phases.policy_ms, p.policy_ms),
            (&mut phases.critic_ms, p.critic_ms),
            (&mut phases.discriminator_ms, p.discriminator_ms),
            (&mut phases.apply_ms, p.apply_ms),
        ] {
            *sum += x / iters as f64;
        }
    }
    times.sort_by(f64::total_cmp);
    let report = BenchReport {
        profile: options.profile.clone(),
        batch_size: b,
        image_size: config.env.image_size,
        encoder_channels: config.network.encoder_channels.clone(),
        convs_per_block: config.network.convs_per_block,
        feature_dim: config.network.feature_dim,
        n_step: config.d4pg.n_step,
        threads: config.learner.threads,
        critic_params,
        update_ms: times[times.len() / 2],
        update_ms_min: times[0],
        updates: iters,
        last_critic_loss: last.map_or(f32::NAN, |m| m.critic_loss),
        phases,
    };
    eprintln!(
        "learner bench: update {:.1} ms (median of {iters}, min {:.1} ms)",
        report.update_ms, report.update_ms_min
    );
    eprintln!(
        "learner bench: phases (mean ms): D(s') on next states {:.1}, target {:.1}, expert features {:.1}, policy {:.1}, critic {:.1}, D {:.1}, apply {:.1}",
        phases.next_state_scores_ms,
        phases.target_ms,
        phases.expert_features_ms,
        phases.policy_ms,
        phases.critic_ms,
        phases.discriminator_ms,
        phases.apply_ms
    );
    if options.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_runs_a_tiny_profile_and_reports_it() {
        let mut c = Config::default();
        c.env.image_size = 8;
        c.network.encoder_channels = vec![4];
        c.network.feature_dim = 8;
        c.network.head_hidden = vec![8];
        c.d4pg.batch_size = 2;
        c.learner.threads = 1;
        let options = BenchOptions {
            profile: "tiny".into(),
            json: false,
            iters: Some(2),
        };
        let report = run_bench_with(&c, &options).unwrap();
        assert_eq!(report.profile, "tiny");
        assert_eq!(report.updates, 2);
        assert_eq!(report.batch_size, 2);
        assert!(report.update_ms > 0.0 && report.update_ms_min <= report.update_ms);
        assert!(report.last_critic_loss.is_finite());
        let json = serde_json::to_value(&report).unwrap();
        assert!(json.get("update_ms").is_some());
    }
}
