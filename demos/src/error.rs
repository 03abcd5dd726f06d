use std::path::PathBuf;

/// Errors of writing and reading demonstration datasets. Every variant names
/// the file.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error("demonstration file {path} not found")]
    NotFound { path: PathBuf },

    #[error("I/O error on demonstration file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path} is not an MCAP file (its first bytes are not the MCAP magic)")]
    NotMcap { path: PathBuf },

    #[error(
        "{path} is truncated at byte {offset} ({reason}) and holds no complete episode \
         ({frames_dropped} frames of an unfinished episode were dropped)"
    )]
    Truncated {
        path: PathBuf,
        offset: u64,
        reason: String,
        frames_dropped: usize,
    },

    #[error("{path} is corrupt at byte {offset}: {reason}")]
    Corrupt {
        path: PathBuf,
        offset: u64,
        reason: String,
    },

    #[error("{path} has no `{topic}` channel: it holds no demonstration frames")]
    NoFrameChannel { path: PathBuf, topic: &'static str },

    #[error("{path} has no `{name}` metadata record: it was not written by the demos crate")]
    MissingDatasetInfo { path: PathBuf, name: &'static str },

    #[error("{path}: dataset metadata key `{key}` is {value:?}: {reason}")]
    BadDatasetInfo {
        path: PathBuf,
        key: &'static str,
        value: String,
        reason: &'static str,
    },

    #[error(
        "{path}: frame {step} of episode #{episode_ordinal} in the file is {got}, \
         expected {expected} (the dataset's frame size)"
    )]
    FrameSizeMismatch {
        path: PathBuf,
        episode_ordinal: usize,
        step: usize,
        expected: String,
        got: String,
    },

    #[error("{path} has no episode with index {episode}")]
    EpisodeNotFound { path: PathBuf, episode: u32 },

    #[error("MCAP error writing {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },

    #[error("{path}: `{field}` has length {got}, expected {expected}")]
    LengthMismatch {
        path: PathBuf,
        field: &'static str,
        expected: usize,
        got: usize,
    },

    #[error("{path}: {call} called {state}")]
    Sequence {
        path: PathBuf,
        call: &'static str,
        state: String,
    },

    #[error("{path}: episode index {index} was already written")]
    DuplicateEpisode { path: PathBuf, index: u32 },
}
