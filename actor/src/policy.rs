//! Policies from checkpoints, and `actor export-policy`.
//!
//! A policy is the acting blob of [`agent::blob`] restricted to what the
//! deterministic policy needs: the torso (`encoder.*`), the policy head
//! (`policy.*`) and D's head (`discriminator.*`, a single layer that
//! [`ActingNetworks`] requires; `actor eval` never scores it). D's own
//! feature network (`discriminator_encoder.*`, with `imitation.features` =
//! `pixels` or `random`) is left out, so the acting networks of a policy are
//! built from [`policy_config`] (value features: D's head has the same
//! width on them). With `imitation.features = "cpc"` D's head reads CPC's
//! `imitation.cpc_dim` values, not the torso's, so the frozen CPC encoder
//! (`cpc.encoder.*`) stays in the policy and its acting networks keep CPC
//! features (they read `imitation.cpc_checkpoint` too, as a conditioned
//! policy's conditioner does).
//!
//! [`load`] reads any of:
//! - a learner's checkpoint directory (`RUN_DIR/checkpoint`, with
//!   `LATEST`): its newest complete checkpoint;
//! - one of its checkpoints (`RUN_DIR/checkpoint/step-NNN`, with
//!   `manifest.json` and `params.safetensors`), restored into a learner
//!   built from the config given (an error names the file and the tensor
//!   whose name or shape differs);
//! - a policy-only checkpoint written by `actor export-policy`:
//!
//! ```text
//! DIR/policy.blob   the policy's parameter blob (agent::blob layout, version
//!                   PARAM_BLOB_VERSION; its param_version is the learner step)
//! DIR/policy.json   PolicyManifest: format, learner step, source, config
//! ```
//!
//! A policy-only checkpoint is a few percent of a learner checkpoint (no
//! critic, no target networks, no Adam moments), small enough to commit.
//! A build with another blob layout version refuses it (re-export it from
//! the learner checkpoint).

use crate::ActorError;
use agent::{ActingNetworks, Learner};
use protocol::config::{Config, FeatureKind};
use serde::Serialize;
use std::path::{Path, PathBuf};

pub use agent::policy_file::{POLICY_BLOB, POLICY_FORMAT, POLICY_MANIFEST, PolicyManifest};

/// A policy read from a checkpoint.
#[derive(Debug, Clone)]
pub struct Policy {
    /// The policy's parameter blob (see the module docs).
    pub blob: Vec<u8>,
    /// Learner steps of the parameters.
    pub learner_step: u64,
    /// The checkpoint it came from (a `step-NNN` directory or a policy-only
    /// checkpoint directory).
    pub path: PathBuf,
    /// The file its parameters were read from (`params.safetensors`,
    /// `policy.blob`).
    pub file: PathBuf,
}

impl Policy {
    /// The acting networks of `config` (built from [`policy_config`]) with
    /// this policy's parameters.
    pub fn networks(&self, config: &Config) -> Result<ActingNetworks, ActorError> {
        ActingNetworks::from_blob(&self.blob, &policy_config(config)).map_err(|source| {
            ActorError::Checkpoint {
                path: self.file.clone(),
                source,
            }
        })
    }
}

/// The config a policy's acting networks are built from: `config` with
/// value features for D when D has its own feature network (pixels, random;
/// not part of a policy), unchanged with value or CPC features.
pub fn policy_config(config: &Config) -> Config {
    let mut c = config.clone();
    if matches!(
        c.imitation.features,
        FeatureKind::Pixels | FeatureKind::Random
    ) {
        c.imitation.features = FeatureKind::Value;
    }
    c
}

/// The parameter-name prefixes a policy keeps of a learner's acting
/// modules for `config` (see the module docs).
fn policy_prefixes(config: &Config) -> &'static [&'static str] {
    match config.imitation.features {
        FeatureKind::Cpc => &["encoder.", "policy.", "discriminator.", "cpc.encoder."],
        _ => &["encoder.", "policy.", "discriminator."],
    }
}

/// What a `--checkpoint` directory holds.
enum Checkpoint {
    /// One checkpoint of a learner (`step-NNN`).
    Learner(PathBuf),
    /// A policy-only checkpoint directory.
    PolicyOnly(PathBuf),
}

fn not_a_checkpoint(path: &Path, reason: &str) -> ActorError {
    ActorError::NotACheckpoint {
        path: path.to_owned(),
        reason: reason.to_owned(),
    }
}

fn locate(dir: &Path) -> Result<Checkpoint, ActorError> {
    if !dir.is_dir() {
        return Err(not_a_checkpoint(dir, "no such directory"));
    }
    if dir.join(POLICY_BLOB).is_file() {
        return Ok(Checkpoint::PolicyOnly(dir.to_owned()));
    }
    if dir.join("manifest.json").is_file() {
        return Ok(Checkpoint::Learner(dir.to_owned()));
    }
    if dir.join("LATEST").is_file() {
        return agent::checkpoint::latest_checkpoint(dir)
            .map(Checkpoint::Learner)
            .ok_or_else(|| not_a_checkpoint(&dir.join("LATEST"), "names no complete checkpoint"));
    }
    Err(not_a_checkpoint(
        dir,
        "neither a learner's checkpoint directory (LATEST), one of its checkpoints \
         (manifest.json) nor a policy-only checkpoint (policy.blob)",
    ))
}

/// The policy blob of a learner of `config`: its acting modules without
/// D's own feature network, versioned by its step.
fn policy_blob(learner: &Learner, config: &Config) -> Result<Vec<u8>, agent::AgentError> {
    let prefixes = policy_prefixes(config);
    let modules: Vec<_> = learner
        .acting_modules()
        .into_iter()
        .filter(|m| {
            let mut first = None;
            m.visit_params(&mut |p| {
                first.get_or_insert_with(|| p.name.clone());
            });
            first.is_some_and(|name| prefixes.iter().any(|prefix| name.starts_with(prefix)))
        })
        .collect();
    let mut blob = vec![0u8; agent::acting::blob_size(&modules).total()];
    let n = agent::acting::write_blob(&modules, learner.step(), &mut blob)?;
    blob.truncate(n);
    Ok(blob)
}

fn restore_learner(step_dir: &Path, config: &Config) -> Result<Learner, ActorError> {
    let checkpoint_err = |source| ActorError::Checkpoint {
        path: step_dir.to_owned(),
        source,
    };
    let mut learner = Learner::new(config).map_err(checkpoint_err)?;
    learner.restore_from(step_dir).map_err(checkpoint_err)?;
    Ok(learner)
}

/// Reads the policy of the checkpoint `dir` (see the module docs) for
/// `config`'s networks.
pub fn load(dir: &Path, config: &Config) -> Result<Policy, ActorError> {
    match locate(dir)? {
        Checkpoint::Learner(step_dir) => {
            let learner = restore_learner(&step_dir, config)?;
            let blob = policy_blob(&learner, config).map_err(|source| ActorError::Checkpoint {
                path: step_dir.clone(),
                source,
            })?;
            Ok(Policy {
                blob,
                learner_step: learner.step(),
                file: step_dir.join("params.safetensors"),
                path: step_dir,
            })
        }
        Checkpoint::PolicyOnly(dir) => {
            let file = dir.join(POLICY_BLOB);
            let blob = std::fs::read(&file).map_err(|source| ActorError::Read {
                path: file.clone(),
                source,
            })?;
            let learner_step =
                agent::blob::peek_param_version(&blob).map_err(|e| ActorError::Checkpoint {
                    path: file.clone(),
                    source: e.into(),
                })?;
            Ok(Policy {
                blob,
                learner_step,
                path: dir,
                file,
            })
        }
    }
}

/// Arguments of `actor export-policy`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// A learner's checkpoint directory (`RUN_DIR/checkpoint`: its newest
    /// checkpoint) or one of its checkpoints (`step-NNN`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output directory (created; its policy.blob and policy.json replaced).
    #[arg(long)]
    pub out: PathBuf,
}

/// The JSON line `export-policy` prints.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExportSummary {
    pub out: PathBuf,
    pub exported_from: PathBuf,
    pub learner_step: u64,
    /// Bytes of `policy.blob`.
    pub bytes: u64,
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), ActorError> {
    // Written beside and renamed: an interrupted export leaves the previous
    // file or none.
    let tmp = path.with_extension("partial");
    let create = |source| ActorError::Create {
        path: path.to_owned(),
        source,
    };
    std::fs::write(&tmp, bytes).map_err(create)?;
    std::fs::rename(&tmp, path).map_err(create)
}

/// `actor export-policy`: writes the policy of a learner checkpoint as a
/// policy-only checkpoint, with the config from the checkpoint's manifest.
pub fn export(args: &ExportArgs) -> Result<ExportSummary, ActorError> {
    let step_dir = match locate(&args.checkpoint)? {
        Checkpoint::Learner(step_dir) => step_dir,
        Checkpoint::PolicyOnly(dir) => {
            return Err(not_a_checkpoint(
                &dir,
                "is a policy-only checkpoint already (export-policy reads a learner checkpoint)",
            ));
        }
    };
    let manifest_path = step_dir.join("manifest.json");
    let text = std::fs::read(&manifest_path).map_err(|source| ActorError::Read {
        path: manifest_path.clone(),
        source,
    })?;
    let manifest: agent::checkpoint::Manifest =
        serde_json::from_slice(&text).map_err(|e| ActorError::Checkpoint {
            path: step_dir.clone(),
            source: agent::AgentError::Manifest {
                path: manifest_path.clone(),
                message: e.to_string(),
            },
        })?;
    let learner = restore_learner(&step_dir, &manifest.config)?;
    let blob =
        policy_blob(&learner, &manifest.config).map_err(|source| ActorError::Checkpoint {
            path: step_dir.clone(),
            source,
        })?;
    std::fs::create_dir_all(&args.out).map_err(|source| ActorError::Create {
        path: args.out.clone(),
        source,
    })?;
    let policy_manifest = PolicyManifest {
        format: POLICY_FORMAT,
        learner_step: learner.step(),
        blob_layout_version: agent::PARAM_BLOB_VERSION,
        exported_from: step_dir.clone(),
        config: manifest.config,
    };
    write_file(&args.out.join(POLICY_BLOB), &blob)?;
    let json = serde_json::to_vec_pretty(&policy_manifest).expect("manifest serialises");
    write_file(&args.out.join(POLICY_MANIFEST), &json)?;
    let summary = ExportSummary {
        out: args.out.clone(),
        exported_from: step_dir,
        learner_step: learner.step(),
        bytes: blob.len() as u64,
    };
    println!(
        "{}",
        serde_json::to_string(&summary).expect("summary serialises")
    );
    Ok(summary)
}
