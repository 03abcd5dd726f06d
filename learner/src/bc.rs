//! `learner bc --config F --out DIR`: behaviour cloning on the
//! demonstrations' frames and actions (the paper's section 7.2 baseline;
//! the network is [`agent::bc::BcNetwork`]).
//!
//! Training windows of `--seq-len` consecutive steps are drawn uniformly
//! from the train split of `run.demos` (its first
//! `imitation.max_demo_episodes`, as for the discriminators), `--batch` of
//! them per step, each from a zero LSTM state. The validation loss is the
//! mean over fixed windows of the validation episodes: the validation split
//! of `--validation FILE` (the other demonstrator, `actor record-demos
//! --split validation`), else of `run.demos`, else the last tenth of the
//! train episodes held out (the JSON line says which). `DIR` receives a
//! policy-only checkpoint (`policy.blob`, `policy.json`, as `actor
//! export-policy` writes) that `actor eval` runs with the LSTM state carried
//! through each episode, and the config.

use crate::demo_windows::{sample_windows, train_and_validation, write_file};
use agent::bc::BcNetwork;
use indicatif::{ProgressBar, ProgressStyle};
use protocol::Config;
use rand::SeedableRng;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// Errors of `learner bc` (those of every training on demonstration windows).
pub use crate::demo_windows::WindowsError as BcError;

/// Arguments of `learner bc`.
#[derive(Debug, Clone, clap::Args)]
pub struct BcArgs {
    /// Run config (TOML): the task, the encoder, `run.demos`, `d4pg.actor_lr`.
    #[arg(long)]
    pub config: PathBuf,
    /// Output directory (created): policy.blob, policy.json, config.toml.
    #[arg(long)]
    pub out: PathBuf,
    /// Training steps (Adam updates).
    #[arg(long, default_value_t = 2_000)]
    pub steps: u64,
    /// Windows per step.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Steps per window (backpropagation through time over them).
    #[arg(long, default_value_t = 20)]
    pub seq_len: usize,
    /// Validation demonstrations (their validation split).
    #[arg(long)]
    pub validation: Option<PathBuf>,
    /// Steps between validation losses (and progress messages).
    #[arg(long, default_value_t = 200)]
    pub eval_every: u64,
    /// Seed of the initialisation and the window sampling (default run.seed).
    #[arg(long)]
    pub seed: Option<u64>,
}

/// The final JSON line.
#[derive(Debug, Clone, Serialize)]
pub struct BcSummary {
    pub steps: u64,
    pub train_loss: f32,
    pub validation_loss: f32,
    /// Where the validation episodes came from.
    pub validation: String,
    pub train_episodes: usize,
    pub validation_episodes: usize,
    pub seconds: f64,
    pub out: PathBuf,
}

/// Trains and writes the checkpoint; prints progress to stderr and returns
/// the summary (the caller prints it as the final JSON line).
pub fn run(args: &BcArgs) -> Result<BcSummary, BcError> {
    let config = Config::from_file(&args.config)?;
    for (what, v) in [
        ("--steps", args.steps as usize),
        ("--batch", args.batch),
        ("--seq-len", args.seq_len),
        ("--eval-every", args.eval_every as usize),
    ] {
        if v == 0 {
            return Err(BcError::Zero { what });
        }
    }
    let backend = agent::select_backend(&config, config.learner.threads)?;
    tracing::info!(backend = backend.backend.name(), precision = backend.precision.name(), detail = %backend.detail, "math backend");
    let started = Instant::now();
    let t = args.seq_len;
    let (train, validation, source) = train_and_validation(&config, args.validation.as_deref(), t)?;
    let seed = args.seed.unwrap_or(config.run.seed);
    let mut net = BcNetwork::new(&config, seed)?;
    let a = net.action_dim();
    let size = config.env.image_size as usize;
    let frame_bytes = size * size * 3;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xbc);
    let (mut frames, mut actions) = (Vec::new(), Vec::new());

    // Fixed validation windows, the same at every evaluation.
    let mut vrng = rand_chacha::ChaCha8Rng::seed_from_u64(0x7a11d);
    let val_batches: Vec<(Vec<u8>, Vec<f32>)> = (0..8)
        .map(|_| {
            let (mut f, mut x) = (Vec::new(), Vec::new());
            sample_windows(
                &validation,
                t,
                args.batch,
                frame_bytes,
                a,
                &mut vrng,
                &mut f,
                &mut x,
            );
            (f, x)
        })
        .collect();
    let validate = |net: &mut BcNetwork| -> Result<f32, BcError> {
        let mut sum = 0.0;
        for (f, x) in &val_batches {
            sum += net.fit(f, x, t, args.batch, false)?;
        }
        Ok(sum / val_batches.len() as f32)
    };

    let progress = ProgressBar::new(args.steps).with_style(
        ProgressStyle::with_template(
            "bc [{bar:30}] {pos}/{len} steps, {msg} ({elapsed}, eta {eta})",
        )
        .expect("valid progress template")
        .progress_chars("=> "),
    );
    let mut train_loss = f32::NAN;
    let mut recent = 0.0f32;
    let mut val_loss = validate(&mut net)?;
    progress.set_message(format!("validation loss {val_loss:.4}"));
    for step in 1..=args.steps {
        sample_windows(
            &train,
            t,
            args.batch,
            frame_bytes,
            a,
            &mut rng,
            &mut frames,
            &mut actions,
        );
        let loss = net.fit(&frames, &actions, t, args.batch, true)?;
        recent += loss;
        if step % args.eval_every == 0 || step == args.steps {
            let n = if step % args.eval_every == 0 {
                args.eval_every
            } else {
                step % args.eval_every
            };
            train_loss = recent / n as f32;
            recent = 0.0;
            val_loss = validate(&mut net)?;
            progress.set_message(format!(
                "train loss {train_loss:.4}, validation loss {val_loss:.4}"
            ));
            tracing::info!(step, train_loss, validation_loss = val_loss, "bc");
        }
        progress.inc(1);
    }
    progress.finish();

    std::fs::create_dir_all(&args.out).map_err(|source| BcError::Write {
        path: args.out.clone(),
        source,
    })?;
    let blob = net.to_blob(args.steps)?;
    write_file(&args.out.join(agent::policy_file::POLICY_BLOB), &blob)?;
    let manifest = agent::policy_file::PolicyManifest {
        format: agent::policy_file::POLICY_FORMAT,
        learner_step: args.steps,
        blob_layout_version: agent::PARAM_BLOB_VERSION,
        exported_from: args.config.clone(),
        config: config.clone(),
    };
    write_file(
        &args.out.join(agent::policy_file::POLICY_MANIFEST),
        &serde_json::to_vec_pretty(&manifest).expect("manifest serialises"),
    )?;
    let copy = args.out.join("config.toml");
    std::fs::copy(&args.config, &copy).map_err(|source| BcError::Write { path: copy, source })?;
    Ok(BcSummary {
        steps: args.steps,
        train_loss,
        validation_loss: val_loss,
        validation: source,
        train_episodes: train.len(),
        validation_episodes: validation.len(),
        seconds: started.elapsed().as_secs_f64(),
        out: args.out.clone(),
    })
}
