//! Replay server → anyone (launcher, learner, tools): its counters,
//! published once per stats interval (history 1, so a late reader gets the
//! newest at once), and written as JSON at exit.

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

/// Counters of a replay server. `transitions_received` counts every message
/// taken from shared memory; each is either stored or dropped with a reason:
/// `transitions_received = transitions_stored + dropped_protocol +
/// dropped_malformed + dropped_evaluation`. Messages that never arrived are
/// visible as per-actor sequence gaps (`transitions_lost_in_transit`).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize)]
#[type_name("vima::ReplayStats")]
#[repr(C)]
pub struct ReplayStats {
    pub protocol_version: u32,
    /// 1 while the rate limiter blocks inserts, else 0.
    pub insert_blocked_now: u32,
    pub transitions_received: u64,
    pub transitions_stored: u64,
    /// Header protocol version differs from the server's.
    pub dropped_protocol: u64,
    /// Frame length or geometry does not match the config.
    pub dropped_malformed: u64,
    /// Evaluation-actor messages (not training data).
    pub dropped_evaluation: u64,
    /// Sequence gaps: messages an actor sent that never arrived (gave up
    /// under backpressure, or lost with a killed process).
    pub transitions_lost_in_transit: u64,
    /// Stored frames overwritten by newer ones (ring buffer at capacity).
    pub frames_evicted: u64,
    /// N-step items made sampleable.
    pub items_inserted: u64,
    /// Items removed by eviction.
    pub items_evicted: u64,
    /// Items that could never be completed (chain broken by a gap, an
    /// actor restart, or the start frame evicted before completion).
    pub items_abandoned: u64,
    /// Items currently sampleable.
    pub items_in_table: u64,
    /// Frames currently stored.
    pub frames_in_store: u64,
    /// Bytes of compressed frames currently stored.
    pub frame_bytes_stored: u64,
    pub batches_sampled: u64,
    /// Batches sent while no learner was connected (rolled back).
    pub batches_undelivered: u64,
    pub items_sampled: u64,
    pub priority_updates: u64,
    /// Priority updates for items already evicted.
    pub priority_updates_stale: u64,
    /// Times the server found inserts blocked by the rate limiter.
    pub insert_blocked_events: u64,
    /// Times a batch was wanted (credit available) but sampling was blocked.
    pub sample_blocked_events: u64,
    /// Milliseconds spent with inserts blocked.
    pub insert_blocked_ms: u64,
    /// Milliseconds with a credit outstanding but sampling blocked.
    pub sample_blocked_ms: u64,
    /// Credits granted by the learner and not yet used.
    pub credits_outstanding: u64,
    /// Distinct actor incarnations seen (restarts show up here).
    pub actor_incarnations: u64,
    /// Seconds since the server started.
    pub uptime_s: f64,
}
