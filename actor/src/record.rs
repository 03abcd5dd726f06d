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
//!
//! # The walker (`--task walker --policy DIR --config FILE`)
//!
//! The walker's expert is a trained policy (paper section 7.6: D4PG from
//! proprioceptive state to match a target velocity): `--policy` is the
//! checkpoint directory of a `learner train` run (`RUN_DIR/checkpoint`, the
//! newest checkpoint in it; or any checkpoint [`crate::policy::load`]
//! reads, a policy-only one included) and `--config` that run's config (its
//! networks, `env.observation = "state"` and `env.target_speed`). Each
//! episode runs the deterministic policy `pi(state)` (no noise) for
//! `--max-steps` steps (default `env.episode_steps`, 300 in
//! configs/walker.toml) and records the 64x64 frames (`--image-size`) with
//! the state, action and reward of each step; `success` is the walker's
//! predicate (at or above the target speed while standing) at the last
//! step. The split is written as given.

use crate::{ActorError, TaskArg, image_size_arg};
use agent::ActingNetworks;
use clap::{Args, ValueEnum};
use demos::{DatasetInfo, DemoStep, DemoWriter, Split};
use indicatif::{ProgressBar, ProgressStyle};
use protocol::config::{Config, Observation, Task};
use serde::Serialize;
use sim::expert::{Demonstrator, ScriptedExpert};
use sim::{Env, StackEnv, WalkerEnv};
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
    /// Longest episode, in control steps (default: 500 for stack; the
    /// config's env.episode_steps for walker).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_steps: Option<u32>,
    /// Walker: checkpoint directory of the trained state policy
    /// (`RUN_DIR/checkpoint` of a `learner train` run).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Walker: the config the policy was trained with (e.g. configs/walker.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// The JSON line `record-demos` prints last.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecordSummary {
    pub episodes: u32,
    pub successes: u32,
    pub frames: u64,
    pub seconds: f64,
    /// Walker: the mean over episodes of the torso's mean forward velocity
    /// (m/s) and of the episode return (absent for stack).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_velocity: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_return: Option<f64>,
}

/// Records the dataset, prints the summary line on stdout and returns it.
pub fn run(args: &RecordArgs) -> Result<RecordSummary, ActorError> {
    check_out_dir(args)?;
    match args.task {
        TaskArg::Stack => record_stack(args),
        TaskArg::Walker => record_walker(args),
    }
}

fn check_out_dir(args: &RecordArgs) -> Result<(), ActorError> {
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty())
        && !parent.is_dir()
    {
        return Err(ActorError::InvalidArgument {
            argument: "out",
            value: args.out.display().to_string(),
            reason: format!("directory {} does not exist", parent.display()),
        });
    }
    Ok(())
}

fn progress_bar(args: &RecordArgs) -> ProgressBar {
    let progress = ProgressBar::new(u64::from(args.episodes)).with_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} episodes, {msg} ({elapsed}, eta {eta})",
        )
        .expect("valid progress template")
        .progress_chars("=> "),
    );
    progress.set_prefix(format!("recording {}", args.split.split()));
    progress
}

fn record_stack(args: &RecordArgs) -> Result<RecordSummary, ActorError> {
    if let Some(policy) = &args.policy {
        return Err(ActorError::InvalidArgument {
            argument: "policy",
            value: policy.display().to_string(),
            reason: "the stack task records its scripted expert".to_string(),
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
    let progress = progress_bar(args);

    let mut frame = vec![0u8; (args.image_size as usize).pow(2) * 3];
    let mut summary = RecordSummary {
        episodes: args.episodes,
        successes: 0,
        frames: 0,
        seconds: 0.0,
        mean_velocity: None,
        mean_return: None,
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
    finish(writer, progress, summary, start)
}

fn finish(
    writer: DemoWriter,
    progress: ProgressBar,
    mut summary: RecordSummary,
    start: Instant,
) -> Result<RecordSummary, ActorError> {
    writer.finish()?;
    progress.finish_and_clear();
    summary.seconds = (start.elapsed().as_secs_f64() * 1000.0).round() / 1000.0;
    println!(
        "{}",
        serde_json::to_string(&summary).expect("summary serialises")
    );
    Ok(summary)
}

/// The walker's trained state policy, from a learner checkpoint.
fn load_walker_policy(args: &RecordArgs) -> Result<(Config, ActingNetworks, u64), ActorError> {
    let missing = |argument: &'static str| ActorError::InvalidArgument {
        argument,
        value: String::new(),
        reason: "the walker has no scripted expert: its expert is a trained policy; give \
                 --policy (a checkpoint directory) and --config (the config it was trained \
                 with)"
            .to_string(),
    };
    let policy = args.policy.as_ref().ok_or_else(|| missing("policy"))?;
    let config_path = args.config.as_ref().ok_or_else(|| missing("config"))?;
    let config = Config::from_file(config_path)?;
    if config.env.task != Task::Walker || config.env.observation != Observation::State {
        return Err(ActorError::InvalidArgument {
            argument: "config",
            value: config_path.display().to_string(),
            reason: "needs env.task = \"walker\" and env.observation = \"state\"".to_string(),
        });
    }
    let policy = crate::policy::load(policy, &config)?;
    let acting = policy.networks(&config)?;
    Ok((config, acting, policy.learner_step))
}

fn record_walker(args: &RecordArgs) -> Result<RecordSummary, ActorError> {
    let start = Instant::now();
    let (config, mut policy, step) = load_walker_policy(args)?;
    tracing::info!(
        policy = %args.policy.as_ref().expect("checked").display(),
        learner_step = step,
        target_speed = config.env.target_speed,
        "walker policy loaded"
    );
    let mut env = WalkerEnv::new(args.image_size)?;
    env.set_target_speed(config.env.target_speed);
    let info = DatasetInfo {
        task: args.task.name().to_string(),
        width: args.image_size,
        height: args.image_size,
        action_dim: env.action_dim() as u32,
    };
    let mut writer = DemoWriter::create(&args.out, info)?;
    let progress = progress_bar(args);
    let max_steps = args.max_steps.unwrap_or(config.env.episode_steps);
    let mut frame = vec![0u8; (args.image_size as usize).pow(2) * 3];
    let mut state = vec![0.0f32; protocol::config::state_dim(Task::Walker)];
    let mut state_bytes = vec![0u8; config.observation_len()];
    let mut summary = RecordSummary {
        episodes: args.episodes,
        successes: 0,
        frames: 0,
        seconds: 0.0,
        mean_velocity: None,
        mean_return: None,
    };
    let (mut velocity_sum, mut return_sum) = (0.0, 0.0);
    for index in 0..args.episodes {
        let seed = args.seed.wrapping_add(u64::from(index));
        env.reset(seed);
        let mut episode_return = 0.0;
        writer.begin_episode(index, args.split.split(), seed)?;
        let mut success = false;
        let mut distance = 0.0;
        for _ in 0..max_steps {
            env.render(&mut frame)?;
            env.state(&mut state);
            agent::networks::state_to_bytes(&state, &mut state_bytes);
            let action = policy.act(&state_bytes)?.to_vec();
            let physical = env.physical_state();
            let result = env.step(&action);
            distance += env.forward_velocity().unwrap_or(0.0);
            writer.write_step(&DemoStep {
                frame: &frame,
                action: &action,
                qpos: &physical.qpos,
                qvel: &physical.qvel,
                block_poses: &physical.block_poses,
                sparse_reward: result.sparse_reward,
                dense_reward: result.dense_reward,
            })?;
            success = result.success;
            episode_return += f64::from(result.dense_reward);
        }
        writer.end_episode(success)?;
        summary.frames += u64::from(max_steps);
        summary.successes += u32::from(success);
        let mean_velocity = distance / f64::from(max_steps);
        velocity_sum += mean_velocity;
        return_sum += episode_return;
        tracing::debug!(
            index,
            seed,
            success,
            mean_velocity,
            episode_return,
            "episode"
        );
        progress.set_message(format!(
            "{} at the target speed at the end",
            summary.successes
        ));
        progress.inc(1);
    }
    let n = f64::from(args.episodes);
    summary.mean_velocity = Some(velocity_sum / n);
    summary.mean_return = Some(return_sum / n);
    finish(writer, progress, summary, start)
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
    let max_steps = args.max_steps.unwrap_or(sim::stack::EVAL_EPISODE_STEPS);
    while length < max_steps && settled < args.settle_steps.max(1) {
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
