//! `learner`: the learner process (thin binary over the library).

use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "learner", about = "The learner: D4PG + the minimal adversary")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Time one full update (critic + policy + D) on a synthetic batch.
    Bench {
        /// Run config (TOML); the default profile when omitted.
        #[arg(long)]
        config: Option<PathBuf>,
        /// End with one JSON line of figures.
        #[arg(long)]
        json: bool,
        /// Override `d4pg.batch_size` (for slow profiles).
        #[arg(long)]
        batch_size: Option<usize>,
        /// Timed updates (after one warm-up); chosen for ~10 s when omitted.
        #[arg(long)]
        iters: Option<usize>,
        /// Override `learner.threads`.
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Train: the learner process of a run (the `lockstep` binary runs it beside an actor and the replay server in one process).
    Train(learner::train::TrainArgs),
    /// Print values of a validated config, one per line (for scripts).
    ConfigGet(learner::train::tools::ConfigGetArgs),
    /// Write a copy of a config with values replaced (for scripts).
    ConfigSet(learner::train::tools::ConfigSetArgs),
    /// Remove the shared memory dead processes of a run left behind.
    Cleanup(learner::train::tools::CleanupArgs),
    /// Merge a run directory's stats files into summary.json.
    Summarize(learner::train::summary::SummarizeArgs),
    /// One line on a run in progress (or, with --final, its headline figures).
    Status(learner::train::status::StatusArgs),
    /// Behaviour cloning on the demonstrations' frames and actions (the baseline).
    Bc(learner::bc::BcArgs),
    /// Contrastive predictive coding on the demonstrations' frames alone.
    Cpc(learner::cpc::CpcArgs),
    /// The paper's Figure 5: a CPC model's prediction matrices on expert and non-expert episodes.
    CpcMatrix(learner::cpc::CpcMatrixArgs),
}

fn main() {
    if let Err(error) = run() {
        // One line: the error and its causes, separated by colons.
        eprintln!("learner: error: {error:#}");
        std::process::exit(1);
    }
}

fn run() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Bench {
            config,
            json,
            batch_size,
            iters,
            threads,
        } => {
            let (mut cfg, profile) = match &config {
                Some(path) => (
                    protocol::Config::from_file(path)?,
                    path.file_stem()
                        .map_or("custom".into(), |s| s.to_string_lossy().into_owned()),
                ),
                None => (protocol::Config::default(), "default".to_string()),
            };
            if let Some(b) = batch_size {
                cfg.d4pg.batch_size = b;
            }
            if let Some(t) = threads {
                cfg.learner.threads = t;
            }
            let options = learner::bench::BenchOptions {
                profile,
                json,
                iters,
            };
            learner::bench::run_bench_with(&cfg, &options)?;
        }
        Command::Train(args) => learner::train::run(&args)?,
        Command::ConfigGet(args) => {
            for value in learner::train::tools::config_get(&args.config, &args.keys)? {
                println!("{value}");
            }
        }
        Command::ConfigSet(args) => {
            learner::train::tools::config_set(&args.config, &args.out, &args.assignments)?
        }
        Command::Cleanup(args) => {
            let cleaned = learner::train::tools::cleanup(&args)?;
            println!("{cleaned}");
        }
        Command::Summarize(args) => {
            let summary = learner::train::summary::summarize(&args)?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::Bc(args) => {
            let summary = learner::bc::run(&args)?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::Cpc(args) => {
            let summary = learner::cpc::run(&args)?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::CpcMatrix(args) => {
            let summary = learner::cpc::run_matrix(&args)?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::Status(args) => {
            if args.final_figures {
                let line = learner::train::status::final_line(&args.run_dir).ok_or_else(|| {
                    anyhow::anyhow!("no readable summary.json in {}", args.run_dir.display())
                })?;
                println!("{line}");
            } else {
                println!("{}", learner::train::status::status_line(&args.run_dir));
            }
        }
    }
    Ok(())
}
