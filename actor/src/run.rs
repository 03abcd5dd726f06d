//! `actor run`: one actor process of a distributed run.
//!
//! The actor steps its environment with the newest policy plus Gaussian
//! exploration noise and publishes every time step to the replay server
//! over iceoryx2 shared memory (see `protocol::actor_to_replay` for the
//! message: the frame of `s_t` with the action, rewards and discount that
//! led to it). The frame is rendered straight into the loaned
//! shared-memory sample; the policy and the discriminator read it there
//! before it is sent, so a frame is written exactly once. With
//! `env.observation = "state"` the observation is the environment's state
//! vector instead (`Env::state`, f32 little-endian,
//! `Config::observation_len` bytes, sent as `observation_geometry`), and
//! nothing is rendered.
//!
//! # Acting
//!
//! - **Before the first parameter blob arrives**, actions are uniform in
//!   `[-1, 1]` (random exploration) and no episode is ended early, since
//!   there is no discriminator yet. The learner publishes its first blob
//!   after `learner.param_publish_interval` updates (at once when it
//!   resumed from a checkpoint).
//! - **Afterwards**, `a_t = clamp(pi(s_t) + N(0, d4pg.exploration_sigma^2), -1, 1)`.
//! - Every `actor.param_pull_interval` acting steps the actor takes the
//!   newest blob, if a newer one was published, and also when
//!   [`PULL_AT_LEAST_EVERY`] has passed since its last pull (an actor
//!   throttled by the replay rate limiter steps slowly). When the learner is
//!   gone it keeps acting with the parameters it has.
//! - **Early termination** (the paper's Algorithm 1): when
//!   `imitation.early_termination` is set, the reward uses the
//!   discriminator, and parameters have arrived, the episode ends at the
//!   first `s_{t+1}` with `D(s_{t+1}) < imitation.early_termination_beta`.
//!   That step is sent with `discount = 0` (flags `LAST | EARLY_TERMINATION`):
//!   the agent loses all future (positive) reward, which is what makes
//!   leaving the expert's state distribution costly. Episodes that reach
//!   `env.episode_steps` are truncated (`LAST | TRUNCATED`, discount 1,
//!   the learner bootstraps).
//!
//! # Evaluation (`--eval`)
//!
//! The evaluation actor waits for the first parameters, then runs
//! `eval.episode_steps`-step episodes with the deterministic policy (no
//! noise, no early termination) in rounds of `eval.episodes` episodes; a
//! round starts only on parameters at least `eval.round_every_learner_steps`
//! learner steps newer than the previous round's. Each episode appends one JSON line to
//! `--eval-log`: its sparse success (the task's success predicate at the
//! last step, and whether it ever held), the dense stage reached (the
//! highest dense reward) and the parameter version. It publishes nothing:
//! evaluation transitions are not training data, and the evaluator must not
//! be throttled by the replay server's rate limiter. Its episode `i` starts
//! from [`eval_episode_seed`]`(run.seed, i)`: evaluation seeds have
//! [`EVAL_SEED_BIT`] set, training seeds have it clear. `actor eval`
//! ([`crate::eval`]) evaluates a checkpoint the same way, offline.
//!
//! # Counters
//!
//! `--stats FILE` holds the actor's counters as one JSON object, rewritten
//! in place after every published transition (one `pwrite` of a fixed-size
//! record, so a process killed with SIGKILL still leaves exact counts up to
//! its last publication) and marked `"final": true` at a clean exit
//! (SIGTERM or SIGINT: the actor finishes its step, writes, and exits 0).

use agent::ActingNetworks;
use iceoryx2::prelude::ipc;
use iceoryx2::service::Service;
use protocol::actor_to_replay::{ACTION_CAPACITY, TransitionHeader, flags};
use protocol::config::{Config, Observation};
use protocol::learner_to_actor::ParamsHeader;
use protocol::transport::{
    ActorLink, ActorLinkCounters, Delivery, ReplayLink, RunId, TransitionLoan, TransportError,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Serialize;
use sim::Env;
use std::fs::File;
use std::io::Write;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// How long a send waits while the replay server's queue for this actor is
/// full (the rate limiter blocks inserts) before the transition is dropped
/// and counted as `dropped_backpressure`.
pub const INSERT_TIMEOUT: Duration = Duration::from_secs(5);

/// An actor throttled by the replay rate limiter may take minutes for
/// `actor.param_pull_interval` steps; it also pulls when this long has
/// passed since its last pull, so it never acts with stale parameters for
/// long.
pub const PULL_AT_LEAST_EVERY: Duration = Duration::from_secs(5);

/// Bytes of the fixed-size stats record (padded JSON).
const STATS_RECORD: usize = 1024;

/// Arguments of `actor run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Run config (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Run id: prefixes every shared-memory service of the run.
    #[arg(long)]
    pub run_id: String,
    /// This actor's id (stable across restarts).
    #[arg(long)]
    pub actor_id: u32,
    /// Evaluation actor: no noise, no early termination, per-episode results.
    #[arg(long)]
    pub eval: bool,
    /// Counters file (JSON), kept current while running.
    #[arg(long)]
    pub stats: Option<PathBuf>,
    /// Evaluation results (JSON lines; with --eval).
    #[arg(long)]
    pub eval_log: Option<PathBuf>,
    /// Training episodes (JSON lines, appended; without --eval): one line
    /// per finished episode with its length, returns, mean D(s') and
    /// whether D ended it (the paper's Figure 7b).
    #[arg(long)]
    pub episode_log: Option<PathBuf>,
    /// Stop after this many environment steps (overrides actor.max_steps; 0 = never).
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Stop after this many episodes (0 = never).
    #[arg(long, default_value_t = 0)]
    pub max_episodes: u64,
    /// Seconds to wait at start for the run's replay server before acting
    /// (0 = don't wait). A resumed run's replay server restores its table
    /// before it opens; transitions published before then are dropped
    /// (counted as `dropped_no_receiver`). After the wait the actor acts
    /// anyway, with a warning.
    #[arg(long, default_value_t = 120)]
    pub wait_for_replay_s: u64,
}

/// Errors of the actor process.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Config(#[from] protocol::ConfigError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("environment: {0}")]
    Sim(#[from] sim::SimError),
    #[error("acting networks: {0}")]
    Agent(#[from] agent::AgentError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "--actor-id {id}{eval} is outside the run: {path} has run.actors = {actors} \
         (training actors take the ids below it, the evaluator the id {actors}; the run's \
         shared-memory services are sized for them): raise run.actors to add actors"
    )]
    ActorId {
        id: u32,
        eval: &'static str,
        actors: usize,
        path: PathBuf,
    },
    #[error("action dimension {got} of task {task:?} exceeds the protocol's {capacity}")]
    ActionDim {
        task: protocol::config::Task,
        got: usize,
        capacity: usize,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RunError + '_ {
    move |source| RunError::Io {
        path: path.to_owned(),
        source,
    }
}

/// The counters an actor reports (its `--stats` file).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ActorStats {
    pub actor_id: u32,
    pub eval: bool,
    pub pid: u32,
    pub incarnation: u64,
    /// Environment steps taken (`Env::step` calls).
    pub env_steps: u64,
    pub episodes: u64,
    /// Transitions handed to the transport (one per observation: an episode
    /// of L steps publishes L + 1).
    pub published: u64,
    pub delivered: u64,
    /// No replay server was connected.
    pub dropped_no_receiver: u64,
    /// The replay server's queue stayed full past [`INSERT_TIMEOUT`].
    pub dropped_backpressure: u64,
    /// The send failed (a stop request interrupted a send waiting on a full
    /// replay queue): `published - delivered - the two above`.
    pub dropped_send_failed: u64,
    pub params_received: u64,
    /// Parameter blobs refused (other layout version, or not loadable).
    pub params_rejected: u64,
    /// The learner process whose parameters were applied last (its
    /// incarnation; 0: none yet).
    pub learner_incarnation_applied: u64,
    /// Parameter version (learner step) of the acting policy; 0 = none yet.
    pub param_version_applied: u64,
    pub early_terminations: u64,
    /// Seconds since the process started.
    pub uptime_s: f64,
    /// `true` once written at a clean exit.
    pub final_record: bool,
}

/// Keeps the `--stats` file current with one positioned write per update.
struct StatsFile {
    file: File,
    path: PathBuf,
    buf: Vec<u8>,
}

impl StatsFile {
    fn create(path: &Path) -> Result<Self, RunError> {
        let file = File::create(path).map_err(io_err(path))?;
        Ok(Self {
            file,
            path: path.to_owned(),
            buf: Vec::with_capacity(STATS_RECORD),
        })
    }

    /// Writes `stats` as a space-padded JSON record at offset 0 (a single
    /// `pwrite`: a SIGKILL leaves either the previous or this record).
    fn write(&mut self, stats: &ActorStats) -> Result<(), RunError> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, stats).expect("stats serialise");
        let len = self.buf.len().max(STATS_RECORD - 1);
        self.buf.resize(len, b' ');
        self.buf.push(b'\n');
        self.file
            .write_all_at(&self.buf, 0)
            .map_err(io_err(&self.path))
    }
}

/// One evaluation episode's result (a line of `--eval-log`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EvalEpisode {
    pub episode: u64,
    pub seed: u64,
    pub param_version: u64,
    pub steps: u32,
    /// The task's success predicate in the final state.
    pub success: bool,
    /// Whether the success predicate held at any step.
    pub ever_success: bool,
    /// Highest dense (staged) reward reached.
    pub dense_stage: f32,
    pub sparse_return: f32,
    pub dense_return: f32,
    /// Mean forward velocity of the torso over the episode's steps (m/s;
    /// the walker; `null` for tasks that do not move).
    pub mean_velocity: Option<f64>,
    pub time_s: f64,
    /// Wall clock when the episode ended (seconds since the Unix epoch):
    /// places the episode on a run's wall-time axis, across resumes.
    pub unix_s: f64,
}

/// Where an actor's transitions go. The frame of each transition is
/// rendered into [`Sink::begin`]'s slice, read there by the policy, and sent
/// by [`Sink::send`] with its header (the sink stamps the fields it owns:
/// actor id, incarnation, sequence, protocol version).
pub trait Sink {
    /// Starts a transition; returns its payload buffer
    /// (`Config::transition_payload_len` bytes: a frame or a state vector,
    /// then the conditioning vector if the run has one).
    fn begin(&mut self) -> Result<&mut [u8], RunError>;
    /// Sends the transition begun last.
    fn send(&mut self, header: TransitionHeader) -> Result<Delivery, RunError>;
    /// Calls `apply` with the newest parameters published since the last
    /// call, if any.
    fn pull_params(&mut self, apply: &mut dyn FnMut(&ParamsHeader, &[u8])) -> Result<(), RunError>;
    /// Delivery counters.
    fn counters(&self) -> ActorLinkCounters;
    /// Random per process start (0 where there is none).
    fn incarnation(&self) -> u64;
    /// `true` once the process was asked to stop.
    fn termination_requested(&self) -> bool;
    /// Whether [`Sink::send`] hands transitions on (and counts them).
    fn publishes(&self) -> bool {
        true
    }
    /// Waits up to `timeout` for whoever receives the transitions; `true`
    /// when it is there (or when nothing is sent to it).
    fn wait_for_receiver(&mut self, _timeout: Duration) -> Result<bool, RunError> {
        Ok(true)
    }
}

/// The production sink: iceoryx2 shared memory to the replay server.
pub struct ShmSink<S: Service> {
    link: ActorLink<S>,
    loan: Option<TransitionLoan<S>>,
    /// Receive-only (the evaluation actor): frames go here, nothing is sent.
    private_frame: Option<Vec<u8>>,
}

impl<S: Service> ShmSink<S> {
    /// Opens the actor's side of run `run_id` for `config`'s transitions:
    /// observations of `Config::observation_geometry`, each followed by
    /// `Config::condition_len` f32 of conditioning.
    pub fn open(run_id: &RunId, actor_id: u32, config: &Config) -> Result<Self, RunError> {
        Self::open_link(run_id, actor_id, config, None)
    }

    fn open_link(
        run_id: &RunId,
        actor_id: u32,
        config: &Config,
        incarnation: Option<u64>,
    ) -> Result<Self, RunError> {
        Ok(Self {
            link: ActorLink::open_conditioned(
                run_id,
                actor_id,
                config.observation_geometry(),
                config.condition_len() as u32,
                INSERT_TIMEOUT,
                incarnation,
            )?,
            loan: None,
            private_frame: None,
        })
    }

    /// As [`ShmSink::open`] with a fixed incarnation (the lockstep mode:
    /// the actor's random stream mixes it in, and must repeat with the seed).
    pub fn open_with_incarnation(
        run_id: &RunId,
        actor_id: u32,
        config: &Config,
        incarnation: u64,
    ) -> Result<Self, RunError> {
        Self::open_link(run_id, actor_id, config, Some(incarnation))
    }

    /// As [`ShmSink::open`], but only receiving parameters: the evaluation
    /// actor's transitions are not training data, and it must never be
    /// throttled by the replay server's rate limiter.
    pub fn open_receive_only(
        run_id: &RunId,
        actor_id: u32,
        config: &Config,
    ) -> Result<Self, RunError> {
        let mut sink = Self::open(run_id, actor_id, config)?;
        sink.private_frame = Some(vec![0; config.transition_payload_len()]);
        Ok(sink)
    }
}

impl<S: Service> Sink for ShmSink<S> {
    fn begin(&mut self) -> Result<&mut [u8], RunError> {
        if let Some(frame) = &mut self.private_frame {
            return Ok(frame);
        }
        let loan = self.loan.insert(self.link.loan()?);
        Ok(loan.frame_mut())
    }

    fn send(&mut self, header: TransitionHeader) -> Result<Delivery, RunError> {
        if self.private_frame.is_some() {
            // Receive-only: nothing is published, so nothing is counted.
            return Ok(Delivery::Delivered);
        }
        let mut loan = self.loan.take().expect("send follows begin");
        *loan.header_mut() = header;
        Ok(self.link.publish(loan)?)
    }

    fn pull_params(&mut self, apply: &mut dyn FnMut(&ParamsHeader, &[u8])) -> Result<(), RunError> {
        if let Some(sample) = self.link.latest_params()? {
            apply(sample.header(), sample.blob());
        }
        Ok(())
    }

    fn counters(&self) -> ActorLinkCounters {
        self.link.counters()
    }

    fn incarnation(&self) -> u64 {
        self.link.incarnation()
    }

    fn termination_requested(&self) -> bool {
        self.link.termination_requested()
    }

    fn publishes(&self) -> bool {
        self.private_frame.is_none()
    }

    fn wait_for_receiver(&mut self, timeout: Duration) -> Result<bool, RunError> {
        if !self.publishes() {
            return Ok(true);
        }
        Ok(self.link.wait_for_replay_server(timeout)?)
    }
}

/// Publishing off (`actor bench`): frames go into a private buffer.
pub struct NullSink {
    frame: Vec<u8>,
}

impl NullSink {
    /// A sink for observations of `observation_len` bytes.
    pub fn new(observation_len: usize) -> Self {
        Self {
            frame: vec![0; observation_len],
        }
    }
}

impl Sink for NullSink {
    fn begin(&mut self) -> Result<&mut [u8], RunError> {
        Ok(&mut self.frame)
    }
    fn send(&mut self, _header: TransitionHeader) -> Result<Delivery, RunError> {
        Ok(Delivery::NoReceiver)
    }
    fn pull_params(
        &mut self,
        _apply: &mut dyn FnMut(&ParamsHeader, &[u8]),
    ) -> Result<(), RunError> {
        Ok(())
    }
    fn counters(&self) -> ActorLinkCounters {
        ActorLinkCounters::default()
    }
    fn incarnation(&self) -> u64 {
        0
    }
    fn termination_requested(&self) -> bool {
        false
    }
    fn publishes(&self) -> bool {
        false
    }
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpisodeOutcome {
    pub steps: u32,
    pub success: bool,
    pub ever_success: bool,
    pub dense_stage: f32,
    pub sparse_return: f32,
    pub dense_return: f32,
    /// Mean forward velocity over the steps (`Env::forward_velocity`).
    pub mean_velocity: Option<f64>,
    pub early_terminated: bool,
    /// A stop was requested mid-episode.
    pub interrupted: bool,
    /// Sum of the actor's D(s') over the episode's steps that had one
    /// (every step after the first, where the actor scores D).
    pub d_score_sum: f64,
    /// Steps that had a D(s') score.
    pub d_scored_steps: u32,
}

/// One training episode (a line of `--episode-log`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrainEpisode {
    /// The actor's episode counter.
    pub episode: u64,
    pub param_version: u64,
    /// Environment steps taken.
    pub steps: u32,
    /// Ended by D(s') < beta (Algorithm 1).
    pub early_terminated: bool,
    pub success: bool,
    pub dense_stage: f32,
    pub sparse_return: f32,
    pub dense_return: f32,
    /// Mean D(s') over the scored steps (`null` where the actor scores no
    /// D: no early termination and no actor-scored reward).
    pub mean_d_score: Option<f64>,
    pub mean_velocity: Option<f64>,
    /// Wall clock at the episode's end (seconds since the Unix epoch).
    pub unix_s: f64,
}

impl TrainEpisode {
    fn new(episode: u64, param_version: u64, out: &EpisodeOutcome) -> Self {
        TrainEpisode {
            episode,
            param_version,
            steps: out.steps,
            early_terminated: out.early_terminated,
            success: out.success,
            dense_stage: out.dense_stage,
            sparse_return: out.sparse_return,
            dense_return: out.dense_return,
            mean_d_score: (out.d_scored_steps > 0)
                .then(|| out.d_score_sum / f64::from(out.d_scored_steps)),
            mean_velocity: out.mean_velocity,
            unix_s: unix_now(),
        }
    }
}

/// Seconds since the Unix epoch (0 if the clock is before it).
fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// An append-only JSON-lines file (one `write` per line).
struct JsonLines {
    file: File,
    path: PathBuf,
}

impl JsonLines {
    fn append(path: &Path) -> Result<Self, RunError> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io_err(path))?;
        Ok(JsonLines {
            file,
            path: path.to_owned(),
        })
    }

    fn write<T: Serialize>(&mut self, record: &T) -> Result<(), RunError> {
        let mut line = serde_json::to_vec(record).expect("record serialises");
        line.push(b'\n');
        self.file.write_all(&line).map_err(io_err(&self.path))
    }
}

/// Set in every evaluation episode's seed and clear in every training
/// episode's ([`Actor::next_episode_seed`]): the two sets of initial states
/// never meet. (`actor record-demos` seeds its episodes `S + i`, small
/// numbers with this bit clear.)
pub const EVAL_SEED_BIT: u64 = 1 << 63;

/// The seed of evaluation episode `episode` of the series `seed`:
/// `EVAL_SEED_BIT | mix(mix(seed ^ 0x5EED_E7A1) + episode)` (splitmix64).
/// The evaluation actor of a run uses the series `run.seed`, so
/// `actor eval --seed <run.seed>` replays its episodes.
pub fn eval_episode_seed(seed: u64, episode: u64) -> u64 {
    EVAL_SEED_BIT | mix(mix(seed ^ 0x5EED_E7A1).wrapping_add(episode))
}

/// splitmix64: decorrelates seeds derived from (seed, actor id, ...).
fn mix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// The acting loop of one actor, over any [`Sink`].
pub struct Actor<K: Sink> {
    config: Config,
    env: Box<dyn Env>,
    sink: K,
    policy: Option<ActingNetworks>,
    eval: bool,
    rng: ChaCha8Rng,
    noise: Normal<f32>,
    action_dim: usize,
    early_termination: bool,
    /// Whether each step's `D(s')` is computed (and sent with it).
    score_d: bool,
    /// `Some(state buffer)` when the observation is the state vector.
    state: Option<Vec<f32>>,
    /// The policy's and D's input: the last `env.frame_stack` frames of the
    /// episode (one frame travels to the replay server per step).
    stacker: agent::FrameStacker,
    /// `imitation.cpc_condition_k > 0`: `W_k c_t` of each observation,
    /// sent with it and given to the policy (with or without parameters
    /// from the learner: the CPC model is frozen).
    conditioner: Option<agent::cpc::CpcConditioner>,
    stats: ActorStats,
    stats_file: Option<StatsFile>,
    started: Instant,
    last_pull: Instant,
}

impl<S: Service> Actor<ShmSink<S>> {
    /// An actor publishing on the run `run_id`'s services.
    pub fn connect(
        config: Config,
        run_id: &RunId,
        actor_id: u32,
        eval: bool,
    ) -> Result<Self, RunError> {
        let sink = if eval {
            ShmSink::open_receive_only(run_id, actor_id, &config)?
        } else {
            ShmSink::open(run_id, actor_id, &config)?
        };
        Self::new(config, sink, actor_id, eval)
    }
}

impl<K: Sink> Actor<K> {
    /// An actor of `config` sending into `sink`. Its random stream (episode
    /// seeds, noise) derives from `run.seed`, the actor id and the sink's
    /// incarnation (so a restarted actor does not replay its predecessor's
    /// episodes); the evaluator's is fixed by `run.seed`.
    pub fn new(config: Config, sink: K, actor_id: u32, eval: bool) -> Result<Self, RunError> {
        let env = sim::make_env_from_config(&config.env)?;
        let action_dim = env.action_dim();
        if action_dim > ACTION_CAPACITY {
            return Err(RunError::ActionDim {
                task: config.env.task,
                got: action_dim,
                capacity: ACTION_CAPACITY,
            });
        }
        let incarnation = sink.incarnation();
        let stream = if eval {
            mix(config.run.seed ^ 0xE7A1)
        } else {
            mix(mix(config.run.seed ^ u64::from(actor_id)) ^ incarnation)
        };
        let sigma = if eval {
            0.0
        } else {
            config.d4pg.exploration_sigma.max(0.0)
        };
        let early_termination = !eval
            && config.imitation.early_termination
            && agent::reward::uses_discriminator(config.imitation.reward);
        // D(s') is scored for early termination, and for the learner's
        // reward when `imitation.reward_from_actor_scores` asks for it.
        let score_d = early_termination
            || (!eval
                && config.imitation.reward_from_actor_scores
                && agent::reward::uses_discriminator(config.imitation.reward));
        Ok(Self {
            noise: Normal::new(0.0, sigma).expect("a finite sigma"),
            rng: ChaCha8Rng::seed_from_u64(stream),
            env,
            sink,
            policy: None,
            eval,
            action_dim,
            early_termination,
            score_d,
            state: (config.env.observation == Observation::State)
                .then(|| vec![0.0; protocol::config::state_dim(config.env.task)]),
            stacker: agent::FrameStacker::new(&config),
            conditioner: agent::cpc::CpcConditioner::from_config(&config)?,
            stats: ActorStats {
                actor_id,
                eval,
                pid: std::process::id(),
                incarnation,
                ..ActorStats::default()
            },
            stats_file: None,
            started: Instant::now(),
            last_pull: Instant::now(),
            config,
        })
    }

    /// The sink.
    pub fn sink_mut(&mut self) -> &mut K {
        &mut self.sink
    }

    /// Keeps `path` current with the counters.
    pub fn write_stats_to(&mut self, path: &Path) -> Result<(), RunError> {
        self.stats_file = Some(StatsFile::create(path)?);
        self.flush_stats(false)
    }

    /// The counters so far.
    pub fn stats(&self) -> ActorStats {
        with_sink_counters(self.stats, &self.sink, &self.started)
    }

    fn flush_stats(&mut self, final_record: bool) -> Result<(), RunError> {
        let mut s = self.stats();
        s.final_record = final_record;
        match &mut self.stats_file {
            Some(f) => f.write(&s),
            None => Ok(()),
        }
    }

    /// `true` once SIGTERM or SIGINT arrived.
    pub fn termination_requested(&self) -> bool {
        self.sink.termination_requested()
    }

    /// Waits up to `timeout` for the sink's receiver (the replay server);
    /// `true` when it is there.
    pub fn wait_for_receiver(&mut self, timeout: Duration) -> Result<bool, RunError> {
        self.sink.wait_for_receiver(timeout)
    }

    /// Takes the newest parameter blob from the sink if a newer one
    /// arrived; returns whether the policy changed.
    pub fn pull_params(&mut self) -> Result<bool, RunError> {
        self.last_pull = Instant::now();
        let Self {
            sink,
            policy,
            stats,
            config,
            ..
        } = self;
        let mut changed = Ok(false);
        sink.pull_params(&mut |header, blob| {
            changed = apply_blob(
                policy,
                stats,
                config,
                header.layout_version,
                (header.learner_incarnation, header.param_version),
                blob,
            );
        })?;
        changed
    }

    /// Whether the actor has parameters to act with.
    pub fn has_policy(&self) -> bool {
        self.policy.is_some()
    }

    /// Acts with `policy` from now on (`actor eval`: networks loaded from a
    /// checkpoint); its version becomes the applied parameter version.
    pub fn set_policy(&mut self, policy: ActingNetworks) {
        self.stats.param_version_applied = policy.param_version();
        self.policy = Some(policy);
    }

    /// The environment (`actor eval --video` renders it between steps).
    pub(crate) fn env_mut(&mut self) -> &mut dyn Env {
        self.env.as_mut()
    }

    /// The task's action dimension.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Draws the seed of the next training episode ([`EVAL_SEED_BIT`]
    /// clear).
    pub fn next_episode_seed(&mut self) -> u64 {
        self.rng.random::<u64>() & !EVAL_SEED_BIT
    }

    /// Runs one episode of at most `max_steps` steps from `seed`, stopping
    /// early on a termination request. With `pull`, parameters are
    /// refreshed every `actor.param_pull_interval` acting steps.
    pub fn run_episode(
        &mut self,
        seed: u64,
        max_steps: u32,
        pull: bool,
    ) -> Result<EpisodeOutcome, RunError> {
        let pull_interval = self.config.actor.param_pull_interval.max(1);
        let mut episode = self.begin_episode(seed);
        loop {
            self.step(&mut episode, max_steps)?;
            if episode.done {
                break;
            }
            let due = self.stats.env_steps.is_multiple_of(pull_interval)
                || self.last_pull.elapsed() >= PULL_AT_LEAST_EVERY;
            if pull && due {
                self.pull_params()?;
            }
            if self.termination_requested() {
                episode.outcome.interrupted = true;
                break;
            }
        }
        Ok(episode.outcome)
    }

    /// Resets the environment for a new episode (nothing is sent yet).
    pub fn begin_episode(&mut self, seed: u64) -> Episode {
        self.env.reset(seed);
        // A recurrent policy (behaviour cloning) starts from a zero state,
        // and so does the conditioning's CPC context.
        if let Some(p) = &mut self.policy {
            p.begin_episode();
        }
        if let Some(c) = &mut self.conditioner {
            c.begin_episode();
        }
        let id = self.stats.episodes;
        self.stats.episodes += 1;
        Episode {
            id,
            t: 0,
            action: [0.0; ACTION_CAPACITY],
            last_result: sim::StepResult::default(),
            done: false,
            outcome: EpisodeOutcome::default(),
        }
    }

    /// One time step: renders `s_t` into the sink, decides whether the
    /// episode ends there, otherwise picks `a_t`; sends the transition; and
    /// unless the episode ended, steps the environment with `a_t`.
    pub fn step(&mut self, ep: &mut Episode, max_steps: u32) -> Result<(), RunError> {
        let beta = self.config.imitation.early_termination_beta;
        let t = ep.t;
        let mut next_action = [0.0f32; ACTION_CAPACITY];
        let (eval, early_termination, score_d, action_dim) = (
            self.eval,
            self.early_termination,
            self.score_d,
            self.action_dim,
        );
        let (width, height, channels) = self.config.observation_geometry();
        let frame_bytes = self.config.observation_len();
        let condition_len = self.config.condition_len() as u32;
        let Self {
            env,
            sink,
            policy,
            rng,
            noise,
            state,
            stacker,
            conditioner,
            stats,
            stats_file,
            started,
            ..
        } = self;
        let payload = sink.begin()?;
        // The frame, then (with imitation.cpc_condition_k) its conditioning
        // vector, in the same transition.
        let (frame, condition_out) = payload.split_at_mut(frame_bytes);
        match state {
            None => env.render(frame)?,
            Some(state) => {
                env.state(state);
                agent::networks::state_to_bytes(state, frame);
            }
        }
        let condition: &[f32] = match conditioner {
            Some(c) => c.step(frame)?,
            None => &[],
        };
        for (dst, v) in condition_out.chunks_exact_mut(4).zip(condition) {
            dst.copy_from_slice(&v.to_le_bytes());
        }
        let obs = if t == 0 {
            stacker.reset(frame)?
        } else {
            stacker.push(frame)?
        };
        let d_score = match (policy.as_mut(), score_d) {
            (Some(p), true) if t > 0 => p.discriminator_score(obs)?,
            _ => f32::NAN,
        };
        if d_score.is_finite() {
            ep.outcome.d_score_sum += f64::from(d_score);
            ep.outcome.d_scored_steps += 1;
        }
        let mut step_flags = if t == 0 { flags::FIRST } else { 0 };
        if eval {
            step_flags |= flags::EVALUATION;
        }
        let mut discount = 1.0;
        if early_termination && t > 0 && d_score < beta {
            step_flags |= flags::LAST | flags::EARLY_TERMINATION;
            discount = 0.0;
            ep.done = true;
            ep.outcome.early_terminated = true;
            stats.early_terminations += 1;
        } else if t >= max_steps {
            step_flags |= flags::LAST | flags::TRUNCATED;
            ep.done = true;
        }
        if !ep.done {
            let noise = (!eval).then_some(&*noise);
            choose_action(
                policy.as_mut(),
                rng,
                noise,
                obs,
                condition,
                &mut next_action[..action_dim],
            )?;
        }
        let header = TransitionHeader {
            episode_id: ep.id,
            step: t,
            flags: step_flags,
            action: ep.action,
            action_dim: action_dim as u32,
            sparse_reward: ep.last_result.sparse_reward,
            dense_reward: ep.last_result.dense_reward,
            discount,
            d_score,
            param_version: stats.param_version_applied,
            frame_width: width,
            frame_height: height,
            frame_channels: channels,
            condition_len,
            ..TransitionHeader::default()
        };
        // The record is written before the send and counts it as delivered,
        // so a SIGKILL at any point leaves a count that includes every
        // transition that may have reached the replay queue; it is corrected
        // right after if the send did not deliver.
        if let Some(f) = stats_file.as_mut().filter(|_| sink.publishes()) {
            let mut s = with_sink_counters(*stats, &*sink, started);
            s.published += 1;
            s.delivered += 1;
            f.write(&s)?;
        }
        let delivery = match sink.send(header) {
            Ok(d) => d,
            // SIGTERM interrupts a send that waits on a full replay queue:
            // the transition is counted as `dropped_send_failed` and the
            // actor stops cleanly.
            Err(e) if sink.termination_requested() => {
                tracing::info!(error = %e, "send interrupted by the stop request");
                ep.done = true;
                ep.outcome.interrupted = true;
                self.flush_stats(false)?;
                return Ok(());
            }
            Err(e) => {
                self.flush_stats(false)?;
                return Err(e);
            }
        };
        match delivery {
            Delivery::Delivered => {}
            Delivery::NoReceiver => {
                tracing::trace!("no replay server connected; transition dropped");
                self.flush_stats(false)?;
            }
            Delivery::Backpressure => {
                tracing::debug!("replay queue full past the insert timeout; dropped");
                self.flush_stats(false)?;
            }
        }
        if ep.done {
            return Ok(());
        }
        let r = self.env.step(&next_action[..action_dim]);
        ep.action = next_action;
        ep.last_result = r;
        ep.t += 1;
        self.stats.env_steps += 1;
        let o = &mut ep.outcome;
        o.steps = ep.t;
        o.success = r.success;
        o.ever_success |= r.success;
        o.dense_stage = o.dense_stage.max(r.dense_reward);
        o.sparse_return += r.sparse_reward;
        o.dense_return += r.dense_reward;
        if let Some(v) = self.env.forward_velocity() {
            // Running mean over the steps taken so far.
            let mean = o.mean_velocity.unwrap_or(0.0);
            o.mean_velocity = Some(mean + (v - mean) / f64::from(ep.t));
        }
        Ok(())
    }
}

/// An episode in progress (see [`Actor::begin_episode`], [`Actor::step`]).
#[derive(Debug, Clone, Copy)]
pub struct Episode {
    pub id: u64,
    /// Index of the next observation to send.
    pub t: u32,
    action: [f32; ACTION_CAPACITY],
    last_result: sim::StepResult,
    /// The last transition (flag `LAST`) was sent.
    pub done: bool,
    pub outcome: EpisodeOutcome,
}

impl Episode {
    /// The action of the last environment step (`a_{t-1}`; zeros before
    /// the first), padded to [`ACTION_CAPACITY`].
    pub fn last_action(&self) -> &[f32; ACTION_CAPACITY] {
        &self.action
    }

    /// What the last environment step returned (rewards, success).
    pub fn last_result(&self) -> &sim::StepResult {
        &self.last_result
    }
}

fn apply_blob(
    policy: &mut Option<ActingNetworks>,
    stats: &mut ActorStats,
    config: &Config,
    layout_version: u32,
    (learner_incarnation, param_version): (u64, u64),
    blob: &[u8],
) -> Result<bool, RunError> {
    if layout_version != agent::PARAM_BLOB_VERSION {
        stats.params_rejected += 1;
        tracing::warn!(
            theirs = layout_version,
            ours = agent::PARAM_BLOB_VERSION,
            "parameter blob of another layout version refused"
        );
        return Ok(false);
    }
    // Newer parameters of the same learner, or any of a new learner process
    // (restarted from its last checkpoint: its versions may be lower).
    if policy.is_some()
        && learner_incarnation == stats.learner_incarnation_applied
        && param_version <= stats.param_version_applied
    {
        return Ok(false);
    }
    let loaded = match policy {
        Some(p) => p.load(blob),
        None => ActingNetworks::from_blob(blob, config).map(|p| {
            *policy = Some(p);
        }),
    };
    match loaded {
        Ok(()) => {
            stats.param_version_applied = param_version;
            stats.learner_incarnation_applied = learner_incarnation;
            tracing::debug!(version = param_version, "parameters applied");
            Ok(true)
        }
        Err(e) => {
            stats.params_rejected += 1;
            tracing::warn!(error = %e, version = param_version, "parameter blob refused");
            Ok(false)
        }
    }
}

fn with_sink_counters<K: Sink>(mut s: ActorStats, sink: &K, started: &Instant) -> ActorStats {
    let c = sink.counters();
    s.published = c.published;
    s.delivered = c.delivered;
    s.dropped_no_receiver = c.dropped_no_receiver;
    s.dropped_backpressure = c.dropped_backpressure;
    s.dropped_send_failed = c
        .published
        .saturating_sub(c.delivered + c.dropped_no_receiver + c.dropped_backpressure);
    s.params_received = c.params_received;
    s.uptime_s = started.elapsed().as_secs_f64();
    s
}

/// `pi(s) + noise` (clamped to `[-1, 1]`; no noise when `noise` is None),
/// or uniform random actions before any parameters arrived.
fn choose_action(
    policy: Option<&mut ActingNetworks>,
    rng: &mut ChaCha8Rng,
    noise: Option<&Normal<f32>>,
    frame: &[u8],
    condition: &[f32],
    out: &mut [f32],
) -> Result<(), RunError> {
    match policy {
        Some(p) => {
            let pi = p.act_with(frame, condition)?;
            for (o, &m) in out.iter_mut().zip(pi) {
                let n = noise.map_or(0.0, |d| d.sample(rng));
                *o = (m + n).clamp(-1.0, 1.0);
            }
        }
        None => {
            for o in out.iter_mut() {
                *o = rng.random_range(-1.0..=1.0);
            }
        }
    }
    Ok(())
}

/// `actor run`: the whole process (also the body of `main`).
pub fn run(args: &RunArgs) -> Result<(), RunError> {
    let config = Config::from_file(&args.config)?;
    let actors = config.run.actors;
    let id = args.actor_id as usize;
    if (args.eval && id != actors) || (!args.eval && id >= actors) {
        return Err(RunError::ActorId {
            id: args.actor_id,
            eval: if args.eval { " --eval" } else { "" },
            actors,
            path: args.config.clone(),
        });
    }
    protocol::transport::size_services_for(actors);
    // Acting is one frame at a time on one thread, beside the learner's.
    let backend = agent::select_backend(&config, 1)?;
    tracing::info!(backend = backend.backend.name(), precision = backend.precision.name(), detail = %backend.detail, "math backend");
    let run_id = RunId::new(&args.run_id)?;
    let mut actor =
        Actor::<ShmSink<ipc::Service>>::connect(config.clone(), &run_id, args.actor_id, args.eval)?;
    if let Some(path) = &args.stats {
        actor.write_stats_to(path)?;
    }
    tracing::info!(
        run_id = %run_id,
        actor_id = args.actor_id,
        eval = args.eval,
        task = ?config.env.task,
        image_size = config.env.image_size,
        "actor started"
    );
    let result = if args.eval {
        eval_loop(&mut actor, &config, args)
    } else {
        train_loop(&mut actor, &config, args)
    };
    actor.flush_stats(true)?;
    let s = actor.stats();
    tracing::info!(
        env_steps = s.env_steps,
        episodes = s.episodes,
        published = s.published,
        delivered = s.delivered,
        param_version = s.param_version_applied,
        "actor stopped"
    );
    result
}

/// Before the first step: waits up to `seconds` for the replay server (a
/// resumed run's restores its table before it opens), so that no
/// transition is published to nobody.
fn wait_for_replay<K: Sink>(actor: &mut Actor<K>, seconds: u64) -> Result<(), RunError> {
    if seconds == 0 {
        return Ok(());
    }
    let started = Instant::now();
    let there = actor.wait_for_receiver(Duration::from_secs(seconds))?;
    let waited_s = started.elapsed().as_secs_f64();
    if there {
        if waited_s >= 0.1 {
            tracing::info!(waited_s, "replay server up; acting");
        }
    } else if !actor.termination_requested() {
        tracing::warn!(
            waited_s,
            "no replay server after --wait-for-replay-s {seconds}; acting anyway: \
             transitions are dropped (dropped_no_receiver) until one opens"
        );
    }
    Ok(())
}

fn train_loop(
    actor: &mut Actor<ShmSink<ipc::Service>>,
    config: &Config,
    args: &RunArgs,
) -> Result<(), RunError> {
    let max_steps = args.max_steps.unwrap_or(config.actor.max_steps);
    let mut episodes = match &args.episode_log {
        Some(path) => Some(JsonLines::append(path)?),
        None => None,
    };
    wait_for_replay(actor, args.wait_for_replay_s)?;
    actor.pull_params()?;
    let mut last_log = Instant::now();
    while !actor.termination_requested() {
        let seed = actor.next_episode_seed();
        let episode = actor.stats.episodes;
        let out = actor.run_episode(seed, config.env.episode_steps, true)?;
        tracing::trace!(?out, "episode");
        if let Some(log) = episodes.as_mut().filter(|_| !out.interrupted) {
            log.write(&TrainEpisode::new(
                episode,
                actor.stats.param_version_applied,
                &out,
            ))?;
        }
        if last_log.elapsed() >= Duration::from_secs(10) {
            last_log = Instant::now();
            let s = actor.stats();
            tracing::info!(
                env_steps = s.env_steps,
                episodes = s.episodes,
                steps_per_s = s.env_steps as f64 / s.uptime_s.max(1e-9),
                param_version = s.param_version_applied,
                early_terminations = s.early_terminations,
                "acting"
            );
        }
        let s = actor.stats();
        if (max_steps > 0 && s.env_steps >= max_steps)
            || (args.max_episodes > 0 && s.episodes >= args.max_episodes)
        {
            break;
        }
    }
    Ok(())
}

fn eval_loop(
    actor: &mut Actor<ShmSink<ipc::Service>>,
    config: &Config,
    args: &RunArgs,
) -> Result<(), RunError> {
    let mut log = match &args.eval_log {
        Some(path) => Some(JsonLines::append(path)?),
        None => None,
    };
    let per_round = u64::from(config.eval.episodes.max(1));
    let mut episode = 0u64;
    let every = config.eval.round_every_learner_steps;
    let mut last_round_version: Option<u64> = None;
    while !actor.termination_requested() {
        if episode.is_multiple_of(per_round) || !actor.has_policy() {
            actor.pull_params()?;
            // A round starts only on parameters at least
            // `eval.round_every_learner_steps` newer than the last round's:
            // evaluating the same policy again would only take a core from
            // the learner.
            let version = actor.stats.param_version_applied;
            let fresh = match last_round_version {
                None => true,
                Some(last) => version >= last.saturating_add(every),
            };
            if !actor.has_policy() || !fresh {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
            last_round_version = Some(version);
        }
        let seed = eval_episode_seed(config.run.seed, episode);
        let version = actor.stats.param_version_applied;
        let started = Instant::now();
        let out = actor.run_episode(seed, config.eval.episode_steps, false)?;
        if out.interrupted {
            break;
        }
        let record = EvalEpisode {
            episode,
            seed,
            param_version: version,
            steps: out.steps,
            success: out.success,
            ever_success: out.ever_success,
            dense_stage: out.dense_stage,
            sparse_return: out.sparse_return,
            dense_return: out.dense_return,
            mean_velocity: out.mean_velocity,
            time_s: started.elapsed().as_secs_f64(),
            unix_s: unix_now(),
        };
        tracing::info!(
            episode,
            param_version = version,
            success = out.success,
            dense_stage = out.dense_stage,
            dense_return = out.dense_return,
            mean_velocity = out.mean_velocity,
            "evaluation episode"
        );
        if let Some(log) = &mut log {
            log.write(&record)?;
        }
        episode += 1;
        if args.max_episodes > 0 && episode >= args.max_episodes {
            break;
        }
    }
    Ok(())
}

/// Step times of one actor with publishing on and off (`actor bench`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TransportOverhead {
    /// Mean step time, rendering into a private buffer.
    pub step_ms_publish_off: f64,
    /// Mean step time, rendering into the loaned sample and publishing to a
    /// replay-side subscriber in another thread.
    pub step_ms_publish_on: f64,
    pub env_steps_per_s_publish_off: f64,
    pub env_steps_per_s_publish_on: f64,
    /// `on / off - 1` (the target: at most 0.05).
    pub transport_overhead: f64,
    pub rounds: u32,
}

/// Mean milliseconds per environment step over `seconds` of acting.
fn time_steps<K: Sink>(a: &mut Actor<K>, seconds: f64) -> Result<f64, RunError> {
    let before = a.stats.env_steps;
    let episode_steps = a.config.env.episode_steps;
    let started = Instant::now();
    let seed = a.next_episode_seed();
    let mut episode = a.begin_episode(seed);
    while started.elapsed().as_secs_f64() < seconds {
        if episode.done {
            let seed = a.next_episode_seed();
            episode = a.begin_episode(seed);
        }
        a.step(&mut episode, episode_steps)?;
    }
    let steps = (a.stats.env_steps - before).max(1);
    Ok(started.elapsed().as_secs_f64() * 1e3 / steps as f64)
}

/// Mean milliseconds per step of `off` and of `on`, acting in 4
/// alternating rounds (after one warm-up round each: renderer creation,
/// page faults in the segments) that fill `seconds` in all; and the rounds.
fn alternate_rounds<A: Sink, B: Sink>(
    off: &mut Actor<A>,
    on: &mut Actor<B>,
    seconds: f64,
) -> Result<(f64, f64, u32), RunError> {
    let rounds = 4u32;
    let slice = (seconds / f64::from(2 * rounds + 2)).max(0.05);
    time_steps(off, slice)?;
    time_steps(on, slice)?;
    let (mut total_off, mut total_on) = (0.0, 0.0);
    for _ in 0..rounds {
        total_off += time_steps(off, slice)?;
        total_on += time_steps(on, slice)?;
    }
    let r = f64::from(rounds);
    Ok((total_off / r, total_on / r, rounds))
}

/// Measures what publishing adds to an actor's step on `task` at
/// `image_size`: alternating rounds (publishing off, then on) filling
/// `seconds` in all, over a private run id whose receiving side drains the
/// queue in a second thread (as a replay server would). Actions are random
/// (no network), so the step is as short as it gets and the ratio is the
/// worst case. `actor bench` reports it.
pub fn transport_overhead(
    task: protocol::config::Task,
    image_size: u32,
    seconds: f64,
) -> Result<TransportOverhead, RunError> {
    let mut config = Config::default();
    config.env.task = task;
    config.env.image_size = image_size;
    let run_id = RunId::new(&format!("bench-{}", std::process::id()))?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let receiver = {
        let run_id = run_id.clone();
        let stop = stop.clone();
        std::thread::spawn(move || {
            let link = match ReplayLink::<ipc::Service>::open(&run_id, 1) {
                Ok(l) => {
                    let _ = ready_tx.send(Ok(()));
                    l
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e.to_string()));
                    return;
                }
            };
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let _ = link.wait(Duration::from_millis(10));
                while let Ok(Some(sample)) = link.recv_transition() {
                    drop(sample);
                }
            }
        })
    };
    let ready = ready_rx
        .recv()
        .unwrap_or_else(|_| Err("receiver thread died".into()));
    if let Err(message) = ready {
        return Err(RunError::Transport(TransportError::OpenService {
            service: format!("{run_id}/actor_to_replay"),
            source: message.into(),
        }));
    }
    let result = (|| {
        let mut off = Actor::new(
            config.clone(),
            NullSink::new(config.transition_payload_len()),
            0,
            false,
        )?;
        let mut on = Actor::<ShmSink<ipc::Service>>::connect(config.clone(), &run_id, 0, false)?;
        let (off_ms, on_ms, rounds) = alternate_rounds(&mut off, &mut on, seconds)?;
        Ok(TransportOverhead {
            step_ms_publish_off: off_ms,
            step_ms_publish_on: on_ms,
            env_steps_per_s_publish_off: 1e3 / off_ms,
            env_steps_per_s_publish_on: 1e3 / on_ms,
            transport_overhead: on_ms / off_ms - 1.0,
            rounds,
        })
    })();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = receiver.join();
    result
}

/// What `imitation.cpc_condition_k` adds to an acting step (`actor bench
/// --cpc-config F`): one actor of `F` and one of `F` with conditioning off,
/// each acting with its policy (parameters of a freshly initialised learner:
/// the cost does not depend on their values) into a [`NullSink`], in
/// alternating rounds filling `seconds`. Both compute the same policy and
/// the same `D(s')` scoring; the one with conditioning also runs the CPC
/// encoder on each frame, its GRU and `W_k c_t`, and its policy takes the
/// wider input. Early termination is off in both (see
/// [`conditioning_overhead`]).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ConditioningOverhead {
    /// `imitation.cpc_condition_k` of the measured config.
    pub cpc_condition_k: usize,
    pub step_ms_condition_off: f64,
    pub step_ms_condition_on: f64,
    pub env_steps_per_s_condition_off: f64,
    pub env_steps_per_s_condition_on: f64,
    /// `on / off - 1`.
    pub conditioning_overhead: f64,
    pub rounds: u32,
}

/// An actor of `config` with its policy installed, sending nowhere.
fn acting_actor(config: Config) -> Result<Actor<NullSink>, RunError> {
    let learner = agent::Learner::new(&config)?;
    let mut blob = vec![0u8; learner.blob_len()];
    learner.write_blob(&mut blob)?;
    let networks = ActingNetworks::from_blob(&blob, &config)?;
    let sink = NullSink::new(config.transition_payload_len());
    let mut actor = Actor::new(config, sink, 0, false)?;
    actor.set_policy(networks);
    Ok(actor)
}

/// Measures [`ConditioningOverhead`] for `config`, which must have
/// `imitation.cpc_condition_k > 0` (`path` names it in the error).
pub fn conditioning_overhead(
    config: &Config,
    path: &Path,
    seconds: f64,
) -> Result<ConditioningOverhead, RunError> {
    let k = config.imitation.cpc_condition_k;
    if k == 0 {
        return Err(RunError::Config(protocol::ConfigError::Invalid {
            path: path.to_owned(),
            field: "imitation.cpc_condition_k",
            value: "0".into(),
            reason: "the conditioning bench measures a config that conditions \
                     (for example experiments/fig4-jaco.toml's cpc-condition arm)",
        }));
    }
    // Episodes run to their length in both (early termination would end
    // them where each one's randomly initialised D happens to score low,
    // and resets cost more than steps); D(s') is still scored where the
    // config scores it for the reward (`imitation.reward_from_actor_scores`).
    let mut on_config = config.clone();
    on_config.imitation.early_termination = false;
    let mut off_config = on_config.clone();
    off_config.imitation.cpc_condition_k = 0;
    let mut off = acting_actor(off_config)?;
    let mut on = acting_actor(on_config)?;
    let (off_ms, on_ms, rounds) = alternate_rounds(&mut off, &mut on, seconds)?;
    Ok(ConditioningOverhead {
        cpc_condition_k: k,
        step_ms_condition_off: off_ms,
        step_ms_condition_on: on_ms,
        env_steps_per_s_condition_off: 1e3 / off_ms,
        env_steps_per_s_condition_on: 1e3 / on_ms,
        conditioning_overhead: on_ms / off_ms - 1.0,
        rounds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::local;

    fn smoke_config() -> Config {
        let text = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml"),
        )
        .unwrap();
        let mut c = Config::from_toml_str(&text, Path::new("smoke.toml")).unwrap();
        c.env.episode_steps = 6;
        c
    }

    /// `configs/cpu.toml` with D on the committed CPC checkpoint's features
    /// and conditioning on `W_5 c_t` (the cpc-condition arm of
    /// experiments/fig4-jaco.toml), short episodes.
    fn conditioning_config() -> (Config, PathBuf) {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let path = root.join("configs/cpu.toml");
        let mut c = Config::from_file(&path).unwrap();
        c.env.episode_steps = 8;
        c.imitation.reward = protocol::config::RewardKind::SparseImitation;
        c.imitation.features = protocol::config::FeatureKind::Cpc;
        c.imitation.cpc_checkpoint = root.join("docs/experiments/cpc-jaco/checkpoint");
        c.imitation.cpc_condition_k = 5;
        (c, path)
    }

    #[test]
    fn the_conditioning_bench_compares_an_actor_that_conditions_with_one_that_does_not() {
        let (config, path) = conditioning_config();
        let mut off_config = config.clone();
        off_config.imitation.cpc_condition_k = 0;
        let on = acting_actor(config.clone()).unwrap();
        let off = acting_actor(off_config.clone()).unwrap();
        assert!(on.has_policy() && off.has_policy());
        assert!(on.conditioner.is_some() && off.conditioner.is_none());
        assert_eq!(
            config.transition_payload_len(),
            off_config.transition_payload_len() + 4 * 128
        );
        let figures = conditioning_overhead(&config, &path, 0.4).unwrap();
        assert_eq!(figures.cpc_condition_k, 5);
        assert_eq!(figures.rounds, 4);
        for ms in [figures.step_ms_condition_off, figures.step_ms_condition_on] {
            assert!(ms.is_finite() && ms > 0.0, "{figures:?}");
        }
        let err = conditioning_overhead(&off_config, &path, 0.4)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("imitation.cpc_condition_k") && err.contains("cpu.toml"),
            "{err}"
        );
    }

    #[test]
    fn an_episode_publishes_one_message_per_observation_with_boundaries() {
        let config = smoke_config();
        let run_id = RunId::new(&format!("actor-test-{}", std::process::id())).unwrap();
        let replay = ReplayLink::<local::Service>::open(&run_id, 1).unwrap();
        let mut actor =
            Actor::<ShmSink<local::Service>>::connect(config.clone(), &run_id, 3, false).unwrap();
        let out = actor.run_episode(7, 6, false).unwrap();
        assert_eq!(out.steps, 6);
        let mut seen = Vec::new();
        while let Some(t) = replay.recv_transition().unwrap() {
            let h = *t.header();
            assert_eq!(t.frame().len(), 32 * 32 * 3);
            assert!(t.frame().iter().any(|&p| p != 0), "a rendered frame");
            seen.push(h);
        }
        assert_eq!(seen.len(), 7, "reset frame + 6 steps");
        assert_eq!(seen[0].flags, flags::FIRST);
        assert!(seen[0].action().iter().all(|&a| a == 0.0));
        for (t, h) in seen.iter().enumerate() {
            assert_eq!(h.step as usize, t);
            assert_eq!(h.actor_id, 3);
            assert_eq!(h.sequence as usize, t);
            assert_eq!(h.action_dim, 9);
            assert_eq!(h.discount, 1.0);
        }
        for h in &seen[1..] {
            assert!(h.action().iter().all(|a| (-1.0..=1.0).contains(a)));
            assert!(
                h.action().iter().any(|&a| a != 0.0),
                "random actions before parameters"
            );
        }
        assert_eq!(seen[6].flags, flags::LAST | flags::TRUNCATED);
        let s = actor.stats();
        assert_eq!((s.env_steps, s.published, s.delivered), (6, 7, 7));
    }

    /// Early termination (Algorithm 1), as decided: the first step whose
    /// `D(s')` falls below `beta` ends the episode there, sent with flags
    /// `LAST | EARLY_TERMINATION` and discount 0 (terminal: no bootstrap).
    /// A D that scores every state near 1 never ends an episode early.
    #[test]
    fn a_discriminator_score_below_beta_ends_the_episode_as_terminal() {
        let mut config = smoke_config();
        config.imitation.reward = protocol::config::RewardKind::SparseImitation;
        config.imitation.early_termination = true;
        config.imitation.early_termination_beta = 0.1;
        // Networks whose D is a constant: sigmoid(bias) for every state.
        let policy_with_d_bias = |bias: f32| {
            let mut learner = agent::Learner::new(&config).unwrap();
            learner.visit_params_mut(&mut |p| {
                if p.name.starts_with("discriminator.") {
                    let v = if p.name.ends_with(".bias") { bias } else { 0.0 };
                    p.value.iter_mut().for_each(|x| *x = v);
                }
            });
            let mut blob = vec![0u8; learner.blob_len()];
            learner.write_blob(&mut blob).unwrap();
            ActingNetworks::from_blob(&blob, &config).unwrap()
        };
        for (bias, ends_early) in [(-6.0, true), (6.0, false)] {
            let run_id = RunId::new(&format!(
                "actor-et-{}-{}",
                std::process::id(),
                ends_early as u8
            ))
            .unwrap();
            let replay = ReplayLink::<local::Service>::open(&run_id, 1).unwrap();
            let mut actor =
                Actor::<ShmSink<local::Service>>::connect(config.clone(), &run_id, 0, false)
                    .unwrap();
            actor.set_policy(policy_with_d_bias(bias));
            let out = actor.run_episode(11, 6, true).unwrap();
            let mut seen = Vec::new();
            while let Some(t) = replay.recv_transition().unwrap() {
                seen.push(*t.header());
            }
            if ends_early {
                // s_0 is never scored; s_1 already scores sigmoid(-6) < 0.1.
                assert!(out.early_terminated);
                assert_eq!(seen.len(), 2, "the reset frame and the terminated step");
                let last = seen[1];
                assert_eq!(last.flags, flags::LAST | flags::EARLY_TERMINATION);
                assert_eq!(last.discount, 0.0);
                assert!(last.d_score < 0.1);
                assert_eq!(actor.stats().early_terminations, 1);
            } else {
                assert!(!out.early_terminated);
                assert_eq!(seen.len(), 7);
                assert_eq!(seen[6].flags, flags::LAST | flags::TRUNCATED);
                assert_eq!(seen[6].discount, 1.0);
                assert!(seen[1..].iter().all(|h| h.d_score > 0.9));
            }
            // The episode's line of --episode-log: the mean of the scores
            // the transitions carried (every step after the first).
            let record = TrainEpisode::new(0, 0, &out);
            assert_eq!(record.early_terminated, ends_early);
            assert_eq!(record.steps as usize, seen.len() - 1);
            let scores: Vec<f64> = seen[1..].iter().map(|h| f64::from(h.d_score)).collect();
            let mean = scores.iter().sum::<f64>() / scores.len() as f64;
            assert!((record.mean_d_score.unwrap() - mean).abs() < 1e-9);
        }
    }

    /// A learner that publishes a blob on every step, far faster than the
    /// actor applies them (each pull loads one into the networks): a pull
    /// must never hold one sample while it takes the next, since the
    /// parameter service lets a subscriber borrow one sample only (the
    /// `ExceedsMaxBorrows` exit of actors in a 2-actor smoke run).
    #[test]
    fn parameters_published_every_step_never_exceed_the_borrows() {
        use protocol::transport::LearnerLink;
        use std::sync::Arc;
        use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

        let mut config = smoke_config();
        config.actor.param_pull_interval = 1;
        let run_id = RunId::new(&format!("actor-params-{}", std::process::id())).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let published = Arc::new(AtomicU64::new(0));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let learner = {
            let (config, run_id) = (config.clone(), run_id.clone());
            let (stop, published) = (stop.clone(), published.clone());
            std::thread::spawn(move || {
                let learner = agent::Learner::new(&config).unwrap();
                let mut blob = vec![0u8; learner.blob_len()];
                learner.write_blob(&mut blob).unwrap();
                let link = LearnerLink::<local::Service>::open(
                    &run_id,
                    config.d4pg.batch_size,
                    blob.len(),
                )
                .unwrap();
                ready_tx.send(()).unwrap();
                let mut version = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    version += 1;
                    let mut loan = link.loan_params(blob.len()).unwrap();
                    loan.blob_mut().copy_from_slice(&blob);
                    link.publish_params(loan, version, agent::PARAM_BLOB_VERSION, version)
                        .unwrap();
                    published.store(version, Ordering::Relaxed);
                }
            })
        };
        ready_rx.recv().unwrap();
        let mut actor =
            Actor::<ShmSink<local::Service>>::connect(config.clone(), &run_id, 0, false).unwrap();
        let result = (|| -> Result<(), RunError> {
            // Pulls back to back until 200 blobs arrived (the learner thread
            // may wait for a core), then episodes that pull on every step.
            let deadline = Instant::now() + Duration::from_secs(120);
            while actor.stats().params_received < 200 && Instant::now() < deadline {
                actor.pull_params()?;
            }
            for seed in 0..3 {
                actor.run_episode(seed, config.env.episode_steps, true)?;
            }
            Ok(())
        })();
        stop.store(true, Ordering::Relaxed);
        learner.join().unwrap();
        if let Err(e) = result {
            panic!("a pull failed: {e}");
        }
        let s = actor.stats();
        assert!(s.params_received >= 200, "{s:?}");
        assert_eq!(s.params_rejected, 0, "{s:?}");
        assert!(s.param_version_applied > 1, "{s:?}");
        assert!(
            published.load(Ordering::Relaxed) > s.params_received,
            "the learner published faster than the actor received: {s:?}"
        );
    }

    #[test]
    fn evaluation_and_training_seeds_never_meet() {
        let config = smoke_config();
        let mut actor = Actor::new(
            config.clone(),
            NullSink::new(config.transition_payload_len()),
            0,
            false,
        )
        .unwrap();
        for i in 0..1000 {
            assert_eq!(actor.next_episode_seed() & EVAL_SEED_BIT, 0);
            assert_ne!(eval_episode_seed(config.run.seed, i) & EVAL_SEED_BIT, 0);
        }
        assert_ne!(eval_episode_seed(1, 0), eval_episode_seed(1, 1));
        assert_ne!(eval_episode_seed(1, 0), eval_episode_seed(2, 0));
    }

    #[test]
    fn stats_record_is_valid_json_after_rewrites() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.stats.json");
        let mut f = StatsFile::create(&path).unwrap();
        let mut s = ActorStats {
            published: 123_456,
            ..Default::default()
        };
        f.write(&s).unwrap();
        s.published = 7;
        f.write(&s).unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(v["published"], 7);
    }
}
