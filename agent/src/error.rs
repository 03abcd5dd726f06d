//! Errors of the agent crate.

use std::path::PathBuf;

/// Everything that can go wrong building, updating, saving or loading the agent.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// A configuration value the networks cannot be built from.
    #[error("config field `{field}` = {value}: {reason}")]
    Config {
        field: &'static str,
        value: String,
        reason: &'static str,
    },
    /// The math backend asked for (`learner.backend`, `NN_BACKEND`) cannot run.
    #[error("learner.backend: {0}")]
    Backend(String),
    /// An input buffer of the wrong length.
    #[error("{name}: expected {expected} elements, got {got}")]
    LengthMismatch {
        name: &'static str,
        expected: usize,
        got: usize,
    },
    /// A loss or gradient norm became NaN or infinite; nothing was updated.
    #[error("{loss} is not finite ({value}) at learner step {step}; parameters left unchanged")]
    NonFinite {
        loss: &'static str,
        value: f32,
        step: u64,
    },
    /// Parameter blob problems.
    #[error(transparent)]
    Blob(#[from] crate::blob::BlobError),
    /// Tensor file I/O.
    #[error(transparent)]
    Nn(#[from] nn::NnError),
    /// Checkpoint file I/O.
    #[error("checkpoint {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A malformed checkpoint manifest.
    #[error("checkpoint manifest {path}: {message}")]
    Manifest { path: PathBuf, message: String },
    /// `imitation.cpc_checkpoint` is missing, unreadable or does not fit the run.
    #[error("imitation.cpc_checkpoint = {path}: {reason}")]
    CpcCheckpoint { path: PathBuf, reason: String },
    /// CPC features were configured but no extractor was supplied.
    #[error(
        "imitation.features = \"cpc\" needs imitation.cpc_checkpoint (or a FeatureExtractor: Learner::with_feature_extractor)"
    )]
    MissingFeatureExtractor,
}
