//! The learner process: library code behind the thin `learner` binary.
//!
//! - [`bench`]: `learner bench`, the timing of one full update (critic,
//!   policy, D) at a profile's batch size.
//!
//! The training loop (`learner train`) is added by the runtime.

pub mod bench;
