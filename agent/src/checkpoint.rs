//! Atomic checkpoints of the whole learner state.
//!
//! A checkpoint directory holds one sub-directory per saved step and a
//! `LATEST` file naming the newest complete one:
//!
//! ```text
//! DIR/LATEST                         "step-000000001000"
//! DIR/step-000000001000/params.safetensors     every network (online, target, D, D_goal)
//! DIR/step-000000001000/critic_adam.safetensors     Adam moments, per-parameter step counts in metadata
//! DIR/step-000000001000/policy_adam.safetensors
//! DIR/step-000000001000/discriminator_adam.safetensors
//! DIR/step-000000001000/manifest.json          counters and the run config
//! ```
//!
//! A checkpoint is written into a hidden temporary directory, every file
//! synced, then renamed into place; `LATEST` is replaced (write, sync,
//! rename) only afterwards. A crash at any point leaves the previous
//! checkpoint and `LATEST` intact. The two newest checkpoints are kept.

use crate::AgentError;
use crate::learning::Learner;
use nn::{Module, read_tensors, write_tensors};
use protocol::config::Config;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The manifest's format version.
pub const CHECKPOINT_FORMAT: u32 = 1;
const KEEP: usize = 2;

/// What `manifest.json` records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`CHECKPOINT_FORMAT`].
    pub format: u32,
    /// Learner steps taken.
    pub step: u64,
    /// The config the learner was built from.
    pub config: Config,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> AgentError + '_ {
    move |source| AgentError::Io {
        path: path.to_owned(),
        source,
    }
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), AgentError> {
    use std::io::Write;
    let mut f = std::fs::File::create(path).map_err(io_err(path))?;
    f.write_all(bytes).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))
}

fn sync_dir(path: &Path) {
    // Directory fsync makes renames durable; not every filesystem allows it.
    if let Ok(d) = std::fs::File::open(path) {
        let _ = d.sync_all();
    }
}

/// The newest complete checkpoint in `dir`, if any.
pub fn latest_checkpoint(dir: &Path) -> Option<PathBuf> {
    let name = std::fs::read_to_string(dir.join("LATEST")).ok()?;
    let path = dir.join(name.trim());
    path.join("manifest.json").is_file().then_some(path)
}

fn params_of(modules: &[(&'static str, &dyn Module)]) -> Vec<(String, nn::Tensor)> {
    let mut tensors = Vec::new();
    for (_, m) in modules {
        m.visit_params(&mut |p| {
            tensors.push((
                p.name.clone(),
                nn::Tensor::from_vec(p.shape.clone(), p.value.clone()),
            ))
        });
    }
    tensors
}

impl Learner {
    /// Writes a checkpoint of the current state under `dir` (created if
    /// needed) and returns its path.
    pub fn save_checkpoint(&self, dir: &Path) -> Result<PathBuf, AgentError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let name = format!("step-{:012}", self.step);
        let tmp = dir.join(format!(".tmp-{name}"));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
        }
        std::fs::create_dir(&tmp).map_err(io_err(&tmp))?;
        write_tensors(
            tmp.join("params.safetensors"),
            &params_of(&self.modules()),
            None,
        )?;
        for (file, opt) in [
            ("critic_adam.safetensors", &self.critic_opt),
            ("policy_adam.safetensors", &self.policy_opt),
            ("discriminator_adam.safetensors", &self.disc_opt),
        ] {
            let (tensors, meta) = opt.state_tensors();
            write_tensors(tmp.join(file), &tensors, Some(meta))?;
        }
        let manifest = Manifest {
            format: CHECKPOINT_FORMAT,
            step: self.step,
            config: self.config.clone(),
        };
        let json = serde_json::to_vec_pretty(&manifest).map_err(|e| AgentError::Manifest {
            path: tmp.join("manifest.json"),
            message: e.to_string(),
        })?;
        write_synced(&tmp.join("manifest.json"), &json)?;
        sync_dir(&tmp);
        let final_path = dir.join(&name);
        if final_path.exists() {
            std::fs::remove_dir_all(&final_path).map_err(io_err(&final_path))?;
        }
        std::fs::rename(&tmp, &final_path).map_err(io_err(&final_path))?;
        sync_dir(dir);
        let latest_tmp = dir.join(".LATEST.tmp");
        write_synced(&latest_tmp, name.as_bytes())?;
        std::fs::rename(&latest_tmp, dir.join("LATEST")).map_err(io_err(dir))?;
        sync_dir(dir);
        self.prune(dir, &name);
        Ok(final_path)
    }

    /// Deletes all but the newest [`KEEP`] checkpoints (best effort).
    fn prune(&self, dir: &Path, newest: &str) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        let mut names: Vec<String> = entries
            .filter_map(|e| e.ok()?.file_name().into_string().ok())
            .filter(|n| n.starts_with("step-") && n.as_str() <= newest)
            .collect();
        names.sort();
        let excess = names.len().saturating_sub(KEEP);
        for n in &names[..excess] {
            let _ = std::fs::remove_dir_all(dir.join(n));
        }
    }

    /// Restores the newest checkpoint in `dir` (parameters, Adam state,
    /// counters) and returns its step. The learner must have been built
    /// from a config with the same networks.
    pub fn restore(&mut self, dir: &Path) -> Result<u64, AgentError> {
        let path = latest_checkpoint(dir).ok_or_else(|| AgentError::Manifest {
            path: dir.join("LATEST"),
            message: "no complete checkpoint".into(),
        })?;
        self.restore_from(&path)
    }

    /// Restores one checkpoint directory (`DIR/step-...`).
    pub fn restore_from(&mut self, path: &Path) -> Result<u64, AgentError> {
        let manifest_path = path.join("manifest.json");
        let text = std::fs::read(&manifest_path).map_err(io_err(&manifest_path))?;
        let manifest: Manifest =
            serde_json::from_slice(&text).map_err(|e| AgentError::Manifest {
                path: manifest_path.clone(),
                message: e.to_string(),
            })?;
        if manifest.format != CHECKPOINT_FORMAT {
            return Err(AgentError::Manifest {
                path: manifest_path,
                message: format!(
                    "format {} (this build reads {CHECKPOINT_FORMAT})",
                    manifest.format
                ),
            });
        }
        let params = path.join("params.safetensors");
        nn::load_safetensors(&params, &mut self.modules_mut())?;
        for (file, which) in [
            ("critic_adam.safetensors", 0),
            ("policy_adam.safetensors", 1),
            ("discriminator_adam.safetensors", 2),
        ] {
            let (tensors, meta) = read_tensors(path.join(file))?;
            let opt = match which {
                0 => &mut self.critic_opt,
                1 => &mut self.policy_opt,
                _ => &mut self.disc_opt,
            };
            opt.load_state_tensors(&tensors, &meta)?;
        }
        self.step = manifest.step;
        Ok(self.step)
    }
}
