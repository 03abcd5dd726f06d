//! The run configuration: one TOML file drives every process of a run
//! (actors, replay server, learner) and the single-process lockstep mode.
//!
//! Every section has defaults (the `configs/cpu.toml` profile, sized for two
//! cores); `configs/paper.toml` sets the values of the paper's section 7.5.
//! Unknown keys are rejected, and errors name the file and the key.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors while reading a configuration file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid config file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("invalid config file {path}: field `{field}` = {value}: {reason}")]
    Invalid {
        path: PathBuf,
        field: &'static str,
        value: String,
        reason: &'static str,
    },
}

/// The whole run configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub run: RunConfig,
    pub env: EnvConfig,
    pub network: NetworkConfig,
    pub d4pg: D4pgConfig,
    pub imitation: ImitationConfig,
    pub replay: ReplayConfig,
    pub actor: ActorConfig,
    pub learner: LearnerConfig,
    pub eval: EvalConfig,
}

/// Run-wide settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Master seed; every process derives its own stream from it.
    pub seed: u64,
    /// Expert demonstrations (MCAP, frames only are used by the agent).
    /// Relative paths are resolved against the current directory.
    pub demos: PathBuf,
    /// Number of actor processes `launch/local.sh` starts by default.
    pub actors: usize,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            demos: PathBuf::from("runs/demos/train.mcap"),
            actors: 2,
        }
    }
}

/// Which scene an actor steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// Kinova Jaco, orange block onto pink block.
    Stack,
    /// Planar walker running at a target velocity.
    Walker,
}

/// What the agent observes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Observation {
    /// RGB frames of `env.image_size` (the paper's setting): `S * S * 3`
    /// bytes per observation.
    #[default]
    Pixels,
    /// The proprioceptive state vector of the task ([`state_dim`] values,
    /// f32 little-endian: `4 * state_dim` bytes per observation). For
    /// training the walker's expert from its state (section 7.6), with a
    /// task reward only: the discriminators see frames.
    State,
}

/// Length of the walker's state vector: the x-z orientation of its 7
/// bodies (14), the torso height (1) and the generalised velocities (9),
/// as dm_control's walker observes it.
pub const WALKER_STATE_DIM: usize = 24;
/// Length of the Jaco scene's state vector: arm and finger joint positions
/// (9) and velocities (9), the hand position (3), and position and
/// quaternion of each block (2 x 7).
pub const STACK_STATE_DIM: usize = 35;

/// The state vector's length for a task (the `sim` crate produces it and
/// checks its length against this).
pub const fn state_dim(task: Task) -> usize {
    match task {
        Task::Stack => STACK_STATE_DIM,
        Task::Walker => WALKER_STATE_DIM,
    }
}

/// The environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    pub task: Task,
    /// Square frame side in pixels (the paper: 128 for Jaco, 64 for walker).
    pub image_size: u32,
    /// Control steps per training episode (before early termination).
    pub episode_steps: u32,
    /// `"pixels"` (default) or `"state"`: what the agent's networks see.
    pub observation: Observation,
    /// Walker only: the target horizontal speed (m/s) of the reward's move
    /// term and of the success predicate ([`DEFAULT_TARGET_SPEED`] = 8,
    /// dm_control's "run"; dm_control's "walk" is 1).
    pub target_speed: f64,
    /// Frames per observation (1..=8; default 1, a single frame). With
    /// `k > 1` the agent observes the channel-concatenation of the last `k`
    /// frames of the episode, oldest first (`S * S * 3k` bytes, HWC: each
    /// pixel's 3 channels of the oldest frame, then the next frame's, ...);
    /// the first `k - 1` observations of an episode repeat its first frame.
    /// Frames still travel and are stored one per step: the replay server
    /// assembles the stacks of every batch, the actor's
    /// `agent::FrameStacker` those it acts on, and the learner stacks
    /// expert frames the same way. `env.observation = "state"` needs 1.
    pub frame_stack: usize,
}

/// The walker's default target speed (m/s): dm_control's "run".
pub const DEFAULT_TARGET_SPEED: f64 = 8.0;

/// Most frames `env.frame_stack` may stack.
pub const MAX_FRAME_STACK: usize = 8;

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            task: Task::Stack,
            image_size: 64,
            episode_steps: 500,
            observation: Observation::Pixels,
            target_speed: DEFAULT_TARGET_SPEED,
            frame_stack: 1,
        }
    }
}

impl Config {
    /// Bytes of one observation as actors publish it, the replay server
    /// stores it and the learner reads it (a frame, or a state vector).
    pub fn observation_len(&self) -> usize {
        match self.env.observation {
            Observation::Pixels => {
                let s = self.env.image_size as usize;
                s * s * 3
            }
            Observation::State => 4 * state_dim(self.env.task),
        }
    }

    /// `(width, height, channels)` of an observation as the transport
    /// carries and the replay server stores it (their product is
    /// [`Config::observation_len`]): `(S, S, 3)` for RGB frames,
    /// `(observation_len, 1, 1)` bytes for a state vector.
    pub fn observation_geometry(&self) -> (u32, u32, u32) {
        match self.env.observation {
            Observation::Pixels => (self.env.image_size, self.env.image_size, 3),
            Observation::State => (self.observation_len() as u32, 1, 1),
        }
    }

    /// Frames per observation the agent sees: `env.frame_stack` for
    /// frames, 1 for a state vector.
    pub fn frame_stack(&self) -> usize {
        match self.env.observation {
            Observation::Pixels => self.env.frame_stack.max(1),
            Observation::State => 1,
        }
    }

    /// Bytes of one observation as the learner and the networks take it
    /// (replay batches, expert frames, the actor's acting input): `k`
    /// stacked frames ([`Config::frame_stack`]), so
    /// `k * observation_len`; equal to [`Config::observation_len`] without
    /// stacking.
    pub fn stacked_observation_len(&self) -> usize {
        self.frame_stack() * self.observation_len()
    }

    /// f32 values of the conditioning vector sent with each observation:
    /// `imitation.cpc_dim` with `imitation.cpc_condition_k > 0`, else 0.
    pub fn condition_len(&self) -> usize {
        if self.imitation.cpc_condition_k > 0 {
            self.imitation.cpc_dim
        } else {
            0
        }
    }

    /// Bytes of one actor -> replay payload: the observation, then the
    /// conditioning vector ([`Config::condition_len`] little-endian f32).
    pub fn transition_payload_len(&self) -> usize {
        self.observation_len() + 4 * self.condition_len()
    }

    /// `(width, height, channels)` of a stacked observation (their product
    /// is [`Config::stacked_observation_len`]): `(S, S, 3k)`, the geometry
    /// of a frame in a replay batch.
    pub fn stacked_observation_geometry(&self) -> (u32, u32, u32) {
        let (w, h, c) = self.observation_geometry();
        (w, h, c * self.frame_stack() as u32)
    }
}

/// The shared residual encoder and the policy/critic heads.
///
/// The encoder has one block per entry of `encoder_channels`; each block is
/// `convs_per_block` 3x3 convolutions with instance norm and ELU (the first
/// one strided by 2, the others in residual pairs), then a fully connected
/// layer to `feature_dim` with layer norm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    pub encoder_channels: Vec<usize>,
    pub convs_per_block: usize,
    pub feature_dim: usize,
    /// Hidden widths of the policy and critic MLPs (the output layer is added).
    pub head_hidden: Vec<usize>,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self {
            encoder_channels: vec![16, 32, 32],
            convs_per_block: 3,
            feature_dim: 256,
            head_hidden: vec![256, 256],
        }
    }
}

/// D4PG (paper section 7.5 / 7.6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct D4pgConfig {
    pub v_min: f32,
    pub v_max: f32,
    pub atoms: usize,
    pub n_step: usize,
    pub discount: f32,
    pub actor_lr: f32,
    pub critic_lr: f32,
    pub batch_size: usize,
    /// Learner steps between target network updates.
    pub target_update_period: u64,
    /// Global-norm clip of the critic gradient (the paper's 40; 0 = off, as
    /// for `imitation.discriminator_clip_norm`).
    pub critic_clip_norm: f32,
    /// Std of the Gaussian exploration noise added to actions by actors.
    pub exploration_sigma: f32,
    /// DrQ's random shift, in pixels (0 = off, the default; DrQ uses 4 at
    /// 84x84). Each learner update pads every replay observation by this
    /// many pixels on each side, replicating the edge pixels, and crops it
    /// back to `S x S` at a random offset: one offset per sample, the same
    /// for `s_t` and its bootstrap state `s_{t+k}`; expert (and goal)
    /// frames get their own offsets, so `D` sees shifted frames on both
    /// sides. The offsets derive from `run.seed` and the learner step
    /// (reproducible). Frames only: `env.observation = "state"` needs 0;
    /// less than `env.image_size`.
    pub augment_shift: u32,
}

impl Default for D4pgConfig {
    fn default() -> Self {
        Self {
            v_min: 0.0,
            v_max: 100.0,
            atoms: 101,
            n_step: 5,
            discount: 0.99,
            actor_lr: 1e-4,
            critic_lr: 1e-4,
            batch_size: 64,
            target_update_period: 100,
            critic_clip_norm: 40.0,
            exploration_sigma: 0.3,
            augment_shift: 0,
        }
    }
}

/// The reward the learner optimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardKind {
    /// Hand-crafted staged reward (section 7.4).
    Dense,
    /// 1 when stacked, else 0.
    Sparse,
    /// Eq. 5: alpha * sparse + (1 - alpha) * D(s').
    SparseImitation,
    /// Eq. 6: alpha * D_goal(s') + (1 - alpha) * D(s'), no task reward.
    GoalImitation,
    /// D(s') alone.
    Imitation,
}

/// What the discriminator sees (figure 2 of the paper).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FeatureKind {
    /// The critic's torso (a).
    Value,
    /// A full encoder trained by D's loss: "GAIL pixels" (b).
    Pixels,
    /// A frozen randomly initialised encoder (c).
    Random,
    /// Contrastive predictive coding features trained on the expert (d).
    Cpc,
}

/// The minimal adversary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImitationConfig {
    pub reward: RewardKind,
    pub features: FeatureKind,
    /// Mixing weight of Eq. 5 / Eq. 6.
    pub alpha: f32,
    pub discriminator_lr: f32,
    /// Linear layers in D (1 = the paper's single layer; more for the ablation).
    pub discriminator_layers: usize,
    /// Hidden width when `discriminator_layers > 1`.
    pub discriminator_hidden: usize,
    /// With value features: let D's gradient reach the critic torso.
    pub discriminator_grad_to_torso: bool,
    /// Global-norm clip of D's gradient (0 = off; "GAIL pixels + clip" uses 40).
    pub discriminator_clip_norm: f32,
    /// Actors end an episode when D(s') falls below this (Algorithm 1).
    pub early_termination_beta: f32,
    pub early_termination: bool,
    /// DEVIATION from the paper, off by default: the imitation reward of a
    /// replayed step is the `D(s')` its actor computed when it acted,
    /// with the parameters it held then (at most
    /// `actor.param_pull_interval` steps older than its acting, plus the
    /// step's age in replay), instead of `D(s')` recomputed with the
    /// learner's current D. Saves the learner's N-step D(s') pass, about
    /// half of an update at N = 5. The actors then score every step (with
    /// or without `early_termination`); an item of a batch with a step no
    /// actor scored (NaN: collected before the actor's first parameters)
    /// has its `D(s')` recomputed as without the option, the other items
    /// keep their actors' scores; `goal-imitation` always recomputes (D_goal
    /// is not scored by actors).
    pub reward_from_actor_scores: bool,
    /// D_goal positives come from the last 1/M of each demonstration.
    pub goal_fraction_m: u32,
    /// Use only the first K episodes of the train split of `run.demos`
    /// (0 = all): the demonstration budget of the paper's Figure 6 from one
    /// recording.
    pub max_demo_episodes: usize,
    /// The CPC checkpoint directory (`learner cpc --out`) whose frozen
    /// encoder gives D its features with `features = "cpc"` (learner and
    /// actors); empty otherwise.
    pub cpc_checkpoint: PathBuf,
    /// With `cpc_condition_k > 0`: the width of the CPC checkpoint's
    /// latent `z` and context `c` (the paper's 128), checked against the
    /// checkpoint where the conditioning loads it. Stated here because the
    /// replay server and the transport, which read no checkpoint, size the
    /// conditioning vector from it. (D's CPC features take the
    /// checkpoint's width as it is.)
    pub cpc_dim: usize,
    /// k-step prediction conditioning (the paper's Figure 5c; 0 = off):
    /// the policy and the critic also take `W_k c_t`, CPC's prediction of
    /// the expert's latent `k` steps ahead from the episode so far
    /// (`cpc_dim` values). The actor computes it (it holds the history),
    /// sends it with each observation, and the learner uses what it
    /// receives. Needs `cpc_checkpoint` (any `features`) and frames; `k` is
    /// at most the checkpoint's prediction steps.
    pub cpc_condition_k: usize,
}

impl Default for ImitationConfig {
    fn default() -> Self {
        Self {
            reward: RewardKind::SparseImitation,
            features: FeatureKind::Value,
            alpha: 0.5,
            discriminator_lr: 1e-3,
            discriminator_layers: 1,
            discriminator_hidden: 128,
            discriminator_grad_to_torso: false,
            discriminator_clip_norm: 0.0,
            early_termination_beta: 0.1,
            early_termination: true,
            reward_from_actor_scores: false,
            goal_fraction_m: 3,
            max_demo_episodes: 0,
            cpc_checkpoint: PathBuf::new(),
            cpc_dim: 128,
            cpc_condition_k: 0,
        }
    }
}

/// Prioritized replay and its rate limiter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Stored transitions (the paper: 1e6).
    pub capacity: usize,
    /// Priority exponent (alpha of Schaul et al.).
    pub priority_exponent: f32,
    /// Importance-sampling exponent (beta of Schaul et al.).
    pub importance_exponent: f32,
    /// No batch is served until this many transitions are stored.
    pub min_size: usize,
    /// Target ratio of sampled to inserted transitions.
    pub samples_per_insert: f32,
    /// Allowed deviation from `samples_per_insert`, in sampled transitions.
    pub samples_per_insert_tolerance: f32,
    /// Frame compression in the store: "lz4" or "none".
    pub frame_codec: FrameCodec,
    /// MiB of the arena that holds the compressed frames, fixed for the
    /// run; when full, the oldest frames go before `capacity` is reached.
    /// 0 (the default): 1.25 times what `capacity` frames of the first
    /// 1,024's mean compressed size take (replay-server/src/table.rs).
    pub frame_store_mb: f64,
}

/// How the replay server keeps frames in memory (`replay.frame_codec`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FrameCodec {
    /// LZ4 block compression (fast; rendered frames compress several-fold).
    #[default]
    Lz4,
    /// Raw bytes.
    None,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            capacity: 100_000,
            priority_exponent: 0.6,
            importance_exponent: 0.4,
            min_size: 1_000,
            samples_per_insert: 8.0,
            samples_per_insert_tolerance: 2_000.0,
            frame_codec: FrameCodec::Lz4,
            frame_store_mb: 0.0,
        }
    }
}

/// Actor processes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Acting steps between parameter pulls (the paper: 100).
    pub param_pull_interval: u64,
    /// Stop after this many steps (0 = run until stopped).
    pub max_steps: u64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            param_pull_interval: 100,
            max_steps: 0,
        }
    }
}

/// The learner process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Learner steps between parameter broadcasts.
    pub param_publish_interval: u64,
    /// Learner steps between checkpoints (0 = only at exit).
    pub checkpoint_interval: u64,
    /// Stop after this many learner steps (0 = run until stopped).
    pub max_steps: u64,
    /// Threads for the math (faer / rayon, and oneDNN's OpenMP).
    pub threads: usize,
    /// What runs the convolutions and large matrix products: `auto`
    /// (oneDNN when `libdnnl.so.2` loads, else faer), `faer`, `onednn`.
    /// Actors use the same choice on one thread. The environment variable
    /// `NN_BACKEND` overrides it.
    pub backend: BackendKind,
    /// oneDNN's arithmetic: `bf16` (bf16 inputs and weights on AMX or
    /// AVX-512-BF16, f32 accumulation, f32 master weights, optimiser state
    /// and losses; f32 on a CPU without those units) or `f32`.
    /// `NN_PRECISION` overrides it.
    pub precision: PrecisionKind,
}

/// `learner.backend`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum BackendKind {
    /// oneDNN when the library loads, else faer.
    #[default]
    Auto,
    /// faer: portable f32, the reference.
    Faer,
    /// oneDNN 2.6 (Debian `libdnnl-dev`), or an error at start.
    Onednn,
}

/// `learner.precision`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum PrecisionKind {
    /// bf16 compute with f32 accumulation.
    #[default]
    Bf16,
    /// f32 throughout.
    F32,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            param_publish_interval: 10,
            checkpoint_interval: 1_000,
            max_steps: 0,
            threads: 2,
            backend: BackendKind::Auto,
            precision: PrecisionKind::Bf16,
        }
    }
}

/// Evaluation episodes (no exploration noise, no early termination).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    pub episode_steps: u32,
    /// Episodes per evaluation round (one parameter version per round).
    pub episodes: u32,
    /// A round starts only on parameters at least this many learner steps
    /// newer than the previous round's (keeps the evaluator from taking a
    /// core from the learner by re-evaluating the same policy).
    pub round_every_learner_steps: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            episode_steps: 500,
            episodes: 5,
            round_every_learner_steps: 1_500,
        }
    }
}

impl Config {
    /// Reads and validates a TOML file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and validates TOML text; `path` is only used in messages.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let config: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string().trim_end().replace('\n', " "),
        })?;
        config.validate(path)?;
        Ok(config)
    }

    fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let invalid = |field, value: String, reason| ConfigError::Invalid {
            path: path.to_owned(),
            field,
            value,
            reason,
        };
        if self.run.actors > crate::transport::MAX_ACTORS {
            return Err(invalid(
                "run.actors",
                self.run.actors.to_string(),
                "must be at most 1024 (the most actors a run's shared-memory services are sized for)",
            ));
        }
        let d = &self.d4pg;
        if d.atoms < 2 {
            return Err(invalid(
                "d4pg.atoms",
                d.atoms.to_string(),
                "needs at least 2 atoms",
            ));
        }
        if d.v_max <= d.v_min {
            return Err(invalid(
                "d4pg.v_max",
                d.v_max.to_string(),
                "must exceed d4pg.v_min",
            ));
        }
        if d.n_step == 0 {
            return Err(invalid("d4pg.n_step", "0".into(), "must be at least 1"));
        }
        if !(0.0..=1.0).contains(&d.discount) {
            return Err(invalid(
                "d4pg.discount",
                d.discount.to_string(),
                "must be in [0, 1]",
            ));
        }
        if d.n_step > 255 {
            return Err(invalid(
                "d4pg.n_step",
                d.n_step.to_string(),
                "must be at most 255 (the replay's N-step items)",
            ));
        }
        if d.batch_size == 0 {
            return Err(invalid("d4pg.batch_size", "0".into(), "must be at least 1"));
        }
        for (field, v) in [
            ("d4pg.critic_clip_norm", d.critic_clip_norm),
            (
                "imitation.discriminator_clip_norm",
                self.imitation.discriminator_clip_norm,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(
                    field,
                    v.to_string(),
                    "must be 0 (off) or a positive norm",
                ));
            }
        }
        let n = &self.network;
        if n.encoder_channels.is_empty() {
            return Err(invalid(
                "network.encoder_channels",
                "[]".into(),
                "needs at least one block",
            ));
        }
        if n.convs_per_block == 0 {
            return Err(invalid(
                "network.convs_per_block",
                "0".into(),
                "must be at least 1",
            ));
        }
        if n.feature_dim == 0 {
            return Err(invalid(
                "network.feature_dim",
                "0".into(),
                "must be at least 1",
            ));
        }
        if self.env.observation == Observation::Pixels && n.convs_per_block.is_multiple_of(2) {
            return Err(invalid(
                "network.convs_per_block",
                n.convs_per_block.to_string(),
                "must be odd: one strided convolution plus residual pairs",
            ));
        }
        let downsample = 1u32 << n.encoder_channels.len();
        if self.env.image_size == 0 || !self.env.image_size.is_multiple_of(downsample) {
            return Err(invalid(
                "env.image_size",
                self.env.image_size.to_string(),
                "must be a positive multiple of 2^(number of encoder blocks)",
            ));
        }
        let i = &self.imitation;
        if self.env.observation == Observation::State
            && !matches!(i.reward, RewardKind::Dense | RewardKind::Sparse)
        {
            return Err(invalid(
                "imitation.reward",
                format!("{:?} with env.observation = \"state\"", i.reward),
                "a state-observing agent learns from the task reward only \
                 (\"dense\" or \"sparse\"): the discriminators see frames",
            ));
        }
        if !(1..=MAX_FRAME_STACK).contains(&self.env.frame_stack) {
            return Err(invalid(
                "env.frame_stack",
                self.env.frame_stack.to_string(),
                "must be in 1..=8",
            ));
        }
        if self.env.observation == Observation::State && self.env.frame_stack != 1 {
            return Err(invalid(
                "env.frame_stack",
                format!("{} with env.observation = \"state\"", self.env.frame_stack),
                "frames are stacked, state vectors are not: must be 1",
            ));
        }
        if self.env.observation == Observation::State && d.augment_shift != 0 {
            return Err(invalid(
                "d4pg.augment_shift",
                format!("{} with env.observation = \"state\"", d.augment_shift),
                "shifts frames, not state vectors: must be 0",
            ));
        }
        if d.augment_shift >= self.env.image_size {
            return Err(invalid(
                "d4pg.augment_shift",
                d.augment_shift.to_string(),
                "must be less than env.image_size",
            ));
        }
        if !(self.env.target_speed.is_finite() && self.env.target_speed > 0.0) {
            return Err(invalid(
                "env.target_speed",
                self.env.target_speed.to_string(),
                "must be a positive number of m/s",
            ));
        }
        if !(0.0..=1.0).contains(&i.alpha) {
            return Err(invalid(
                "imitation.alpha",
                i.alpha.to_string(),
                "must be in [0, 1]",
            ));
        }
        if i.discriminator_layers == 0 {
            return Err(invalid(
                "imitation.discriminator_layers",
                "0".into(),
                "must be at least 1",
            ));
        }
        if i.features == FeatureKind::Cpc && i.cpc_checkpoint.as_os_str().is_empty() {
            return Err(invalid(
                "imitation.cpc_checkpoint",
                "\"\"".into(),
                "features = \"cpc\" needs the directory `learner cpc --out` wrote",
            ));
        }
        if i.cpc_condition_k > 0 {
            if i.cpc_checkpoint.as_os_str().is_empty() {
                return Err(invalid(
                    "imitation.cpc_checkpoint",
                    "\"\"".into(),
                    "cpc_condition_k > 0 needs the directory `learner cpc --out` wrote",
                ));
            }
            if self.env.observation != Observation::Pixels {
                return Err(invalid(
                    "imitation.cpc_condition_k",
                    i.cpc_condition_k.to_string(),
                    "CPC predicts from frames: needs env.observation = \"pixels\"",
                ));
            }
        }
        if i.cpc_dim == 0 {
            return Err(invalid(
                "imitation.cpc_dim",
                "0".into(),
                "must be at least 1",
            ));
        }
        if i.goal_fraction_m == 0 {
            return Err(invalid(
                "imitation.goal_fraction_m",
                "0".into(),
                "must be at least 1",
            ));
        }
        let r = &self.replay;
        if r.capacity == 0 {
            return Err(invalid("replay.capacity", "0".into(), "must be at least 1"));
        }
        let spi = f64::from(r.samples_per_insert);
        if !(spi.is_finite() && spi > 0.0) {
            return Err(invalid(
                "replay.samples_per_insert",
                r.samples_per_insert.to_string(),
                "must be positive",
            ));
        }
        // Two frames at the worst case of the replay server's LZ4 buffer
        // (lz4_flex's bound: 1.1 n + 20 bytes).
        let n = self.observation_len() as f64;
        let two_frames_mb = 2.0 * (1.1 * n + 20.0) / (1024.0 * 1024.0);
        if !(r.frame_store_mb.is_finite()
            && (r.frame_store_mb == 0.0 || r.frame_store_mb >= two_frames_mb))
        {
            return Err(invalid(
                "replay.frame_store_mb",
                r.frame_store_mb.to_string(),
                "must be 0 (sized from the first frames) or hold at least two frames \
                 at their largest compressed size",
            ));
        }
        // The rate limiter's condition that inserting and sampling never
        // block each other (replay-server/src/rate_limiter.rs).
        let needed = (d.batch_size as f64 + spi) / 2.0;
        if f64::from(r.samples_per_insert_tolerance) < needed {
            return Err(invalid(
                "replay.samples_per_insert_tolerance",
                r.samples_per_insert_tolerance.to_string(),
                "must be at least (d4pg.batch_size + replay.samples_per_insert) / 2, \
                 or inserting and sampling can block each other",
            ));
        }
        if self.actor.param_pull_interval == 0 {
            return Err(invalid(
                "actor.param_pull_interval",
                "0".into(),
                "must be at least 1",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checks_that_used_to_fail_inside_a_process_are_refused_at_load_with_file_and_key() {
        for (toml, key) in [
            ("[d4pg]\nn_step = 300\n", "d4pg.n_step"),
            ("[d4pg]\ncritic_clip_norm = -1.0\n", "d4pg.critic_clip_norm"),
            (
                "[imitation]\ndiscriminator_clip_norm = nan\n",
                "imitation.discriminator_clip_norm",
            ),
            ("[network]\nfeature_dim = 0\n", "network.feature_dim"),
            (
                "[imitation]\nfeatures = \"cpc\"\n",
                "imitation.cpc_checkpoint",
            ),
            (
                "[network]\nconvs_per_block = 4\n",
                "network.convs_per_block",
            ),
            (
                "[imitation]\ncpc_condition_k = 2\n",
                "imitation.cpc_checkpoint",
            ),
            (
                "[env]\nobservation = \"state\"\n[imitation]\nreward = \"dense\"\ncpc_condition_k = 2\ncpc_checkpoint = \"cpc\"\n",
                "imitation.cpc_condition_k",
            ),
            ("[imitation]\ncpc_dim = 0\n", "imitation.cpc_dim"),
            (
                "[replay]\nsamples_per_insert = 0.0\n",
                "replay.samples_per_insert",
            ),
            (
                "[d4pg]\nbatch_size = 256\n[replay]\nsamples_per_insert_tolerance = 100.0\n",
                "replay.samples_per_insert_tolerance",
            ),
            // 0.01 MiB is under two 64x64 frames at LZ4's worst case.
            ("[replay]\nframe_store_mb = 0.01\n", "replay.frame_store_mb"),
            ("[replay]\nframe_store_mb = -1.0\n", "replay.frame_store_mb"),
        ] {
            let err = Config::from_toml_str(toml, Path::new("late.toml"))
                .expect_err(toml)
                .to_string();
            assert!(
                err.contains("late.toml") && err.contains(key),
                "{toml}: {err}"
            );
        }
        let err = Config::from_toml_str(
            "[replay]\nframe_codec = \"zstd\"\n",
            Path::new("codec.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("codec.toml") && err.contains("zstd") && err.contains("lz4"),
            "{err}"
        );
        // The edges that are allowed: a clip norm of 0 is "off" for both.
        let c = Config::from_toml_str(
            "[d4pg]\ncritic_clip_norm = 0.0\nn_step = 255\n[imitation]\ndiscriminator_clip_norm = 0.0\n[replay]\nframe_store_mb = 0.1\n",
            Path::new("ok.toml"),
        );
        assert!(c.is_ok(), "{c:?}");
    }

    #[test]
    fn unknown_key_is_named_with_the_file() {
        let err =
            Config::from_toml_str("[d4pg]\nbatch_sise = 3\n", Path::new("x.toml")).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("x.toml") && msg.contains("batch_sise"),
            "{msg}"
        );
    }

    #[test]
    fn state_observations_have_their_own_length_and_refuse_imitation() {
        let c = Config::from_toml_str(
            "[env]\ntask = \"walker\"\nobservation = \"state\"\n[imitation]\nreward = \"dense\"\n",
            Path::new("w.toml"),
        )
        .unwrap();
        assert_eq!(c.observation_len(), 4 * WALKER_STATE_DIM);
        assert_eq!(Config::default().observation_len(), 64 * 64 * 3);
        let err = Config::from_toml_str(
            "[env]\nobservation = \"state\"\n[imitation]\nreward = \"sparse-imitation\"\n",
            Path::new("s.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("s.toml") && err.contains("imitation.reward"),
            "{err}"
        );
        let err = Config::from_toml_str("[env]\nobservation = \"joints\"\n", Path::new("j.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("j.toml") && err.contains("joints"), "{err}");
        assert_eq!(
            c.observation_geometry(),
            (4 * WALKER_STATE_DIM as u32, 1, 1)
        );
        assert_eq!(Config::default().observation_geometry(), (64, 64, 3));
        let stack = Config::from_toml_str(
            "[env]\ntask = \"stack\"\nobservation = \"state\"\n[imitation]\nreward = \"dense\"\n",
            Path::new("st.toml"),
        )
        .unwrap();
        assert_eq!(stack.observation_len(), 4 * STACK_STATE_DIM);
        assert_eq!(
            stack.observation_geometry(),
            (4 * STACK_STATE_DIM as u32, 1, 1)
        );
        let err = Config::from_toml_str("[env]\ntarget_speed = -1.0\n", Path::new("v.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("v.toml") && err.contains("env.target_speed"),
            "{err}"
        );
        let walk =
            Config::from_toml_str("[env]\ntarget_speed = 1.0\n", Path::new("w.toml")).unwrap();
        assert_eq!(walk.env.target_speed, 1.0);
        assert_eq!(Config::default().env.target_speed, DEFAULT_TARGET_SPEED);
    }

    #[test]
    fn frame_stack_and_augment_shift_are_validated_and_size_the_observation() {
        let c = Config::from_toml_str(
            "[env]\nimage_size = 32\nframe_stack = 3\n[d4pg]\naugment_shift = 4\n",
            Path::new("k.toml"),
        )
        .unwrap();
        assert_eq!(c.frame_stack(), 3);
        assert_eq!(c.observation_len(), 32 * 32 * 3, "one frame travels");
        assert_eq!(c.stacked_observation_len(), 32 * 32 * 9);
        assert_eq!(c.stacked_observation_geometry(), (32, 32, 9));
        assert_eq!(c.d4pg.augment_shift, 4);
        let d = Config::default();
        assert_eq!((d.env.frame_stack, d.d4pg.augment_shift), (1, 0));
        assert_eq!(d.stacked_observation_len(), d.observation_len());
        assert_eq!(d.stacked_observation_geometry(), d.observation_geometry());
        for (text, file, key) in [
            ("[env]\nframe_stack = 0\n", "a.toml", "env.frame_stack"),
            ("[env]\nframe_stack = 9\n", "b.toml", "env.frame_stack"),
            (
                "[env]\nobservation = \"state\"\nframe_stack = 2\n[imitation]\nreward = \"dense\"\n",
                "c.toml",
                "env.frame_stack",
            ),
            (
                "[env]\nobservation = \"state\"\n[d4pg]\naugment_shift = 2\n[imitation]\nreward = \"dense\"\n",
                "d.toml",
                "d4pg.augment_shift",
            ),
            (
                "[d4pg]\naugment_shift = 64\n",
                "e.toml",
                "d4pg.augment_shift",
            ),
        ] {
            let err = Config::from_toml_str(text, Path::new(file))
                .unwrap_err()
                .to_string();
            assert!(err.contains(file) && err.contains(key), "{err}");
        }
    }

    #[test]
    fn invalid_value_is_named() {
        let err = Config::from_toml_str("[d4pg]\natoms = 1\n", Path::new("y.toml")).unwrap_err();
        assert!(err.to_string().contains("d4pg.atoms"), "{err}");
    }

    #[test]
    fn more_actors_than_the_services_hold_are_refused() {
        let max = crate::transport::MAX_ACTORS;
        let ok = format!("[run]\nactors = {max}\n");
        assert!(Config::from_toml_str(&ok, Path::new("a.toml")).is_ok());
        let over = format!("[run]\nactors = {}\n", max + 1);
        let err = Config::from_toml_str(&over, Path::new("a.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("run.actors") && err.contains(&(max + 1).to_string()),
            "{err}"
        );
        assert!(err.contains(&format!("at most {max}")), "{err}");
    }

    #[test]
    fn empty_file_gives_the_cpu_defaults() {
        let c = Config::from_toml_str("", Path::new("e.toml")).unwrap();
        assert_eq!(c, Config::default());
        assert_eq!(c.d4pg.atoms, 101);
    }

    #[test]
    fn image_size_must_fit_the_encoder() {
        let err =
            Config::from_toml_str("[env]\nimage_size = 36\n", Path::new("z.toml")).unwrap_err();
        assert!(err.to_string().contains("env.image_size"), "{err}");
    }
}

#[cfg(test)]
mod profile_tests {
    use super::*;

    fn load(name: &str) -> Config {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../configs")
            .join(name);
        Config::from_file(&path).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn cpu_profile_is_the_default() {
        assert_eq!(load("cpu.toml"), Config::default());
    }

    #[test]
    fn paper_profile_has_section_7_5() {
        let c = load("paper.toml");
        assert_eq!(c.env.image_size, 128);
        assert_eq!(c.network.encoder_channels, vec![64, 128, 256, 512]);
        assert_eq!(
            c.network.convs_per_block * c.network.encoder_channels.len(),
            20
        );
        assert_eq!(
            (c.d4pg.v_min, c.d4pg.v_max, c.d4pg.atoms),
            (0.0, 100.0, 101)
        );
        assert_eq!((c.d4pg.n_step, c.d4pg.batch_size), (5, 256));
        assert_eq!((c.d4pg.actor_lr, c.d4pg.critic_lr), (1e-4, 1e-4));
        assert_eq!(c.d4pg.target_update_period, 100);
        assert_eq!(c.d4pg.discount, 0.99);
        assert_eq!(c.replay.capacity, 1_000_000);
        assert_eq!(c.run.actors, 128);
        assert_eq!(c.imitation.discriminator_lr, 1e-3);
        assert_eq!(c.imitation.early_termination_beta, 0.1);
        assert_eq!(c.imitation.goal_fraction_m, 3);
        assert_eq!(c.actor.param_pull_interval, 100);
    }

    #[test]
    fn smoke_profile_loads() {
        let c = load("smoke.toml");
        assert_eq!(c.env.image_size, 32);
    }
}
