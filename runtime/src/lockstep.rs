//! `lockstep --config F --seed S --steps N`: actor, replay server and
//! learner in one process, in a fixed order, for reproducible tests and
//! debugging.
//!
//! The three are the production ones: the actor's
//! [`Actor::step`](actor::run::Actor::step) over its shared-memory link,
//! the replay server's [`ReplayProcess::poll`] (credits, rate limiter,
//! priorities, batches into shared memory) and the learner's
//! [`LearnerProcess::step`], opened on iceoryx2's process-local service
//! (`local::Service`) under one run id of this process. One round:
//!
//! 1. the actor takes `env_steps_per_update` environment steps (episodes
//!    continue across rounds; before the first round the table is filled to
//!    `max(replay.min_size, d4pg.batch_size)` items), the replay server
//!    polling after each (so the actor's queue never fills);
//! 2. the learner takes the next batch the replay server sent against its
//!    credits (when the rate limiter held it back, the actor takes one more
//!    step and the server polls again, until one comes), updates, and
//!    sends the priorities back with one more credit;
//! 3. every `learner.param_publish_interval` updates the learner publishes
//!    its parameters and the actor pulls them.
//!
//! Every random stream (episode seeds, exploration noise, replay sampling,
//! expert-frame sampling, network initialisation) derives from the seed,
//! and the actor's link has a fixed incarnation, so the same seed and
//! config give the same losses, step for step. The report (one JSON line on
//! stdout) lists them, with the replay server's counters.

use actor::run::{Actor, Episode, RunError, ShmSink};
use iceoryx2::prelude::local;
use learner::train::{LearnerFiles, LearnerProcess, TrainError};
use protocol::Config;
use protocol::transport::RunId;
use replay_server::{ReplayProcess, ServerError, ServerOptions};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Duration;

/// Arguments of `lockstep`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "lockstep",
    about = "Actor, replay server and learner in one process, in a fixed order"
)]
pub struct LockstepArgs {
    /// Run config (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Seed of the run (default run.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Learner steps.
    #[arg(long, default_value_t = 20)]
    pub steps: u64,
    /// Where the learner's metrics.jsonl goes (none when omitted).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Environment steps between learner steps (default
    /// d4pg.batch_size / replay.samples_per_insert, at least 1).
    #[arg(long)]
    pub env_steps_per_update: Option<u64>,
}

/// Errors of a lockstep run, by the process they come from.
#[derive(Debug, thiserror::Error)]
pub enum LockstepError {
    #[error(transparent)]
    Config(#[from] protocol::ConfigError),
    #[error(transparent)]
    Transport(#[from] protocol::transport::TransportError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("learner")]
    Learner(#[from] TrainError),
    #[error("replay server")]
    Replay(#[from] ServerError),
    #[error("actor")]
    Actor(#[from] RunError),
    #[error(
        "no batch after {0} more environment steps: the rate limiter \
         (replay.samples_per_insert, replay.samples_per_insert_tolerance) never admitted one"
    )]
    Stuck(u64),
}

/// `lockstep`: reads the config and runs.
pub fn run_from_args(args: &LockstepArgs) -> Result<LockstepReport, LockstepError> {
    let config = Config::from_file(&args.config)?;
    run(&config, args)
}

/// Environment steps the lockstep actor may take waiting for one batch
/// before the run is declared stuck (the rate limiter never admitting one).
const MAX_STEPS_FOR_ONE_BATCH: u64 = 100_000;

/// What a lockstep run prints (one JSON line).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LockstepReport {
    pub mode: &'static str,
    pub seed: u64,
    pub learner_steps: u64,
    pub env_steps: u64,
    pub episodes: u64,
    pub transitions: u64,
    /// Transitions the actor's link did not deliver (0 in a healthy run).
    pub transitions_dropped: u64,
    pub env_steps_per_update: u64,
    pub param_versions_applied: u64,
    /// The replay server's counters: batches sent, items inserted.
    pub batches_sampled: u64,
    pub items_inserted: u64,
    /// The rate limiter's counters: transitions it let in and sampled items
    /// it counted (`batches_sampled * d4pg.batch_size`).
    pub rate_limiter_inserts: u64,
    pub rate_limiter_samples: u64,
    /// Per learner step, in order.
    pub critic_loss: Vec<f32>,
    pub policy_loss: Vec<f32>,
    pub d_loss: Vec<f32>,
    pub mean_imitation_reward: Vec<f32>,
    pub seconds: f64,
}

/// Runs `args.steps` learner steps in lockstep.
pub fn run(config: &Config, args: &LockstepArgs) -> Result<LockstepReport, LockstepError> {
    let mut config = config.clone();
    let seed = args.seed.unwrap_or(config.run.seed);
    config.run.seed = seed;
    let run_dir: Option<PathBuf> = args.run_dir.clone();
    if let Some(d) = &run_dir {
        std::fs::create_dir_all(d).map_err(|source| LockstepError::Io {
            path: d.clone(),
            source,
        })?;
    }
    let expert = learner::train::expert_frames_for(&config)?;
    let backend =
        agent::select_backend(&config, config.learner.threads).map_err(TrainError::from)?;
    tracing::info!(backend = backend.backend.name(), precision = backend.precision.name(), detail = %backend.detail, "math backend");
    protocol::transport::size_services_for(config.run.actors);
    let run_id = RunId::new(&format!("lockstep-{}-{seed}", std::process::id()))?;
    // The replay server first: it subscribes before the learner asks for
    // batches and the actor publishes.
    let mut replay =
        ReplayProcess::<local::Service>::open(&config, &run_id, &ServerOptions::default())?;
    let files = LearnerFiles {
        checkpoint_dir: None,
        metrics: run_dir.as_ref().map(|d| d.join("metrics.jsonl")),
        stats: None,
    };
    let mut learner = LearnerProcess::<local::Service>::open(&config, expert, &run_id, files)?;
    let sink = ShmSink::<local::Service>::open_with_incarnation(&run_id, 0, &config, 1)?;
    let mut actor = Actor::new(config.clone(), sink, 0, false)?;

    let b = config.d4pg.batch_size;
    let per_update = args.env_steps_per_update.unwrap_or_else(|| {
        let spi = f64::from(config.replay.samples_per_insert).max(1e-9);
        ((b as f64 / spi).round() as u64).max(1)
    });
    let fill_to = config.replay.min_size.max(b);
    let publish_every = config.learner.param_publish_interval.max(1);
    let episode_steps = config.env.episode_steps;
    let mut episode: Option<Episode> = None;
    let mut report = LockstepReport {
        mode: "lockstep",
        seed,
        learner_steps: 0,
        env_steps: 0,
        episodes: 0,
        transitions: 0,
        transitions_dropped: 0,
        env_steps_per_update: per_update,
        param_versions_applied: 0,
        batches_sampled: 0,
        items_inserted: 0,
        rate_limiter_inserts: 0,
        rate_limiter_samples: 0,
        critic_loss: Vec::new(),
        policy_loss: Vec::new(),
        d_loss: Vec::new(),
        mean_imitation_reward: Vec::new(),
        seconds: 0.0,
    };
    // One environment step, then one round of the replay server.
    let mut act = |actor: &mut Actor<ShmSink<local::Service>>,
                   replay: &mut ReplayProcess<local::Service>|
     -> Result<(), LockstepError> {
        let ep = match &mut episode {
            Some(ep) if !ep.done => ep,
            slot => {
                let seed = actor.next_episode_seed();
                slot.insert(actor.begin_episode(seed))
            }
        };
        actor.step(ep, episode_steps)?;
        replay.poll()?;
        Ok(())
    };
    while replay.server.table.items() < fill_to {
        act(&mut actor, &mut replay)?;
    }
    for _ in 0..args.steps {
        for _ in 0..per_update {
            act(&mut actor, &mut replay)?;
        }
        let mut extra = 0u64;
        let m = loop {
            if let Some(m) = learner.step(Duration::ZERO)? {
                break m;
            }
            if extra >= MAX_STEPS_FOR_ONE_BATCH {
                return Err(LockstepError::Stuck(extra));
            }
            act(&mut actor, &mut replay)?;
            extra += 1;
        };
        // The priorities and the credit reach the server at its next poll
        // (the next round's first step).
        if learner.trainer.learner.step().is_multiple_of(publish_every) && actor.pull_params()? {
            report.param_versions_applied += 1;
        }
        report.critic_loss.push(m.critic_loss);
        report.policy_loss.push(m.policy_loss);
        report.d_loss.push(m.d_loss);
        report.mean_imitation_reward.push(m.mean_imitation_reward);
    }
    let stats = learner.finish(Ok(()))?;
    let s = actor.stats();
    drop(actor);
    let replay_stats = replay.finish()?;
    report.learner_steps = stats.learner_steps;
    report.env_steps = s.env_steps;
    report.episodes = s.episodes;
    report.transitions = s.published;
    report.transitions_dropped = s.published - s.delivered;
    report.batches_sampled = replay_stats.stats.batches_sampled;
    report.items_inserted = replay_stats.stats.items_inserted;
    report.rate_limiter_inserts = replay_stats.rate_limiter.inserts;
    report.rate_limiter_samples = replay_stats.rate_limiter.samples;
    report.seconds = stats.uptime_s;
    Ok(report)
}
