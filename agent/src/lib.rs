//! The paper's networks and losses: the shared residual encoder, the policy
//! and distributional critic, the D4PG learning step, the minimal adversary
//! `D(s) = sigmoid(w . phi(s) + b)` and the goal discriminator, the reward
//! mixing of Eq. 5 / Eq. 6, the versioned parameter blob for actors, and
//! checkpoints.

pub mod blob;
pub mod distributional;
pub mod reward;

pub use blob::{PARAM_BLOB_VERSION, ParamBlob};
