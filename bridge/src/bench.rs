//! `bridge bench`: transitions per second and one-way latency across the
//! bridge against the local path, at 64x64 and 128x128, and a parameter
//! broadcast of 50 MB to a remote host against a local actor, measured in
//! the same run (issue 12, item 3).
//!
//! Both "hosts" are this machine: the bench starts `bridge learner-host`
//! on iceoryx2 run id `R` and `bridge actor-host` on `R-b` (its
//! `--shm-run-id`), joined over TCP on 127.0.0.1. The bench process plays
//! an actor on `R-b` (a thread of its own) and the replay server and the
//! learner on `R`; the local path is the same actor and replay server on
//! one run id. A transition carries its send time (nanoseconds since the
//! bench started) in its first 8 frame bytes; the receiver's clock is the
//! same process's.

use anyhow::{Context, bail};
use bridge::ChildGuard;
use iceoryx2::prelude::ipc;
use protocol::transport::{ActorLink, Delivery, LearnerLink, ReplayLink, RunId};
use serde_json::{Value, json};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Options of `bridge bench`.
pub struct BenchOptions<'a> {
    pub config: &'a Path,
    pub transitions: usize,
    pub latency_samples: usize,
    pub param_mb: usize,
}

fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

/// The figures of one path (local or bridged) at one frame size.
struct PathFigures {
    transitions_per_s: f64,
    latency_us: Vec<f64>,
    delivered: usize,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// An actor on `send_run` (own thread) sends `n` transitions of `size`²x3
/// as fast as it can, then `latency_samples` one at a time, each after the
/// previous one arrived; a replay link on `recv_run` receives them.
fn measure_path(
    send_run: &RunId,
    recv_run: &RunId,
    size: u32,
    n: usize,
    latency_samples: usize,
    start: Instant,
) -> anyhow::Result<PathFigures> {
    let replay = ReplayLink::<ipc::Service>::open(recv_run, 1 << 16)?;
    let (tx, rx) = std::sync::mpsc::channel::<()>();
    let send_run = send_run.clone();
    let total = n + latency_samples;
    let sender = std::thread::spawn(move || -> anyhow::Result<u64> {
        let mut actor =
            ActorLink::<ipc::Service>::open(&send_run, 0, (size, size, 3), Duration::from_secs(5))?;
        // Let the bridges connect the new publisher end to end.
        std::thread::sleep(Duration::from_millis(500));
        let mut dropped = 0;
        for i in 0..total {
            if i >= n {
                // Latency phase: one in flight at a time.
                if rx.recv_timeout(Duration::from_secs(10)).is_err() {
                    bail!("transition {i} was never acknowledged");
                }
            }
            let mut t = actor.loan()?;
            let now = start.elapsed().as_nanos() as u64;
            let f = t.frame_mut();
            f[..8].copy_from_slice(&now.to_le_bytes());
            f[8..].fill((i % 251) as u8);
            t.header_mut().step = i as u32;
            if actor.publish(t)? != Delivery::Delivered {
                dropped += 1;
            }
        }
        Ok(dropped)
    });
    let mut received = 0;
    let mut first: Option<Instant> = None;
    let mut burst_s = f64::NAN;
    let mut latency_us = Vec::with_capacity(latency_samples);
    let deadline = Instant::now() + Duration::from_secs(120);
    if n == 0 {
        let _ = tx.send(());
    }
    while received < total {
        if Instant::now() > deadline {
            bail!("received {received} of {total} transitions in 120 s");
        }
        let Some(t) = replay.recv_transition()? else {
            replay.wait(Duration::from_millis(1))?;
            continue;
        };
        let sent = u64::from_le_bytes(t.frame()[..8].try_into().expect("8 bytes"));
        let latency = start.elapsed().as_nanos() as u64 - sent;
        drop(t);
        received += 1;
        let first_at = *first.get_or_insert_with(Instant::now);
        if received == n {
            burst_s = first_at.elapsed().as_secs_f64();
        }
        if received > n {
            latency_us.push(latency as f64 / 1e3);
        }
        if received >= n {
            let _ = tx.send(());
        }
    }
    let dropped = sender
        .join()
        .map_err(|_| anyhow::anyhow!("the sending thread panicked"))??;
    if dropped > 0 {
        bail!("{dropped} transitions dropped by backpressure");
    }
    latency_us.sort_by(f64::total_cmp);
    Ok(PathFigures {
        transitions_per_s: (n.saturating_sub(1)) as f64 / burst_s,
        latency_us,
        delivered: received,
    })
}

/// Seconds from a learner's publication of a `bytes` blob on `learner_run`
/// to its receipt by an actor on `actor_run` (median of 3).
fn measure_params(learner_run: &RunId, actor_run: &RunId, bytes: usize) -> anyhow::Result<f64> {
    let learner = LearnerLink::<ipc::Service>::open(learner_run, 64, bytes)?;
    let mut actor =
        ActorLink::<ipc::Service>::open(actor_run, 1, (8, 8, 3), Duration::from_secs(1))?;
    let mut times = Vec::new();
    for version in 1..=3u64 {
        // Connect the actor (and drop whatever arrived before).
        let settle = Instant::now();
        while settle.elapsed() < Duration::from_millis(500) {
            learner.update_connections()?;
            let _ = actor.latest_params()?;
            std::thread::sleep(Duration::from_millis(10));
        }
        let mut p = learner.loan_params(bytes)?;
        p.blob_mut().fill(version as u8);
        let t0 = Instant::now();
        learner.publish_params(p, version, 1, version)?;
        loop {
            if let Some(p) = actor.latest_params()?
                && p.header().param_version == version
            {
                anyhow::ensure!(
                    p.blob().len() == bytes,
                    "a blob of {} bytes",
                    p.blob().len()
                );
                break;
            }
            if t0.elapsed() > Duration::from_secs(60) {
                bail!("the {bytes}-byte blob of version {version} did not arrive in 60 s");
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    Ok(times[1])
}

pub fn run(opts: &BenchOptions) -> anyhow::Result<Value> {
    let exe = std::env::current_exe()?;
    let config = protocol::Config::from_file(opts.config)?;
    protocol::transport::size_services_for(config.run.actors.max(2));
    let pid = std::process::id();
    let (run, run_b, local) = (
        RunId::new(&format!("bench{pid}"))?,
        RunId::new(&format!("bench{pid}-b"))?,
        RunId::new(&format!("bench{pid}-local"))?,
    );
    let dir = tempfile::tempdir()?;
    let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
    let load_start = load_average();
    let start = Instant::now();
    let spawn = |args: &[&str], log: &str| -> anyhow::Result<ChildGuard> {
        let log = std::fs::File::create(dir.path().join(log))?;
        Ok(ChildGuard(
            Command::new(&exe)
                .args(args)
                .stdout(Stdio::null())
                .stderr(log)
                .spawn()
                .with_context(|| format!("cannot start {}", exe.display()))?,
        ))
    };
    let dir_s = dir.path().to_string_lossy().into_owned();
    let config_s = opts.config.to_string_lossy().into_owned();
    let _learner_host = spawn(
        &[
            "learner-host",
            "--config",
            &config_s,
            "--run-id",
            run.as_str(),
            "--run-dir",
            &dir_s,
            "--listen",
            &endpoint,
        ],
        "learner-host.log",
    )?;
    let _actor_host = spawn(
        &[
            "actor-host",
            "--connect",
            &endpoint,
            "--run-id",
            run.as_str(),
            "--shm-run-id",
            run_b.as_str(),
            "--run-dir",
            &dir_s,
            "--hello-timeout",
            "30",
        ],
        "actor-host.log",
    )?;
    // Up when the actor host's log says so.
    let up = Instant::now();
    while !std::fs::read_to_string(dir.path().join("actor-host.log"))
        .unwrap_or_default()
        .contains("bridge (actor host) up")
    {
        if up.elapsed() > Duration::from_secs(40) {
            bail!(
                "the bridges did not come up: {}",
                std::fs::read_to_string(dir.path().join("actor-host.log")).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }

    let mut frames = serde_json::Map::new();
    for size in [64u32, 128] {
        let l = measure_path(
            &local,
            &local,
            size,
            opts.transitions,
            opts.latency_samples,
            start,
        )?;
        let b = measure_path(
            &run_b,
            &run,
            size,
            opts.transitions,
            opts.latency_samples,
            start,
        )?;
        frames.insert(
            format!("{size}x{size}"),
            json!({
                "frame_bytes": size * size * 3,
                "local_transitions_per_s": l.transitions_per_s,
                "bridge_transitions_per_s": b.transitions_per_s,
                "bridge_over_local_throughput": b.transitions_per_s / l.transitions_per_s,
                "bridge_mb_per_s": b.transitions_per_s * (size * size * 3) as f64 / 1e6,
                "local_latency_us_p50": percentile(&l.latency_us, 0.5),
                "local_latency_us_p99": percentile(&l.latency_us, 0.99),
                "bridge_latency_us_p50": percentile(&b.latency_us, 0.5),
                "bridge_latency_us_p99": percentile(&b.latency_us, 0.99),
                "bridge_over_local_latency_p50": percentile(&b.latency_us, 0.5) / percentile(&l.latency_us, 0.5),
                "transitions": l.delivered.min(b.delivered),
            }),
        );
    }
    let bytes = opts.param_mb << 20;
    let local_s = measure_params(&local, &local, bytes)?;
    let bridge_s = measure_params(&run, &run_b, bytes)?;
    Ok(json!({
        "bench": "bridge",
        "transitions": frames,
        "params": {
            "bytes": bytes,
            "local_ms": local_s * 1e3,
            "bridge_ms": bridge_s * 1e3,
            "bridge_over_local": bridge_s / local_s,
            "bridge_mb_per_s": bytes as f64 / 1e6 / bridge_s,
        },
        "endpoint": endpoint,
        "load_average_start": load_start,
        "load_average_end": load_average(),
        "cpu_model": std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|c| c.lines()
            .find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_owned())),
    }))
}
