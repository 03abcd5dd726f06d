//! Prints `sim::bench::run` figures as one JSON line, plus the number of heap
//! allocations in steady state: `Env::step` with the expert's `act` and the
//! scene conversion, and `Env::render` (the renderer's share).
//!
//! `bench [stack|walker] [image_size] [seconds_per_figure]`
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use protocol::config::Task;
use sim::Env;
use sim::expert::{Demonstrator, ScriptedExpert};

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let task = match a.get(1).map(String::as_str) {
        Some("walker") => Task::Walker,
        _ => Task::Stack,
    };
    let size: u32 = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(128);
    let secs: f64 = a.get(3).and_then(|s| s.parse().ok()).unwrap_or(3.0);
    let figures = sim::bench::run(task, size, secs).expect("bench");

    // Steady-state allocations over 200 expert-driven steps with frames.
    let mut frame = vec![0u8; (size * size * 3) as usize];
    let steps = 200u64;
    let (sim_allocations, render_allocations) = if task == Task::Stack {
        let mut env = sim::StackEnv::new(size).expect("scene");
        env.reset(1);
        let mut expert = ScriptedExpert::new(Demonstrator::Primary, 1);
        for _ in 0..5 {
            let act = expert.act(&env);
            env.step(&act);
            env.render(&mut frame).expect("render");
        }
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        for _ in 0..steps {
            let act = expert.act(&env);
            env.step(&act);
        }
        let physics = ALLOCATIONS.load(Ordering::Relaxed) - before;
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        for _ in 0..steps {
            env.build_scene();
        }
        let scene = ALLOCATIONS.load(Ordering::Relaxed) - before;
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        for _ in 0..steps {
            env.render(&mut frame).expect("render");
        }
        let render = ALLOCATIONS.load(Ordering::Relaxed) - before;
        (physics + scene, render)
    } else {
        let mut env = sim::WalkerEnv::new(size).expect("scene");
        env.reset(1);
        env.step(&[0.1; 6]);
        env.render(&mut frame).expect("render");
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        for _ in 0..steps {
            env.step(&[0.1; 6]);
        }
        let physics = ALLOCATIONS.load(Ordering::Relaxed) - before;
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        for _ in 0..steps {
            env.render(&mut frame).expect("render");
        }
        (physics, ALLOCATIONS.load(Ordering::Relaxed) - before)
    };
    let mut json = serde_json::to_value(&figures).expect("json");
    // Env::step (+ expert act, + scene conversion for the stack task) and
    // Env::render (which includes the scene conversion) per call.
    json["sim_allocations_per_step"] = serde_json::json!(sim_allocations as f64 / steps as f64);
    json["render_allocations_per_frame"] =
        serde_json::json!(render_allocations as f64 / steps as f64);
    println!("{json}");
}
