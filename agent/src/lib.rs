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
//! - [`checkpoint`]: atomic checkpoints of the whole learner state.
//! - [`expert`]: sampling expert and goal frames from demonstrations.

pub mod acting;
pub mod blob;
pub mod checkpoint;
pub mod distributional;
mod error;
pub mod expert;
pub mod learning;
pub mod networks;
pub mod reward;

pub use acting::ActingNetworks;
pub use blob::{PARAM_BLOB_VERSION, ParamBlob};
pub use error::AgentError;
pub use expert::ExpertFrames;
pub use learning::{Batch, BatchBuffers, FeatureExtractor, Learner, UpdateMetrics};
