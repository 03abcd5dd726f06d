//! Everything two processes of a run must agree on.
//!
//! - [`config`]: the TOML run configuration every process reads (serde,
//!   unknown keys rejected, errors naming the file and the key).
//! - Payload types, one module per direction: [`actor_to_replay`],
//!   [`replay_to_learner`], [`learner_to_replay`], [`learner_to_actor`],
//!   and [`replay_stats`] (replay → launcher / anyone). All are `#[repr(C)]`
//!   iceoryx2 `ZeroCopySend` headers; bulk data (frames, batches, parameter
//!   blobs) are `[u8]` slice payloads written in place into the loaned
//!   shared-memory sample, never serialised and copied.
//! - [`transport`]: each process's side of a run (`ActorLink`,
//!   `ReplayLink`, `LearnerLink`, `ReplayStatsReader`), generic over the
//!   iceoryx2 service kind (`ipc::Service` between processes,
//!   `local::Service` inside one process for tests).
//!
//! # Services of a run
//!
//! Every service is named `<run_id>/<channel>` (two runs with different ids
//! never see each other's data) and carries the attribute
//! `vima.protocol_version = PROTOCOL_VERSION`. A process opening a service
//! created by another version fails with
//! [`transport::TransportError::VersionMismatch`], naming both versions.
//!
//! | service | pattern | publishers → subscribers | payload | queue |
//! |---|---|---|---|---|
//! | `actor_to_replay` | pub-sub | actors (≤ 2 (`run.actors` + 1) + 8) → replay | `[u8]` frame + `TransitionHeader` | 32 per actor, no overflow: a full queue makes the actor's send wait up to its insert timeout (how the replay rate limiter throttles actors), then drop |
//! | `replay_to_learner` | pub-sub | replay → learner | `[u8]` batch + `BatchHeader` | 2 (credit-bounded) |
//! | `learner_to_replay` | pub-sub | learner → replay | `[PriorityEntry]` + `PriorityHeader` | 16 |
//! | `learner_to_actor` | pub-sub | learner → actors | `[u8]` blob + `ParamsHeader` | 1, history 1, overwrite: only the newest matters |
//! | `replay_stats` | pub-sub | replay → any | `ReplayStats` | 1, history 1 |
//! | `replay_wake` | event | actors, learner → replay | | |
//! | `learner_wake` | event | replay → learner | | |
//!
//! Limits: whichever process creates a service sizes it from its config's
//! `run.actors` ([`transport::size_services_for`]; at most
//! [`transport::MAX_ACTORS`]): ports for every actor and the evaluator,
//! twice (a restarted actor beside its dead incarnation until that is
//! cleaned), plus 8 for tools; the other processes open it as it is. An
//! actor whose id lies outside `run.actors` is refused at start.
//!
//! Sizes in shared memory: an actor's segment holds
//! `frame_bytes x (2 x (32 + 2) + 2)` (3.4 MB at 128x128); the batch
//! publisher 4 batches; the parameter publisher 6 blobs (preallocation
//! overridden, since queues overwrite and actors release blobs at once).
//!
//! # Using the links
//!
//! ```text
//! // actor (one per process)
//! let mut link = ActorLink::<ipc::Service>::open(&run_id, actor_id, (64, 64, 3), Duration::from_secs(5))?;
//! let mut t = link.loan()?;                  // frame lives in shared memory
//! env.render(t.frame_mut())?;                // written once, in place
//! *t.header_mut() = TransitionHeader { step, flags, action, sparse_reward, .. *t.header_mut() };
//! link.publish(t)?;                          // -> Delivery::{Delivered, NoReceiver, Backpressure}
//! if step % 100 == 0 { if let Some(p) = link.latest_params()? { policy.load(p.blob()) } }
//!
//! // learner
//! let link = LearnerLink::<ipc::Service>::open(&run_id, batch_size, param_bytes)?;
//! link.request_batches(MAX_BATCH_CREDITS as u32, 0)?;
//! let batch = link.recv_batch(Duration::from_millis(100))?;  // None on timeout
//! let view = batch.view()?;                   // keys, weights, frames, rewards ...
//! link.send_priorities(view.header.batch_seq, &entries, 1, step)?;  // + one credit
//! let mut p = link.loan_params(len)?; p.blob_mut().copy_from_slice(..); link.publish_params(p, version, layout, step)?;
//! ```
//!
//! The replay side is driven by the `replay-server` crate. Every link
//! latches SIGINT/SIGTERM through iceoryx2's handler
//! (`termination_requested()`); a process that opens a link should poll it.
//! Start each process with [`transport::cleanup_stale`] to remove the
//! shared memory of dead processes of the same run id.
//!
//! This crate sits at the bottom of the workspace and depends on no other
//! crate of ours.

pub mod actor_to_replay;
pub mod config;
pub mod learner_to_actor;
pub mod learner_to_replay;
pub mod replay_stats;
pub mod replay_to_learner;
pub mod transport;
mod wire;

pub use config::{Config, ConfigError};

/// Version of every payload type and service setting in this crate. Bump it
/// on any change a process of the old version would misread.
pub const PROTOCOL_VERSION: u32 = 3;
