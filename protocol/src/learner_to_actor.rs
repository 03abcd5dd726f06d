//! Learner → actors: the newest parameter blob.
//!
//! The `[u8]` payload (8-byte aligned, so an `f32` blob can be cast with
//! bytemuck) is whatever the learner serialises; `layout_version` names its
//! format so that an actor built for another network refuses it. The
//! service keeps only the newest blob (buffer 1, history 1, overwriting):
//! an actor that joins late still gets the current parameters at once.

use iceoryx2::prelude::ZeroCopySend;

/// The user header of a parameter message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("vima::ParamsHeader")]
#[repr(C)]
pub struct ParamsHeader {
    /// [`crate::PROTOCOL_VERSION`] of the learner; filled by the link.
    pub protocol_version: u32,
    /// Format of the blob (chosen by the learner's serialiser).
    pub layout_version: u32,
    /// Monotonic parameter version (1 = first publication).
    pub param_version: u64,
    /// Learner step at which the parameters were taken.
    pub learner_step: u64,
    /// Used bytes of the payload.
    pub blob_len: u64,
    /// Identifies the learner process that published (set by the link): a
    /// learner restarted from an older checkpoint publishes versions lower
    /// than its dead predecessor's, and actors take them because this
    /// changed.
    pub learner_incarnation: u64,
}

impl Default for ParamsHeader {
    fn default() -> Self {
        Self {
            protocol_version: crate::PROTOCOL_VERSION,
            layout_version: 0,
            param_version: 0,
            learner_step: 0,
            blob_len: 0,
            learner_incarnation: 0,
        }
    }
}
