//! The one place that wires the three processes from a config, the role
//! Acme's builder plays: the replay server ([`replay_server::ReplayProcess`]),
//! an actor ([`actor::run::Actor`]) and the learner
//! ([`learner::train::LearnerProcess`]), each its production step function
//! over its production link.
//!
//! - [`lockstep`]: the `lockstep` binary, all three in one process on
//!   iceoryx2's process-local service, in a fixed order, reproducible from
//!   a seed.
//!
//! The distributed run (`launch/local.sh`) starts the same three as
//! processes of their own (`replay-server serve`, `actor run`,
//! `learner train`), over iceoryx2's inter-process service. Those crates do
//! not depend on one another; only this one depends on all three.

pub mod lockstep;
