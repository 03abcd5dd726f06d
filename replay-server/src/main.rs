//! `replay-server --config FILE --run-id ID [--stats FILE]`, and
//! `replay-server bench [--json]`.

use anyhow::Context;
use clap::{Parser, Subcommand};
use iceoryx2::prelude::ipc;
use protocol::Config;
use protocol::transport::RunId;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "replay-server",
    about = "Prioritized N-step replay over iceoryx2 shared memory",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Cmd>,
    #[command(flatten)]
    serve: ServeArgs,
}

#[derive(clap::Args, Debug)]
struct ServeArgs {
    /// Run configuration (TOML).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run id: prefixes every shared-memory service of the run.
    #[arg(long)]
    run_id: Option<String>,
    /// Write the counters as JSON here (every stats interval and at exit).
    #[arg(long)]
    stats: Option<PathBuf>,
    /// Seconds between stats lines.
    #[arg(long, default_value_t = 1.0)]
    stats_interval: f64,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long)]
    max_seconds: Option<f64>,
    /// Threads decompressing the frames of a batch (1: on the server thread).
    #[arg(long, default_value_t = 1)]
    decode_threads: usize,
    /// Save the table here at exit (frames, items, priorities, the rate
    /// limiter's counters).
    #[arg(long)]
    snapshot: Option<PathBuf>,
    /// Restore the table from --snapshot at start when the file is there
    /// (a resumed run).
    #[arg(long, requires = "snapshot")]
    restore: bool,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Ingest, batch assembly and parameter broadcast figures.
    Bench {
        /// Print only the JSON line.
        #[arg(long)]
        json: bool,
        /// Transitions per publishing process.
        #[arg(long, default_value_t = 10_000)]
        transitions: u64,
        /// Timed repetitions of the batch assembly.
        #[arg(long, default_value_t = 20)]
        repetitions: usize,
        /// Demonstration MCAP files (e.g. from `actor record-demos`) whose
        /// rendered frames replace the synthetic ones, one per frame size.
        #[arg(long)]
        frames_mcap: Vec<PathBuf>,
    },
    /// Remove the shared memory left by dead processes of a run (for the
    /// launcher, at start and after a crash); prints {"cleaned": N}.
    Cleanup {
        #[arg(long)]
        run_id: String,
    },
    #[command(hide = true)]
    BenchPublisher {
        #[arg(long)]
        run_id: String,
        #[arg(long)]
        actor_id: u32,
        #[arg(long)]
        count: u64,
        #[arg(long)]
        size: u32,
        #[arg(long)]
        frames_mcap: Vec<PathBuf>,
        /// Wait this long after opening the link (lets the server connect).
        #[arg(long, default_value_t = 0)]
        start_delay_ms: u64,
    },
    #[command(hide = true)]
    BenchSubscriber {
        #[arg(long)]
        run_id: String,
        #[arg(long)]
        id: u32,
        #[arg(long)]
        versions: u64,
    },
}

fn init_logging(json_only: bool) {
    let default = if json_only { "warn" } else { "info" };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let config_path = args.config.context("--config FILE is required")?;
    let run_id = args.run_id.context("--run-id ID is required")?;
    let config = Config::from_file(&config_path)?;
    protocol::transport::size_services_for(config.run.actors);
    let run_id = RunId::new(&run_id)?;
    let options = replay_server::ServerOptions {
        stats_path: args.stats,
        stats_interval: Duration::from_secs_f64(args.stats_interval.max(0.01)),
        max_duration: args.max_seconds.map(Duration::from_secs_f64),
        decode_threads: args.decode_threads,
        snapshot_path: args.snapshot,
        restore: args.restore,
    };
    let stats = replay_server::run::<ipc::Service>(&config, &run_id, &options)?;
    println!("{}", serde_json::to_string(&stats)?);
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    let json_only = matches!(cli.command, Some(Cmd::Bench { json: true, .. }))
        || matches!(
            cli.command,
            Some(Cmd::BenchPublisher { .. } | Cmd::BenchSubscriber { .. })
        );
    init_logging(json_only);
    let result = match cli.command {
        None => serve(cli.serve),
        Some(Cmd::Bench {
            json,
            transitions,
            repetitions,
            frames_mcap,
        }) => (|| {
            let exe = std::env::current_exe()?;
            let options = replay_server::bench::BenchOptions {
                transitions_per_publisher: transitions,
                repetitions,
                frames_mcap,
                ..Default::default()
            };
            let figures = replay_server::bench::run(&exe, &options)?;
            if !json {
                eprintln!("{figures:#?}");
            }
            println!("{}", serde_json::to_string(&figures)?);
            Ok(())
        })(),
        Some(Cmd::Cleanup { run_id }) => (|| {
            let run_id = RunId::new(&run_id)?;
            let cleaned = protocol::transport::cleanup_stale::<ipc::Service>(&run_id)?;
            println!("{}", serde_json::json!({ "cleaned": cleaned }));
            Ok(())
        })(),
        Some(Cmd::BenchPublisher {
            run_id,
            actor_id,
            count,
            size,
            frames_mcap,
            start_delay_ms,
        }) => replay_server::bench::bench_publisher(
            &run_id,
            actor_id,
            count,
            size,
            &frames_mcap,
            Duration::from_millis(start_delay_ms),
        ),
        Some(Cmd::BenchSubscriber {
            run_id,
            id,
            versions,
        }) => replay_server::bench::bench_subscriber(&run_id, id, versions),
    };
    if let Err(e) = result {
        eprintln!("replay-server: error: {e:#}");
        std::process::exit(1);
    }
}
