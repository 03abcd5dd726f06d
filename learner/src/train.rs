//! `learner train`: the learner process around the agent's update step.
//!
//! One loop, in this order: receive a prioritized batch from the replay
//! server (shared memory), turn it into the agent's [`Batch`], sample expert
//! (and goal) frames from the demonstrations, call
//! [`Learner::update`], send the new priorities back with one more batch
//! credit, and on schedule publish a parameter blob (written straight into
//! the loaned shared-memory sample), write a checkpoint and a metrics line.
//!
//! - Expert frames come from `run.demos` (frames only: the agent never sees
//!   the expert's actions), the `train` split. A reward without a
//!   discriminator (`dense`, `sparse`) needs none: `run.demos` is not read
//!   (it need not exist) and the discriminator's expert inputs are zeros.
//! - Parameter blobs carry the learner step as their version; the first is
//!   published after `learner.param_publish_interval` updates, or at once
//!   when the learner resumed from a checkpoint.
//! - Checkpoints go to `RUN_DIR/checkpoint` every
//!   `learner.checkpoint_interval` updates and at a clean exit; a learner
//!   started with a checkpoint there resumes from it (step counter,
//!   networks, Adam state).
//! - Metrics: one JSON line per update in `RUN_DIR/metrics.jsonl`
//!   ([`MetricsLine`]), a tracing summary every 10 s.
//! - A NaN or infinite loss stops the learner with an error naming the loss;
//!   no checkpoint is written after it, so the last good one is kept.
//! - SIGTERM / SIGINT: finish the current update, checkpoint, write the
//!   `--stats` file, exit 0.
//!
//! The `lockstep` binary (crate `runtime`) runs the same
//! [`LearnerProcess`] beside an actor and the replay server in one process.

pub mod batch;
pub mod status;
pub mod summary;
pub mod tools;

use agent::{BatchBuffers, ExpertFrames, Learner, UpdateMetrics};
use iceoryx2::prelude::ipc;
use protocol::Config;
use protocol::learner_to_replay::PriorityEntry;
use protocol::replay_to_learner::BatchView;
use protocol::transport::{LearnerLink, MAX_BATCH_CREDITS, RunId, TransportError};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Arguments of `learner train`.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Run config (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Run id: prefixes every shared-memory service of the run.
    #[arg(long)]
    pub run_id: String,
    /// Metrics, checkpoints (default runs/<run-id>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Final counters (JSON), also rewritten every few seconds.
    #[arg(long)]
    pub stats: Option<PathBuf>,
    /// Stop after this many learner steps (overrides learner.max_steps).
    #[arg(long)]
    pub max_steps: Option<u64>,
}

/// Errors of the learner process.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Config(#[from] protocol::ConfigError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Batch(#[from] protocol::replay_to_learner::BatchError),
    #[error(transparent)]
    Agent(#[from] agent::AgentError),
    #[error(transparent)]
    Demos(#[from] demos::DemoError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "demonstrations {path} hold {got}x{got_h} frames, the config's env.image_size is {expected}"
    )]
    DemoFrameSize {
        path: PathBuf,
        expected: u32,
        got: u32,
        got_h: u32,
    },
    #[error("demonstrations {path} hold no episode of the train split")]
    NoDemos { path: PathBuf },
    #[error(
        "imitation.max_demo_episodes = {wanted}, but demonstrations {path} hold only {have} \
         episodes of the train split"
    )]
    TooFewDemos {
        path: PathBuf,
        wanted: usize,
        have: usize,
    },
    #[error("batch from the replay server has {field} = {got}, the config says {expected}")]
    BatchShape {
        field: &'static str,
        expected: usize,
        got: usize,
    },
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_owned(),
        source,
    }
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct MetricsLine {
    #[serde(flatten)]
    pub update: UpdateMetrics,
    /// Seconds since the learner started.
    pub time_s: f64,
    /// Milliseconds of this update (batch conversion + update).
    pub update_ms: f64,
    /// Milliseconds waited for this batch.
    pub wait_ms: f64,
    pub batch_seq: u64,
    pub replay_size: u64,
    pub replay_inserts: u64,
}

/// The learner's counters (its `--stats` file).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct LearnerStats {
    pub pid: u32,
    /// Learner step now (counting steps before a resume).
    pub learner_steps: u64,
    /// Updates done by this process.
    pub updates_this_run: u64,
    pub resumed_from_step: u64,
    /// The incarnation stamped on this process's parameter blobs.
    pub incarnation: u64,
    pub batches_received: u64,
    pub param_versions_published: u64,
    pub last_param_version: u64,
    pub checkpoints_written: u64,
    /// Seconds spent in updates and waiting for batches.
    pub update_s: f64,
    pub wait_s: f64,
    pub uptime_s: f64,
    pub learner_steps_per_s: f64,
    pub final_record: bool,
}

/// Loads the frames of the `train` split of a demonstrations file: its
/// first `max_episodes` episodes in file order (0 = all; more than the file
/// holds is an error).
pub fn load_expert_frames(
    path: &Path,
    image_size: u32,
    max_episodes: usize,
) -> Result<ExpertFrames, TrainError> {
    let reader = demos::DemoReader::open(path)?;
    let info = reader.info();
    if info.width != image_size || info.height != image_size {
        return Err(TrainError::DemoFrameSize {
            path: path.to_owned(),
            expected: image_size,
            got: info.width,
            got_h: info.height,
        });
    }
    let train: Vec<u32> = reader
        .episodes()
        .iter()
        .filter(|e| e.split == demos::Split::Train && e.length > 0)
        .map(|e| e.index)
        .collect();
    if train.is_empty() {
        return Err(TrainError::NoDemos {
            path: path.to_owned(),
        });
    }
    if max_episodes > train.len() {
        return Err(TrainError::TooFewDemos {
            path: path.to_owned(),
            wanted: max_episodes,
            have: train.len(),
        });
    }
    let keep = if max_episodes == 0 {
        train.len()
    } else {
        max_episodes
    };
    let mut episodes = Vec::with_capacity(keep);
    for &index in &train[..keep] {
        episodes.push(reader.load_frames(index)?.data);
    }
    Ok(ExpertFrames::new(image_size, episodes)?)
}

/// The expert frames `config` needs: those of `run.demos` when the reward
/// uses a discriminator, none (`Ok(None)`, the file is not opened) for the
/// task rewards alone. They are sampled as observations of
/// `env.frame_stack` frames of one demonstration, stacked as the replay
/// server stacks the agent's.
pub fn expert_frames_for(config: &Config) -> Result<Option<ExpertFrames>, TrainError> {
    if agent::reward::uses_discriminator(config.imitation.reward) {
        let frames = load_expert_frames(
            &config.run.demos,
            config.env.image_size,
            config.imitation.max_demo_episodes,
        )?;
        Ok(Some(frames.with_frame_stack(config.frame_stack())?))
    } else {
        Ok(None)
    }
}

/// The agent's learner with what one step needs around it: the batch
/// buffers, expert frames, the sampling stream, metrics output. Shared by
/// the learner process and the lockstep mode.
pub struct Trainer {
    pub learner: Learner,
    /// `None` for a reward without a discriminator: the expert (and goal)
    /// inputs of the update stay zeros.
    expert: Option<ExpertFrames>,
    rng: ChaCha8Rng,
    buffers: BatchBuffers,
    expert_buf: Vec<u8>,
    goal_buf: Vec<u8>,
    entries: Vec<PriorityEntry>,
    metrics: Option<(BufWriter<std::fs::File>, PathBuf)>,
    line: Vec<u8>,
    started: Instant,
}

impl Trainer {
    /// Builds the learner of `config`; expert frames from `expert` (see
    /// [`expert_frames_for`]); the expert-sampling stream from `seed`.
    pub fn new(
        config: &Config,
        expert: Option<ExpertFrames>,
        seed: u64,
    ) -> Result<Self, TrainError> {
        if expert.is_none() && agent::reward::uses_discriminator(config.imitation.reward) {
            return Err(TrainError::NoDemos {
                path: config.run.demos.clone(),
            });
        }
        let learner = Learner::new(config)?;
        let b = config.d4pg.batch_size;
        let frame = agent::learning::frame_len(config);
        if let Some(e) = &expert
            && e.observation_len() != frame
        {
            return Err(agent::AgentError::LengthMismatch {
                name: "expert observation bytes (env.frame_stack frames)",
                expected: frame,
                got: e.observation_len(),
            }
            .into());
        }
        let goal_len = if agent::reward::uses_goal_discriminator(config.imitation.reward) {
            b * frame
        } else {
            0
        };
        Ok(Self {
            learner,
            expert,
            rng: ChaCha8Rng::seed_from_u64(seed),
            buffers: BatchBuffers::zeros(config),
            expert_buf: vec![0; b * frame],
            goal_buf: vec![0; goal_len],
            entries: vec![PriorityEntry::default(); b],
            metrics: None,
            line: Vec::with_capacity(1024),
            started: Instant::now(),
        })
    }

    /// Appends one line per update to `path`.
    pub fn write_metrics_to(&mut self, path: &Path) -> Result<(), TrainError> {
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io_err(path))?;
        self.metrics = Some((BufWriter::new(f), path.to_owned()));
        Ok(())
    }

    /// One update on a replay batch; leaves the new priorities in
    /// [`Trainer::priority_entries`].
    pub fn update(&mut self, view: &BatchView<'_>) -> Result<UpdateMetrics, TrainError> {
        let config = self.learner.config();
        batch::check_shape(view, config)?;
        batch::fill(view, config, &mut self.buffers);
        if let Some(expert) = &self.expert {
            expert.sample(&mut self.rng, &mut self.expert_buf);
            if !self.goal_buf.is_empty() {
                let m = config.imitation.goal_fraction_m;
                expert.sample_goal(&mut self.rng, m, &mut self.goal_buf);
            }
        }
        let metrics =
            self.learner
                .update(&self.buffers.as_batch(), &self.expert_buf, &self.goal_buf)?;
        if metrics.step == 0 && nn::current_backend().0 == nn::Backend::OneDnn {
            tracing::info!(kernels = ?nn::onednn_kernels(), "oneDNN kernels of the first update");
        }
        for ((e, &key), &p) in self
            .entries
            .iter_mut()
            .zip(view.keys)
            .zip(self.learner.priorities())
        {
            *e = PriorityEntry {
                key,
                priority: p,
                reserved: 0,
            };
        }
        Ok(metrics)
    }

    /// `(key, priority)` of the last update's items.
    pub fn priority_entries(&self) -> &[PriorityEntry] {
        &self.entries
    }

    /// Writes one metrics line (buffered; flushed by [`Trainer::flush_metrics`]).
    pub fn log_metrics(&mut self, line: &MetricsLine) -> Result<(), TrainError> {
        if let Some((w, path)) = &mut self.metrics {
            self.line.clear();
            serde_json::to_writer(&mut self.line, line).expect("metrics serialise");
            self.line.push(b'\n');
            w.write_all(&self.line).map_err(io_err(path))?;
        }
        Ok(())
    }

    pub fn flush_metrics(&mut self) -> Result<(), TrainError> {
        if let Some((w, path)) = &mut self.metrics {
            w.flush().map_err(io_err(path))?;
        }
        Ok(())
    }

    /// Seconds since the trainer was built.
    pub fn elapsed_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }
}

/// Writes `value` as JSON to `path` atomically (temporary file + rename).
pub fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> Result<(), TrainError> {
    let tmp = path.with_extension("json.tmp");
    let bytes = serde_json::to_vec_pretty(value).expect("stats serialise");
    std::fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

/// Where a [`LearnerProcess`] keeps its files (all optional: the lockstep
/// mode without `--run-dir` writes none).
#[derive(Debug, Clone, Default)]
pub struct LearnerFiles {
    /// Checkpoints: resumed from when one is there, written every
    /// `learner.checkpoint_interval` updates and by [`LearnerProcess::finish`].
    pub checkpoint_dir: Option<PathBuf>,
    /// One line per update.
    pub metrics: Option<PathBuf>,
    /// The counters, rewritten every 2 s, after each checkpoint and at exit.
    pub stats: Option<PathBuf>,
}

/// The learner over its link: [`LearnerProcess::step`] is one round of the
/// process loop (receive a batch, update, send priorities and a credit,
/// publish parameters and checkpoint on schedule), the same in `learner
/// train` and in the lockstep mode (on iceoryx2's process-local service).
pub struct LearnerProcess<S: iceoryx2::prelude::Service> {
    pub trainer: Trainer,
    link: LearnerLink<S>,
    pub stats: LearnerStats,
    files: LearnerFiles,
    last_log: Instant,
    last_stats: Instant,
    wait_started: Instant,
    last_request: Instant,
}

impl<S: iceoryx2::prelude::Service> LearnerProcess<S> {
    /// Builds the learner of `config` on `expert`'s frames
    /// ([`expert_frames_for`]: loaded before the math backend is chosen, so
    /// that a missing file is the first thing said), resumes it from the
    /// checkpoint in `files.checkpoint_dir` when there is one, opens its
    /// side of run `run_id`, publishes its parameters at once when it
    /// resumed, and asks the replay server for the first batches.
    pub fn open(
        config: &Config,
        expert: Option<ExpertFrames>,
        run_id: &RunId,
        files: LearnerFiles,
    ) -> Result<Self, TrainError> {
        match &expert {
            Some(e) => tracing::info!(
                demos = %config.run.demos.display(),
                frames = e.len(),
                episodes = e.episodes(),
                "expert frames loaded"
            ),
            None => tracing::info!(
                reward = ?config.imitation.reward,
                "no discriminator in the reward: no demonstrations loaded"
            ),
        }
        let mut trainer = Trainer::new(config, expert, config.run.seed ^ 0x1EA2)?;
        let mut stats = LearnerStats {
            pid: std::process::id(),
            ..LearnerStats::default()
        };
        if let Some(dir) = &files.checkpoint_dir
            && agent::checkpoint::latest_checkpoint(dir).is_some()
        {
            let step = trainer.learner.restore(dir)?;
            stats.resumed_from_step = step;
            tracing::info!(step, dir = %dir.display(), "resumed from checkpoint");
        }
        if let Some(path) = &files.metrics {
            trainer.write_metrics_to(path)?;
        }
        let blob_len = trainer.learner.blob_len();
        let link = LearnerLink::<S>::open(run_id, config.d4pg.batch_size, blob_len)?;
        stats.incarnation = link.incarnation();
        tracing::info!(run_id = %run_id, blob_bytes = blob_len, "learner connected");
        let now = Instant::now();
        let mut process = Self {
            trainer,
            link,
            stats,
            files,
            last_log: now,
            last_stats: now,
            wait_started: now,
            last_request: now,
        };
        if process.trainer.learner.step() > 0 {
            process.publish_params()?;
        }
        let step = process.trainer.learner.step();
        process
            .link
            .request_batches(MAX_BATCH_CREDITS as u32, step)?;
        Ok(process)
    }

    /// The learner's side of the run's services.
    pub fn link(&self) -> &LearnerLink<S> {
        &self.link
    }

    fn publish_params(&mut self) -> Result<(), TrainError> {
        let step = self.trainer.learner.step();
        let mut loan = self.link.loan_params(self.trainer.learner.blob_len())?;
        self.trainer.learner.write_blob(loan.blob_mut())?;
        let reached = self
            .link
            .publish_params(loan, step, agent::PARAM_BLOB_VERSION, step)?;
        self.stats.param_versions_published += 1;
        self.stats.last_param_version = step;
        tracing::debug!(version = step, actors = reached, "parameters published");
        Ok(())
    }

    /// One round: waits up to `wait` for a batch (None: none came); on one,
    /// updates, sends the new priorities with one more credit, and publishes
    /// parameters, checkpoints, logs and rewrites the stats file when due.
    pub fn step(&mut self, wait: Duration) -> Result<Option<UpdateMetrics>, TrainError> {
        let Some(sample) = self.link.recv_batch(wait)? else {
            return Ok(None);
        };
        let wait_ms = self.wait_started.elapsed().as_secs_f64() * 1e3;
        let update_started = Instant::now();
        let view = sample.view()?;
        let header = view.header;
        let metrics = self.trainer.update(&view)?;
        drop(sample);
        let step = self.trainer.learner.step();
        self.link
            .send_priorities(header.batch_seq, self.trainer.priority_entries(), 1, step)?;
        // A restarted actor gets the newest parameters (the channel's
        // history) now, not at the next publication.
        self.link.update_connections()?;
        let update_ms = update_started.elapsed().as_secs_f64() * 1e3;
        let stats = &mut self.stats;
        stats.batches_received += 1;
        stats.updates_this_run += 1;
        stats.update_s += update_ms / 1e3;
        stats.wait_s += wait_ms / 1e3;
        self.trainer.log_metrics(&MetricsLine {
            update: metrics,
            time_s: self.trainer.elapsed_s(),
            update_ms,
            wait_ms,
            batch_seq: header.batch_seq,
            replay_size: header.replay_size,
            replay_inserts: header.inserts,
        })?;
        let l = &self.trainer.learner.config().learner;
        let (publish_every, checkpoint_every) =
            (l.param_publish_interval.max(1), l.checkpoint_interval);
        if step.is_multiple_of(publish_every) {
            self.publish_params()?;
        }
        if let Some(dir) = &self.files.checkpoint_dir
            && checkpoint_every > 0
            && step.is_multiple_of(checkpoint_every)
        {
            self.trainer.learner.save_checkpoint(dir)?;
            self.stats.checkpoints_written += 1;
            // The stats record follows each checkpoint, so a killed
            // learner's last record is never behind the step its successor
            // resumes from (summary.json's `learner_steps_lost`).
            self.last_stats = Instant::now();
            self.write_stats()?;
        }
        if self.last_log.elapsed() >= Duration::from_secs(10) {
            self.last_log = Instant::now();
            self.trainer.flush_metrics()?;
            tracing::info!(
                step,
                critic_loss = metrics.critic_loss,
                d_loss = metrics.d_loss,
                d_accuracy_agent = metrics.d_accuracy_agent,
                d_accuracy_expert = metrics.d_accuracy_expert,
                mean_imitation_reward = metrics.mean_imitation_reward,
                update_ms,
                replay_size = header.replay_size,
                "learning"
            );
        }
        if self.last_stats.elapsed() >= Duration::from_secs(2) {
            self.last_stats = Instant::now();
            self.write_stats()?;
        }
        self.wait_started = Instant::now();
        Ok(Some(metrics))
    }

    /// After a round without a batch: credits sent before the replay server
    /// subscribed are lost (the channel keeps no history), so a learner
    /// idle for a second asks again. The server caps credits at
    /// [`MAX_BATCH_CREDITS`], so a repeated request never grants more
    /// batches than that. (The lockstep mode opens the replay server first
    /// and never needs it.)
    pub fn ask_again_when_idle(&mut self) -> Result<(), TrainError> {
        if self.wait_started.elapsed() >= Duration::from_secs(1)
            && self.last_request.elapsed() >= Duration::from_secs(1)
        {
            let step = self.trainer.learner.step();
            self.link.request_batches(MAX_BATCH_CREDITS as u32, step)?;
            self.last_request = Instant::now();
        }
        Ok(())
    }

    fn write_stats(&mut self) -> Result<(), TrainError> {
        if let Some(path) = &self.files.stats {
            let stats = &mut self.stats;
            stats.learner_steps = self.trainer.learner.step();
            stats.uptime_s = self.trainer.elapsed_s();
            stats.learner_steps_per_s = stats.updates_this_run as f64 / stats.uptime_s.max(1e-9);
            write_json_atomic(path, stats)?;
        }
        Ok(())
    }

    /// Stops after the loop ended with `result`: on success a last
    /// checkpoint (when this process made updates) and the final stats
    /// record; after an error the last good checkpoint is kept.
    pub fn finish(mut self, result: Result<(), TrainError>) -> Result<LearnerStats, TrainError> {
        self.stats.learner_steps = self.trainer.learner.step();
        self.stats.uptime_s = self.trainer.elapsed_s();
        self.stats.learner_steps_per_s =
            self.stats.updates_this_run as f64 / self.trainer.elapsed_s().max(1e-9);
        self.trainer.flush_metrics()?;
        match &result {
            Ok(()) => {
                if let Some(dir) = &self.files.checkpoint_dir
                    && self.stats.updates_this_run > 0
                {
                    self.trainer.learner.save_checkpoint(dir)?;
                    self.stats.checkpoints_written += 1;
                }
                self.stats.final_record = true;
            }
            Err(e) => {
                tracing::error!(error = %e, "learner stopped; the last good checkpoint is kept")
            }
        }
        if let Some(path) = &self.files.stats {
            write_json_atomic(path, &self.stats)?;
        }
        tracing::info!(
            learner_steps = self.stats.learner_steps,
            param_versions = self.stats.param_versions_published,
            "learner stopped"
        );
        result.map(|()| self.stats)
    }
}

/// `learner train`: the whole process (also the body of `main`): the loop
/// over [`LearnerProcess::step`] until SIGTERM / SIGINT or
/// `learner.max_steps`.
pub fn run(args: &TrainArgs) -> Result<(), TrainError> {
    let mut config = Config::from_file(&args.config)?;
    if let Some(s) = args.max_steps {
        config.learner.max_steps = s;
    }
    protocol::transport::size_services_for(config.run.actors);
    let run_id = RunId::new(&args.run_id)?;
    let run_dir = args
        .run_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(run_id.as_str()));
    std::fs::create_dir_all(&run_dir).map_err(io_err(&run_dir))?;
    let expert = expert_frames_for(&config)?;
    let backend = agent::select_backend(&config, config.learner.threads)?;
    tracing::info!(backend = backend.backend.name(), precision = backend.precision.name(), detail = %backend.detail, "math backend");
    let files = LearnerFiles {
        checkpoint_dir: Some(run_dir.join("checkpoint")),
        metrics: Some(run_dir.join("metrics.jsonl")),
        stats: args.stats.clone(),
    };
    let mut process = LearnerProcess::<ipc::Service>::open(&config, expert, &run_id, files)?;
    let max_steps = config.learner.max_steps;
    let mut result = Ok(());
    while !process.link().termination_requested() {
        if max_steps > 0 && process.trainer.learner.step() >= max_steps {
            break;
        }
        match process.step(Duration::from_millis(100)) {
            Ok(Some(_)) => {}
            Ok(None) => {
                if let Err(e) = process.ask_again_when_idle() {
                    result = Err(e);
                    break;
                }
            }
            Err(e) => {
                result = Err(e);
                break;
            }
        }
    }
    process.finish(result).map(|_| ())
}
