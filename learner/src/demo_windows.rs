//! Windows of consecutive steps drawn from demonstration episodes, for the
//! trainings on demonstrations alone: behaviour cloning (`learner bc`) and
//! CPC (`learner cpc`).

use protocol::Config;
use rand::Rng;
use std::path::{Path, PathBuf};

/// Errors of the trainings on demonstration windows (`learner bc`, `learner cpc`).
#[derive(Debug, thiserror::Error)]
pub enum WindowsError {
    #[error(transparent)]
    Config(#[from] protocol::ConfigError),
    #[error(transparent)]
    Demos(#[from] demos::DemoError),
    #[error(transparent)]
    Agent(#[from] agent::AgentError),
    #[error("demonstrations {path}: {reason}")]
    Demonstrations { path: PathBuf, reason: String },
    #[error("{what} must be at least 1")]
    Zero { what: &'static str },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// One episode's frames and actions.
pub(crate) struct Episode {
    pub frames: Vec<u8>,
    pub actions: Vec<f32>,
    pub len: usize,
}

pub(crate) fn load_split(
    path: &Path,
    config: &Config,
    split: demos::Split,
    max_episodes: usize,
    min_len: usize,
) -> Result<Vec<Episode>, WindowsError> {
    let reader = demos::DemoReader::open(path)?;
    let info = reader.info();
    let size = config.env.image_size;
    if info.width != size || info.height != size {
        return Err(WindowsError::Demonstrations {
            path: path.to_owned(),
            reason: format!(
                "frames are {}x{}, env.image_size is {size}",
                info.width, info.height
            ),
        });
    }
    let a = agent::networks::action_dim(config.env.task);
    if info.action_dim as usize != a {
        return Err(WindowsError::Demonstrations {
            path: path.to_owned(),
            reason: format!(
                "actions have {} values, the task's have {a}",
                info.action_dim
            ),
        });
    }
    let mut out = Vec::new();
    for e in reader.episodes() {
        if e.split != split || (e.length as usize) < min_len {
            continue;
        }
        if max_episodes > 0 && out.len() == max_episodes {
            break;
        }
        let frames = reader.load_frames(e.index)?.data;
        let steps = reader.load_steps(e.index)?;
        out.push(Episode {
            frames,
            actions: steps.actions,
            len: e.length as usize,
        });
    }
    Ok(out)
}

/// `batch` windows of `t` steps, time-major, into `frames` and `actions`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sample_windows<R: Rng>(
    episodes: &[Episode],
    t: usize,
    batch: usize,
    frame_bytes: usize,
    a: usize,
    rng: &mut R,
    frames: &mut Vec<u8>,
    actions: &mut Vec<f32>,
) {
    frames.resize(t * batch * frame_bytes, 0);
    actions.resize(t * batch * a, 0.0);
    for j in 0..batch {
        let e = &episodes[rng.random_range(0..episodes.len())];
        let start = rng.random_range(0..=e.len - t);
        for s in 0..t {
            let (src, dst) = (start + s, s * batch + j);
            frames[dst * frame_bytes..(dst + 1) * frame_bytes]
                .copy_from_slice(&e.frames[src * frame_bytes..(src + 1) * frame_bytes]);
            actions[dst * a..(dst + 1) * a].copy_from_slice(&e.actions[src * a..(src + 1) * a]);
        }
    }
}

pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), WindowsError> {
    std::fs::write(path, bytes).map_err(|source| WindowsError::Write {
        path: path.to_owned(),
        source,
    })
}

/// The validation episodes for training on `train` (windows of `t`
/// steps): the validation split of `validation` when given, else of
/// `run.demos`, else the last tenth of `train`, moved out of it. Also says
/// where they came from.
fn split_validation(
    train: &mut Vec<Episode>,
    config: &Config,
    validation: Option<&Path>,
    t: usize,
) -> Result<(Vec<Episode>, String), WindowsError> {
    let demos_path = &config.run.demos;
    let (held, source) = match validation {
        Some(p) => (
            load_split(p, config, demos::Split::Validation, 0, t)?,
            format!("{} (validation split)", p.display()),
        ),
        None => {
            let v = load_split(demos_path, config, demos::Split::Validation, 0, t)?;
            if v.is_empty() {
                let keep = (train.len() * 9 / 10).max(1);
                let held = train.split_off(keep.min(train.len()));
                (
                    held,
                    format!(
                        "the last tenth of the train episodes of {}",
                        demos_path.display()
                    ),
                )
            } else {
                (v, format!("{} (validation split)", demos_path.display()))
            }
        }
    };
    if held.is_empty() || train.is_empty() {
        return Err(WindowsError::Demonstrations {
            path: demos_path.clone(),
            reason: "too few episodes to train and validate (give --validation FILE)".into(),
        });
    }
    Ok((held, source))
}

/// The train episodes of `run.demos` (its first
/// `imitation.max_demo_episodes`) of at least `t` steps, and the validation
/// episodes [`split_validation`] picks, with where they came from.
pub(crate) fn train_and_validation(
    config: &Config,
    validation: Option<&Path>,
    t: usize,
) -> Result<(Vec<Episode>, Vec<Episode>, String), WindowsError> {
    let demos_path = &config.run.demos;
    let mut train = load_split(
        demos_path,
        config,
        demos::Split::Train,
        config.imitation.max_demo_episodes,
        t,
    )?;
    if train.is_empty() {
        return Err(WindowsError::Demonstrations {
            path: demos_path.clone(),
            reason: format!("no train episode of at least --seq-len = {t} steps"),
        });
    }
    let (held, source) = split_validation(&mut train, config, validation, t)?;
    Ok((train, held, source))
}
