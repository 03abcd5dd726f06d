//! `actor bench`: physics, rendering and acting throughput, single-threaded.
//!
//! The simulator's figures come from [`sim::bench::run`]; the actor runtime
//! adds its own (acting with and without publishing transitions) through
//! [`runtime_figures`].

use crate::{ActorError, TaskArg, image_size_arg};
use clap::Args;
use serde_json::{Map, Value};

/// Arguments of `actor bench`.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Scene to measure.
    #[arg(long, value_enum)]
    pub task: TaskArg,
    /// Print only one JSON line with every figure.
    #[arg(long)]
    pub json: bool,
    /// Frame side in pixels (default: 128 for stack, 64 for walker).
    #[arg(long, value_parser = image_size_arg)]
    pub image_size: Option<u32>,
    /// Seconds spent measuring each figure.
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
    /// Also measure what this config's `imitation.cpc_condition_k` adds to
    /// an acting step (its task and frame size then come from the config;
    /// `--task` must name the same task): `step_ms_condition_off/on`,
    /// `conditioning_overhead`.
    #[arg(long, value_name = "FILE")]
    pub cpc_config: Option<std::path::PathBuf>,
}

/// HOOK for the actor runtime (`run.rs`): figures of the acting loop with
/// transitions published to the replay server and without (for example
/// `env_steps_per_s_publish_on` and `env_steps_per_s_publish_off`),
/// measured in the same bench run. The fields returned are merged into the
/// bench's JSON line. None exist until the runtime lands.
pub fn runtime_figures(args: &BenchArgs) -> Result<Map<String, Value>, ActorError> {
    let size = args
        .image_size
        .unwrap_or_else(|| args.task.default_image_size());
    let figures = crate::run::transport_overhead(args.task.task(), size, args.seconds * 2.0)?;
    match serde_json::to_value(figures).expect("figures serialise") {
        Value::Object(m) => Ok(m),
        _ => unreachable!("TransportOverhead serialises as an object"),
    }
}

/// Measures every figure, prints them (one JSON line with `--json`) and
/// returns the JSON object.
pub fn run(args: &BenchArgs) -> Result<Map<String, Value>, ActorError> {
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        return Err(ActorError::InvalidArgument {
            argument: "seconds",
            value: args.seconds.to_string(),
            reason: "must be a positive number of seconds".to_string(),
        });
    }
    let size = args
        .image_size
        .unwrap_or_else(|| args.task.default_image_size());
    let figures = sim::bench::run(args.task.task(), size, args.seconds)?;
    let Value::Object(mut report) =
        serde_json::to_value(&figures).expect("bench figures serialise")
    else {
        unreachable!("BenchFigures serialises as an object");
    };
    report.extend(runtime_figures(args)?);
    if let Some(path) = &args.cpc_config {
        let config = protocol::Config::from_file(path)?;
        if config.env.task != args.task.task() {
            return Err(ActorError::InvalidArgument {
                argument: "cpc-config",
                value: path.display().to_string(),
                reason: format!(
                    "its env.task is {:?}, --task names {:?}",
                    config.env.task,
                    args.task.task()
                ),
            });
        }
        let figures = crate::run::conditioning_overhead(&config, path, args.seconds * 2.0)?;
        match serde_json::to_value(figures).expect("figures serialise") {
            Value::Object(m) => report.extend(m),
            _ => unreachable!("ConditioningOverhead serialises as an object"),
        }
    }
    if args.json {
        println!("{}", Value::Object(report.clone()));
    } else {
        for (key, value) in &report {
            println!("{key:>24}  {value}");
        }
    }
    Ok(report)
}
