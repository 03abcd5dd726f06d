//! The real `replay-server` binary as a separate process: serving batches
//! with reconciled counters, restart after kill -9, bad input.

use iceoryx2::prelude::ipc;
use protocol::actor_to_replay::{TransitionHeader, flags};
use protocol::learner_to_replay::PriorityEntry;
use protocol::transport::{
    ActorLink, Delivery, LearnerLink, MAX_BATCH_CREDITS, ReplayStatsReader, RunId,
};
use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const SIDE: u32 = 16;

struct Server(Option<Child>);

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn config(dir: &Path) -> std::path::PathBuf {
    let path = dir.join("replay.toml");
    std::fs::write(
        &path,
        "[env]\nimage_size = 16\n[network]\nencoder_channels = [8, 8]\n\
         [d4pg]\nbatch_size = 8\nn_step = 3\n\
         [replay]\ncapacity = 500\nmin_size = 20\nsamples_per_insert = 4.0\n\
         samples_per_insert_tolerance = 100.0\n",
    )
    .unwrap();
    path
}

fn run_id(tag: &str) -> RunId {
    RunId::new(&format!("it{}-{tag}", std::process::id())).unwrap()
}

fn start(config: &Path, run_id: &RunId, stats: &Path) -> Server {
    let child = Command::new(env!("CARGO_BIN_EXE_replay-server"))
        .args([
            "--config",
            config.to_str().unwrap(),
            "--run-id",
            run_id.as_str(),
        ])
        .args([
            "--stats",
            stats.to_str().unwrap(),
            "--stats-interval",
            "0.1",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    Server(Some(child))
}

fn wait_ready(run_id: &RunId, role: &str) -> ReplayStatsReader<ipc::Service> {
    let reader = ReplayStatsReader::<ipc::Service>::open(run_id, role).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while reader.latest().unwrap().is_none() {
        assert!(Instant::now() < deadline, "replay server did not come up");
        std::thread::sleep(Duration::from_millis(20));
    }
    reader
}

fn wait_exit(server: &mut Server) -> (std::process::ExitStatus, String) {
    let child = server.0.as_mut().unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "replay server did not stop");
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut out = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    server.0 = None;
    (status, out)
}

fn publish_episode(actor: &mut ActorLink<ipc::Service>, episode: u64, len: u32, eval: bool) -> u64 {
    let mut delivered = 0;
    for step in 0..=len {
        let mut t = actor.loan().unwrap();
        t.frame_mut().fill((step % 200) as u8 + 1);
        let h = t.header_mut();
        *h = TransitionHeader {
            episode_id: episode,
            step,
            flags: if step == 0 { flags::FIRST } else { 0 }
                | if step == len {
                    flags::LAST | flags::TRUNCATED
                } else {
                    0
                }
                | if eval { flags::EVALUATION } else { 0 },
            action: [0.5; 9],
            action_dim: 9,
            sparse_reward: step as f32,
            ..*h
        };
        if actor.publish(t).unwrap() == Delivery::Delivered {
            delivered += 1;
        }
    }
    delivered
}

#[test]
fn serves_prioritized_batches_and_reconciles_counters() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let id = run_id("serve");
    let stats_path = dir.path().join("replay_stats.json");
    let mut server = start(&cfg, &id, &stats_path);
    let _reader = wait_ready(&id, "test-reader");

    // The learner runs beside the actor, as in a real run: the rate limiter
    // holds the actor back until batches are consumed.
    let stop = Arc::new(AtomicBool::new(false));
    let learner_stop = stop.clone();
    let learner_id = id.clone();
    let learner = std::thread::spawn(move || {
        let learner = LearnerLink::<ipc::Service>::open(&learner_id, 8, 64).unwrap();
        learner
            .request_batches(MAX_BATCH_CREDITS as u32, 0)
            .unwrap();
        let (mut batches, mut updates) = (0u64, 0u64);
        let deadline = Instant::now() + Duration::from_secs(60);
        while !(learner_stop.load(Ordering::Relaxed) && batches >= 6) {
            assert!(Instant::now() < deadline, "only {batches} batches arrived");
            let Some(batch) = learner.recv_batch(Duration::from_millis(50)).unwrap() else {
                continue;
            };
            let v = batch.view().unwrap();
            assert_eq!(v.header.batch_size, 8);
            assert_eq!(v.header.n_step, 3);
            assert_eq!(v.header.action_dim, 9);
            assert_eq!(v.header.batch_seq, batches);
            for b in 0..8 {
                let k = v.steps[b] as usize;
                assert!((1..=3).contains(&k));
                let s0 = v.frame(b, 0)[0];
                for j in 1..=k {
                    assert_eq!(v.frame(b, j)[0], s0 + j as u8, "s_(t+{j}) follows s_t");
                    assert_eq!(v.sparse_rewards[b * 3 + j - 1], f32::from(s0 - 1 + j as u8));
                }
                assert!(v.weights[b] > 0.0 && v.weights[b] <= 1.0);
            }
            let entries: Vec<_> = v
                .keys
                .iter()
                .map(|&key| PriorityEntry {
                    key,
                    priority: 2.0,
                    reserved: 0,
                })
                .collect();
            learner
                .send_priorities(v.header.batch_seq, &entries, 1, batches)
                .unwrap();
            updates += entries.len() as u64;
            batches += 1;
        }
        (batches, updates)
    });

    let mut actor =
        ActorLink::<ipc::Service>::open(&id, 3, (SIDE, SIDE, 3), Duration::from_secs(20)).unwrap();
    let mut wrong_size =
        ActorLink::<ipc::Service>::open(&id, 9, (8, 8, 3), Duration::from_secs(20)).unwrap();
    let mut delivered = 0;
    for ep in 0..3 {
        delivered += publish_episode(&mut actor, ep, 30, false);
    }
    delivered += publish_episode(&mut actor, 3, 0, true); // one evaluation message
    let t = wrong_size.loan().unwrap();
    assert_eq!(wrong_size.publish(t).unwrap(), Delivery::Delivered);
    delivered += 1;
    assert_eq!(actor.counters().dropped_backpressure, 0);
    stop.store(true, Ordering::Relaxed);
    let (_batches, updates) = learner.join().unwrap();

    // let the server apply the last priorities before stopping it
    std::thread::sleep(Duration::from_millis(300));
    let pid = server.0.as_ref().unwrap().id() as i32;
    // SAFETY: sending SIGTERM to the child we spawned.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let (status, out) = wait_exit(&mut server);
    assert!(status.success(), "{status}");
    let last_line = out.lines().last().expect("final stats on stdout");
    let s: serde_json::Value = serde_json::from_str(last_line).unwrap();
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats_path).unwrap()).unwrap();
    assert_eq!(s, file, "stdout and the stats file agree");
    let get = |k: &str| {
        s[k].as_u64()
            .unwrap_or_else(|| panic!("{k} missing in {s}"))
    };
    assert_eq!(get("transitions_received"), delivered);
    assert_eq!(
        get("transitions_received"),
        get("transitions_stored") + get("transitions_dropped")
    );
    assert_eq!(s["dropped_by_reason"]["evaluation"], 1, "{s}");
    assert_eq!(s["dropped_by_reason"]["malformed"], 1);
    assert_eq!(get("transitions_lost_in_transit"), 0);
    assert_eq!(get("items_inserted"), 90, "3 episodes of 30 steps");
    assert!(get("batches_sampled") >= 6);
    assert_eq!(
        get("priority_updates") + get("priority_updates_stale"),
        updates
    );
    assert!(get("priority_updates") > 0);
    assert!(s["bytes_per_stored_transition"].as_f64().unwrap() > 0.0);
    assert_eq!(s["per_actor"]["3"]["received"], 93 + 1);
}

/// Two actors that always have transitions queued, a learner slower than
/// they are: the rate limiter admits a few transitions per batch, and each
/// actor must get its share of them (before the staging, actor 0's queue
/// was always read first and the other actor starved).
#[test]
fn actors_under_backpressure_get_equal_shares() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let id = run_id("fair");
    let stats_path = dir.path().join("replay_stats.json");
    let mut server = start(&cfg, &id, &stats_path);
    let _reader = wait_ready(&id, "test-reader");
    let stop = Arc::new(AtomicBool::new(false));
    let actors: Vec<_> = (0..2u32)
        .map(|actor_id| {
            let id = id.clone();
            let stop = stop.clone();
            std::thread::spawn(move || {
                // Sends wait (backpressure) instead of dropping.
                let mut actor = ActorLink::<ipc::Service>::open(
                    &id,
                    actor_id,
                    (SIDE, SIDE, 3),
                    Duration::from_secs(30),
                )
                .unwrap();
                let mut ep = 0;
                while !stop.load(Ordering::Relaxed) {
                    publish_episode(&mut actor, ep, 10, false);
                    ep += 1;
                }
                actor.counters().dropped_backpressure
            })
        })
        .collect();
    let learner = LearnerLink::<ipc::Service>::open(&id, 8, 64).unwrap();
    learner
        .request_batches(MAX_BATCH_CREDITS as u32, 0)
        .unwrap();
    // Enough batches that the actors' start (one thread can be scheduled a
    // few hundred transitions before the other on a loaded machine) is a
    // small part of the shares.
    let mut batches = 0u64;
    let deadline = Instant::now() + Duration::from_secs(120);
    while batches < 600 {
        assert!(Instant::now() < deadline, "only {batches} batches arrived");
        let Some(batch) = learner.recv_batch(Duration::from_millis(50)).unwrap() else {
            continue;
        };
        let seq = batch.view().unwrap().header.batch_seq;
        drop(batch);
        // A learner update takes a while: the actors outrun it.
        std::thread::sleep(Duration::from_millis(3));
        learner.send_priorities(seq, &[], 1, batches).unwrap();
        batches += 1;
    }
    stop.store(true, Ordering::Relaxed);
    // SIGTERM: the server drains what is queued, which unblocks the sends.
    let pid = server.0.as_ref().unwrap().id() as i32;
    // SAFETY: sending SIGTERM to the child we spawned.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let (status, out) = wait_exit(&mut server);
    assert!(status.success(), "{status}");
    for a in actors {
        assert_eq!(a.join().unwrap(), 0, "a send gave up");
    }
    let s: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    let received = |a: &str| s["per_actor"][a]["received"].as_u64().unwrap_or(0) as f64;
    let (r0, r1) = (received("0"), received("1"));
    let mean = (r0 + r1) / 2.0;
    assert!(mean > 600.0, "too few transitions to judge: {s}");
    for r in [r0, r1] {
        assert!(
            (r - mean).abs() <= 0.2 * mean,
            "actor shares {r0} and {r1} are not within 20% of their mean: {s}"
        );
    }
}

#[test]
fn restarts_on_the_same_run_id_after_kill_9() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let id = run_id("kill");
    let stats = dir.path().join("s.json");
    let mut first = start(&cfg, &id, &stats);
    drop(wait_ready(&id, "reader-1"));
    let pid = first.0.as_ref().unwrap().id() as i32;
    // SAFETY: sending SIGKILL to the child we spawned.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let (status, _) = wait_exit(&mut first);
    assert!(!status.success());
    // What the launcher runs before restarting a run: the dead server's
    // node is found by its run id and its shared memory removed. (Another
    // test's new node may have cleaned it already, so the first count is 0
    // or 1; afterwards nothing of this run is left.)
    let cleanup = || {
        let out = Command::new(env!("CARGO_BIN_EXE_replay-server"))
            .args(["cleanup", "--run-id", id.as_str()])
            .output()
            .unwrap();
        assert!(out.status.success());
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        report["cleaned"].as_u64().unwrap()
    };
    assert!(cleanup() <= 1);
    assert_eq!(cleanup(), 0);

    let mut second = start(&cfg, &id, &stats);
    let reader = wait_ready(&id, "reader-2");
    let mut actor =
        ActorLink::<ipc::Service>::open(&id, 0, (SIDE, SIDE, 3), Duration::from_secs(10)).unwrap();
    let delivered = publish_episode(&mut actor, 0, 5, false);
    assert_eq!(delivered, 6);
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if reader
            .latest()
            .unwrap()
            .is_some_and(|s| s.transitions_stored == 6)
        {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "restarted server did not store the episode"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(second.0.take().map(|mut c| {
        let _ = c.kill();
        c.wait()
    }));
}

fn run_bad(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_replay-server"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn bad_config_is_a_one_line_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, "[replay]\ncapasity = 10\n").unwrap();
    let (code, err) = run_bad(&["--config", path.to_str().unwrap(), "--run-id", "bad-cfg"]);
    assert_ne!(code, 0);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("capasity") && err.contains("bad.toml"),
        "{err}"
    );

    let (code, err) = run_bad(&["--config", "/nonexistent/x.toml", "--run-id", "bad-cfg"]);
    assert_ne!(code, 0);
    assert!(err.contains("/nonexistent/x.toml"), "{err}");

    let good = config(dir.path());
    let (code, err) = run_bad(&["--config", good.to_str().unwrap(), "--run-id", "a/b"]);
    assert_ne!(code, 0);
    assert!(err.contains("run id"), "{err}");

    std::fs::write(&path, "[replay]\nsamples_per_insert_tolerance = 1.0\n").unwrap();
    let (code, err) = run_bad(&["--config", path.to_str().unwrap(), "--run-id", "bad-tol"]);
    assert_ne!(code, 0);
    assert!(err.contains("samples_per_insert_tolerance"), "{err}");
}

/// The process loop's step function on iceoryx2's process-local service,
/// as the learner's lockstep mode drives it: an actor link publishes, the
/// server polls (priorities, inserts past the rate limiter, one batch per
/// credit), a learner link takes the batches and sends priorities with a
/// credit each. The same config gives the same batches, and every one went
/// through the credits and the limiter.
#[test]
fn polling_the_replay_process_serves_the_same_batches_for_the_same_seed() {
    use iceoryx2::prelude::local;
    use replay_server::{ReplayProcess, ServerOptions};
    let dir = tempfile::tempdir().unwrap();
    let config = protocol::Config::from_file(config(dir.path())).unwrap();
    let run = |tag: &str| {
        let id = run_id(tag);
        let mut replay =
            ReplayProcess::<local::Service>::open(&config, &id, &ServerOptions::default()).unwrap();
        let learner = LearnerLink::<local::Service>::open(&id, 8, 64).unwrap();
        let mut actor = ActorLink::<local::Service>::open_with_incarnation(
            &id,
            0,
            (SIDE, SIDE, 3),
            Duration::from_secs(1),
            7,
        )
        .unwrap();
        learner
            .request_batches(MAX_BATCH_CREDITS as u32, 0)
            .unwrap();
        let mut keys = Vec::new();
        for step in 0..200u32 {
            let t = step % 41;
            let mut loan = actor.loan().unwrap();
            *loan.header_mut() = TransitionHeader {
                episode_id: u64::from(step / 41),
                step: t,
                flags: if t == 0 { flags::FIRST } else { 0 }
                    | if t == 40 {
                        flags::LAST | flags::TRUNCATED
                    } else {
                        0
                    },
                action_dim: 9,
                frame_width: SIDE,
                frame_height: SIDE,
                frame_channels: 3,
                ..Default::default()
            };
            loan.frame_mut().fill((step % 251) as u8);
            assert_eq!(actor.publish(loan).unwrap(), Delivery::Delivered);
            replay.poll().unwrap();
            while let Some(batch) = learner.recv_batch(Duration::ZERO).unwrap() {
                let v = batch.view().unwrap();
                keys.extend_from_slice(v.keys);
                let entries: Vec<_> = v
                    .keys
                    .iter()
                    .map(|&key| PriorityEntry {
                        key,
                        priority: (key % 5) as f32,
                        reserved: 0,
                    })
                    .collect();
                learner
                    .send_priorities(v.header.batch_seq, &entries, 1, 0)
                    .unwrap();
            }
        }
        let stats = replay.finish().unwrap();
        assert_eq!(stats.rate_limiter.samples, stats.stats.batches_sampled * 8);
        assert!(
            stats.stats.batches_sampled > 0,
            "the limiter let batches through"
        );
        assert_eq!(keys.len() as u64, stats.stats.batches_sampled * 8);
        keys
    };
    let (a, b) = (run("poll-a"), run("poll-b"));
    assert_eq!(a, b, "same config and seed, same samples");
}

mod counting_alloc {
    //! Counts heap allocations made by the current thread while enabled.
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    thread_local! {
        static ENABLED: Cell<bool> = const { Cell::new(false) };
        static COUNT: Cell<u64> = const { Cell::new(0) };
    }

    pub struct Counting;

    // SAFETY: forwards to the system allocator; the bookkeeping touches only
    // const-initialised thread-locals, which never allocate.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            if ENABLED.with(Cell::get) {
                COUNT.with(|c| c.set(c.get() + 1));
            }
            // SAFETY: same contract as the caller's.
            unsafe { System.alloc(layout) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: same contract as the caller's.
            unsafe { System.dealloc(ptr, layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            if ENABLED.with(Cell::get) {
                COUNT.with(|c| c.set(c.get() + 1));
            }
            // SAFETY: same contract as the caller's.
            unsafe { System.realloc(ptr, layout, new_size) }
        }
    }

    /// Allocations made by `f` on this thread.
    pub fn count(f: impl FnOnce()) -> u64 {
        COUNT.with(|c| c.set(0));
        ENABLED.with(|e| e.set(true));
        f();
        ENABLED.with(|e| e.set(false));
        COUNT.with(Cell::get)
    }
}

#[global_allocator]
static ALLOCATOR: counting_alloc::Counting = counting_alloc::Counting;

#[test]
fn steady_state_sampling_and_inserting_allocate_nothing() {
    use protocol::replay_to_learner::AlignedBuffer;
    use rand::SeedableRng;
    use replay_server::bench::FrameSet;
    use replay_server::{FrameCodec, ReplayTable, Sequencer, TableConfig};
    let size = 32;
    let frames = FrameSet::load(size, &[]).unwrap();
    let mut table = ReplayTable::new(TableConfig {
        capacity: 300,
        n_step: 5,
        priority_exponent: 0.6,
        importance_exponent: 0.4,
        codec: FrameCodec::Lz4,
        frame_width: size,
        frame_height: size,
        frame_channels: 3,
        frame_stack: 1,
        arena_bytes: 0,
        condition_len: 0,
    })
    .unwrap();
    let mut seqs = [Sequencer::new(0, 1), Sequencer::new(1, 2)];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut buf = AlignedBuffer::new(table.batch_header(16, 0).payload_bytes as usize);
    let mut step = 0u64;
    let mut round = |table: &mut ReplayTable, buf: &mut AlignedBuffer, n: u64, insert: bool| {
        for _ in 0..n {
            for (actor, seq) in seqs.iter_mut().enumerate() {
                if !insert {
                    break;
                }
                let t = (step % 51) as u32;
                let mut h = TransitionHeader {
                    episode_id: step / 51,
                    step: t,
                    flags: if t == 0 { flags::FIRST } else { 0 }
                        | if t == 50 {
                            flags::LAST | flags::TRUNCATED
                        } else {
                            0
                        },
                    action_dim: 9,
                    frame_width: size,
                    frame_height: size,
                    ..Default::default()
                };
                seq.stamp(&mut h);
                table.insert(&h, frames.get(step + actor as u64 * 13));
            }
            step += 1;
            if table.items() > 0 {
                let header = table.sample_batch(&mut rng, 16, step, buf).unwrap();
                let keys: [u64; 4] = {
                    let v = protocol::replay_to_learner::BatchView::new(&header, buf.as_bytes())
                        .unwrap();
                    [v.keys[0], v.keys[1], v.keys[2], v.keys[3]]
                };
                for (i, k) in keys.into_iter().enumerate() {
                    table.update_priority(k, i as f32);
                }
            }
        }
    };
    // Warm up: the ring wraps 40 times.
    round(&mut table, &mut buf, 6000, true);
    // Sampling and priority updates allocate nothing.
    let allocations = counting_alloc::count(|| round(&mut table, &mut buf, 500, false));
    assert_eq!(
        allocations, 0,
        "sampling and updating allocated {allocations} times"
    );
    // Inserting allocates nothing either: the frames go into the table's
    // arena, sized once (ReplayTable::store), whatever they compress to.
    let arena = table.arena_bytes();
    assert!(arena > 0, "the arena is sized after the first 300 frames");
    let allocations = counting_alloc::count(|| round(&mut table, &mut buf, 500, true));
    assert_eq!(
        allocations, 0,
        "1,000 inserts with sampling allocated {allocations} times"
    );
    assert_eq!(table.arena_bytes(), arena);
}

#[test]
fn a_killed_actor_is_replaced_and_the_server_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("no_learner.toml");
    // A limiter that never blocks inserts: no learner in this test.
    std::fs::write(
        &cfg,
        "[env]\nimage_size = 16\n[network]\nencoder_channels = [8, 8]\n\
         [d4pg]\nbatch_size = 8\nn_step = 3\n\
         [replay]\ncapacity = 2000\nmin_size = 20\nsamples_per_insert = 0.001\n\
         samples_per_insert_tolerance = 1000000.0\n",
    )
    .unwrap();
    let id = run_id("actorkill");
    let stats = dir.path().join("s.json");
    let mut server = start(&cfg, &id, &stats);
    let reader = wait_ready(&id, "reader");
    let publisher = |count: u64| {
        Command::new(env!("CARGO_BIN_EXE_replay-server"))
            .args([
                "bench-publisher",
                "--run-id",
                id.as_str(),
                "--actor-id",
                "5",
            ])
            .args(["--count", &count.to_string(), "--size", &SIDE.to_string()])
            // A real actor resets and renders before its first publish; the
            // server connects to a new publisher within its poll interval.
            .args(["--start-delay-ms", "200"])
            .stdout(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let wait_for = |what: &str, ok: &dyn Fn(&protocol::replay_stats::ReplayStats) -> bool| {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Some(s) = reader.latest().unwrap()
                && ok(&s)
            {
                return s;
            }
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    let mut first = Server(Some(publisher(1_000_000)));
    wait_for("200 transitions", &|s| s.transitions_stored >= 200);
    let pid = first.0.as_ref().unwrap().id() as i32;
    // SAFETY: sending SIGKILL to the child we spawned.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let _ = wait_exit_status(&mut first);
    let out = publisher(300).wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(0), "the restarted actor publishes");
    let counters: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(counters["delivered"], 300, "{counters}");
    let after = wait_for("the restarted actor", &|s| s.actor_incarnations == 2);
    assert!(after.transitions_stored > 200);
    let pid = server.0.as_ref().unwrap().id() as i32;
    // SAFETY: sending SIGTERM to the child we spawned.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let (status, out) = wait_exit(&mut server);
    assert!(status.success());
    let s: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(s["per_actor"]["5"]["incarnations"], 2);
    assert_eq!(
        s["transitions_received"].as_u64().unwrap(),
        s["transitions_stored"].as_u64().unwrap() + s["transitions_dropped"].as_u64().unwrap()
    );
}

fn wait_exit_status(child: &mut Server) -> std::process::ExitStatus {
    let c = child.0.as_mut().unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(s) = c.try_wait().unwrap() {
            child.0 = None;
            return s;
        }
        assert!(Instant::now() < deadline, "child did not exit");
        std::thread::sleep(Duration::from_millis(10));
    }
}
