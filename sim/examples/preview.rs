//! Writes the agent's view of a scene to a PNG.
//!
//! `preview <stack|walker> <seed> <size> <out.png> [steps_of_expert]`
use std::io::BufWriter;

use sim::expert::{Demonstrator, ScriptedExpert};
use sim::{Env, StackEnv, WalkerEnv};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let task = a.get(1).map(String::as_str).unwrap_or("stack");
    let seed: u64 = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(0);
    let size: u32 = a.get(3).and_then(|s| s.parse().ok()).unwrap_or(128);
    let out = a.get(4).cloned().unwrap_or_else(|| "preview.png".into());
    let steps: u32 = a.get(5).and_then(|s| s.parse().ok()).unwrap_or(0);
    let mut frame = vec![0u8; (size * size * 3) as usize];
    if task == "walker" {
        let mut env = WalkerEnv::new(size).expect("walker");
        env.reset(seed);
        for t in 0..steps {
            env.step(&[0.5 * (t as f32 * 0.2).sin(); 6]);
        }
        env.render(&mut frame).expect("render");
    } else {
        let mut env = StackEnv::new(size).expect("stack");
        env.reset(seed);
        let mut expert = ScriptedExpert::new(Demonstrator::Primary, seed);
        for _ in 0..steps {
            let act = expert.act(&env);
            env.step(&act);
        }
        env.render(&mut frame).expect("render");
        eprintln!("adapter: {}", env.adapter_info().unwrap_or_default());
    }
    let file = std::fs::File::create(&out).expect("create png");
    let mut enc = png::Encoder::new(BufWriter::new(file), size, size);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .expect("png header")
        .write_image_data(&frame)
        .expect("png data");
}
