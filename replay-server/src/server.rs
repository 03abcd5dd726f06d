//! The replay server process: ingest, rate limiting, batches, priorities,
//! stats.

use crate::rate_limiter::{RateLimiter, RateLimiterError};
use crate::table::{
    InsertOutcome, ReplayTable, SnapshotError, StreamCounters, TableConfig, TableError,
};
use iceoryx2::prelude::Service;
use protocol::replay_stats::ReplayStats;
use protocol::replay_to_learner::BatchViewMut;
use protocol::transport::{MAX_BATCH_CREDITS, ReplayLink, RunId, TransitionSample, TransportError};
use protocol::{Config, PROTOCOL_VERSION};
use rand::SeedableRng;
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Errors of the server.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Table(#[from] TableError),
    #[error(transparent)]
    RateLimiter(#[from] RateLimiterError),
    #[error("cannot write stats file {path}: {source}")]
    StatsFile {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write the replay snapshot {path}: {source}")]
    SnapshotWrite {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot restore the replay snapshot {path}: {source}")]
    SnapshotRead {
        path: PathBuf,
        #[source]
        source: SnapshotError,
    },
}

/// Process-level options (not part of the run config).
#[derive(Debug, Clone)]
pub struct ServerOptions {
    /// Where to write the final (and periodic) counters as JSON.
    pub stats_path: Option<PathBuf>,
    /// Period of the stats log line, publication and file.
    pub stats_interval: Duration,
    /// Stop after this long (None: until SIGINT/SIGTERM).
    pub max_duration: Option<Duration>,
    /// Threads decompressing a batch's frames (1: none spawned).
    pub decode_threads: usize,
    /// Where the table is saved at exit (None: not saved).
    pub snapshot_path: Option<PathBuf>,
    /// Restore the table from `snapshot_path` at start, when the file is
    /// there (a resumed run; without the file the table starts empty, and
    /// the log says so).
    pub restore: bool,
}

impl Default for ServerOptions {
    fn default() -> Self {
        Self {
            stats_path: None,
            stats_interval: Duration::from_secs(1),
            max_duration: None,
            decode_threads: 1,
            snapshot_path: None,
            restore: false,
        }
    }
}

/// The counters written at exit (and every stats interval): the published
/// [`ReplayStats`] plus the drops by reason, the limiter and per-actor
/// streams.
#[derive(Debug, Clone, Serialize)]
pub struct FinalStats {
    #[serde(flatten)]
    pub stats: ReplayStats,
    /// Received but not stored: the sum of `dropped_by_reason`.
    pub transitions_dropped: u64,
    pub dropped_by_reason: BTreeMap<&'static str, u64>,
    pub bytes_per_stored_transition: f64,
    /// The frame arena's fixed size (0 while its first frames size it) and
    /// the frames evicted early to make room in it (see `table.rs`).
    pub frame_arena_bytes: u64,
    pub frames_evicted_for_bytes: u64,
    pub rate_limiter: RateLimiter,
    pub per_actor: BTreeMap<u32, StreamCounters>,
}

/// Transitions taken off the actors' shared-memory queues, waiting for the
/// rate limiter: one FIFO per actor id, inserted round-robin.
///
/// Why: one iceoryx2 subscriber receives from its publishers in a fixed
/// order, so while the limiter admitted a few transitions per update,
/// reading straight from the transport always found actor 0's queue full
/// again and starved the others (19,129 against 616 stored in 10 minutes
/// with 2 actors). Now the server refills the staging only once it has run
/// dry, and keeps each staged transition borrowed (zero-copy: the sample in
/// shared memory) until it is inserted. iceoryx2 skips a publisher whose
/// samples this subscriber already holds
/// [`protocol::transport::MAX_BORROWED_TRANSITIONS`] of, so one refill
/// takes at most that many from each actor, and the limiter then admits
/// the actors in turn. Backpressure still works: while the staging holds
/// transitions nobody reads the queues, so the actors' sends wait.
pub struct Staging<S: Service> {
    queues: BTreeMap<u32, VecDeque<TransitionSample<S>>>,
    /// The actor served last; the next pop starts after it.
    last: Option<u32>,
    len: usize,
}

impl<S: Service> Default for Staging<S> {
    fn default() -> Self {
        Self {
            queues: BTreeMap::new(),
            last: None,
            len: 0,
        }
    }
}

impl<S: Service> Staging<S> {
    /// Whether no transition is waiting.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Queues one transition behind its actor's earlier ones.
    pub fn push(&mut self, t: TransitionSample<S>) {
        self.queues
            .entry(t.header().actor_id)
            .or_default()
            .push_back(t);
        self.len += 1;
    }

    /// The oldest transition of the next actor (in id order, after the one
    /// served last) that has one.
    pub fn pop(&mut self) -> Option<TransitionSample<S>> {
        if self.len == 0 {
            return None;
        }
        let after = self.last.map_or(0, |a| a.saturating_add(1));
        let next = self
            .queues
            .range(after..)
            .chain(self.queues.range(..after))
            .find(|(_, q)| !q.is_empty())
            .map(|(&id, _)| id)?;
        self.last = Some(next);
        self.len -= 1;
        self.queues.get_mut(&next).and_then(VecDeque::pop_front)
    }
}

/// The server state: table, limiter, counters. Driven by
/// [`ReplayProcess::poll`] over a [`ReplayLink`].
pub struct ReplayServer {
    pub table: ReplayTable,
    pub limiter: RateLimiter,
    pub batch_size: usize,
    rng: rand_chacha::ChaCha8Rng,
    stats: ReplayStats,
    credits: u64,
    batch_seq: u64,
    started: Instant,
    insert_blocked_since: Option<Instant>,
    sample_blocked_since: Option<Instant>,
}

impl ReplayServer {
    /// From the run config.
    pub fn new(config: &Config) -> Result<Self, ServerError> {
        let table = ReplayTable::new(TableConfig::from_config(config)?)?;
        let r = &config.replay;
        let limiter = RateLimiter::new(
            r.min_size,
            f64::from(r.samples_per_insert),
            f64::from(r.samples_per_insert_tolerance),
            config.d4pg.batch_size,
        )?;
        Ok(Self {
            table,
            limiter,
            batch_size: config.d4pg.batch_size,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(config.run.seed ^ 0x7265706c6179),
            stats: ReplayStats {
                protocol_version: PROTOCOL_VERSION,
                ..Default::default()
            },
            credits: 0,
            batch_seq: 0,
            started: Instant::now(),
            insert_blocked_since: None,
            sample_blocked_since: None,
        })
    }

    fn size(&self) -> u64 {
        self.table.items() as u64
    }

    /// Whether the limiter lets one more transition in; tracks blocked time.
    pub fn insert_allowed(&mut self) -> bool {
        let ok = self.limiter.can_insert(self.size());
        match (ok, self.insert_blocked_since) {
            (false, None) => {
                self.stats.insert_blocked_events += 1;
                self.insert_blocked_since = Some(Instant::now());
            }
            (true, Some(t)) => {
                self.stats.insert_blocked_ms += t.elapsed().as_millis() as u64;
                self.insert_blocked_since = None;
            }
            _ => {}
        }
        ok
    }

    /// Whether a batch may be sampled now (a credit is outstanding and the
    /// limiter agrees); tracks blocked time.
    pub fn sample_allowed(&mut self) -> bool {
        if self.credits == 0 {
            return false;
        }
        let ok = self.limiter.can_sample(self.batch_size as u64, self.size())
            && self.table.action_dim() > 0;
        match (ok, self.sample_blocked_since) {
            (false, None) => {
                self.stats.sample_blocked_events += 1;
                self.sample_blocked_since = Some(Instant::now());
            }
            (true, Some(t)) => {
                self.stats.sample_blocked_ms += t.elapsed().as_millis() as u64;
                self.sample_blocked_since = None;
            }
            _ => {}
        }
        ok
    }

    /// Inserts one message into the table and the limiter.
    pub fn insert(&mut self, header: &protocol::actor_to_replay::TransitionHeader, frame: &[u8]) {
        if let InsertOutcome::Stored { items } = self.table.insert(header, frame) {
            self.limiter.record_inserts(items as u64);
        }
    }

    /// Applies one priority message; returns the credits it grants.
    pub fn apply_priorities(
        &mut self,
        entries: &[protocol::learner_to_replay::PriorityEntry],
        credits: u32,
    ) {
        for e in entries {
            self.table.update_priority(e.key, e.priority);
        }
        self.credits = (self.credits + u64::from(credits)).min(MAX_BATCH_CREDITS as u64);
    }

    /// The counters as published.
    pub fn stats(&mut self) -> ReplayStats {
        let c = self.table.counters();
        let s = &mut self.stats;
        s.transitions_received = c.received;
        s.transitions_stored = c.stored;
        s.dropped_protocol = c.dropped_protocol;
        s.dropped_malformed = c.dropped_malformed;
        s.dropped_evaluation = c.dropped_evaluation;
        s.transitions_lost_in_transit = c.lost_in_transit;
        s.frames_evicted = c.frames_evicted;
        s.items_inserted = c.items_inserted;
        s.items_evicted = c.items_evicted;
        s.items_abandoned = c.items_abandoned;
        s.items_in_table = self.table.items() as u64;
        s.frames_in_store = self.table.frames();
        s.frame_bytes_stored = self.table.frame_bytes_stored();
        s.items_sampled = c.items_sampled;
        s.priority_updates = c.priority_updates;
        s.priority_updates_stale = c.priority_updates_stale;
        s.credits_outstanding = self.credits;
        s.actor_incarnations = c.actor_incarnations;
        s.insert_blocked_now = u32::from(self.insert_blocked_since.is_some());
        s.uptime_s = self.started.elapsed().as_secs_f64();
        *s
    }

    /// Everything for the stats file.
    pub fn final_stats(&mut self) -> FinalStats {
        let stats = self.stats();
        let dropped_by_reason = BTreeMap::from([
            ("protocol_version", stats.dropped_protocol),
            ("malformed", stats.dropped_malformed),
            ("evaluation", stats.dropped_evaluation),
        ]);
        FinalStats {
            stats,
            transitions_dropped: dropped_by_reason.values().sum(),
            dropped_by_reason,
            bytes_per_stored_transition: self.table.bytes_per_stored_transition(),
            frame_arena_bytes: self.table.arena_bytes() as u64,
            frames_evicted_for_bytes: self.table.counters().frames_evicted_for_bytes,
            rate_limiter: self.limiter.clone(),
            per_actor: self.table.stream_counters().collect(),
        }
    }
}

impl ReplayServer {
    /// Saves the table and the rate limiter's counters to `path`, through
    /// `path.tmp` renamed when complete (a crash mid-write leaves the last
    /// good snapshot).
    pub fn write_snapshot(&self, path: &Path) -> Result<(), ServerError> {
        let err = |source| ServerError::SnapshotWrite {
            path: path.to_owned(),
            source,
        };
        let tmp = path.with_extension("tmp");
        let file = std::fs::File::create(&tmp).map_err(err)?;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
        self.table.write_snapshot(&mut w).map_err(err)?;
        use std::io::Write;
        w.write_all(&self.limiter.inserts.to_le_bytes())
            .and_then(|()| w.write_all(&self.limiter.samples.to_le_bytes()))
            .and_then(|()| w.flush())
            .map_err(err)?;
        w.into_inner()
            .map_err(|e| err(e.into_error()))?
            .sync_all()
            .map_err(err)?;
        std::fs::rename(&tmp, path).map_err(err)
    }

    /// Replaces the table and the rate limiter's counters with the
    /// snapshot at `path`; the table's own counters restart at zero (this
    /// process's stats count what it receives).
    pub fn restore_snapshot(&mut self, path: &Path) -> Result<(), ServerError> {
        let err = |source| ServerError::SnapshotRead {
            path: path.to_owned(),
            source,
        };
        let file = std::fs::File::open(path).map_err(|e| err(e.into()))?;
        let mut r = std::io::BufReader::with_capacity(1 << 20, file);
        let mut table =
            ReplayTable::read_snapshot(self.table.config().clone(), &mut r).map_err(err)?;
        let mut word = [0u8; 8];
        use std::io::Read;
        r.read_exact(&mut word).map_err(|e| err(e.into()))?;
        let inserts = u64::from_le_bytes(word);
        r.read_exact(&mut word).map_err(|e| err(e.into()))?;
        let samples = u64::from_le_bytes(word);
        table.set_decode_threads(self.table.decode_threads());
        table.reset_counters();
        self.table = table;
        self.limiter.inserts = inserts;
        self.limiter.samples = samples;
        Ok(())
    }
}

fn write_stats(path: &Path, stats: &FinalStats) -> Result<(), ServerError> {
    let err = |source| ServerError::StatsFile {
        path: path.to_owned(),
        source,
    };
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(stats).expect("stats serialise");
    std::fs::write(&tmp, text + "\n").map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

/// Transitions read off the transport in one refill of the staging, at
/// most (the actors' queues hold [`protocol::transport::TRANSITION_QUEUE`]
/// each).
const MAX_DRAIN: usize = 4096;

/// What one [`ReplayProcess::poll`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Progress {
    /// Priority messages (and credits) applied.
    pub priority_messages: usize,
    /// Transitions taken off the actors' queues into the staging.
    pub transitions_taken: usize,
    /// Transitions inserted into the table (as the rate limiter allowed).
    pub transitions_inserted: usize,
    /// Batches sampled and sent to the learner.
    pub batches_sent: usize,
}

impl Progress {
    /// Whether anything happened (else the loop may wait for a wake-up).
    pub fn any(&self) -> bool {
        self.priority_messages
            + self.transitions_taken
            + self.transitions_inserted
            + self.batches_sent
            > 0
    }
}

/// The replay server over its link: [`ReplayProcess::poll`] is one round of
/// the process loop, the same in the `replay-server` binary ([`run`]) and
/// in the `lockstep` binary (crate `runtime`, which polls it between the
/// actor's steps and the learner's updates, on iceoryx2's process-local
/// service).
pub struct ReplayProcess<S: Service> {
    pub server: ReplayServer,
    link: ReplayLink<S>,
    staging: Staging<S>,
    options: ServerOptions,
    next_stats: Instant,
    next_cleanup: Instant,
}

impl<S: Service> ReplayProcess<S> {
    /// Frees what dead processes of `run_id` left, builds the server
    /// (restoring the snapshot when `options` ask for it) and opens its
    /// side of the run's services.
    pub fn open(
        config: &Config,
        run_id: &RunId,
        options: &ServerOptions,
    ) -> Result<Self, ServerError> {
        let cleaned = protocol::transport::cleanup_stale::<S>(run_id)?;
        if cleaned > 0 {
            tracing::info!(
                cleaned,
                "removed resources of dead processes of this run id"
            );
        }
        let mut server = ReplayServer::new(config)?;
        server.table.set_decode_threads(options.decode_threads);
        match (&options.snapshot_path, options.restore) {
            (Some(path), true) if path.exists() => {
                let started = Instant::now();
                server.restore_snapshot(path)?;
                tracing::info!(
                    path = %path.display(),
                    frames = server.table.frames(),
                    items = server.table.items(),
                    seconds = started.elapsed().as_secs_f64(),
                    "replay snapshot restored"
                );
            }
            (Some(path), true) => tracing::warn!(
                path = %path.display(),
                "no replay snapshot: the table starts empty"
            ),
            _ => {}
        }
        let frame_bytes = server.table.config().stacked_frame_bytes();
        let max_batch = protocol::replay_to_learner::BatchLayout::with_conditions(
            server.batch_size,
            config.d4pg.n_step,
            protocol::actor_to_replay::ACTION_CAPACITY,
            frame_bytes,
            config.condition_len(),
        )
        .total_bytes;
        let link = ReplayLink::<S>::open(run_id, max_batch)?;
        tracing::info!(
            run_id = run_id.as_str(),
            capacity = config.replay.capacity,
            n_step = config.d4pg.n_step,
            batch_size = server.batch_size,
            frame_bytes,
            min_size = config.replay.min_size,
            samples_per_insert = config.replay.samples_per_insert,
            "replay server ready"
        );
        Ok(Self {
            server,
            link,
            staging: Staging::default(),
            options: options.clone(),
            next_stats: Instant::now() + options.stats_interval,
            next_cleanup: Instant::now() + Duration::from_secs(1),
        })
    }

    /// The server's side of the run's services.
    pub fn link(&self) -> &ReplayLink<S> {
        &self.link
    }

    /// One round: priorities and credits, then transitions as far as the
    /// rate limiter lets them in, then one batch per outstanding credit;
    /// the stats and the cleanup of dead processes when they are due.
    pub fn poll(&mut self) -> Result<Progress, ServerError> {
        let Self {
            server,
            link,
            staging,
            options,
            next_stats,
            next_cleanup,
        } = self;
        let mut progress = Progress::default();
        // Priorities and credits first: they unblock sampling.
        while let Some(p) = link.recv_priorities()? {
            if p.header().protocol_version == PROTOCOL_VERSION {
                server.apply_priorities(p.entries(), p.header().credits);
            }
            progress.priority_messages += 1;
        }
        // Transitions: refill the staging from every actor's queue once it
        // has run dry, then insert round-robin over the actors as far as the
        // limiter allows (bounded per round so batches are served promptly).
        // See [`Staging`].
        if staging.is_empty() {
            while progress.transitions_taken < MAX_DRAIN {
                let Some(t) = link.recv_transition()? else {
                    break;
                };
                staging.push(t);
                progress.transitions_taken += 1;
            }
        }
        while progress.transitions_inserted < 256 && server.insert_allowed() {
            let Some(t) = staging.pop() else {
                break;
            };
            server.insert(t.header(), t.frame());
            progress.transitions_inserted += 1;
        }
        if progress.transitions_taken == 0 && server.insert_blocked_since.is_some() {
            link.update_connections()?;
        }
        // Batches, one per outstanding credit.
        while server.sample_allowed() {
            let header = server
                .table
                .batch_header(server.batch_size, server.batch_seq);
            let mut loan = link.loan_batch(header)?;
            let layout = header.layout();
            {
                let mut view =
                    BatchViewMut::new(layout, loan.bytes_mut()).map_err(TransportError::from)?;
                server.table.sample_into(&mut server.rng, &mut view)?;
            }
            server.limiter.record_samples(server.batch_size as u64);
            server.credits -= 1;
            server.batch_seq += 1;
            if link.send_batch(loan)? == 0 {
                // The learner is gone: undo, and wait for new credits.
                server.limiter.rollback_samples(server.batch_size as u64);
                server.stats.batches_undelivered += 1;
                server.credits = 0;
            } else {
                server.stats.batches_sampled += 1;
            }
            progress.batches_sent += 1;
        }
        let now = Instant::now();
        if now >= *next_stats {
            *next_stats = now + options.stats_interval;
            let s = server.stats();
            link.publish_stats(&s)?;
            tracing::info!(
                received = s.transitions_received,
                stored = s.transitions_stored,
                lost = s.transitions_lost_in_transit,
                items = s.items_in_table,
                frames = s.frames_in_store,
                batches = s.batches_sampled,
                insert_blocked = s.insert_blocked_now == 1,
                insert_blocked_ms = s.insert_blocked_ms,
                sample_blocked_ms = s.sample_blocked_ms,
                credits = s.credits_outstanding,
                bytes_per_transition = server.table.bytes_per_stored_transition() as u64,
                evicted_for_bytes = server.table.counters().frames_evicted_for_bytes,
                "replay stats"
            );
            if let Some(path) = &options.stats_path {
                write_stats(path, &server.final_stats())?;
            }
        }
        if now >= *next_cleanup {
            *next_cleanup = now + Duration::from_secs(1);
            let n = link.cleanup_dead_nodes();
            if n > 0 {
                tracing::info!(cleaned = n, "freed the ports of dead processes");
            }
        }
        Ok(progress)
    }

    /// Stops: whatever actors already handed over is accounted for (the
    /// staging and the queues are drained past the rate limiter, so that
    /// published = received + lost), the final counters are published and
    /// written, and the table is saved when `options` name a snapshot.
    pub fn finish(mut self) -> Result<FinalStats, ServerError> {
        while let Some(t) = self.staging.pop() {
            self.server.insert(t.header(), t.frame());
        }
        while let Some(t) = self.link.recv_transition()? {
            self.server.insert(t.header(), t.frame());
        }
        let final_stats = self.server.final_stats();
        let _ = self.link.publish_stats(&final_stats.stats);
        if let Some(path) = &self.options.stats_path {
            write_stats(path, &final_stats)?;
        }
        if let Some(path) = &self.options.snapshot_path {
            let started = Instant::now();
            self.server.write_snapshot(path)?;
            tracing::info!(
                path = %path.display(),
                frames = self.server.table.frames(),
                seconds = started.elapsed().as_secs_f64(),
                "replay snapshot written"
            );
        }
        Ok(final_stats)
    }
}

/// Runs the server until SIGINT/SIGTERM (or `max_duration`), then returns
/// the final counters (also written to `options.stats_path`): the loop
/// over [`ReplayProcess::poll`], waiting for a wake-up (or 20 ms) after a
/// round that did nothing.
pub fn run<S: Service>(
    config: &Config,
    run_id: &RunId,
    options: &ServerOptions,
) -> Result<FinalStats, ServerError> {
    let mut process = ReplayProcess::<S>::open(config, run_id, options)?;
    let deadline = options.max_duration.map(|d| Instant::now() + d);
    loop {
        if process.link().termination_requested() || deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
        if !process.poll()?.any() {
            process.link().wait(Duration::from_millis(20))?;
        }
    }
    process.finish()
}
