//! Integration tests of the nn crate: gradient checks for every layer and
//! loss, exact small cases, optimiser semantics, I/O, no steady-state allocation.

mod fixture;
mod gradients;
mod io;
mod memory;
mod optim;
