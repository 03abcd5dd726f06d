//! Learner → replay server: new priorities for the items of a batch, and
//! credits (how many more batches the learner wants).
//!
//! The payload is a slice of [`PriorityEntry`]; the learner sends one
//! message per consumed batch with `credits = 1`, and one message with no
//! entries and `credits = prefetch` when it starts. The replay server never
//! has more than the granted number of batches in flight, so a slow learner
//! is never flooded and a dead one is not fed.

use iceoryx2::prelude::ZeroCopySend;

/// The user header of a priority-update message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("vima::PriorityHeader")]
#[repr(C)]
pub struct PriorityHeader {
    /// [`crate::PROTOCOL_VERSION`] of the learner; filled by the link.
    pub protocol_version: u32,
    /// More batches the learner asks for.
    pub credits: u32,
    /// The batch these priorities belong to (`BatchHeader::batch_seq`).
    pub batch_seq: u64,
    /// Learner steps so far (for the replay server's log).
    pub learner_step: u64,
}

impl Default for PriorityHeader {
    fn default() -> Self {
        Self {
            protocol_version: crate::PROTOCOL_VERSION,
            credits: 0,
            batch_seq: 0,
            learner_step: 0,
        }
    }
}

/// One new priority (`|TD error|` or the per-item critic loss; the replay
/// server applies `(priority + 1e-6)^priority_exponent`).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("vima::PriorityEntry")]
#[repr(C)]
pub struct PriorityEntry {
    /// The key from the batch (`BatchView::keys`).
    pub key: u64,
    pub priority: f32,
    pub reserved: u32,
}
