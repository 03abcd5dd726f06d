//! `actor record-demos`: the scripted expert's demonstrations as an MCAP
//! dataset.
//!
//! Episode `i` resets the scene with seed `S + i` and runs the demonstrator
//! for that split (train: the primary expert, validation: the secondary
//! expert, non-expert: the non-expert behaviours). Each step records the
//! frame and physical state observed *before* the action, the action, and
//! the rewards the step returned.
//!
//! An episode ends when the dense reward has stayed at its final stage
//! (1.25: orange block stacked on pink, released, arm lifted away; paper
//! section 7.4) for `--settle-steps` consecutive steps (default 20, one
//! second at 20 Hz, so every demonstration ends on a run of goal frames),
//! or after `--max-steps` steps (default 500, the evaluation episode
//! length). Its `success` is the evaluation predicate in its final state.

use crate::{ActorError, TaskArg, image_size_arg};
use clap::{Args, ValueEnum};
use demos::{DatasetInfo, DemoStep, DemoWriter, Split};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use sim::expert::{Demonstrator, ScriptedExpert};
use sim::{Env, StackEnv};
use std::path::PathBuf;
use std::time::Instant;

/// The dense reward of the last stage: stacked, released, arm away.
pub const FINAL_STAGE_REWARD: f32 = 1.25;

/// `--split` on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SplitArg {
    /// The primary expert (the demonstrations the agent imitates).
    Train,
    /// The secondary expert (held out).
    Validation,
    /// Non-expert behaviours (negatives for discriminator diagnostics).
    NonExpert,
}

impl SplitArg {
    /// The dataset split.
    pub fn split(self) -> Split {
        match self {
            SplitArg::Train => Split::Train,
            SplitArg::Validation => Split::Validation,
            SplitArg::NonExpert => Split::NonExpert,
        }
    }

    /// Who demonstrates this split.
    pub fn demonstrator(self) -> Demonstrator {
        match self {
            SplitArg::Train => Demonstrator::Primary,
            SplitArg::Validation => Demonstrator::Secondary,
            SplitArg::NonExpert => Demonstrator::NonExpert,
        }
    }
}

/// Arguments of `actor record-demos`.
#[derive(Debug, Clone, Args)]
pub struct RecordArgs {
    /// Scene to record (only `stack` has a scripted expert).
    #[arg(long, value_enum)]
    pub task: TaskArg,
    /// Which demonstrator, and the split written into the file.
    #[arg(long, value_enum)]
    pub split: SplitArg,
    /// Number of episodes.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub episodes: u32,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output MCAP file (replaced if it exists).
    #[arg(long)]
    pub out: PathBuf,
    /// Frame side in pixels.
    #[arg(long, default_value_t = 128, value_parser = image_size_arg)]
    pub image_size: u32,
    /// Steps at the final reward stage that end an episode.
    #[arg(long, default_value_t = 20)]
    pub settle_steps: u32,
    /// Longest episode, in control steps.
    #[arg(long, default_value_t = sim::stack::EVAL_EPISODE_STEPS,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub max_steps: u32,
}

/// The JSON line `record-demos` prints last.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecordSummary {
    pub episodes: u32,
    pub successes: u32,
    pub frames: u64,
    pub seconds: f64,
}

/// Records the dataset, prints the summary line on stdout and returns it.
pub fn run(args: &RecordArgs) -> Result<RecordSummary, ActorError> {
    if args.task != TaskArg::Stack {
        return Err(ActorError::InvalidArgument {
            argument: "task",
            value: args.task.name().to_string(),
            reason: "only `stack` has a scripted expert (the walker's expert is a trained \
                     policy)"
                .to_string(),
        });
    }
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty())
        && !parent.is_dir()
    {
        return Err(ActorError::InvalidArgument {
            argument: "out",
            value: args.out.display().to_string(),
            reason: format!("directory {} does not exist", parent.display()),
        });
    }
    let start = Instant::now();
    let mut env = StackEnv::new(args.image_size)?;
    let info = DatasetInfo {
        task: args.task.name().to_string(),
        width: args.image_size,
        height: args.image_size,
        action_dim: env.action_dim() as u32,
    };
    let mut writer = DemoWriter::create(&args.out, info)?;
    let progress = ProgressBar::new(u64::from(args.episodes)).with_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} episodes, {msg} ({elapsed}, eta {eta})",
        )
        .expect("valid progress template")
        .progress_chars("=> "),
    );
    progress.set_prefix(format!("recording {}", args.split.split()));

    let mut frame = vec![0u8; (args.image_size as usize).pow(2) * 3];
    let mut summary = RecordSummary {
        episodes: args.episodes,
        successes: 0,
        frames: 0,
        seconds: 0.0,
    };
    for index in 0..args.episodes {
        let seed = args.seed.wrapping_add(u64::from(index));
        let outcome = record_episode(args, &mut env, &mut writer, &mut frame, index, seed)?;
        summary.frames += u64::from(outcome.length);
        summary.successes += u32::from(outcome.success);
        tracing::debug!(
            index,
            seed,
            length = outcome.length,
            success = outcome.success,
            "episode"
        );
        progress.set_message(format!("{} successes", summary.successes));
        progress.inc(1);
    }
    writer.finish()?;
    progress.finish_and_clear();
    summary.seconds = (start.elapsed().as_secs_f64() * 1000.0).round() / 1000.0;
    println!(
        "{}",
        serde_json::to_string(&summary).expect("summary serialises")
    );
    Ok(summary)
}

struct Outcome {
    length: u32,
    success: bool,
}

fn record_episode(
    args: &RecordArgs,
    env: &mut StackEnv,
    writer: &mut DemoWriter,
    frame: &mut [u8],
    index: u32,
    seed: u64,
) -> Result<Outcome, ActorError> {
    env.reset(seed);
    let mut expert = ScriptedExpert::new(args.split.demonstrator(), seed);
    writer.begin_episode(index, args.split.split(), seed)?;
    let mut settled = 0u32;
    let mut success = env.evaluate().success;
    let mut length = 0u32;
    while length < args.max_steps && settled < args.settle_steps.max(1) {
        env.render(frame)?;
        let state = env.physical_state();
        let action = expert.act(env);
        let result = env.step(&action);
        writer.write_step(&DemoStep {
            frame,
            action: &action,
            qpos: &state.qpos,
            qvel: &state.qvel,
            block_poses: &state.block_poses,
            sparse_reward: result.sparse_reward,
            dense_reward: result.dense_reward,
        })?;
        length += 1;
        success = result.success;
        settled = if result.dense_reward >= FINAL_STAGE_REWARD {
            settled + 1
        } else {
            0
        };
    }
    writer.end_episode(success)?;
    Ok(Outcome { length, success })
}
