//! Raw MuJoCo 2.2.2 bindings (generated, committed). Private to the crate:
//! everything outside `sim` goes through the safe wrapper in `mujoco.rs`.
mod bindings;
pub(crate) use bindings::*;
