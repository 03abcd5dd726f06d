//! Prints `sim::bench::run` figures as one JSON line.
//!
//! `bench [stack|walker] [image_size] [seconds_per_figure]`
use protocol::config::Task;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let task = match a.get(1).map(String::as_str) {
        Some("walker") => Task::Walker,
        _ => Task::Stack,
    };
    let size: u32 = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(128);
    let secs: f64 = a.get(3).and_then(|s| s.parse().ok()).unwrap_or(3.0);
    let figures = sim::bench::run(task, size, secs).expect("bench");
    println!("{}", serde_json::to_string(&figures).expect("json"));
}
