//! `learner summarize --run-dir DIR`: merges the stats files the processes
//! of a `launch/local.sh` run wrote into `DIR/summary.json`.
//!
//! Inputs (all in the run directory):
//! - `actor-K.rR.stats.json`: actor `K`'s `R`-th incarnation (restarts count
//!   up from 0), kept current while it ran, so a killed one still counts;
//! - `eval.rR.stats.json` and `eval.jsonl`: the evaluation actor;
//! - `replay.stats.json`: the replay server's final counters;
//! - `learner.stats.json`: the learner's;
//! - with actors on other hosts (`launch/local.sh --listen`): their
//!   `actor-K.rR.stats.json`, forwarded by the bridges and tagged `"host"`,
//!   and `bridge.rR.stats.json`, this host's bridge's counters;
//! - `exits.jsonl`: one line per process exit the launcher saw (see
//!   [`ExitRecord`]), counted per process kind as `spontaneous_exits`,
//!   `killed_exits` and `clean_exits`.
//!
//! Every transition an actor published is either stored by the replay
//! server or dropped for a named reason; `reconciled` checks
//! `transitions_published = transitions_stored + transitions_dropped.total`
//! (equivalently: published = received + the drops before receipt).

use super::TrainError;
use serde::Serialize;
use serde_json::{Map, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Arguments of `learner summarize`.
#[derive(Debug, Clone, clap::Args)]
pub struct SummarizeArgs {
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Actor restarts the launcher performed.
    #[arg(long, default_value_t = 0)]
    pub actor_restarts: u64,
    /// Wall time of the run.
    #[arg(long, default_value_t = 0.0)]
    pub duration_s: f64,
    /// Training actors the run had.
    #[arg(long, default_value_t = 0)]
    pub actors: u64,
    /// Learner restarts the launcher performed.
    #[arg(long, default_value_t = 0)]
    pub learner_restarts: u64,
}

/// Drops, each with its reason.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Dropped {
    pub total: u64,
    /// Actor side: no replay server was connected when it sent.
    pub no_receiver: u64,
    /// Actor side: the replay queue stayed full past the insert timeout.
    pub backpressure: u64,
    /// Actor side: the send failed (interrupted by the stop request while
    /// waiting on a full replay queue).
    pub send_failed: u64,
    /// Replay side: sender spoke another protocol version.
    pub protocol_version: u64,
    /// Replay side: frame geometry did not match the config.
    pub malformed: u64,
    /// Replay side: evaluation transitions (not training data).
    pub evaluation: u64,
    /// Delivered into the queue of a replay server by an actor incarnation
    /// that was then killed, and not taken out of the queue: the rest of
    /// `published - stored - (the reasons above)`; nonzero only for runs with
    /// killed actors (`actor_restarts > 0`).
    pub lost_with_killed_actor: u64,
    /// Delivered by actors on another host to their host's bridge and
    /// never handed to the replay server by this host's bridge (on the way
    /// when a link or a bridge went down): what the remote actors' stats
    /// (tagged `"host"` by the bridge) say they delivered, less the
    /// `delivered` of this host's `bridge.rR.stats.json` files.
    pub lost_in_bridge: u64,
}

/// The process kinds of a run, the keys of the exit counts.
pub const PROCESS_KINDS: [&str; 4] = ["actor", "eval", "learner", "replay"];

/// Signals someone sends to stop a process (a test, the user, the
/// launcher): a process they end was killed. Any other signal (SEGV, ABRT,
/// BUS, ...) is the process's own crash.
pub const STOP_SIGNALS: [&str; 4] = ["KILL", "TERM", "INT", "HUP"];

/// One line of `exits.jsonl`, written by `launch/local.sh` for every
/// process exit it reaps.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct ExitRecord {
    /// `actor-K`, `eval`, `learner`, `replay`.
    pub process: String,
    /// `actor`, `eval`, `learner`, `replay`.
    pub kind: String,
    /// The status `wait` gave (128 + N for signal N).
    pub status: i32,
    /// The signal's name (`KILL`, `SEGV`, ...) when a signal ended it.
    pub signal: Option<String>,
    /// `run`: it exited while the run went on (the launcher restarts an
    /// actor or the evaluator, and stops the run for the others);
    /// `shutdown`: while the launcher stopped the run.
    pub phase: String,
}

/// How a process ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitCause {
    /// By itself with a non-zero status, or by a signal of its own making
    /// (a crash).
    Spontaneous,
    /// By one of [`STOP_SIGNALS`].
    Killed,
    /// By itself with status 0 (finished, or stopped cleanly on SIGTERM).
    Clean,
}

impl ExitRecord {
    /// How the process ended.
    pub fn cause(&self) -> ExitCause {
        match (&self.signal, self.status) {
            (Some(signal), _) if STOP_SIGNALS.contains(&signal.as_str()) => ExitCause::Killed,
            (None, 0) => ExitCause::Clean,
            _ => ExitCause::Spontaneous,
        }
    }
}

/// `summary.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Summary {
    pub run_dir: PathBuf,
    pub duration_s: f64,
    pub actors: u64,
    /// Environment steps of the training actors (all incarnations).
    pub actor_steps: u64,
    pub eval_env_steps: u64,
    pub transitions_published: u64,
    pub transitions_received: u64,
    pub transitions_stored: u64,
    pub transitions_dropped: Dropped,
    /// `published == stored + dropped.total`, with nothing unexplained.
    pub reconciled: bool,
    /// `published - stored - dropped.total` (0 when reconciled).
    pub unaccounted: i64,
    /// Gaps in the actors' sequence numbers the replay server saw. Each is
    /// one of the actor-side drops above (a later transition of the same
    /// actor arrived), so it is a cross-check, not another reason: a run
    /// with more gaps than actor-side drops lost transitions in transit and
    /// does not reconcile.
    pub replay_sequence_gaps: u64,
    pub learner_steps: u64,
    pub param_versions_published: u64,
    /// Newest parameter version each actor (latest incarnation) acted with.
    pub param_version_applied_per_actor: BTreeMap<String, u64>,
    pub actor_restarts: u64,
    /// Learners the launcher restarted after a signal ended them.
    pub learner_restarts: u64,
    /// Learner steps done by a killed learner after its last checkpoint
    /// (each incarnation's last recorded step minus the step its successor
    /// resumed from): the work a restart redid. The learner records its
    /// step every 2 s and after each checkpoint, so this misses at most
    /// the steps of the 2 s before the kill.
    pub learner_steps_lost: u64,
    /// Incarnations whose stats file was not final (killed).
    pub actor_incarnations_killed: u64,
    /// Per process kind ([`PROCESS_KINDS`]): exits by the process itself
    /// with a non-zero status, or crashes (a signal not in
    /// [`STOP_SIGNALS`]), at any time; a healthy run has none. `null`
    /// without `exits.jsonl` (a run not supervised by `launch/local.sh`).
    pub spontaneous_exits: Option<BTreeMap<String, u64>>,
    /// Per process kind: processes a stop signal ended while the run went
    /// on (sent by a test or the user; the launcher's own stop at the end
    /// is not counted).
    pub killed_exits: Option<BTreeMap<String, u64>>,
    /// Per process kind: exits with status 0 while the run went on (a
    /// learner that finished its steps, an actor stopped with SIGTERM).
    pub clean_exits: Option<BTreeMap<String, u64>>,
    /// The final policy's success rate: `actor eval` of the run's last
    /// checkpoint on evaluation seeds (`launch/local.sh --final-eval N`,
    /// `RUN_DIR/final_eval.json`); null without one.
    pub eval_success_rate: Option<f64>,
    /// The final policy's mean highest dense stage (as above).
    pub eval_mean_dense_stage: Option<f64>,
    /// `RUN_DIR/final_eval.json` as `actor eval --json` printed it (null
    /// without one).
    pub final_eval: Option<Value>,
    /// Evaluation episodes the evaluation actor ran during the run.
    pub eval_episodes: u64,
    /// Fraction of those that ended in success: an average over the whole
    /// run, with every parameter version it saw (null: none ran).
    pub eval_success_rate_run_average: Option<f64>,
    /// Their mean highest dense stage (run average, as above).
    pub eval_mean_dense_stage_run_average: Option<f64>,
    /// Total environment steps per second of the training actors (each
    /// actor's steps over its time alive, summed over actors).
    pub env_steps_per_s: f64,
    /// The learner's updates over its time alive.
    pub learner_steps_per_s: f64,
    /// Transitions stored per second of the replay server's uptime.
    pub transitions_per_s: f64,
    /// Files that were expected but missing or unreadable.
    pub missing: Vec<String>,
    /// The replay server's final counters, as it wrote them.
    pub replay: Value,
}

/// A JSON file's value (None while it is missing, being replaced or cut).
pub(super) fn read_json(path: &Path) -> Option<Value> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(text.trim()).ok()
}

fn num(v: &Value, key: &str) -> u64 {
    v.get(key).and_then(Value::as_u64).unwrap_or(0)
}

/// The replay server's counters, wherever its stats file nests them.
fn replay_counters(v: &Value) -> Map<String, Value> {
    for key in ["stats", "replay", "counters"] {
        if let Some(Value::Object(m)) = v.get(key)
            && m.contains_key("transitions_received")
        {
            return m.clone();
        }
    }
    v.as_object().cloned().unwrap_or_default()
}

/// Merges the run directory's stats files.
pub fn summarize(args: &SummarizeArgs) -> Result<Summary, TrainError> {
    let dir = &args.run_dir;
    let mut s = Summary {
        run_dir: dir.clone(),
        duration_s: args.duration_s,
        actors: args.actors,
        actor_restarts: args.actor_restarts,
        ..Summary::default()
    };
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(super::io_err(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    // (actor id) -> (incarnation number, param version) of the newest.
    let mut newest: BTreeMap<u64, (u64, u64)> = BTreeMap::new();
    // (actor id) -> (env steps, seconds alive), over its incarnations.
    let mut acting: BTreeMap<u64, (u64, f64)> = BTreeMap::new();
    let (mut no_receiver, mut backpressure, mut send_failed) = (0, 0, 0);
    let (mut delivered, mut killed_delivered) = (0, 0);
    // Delivered by actors on other hosts (to their bridge), and by this
    // host's bridge to the replay server.
    let (mut remote_delivered, mut bridged, mut with_bridge) = (0, 0, false);
    for path in &entries {
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let Some(stem) = name.strip_suffix(".stats.json") else {
            continue;
        };
        let (role, incarnation) = match stem.rsplit_once(".r") {
            Some((role, r)) => match r.parse::<u64>() {
                Ok(r) => (role, r),
                Err(_) => continue,
            },
            None => continue,
        };
        if role == "bridge" {
            match read_json(path) {
                Some(v) => bridged += num(&v, "delivered"),
                None => s.missing.push(name.to_owned()),
            }
            with_bridge = true;
            continue;
        }
        if !(role.starts_with("actor-") || role == "eval") {
            continue;
        }
        let Some(v) = read_json(path) else {
            s.missing.push(name.to_owned());
            continue;
        };
        if v.get("host").is_some() {
            remote_delivered += num(&v, "delivered");
        }
        s.transitions_published += num(&v, "published");
        delivered += num(&v, "delivered");
        no_receiver += num(&v, "dropped_no_receiver");
        backpressure += num(&v, "dropped_backpressure");
        send_failed += num(&v, "dropped_send_failed");
        if v.get("final_record").and_then(Value::as_bool) != Some(true) {
            s.actor_incarnations_killed += 1;
            killed_delivered += num(&v, "delivered");
        }
        if role == "eval" {
            s.eval_env_steps += num(&v, "env_steps");
            continue;
        }
        s.actor_steps += num(&v, "env_steps");
        let id = num(&v, "actor_id");
        let a = acting.entry(id).or_default();
        a.0 += num(&v, "env_steps");
        a.1 += v.get("uptime_s").and_then(Value::as_f64).unwrap_or(0.0);
        let version = num(&v, "param_version_applied");
        let e = newest.entry(id).or_insert((incarnation, version));
        if incarnation >= e.0 {
            *e = (incarnation, version);
        }
    }
    s.param_version_applied_per_actor = newest
        .into_iter()
        .map(|(id, (_, v))| (id.to_string(), v))
        .collect();

    match read_json(&dir.join("replay.stats.json")) {
        Some(v) => {
            let r = replay_counters(&v);
            let r = Value::Object(r);
            s.transitions_received = num(&r, "transitions_received");
            s.transitions_stored = num(&r, "transitions_stored");
            s.transitions_dropped.protocol_version = num(&r, "dropped_protocol");
            s.transitions_dropped.malformed = num(&r, "dropped_malformed");
            s.transitions_dropped.evaluation = num(&r, "dropped_evaluation");
            s.replay_sequence_gaps = num(&r, "transitions_lost_in_transit");
            s.replay = v;
        }
        None => s.missing.push("replay.stats.json".into()),
    }
    match read_json(&dir.join("learner.stats.json")) {
        Some(v) => {
            s.learner_steps = num(&v, "learner_steps");
            s.param_versions_published = num(&v, "param_versions_published");
            s.learner_steps_per_s = v
                .get("learner_steps_per_s")
                .and_then(Value::as_f64)
                .unwrap_or(0.0);
        }
        None if dir.join("learner.log").exists() => s.missing.push("learner.stats.json".into()),
        None => {}
    }
    let d = &mut s.transitions_dropped;
    if with_bridge {
        d.lost_in_bridge = remote_delivered.saturating_sub(bridged);
    }
    d.no_receiver = no_receiver;
    d.backpressure = backpressure;
    d.send_failed = send_failed;
    let explained = s.transitions_stored
        + d.no_receiver
        + d.backpressure
        + d.send_failed
        + d.protocol_version
        + d.malformed
        + d.evaluation
        + d.lost_in_bridge;
    let rest = s.transitions_published as i64 - explained as i64;
    // Transitions a killed incarnation had delivered but the replay server
    // never took out of its queue: bounded by what those actors delivered
    // beyond what was received.
    let killed_tail = delivered as i64 - s.transitions_received as i64;
    if s.actor_incarnations_killed > 0
        && rest > 0
        && rest <= killed_tail.min(killed_delivered as i64)
    {
        d.lost_with_killed_actor = rest as u64;
    }
    d.total = d.no_receiver
        + d.backpressure
        + d.send_failed
        + d.protocol_version
        + d.malformed
        + d.evaluation
        + d.lost_with_killed_actor
        + d.lost_in_bridge;
    s.unaccounted = s.transitions_published as i64 - (s.transitions_stored + d.total) as i64;
    let actor_side = d.no_receiver + d.backpressure + d.send_failed;
    s.reconciled = s.unaccounted == 0
        && s.replay_sequence_gaps <= actor_side + d.lost_with_killed_actor + d.lost_in_bridge
        && s.missing.is_empty();

    if let Ok(text) = std::fs::read_to_string(dir.join("eval.jsonl")) {
        let (mut n, mut ok, mut stage) = (0u64, 0u64, 0.0f64);
        for line in text.lines() {
            if let Ok(v) = serde_json::from_str::<Value>(line) {
                n += 1;
                ok += u64::from(v.get("success").and_then(Value::as_bool) == Some(true));
                stage += v.get("dense_stage").and_then(Value::as_f64).unwrap_or(0.0);
            }
        }
        s.eval_episodes = n;
        if n > 0 {
            s.eval_success_rate_run_average = Some(ok as f64 / n as f64);
            s.eval_mean_dense_stage_run_average = Some(stage / n as f64);
        }
    }
    s.learner_restarts = args.learner_restarts;
    // learner.r0.stats.json .. learner.r(N-1): the killed incarnations, in
    // order; learner.stats.json: the last one.
    let mut incarnations: Vec<Value> = (0..args.learner_restarts)
        .filter_map(|r| read_json(&dir.join(format!("learner.r{r}.stats.json"))))
        .collect();
    if let Some(last) = read_json(&dir.join("learner.stats.json")) {
        incarnations.push(last);
    }
    s.learner_steps_lost = incarnations
        .windows(2)
        .map(|w| num(&w[0], "learner_steps").saturating_sub(num(&w[1], "resumed_from_step")))
        .sum();
    if let Some(v) = read_json(&dir.join("final_eval.json")) {
        s.eval_success_rate = v.get("success_rate").and_then(Value::as_f64);
        s.eval_mean_dense_stage = v.get("mean_dense_stage").and_then(Value::as_f64);
        s.final_eval = Some(v);
    }
    if let Ok(text) = std::fs::read_to_string(dir.join("exits.jsonl")) {
        count_exits(&mut s, &text);
    }
    // Rates over the time each process was up (startup and the shutdown
    // grace period of the launcher excluded).
    s.env_steps_per_s = acting
        .values()
        .filter(|(_, t)| *t > 0.0)
        .map(|(n, t)| *n as f64 / t)
        .sum();
    let replay_uptime = s
        .replay
        .get("uptime_s")
        .and_then(Value::as_f64)
        .unwrap_or(0.0);
    let seconds = if replay_uptime > 0.0 {
        replay_uptime
    } else {
        s.duration_s
    };
    if seconds > 0.0 {
        s.transitions_per_s = s.transitions_stored as f64 / seconds;
    }
    super::write_json_atomic(&dir.join("summary.json"), &s)?;
    Ok(s)
}

/// Counts the lines of `exits.jsonl` into `s` (lines that do not parse
/// are skipped: a launcher killed mid-write leaves at most one).
fn count_exits(s: &mut Summary, text: &str) {
    let zero =
        || -> BTreeMap<String, u64> { PROCESS_KINDS.iter().map(|k| (k.to_string(), 0)).collect() };
    let (mut spontaneous, mut killed, mut clean) = (zero(), zero(), zero());
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let Ok(exit) = serde_json::from_str::<ExitRecord>(line) else {
            continue;
        };
        let during_run = exit.phase == "run";
        let counts = match exit.cause() {
            ExitCause::Spontaneous => &mut spontaneous,
            ExitCause::Killed if during_run => &mut killed,
            ExitCause::Clean if during_run => &mut clean,
            // The launcher stopping the run.
            ExitCause::Killed | ExitCause::Clean => continue,
        };
        *counts.entry(exit.kind).or_default() += 1;
    }
    s.spontaneous_exits = Some(spontaneous);
    s.killed_exits = Some(killed);
    s.clean_exits = Some(clean);
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn put(dir: &Path, name: &str, v: Value) {
        std::fs::write(dir.join(name), v.to_string()).unwrap();
    }

    fn args(dir: &Path) -> SummarizeArgs {
        SummarizeArgs {
            run_dir: dir.to_owned(),
            actor_restarts: 0,
            duration_s: 10.0,
            actors: 2,
            learner_restarts: 0,
        }
    }

    fn replay(dir: &Path, received: u64, stored: u64, eval: u64) {
        put(
            dir,
            "replay.stats.json",
            json!({"transitions_received": received, "transitions_stored": stored,
                   "dropped_protocol": 0, "dropped_malformed": 0, "dropped_evaluation": eval,
                   "transitions_lost_in_transit": 0}),
        );
    }

    #[test]
    fn counters_of_every_incarnation_add_up_and_reconcile() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        put(
            d,
            "actor-0.r0.stats.json",
            json!({"actor_id": 0, "env_steps": 100, "published": 105,
            "delivered": 100, "dropped_no_receiver": 5, "param_version_applied": 40, "final_record": true}),
        );
        put(
            d,
            "actor-1.r0.stats.json",
            json!({"actor_id": 1, "env_steps": 50, "published": 52,
            "delivered": 52, "param_version_applied": 10, "final_record": true}),
        );
        put(
            d,
            "actor-1.r1.stats.json",
            json!({"actor_id": 1, "env_steps": 20, "published": 21,
            "delivered": 21, "param_version_applied": 30, "final_record": true}),
        );
        put(
            d,
            "eval.r0.stats.json",
            json!({"actor_id": 2, "env_steps": 9, "published": 10,
            "delivered": 10, "final_record": true}),
        );
        replay(d, 183, 173, 10);
        put(
            d,
            "learner.stats.json",
            json!({"learner_steps": 7, "param_versions_published": 3}),
        );
        std::fs::write(
            d.join("eval.jsonl"),
            "{\"success\":true,\"dense_stage\":1.25}\n{\"success\":false,\"dense_stage\":0.25}\n",
        )
        .unwrap();
        let s = summarize(&args(d)).unwrap();
        assert_eq!(s.actor_steps, 170);
        assert_eq!(s.transitions_published, 188);
        assert_eq!(s.transitions_dropped.no_receiver, 5);
        assert_eq!(s.transitions_dropped.evaluation, 10);
        assert!(s.reconciled, "{s:?}");
        assert_eq!(s.param_version_applied_per_actor["1"], 30);
        assert_eq!(s.eval_success_rate_run_average, Some(0.5));
        // No final evaluation: the final policy's figures are unknown.
        assert_eq!(s.eval_success_rate, None);
        std::fs::write(
            d.join("final_eval.json"),
            "{\"episodes\":50,\"success_rate\":0.25,\"mean_dense_stage\":0.75}",
        )
        .unwrap();
        let s = summarize(&args(d)).unwrap();
        assert_eq!(s.eval_success_rate, Some(0.25));
        assert_eq!(s.eval_mean_dense_stage, Some(0.75));
        assert_eq!(s.eval_success_rate_run_average, Some(0.5));
        assert_eq!(s.final_eval.as_ref().unwrap()["episodes"], 50);
        assert_eq!(s.learner_steps, 7);
        assert!(d.join("summary.json").is_file());
    }

    #[test]
    fn a_missing_transition_is_not_reconciled() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        put(
            d,
            "actor-0.r0.stats.json",
            json!({"actor_id": 0, "published": 10, "delivered": 10,
            "final_record": true}),
        );
        replay(d, 9, 9, 0);
        let s = summarize(&args(d)).unwrap();
        assert!(!s.reconciled);
        assert_eq!(s.unaccounted, 1);
    }

    #[test]
    fn a_drop_the_replay_sees_as_a_gap_is_counted_once() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        put(
            d,
            "actor-0.r0.stats.json",
            json!({"actor_id": 0, "published": 10, "delivered": 9,
            "dropped_backpressure": 1, "final_record": true}),
        );
        put(
            d,
            "replay.stats.json",
            json!({"transitions_received": 9, "transitions_stored": 9,
            "transitions_lost_in_transit": 1}),
        );
        let s = summarize(&args(d)).unwrap();
        assert!(s.reconciled, "{s:?}");
        assert_eq!(s.transitions_dropped.total, 1);
        // A gap no actor-side drop explains is a loss.
        put(
            d,
            "replay.stats.json",
            json!({"transitions_received": 9, "transitions_stored": 9,
            "transitions_lost_in_transit": 2}),
        );
        assert!(!summarize(&args(d)).unwrap().reconciled);
    }

    #[test]
    fn transitions_lost_between_hosts_are_a_named_drop_and_reconcile() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        put(
            d,
            "actor-0.r0.stats.json",
            json!({"actor_id": 0, "published": 10, "delivered": 10, "final_record": true}),
        );
        // Actor 1 ran on host b: it delivered 20 to b's bridge, of which this
        // host's bridge (two incarnations) handed 17 to the replay server.
        put(
            d,
            "actor-1.r0.stats.json",
            json!({"actor_id": 1, "published": 20, "delivered": 20, "final_record": true,
                   "host": "b"}),
        );
        put(d, "bridge.r0.stats.json", json!({"delivered": 12}));
        put(d, "bridge.r1.stats.json", json!({"delivered": 5}));
        put(
            d,
            "replay.stats.json",
            json!({"transitions_received": 27, "transitions_stored": 27,
                   "transitions_lost_in_transit": 3}),
        );
        let s = summarize(&args(d)).unwrap();
        assert_eq!(s.transitions_dropped.lost_in_bridge, 3);
        assert_eq!(s.transitions_dropped.total, 3);
        assert!(s.reconciled, "{s:?}");
        // The same losses without the bridge's counters are unexplained.
        std::fs::remove_file(d.join("bridge.r0.stats.json")).unwrap();
        std::fs::remove_file(d.join("bridge.r1.stats.json")).unwrap();
        let s = summarize(&args(d)).unwrap();
        assert_eq!(s.transitions_dropped.lost_in_bridge, 0);
        assert!(!s.reconciled);
    }

    #[test]
    fn spontaneous_exits_are_counted_apart_from_kills() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        replay(d, 0, 0, 0);
        assert_eq!(summarize(&args(d)).unwrap().spontaneous_exits, None);
        let line = |process: &str, kind: &str, status: i32, signal: Option<&str>, phase: &str| {
            json!({"process": process, "kind": kind, "status": status,
                   "signal": signal, "phase": phase})
            .to_string()
        };
        let lines = [
            // The ExceedsMaxBorrows exits: status 1, restarted.
            line("actor-1", "actor", 1, None, "run"),
            line("eval", "eval", 1, None, "run"),
            // A test's kill -9, a user's SIGTERM (the actor exits 0).
            line("actor-0", "actor", 137, Some("KILL"), "run"),
            line("actor-0", "actor", 0, None, "run"),
            // A crash is spontaneous, whatever the phase.
            line("actor-1", "actor", 134, Some("ABRT"), "run"),
            line("learner", "learner", 139, Some("SEGV"), "shutdown"),
            // The launcher's stop: neither.
            line("actor-1", "actor", 0, None, "shutdown"),
            line("replay", "replay", 137, Some("KILL"), "shutdown"),
            "{\"process\": \"actor-0\", \"kind\"".to_string(),
        ];
        std::fs::write(d.join("exits.jsonl"), lines.join("\n")).unwrap();
        let s = summarize(&args(d)).unwrap();
        let counts = |m: Option<BTreeMap<String, u64>>| {
            let m = m.expect("exits.jsonl was read");
            PROCESS_KINDS.map(|k| m[k])
        };
        // actor, eval, learner, replay
        assert_eq!(counts(s.spontaneous_exits), [2, 1, 1, 0]);
        assert_eq!(counts(s.killed_exits), [1, 0, 0, 0]);
        assert_eq!(counts(s.clean_exits), [1, 0, 0, 0]);
        let v: Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(v["spontaneous_exits"]["eval"], 1);
    }

    #[test]
    fn the_tail_of_a_killed_actor_is_a_named_drop() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        put(
            d,
            "actor-0.r0.stats.json",
            json!({"actor_id": 0, "published": 10, "delivered": 10}),
        );
        put(
            d,
            "actor-0.r1.stats.json",
            json!({"actor_id": 0, "published": 5, "delivered": 5,
            "final_record": true}),
        );
        replay(d, 13, 13, 0);
        let s = summarize(&args(d)).unwrap();
        assert_eq!(s.actor_incarnations_killed, 1);
        assert_eq!(s.transitions_dropped.lost_with_killed_actor, 2);
        assert!(s.reconciled, "{s:?}");
    }
}
