//! Prints the converted scene (shape, size, pos) of the walker and Jaco.
use sim::{Env, StackEnv, WalkerEnv};
fn main() {
    let mut w = WalkerEnv::new(64).unwrap();
    w.reset(0);
    let _ = w.physical_state();
    let mut s = StackEnv::new(64).unwrap();
    for g in s.build_scene().geoms.iter().take(12) {
        println!("{:?} size {:?} pos {:?}", g.shape, g.size, g.pos);
    }
}
