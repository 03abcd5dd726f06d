//! The actor process and its offline tools.
//!
//! Subcommands (exact names; scripts and tests call them):
//! - `record-demos`: run the scripted expert and write an MCAP demonstration
//!   dataset ([`record`]).
//! - `render`: the agent's view of an environment's first frame as PNG
//!   ([`preview`]).
//! - `bench`: physics, rendering and acting throughput ([`bench`]).
//! - `run`: one actor process of a distributed run ([`run`]).
//! - `eval`: a checkpoint's deterministic policy on held-out episodes, as
//!   one summary line, optionally an MCAP video ([`eval`]).
//! - `export-policy`: a learner checkpoint's policy as a small policy-only
//!   checkpoint ([`policy`]).

pub mod bench;
pub mod eval;
pub mod policy;
pub mod preview;
pub mod record;
pub mod run;

use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

/// Command line of the `actor` binary.
#[derive(Debug, Parser)]
#[command(
    name = "actor",
    version,
    about = "Actor process: environments, pixels, demonstrations"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// The actor's subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Record demonstrations of the scripted expert into an MCAP file.
    RecordDemos(record::RecordArgs),
    /// Render the agent's view of the first frame of an episode to PNG.
    Render(preview::RenderArgs),
    /// Measure physics, rendering and acting throughput.
    Bench(bench::BenchArgs),
    /// One actor of a distributed run: act, publish transitions, pick up parameters.
    Run(run::RunArgs),
    /// Evaluate a checkpoint's deterministic policy on held-out episodes.
    Eval(eval::EvalArgs),
    /// Write a learner checkpoint's policy as a policy-only checkpoint.
    ExportPolicy(policy::ExportArgs),
}

/// Errors of the actor's commands.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Sim(#[from] sim::SimError),
    #[error(transparent)]
    Demos(#[from] demos::DemoError),
    #[error(transparent)]
    Run(#[from] run::RunError),
    #[error(transparent)]
    Config(#[from] protocol::ConfigError),
    #[error("policy: {0}")]
    Agent(#[from] agent::AgentError),
    #[error("cannot write PNG {path}: {source}")]
    Png {
        path: PathBuf,
        #[source]
        source: png::EncodingError,
    },
    /// (The cause names the file and the tensor; `main` prints the chain.)
    #[error("checkpoint {path}")]
    Checkpoint {
        path: PathBuf,
        #[source]
        source: agent::AgentError,
    },
    #[error("checkpoint {path}: {reason}")]
    NotACheckpoint { path: PathBuf, reason: String },
    #[error("cannot read {path}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot create {path}: {source}")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("--{argument} {value}: {reason}")]
    InvalidArgument {
        argument: &'static str,
        value: String,
        reason: String,
    },
}

/// Runs one subcommand.
pub fn run(cli: Cli) -> Result<(), ActorError> {
    match cli.command {
        Command::RecordDemos(args) => record::run(&args).map(|_| ()),
        Command::Render(args) => preview::run(&args).map(|_| ()),
        Command::Bench(args) => bench::run(&args).map(|_| ()),
        Command::Run(args) => run::run(&args).map_err(ActorError::from),
        Command::Eval(args) => eval::run(&args).map(|_| ()),
        Command::ExportPolicy(args) => policy::export(&args).map(|_| ()),
    }
}

/// `--task` on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TaskArg {
    /// Kinova Jaco: orange block onto pink block.
    Stack,
    /// Planar walker running at a target velocity.
    Walker,
}

impl TaskArg {
    /// The config type the simulator takes.
    pub fn task(self) -> protocol::config::Task {
        match self {
            TaskArg::Stack => protocol::config::Task::Stack,
            TaskArg::Walker => protocol::config::Task::Walker,
        }
    }

    /// The name written into datasets and reports.
    pub fn name(self) -> &'static str {
        match self {
            TaskArg::Stack => "stack",
            TaskArg::Walker => "walker",
        }
    }

    /// The paper's frame size for the task: 128 for Jaco, 64 for walker.
    pub fn default_image_size(self) -> u32 {
        match self {
            TaskArg::Stack => 128,
            TaskArg::Walker => sim::walker::DEFAULT_IMAGE_SIZE,
        }
    }
}

/// Frame sizes the renderer accepts.
pub(crate) fn image_size_arg(s: &str) -> Result<u32, String> {
    let size: u32 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a positive integer"))?;
    if (8..=4096).contains(&size) {
        Ok(size)
    } else {
        Err(format!("{size} is outside 8..=4096"))
    }
}
