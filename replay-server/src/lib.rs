//! The replay server: prioritized N-step replay over frames stored once,
//! a Reverb-style rate limiter, and the process loop that serves batches
//! into the learner's shared memory.
//!
//! - [`sum_tree`]: proportional sampling in O(log n).
//! - [`rate_limiter`]: samples-per-insert with tolerance (Reverb's
//!   `SampleToInsertRatio`).
//! - [`table`]: the frame store, N-step assembly, eviction, sampling into a
//!   batch payload, priority updates (`ReplayTable::insert` +
//!   `sample_batch` without a transport: the bench and the table's tests).
//! - [`server`]: the process: `ReplayProcess::poll` is one round of its
//!   loop (the binary's `run::<ipc::Service>(config, run_id, options)`,
//!   and the `lockstep` binary of crate `runtime` on `local::Service`).
//! - [`bench`]: `replay-server bench`.

pub mod bench;
pub mod rate_limiter;
pub mod server;
pub mod sum_tree;
pub mod table;

pub use rate_limiter::RateLimiter;
pub use server::{
    FinalStats, Progress, ReplayProcess, ReplayServer, ServerError, ServerOptions, run,
};
pub use table::{FrameCodec, InsertOutcome, ReplayTable, Sequencer, TableConfig, TableError};
