//! Integration tests of the nn crate: gradient checks for every layer and
//! loss, exact small cases, optimiser semantics, I/O, no steady-state allocation.

mod fixture;
mod gradients;
mod infer;
mod io;
mod kernels;
mod memory;
mod optim;

/// Runs `f` with `nn::set_threads(threads)`, one such test at a time (the
/// setting is global to the process), then restores 1 thread.
pub fn with_threads<R>(threads: usize, f: impl FnOnce() -> R) -> R {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    nn::set_threads(threads);
    let out = f();
    nn::set_threads(1);
    out
}
