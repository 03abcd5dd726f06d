//! `replay-server bench`: ingest from publishing processes, batch
//! assembly into shared memory, and parameter broadcast against memcpy.
//! Figures, not assertions; printed as one JSON line.

use crate::table::{FrameCodec, ReplayTable, Sequencer, TableConfig};
use iceoryx2::prelude::ipc;
use protocol::actor_to_replay::{TransitionHeader, flags};
use protocol::replay_to_learner::BatchViewMut;
use protocol::transport::{ActorLink, LearnerLink, ReplayLink, RunId};
use rand::SeedableRng;
use serde::Serialize;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Episode length used by the bench's synthetic actors.
pub const BENCH_EPISODE: u32 = 100;

/// A frame that looks like a rendered Jaco scene: flat-shaded background,
/// table and block faces (constant colours, as Lambert shading of flat
/// faces gives), a cylinder-shaded arm (a gradient across its width), all
/// moving with `t`. Not real MuJoCo pixels: pass demonstration files
/// (`--frames-mcap`) for figures on rendered frames.
pub fn synthetic_frame(size: u32, t: u32, out: &mut [u8]) {
    let s = size as f32;
    let phase = t as f32 * 0.05;
    let (bx, by) = (0.35 + 0.1 * phase.sin(), 0.62);
    let (px, py) = (0.6, 0.66 + 0.02 * (phase * 0.7).cos());
    let arm_x0 = 0.5 + 0.15 * (phase * 0.5).sin();
    for y in 0..size {
        for x in 0..size {
            let (u, v) = (x as f32 / s, y as f32 / s);
            let mut rgb = if v < 0.45 {
                [51u8, 76, 102] // backdrop
            } else {
                [140, 110, 80] // table
            };
            let in_box =
                |cx: f32, cy: f32, half: f32| (u - cx).abs() < half && (v - cy).abs() < half;
            if in_box(px, py, 0.07) {
                rgb = if v < py - 0.03 {
                    [230, 150, 170]
                } else {
                    [200, 120, 140]
                }; // pink
            }
            if in_box(bx, by, 0.06) {
                rgb = if v < by - 0.025 {
                    [250, 150, 50]
                } else {
                    [215, 120, 30]
                }; // orange
            }
            // arm: a slanted cylinder from the top to the gripper
            let along = v / 0.55;
            if along <= 1.0 {
                let cx = arm_x0 + (bx - arm_x0) * along;
                let d = (u - cx) / 0.035;
                if d.abs() < 1.0 {
                    let shade = (1.0 - d * d).sqrt();
                    let g = (60.0 + 120.0 * shade) as u8;
                    rgb = [g, g, (g as f32 * 1.05).min(255.0) as u8];
                }
            }
            let i = ((y * size + x) * 3) as usize;
            out[i..i + 3].copy_from_slice(&rgb);
        }
    }
}

/// Frames to feed the bench with: rendered ones from demonstration MCAP
/// files when given (one per frame size), else [`synthetic_frame`]s.
#[derive(Debug, Clone)]
pub struct FrameSet {
    pub frames: Vec<Vec<u8>>,
    pub source: String,
}

impl FrameSet {
    /// Frames of side `size`: from the first file in `mcaps` with that frame
    /// size, else 64 synthetic ones.
    pub fn load(size: u32, mcaps: &[std::path::PathBuf]) -> anyhow::Result<Self> {
        for path in mcaps {
            let reader = demos::DemoReader::open(path)?;
            if reader.info().width != size || reader.info().height != size {
                continue;
            }
            let mut frames = Vec::new();
            for episode in reader.load_all_frames()? {
                frames.extend((0..episode.count).map(|i| episode.frame(i).to_vec()));
            }
            anyhow::ensure!(!frames.is_empty(), "{} holds no frames", path.display());
            return Ok(Self {
                source: format!("rendered ({}, {} frames)", path.display(), frames.len()),
                frames,
            });
        }
        let fb = (size * size * 3) as usize;
        let frames = (0..64)
            .map(|t| {
                let mut f = vec![0; fb];
                synthetic_frame(size, t * 3, &mut f);
                f
            })
            .collect();
        Ok(Self {
            frames,
            source: "synthetic (flat-shaded scene stand-in)".into(),
        })
    }

    pub fn get(&self, i: u64) -> &[u8] {
        &self.frames[(i % self.frames.len() as u64) as usize]
    }
}

/// The figures of one bench run.
#[derive(Debug, Clone, Serialize)]
pub struct BenchFigures {
    pub ingest_publishers: usize,
    pub ingest_image_size: u32,
    pub ingest_transitions: u64,
    pub ingest_transitions_per_s: f64,
    /// CPU cost of one insert (lz4 + bookkeeping) of a 128x128 frame, no
    /// transport: the single-core ceiling of ingest is `1e6 / insert_us_128`.
    pub insert_us_128: f64,
    pub batch_size: usize,
    pub n_step: usize,
    pub batch_ms_64: f64,
    pub batch_ms_128: f64,
    /// 64x64 with `frame_codec = "none"` (raw frames, memcpy instead of lz4).
    pub batch_ms_64_raw: f64,
    /// The same with the frames decoded by 2 threads.
    pub batch_ms_64_2_threads: f64,
    pub batch_ms_128_2_threads: f64,
    pub param_blob_mb: f64,
    pub param_subscribers: usize,
    pub param_broadcast_ms: f64,
    pub memcpy_ms: f64,
    pub broadcast_over_memcpy: f64,
    pub frame_bytes_128: usize,
    pub bytes_per_stored_transition_128: f64,
    pub compression_ratio_128: f64,
    pub projected_gib_for_1e6_128: f64,
    pub frames_128: String,
    pub frames_64: String,
}

/// Bench sizes.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub publishers: usize,
    pub transitions_per_publisher: u64,
    pub batch_size: usize,
    pub n_step: usize,
    pub blob_bytes: usize,
    pub subscribers: usize,
    pub repetitions: usize,
    /// Demonstration files whose rendered frames replace the synthetic ones.
    pub frames_mcap: Vec<std::path::PathBuf>,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            publishers: 4,
            transitions_per_publisher: 10_000,
            batch_size: 256,
            n_step: 5,
            blob_bytes: 50 * 1024 * 1024,
            subscribers: 4,
            repetitions: 20,
            frames_mcap: Vec::new(),
        }
    }
}

fn bench_run_id(tag: &str) -> RunId {
    RunId::new(&format!("bench-{}-{tag}", std::process::id())).expect("valid run id")
}

fn table(size: u32, capacity: usize, n_step: usize) -> ReplayTable {
    table_with(size, capacity, n_step, FrameCodec::Lz4)
}

fn table_with(size: u32, capacity: usize, n_step: usize, codec: FrameCodec) -> ReplayTable {
    ReplayTable::new(TableConfig {
        capacity,
        n_step,
        priority_exponent: 0.6,
        importance_exponent: 0.4,
        codec,
        frame_width: size,
        frame_height: size,
        frame_channels: 3,
        frame_stack: 1,
        arena_bytes: 0,
        condition_len: 0,
    })
    .expect("valid table")
}

fn header_for(step: u64, episode_steps: u32) -> TransitionHeader {
    let t = (step % u64::from(episode_steps + 1)) as u32;
    let mut f = 0;
    if t == 0 {
        f |= flags::FIRST;
    }
    if t == episode_steps {
        f |= flags::LAST | flags::TRUNCATED;
    }
    TransitionHeader {
        episode_id: step / u64::from(episode_steps + 1),
        step: t,
        flags: f,
        action: [0.1; 9],
        action_dim: 9,
        sparse_reward: 0.0,
        dense_reward: 0.5,
        ..Default::default()
    }
}

/// Hidden subcommand: publishes `count` synthetic transitions as actor
/// `actor_id`, then prints its link counters as JSON.
pub fn bench_publisher(
    run_id: &str,
    actor_id: u32,
    count: u64,
    size: u32,
    frames_mcap: &[std::path::PathBuf],
    start_delay: Duration,
) -> anyhow::Result<()> {
    let run_id = RunId::new(run_id)?;
    let mut link = ActorLink::<ipc::Service>::open(
        &run_id,
        actor_id,
        (size, size, 3),
        Duration::from_secs(60),
    )?;
    let frames = FrameSet::load(size, frames_mcap)?;
    std::thread::sleep(start_delay);
    for i in 0..count {
        let mut loan = link.loan()?;
        loan.frame_mut()
            .copy_from_slice(frames.get(i + u64::from(actor_id) * 7));
        let h = header_for(i, BENCH_EPISODE);
        let lh = loan.header_mut();
        *lh = TransitionHeader {
            frame_width: lh.frame_width,
            frame_height: lh.frame_height,
            frame_channels: lh.frame_channels,
            ..h
        };
        link.publish(loan)?;
    }
    println!("{}", serde_json::to_string(&link.counters())?);
    Ok(())
}

/// Hidden subcommand: waits for `versions` parameter versions; for each,
/// checks the blob's first and last bytes and acknowledges it by publishing
/// a transition whose `param_version` is the version received.
pub fn bench_subscriber(run_id: &str, id: u32, versions: u64) -> anyhow::Result<()> {
    let run_id = RunId::new(run_id)?;
    let mut link =
        ActorLink::<ipc::Service>::open(&run_id, id, (8, 8, 3), Duration::from_secs(10))?;
    let mut last = 0;
    let deadline = Instant::now() + Duration::from_secs(120);
    while last < versions && Instant::now() < deadline {
        if let Some(p) = link.latest_params()? {
            let v = p.header().param_version;
            let blob = p.blob();
            let marker = (v % 251) as u8;
            anyhow::ensure!(
                blob.first() == Some(&marker) && blob.last() == Some(&marker),
                "blob of version {v} has the wrong content"
            );
            drop(p);
            if v > last {
                last = v;
                let mut loan = link.loan()?;
                loan.frame_mut().fill(0);
                loan.header_mut().param_version = v;
                link.publish(loan)?;
            }
        } else {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    Ok(())
}

struct Children(Vec<Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn ingest(exe: &Path, o: &BenchOptions, size: u32) -> anyhow::Result<(u64, f64)> {
    let run_id = bench_run_id("ingest");
    let total = o.transitions_per_publisher * o.publishers as u64;
    let mut t = table(size, total as usize, o.n_step);
    let link = ReplayLink::<ipc::Service>::open(&run_id, 1)?;
    let mut children = Children(Vec::new());
    for k in 0..o.publishers {
        children.0.push(
            Command::new(exe)
                .args([
                    "bench-publisher",
                    "--run-id",
                    run_id.as_str(),
                    "--actor-id",
                    &k.to_string(),
                    "--count",
                    &o.transitions_per_publisher.to_string(),
                    "--size",
                    &size.to_string(),
                ])
                .args(
                    o.frames_mcap
                        .iter()
                        .flat_map(|p| [std::ffi::OsStr::new("--frames-mcap"), p.as_os_str()]),
                )
                .stdout(Stdio::null())
                .spawn()?,
        );
    }
    let mut received = 0u64;
    let mut first = None;
    let deadline = Instant::now() + Duration::from_secs(300);
    while received < total && Instant::now() < deadline {
        match link.recv_transition()? {
            Some(s) => {
                first.get_or_insert_with(Instant::now);
                t.insert(s.header(), s.frame());
                received += 1;
            }
            None => {
                link.wait(Duration::from_millis(5))?;
            }
        }
    }
    let elapsed = first.map(|f| f.elapsed().as_secs_f64()).unwrap_or(f64::NAN);
    for c in &mut children.0 {
        c.wait()?;
    }
    children.0.clear();
    Ok((received, received as f64 / elapsed))
}

fn filled_table(
    frames: &FrameSet,
    size: u32,
    capacity: usize,
    count: usize,
    n_step: usize,
    codec: FrameCodec,
) -> ReplayTable {
    let mut t = table_with(size, capacity, n_step, codec);
    let mut seq = Sequencer::new(0, 1);
    for i in 0..count as u64 {
        let mut h = TransitionHeader {
            frame_width: size,
            frame_height: size,
            ..header_for(i, BENCH_EPISODE)
        };
        seq.stamp(&mut h);
        t.insert(&h, frames.get(i));
    }
    t
}

/// Median milliseconds to sample one batch into a loaned shared-memory
/// sample (loan + sample + send to a connected learner).
fn batch_assembly(
    o: &BenchOptions,
    size: u32,
    threads: usize,
    codec: FrameCodec,
) -> anyhow::Result<(f64, ReplayTable, String, f64)> {
    let run_id = bench_run_id(&format!("batch{size}-{threads}-{codec:?}"));
    let frames = FrameSet::load(size, &o.frames_mcap)?;
    let fill_started = Instant::now();
    let mut t = filled_table(&frames, size, 20_000, 20_000, o.n_step, codec);
    let insert_us = fill_started.elapsed().as_secs_f64() * 1e6 / 20_000.0;
    t.set_decode_threads(threads);
    let header = t.batch_header(o.batch_size, 0);
    let link = ReplayLink::<ipc::Service>::open(&run_id, header.payload_bytes as usize)?;
    let learner = LearnerLink::<ipc::Service>::open(&run_id, o.batch_size, 1)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut times = Vec::new();
    for rep in 0..o.repetitions + 2 {
        let start = Instant::now();
        let mut loan = link.loan_batch(t.batch_header(o.batch_size, rep as u64))?;
        {
            let mut view = BatchViewMut::new(header.layout(), loan.bytes_mut())?;
            t.sample_into(&mut rng, &mut view)?;
        }
        link.send_batch(loan)?;
        let ms = start.elapsed().as_secs_f64() * 1e3;
        let b = learner
            .recv_batch(Duration::from_secs(5))?
            .ok_or_else(|| anyhow::anyhow!("batch not received"))?;
        anyhow::ensure!(
            b.view()?.steps.iter().all(|&k| k >= 1),
            "empty item in batch"
        );
        drop(b);
        if rep >= 2 {
            times.push(ms); // the first two touch fresh shared memory pages
        }
    }
    Ok((median(&mut times), t, frames.source, insert_us))
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Median milliseconds from loaning a blob to all subscribers having it,
/// and the median of one plain memcpy of the same size.
fn broadcast(exe: &Path, o: &BenchOptions) -> anyhow::Result<(f64, f64)> {
    let run_id = bench_run_id("params");
    let reps = 5u64;
    let acks = ReplayLink::<ipc::Service>::open(&run_id, 1)?;
    let learner = LearnerLink::<ipc::Service>::open(&run_id, 1, o.blob_bytes)?;
    let mut children = Children(Vec::new());
    for k in 0..o.subscribers {
        children.0.push(
            Command::new(exe)
                .args([
                    "bench-subscriber",
                    "--run-id",
                    run_id.as_str(),
                    "--id",
                    &k.to_string(),
                    "--versions",
                    &(reps + 1).to_string(),
                ])
                .spawn()?,
        );
    }
    let source: Vec<u8> = vec![0; o.blob_bytes];
    let mut dest: Vec<u8> = vec![1; o.blob_bytes];
    let mut broadcast_ms = Vec::new();
    // Version 1 warms up (connections, page faults); then `reps` timed.
    for version in 1..=reps + 1 {
        let marker = (version % 251) as u8;
        let mut src = source.clone();
        src.fill(marker);
        let start = Instant::now();
        let mut loan = learner.loan_params(o.blob_bytes)?;
        loan.blob_mut().copy_from_slice(&src);
        learner.publish_params(loan, version, 1, version)?;
        let mut seen = vec![false; o.subscribers];
        let deadline = Instant::now() + Duration::from_secs(60);
        while seen.iter().any(|s| !s) {
            anyhow::ensure!(
                Instant::now() < deadline,
                "subscribers did not acknowledge version {version}"
            );
            learner.update_connections()?;
            match acks.recv_transition()? {
                Some(a) if a.header().param_version == version => {
                    seen[a.header().actor_id as usize] = true;
                }
                Some(_) => {}
                None => {
                    acks.wait(Duration::from_micros(500))?;
                }
            }
        }
        if version > 1 {
            broadcast_ms.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    let mut memcpy_ms = Vec::new();
    for _ in 0..reps {
        let start = Instant::now();
        dest.copy_from_slice(std::hint::black_box(&source));
        std::hint::black_box(&dest);
        memcpy_ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    for c in &mut children.0 {
        c.wait()?;
    }
    children.0.clear();
    Ok((median(&mut broadcast_ms), median(&mut memcpy_ms)))
}

/// Runs all three benches; `exe` is this binary (spawned for the
/// publisher and subscriber processes).
pub fn run(exe: &Path, o: &BenchOptions) -> anyhow::Result<BenchFigures> {
    let (ingested, rate) = ingest(exe, o, 128)?;
    tracing::info!(ingested, rate, "ingest done");
    let lz4 = FrameCodec::Lz4;
    let (batch_ms_64, _, frames_64, _) = batch_assembly(o, 64, 1, lz4)?;
    let (batch_ms_128, t128, frames_128, insert_us_128) = batch_assembly(o, 128, 1, lz4)?;
    let (batch_ms_64_raw, _, _, _) = batch_assembly(o, 64, 1, FrameCodec::None)?;
    let (batch_ms_64_2_threads, _, _, _) = batch_assembly(o, 64, 2, lz4)?;
    let (batch_ms_128_2_threads, _, _, _) = batch_assembly(o, 128, 2, lz4)?;
    tracing::info!(batch_ms_64, batch_ms_128, "batch assembly done");
    let (param_broadcast_ms, memcpy_ms) = broadcast(exe, o)?;
    // Memory in the steady state: the ring has wrapped three times, so the
    // grow-only frame buffers carry their slack.
    let frames = FrameSet::load(128, &o.frames_mcap)?;
    let wrapped = filled_table(&frames, 128, 10_000, 30_000, o.n_step, FrameCodec::Lz4);
    drop(t128);
    let t128 = wrapped;
    let fb = 128 * 128 * 3;
    let bpt = t128.bytes_per_stored_transition();
    Ok(BenchFigures {
        ingest_publishers: o.publishers,
        ingest_image_size: 128,
        ingest_transitions: ingested,
        ingest_transitions_per_s: rate,
        insert_us_128,
        batch_size: o.batch_size,
        n_step: o.n_step,
        batch_ms_64,
        batch_ms_128,
        batch_ms_64_raw,
        batch_ms_64_2_threads,
        batch_ms_128_2_threads,
        param_blob_mb: o.blob_bytes as f64 / (1024.0 * 1024.0),
        param_subscribers: o.subscribers,
        param_broadcast_ms,
        memcpy_ms,
        broadcast_over_memcpy: param_broadcast_ms / memcpy_ms,
        frame_bytes_128: fb,
        bytes_per_stored_transition_128: bpt,
        compression_ratio_128: fb as f64 * t128.frames() as f64 / t128.frame_bytes_stored() as f64,
        projected_gib_for_1e6_128: bpt * 1e6 / (1u64 << 30) as f64,
        frames_128,
        frames_64,
    })
}
