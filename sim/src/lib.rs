//! MuJoCo 2.2.2 simulation for the visual-imitation system.
//!
//! - [`mujoco`]: safe wrapper over the C API (model, data, Jacobians, names).
//! - [`stack`]: the Kinova Jaco block-stacking scene ([`StackEnv`]) with the
//!   paper's sparse and dense staged rewards (section 7.4).
//! - [`walker`]: the planar walker ([`WalkerEnv`]) with a run-at-target-speed
//!   reward.
//! - [`scene`]: `mjv_updateScene` to [`render::Scene`] conversion.
//! - [`expert`]: scripted demonstrators on privileged state.
//! - [`bench`]: physics, rendering and acting throughput.
//!
//! All environments implement [`Env`]; [`make_env`] builds one from the run
//! config's task.

mod ffi;

pub mod bench;
pub mod expert;
pub mod math;
pub mod mujoco;
pub mod scene;
pub mod stack;
pub mod walker;

pub use mujoco::{Data, Model, ObjKind};
pub use stack::StackEnv;
pub use walker::WalkerEnv;

use protocol::config::{EnvConfig, Task};

/// Errors from loading models, looking up names and rendering.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The installed MuJoCo is not the version the bindings were made for.
    #[error("MuJoCo version mismatch: bindings are for {expected}, library reports {found}")]
    VersionMismatch { expected: i32, found: i32 },
    /// MuJoCo could not parse or compile a model; `message` is MuJoCo's own.
    #[error("MuJoCo could not load {source_name}: {message}")]
    Load {
        source_name: String,
        message: String,
    },
    /// A path that cannot be passed to C (interior NUL byte).
    #[error("path {path:?} cannot be passed to MuJoCo")]
    InvalidPath { path: String },
    /// A named object the scene needs is missing from the model.
    #[error("model has no {kind} named {name:?}")]
    NameNotFound { kind: &'static str, name: String },
    /// A user model whose shape differs from the scene's (e.g. the walker's
    /// state needs 7 bodies and 9 degrees of freedom).
    #[error("model has {got} {what}, the {scene} needs {expected}")]
    ModelShape {
        scene: &'static str,
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// MuJoCo failed to allocate.
    #[error("MuJoCo failed to allocate {what}")]
    Allocation { what: &'static str },
    /// An output buffer of the wrong size.
    #[error("{what} buffer has {got} bytes, expected {expected}")]
    BufferSize {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// An image size the renderer cannot use.
    #[error("image size {size} is invalid (must be 8..=4096)")]
    ImageSize { size: u32 },
    /// The renderer failed.
    #[error("rendering failed: {0}")]
    Render(#[from] render::RenderError),
    /// `mujoco-testspeed` could not be run or its output not understood.
    #[error("mujoco-testspeed: {message}")]
    Testspeed { message: String },
    /// File system error, with the path.
    #[error("I/O error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

/// What one control step produced.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepResult {
    /// Sparse task reward (Jaco: 1 when stacked, else 0; walker: the
    /// velocity reward).
    pub sparse_reward: f32,
    /// Dense staged reward (Jaco: 0 / 0.125 / 0.25 / 1.0 / 1.25; walker: the
    /// velocity reward).
    pub dense_reward: f32,
    /// The evaluation success predicate in the state after the step.
    pub success: bool,
}

/// Privileged physical state, for datasets and analysis.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PhysicalState {
    /// Generalised positions (`mjData.qpos`).
    pub qpos: Vec<f64>,
    /// Generalised velocities (`mjData.qvel`).
    pub qvel: Vec<f64>,
    /// Position and quaternion (w, x, y, z) per block: orange, then pink.
    /// Empty for the walker.
    pub block_poses: Vec<[f64; 7]>,
}

/// An environment stepped at its control rate, seen through one camera.
pub trait Env {
    /// Length of the action vector.
    fn action_dim(&self) -> usize;
    /// Side of the square frame in pixels.
    fn image_size(&self) -> u32;
    /// Starts a new episode; the initial state is a function of `seed` only.
    fn reset(&mut self, seed: u64);
    /// One control step including its physics substeps. Actions are clamped
    /// to [-1, 1]; a slice shorter than [`Env::action_dim`] is padded with
    /// zeros, extra entries are ignored.
    fn step(&mut self, action: &[f32]) -> StepResult;
    /// The proprioceptive state vector (`env.observation = "state"`):
    /// exactly `protocol::config::state_dim(task)` values into `out`
    /// (panics on another length). See [`WalkerEnv`] and [`StackEnv`] for
    /// the layout.
    fn state(&self, out: &mut [f32]);
    /// The torso's forward (x) velocity in m/s, for environments that move
    /// (the walker); `None` for the others.
    fn forward_velocity(&self) -> Option<f64> {
        None
    }
    /// Renders the agent's camera into `out` (`image_size^2 * 3` RGB bytes,
    /// row 0 at the top). The renderer is created on the first call.
    fn render(&mut self, out: &mut [u8]) -> Result<(), SimError>;
    /// A copy of the physical state.
    fn physical_state(&self) -> PhysicalState;
    /// Control steps since the last reset.
    fn steps(&self) -> u32;
    /// The renderer's adapter (name, backend, device type), once a frame
    /// has been rendered.
    fn adapter_info(&self) -> Option<String> {
        None
    }
}

/// Builds the environment for a task, with the other `[env]` defaults
/// (the walker's target speed of 8 m/s).
pub fn make_env(task: Task, image_size: u32) -> Result<Box<dyn Env>, SimError> {
    make_env_from_config(&EnvConfig {
        task,
        image_size,
        ..EnvConfig::default()
    })
}

/// Builds the environment of a run config's `[env]` section: its task
/// and frame size, and the walker's `env.target_speed`.
pub fn make_env_from_config(env: &EnvConfig) -> Result<Box<dyn Env>, SimError> {
    Ok(match env.task {
        Task::Stack => Box::new(StackEnv::new(env.image_size)?),
        Task::Walker => {
            let mut w = WalkerEnv::new(env.image_size)?;
            w.set_target_speed(env.target_speed);
            Box::new(w)
        }
    })
}

/// Checks the length of a state buffer (a programming error, so a panic).
pub(crate) fn check_state_len(task: Task, out: &[f32]) {
    let expected = protocol::config::state_dim(task);
    assert_eq!(
        out.len(),
        expected,
        "{task:?} state: buffer of {} values, expected {expected}",
        out.len()
    );
}

/// Checks an image size before anything is allocated for it.
pub(crate) fn check_image_size(size: u32) -> Result<(), SimError> {
    if (8..=4096).contains(&size) {
        Ok(())
    } else {
        Err(SimError::ImageSize { size })
    }
}
