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
    /// On oneDNN bf16, the baseline timed in the same run, each of its
    /// updates right after one of the above: median and fastest update
    /// with every layer boundary an f32 tensor (`nn::without_staging`: no
    /// norm writes bf16 straight into the next convolution's input). Null
    /// elsewhere (nothing is staged there).
    pub unstaged_update_ms: Option<f64>,
    pub unstaged_update_ms_min: Option<f64>,
    /// `unstaged_update_ms / update_ms`.
    pub staging_speedup: Option<f64>,
    /// Timed updates.
    pub updates: usize,
    /// Critic loss of the last update (a sanity figure).
    pub last_critic_loss: f32,
    /// Mean time of each phase of the update over the timed updates.
    pub phases: PhaseTimes,
    /// `faer` or `onednn` (after `learner.backend`, `NN_BACKEND`).
    pub backend: String,
    /// `f32` or `bf16`.
    pub precision: String,
    /// GFLOP of one update: every convolution and linear layer's forward,
    /// backward and inference pass, counted from the layer shapes
    /// (`nn::flops`, 2 per multiply-add).
    pub gflop_per_update: f64,
    /// `gflop_per_update` over the median update time.
    pub gflops: f64,
    /// The roof at the same thread count, measured in this run: the larger
    /// of a oneDNN 2048^3 matmul and a large 3x3 convolution (null without
    /// oneDNN).
    pub roof_f32_gflops: Option<f64>,
    pub roof_bf16_gflops: Option<f64>,
    /// `gflops` over the roof of this run's precision.
    pub fraction_of_roof: Option<f64>,
    /// The oneDNN implementations the update's primitives got.
    pub kernels: Vec<String>,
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
    // Frames are random bytes; a state vector random f32 values in [-1, 1]
    // (random bytes read as f32 are NaNs and huge values).
    let state = config.env.observation == protocol::config::Observation::State;
    for buf in [&mut batch.obs, &mut batch.next_obs] {
        if state {
            for chunk in buf.chunks_exact_mut(4) {
                chunk.copy_from_slice(&rng.random_range(-1.0f32..1.0).to_le_bytes());
            }
        } else {
            buf.iter_mut().for_each(|x| *x = rng.random());
        }
    }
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
    // Read only with imitation.reward_from_actor_scores.
    batch
        .actor_scores
        .iter_mut()
        .for_each(|x| *x = rng.random_range(0.0..1.0));
    let frame = agent::learning::frame_len(config);
    let b = config.d4pg.batch_size;
    let expert: Vec<u8> = (0..b * frame).map(|_| rng.random()).collect();
    let goal: Vec<u8> = (0..b * frame).map(|_| rng.random()).collect();
    let (expert, goal) = if state {
        // The discriminators see frames, not states; the bench's expert and
        // goal inputs are then unused values of the right length.
        (vec![0u8; expert.len()], vec![0u8; goal.len()])
    } else {
        (expert, goal)
    };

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
    let baseline = nn::current_backend() == (nn::Backend::OneDnn, nn::Precision::Bf16);
    if baseline {
        // The baseline's primitives are made outside the timing too.
        nn::without_staging(|| learner.update(&batch.as_batch(), &expert, &goal))?;
    }
    let flops_before = nn::flops();
    let mut times = Vec::with_capacity(iters);
    let mut unstaged = Vec::with_capacity(iters);
    let mut last = None;
    let mut phases = PhaseTimes::default();
    for _ in 0..iters {
        if baseline {
            let t = Instant::now();
            nn::without_staging(|| learner.update(&batch.as_batch(), &expert, &goal))?;
            unstaged.push(t.elapsed().as_secs_f64() * 1e3);
        }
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
    let runs = if baseline { 2 * iters } else { iters };
    let gflop_per_update = (nn::flops() - flops_before) as f64 / runs as f64 / 1e9;
    times.sort_by(f64::total_cmp);
    unstaged.sort_by(f64::total_cmp);
    let update_ms = times[times.len() / 2];
    let unstaged_ms = unstaged.get(unstaged.len() / 2).copied();
    let gflops = gflop_per_update / (update_ms / 1e3);
    let (roof_f32, roof_bf16) = match nn::onednn_available() {
        Ok(_) => (
            nn::roof_gflops(nn::Precision::F32).ok(),
            nn::roof_gflops(nn::Precision::Bf16).ok(),
        ),
        Err(_) => (None, None),
    };
    let roof = match backend.precision {
        nn::Precision::F32 => roof_f32,
        nn::Precision::Bf16 => roof_bf16,
    };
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
        update_ms,
        update_ms_min: times[0],
        unstaged_update_ms: unstaged_ms,
        unstaged_update_ms_min: unstaged.first().copied(),
        staging_speedup: unstaged_ms.map(|u| u / update_ms),
        updates: iters,
        last_critic_loss: last.map_or(f32::NAN, |m| m.critic_loss),
        phases,
        backend: backend.backend.name().into(),
        precision: backend.precision.name().into(),
        gflop_per_update,
        gflops,
        roof_f32_gflops: roof_f32,
        roof_bf16_gflops: roof_bf16,
        fraction_of_roof: roof.map(|r| gflops / r),
        kernels: nn::onednn_kernels(),
    };
    eprintln!(
        "learner bench: {} {}: {gflop_per_update:.2} GFLOP per update, {gflops:.0} GFLOP/s; roof f32 {} bf16 {} GFLOP/s",
        report.backend,
        report.precision,
        roof_f32.map_or("-".into(), |r| format!("{r:.0}")),
        roof_bf16.map_or("-".into(), |r| format!("{r:.0}")),
    );
    eprintln!(
        "learner bench: update {:.1} ms (median of {iters}, min {:.1} ms)",
        report.update_ms, report.update_ms_min
    );
    if let (Some(u), Some(umin)) = (unstaged_ms, unstaged.first()) {
        eprintln!(
            "learner bench: baseline with f32 between all layers (interleaved): {u:.1} ms (min {umin:.1} ms); staging x{:.3}",
            u / update_ms
        );
    }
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
