//! Cross-process integration tests: the real `actor`, `replay-server` and
//! `learner` binaries and `launch/local.sh`, on `configs/smoke.toml` with a
//! small demonstrations file recorded once per test run, over real iceoryx2
//! shared memory. Every wait is bounded; no test asserts a duration.

mod bad_input;
mod bc;
mod cpc;
mod experiment;
mod faults;
mod lockstep;
mod runs;
mod walker;
