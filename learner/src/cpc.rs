//! `learner cpc --config F --out DIR`: contrastive predictive coding on the
//! expert's video alone (the paper's sections 3.2 and 7.3; the model is
//! [`agent::cpc::Cpc`]).
//!
//! Training windows of `--seq-len` consecutive frames are drawn uniformly
//! from the train split of `run.demos` (its first
//! `imitation.max_demo_episodes`), `--batch` of them per step. Validation
//! uses fixed windows of the validation episodes, chosen as `learner bc`
//! chooses them (`--validation FILE`'s validation split, else that of
//! `run.demos`, else the last tenth of the train episodes). `DIR` receives
//! the checkpoint (`cpc.safetensors`, `cpc.json`) and the config; the last
//! line on stdout is a JSON summary with the training loss and the
//! validation loss and prediction accuracy per step `k` (with chance, one
//! over the candidates, beside it).

use crate::demo_windows::{WindowsError, load_split, sample_windows, train_and_validation};
use agent::cpc::{Cpc, CpcMetrics, CpcSettings};
use indicatif::{ProgressBar, ProgressStyle};
use protocol::Config;
use rand::SeedableRng;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// Errors of `learner cpc` and `learner cpc-matrix` (those of every
/// training on demonstration windows).
pub use crate::demo_windows::WindowsError as CpcError;

/// Arguments of `learner cpc`.
#[derive(Debug, Clone, clap::Args)]
pub struct CpcArgs {
    /// Run config (TOML): `env.image_size`, the encoder (`[network]`), `run.demos`.
    #[arg(long)]
    pub config: PathBuf,
    /// Output directory (created): cpc.safetensors, cpc.json, config.toml.
    #[arg(long)]
    pub out: PathBuf,
    /// Training steps (Adam updates).
    #[arg(long, default_value_t = 2_000)]
    pub steps: u64,
    /// Windows per step.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Frames per window (must exceed --predict).
    #[arg(long, default_value_t = 16)]
    pub seq_len: usize,
    /// Width of z and c (the paper's 128).
    #[arg(long, default_value_t = 128)]
    pub dim: usize,
    /// Prediction steps K (one bilinear map W_k each).
    #[arg(long, default_value_t = 5)]
    pub predict: usize,
    /// Adam's learning rate.
    #[arg(long, default_value_t = 2e-4)]
    pub lr: f32,
    /// Validation demonstrations (their validation split).
    #[arg(long)]
    pub validation: Option<PathBuf>,
    /// Steps between validation figures (and progress messages).
    #[arg(long, default_value_t = 200)]
    pub eval_every: u64,
    /// Seed of the initialisation and the window sampling (default run.seed).
    #[arg(long)]
    pub seed: Option<u64>,
}

/// The final JSON line.
#[derive(Debug, Clone, Serialize)]
pub struct CpcSummary {
    pub steps: u64,
    /// Mean InfoNCE over the last `--eval-every` training steps.
    pub train_loss: f32,
    pub validation_loss: f32,
    /// Per prediction step k = 1..=K, on the validation windows.
    pub validation_accuracy: Vec<f32>,
    /// One over the candidates per anchor, per k.
    pub chance: Vec<f32>,
    /// Where the validation episodes came from.
    pub validation: String,
    pub train_episodes: usize,
    pub validation_episodes: usize,
    pub seconds: f64,
    pub out: PathBuf,
}

/// Means of several batches' metrics.
fn mean(all: &[CpcMetrics]) -> CpcMetrics {
    let n = all.len() as f32;
    let k = all[0].accuracy.len();
    CpcMetrics {
        loss: all.iter().map(|m| m.loss).sum::<f32>() / n,
        accuracy: (0..k)
            .map(|i| all.iter().map(|m| m.accuracy[i]).sum::<f32>() / n)
            .collect(),
        candidates: all[0].candidates.clone(),
    }
}

/// Trains and writes the checkpoint; prints progress to stderr and returns
/// the summary (the caller prints it as the final JSON line).
pub fn run(args: &CpcArgs) -> Result<CpcSummary, WindowsError> {
    let config = Config::from_file(&args.config)?;
    for (what, v) in [
        ("--steps", args.steps as usize),
        ("--batch", args.batch),
        ("--dim", args.dim),
        ("--predict", args.predict),
        ("--eval-every", args.eval_every as usize),
    ] {
        if v == 0 {
            return Err(WindowsError::Zero { what });
        }
    }
    if args.seq_len <= args.predict {
        return Err(WindowsError::Demonstrations {
            path: args.config.clone(),
            reason: format!(
                "--seq-len {} must exceed --predict {}: a window needs frames to predict",
                args.seq_len, args.predict
            ),
        });
    }
    let backend = agent::select_backend(&config, config.learner.threads)?;
    tracing::info!(backend = backend.backend.name(), precision = backend.precision.name(), detail = %backend.detail, "math backend");
    let started = Instant::now();
    let t = args.seq_len;
    let (train, validation, source) = train_and_validation(&config, args.validation.as_deref(), t)?;
    let seed = args.seed.unwrap_or(config.run.seed);
    let settings = CpcSettings {
        dim: args.dim,
        steps: args.predict,
        lr: args.lr,
    };
    let mut cpc = Cpc::new(&config.network, config.env.image_size, settings, seed)?;
    let a = agent::networks::action_dim(config.env.task);
    let size = config.env.image_size as usize;
    let frame_bytes = size * size * 3;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xc9c);
    let (mut frames, mut actions) = (Vec::new(), Vec::new());

    // Fixed validation windows, the same at every evaluation.
    let mut vrng = rand_chacha::ChaCha8Rng::seed_from_u64(0x7a11d);
    let val_batches: Vec<Vec<u8>> = (0..8)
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
            f
        })
        .collect();
    let validate = |cpc: &mut Cpc| -> Result<CpcMetrics, WindowsError> {
        let all = val_batches
            .iter()
            .map(|f| cpc.fit(f, t, args.batch, false))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(mean(&all))
    };
    let describe = |m: &CpcMetrics| {
        let acc: Vec<String> = m.accuracy.iter().map(|a| format!("{a:.2}")).collect();
        format!(
            "validation loss {:.3}, accuracy per k [{}] (chance {:.3})",
            m.loss,
            acc.join(", "),
            1.0 / m.candidates[0] as f32
        )
    };

    let progress = ProgressBar::new(args.steps).with_style(
        ProgressStyle::with_template(
            "cpc [{bar:30}] {pos}/{len} steps, {msg} ({elapsed}, eta {eta})",
        )
        .expect("valid progress template")
        .progress_chars("=> "),
    );
    let mut train_loss = f32::NAN;
    let mut recent = 0.0f32;
    let mut val = validate(&mut cpc)?;
    progress.set_message(describe(&val));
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
        recent += cpc.fit(&frames, t, args.batch, true)?.loss;
        if step % args.eval_every == 0 || step == args.steps {
            let n = match step % args.eval_every {
                0 => args.eval_every,
                r => r,
            };
            train_loss = recent / n as f32;
            recent = 0.0;
            val = validate(&mut cpc)?;
            progress.set_message(format!("train loss {train_loss:.3}, {}", describe(&val)));
            tracing::info!(
                step,
                train_loss,
                validation_loss = val.loss,
                accuracy = ?val.accuracy,
                "cpc"
            );
        }
        progress.inc(1);
    }
    progress.finish();

    cpc.save(&args.out, args.steps)?;
    let copy = args.out.join("config.toml");
    std::fs::copy(&args.config, &copy)
        .map_err(|source| WindowsError::Write { path: copy, source })?;
    Ok(CpcSummary {
        steps: args.steps,
        train_loss,
        validation_loss: val.loss,
        chance: val.candidates.iter().map(|&c| 1.0 / c as f32).collect(),
        validation_accuracy: val.accuracy,
        validation: source,
        train_episodes: train.len(),
        validation_episodes: validation.len(),
        seconds: started.elapsed().as_secs_f64(),
        out: args.out.clone(),
    })
}

/// Arguments of `learner cpc-matrix`.
#[derive(Debug, Clone, clap::Args)]
pub struct CpcMatrixArgs {
    /// A `learner cpc --out` directory (its config.toml is read too).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Expert episodes the model did not train on: this file's validation split.
    #[arg(long)]
    pub validation: Option<PathBuf>,
    /// Episodes of other behaviour: this file's non-expert split.
    #[arg(long)]
    pub non_expert: Option<PathBuf>,
    /// Frames per window (must exceed the model's prediction steps).
    #[arg(long, default_value_t = 16)]
    pub seq_len: usize,
    /// Windows drawn per split (with a fixed seed).
    #[arg(long, default_value_t = 64)]
    pub windows: usize,
    /// The JSON to write (`launch/plot_cpc_matrix.py` draws it).
    #[arg(long)]
    pub out: PathBuf,
}

/// One split's Figure 5 matrix.
#[derive(Debug, Clone, Serialize)]
pub struct MatrixSplit {
    pub file: PathBuf,
    pub split: String,
    pub episodes: usize,
    pub windows: usize,
    /// `matrix[k - 1][j - 1]`: the softmax over candidates `z_{t+j}` of
    /// their scores under `W_k`, averaged over anchors and windows.
    pub matrix: Vec<Vec<f32>>,
    /// The mean of the diagonal: the probability mass on the right frame.
    pub diagonal_mass: f32,
}

/// What `learner cpc-matrix` writes and prints.
#[derive(Debug, Clone, Serialize)]
pub struct MatrixSummary {
    pub checkpoint: PathBuf,
    /// Prediction steps K (the matrix is K x K).
    pub steps: usize,
    pub seq_len: usize,
    pub splits: Vec<MatrixSplit>,
}

/// Figure 5 (a, b): the prediction matrices of a trained CPC model on
/// held-out expert and on non-expert episodes; writes `--out` and returns
/// what it wrote.
pub fn run_matrix(args: &CpcMatrixArgs) -> Result<MatrixSummary, WindowsError> {
    let config = Config::from_file(args.checkpoint.join("config.toml"))?;
    agent::select_backend(&config, config.learner.threads)?;
    let (mut cpc, manifest) = Cpc::load(&args.checkpoint)?;
    let (t, k) = (args.seq_len, manifest.steps);
    if t <= k {
        return Err(WindowsError::Demonstrations {
            path: args.checkpoint.clone(),
            reason: format!("--seq-len {t} must exceed the model's {k} prediction steps"),
        });
    }
    if args.windows == 0 {
        return Err(WindowsError::Zero { what: "--windows" });
    }
    let mut wanted = Vec::new();
    if let Some(p) = &args.validation {
        wanted.push((p.clone(), demos::Split::Validation, "validation"));
    }
    if let Some(p) = &args.non_expert {
        wanted.push((p.clone(), demos::Split::NonExpert, "non-expert"));
    }
    if wanted.is_empty() {
        return Err(WindowsError::Demonstrations {
            path: args.checkpoint.clone(),
            reason: "no episodes to draw: give --validation FILE, --non-expert FILE or both".into(),
        });
    }
    let size = config.env.image_size as usize;
    let frame_bytes = size * size * 3;
    let a = agent::networks::action_dim(config.env.task);
    let mut splits = Vec::new();
    for (file, split, name) in wanted {
        let episodes = load_split(&file, &config, split, 0, t)?;
        if episodes.is_empty() {
            return Err(WindowsError::Demonstrations {
                path: file,
                reason: format!("no {name} episode of at least --seq-len = {t} steps"),
            });
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0xf165);
        let (mut frames, mut actions) = (Vec::new(), Vec::new());
        let mut sum = vec![0.0f64; k * k];
        let mut done = 0;
        while done < args.windows {
            let b = (args.windows - done).min(16);
            sample_windows(
                &episodes,
                t,
                b,
                frame_bytes,
                a,
                &mut rng,
                &mut frames,
                &mut actions,
            );
            let m = cpc.prediction_matrix(&frames, t, b)?;
            for (s, v) in sum.iter_mut().zip(m) {
                *s += f64::from(v) * b as f64;
            }
            done += b;
        }
        let matrix: Vec<Vec<f32>> = sum
            .chunks(k)
            .map(|row| row.iter().map(|v| (v / done as f64) as f32).collect())
            .collect();
        let diagonal_mass = (0..k).map(|i| matrix[i][i]).sum::<f32>() / k as f32;
        splits.push(MatrixSplit {
            file,
            split: name.into(),
            episodes: episodes.len(),
            windows: done,
            matrix,
            diagonal_mass,
        });
    }
    let summary = MatrixSummary {
        checkpoint: args.checkpoint.clone(),
        steps: k,
        seq_len: t,
        splits,
    };
    let json = serde_json::to_vec_pretty(&summary).expect("the summary serialises");
    crate::demo_windows::write_file(&args.out, &json)?;
    Ok(summary)
}
