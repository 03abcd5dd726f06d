//! Demonstration datasets in MCAP.
//!
//! A dataset is one MCAP file (zstd chunks) that the official `mcap` tools
//! and Foxglove open as they are. Its channels:
//!
//! | topic | schema (encoding) | one message per |
//! |---|---|---|
//! | `/camera/rgb` | `foxglove.RawImage` (protobuf), `rgb8`, `step = 3 * width` | step: the agent's camera |
//! | `/action` | `demos.Action` (JSON) | step: the expert's command |
//! | `/physics` | `demos.Physics` (JSON) | step: qpos, qvel, block poses |
//! | `/reward` | `demos.Reward` (JSON) | step: sparse and dense reward |
//! | `/episode` | `demos.Episode` (JSON) | episode, written at its end |
//!
//! The dataset header ([`DatasetInfo`]) is an MCAP metadata record named
//! [`DATASET_METADATA`]. Log times: step `t` of an episode that starts at
//! `t0` is logged at `t0 + t * 50 ms` ([`STEP_PERIOD_NS`]); the episode record
//! at `t0 + length * 50 ms`; the next episode starts [`EPISODE_GAP_NS`] later.
//! So episodes occupy disjoint time ranges, and Foxglove plays them back at
//! the 20 Hz control rate.
//!
//! Crash safety: [`DemoWriter::end_episode`] closes the current chunk and
//! flushes it to the operating system, so a recording killed mid-way leaves a
//! file (without summary or footer) that [`DemoReader::open`] still reads up
//! to its last complete episode.
//!
//! The observation the agent learns from is the frame channel only; actions,
//! physical state and rewards are for analysis and baselines
//! ([`DemoReader::load_steps`]).

mod error;
pub mod protobuf;
mod reader;
mod writer;

pub use error::DemoError;
pub use reader::{DemoReader, EpisodeSteps, Frames, Recovery};
pub use writer::DemoWriter;

use serde::{Deserialize, Serialize};

/// Topic of the agent's camera frames.
pub const FRAME_TOPIC: &str = "/camera/rgb";
/// Topic of the per-step actions.
pub const ACTION_TOPIC: &str = "/action";
/// Topic of the per-step physical state.
pub const PHYSICS_TOPIC: &str = "/physics";
/// Topic of the per-step rewards.
pub const REWARD_TOPIC: &str = "/reward";
/// Topic of the per-episode records.
pub const EPISODE_TOPIC: &str = "/episode";
/// Name of the MCAP metadata record that holds the [`DatasetInfo`].
pub const DATASET_METADATA: &str = "demos.dataset";
/// Dataset format written in the metadata record; the reader refuses others.
pub const FORMAT_VERSION: &str = "1";
/// Log-time spacing of steps: one 20 Hz control step.
pub const STEP_PERIOD_NS: u64 = 50_000_000;
/// Log-time gap between the end of one episode and the start of the next.
pub const EPISODE_GAP_NS: u64 = 1_000_000_000;
/// `frame_id` of every frame: the agent's camera.
pub const CAMERA_FRAME_ID: &str = "agent_camera";

/// Who produced a dataset, in the paper's terms (section 4.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Split {
    /// The primary expert: the demonstrations the agent imitates.
    Train,
    /// A second expert with a different style, held out for validation.
    Validation,
    /// A non-expert: negatives for evaluating the discriminator.
    NonExpert,
}

impl Split {
    /// Every split, in a fixed order.
    pub const ALL: [Split; 3] = [Split::Train, Split::Validation, Split::NonExpert];

    /// The name used on the command line and in files.
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Validation => "validation",
            Split::NonExpert => "non-expert",
        }
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

/// A string that names no [`Split`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown split `{given}` (expected train, validation or non-expert)")]
pub struct UnknownSplit {
    pub given: String,
}

impl std::str::FromStr for Split {
    type Err = UnknownSplit;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Split::ALL
            .into_iter()
            .find(|split| split.as_str() == s)
            .ok_or_else(|| UnknownSplit {
                given: s.to_string(),
            })
    }
}

/// What every episode of a dataset shares.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetInfo {
    /// The task name (`stack`, `walker`).
    pub task: String,
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// Length of every action.
    pub action_dim: u32,
}

impl DatasetInfo {
    /// Bytes of one RGB frame.
    pub fn frame_bytes(&self) -> usize {
        self.width as usize * self.height as usize * 3
    }
}

/// One complete episode of a dataset, as written at its end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The recorder's episode number (`actor record-demos` numbers 0..N).
    pub index: u32,
    pub split: Split,
    /// The environment seed of this episode.
    pub seed: u64,
    /// Steps (and frames) in the episode.
    pub length: u32,
    /// Whether the task was solved.
    pub success: bool,
}

/// One step handed to [`DemoWriter::write_step`]: the frame observed, the
/// action taken in it, the physical state and the rewards.
#[derive(Debug, Clone, Copy)]
pub struct DemoStep<'a> {
    /// RGB u8, `height * width * 3`, row 0 at the top.
    pub frame: &'a [u8],
    /// `action_dim` values.
    pub action: &'a [f32],
    pub qpos: &'a [f64],
    pub qvel: &'a [f64],
    /// Position and quaternion (w, x, y, z) per block; empty for walker.
    pub block_poses: &'a [[f64; 7]],
    pub sparse_reward: f32,
    pub dense_reward: f32,
}
