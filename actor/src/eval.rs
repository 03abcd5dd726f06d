//! `actor eval`: a checkpoint's policy on held-out episodes, offline.
//!
//! ```text
//! actor eval --config F --checkpoint DIR --episodes N --seed S [--json] [--video OUT.mcap]
//! ```
//!
//! Loads the policy of `DIR` (a learner checkpoint or a policy-only one:
//! see [`crate::policy`]) for the networks of config `F` and runs it for `N`
//! episodes of `eval.episode_steps` steps of the config's task, with the
//! config's observation (pixels or state). The acting loop is the one of
//! `actor run --eval` ([`Actor`], with a sink that publishes nothing): the
//! deterministic policy `pi(s)`, no exploration noise, no early
//! termination.
//!
//! # Seeds
//!
//! Episode `i` starts from [`eval_episode_seed`]`(S, i)`. Every evaluation
//! seed has [`crate::run::EVAL_SEED_BIT`] set and every training episode's
//! seed has it clear, so no evaluated initial state is one the agent trained
//! from (nor a demonstration's: `record-demos` seeds are small numbers).
//! `--seed <run.seed>` replays the episodes the run's evaluation actor ran.
//!
//! # Output
//!
//! One line on stdout; with `--json` a JSON object ([`EvalSummary`]):
//! `episodes`, `success_rate` (the task's success predicate in the final
//! state), `mean_return` (the summed dense reward: the walker's reward, the
//! Jaco's staged reward), `mean_dense_stage` (the highest dense stage
//! reached; Jaco, `null` for the walker), `mean_velocity` (the torso's mean
//! forward velocity in m/s; walker, `null` for Jaco), `checkpoint` (the one
//! loaded), `seed`, `learner_step`, `task`, `observation`,
//! `episode_steps`, and `per_episode`: each episode's `seed`, `success`,
//! `return`, `dense_stage` (Jaco) and `mean_velocity` (walker), in order,
//! so that a comparison can count episodes (how many reached a stage)
//! rather than read it back from a mean.
//!
//! # Video
//!
//! `--video OUT.mcap` writes the episodes as a dataset of the demos crate
//! (the writer `record-demos` uses): frames on `/camera/rgb` as
//! `foxglove.RawImage`, 20 Hz log times, so Foxglove plays it as it is.
//! Each episode is written with its seed and success under the split
//! `non-expert` (policy rollouts, not demonstrations); each step holds the
//! frame of `s_t` (rendered at `env.image_size`, also when the policy sees
//! the state vector), the physical state, the action `pi(s_t)` and the
//! rewards of that step. The final observation has no action and is not
//! written, as in `record-demos`.

use crate::ActorError;
use crate::run::{Actor, Episode, EpisodeOutcome, NullSink, eval_episode_seed};
use clap::Args;
use demos::{DatasetInfo, DemoStep, DemoWriter, Split};
use protocol::config::{Config, Observation, Task};
use serde::Serialize;
use std::path::PathBuf;

/// Arguments of `actor eval`.
#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// Run config (TOML): the task, the observation and the networks.
    #[arg(long)]
    pub config: PathBuf,
    /// A learner checkpoint directory (`RUN_DIR/checkpoint`), one of its
    /// checkpoints (`step-NNN`), or a policy-only checkpoint (`actor
    /// export-policy`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Number of episodes.
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub episodes: u32,
    /// Seed of the episode series (never a training episode's seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Write the episodes' frames to this MCAP file (replaced if it exists).
    #[arg(long)]
    pub video: Option<PathBuf>,
}

/// What `actor eval` prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalSummary {
    pub episodes: u32,
    /// Fraction of episodes whose final state satisfies the task's success
    /// predicate.
    pub success_rate: f64,
    /// Mean over episodes of the summed dense reward.
    pub mean_return: f64,
    /// Jaco: mean over episodes of the highest dense stage reached.
    pub mean_dense_stage: Option<f64>,
    /// Walker: mean over episodes of the torso's mean forward velocity (m/s).
    pub mean_velocity: Option<f64>,
    pub checkpoint: PathBuf,
    pub seed: u64,
    /// Learner steps of the checkpoint's parameters.
    pub learner_step: u64,
    pub task: &'static str,
    pub observation: &'static str,
    pub episode_steps: u32,
    /// Each episode's figures, in episode order.
    pub per_episode: Vec<EvalEpisode>,
}

/// One evaluation episode of [`EvalSummary::per_episode`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalEpisode {
    /// The episode's seed ([`eval_episode_seed`]).
    pub seed: u64,
    pub success: bool,
    /// The summed dense reward.
    #[serde(rename = "return")]
    pub dense_return: f64,
    /// Jaco: the highest dense stage reached.
    pub dense_stage: Option<f64>,
    /// Walker: the torso's mean forward velocity (m/s).
    pub mean_velocity: Option<f64>,
}

impl EvalSummary {
    /// The line printed without `--json`.
    pub fn readable(&self) -> String {
        let mut line = format!(
            "{} ({}): {} episodes of {} steps, success rate {:.3}, mean return {:.3}",
            self.task,
            self.observation,
            self.episodes,
            self.episode_steps,
            self.success_rate,
            self.mean_return
        );
        if let Some(stage) = self.mean_dense_stage {
            line += &format!(", mean dense stage {stage:.3}");
        }
        if let Some(v) = self.mean_velocity {
            line += &format!(", mean velocity {v:.3} m/s");
        }
        line += &format!(
            " (checkpoint {}, learner step {}, seed {})",
            self.checkpoint.display(),
            self.learner_step,
            self.seed
        );
        line
    }
}

/// `--video`: the frames of `s_t` and the step taken from it.
struct Video {
    writer: DemoWriter,
    frame: Vec<u8>,
    physical: sim::PhysicalState,
}

impl Video {
    fn create(
        path: &std::path::Path,
        config: &Config,
        action_dim: usize,
    ) -> Result<Self, ActorError> {
        let size = config.env.image_size;
        let info = DatasetInfo {
            task: task_name(config.env.task).to_string(),
            width: size,
            height: size,
            action_dim: action_dim as u32,
        };
        Ok(Self {
            writer: DemoWriter::create(path, info)?,
            frame: vec![0; (size as usize).pow(2) * 3],
            physical: sim::PhysicalState::default(),
        })
    }

    /// Renders `s_t` before the step.
    fn capture(&mut self, env: &mut dyn sim::Env) -> Result<(), ActorError> {
        env.render(&mut self.frame)?;
        self.physical = env.physical_state();
        Ok(())
    }

    /// Writes `s_t` with the action taken in it and the step's rewards.
    fn write(&mut self, episode: &Episode, action_dim: usize) -> Result<(), ActorError> {
        let result = episode.last_result();
        self.writer.write_step(&DemoStep {
            frame: &self.frame,
            action: &episode.last_action()[..action_dim],
            qpos: &self.physical.qpos,
            qvel: &self.physical.qvel,
            block_poses: &self.physical.block_poses,
            sparse_reward: result.sparse_reward,
            dense_reward: result.dense_reward,
        })?;
        Ok(())
    }
}

fn task_name(task: Task) -> &'static str {
    match task {
        Task::Stack => "stack",
        Task::Walker => "walker",
    }
}

/// Runs `actor eval`, prints its line on stdout and returns the summary.
pub fn run(args: &EvalArgs) -> Result<EvalSummary, ActorError> {
    let config = Config::from_file(&args.config)?;
    agent::select_backend(&config, 1)?;
    let policy = crate::policy::load(&args.checkpoint, &config)?;
    let networks = policy.networks(&config)?;
    let steps = config.eval.episode_steps;
    let mut actor = Actor::new(
        crate::policy::policy_config(&config),
        NullSink::new(config.transition_payload_len()),
        0,
        true,
    )?;
    actor.set_policy(networks);
    let action_dim = actor.action_dim();
    let mut video = match &args.video {
        Some(path) => Some(Video::create(path, &config, action_dim)?),
        None => None,
    };
    let mut outcomes = Vec::with_capacity(args.episodes as usize);
    for index in 0..args.episodes {
        let seed = eval_episode_seed(args.seed, u64::from(index));
        let mut episode = actor.begin_episode(seed);
        if let Some(v) = &mut video {
            v.writer.begin_episode(index, Split::NonExpert, seed)?;
        }
        while !episode.done {
            if let Some(v) = &mut video {
                v.capture(actor.env_mut())?;
            }
            actor.step(&mut episode, steps)?;
            if let Some(v) = video.as_mut().filter(|_| !episode.done) {
                v.write(&episode, action_dim)?;
            }
        }
        if let Some(v) = &mut video {
            v.writer.end_episode(episode.outcome.success)?;
        }
        tracing::info!(
            index,
            seed,
            success = episode.outcome.success,
            dense_stage = episode.outcome.dense_stage,
            dense_return = episode.outcome.dense_return,
            mean_velocity = episode.outcome.mean_velocity,
            "evaluation episode"
        );
        outcomes.push(episode.outcome);
    }
    if let Some(v) = video {
        v.writer.finish()?;
    }
    let n = f64::from(args.episodes);
    let mean = |f: fn(&EpisodeOutcome) -> f64| outcomes.iter().map(f).sum::<f64>() / n;
    let task = config.env.task;
    let summary = EvalSummary {
        episodes: args.episodes,
        success_rate: mean(|o| f64::from(u8::from(o.success))),
        mean_return: mean(|o| f64::from(o.dense_return)),
        mean_dense_stage: (task == Task::Stack).then(|| mean(|o| f64::from(o.dense_stage))),
        mean_velocity: (task == Task::Walker).then(|| mean(|o| o.mean_velocity.unwrap_or(0.0))),
        checkpoint: policy.path,
        seed: args.seed,
        learner_step: policy.learner_step,
        task: task_name(task),
        observation: match config.env.observation {
            Observation::Pixels => "pixels",
            Observation::State => "state",
        },
        episode_steps: steps,
        per_episode: outcomes
            .iter()
            .zip(0..)
            .map(|(o, index)| EvalEpisode {
                seed: eval_episode_seed(args.seed, index),
                success: o.success,
                dense_return: f64::from(o.dense_return),
                dense_stage: (task == Task::Stack).then_some(f64::from(o.dense_stage)),
                mean_velocity: (task == Task::Walker).then(|| o.mean_velocity.unwrap_or(0.0)),
            })
            .collect(),
    };
    if args.json {
        println!(
            "{}",
            serde_json::to_string(&summary).expect("summary serialises")
        );
    } else {
        println!("actor eval: {}", summary.readable());
    }
    Ok(summary)
}
