//! `learner train --lockstep --seed S --steps N`: actor, replay and learner
//! in one process, in a fixed order, for reproducible tests and debugging.
//!
//! The same code as the distributed run, without iceoryx2: the actor loop
//! of `actor::run` sends into a [`TableSink`] that inserts straight into a
//! `replay_server::ReplayTable` in memory, and the learner's
//! [`Trainer`](crate::train::Trainer) samples from that table. One round:
//!
//! 1. the actor takes `env_steps_per_update` environment steps (episodes
//!    continue across rounds; the first round fills the table to
//!    `max(replay.min_size, d4pg.batch_size)` items first);
//! 2. the table samples one prioritized batch;
//! 3. the learner updates on it, and the new priorities go back to the table;
//! 4. every `learner.param_publish_interval` updates the actor loads the
//!    learner's parameter blob.
//!
//! Every random stream (episode seeds, exploration noise, replay sampling,
//! expert-frame sampling, network initialisation) derives from the seed,
//! so the same seed and config give the same losses, step for step. The
//! report (one JSON line on stdout) lists them.

use crate::train::{MetricsLine, TrainArgs, TrainError, Trainer, expert_frames_for};
use actor::run::{Actor, Episode, RunError, Sink};
use protocol::Config;
use protocol::actor_to_replay::TransitionHeader;
use protocol::learner_to_actor::ParamsHeader;
use protocol::replay_to_learner::{AlignedBuffer, BatchView};
use protocol::transport::{ActorLinkCounters, Delivery};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use replay_server::{ReplayTable, Sequencer, TableConfig};
use serde::Serialize;
use std::path::PathBuf;

/// The lockstep actor's sink: transitions go straight into a replay table.
pub struct TableSink {
    pub table: ReplayTable,
    frame: Vec<u8>,
    sequencer: Sequencer,
    counters: ActorLinkCounters,
}

impl TableSink {
    /// A table of `config`'s replay settings, fed by actor `actor_id`.
    pub fn new(config: &Config, actor_id: u32) -> Result<Self, TrainError> {
        let table = ReplayTable::new(
            TableConfig::from_config(config).map_err(|e| TrainError::Lockstep(e.to_string()))?,
        )
        .map_err(|e| TrainError::Lockstep(e.to_string()))?;
        Ok(Self {
            table,
            frame: vec![0; config.observation_len()],
            sequencer: Sequencer::new(actor_id, 1),
            counters: ActorLinkCounters::default(),
        })
    }
}

impl Sink for TableSink {
    fn begin(&mut self) -> Result<&mut [u8], RunError> {
        Ok(&mut self.frame)
    }

    fn send(&mut self, mut header: TransitionHeader) -> Result<Delivery, RunError> {
        self.sequencer.stamp(&mut header);
        self.table.insert(&header, &self.frame);
        self.counters.published += 1;
        self.counters.delivered += 1;
        Ok(Delivery::Delivered)
    }

    fn pull_params(
        &mut self,
        _apply: &mut dyn FnMut(&ParamsHeader, &[u8]),
    ) -> Result<(), RunError> {
        // Parameters are handed over directly (`Actor::apply_params`).
        Ok(())
    }

    fn counters(&self) -> ActorLinkCounters {
        self.counters
    }

    fn incarnation(&self) -> u64 {
        self.sequencer.incarnation
    }

    fn termination_requested(&self) -> bool {
        false
    }
}

/// What a lockstep run prints (one JSON line).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LockstepReport {
    pub mode: &'static str,
    pub seed: u64,
    pub learner_steps: u64,
    pub env_steps: u64,
    pub episodes: u64,
    pub transitions: u64,
    pub env_steps_per_update: u64,
    pub param_versions_applied: u64,
    /// Per learner step, in order.
    pub critic_loss: Vec<f32>,
    pub policy_loss: Vec<f32>,
    pub d_loss: Vec<f32>,
    pub mean_imitation_reward: Vec<f32>,
    pub seconds: f64,
}

/// Runs `args.steps` learner steps in lockstep.
pub fn run(config: &Config, args: &TrainArgs) -> Result<LockstepReport, TrainError> {
    let mut config = config.clone();
    let seed = args.seed.unwrap_or(config.run.seed);
    config.run.seed = seed;
    let run_dir: Option<PathBuf> = args.run_dir.clone();
    if let Some(d) = &run_dir {
        std::fs::create_dir_all(d).map_err(crate::train::io_err(d))?;
    }
    let expert = expert_frames_for(&config)?;
    let backend = agent::select_backend(&config, config.learner.threads)?;
    tracing::info!(backend = backend.backend.name(), precision = backend.precision.name(), detail = %backend.detail, "math backend");
    let mut trainer = Trainer::new(&config, expert, seed ^ 0x1EA2)?;
    if let Some(d) = &run_dir {
        trainer.write_metrics_to(&d.join("metrics.jsonl"))?;
    }
    let sink = TableSink::new(&config, 0)?;
    let mut actor = Actor::new(config.clone(), sink, 0, false).map_err(actor_err)?;
    let mut sample_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x005A_3F1E);
    let b = config.d4pg.batch_size;
    let per_update = args.env_steps_per_update.unwrap_or_else(|| {
        let spi = f64::from(config.replay.samples_per_insert).max(1e-9);
        ((b as f64 / spi).round() as u64).max(1)
    });
    let fill_to = config.replay.min_size.max(b);
    let mut buf = AlignedBuffer::default();
    let mut blob = vec![0u8; trainer.learner.blob_len()];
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
        env_steps_per_update: per_update,
        param_versions_applied: 0,
        critic_loss: Vec::new(),
        policy_loss: Vec::new(),
        d_loss: Vec::new(),
        mean_imitation_reward: Vec::new(),
        seconds: 0.0,
    };
    let mut act = |actor: &mut Actor<TableSink>, steps: u64| -> Result<(), TrainError> {
        let target = actor.stats().env_steps + steps;
        while actor.stats().env_steps < target {
            let ep = match &mut episode {
                Some(ep) if !ep.done => ep,
                slot => {
                    let seed = actor.next_episode_seed();
                    slot.insert(actor.begin_episode(seed))
                }
            };
            actor.step(ep, episode_steps).map_err(actor_err)?;
        }
        Ok(())
    };
    while actor.sink_mut().table.items() < fill_to {
        act(&mut actor, 1)?;
    }
    for _ in 0..args.steps {
        act(&mut actor, per_update)?;
        let seq = trainer.learner.step();
        let header = actor
            .sink_mut()
            .table
            .sample_batch(&mut sample_rng, b, seq, &mut buf)
            .map_err(|e| TrainError::Lockstep(e.to_string()))?;
        let view = BatchView::new(&header, buf.as_bytes())?;
        let started = std::time::Instant::now();
        let m = trainer.update(&view)?;
        let update_ms = started.elapsed().as_secs_f64() * 1e3;
        for e in trainer.priority_entries() {
            actor.sink_mut().table.update_priority(e.key, e.priority);
        }
        let step = trainer.learner.step();
        if step.is_multiple_of(publish_every) {
            let n = trainer.learner.write_blob(&mut blob)?;
            if actor.apply_params(&blob[..n], step).map_err(actor_err)? {
                report.param_versions_applied += 1;
            }
        }
        trainer.log_metrics(&MetricsLine {
            update: m,
            time_s: trainer.elapsed_s(),
            update_ms,
            wait_ms: 0.0,
            batch_seq: seq,
            replay_size: header.replay_size,
            replay_inserts: header.inserts,
        })?;
        report.critic_loss.push(m.critic_loss);
        report.policy_loss.push(m.policy_loss);
        report.d_loss.push(m.d_loss);
        report.mean_imitation_reward.push(m.mean_imitation_reward);
    }
    trainer.flush_metrics()?;
    let s = actor.stats();
    report.learner_steps = trainer.learner.step();
    report.env_steps = s.env_steps;
    report.episodes = s.episodes;
    report.transitions = s.published;
    report.seconds = trainer.elapsed_s();
    Ok(report)
}

fn actor_err(e: RunError) -> TrainError {
    TrainError::Lockstep(format!("actor: {e}"))
}
