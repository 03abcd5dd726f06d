//! Scratch: finds joint angles putting the hand at a point, pointing down.
use sim::expert::place_hand;
use sim::{Env, StackEnv};
fn main() {
    let mut env = StackEnv::new(64).unwrap();
    env.reset(0);
    let args: Vec<f64> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    let t = [args[0], args[1], args[2]];
    let err = place_hand(&mut env, t, 0.0, 300);
    println!(
        "err {err:.4} q {:?}",
        env.arm_qpos()
            .iter()
            .map(|v| (v * 1000.0).round() / 1000.0)
            .collect::<Vec<_>>()
    );
}
