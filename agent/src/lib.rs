//! The paper's networks and losses: the shared residual encoder, the policy
//! and distributional critic, the D4PG learning step, the minimal adversary
//! `D(s) = sigmoid(w . phi(s) + b)` and the goal discriminator, the reward
//! mixing of Eq. 5 / Eq. 6, the versioned parameter blob for actors, and
//! checkpoints.
//!
//! - [`distributional`]: the support, N-step returns, the categorical projection.
//! - [`reward`]: Eq. 5 / Eq. 6 per step.
//! - [`networks`]: encoder, MLP heads, discriminator heads (layouts documented there).
//! - [`learning`]: [`Learner`] and its [`Learner::update`] (the order of one update is documented there).
//! - [`acting`]: [`ActingNetworks`] for the actor process.
//! - [`blob`]: the parameter blob layout ([`PARAM_BLOB_VERSION`]).
//! - [`policy_file`]: the files of a policy-only checkpoint.
//! - [`checkpoint`]: atomic checkpoints of the whole learner state.
//! - [`expert`]: sampling expert and goal frames from demonstrations.
//! - [`frame_stack`]: [`FrameStacker`], the actor's stacked observation
//!   (`env.frame_stack`), and the stacking rule shared with the expert frames.
//! - [`augment`]: DrQ's random shift of the learner's observations
//!   (`d4pg.augment_shift`).
//!
//! # Using it
//!
//! ```text
//! learner:  let mut l = Learner::new(&config)?;               // or Learner::restore(dir) after new
//!           let m = l.update(&batch, &expert_frames, &goal_frames)?;   // UpdateMetrics
//!           send(l.priorities());  l.write_blob(loaned_slice)?;  l.save_checkpoint(dir)?;
//! actor:    let mut p = ActingNetworks::from_blob(blob, &config)?;
//!           let mut stack = FrameStacker::new(&config);
//!           let obs = if t == 0 { stack.reset(frame)? } else { stack.push(frame)? };
//!           let a = p.act(obs)?;  let d = p.discriminator_score(obs)?;  p.load(newer_blob)?;
//! ```
//!
//! # Tests and fixtures
//!
//! `cargo test --release -p agent` runs the unit tests (projection, N-step
//! returns, reward mixing, blob) and `tests/learning.rs` (gradient checks of
//! the full critic, policy and discriminator losses; one full update matched
//! against PyTorch; D on a separable toy set; D_goal; checkpoint restore;
//! the NaN stop; the acting blob; no allocation in a steady-state update).
//! The PyTorch fixture is regenerated with
//! `cargo run --release -p agent --example export_update_fixture` then
//! `python learner/pytorch/make_update_fixture.py`.

pub mod acting;
pub mod augment;
pub mod bc;
pub mod blob;
pub mod checkpoint;
pub mod cpc;
pub mod distributional;
mod error;
pub mod expert;
pub mod frame_stack;
pub mod learning;
pub mod networks;
pub mod policy_file;
pub mod reward;

pub use acting::ActingNetworks;
pub use blob::{PARAM_BLOB_VERSION, ParamBlob};
pub use error::AgentError;
pub use expert::ExpertFrames;
pub use frame_stack::FrameStacker;
pub use learning::{Batch, BatchBuffers, FeatureExtractor, Learner, PhaseTimes, UpdateMetrics};

/// Sets the process's math backend from `learner.backend` and
/// `learner.precision` (`NN_BACKEND` / `NN_PRECISION` override them) and
/// the thread count (`learner.threads` for the learner, 1 for an actor),
/// and returns what was chosen for the log.
pub fn select_backend(
    config: &protocol::Config,
    threads: usize,
) -> Result<nn::BackendChoice, AgentError> {
    use protocol::config::{BackendKind, PrecisionKind};
    nn::set_threads(threads.max(1));
    let request = match config.learner.backend {
        BackendKind::Auto => nn::BackendRequest::Auto,
        BackendKind::Faer => nn::BackendRequest::Faer,
        BackendKind::Onednn => nn::BackendRequest::OneDnn,
    };
    let precision = match config.learner.precision {
        PrecisionKind::Bf16 => nn::Precision::Bf16,
        PrecisionKind::F32 => nn::Precision::F32,
    };
    nn::select_backend(request, precision).map_err(AgentError::Backend)
}
