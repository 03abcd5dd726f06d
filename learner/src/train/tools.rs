//! Small commands `launch/local.sh` and `launch/scaling.sh` call, so the
//! scripts never parse TOML or touch shared memory themselves:
//!
//! - `learner config-get --config FILE KEY...`: validates the config (the
//!   same parser every process uses; errors name the file and the key) and
//!   prints each dotted key's value on its own line (strings unquoted).
//! - `learner config-set --config FILE --out FILE KEY=VALUE...`: writes a
//!   copy with some values replaced (VALUE is TOML: `8`, `1e12`, `"lz4"`,
//!   `[8, 8]`), validated before it is written.
//! - `learner cleanup --run-id ID [--check]`: removes the shared memory of
//!   dead processes of a run; with `--check`, fails if any process of the
//!   run is still registered afterwards.

use super::TrainError;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use protocol::Config;
use protocol::transport::{RunId, cleanup_stale};
use std::path::{Path, PathBuf};

/// Arguments of `learner config-get`.
#[derive(Debug, Clone, clap::Args)]
pub struct ConfigGetArgs {
    #[arg(long)]
    pub config: PathBuf,
    /// Dotted keys, e.g. `run.demos env.image_size`.
    pub keys: Vec<String>,
}

/// Arguments of `learner config-set`.
#[derive(Debug, Clone, clap::Args)]
pub struct ConfigSetArgs {
    #[arg(long)]
    pub config: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// `section.key=TOML-value` pairs.
    pub assignments: Vec<String>,
}

/// Arguments of `learner cleanup`.
#[derive(Debug, Clone, clap::Args)]
pub struct CleanupArgs {
    #[arg(long)]
    pub run_id: String,
    /// Fail when a process of the run is still registered afterwards.
    #[arg(long)]
    pub check: bool,
}

/// Errors of the tools.
#[derive(Debug, thiserror::Error)]
pub enum ToolError {
    #[error(transparent)]
    Config(#[from] protocol::ConfigError),
    #[error("config {path} has no key `{key}`")]
    NoSuchKey { path: PathBuf, key: String },
    #[error("`{assignment}`: {reason}")]
    BadAssignment { assignment: String, reason: String },
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Transport(#[from] protocol::transport::TransportError),
    #[error("run `{run_id}` still has {count} registered process(es): {names}")]
    StillRunning {
        run_id: String,
        count: usize,
        names: String,
    },
    #[error("cannot list iceoryx2 nodes: {0}")]
    NodeList(String),
}

fn lookup<'a>(value: &'a toml::Value, key: &str) -> Option<&'a toml::Value> {
    key.split('.').try_fold(value, |v, part| v.get(part))
}

/// The values of `keys` in the validated config at `path`, as text.
pub fn config_get(path: &Path, keys: &[String]) -> Result<Vec<String>, ToolError> {
    let config = Config::from_file(path)?;
    let value = toml::Value::try_from(&config).expect("a config serialises");
    keys.iter()
        .map(|key| {
            let v = lookup(&value, key).ok_or_else(|| ToolError::NoSuchKey {
                path: path.to_owned(),
                key: key.clone(),
            })?;
            Ok(match v {
                toml::Value::String(s) => s.clone(),
                other => other.to_string(),
            })
        })
        .collect()
}

/// Writes a copy of the config at `path` with `assignments` applied.
pub fn config_set(path: &Path, out: &Path, assignments: &[String]) -> Result<(), ToolError> {
    let config = Config::from_file(path)?;
    let mut value = toml::Value::try_from(&config).expect("a config serialises");
    for a in assignments {
        let bad = |reason: &str| ToolError::BadAssignment {
            assignment: a.clone(),
            reason: reason.to_owned(),
        };
        let (key, text) = a.split_once('=').ok_or_else(|| bad("expected KEY=VALUE"))?;
        let parsed: toml::Table = toml::from_str(&format!("v = {text}"))
            .map_err(|e| bad(&format!("value is not TOML: {}", e.message())))?;
        let new = parsed["v"].clone();
        let (section, leaf) = key.rsplit_once('.').unwrap_or(("", key));
        let table = if section.is_empty() {
            Some(&mut value)
        } else {
            section
                .split('.')
                .try_fold(&mut value, |v, part| v.get_mut(part))
        };
        let slot = table
            .and_then(|t| t.as_table_mut())
            .and_then(|t| t.get_mut(leaf))
            .ok_or_else(|| ToolError::NoSuchKey {
                path: path.to_owned(),
                key: key.to_owned(),
            })?;
        *slot = new;
    }
    let text = toml::to_string(&value).expect("a TOML value serialises");
    Config::from_toml_str(&text, out)?;
    std::fs::write(out, text).map_err(super::io_err(out))?;
    Ok(())
}

/// Processes of `run_id` registered with iceoryx2: (alive, dead) node names.
pub fn registered_nodes(run_id: &RunId) -> Result<(Vec<String>, Vec<String>), ToolError> {
    let prefix = format!("{}/", run_id.as_str());
    let (mut alive, mut dead) = (Vec::new(), Vec::new());
    Node::<ipc::Service>::list(Config2::global_config(), |state| {
        let (name, list) = match &state {
            NodeState::Alive(v) => (
                v.details().as_ref().map(|d| d.name().to_string()),
                &mut alive,
            ),
            NodeState::Dead(v) => (
                v.details().as_ref().map(|d| d.name().to_string()),
                &mut dead,
            ),
            _ => (None, &mut alive),
        };
        if let Some(n) = name.filter(|n| n.starts_with(&prefix)) {
            list.push(n);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ToolError::NodeList(format!("{e:?}")))?;
    Ok((alive, dead))
}

use iceoryx2::config::Config as Config2;

/// Removes what dead processes of `run_id` left; returns how many.
pub fn cleanup(args: &CleanupArgs) -> Result<u64, ToolError> {
    set_log_level_from_env_or(LogLevel::Error);
    let run_id = RunId::new(&args.run_id)?;
    let cleaned = cleanup_stale::<ipc::Service>(&run_id)?;
    if args.check {
        let (alive, dead) = registered_nodes(&run_id)?;
        let all: Vec<String> = alive.into_iter().chain(dead).collect();
        if !all.is_empty() {
            return Err(ToolError::StillRunning {
                run_id: args.run_id.clone(),
                count: all.len(),
                names: all.join(", "),
            });
        }
    }
    Ok(cleaned)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str) -> PathBuf {
        let p = dir.join("c.toml");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn get_prints_values_and_names_a_missing_key() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            dir.path(),
            "[env]\nimage_size = 32\n[run]\ndemos = \"x/y.mcap\"\n",
        );
        let v = config_get(&p, &["env.image_size".into(), "run.demos".into()]).unwrap();
        assert_eq!(v, vec!["32", "x/y.mcap"]);
        let err = config_get(&p, &["env.nope".into()]).unwrap_err();
        assert!(err.to_string().contains("env.nope"), "{err}");
    }

    #[test]
    fn set_replaces_values_and_validates() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "[replay]\nmin_size = 5\n");
        let out = dir.path().join("o.toml");
        config_set(
            &p,
            &out,
            &["replay.samples_per_insert_tolerance=1e12".into()],
        )
        .unwrap();
        let c = Config::from_file(&out).unwrap();
        assert_eq!(c.replay.min_size, 5);
        assert_eq!(c.replay.samples_per_insert_tolerance, 1e12);
        let err = config_set(&p, &out, &["d4pg.atoms=1".into()]).unwrap_err();
        assert!(err.to_string().contains("d4pg.atoms"), "{err}");
        let err = config_set(&p, &out, &["d4pg.atomz=3".into()]).unwrap_err();
        assert!(err.to_string().contains("d4pg.atomz"), "{err}");
    }
}
