//! The files of a policy-only checkpoint: written by `actor export-policy`
//! and `learner bc`, read by `actor eval` (`actor::policy::load`).
//!
//! ```text
//! DIR/policy.blob   the policy's parameter blob (crate::blob layout, version
//!                   PARAM_BLOB_VERSION; its param_version is the learner step)
//! DIR/policy.json   PolicyManifest: format, learner step, source, config
//! ```
//!
//! The format lives here, beside the blob layout, so that the processes
//! that write policies need not depend on the actor.

use protocol::config::Config;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The blob file of a policy-only checkpoint.
pub const POLICY_BLOB: &str = "policy.blob";
/// The manifest of a policy-only checkpoint.
pub const POLICY_MANIFEST: &str = "policy.json";
/// [`PolicyManifest::format`] this build writes.
pub const POLICY_FORMAT: u32 = 1;

/// `policy.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyManifest {
    /// [`POLICY_FORMAT`].
    pub format: u32,
    /// Learner steps of the parameters.
    pub learner_step: u64,
    /// [`crate::PARAM_BLOB_VERSION`] of `policy.blob`.
    pub blob_layout_version: u32,
    /// The learner checkpoint (or, for behaviour cloning, the config) it
    /// was written from.
    pub exported_from: PathBuf,
    /// The config the learner was built from.
    pub config: Config,
}
