//! The learner process: library code behind the thin `learner` binary.
//!
//! - [`bench`]: `learner bench`, the timing of one full update (critic,
//!   policy, D) at a profile's batch size.
//! - [`train`]: `learner train`, the learner process of a distributed run
//!   (batches from the replay server, updates, priorities, parameter
//!   broadcast, checkpoints, metrics), plus the small tools the launch
//!   scripts call (`config-get`, `config-set`, `cleanup`, `summarize`, `status`).
//! - [`bc`]: `learner bc`, behaviour cloning on the demonstrations' frames
//!   and actions (the baseline), written as a policy-only checkpoint.

pub mod bc;
pub mod bench;
pub mod cpc;
mod demo_windows;
pub mod train;
