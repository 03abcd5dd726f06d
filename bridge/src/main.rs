//! `bridge learner-host | actor-host | hello`: a run's iceoryx2 services
//! joined across hosts through Zenoh (see the crate docs).

use anyhow::{Context, bail};
use bridge::{
    GapCounter, HELLO_KEY, Hello, StatsBundle, Welcome, decode_params, decode_transition,
    encode_params, encode_transition, forwarded_stats_name, key, refusal, write_json, zenoh_config,
};
use clap::{Parser, Subcommand};
use iceoryx2::prelude::ipc;
use protocol::PROTOCOL_VERSION;
use protocol::transport::{ActorHostLink, Delivery, RemoteActorsLink, RunId};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

mod bench;

/// How long a forwarded transition waits for room in the replay server's
/// queue (the actor's own insert timeout).
const INSERT_TIMEOUT: Duration = Duration::from_secs(5);
const STATS_EVERY: Duration = Duration::from_secs(1);
const STATS_FORWARD_EVERY: Duration = Duration::from_secs(2);
const PARAMS_POLL: Duration = Duration::from_millis(20);

#[derive(Parser, Debug)]
#[command(
    name = "bridge",
    about = "Joins a run's iceoryx2 services on this host to another host's through Zenoh"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// On the learner's host: remote actors' transitions into the replay
    /// server, the learner's parameters out to the actor hosts.
    LearnerHost {
        /// The run's config (its text is handed to every actor host).
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        run_id: String,
        /// Where the remote processes' stats files are written.
        #[arg(long)]
        run_dir: PathBuf,
        /// Zenoh endpoint to listen on, `tcp/ADDR:PORT` (repeatable).
        #[arg(long, required = true)]
        listen: Vec<String>,
        /// Training actors on this host (remote ids start here).
        #[arg(long, default_value_t = 0)]
        local_actors: usize,
        /// This host's name in the hello.
        #[arg(long, default_value = "learner-host")]
        host: String,
        /// Counters as JSON (every second and at exit).
        #[arg(long)]
        stats: Option<PathBuf>,
    },
    /// On an actor host: its actors' transitions out to the learner host,
    /// the learner's parameters in.
    ActorHost {
        /// The learner host's bridge, `tcp/HOST:PORT` (repeatable).
        #[arg(long, required = true)]
        connect: Vec<String>,
        #[arg(long)]
        run_id: String,
        /// This host's run directory: its actors' stats files there are
        /// forwarded to the learner host.
        #[arg(long)]
        run_dir: PathBuf,
        /// This host's name (tags its stats files on the learner host).
        #[arg(long, default_value = "actor-host")]
        host: String,
        /// Seconds to wait for the learner host's answer.
        #[arg(long, default_value_t = 60.0)]
        hello_timeout: f64,
        #[arg(long)]
        stats: Option<PathBuf>,
        /// Claim another protocol version in the hello (tests).
        #[arg(long, hide = true)]
        claim_version: Option<u32>,
        /// The iceoryx2 run id on this host (default: --run-id); `bridge
        /// bench` runs both sides on one machine under two ids.
        #[arg(long)]
        shm_run_id: Option<String>,
    },
    /// Transitions per second and latency across the bridge at 64x64 and
    /// 128x128 against the local path, and a parameter broadcast to a
    /// remote host against a local one, both sides on this machine; one
    /// JSON line.
    Bench {
        /// A config the learner-host side validates (run.actors sizes the
        /// services).
        #[arg(long, default_value = "configs/smoke.toml")]
        config: PathBuf,
        /// Transitions of each throughput burst.
        #[arg(long, default_value_t = 5000)]
        transitions: usize,
        /// Transitions sent one at a time for the latency figures.
        #[arg(long, default_value_t = 300)]
        latency_samples: usize,
        /// Size of the broadcast parameter blob in MiB.
        #[arg(long, default_value_t = 50)]
        param_mb: usize,
    },
    /// Asks the learner host's bridge for the run's config and actor ids;
    /// prints the answer as one JSON line (what launch/remote-actors.sh
    /// reads), or fails naming why the learner host refused.
    Hello {
        #[arg(long, required = true)]
        connect: Vec<String>,
        #[arg(long)]
        run_id: String,
        #[arg(long, default_value = "actor-host")]
        host: String,
        #[arg(long, default_value_t = 60.0)]
        timeout: f64,
        /// Write the run's config text here.
        #[arg(long)]
        write_config: Option<PathBuf>,
        #[arg(long, hide = true)]
        claim_version: Option<u32>,
    },
}

fn main() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    let result = match Cli::parse().command {
        Cmd::LearnerHost {
            config,
            run_id,
            run_dir,
            listen,
            local_actors,
            host,
            stats,
        } => learner_host(
            &config,
            &run_id,
            &run_dir,
            &listen,
            local_actors,
            &host,
            stats,
        ),
        Cmd::ActorHost {
            connect,
            run_id,
            run_dir,
            host,
            hello_timeout,
            stats,
            claim_version,
            shm_run_id,
        } => actor_host(
            &connect,
            &run_id,
            shm_run_id.as_deref().unwrap_or(&run_id),
            &run_dir,
            &host,
            Duration::from_secs_f64(hello_timeout),
            stats,
            claim_version.unwrap_or(PROTOCOL_VERSION),
        ),
        Cmd::Bench {
            config,
            transitions,
            latency_samples,
            param_mb,
        } => bench::run(&bench::BenchOptions {
            config: &config,
            transitions,
            latency_samples,
            param_mb,
        })
        .map(|v| println!("{v}")),
        Cmd::Hello {
            connect,
            run_id,
            host,
            timeout,
            write_config,
            claim_version,
        } => (|| {
            let session = open_session(&[], &connect)?;
            let hello = Hello {
                protocol_version: claim_version.unwrap_or(PROTOCOL_VERSION),
                run_id,
                host,
            };
            let w = say_hello(&session, &hello, &connect, Duration::from_secs_f64(timeout))?;
            if let Some(path) = write_config {
                std::fs::write(&path, &w.config_toml)
                    .with_context(|| format!("cannot write {}", path.display()))?;
            }
            println!(
                "{}",
                json!({
                    "protocol_version": w.protocol_version,
                    "run_id": w.run_id,
                    "host": w.host,
                    "local_actors": w.local_actors,
                    "run_actors": w.run_actors,
                })
            );
            let _ = session.close().wait();
            Ok(())
        })(),
    };
    if let Err(e) = result {
        eprintln!("bridge: error: {e:#}");
        std::process::exit(1);
    }
}

fn open_session(listen: &[String], connect: &[String]) -> anyhow::Result<zenoh::Session> {
    let config = zenoh_config(listen, connect)?;
    zenoh::open(config)
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| {
            format!("cannot open a Zenoh session (listen {listen:?}, connect {connect:?})")
        })
}

fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

/// Writes a bridge's counters to its `--stats` file, if it has one.
fn save_stats(path: Option<&Path>, counters: &impl serde::Serialize) {
    if let Some(p) = path
        && let Err(e) = write_json(p, &serde_json::to_value(counters).unwrap_or(Value::Null))
    {
        tracing::warn!("cannot write {}: {e}", p.display());
    }
}

// ---------------------------------------------------------------- learner host

#[derive(Debug, Default, serde::Serialize)]
struct LearnerHostCounters {
    side: &'static str,
    /// Transitions that arrived over the link.
    received: u64,
    /// Handed to the replay server.
    delivered: u64,
    dropped_no_receiver: u64,
    dropped_backpressure: u64,
    /// Messages that were no transition of the announced length.
    malformed: u64,
    /// Transitions that arrived after a later one of their actor (a
    /// killed actor-host bridge's last ones, overtaken by its successor's):
    /// dropped, and so counted in summary.json's `lost_in_bridge`.
    dropped_out_of_order: u64,
    /// Transitions missing from a remote actor's stream as it arrived here
    /// (lost on the way: a dropped link, a killed bridge).
    sequence_gaps: u64,
    params_forwarded: u64,
    remote_actors: usize,
    actor_hosts_welcomed: u64,
    actor_hosts_refused: u64,
    stats_files_written: u64,
    uptime_s: f64,
    final_record: bool,
}

fn learner_host(
    config_path: &Path,
    run_id: &str,
    run_dir: &Path,
    listen: &[String],
    local_actors: usize,
    host: &str,
    stats_path: Option<PathBuf>,
) -> anyhow::Result<()> {
    let config = protocol::Config::from_file(config_path)?;
    protocol::transport::size_services_for(config.run.actors);
    let config_toml = std::fs::read_to_string(config_path)
        .with_context(|| format!("cannot read {}", config_path.display()))?;
    let rid = RunId::new(run_id)?;
    protocol::transport::cleanup_stale::<ipc::Service>(&rid)?;
    let mut link = RemoteActorsLink::<ipc::Service>::open(&rid, "bridge", INSERT_TIMEOUT)?;
    let session = open_session(listen, &[])?;
    let start = Instant::now();
    let counters = Arc::new(Mutex::new(LearnerHostCounters {
        side: "learner-host",
        ..Default::default()
    }));

    // Hellos: accept a peer of this run and protocol version, refuse others.
    let welcome = serde_json::to_vec(&Welcome {
        protocol_version: PROTOCOL_VERSION,
        run_id: run_id.to_owned(),
        host: host.to_owned(),
        config_toml,
        local_actors,
        run_actors: config.run.actors,
    })?;
    let hellos = session.declare_queryable(HELLO_KEY).wait().map_err(zerr)?;
    let (c, ours, me) = (counters.clone(), run_id.to_owned(), host.to_owned());
    std::thread::spawn(move || {
        while let Ok(q) = hellos.recv() {
            let hello: Option<Hello> = q
                .payload()
                .and_then(|p| serde_json::from_slice(&p.to_bytes()).ok());
            let Some(h) = hello else {
                let _ = q.reply_err("not a vima bridge hello").wait();
                continue;
            };
            match refusal(PROTOCOL_VERSION, &ours, h.protocol_version, &h.run_id) {
                Some(why) => {
                    tracing::warn!(host = %h.host, "refused an actor host: {why}");
                    c.lock().unwrap().actor_hosts_refused += 1;
                    let msg = format!(
                        "learner host `{me}` (run `{ours}`, protocol version {PROTOCOL_VERSION}) \
                         refuses actor host `{}`: {why}",
                        h.host
                    );
                    let _ = q.reply_err(msg).wait();
                }
                None => {
                    tracing::info!(host = %h.host, "actor host joined");
                    c.lock().unwrap().actor_hosts_welcomed += 1;
                    let _ = q.reply(HELLO_KEY, welcome.clone()).wait();
                }
            }
        }
    });

    // The newest blob, for actor hosts that join after it was published.
    let latest: Arc<Mutex<Option<Vec<u8>>>> = Arc::new(Mutex::new(None));
    let latest_key = key(run_id, "params/latest");
    let latest_q = session
        .declare_queryable(&latest_key)
        .wait()
        .map_err(zerr)?;
    let l = latest.clone();
    std::thread::spawn(move || {
        while let Ok(q) = latest_q.recv() {
            let blob = l.lock().unwrap().clone();
            match blob {
                Some(b) => {
                    let _ = q.reply(q.key_expr().clone(), b).wait();
                }
                None => {
                    let _ = q.reply_err("no parameters published yet").wait();
                }
            }
        }
    });

    // The remote processes' stats files, into this run directory.
    let stats_q = session
        .declare_queryable(key(run_id, "stats"))
        .wait()
        .map_err(zerr)?;
    let (c, dir) = (counters.clone(), run_dir.to_owned());
    std::thread::spawn(move || {
        while let Ok(q) = stats_q.recv() {
            let bundle: Option<StatsBundle> = q
                .payload()
                .and_then(|p| serde_json::from_slice(&p.to_bytes()).ok());
            let Some(b) = bundle else {
                let _ = q.reply_err("not a stats bundle").wait();
                continue;
            };
            let written = write_bundle(&dir, &b);
            c.lock().unwrap().stats_files_written += written;
            let _ = q.reply(q.key_expr().clone(), "ok").wait();
        }
    });

    let transitions = session
        .declare_subscriber(key(run_id, "transitions"))
        .with(zenoh::handlers::FifoChannel::new(256))
        .wait()
        .map_err(zerr)?;
    let params_pub = session
        .declare_publisher(key(run_id, "params"))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zerr)?;
    tracing::info!(
        run_id,
        listen = ?listen,
        local_actors,
        run_actors = config.run.actors,
        "bridge (learner host) up"
    );

    let mut gaps = GapCounter::default();
    let mut last_params = Instant::now();
    let mut last_stats = Instant::now();
    let write_stats = |c: &Mutex<LearnerHostCounters>, final_record: bool| {
        let mut c = c.lock().unwrap();
        (c.uptime_s, c.final_record) = (start.elapsed().as_secs_f64(), final_record);
        save_stats(stats_path.as_deref(), &*c);
    };
    while !link.termination_requested() {
        let mut next = transitions
            .recv_timeout(Duration::from_millis(5))
            .map_err(zerr)?;
        let mut taken = 0;
        while let Some(sample) = next {
            let bytes = sample.payload().to_bytes();
            let mut c = counters.lock().unwrap();
            c.received += 1;
            match decode_transition(&bytes) {
                None => c.malformed += 1,
                Some((h, _)) if !gaps.see(&h) => c.dropped_out_of_order = gaps.out_of_order,
                Some((h, payload)) => {
                    c.sequence_gaps = gaps.gaps;
                    drop(c);
                    let delivery = link.forward(&h, payload)?;
                    let mut c = counters.lock().unwrap();
                    match delivery {
                        Delivery::Delivered => c.delivered += 1,
                        Delivery::NoReceiver => c.dropped_no_receiver += 1,
                        Delivery::Backpressure => c.dropped_backpressure += 1,
                    }
                    c.remote_actors = link.actors();
                }
            }
            taken += 1;
            next = if taken < 256 {
                transitions.try_recv().map_err(zerr)?
            } else {
                None
            };
        }
        if last_params.elapsed() >= PARAMS_POLL {
            last_params = Instant::now();
            if let Some(p) = link.latest_params()? {
                let msg = encode_params(p.header(), p.blob());
                drop(p);
                params_pub.put(msg.clone()).wait().map_err(zerr)?;
                *latest.lock().unwrap() = Some(msg);
                counters.lock().unwrap().params_forwarded += 1;
            }
        }
        if last_stats.elapsed() >= STATS_EVERY {
            last_stats = Instant::now();
            write_stats(&counters, false);
        }
    }
    write_stats(&counters, true);
    let c = counters.lock().unwrap();
    tracing::info!(
        received = c.received,
        delivered = c.delivered,
        sequence_gaps = c.sequence_gaps,
        params_forwarded = c.params_forwarded,
        "bridge (learner host) stopping"
    );
    drop(c);
    let _ = session.close().wait();
    Ok(())
}

/// Writes the bundle's files into `dir`, each tagged with the actor host's
/// name (`"host"`); an actor host bridge's own file is renamed
/// `bridge-<host>.rR.stats.json`, so that several hosts' do not collide.
/// Returns how many were written.
fn write_bundle(dir: &Path, b: &StatsBundle) -> u64 {
    let host: String = b
        .host
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let mut written = 0;
    for (name, v) in &b.files {
        if !forwarded_stats_name(name) {
            tracing::warn!(name = %name, host = %host, "ignored a stats file of an unexpected name");
            continue;
        }
        let name = match name.strip_prefix("bridge-actor-host") {
            Some(rest) => format!("bridge-{host}{rest}"),
            None => name.clone(),
        };
        let mut v = v.clone();
        if let Value::Object(m) = &mut v {
            m.insert("host".into(), Value::String(b.host.clone()));
        }
        match write_json(&dir.join(&name), &v) {
            Ok(()) => written += 1,
            Err(e) => tracing::warn!("cannot write {}: {e}", dir.join(&name).display()),
        }
    }
    written
}

// ---------------------------------------------------------------- actor host

/// Asks the learner hosts reachable from `session` for the run; retries
/// until one answers or `timeout` passes.
fn say_hello(
    session: &zenoh::Session,
    hello: &Hello,
    endpoints: &[String],
    timeout: Duration,
) -> anyhow::Result<Welcome> {
    let start = Instant::now();
    let payload = serde_json::to_vec(hello)?;
    loop {
        let replies = session
            .get(HELLO_KEY)
            .payload(payload.clone())
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(zerr)?;
        let mut refusals = Vec::new();
        while let Ok(reply) = replies.recv() {
            match reply.result() {
                Ok(sample) => {
                    let w: Welcome = serde_json::from_slice(&sample.payload().to_bytes())
                        .context("the learner host's welcome is not JSON of this build")?;
                    if let Some(why) = refusal(
                        hello.protocol_version,
                        &hello.run_id,
                        w.protocol_version,
                        &w.run_id,
                    ) {
                        refusals.push(format!("learner host `{}`: {why}", w.host));
                        continue;
                    }
                    return Ok(w);
                }
                Err(e) => {
                    refusals.push(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned())
                }
            }
        }
        if !refusals.is_empty() {
            bail!(
                "actor host `{}` (run `{}`, protocol version {}) refused: {}",
                hello.host,
                hello.run_id,
                hello.protocol_version,
                refusals.join("; ")
            );
        }
        if start.elapsed() >= timeout {
            bail!(
                "no learner-host bridge answered at {endpoints:?} within {:.0} s \
                 (is `launch/local.sh --listen` running there?)",
                timeout.as_secs_f64()
            );
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

#[derive(Debug, Default, Clone, serde::Serialize)]
struct ActorHostCounters {
    side: &'static str,
    host: String,
    /// Transitions taken from this host's actors.
    received: u64,
    /// Sent over the link.
    forwarded: u64,
    /// Taken while no learner host was connected (lost).
    dropped_no_peer: u64,
    params_published: u64,
    uptime_s: f64,
    final_record: bool,
}

#[allow(clippy::too_many_arguments)]
fn actor_host(
    connect: &[String],
    run_id: &str,
    shm_run_id: &str,
    run_dir: &Path,
    host: &str,
    hello_timeout: Duration,
    stats_path: Option<PathBuf>,
    version: u32,
) -> anyhow::Result<()> {
    let rid = RunId::new(shm_run_id)?;
    std::fs::create_dir_all(run_dir)
        .with_context(|| format!("cannot create {}", run_dir.display()))?;
    let session = open_session(&[], connect)?;
    let hello = Hello {
        protocol_version: version,
        run_id: run_id.to_owned(),
        host: host.to_owned(),
    };
    let welcome = say_hello(&session, &hello, connect, hello_timeout)?;
    let config = protocol::Config::from_toml_str(
        &welcome.config_toml,
        Path::new("<learner host's config>"),
    )?;
    protocol::transport::size_services_for(config.run.actors);
    protocol::transport::cleanup_stale::<ipc::Service>(&rid)?;
    let link = ActorHostLink::<ipc::Service>::open(&rid, "bridge", 1 << 20)?;
    let transitions = session
        .declare_publisher(key(run_id, "transitions"))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zerr)?;
    let params = session
        .declare_subscriber(key(run_id, "params"))
        .wait()
        .map_err(zerr)?;
    let start = Instant::now();
    let mut counters = ActorHostCounters {
        side: "actor-host",
        host: host.to_owned(),
        ..Default::default()
    };
    // The newest blob the learner published before this host joined.
    if let Ok(replies) = session
        .get(key(run_id, "params/latest"))
        .timeout(Duration::from_secs(10))
        .wait()
        && let Ok(reply) = replies.recv()
        && let Ok(sample) = reply.result()
        && let Some((h, blob)) = decode_params(&sample.payload().to_bytes())
    {
        link.publish_params(&h, blob)?;
        counters.params_published += 1;
    }
    tracing::info!(
        run_id,
        learner_host = %welcome.host,
        first_remote_id = welcome.local_actors,
        run_actors = welcome.run_actors,
        "bridge (actor host) up"
    );

    // Stats forwarding on its own thread: a slow or absent learner host
    // must not stall the transitions.
    let stop = Arc::new(AtomicBool::new(false));
    let forwarder = {
        let (session, stop, dir, host, k) = (
            session.clone(),
            stop.clone(),
            run_dir.to_owned(),
            host.to_owned(),
            key(run_id, "stats"),
        );
        std::thread::spawn(move || {
            let mut last = Instant::now() - STATS_FORWARD_EVERY;
            loop {
                let stopping = stop.load(Ordering::Relaxed);
                if stopping || last.elapsed() >= STATS_FORWARD_EVERY {
                    last = Instant::now();
                    if let Err(e) = forward_stats(&session, &k, &dir, &host) {
                        tracing::warn!("stats not forwarded: {e:#}");
                    }
                }
                if stopping {
                    return;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };

    let mut peer = false;
    let mut last_check = Instant::now() - Duration::from_secs(1);
    let mut last_stats = Instant::now();
    let write_stats = |c: &mut ActorHostCounters, final_record: bool| {
        (c.uptime_s, c.final_record) = (start.elapsed().as_secs_f64(), final_record);
        save_stats(stats_path.as_deref(), c);
    };
    while !link.termination_requested() {
        if last_check.elapsed() >= Duration::from_millis(100) {
            last_check = Instant::now();
            link.update_connections()?;
            peer = transitions
                .matching_status()
                .wait()
                .map(|m| m.matching())
                .unwrap_or(false);
        }
        let mut taken = 0;
        while taken < 256 {
            let Some(t) = link.recv_transition()? else {
                break;
            };
            taken += 1;
            counters.received += 1;
            if !peer {
                counters.dropped_no_peer += 1;
                continue;
            }
            // Encoded once into a buffer Zenoh takes over (no second copy).
            let mut msg = Vec::new();
            encode_transition(t.header(), t.frame(), &mut msg);
            drop(t);
            transitions.put(msg).wait().map_err(zerr)?;
            counters.forwarded += 1;
        }
        while let Some(sample) = params.try_recv().map_err(zerr)? {
            match decode_params(&sample.payload().to_bytes()) {
                Some((h, blob)) => {
                    link.publish_params(&h, blob)?;
                    counters.params_published += 1;
                }
                None => tracing::warn!("a parameter message of the wrong length; dropped"),
            }
        }
        if last_stats.elapsed() >= STATS_EVERY {
            last_stats = Instant::now();
            write_stats(&mut counters, false);
        }
        if taken == 0 {
            link.wait(Duration::from_millis(5))?;
        }
    }
    write_stats(&mut counters, true);
    stop.store(true, Ordering::Relaxed);
    let _ = forwarder.join();
    tracing::info!(
        received = counters.received,
        forwarded = counters.forwarded,
        dropped_no_peer = counters.dropped_no_peer,
        params_published = counters.params_published,
        "bridge (actor host) stopping"
    );
    let _ = session.close().wait();
    Ok(())
}

/// Sends this host's stats files (actors' and this bridge's) to the
/// learner host and waits for its acknowledgement.
fn forward_stats(session: &zenoh::Session, k: &str, dir: &Path, host: &str) -> anyhow::Result<()> {
    let mut bundle = StatsBundle {
        host: host.to_owned(),
        ..Default::default()
    };
    for e in std::fs::read_dir(dir)?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if !forwarded_stats_name(&name) {
            continue;
        }
        // A file being replaced may be missing or half-read: the next round
        // sends it.
        if let Some(v) = std::fs::read(e.path())
            .ok()
            .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
        {
            bundle.files.insert(name, v);
        }
    }
    if bundle.files.is_empty() {
        return Ok(());
    }
    let replies = session
        .get(k)
        .payload(serde_json::to_vec(&bundle)?)
        .timeout(Duration::from_secs(5))
        .wait()
        .map_err(zerr)?;
    match replies.recv() {
        Ok(r) if r.result().is_ok() => Ok(()),
        Ok(r) => bail!(
            "the learner host refused them: {}",
            r.result()
                .err()
                .map(|e| String::from_utf8_lossy(&e.payload().to_bytes()).into_owned())
                .unwrap_or_default()
        ),
        Err(_) => bail!("no learner host acknowledged them within 5 s"),
    }
}
