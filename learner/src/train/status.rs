//! `learner status --run-dir DIR`: one line on a run in progress, read from
//! the files its processes keep current (what `launch/local.sh` prints every
//! 30 seconds); with `--final`, the headline figures of a finished run from
//! its `summary.json`.
//!
//! The line: learner steps and steps/s (since the previous status call, kept
//! in `DIR/.status.json`; over the learner's lifetime on the first call),
//! env steps/s per training actor (the newest incarnation of each), the
//! replay table's size and whether the rate limiter blocks inserts, the last
//! evaluation round (episodes of the newest parameter version: success rate
//! and dense stage, or mean velocity on the walker) and D's accuracy on
//! agent and expert frames (the newest metrics line). A missing file shows
//! as `-`: a status call never fails on a run that is starting.

use super::summary::read_json;
use serde_json::Value;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// Arguments of `learner status`.
#[derive(Debug, Clone, clap::Args)]
pub struct StatusArgs {
    #[arg(long)]
    pub run_dir: PathBuf,
    /// The headline figures of a finished run, from its summary.json.
    #[arg(long = "final")]
    pub final_figures: bool,
}

fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The newest incarnation's stats of each training actor: `actor-K.rR.stats.json`
/// with the highest `R`, keyed by `K`.
fn actor_stats(dir: &Path) -> BTreeMap<u64, Value> {
    let mut newest: BTreeMap<u64, (u64, PathBuf)> = BTreeMap::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return BTreeMap::new();
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix("actor-") else {
            continue;
        };
        let Some(rest) = rest.strip_suffix(".stats.json") else {
            continue;
        };
        let Some((k, r)) = rest.split_once(".r") else {
            continue;
        };
        let (Ok(k), Ok(r)) = (k.parse::<u64>(), r.parse::<u64>()) else {
            continue;
        };
        if newest.get(&k).is_none_or(|(best, _)| r > *best) {
            newest.insert(k, (r, e.path()));
        }
    }
    newest
        .into_iter()
        .filter_map(|(k, (_, p))| read_json(&p).map(|v| (k, v)))
        .collect()
}

/// The episodes of the newest parameter version in `eval.jsonl`.
fn last_eval_round(dir: &Path) -> Vec<Value> {
    let Ok(text) = std::fs::read_to_string(dir.join("eval.jsonl")) else {
        return Vec::new();
    };
    let episodes: Vec<Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let Some(version) = episodes.last().and_then(|e| e["param_version"].as_u64()) else {
        return Vec::new();
    };
    episodes
        .into_iter()
        .rev()
        .take_while(|e| e["param_version"].as_u64() == Some(version))
        .collect()
}

/// The last complete line of `metrics.jsonl` (read from its tail only).
fn last_metrics(dir: &Path) -> Option<Value> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(dir.join("metrics.jsonl")).ok()?;
    let len = f.metadata().ok()?.len();
    let start = len.saturating_sub(16 * 1024);
    f.seek(SeekFrom::Start(start)).ok()?;
    let mut tail = String::new();
    f.read_to_string(&mut tail).ok()?;
    tail.lines()
        .rev()
        .find_map(|l| serde_json::from_str::<Value>(l).ok())
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for v in values {
        sum += v;
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

/// The status line of a run in progress. Updates `DIR/.status.json`.
pub fn status_line(dir: &Path) -> String {
    let now = now_s();
    let prev = read_json(&dir.join(".status.json")).unwrap_or(Value::Null);
    let mut state = serde_json::Map::new();
    state.insert("unix_s".into(), now.into());
    let mut line = String::new();

    // Learner.
    match read_json(&dir.join("learner.stats.json")) {
        Some(l) => {
            let steps = l["learner_steps"].as_u64().unwrap_or(0);
            let rate = match (prev["learner_steps"].as_u64(), prev["unix_s"].as_f64()) {
                (Some(p), Some(t)) if now > t && steps >= p => (steps - p) as f64 / (now - t),
                _ => l["learner_steps_per_s"].as_f64().unwrap_or(0.0),
            };
            state.insert("learner_steps".into(), steps.into());
            let _ = write!(line, "learner {steps} steps ({rate:.1}/s)");
        }
        None => line.push_str("learner -"),
    }

    // Actors.
    let actors = actor_stats(dir);
    if actors.is_empty() {
        line.push_str(" | actors -");
    } else {
        line.push_str(" | env steps/s");
        let mut steps_state = serde_json::Map::new();
        for (k, a) in &actors {
            let steps = a["env_steps"].as_u64().unwrap_or(0);
            let incarnation = a["incarnation"].as_u64().unwrap_or(0);
            let key = format!("actor-{k}");
            let p = &prev["actors"][&key];
            let rate = match (
                p["env_steps"].as_u64(),
                p["incarnation"].as_u64(),
                prev["unix_s"].as_f64(),
            ) {
                (Some(ps), Some(pi), Some(t)) if pi == incarnation && now > t && steps >= ps => {
                    (steps - ps) as f64 / (now - t)
                }
                _ => steps as f64 / a["uptime_s"].as_f64().unwrap_or(0.0).max(1e-9),
            };
            steps_state.insert(
                key,
                serde_json::json!({"env_steps": steps, "incarnation": incarnation}),
            );
            let _ = write!(line, " a{k} {rate:.0}");
        }
        state.insert("actors".into(), Value::Object(steps_state));
    }

    // Replay.
    match read_json(&dir.join("replay.stats.json")) {
        Some(r) => {
            let items = r["items_in_table"].as_u64().unwrap_or(0);
            let blocked = r["insert_blocked_now"].as_u64().unwrap_or(0) == 1;
            let _ = write!(
                line,
                " | replay {items} items{}",
                if blocked {
                    ", inserts blocked (actors wait)"
                } else {
                    ""
                }
            );
        }
        None => line.push_str(" | replay -"),
    }

    // Evaluation.
    let round = last_eval_round(dir);
    if round.is_empty() {
        line.push_str(" | eval -");
    } else {
        let version = round[0]["param_version"].as_u64().unwrap_or(0);
        let success = mean(
            round
                .iter()
                .map(|e| f64::from(u8::from(e["success"].as_bool() == Some(true)))),
        );
        let velocity = mean(round.iter().filter_map(|e| e["mean_velocity"].as_f64()));
        let stage = mean(round.iter().filter_map(|e| e["dense_stage"].as_f64()));
        let _ = write!(
            line,
            " | eval @{version} ({} ep): success {:.2}",
            round.len(),
            success.unwrap_or(0.0)
        );
        match velocity {
            Some(v) => {
                let _ = write!(line, ", {v:.2} m/s");
            }
            None => {
                let _ = write!(line, ", dense stage {:.2}", stage.unwrap_or(0.0));
            }
        }
    }

    // Discriminator.
    match last_metrics(dir) {
        Some(m) => match (
            m["d_accuracy_agent"].as_f64(),
            m["d_accuracy_expert"].as_f64(),
        ) {
            (Some(a), Some(e)) => {
                let _ = write!(line, " | D accuracy agent {a:.2} expert {e:.2}");
            }
            _ => line.push_str(" | D -"),
        },
        None => line.push_str(" | D -"),
    }

    let _ = std::fs::write(dir.join(".status.json"), Value::Object(state).to_string());
    line
}

/// The headline figures of a finished run, from `DIR/summary.json`.
pub fn final_line(dir: &Path) -> Option<String> {
    let s = read_json(&dir.join("summary.json"))?;
    let f = |k: &str| s[k].as_f64().unwrap_or(0.0);
    let u = |k: &str| s[k].as_u64().unwrap_or(0);
    let mut line = format!(
        "{:.1} min: {} learner steps ({:.1}/s), {} env steps ({:.0}/s), {} evaluation env steps",
        f("duration_s") / 60.0,
        u("learner_steps"),
        f("learner_steps_per_s"),
        u("actor_steps"),
        f("env_steps_per_s"),
        u("eval_env_steps"),
    );
    if let Some(sr) = s["eval_success_rate"].as_f64() {
        let _ = write!(
            line,
            "; final policy over {} episodes: success {sr:.2}, dense stage {:.2}",
            s["final_eval"]["episodes"].as_u64().unwrap_or(0),
            f("eval_mean_dense_stage")
        );
    }
    match s["eval_success_rate_run_average"].as_f64() {
        Some(sr) => {
            let _ = write!(
                line,
                "; evaluation over the run: {} episodes, success {sr:.2}, dense stage {:.2}",
                u("eval_episodes"),
                f("eval_mean_dense_stage_run_average")
            );
        }
        None => line.push_str("; no evaluation episode during the run"),
    }
    let spontaneous: u64 = s["spontaneous_exits"]
        .as_object()
        .map_or(0, |m| m.values().filter_map(Value::as_u64).sum());
    let _ = write!(
        line,
        "; {} actor restarts, {} learner restarts ({} steps lost), {spontaneous} spontaneous exits; counters {}",
        u("actor_restarts"),
        u("learner_restarts"),
        u("learner_steps_lost"),
        if s["reconciled"].as_bool() == Some(true) {
            "reconcile".to_string()
        } else {
            format!("do NOT reconcile ({} unaccounted)", s["unaccounted"])
        }
    );
    Some(line)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn put(dir: &Path, name: &str, text: &str) {
        std::fs::write(dir.join(name), text).unwrap();
    }

    #[test]
    fn a_starting_run_shows_dashes_not_an_error() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(
            status_line(dir.path()),
            "learner - | actors - | replay - | eval - | D -"
        );
    }

    #[test]
    fn the_line_reads_every_process_and_rates_come_from_the_previous_call() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        put(
            d,
            "learner.stats.json",
            r#"{"learner_steps": 100, "learner_steps_per_s": 4.0}"#,
        );
        // Two incarnations of actor 0: the newest counts.
        put(
            d,
            "actor-0.r0.stats.json",
            r#"{"env_steps": 5, "incarnation": 1, "uptime_s": 1.0}"#,
        );
        put(
            d,
            "actor-0.r1.stats.json",
            r#"{"env_steps": 200, "incarnation": 2, "uptime_s": 10.0}   "#,
        );
        put(
            d,
            "actor-1.r0.stats.json",
            r#"{"env_steps": 50, "incarnation": 3, "uptime_s": 10.0}"#,
        );
        put(
            d,
            "replay.stats.json",
            r#"{"items_in_table": 4000, "insert_blocked_now": 1}"#,
        );
        put(
            d,
            "eval.jsonl",
            concat!(
                r#"{"param_version": 10, "success": false, "dense_stage": 0.0, "mean_velocity": null}"#,
                "\n",
                r#"{"param_version": 20, "success": true, "dense_stage": 1.0, "mean_velocity": null}"#,
                "\n",
                r#"{"param_version": 20, "success": false, "dense_stage": 0.5, "mean_velocity": null}"#,
                "\n"
            ),
        );
        put(
            d,
            "metrics.jsonl",
            "{\"d_accuracy_agent\": 0.5, \"d_accuracy_expert\": 0.25}\n{\"d_accuracy_agent\": 0.75, \"d_accuracy_expert\": 0.5}\n{\"cut",
        );
        let first = status_line(d);
        assert_eq!(
            first,
            "learner 100 steps (4.0/s) | env steps/s a0 20 a1 5 | replay 4000 items, inserts blocked (actors wait) \
             | eval @20 (2 ep): success 0.50, dense stage 0.75 | D accuracy agent 0.75 expert 0.50"
        );
        // A second call: the rates are over the time between the calls.
        let mut state = read_json(&d.join(".status.json")).unwrap();
        state["unix_s"] = (now_s() - 10.0).into();
        std::fs::write(d.join(".status.json"), state.to_string()).unwrap();
        put(
            d,
            "learner.stats.json",
            r#"{"learner_steps": 150, "learner_steps_per_s": 4.0}"#,
        );
        put(
            d,
            "actor-0.r1.stats.json",
            r#"{"env_steps": 1200, "incarnation": 2, "uptime_s": 20.0}"#,
        );
        let second = status_line(d);
        assert!(
            second.starts_with("learner 150 steps (5.0/s) | env steps/s a0 100 a1 0 |"),
            "{second}"
        );
    }

    #[test]
    fn the_final_line_says_whether_the_counters_reconcile() {
        let dir = tempfile::tempdir().unwrap();
        assert!(final_line(dir.path()).is_none());
        put(
            dir.path(),
            "summary.json",
            r#"{"duration_s": 600.0, "learner_steps": 2000, "learner_steps_per_s": 3.3,
                "actor_steps": 18000, "env_steps_per_s": 30.0, "eval_env_steps": 4000,
                "eval_success_rate_run_average": 0.1, "eval_episodes": 10,
                "eval_mean_dense_stage_run_average": 0.4,
                "eval_success_rate": 0.5, "eval_mean_dense_stage": 0.9,
                "final_eval": {"episodes": 50},
                "actor_restarts": 1, "spontaneous_exits": {"actor": 1, "eval": 0},
                "reconciled": false, "unaccounted": 3}"#,
        );
        assert_eq!(
            final_line(dir.path()).unwrap(),
            "10.0 min: 2000 learner steps (3.3/s), 18000 env steps (30/s), 4000 evaluation env steps; \
             final policy over 50 episodes: success 0.50, dense stage 0.90; \
             evaluation over the run: 10 episodes, success 0.10, dense stage 0.40; 1 actor restarts, \
             0 learner restarts (0 steps lost), 1 spontaneous exits; counters do NOT reconcile (3 unaccounted)"
        );
    }
}
