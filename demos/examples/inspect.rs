//! Prints what a demonstration file holds and how fast its frames load.
//!
//! `cargo run --release -p demos --example inspect -- FILE.mcap`

use std::time::Instant;

fn main() {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: inspect FILE.mcap");
        std::process::exit(2);
    };
    let start = Instant::now();
    let reader = match demos::DemoReader::open(&path) {
        Ok(reader) => reader,
        Err(error) => {
            eprintln!("inspect: {error}");
            std::process::exit(1);
        }
    };
    let open_s = start.elapsed().as_secs_f64();
    let info = reader.info();
    println!(
        "{path}: task {}, {}x{} frames, action_dim {}, {} episodes, {} frames",
        info.task,
        info.width,
        info.height,
        info.action_dim,
        reader.episodes().len(),
        reader.frame_count()
    );
    if let Some(recovery) = reader.recovery() {
        println!(
            "incomplete file: stopped at byte {} ({}), {} frames dropped",
            recovery.offset, recovery.reason, recovery.frames_dropped
        );
    }
    for record in reader.episodes() {
        println!(
            "  episode {:>4}  {:<10}  seed {:>6}  length {:>4}  success {}",
            record.index, record.split, record.seed, record.length, record.success
        );
    }
    let start = Instant::now();
    let frames = match reader.load_all_frames() {
        Ok(frames) => frames,
        Err(error) => {
            eprintln!("inspect: {error}");
            std::process::exit(1);
        }
    };
    let load_s = start.elapsed().as_secs_f64();
    let bytes: usize = frames.iter().map(|f| f.data.len()).sum();
    let file_bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    println!(
        "{{\"open_s\":{open_s:.4},\"load_all_frames_s\":{load_s:.4},\"frames_per_s\":{:.0},\
         \"raw_mb\":{:.1},\"file_mb\":{:.1}}}",
        reader.frame_count() as f64 / load_s.max(1e-9),
        bytes as f64 / 1e6,
        file_bytes as f64 / 1e6
    );
}
