//! The replay table: frames stored once (compressed), N-step items over
//! them, prioritized sampling into a batch payload.
//!
//! Storage is a ring of `capacity` *time-step slots*, one per received
//! message (see `protocol::actor_to_replay`): the compressed frame `s_t`
//! plus the action, rewards and discount that led to it. A slot links to
//! its successor in the same episode, so `s'` of step `t` is the frame of
//! step `t + 1`: no frame is stored twice.
//!
//! An *item* is an N-step sequence starting at slot `t`: `s_t`, `a_t`,
//! `r_t .. r_{t+k-1}`, `d_t .. d_{t+k-1}`, `s_{t+1} .. s_{t+k}` with
//! `k = N`, or fewer when the episode ends first (the item of step `t` of
//! an episode that ends at `t + k < t + N` has `k` steps). It becomes
//! sampleable (enters the sum tree at the highest priority seen) when its
//! N-th successor arrives or its episode ends. Items are keyed by the
//! global insertion number of their first slot.
//!
//! Eviction is first-in first-out: when the ring wraps, the oldest slot is
//! overwritten and the item starting there is removed. No other item can
//! reference it: items only reference their own start and *later* slots,
//! and all items starting earlier were evicted before. An incomplete item
//! whose start slot is overwritten before its sequence completes (a very
//! slow actor on a small table) is abandoned and counted.
//!
//! The compressed frames live in one *arena* of fixed size, written as a
//! ring in insertion order (so the oldest frame is always the next one the
//! write position reaches). Its size is `replay.frame_store_mb`, or, when
//! that is 0, [`ARENA_SLACK`] times the mean compressed size of the first
//! [`CALIBRATION_FRAMES`] frames (or of the first `capacity`, if fewer)
//! times `capacity`; until then the arena grows as frames arrive, and
//! after it never reallocates; it is written through once when sized, so
//! its pages are resident from then on. When a frame does not fit before the
//! oldest frame's bytes, the oldest frames are evicted early, exactly as
//! the slot ring evicts them (counted in `frames_evicted_for_bytes`): the
//! table then holds fewer than `capacity` frames. So the table's memory is
//! flat once the arena has been written around once, whatever the frames
//! compress to; per-slot buffers, which followed the frames' sizes, made
//! the replay server's RSS follow the data (+5.7% in a 15-minute soak as
//! the policy's frames compressed 12% worse, docs/soak/README.md).
//!
//! Discounts and truncation: the per-step discount is stored as the actor
//! sent it: 0 at a terminal state and at an early termination by
//! `D(s') < beta` (no bootstrap), 1 otherwise, including the step limit
//! (which therefore bootstraps).
//!
//! Frame stacking (`env.frame_stack = k > 1`): a slot also links to its
//! predecessor in the episode, and every frame of a batch (`s_t` and each
//! `s_{t+j}`) is the stack of the stored frames `t+j-k+1 .. t+j` of the
//! same episode, channel-concatenated oldest first in the frames' HWC
//! layout (`k * channels` channels per pixel); steps before the episode's
//! first stored frame repeat that frame, so no frame of another episode
//! enters a stack. The first slot of an episode (or of a chain restarted
//! after a sequence gap) has no predecessor. An item needs its `k - 1`
//! predecessors resident: when a slot is evicted, the items of the next
//! `k - 1` slots of its episode are evicted with it (they are the next to
//! go anyway), and an item whose history is gone before it completes is
//! abandoned. With `k = 1` none of this applies and batches are the
//! stored frames.
//!
//! Conditioning vectors (`imitation.cpc_condition_k > 0`): each message's
//! `condition_len` f32 after its frame are kept uncompressed beside the
//! slot's metadata (`capacity x condition_len` f32, allocated up front),
//! and a batch carries those of `s_t .. s_{t+k}` in its `conditions`
//! region: the vector of the newest frame of each stack, as the actor
//! computed it when that frame was its newest.

use crate::sum_tree::SumTree;
use protocol::PROTOCOL_VERSION;
use protocol::actor_to_replay::{ACTION_CAPACITY, TransitionHeader, flags};
use protocol::replay_to_learner::{AlignedBuffer, BatchHeader, BatchLayout, BatchViewMut};
use rand::Rng;
use serde::Serialize;
use std::collections::{HashMap, VecDeque};

const NONE: u64 = u64::MAX;
/// Frames whose mean compressed size sizes the arena (see the module docs).
pub const CALIBRATION_FRAMES: usize = 1024;
/// The arena's room over `capacity` frames of the calibration's mean size.
pub const ARENA_SLACK: f64 = 1.25;
/// Added to a learner priority before the exponent, so no item starves.
pub const PRIORITY_EPSILON: f64 = 1e-6;

/// How frames are kept in memory (`replay.frame_codec`).
pub use protocol::config::FrameCodec;

/// Errors of the table.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TableError {
    #[error("replay table is empty: nothing to sample")]
    Empty,
    #[error("stored frame of slot {slot} is corrupt: {message}")]
    CorruptFrame { slot: usize, message: String },
    #[error("batch payload does not match the layout: {0}")]
    Layout(String),
    #[error("invalid replay setting `{field}` = {value}: {reason}")]
    Invalid {
        field: &'static str,
        value: String,
        reason: &'static str,
    },
}

/// Settings of a table.
#[derive(Debug, Clone, PartialEq)]
pub struct TableConfig {
    /// Time-step slots (frames) kept; the paper's 1e6.
    pub capacity: usize,
    pub n_step: usize,
    pub priority_exponent: f64,
    pub importance_exponent: f64,
    pub codec: FrameCodec,
    pub frame_width: u32,
    pub frame_height: u32,
    pub frame_channels: u32,
    /// Stored frames per batch observation (`env.frame_stack`; 1: none).
    pub frame_stack: usize,
    /// Bytes of the frame arena (`replay.frame_store_mb`); 0: sized from
    /// the first frames (see the module docs).
    pub arena_bytes: usize,
    /// f32 of conditioning after each frame (`Config::condition_len`; 0:
    /// none).
    pub condition_len: usize,
}

impl TableConfig {
    /// From the run config: observations of `Config::observation_len`
    /// bytes, in the transport's geometry (`Config::observation_geometry`:
    /// square `env.image_size` RGB frames, or a state vector's bytes).
    pub fn from_config(config: &protocol::Config) -> Result<Self, TableError> {
        let r = &config.replay;
        let (frame_width, frame_height, frame_channels) = config.observation_geometry();
        let codec = r.frame_codec;
        if config.d4pg.n_step > 255 {
            return Err(TableError::Invalid {
                field: "d4pg.n_step",
                value: config.d4pg.n_step.to_string(),
                reason: "at most 255",
            });
        }
        Ok(Self {
            capacity: r.capacity,
            n_step: config.d4pg.n_step,
            priority_exponent: f64::from(r.priority_exponent),
            importance_exponent: f64::from(r.importance_exponent),
            codec,
            frame_width,
            frame_height,
            frame_channels,
            frame_stack: config.frame_stack(),
            arena_bytes: (r.frame_store_mb * 1024.0 * 1024.0) as usize,
            condition_len: config.condition_len(),
        })
    }

    /// Bytes of one stored frame (as the transport carries it).
    pub fn frame_bytes(&self) -> usize {
        (self.frame_width * self.frame_height * self.frame_channels) as usize
    }

    /// Bytes of one frame of a batch: `frame_stack` stored frames.
    pub fn stacked_frame_bytes(&self) -> usize {
        self.frame_bytes() * self.frame_stack
    }
}

/// Why a received message was not stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropReason {
    /// Header protocol version differs.
    Protocol,
    /// Frame length or geometry differs from the table's.
    Malformed,
    /// Evaluation-actor data.
    Evaluation,
}

/// Result of [`ReplayTable::insert`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InsertOutcome {
    /// Stored; `items` N-step items became sampleable.
    Stored {
        items: usize,
    },
    Dropped(DropReason),
}

/// Counters of a table.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TableCounters {
    pub received: u64,
    pub stored: u64,
    pub dropped_protocol: u64,
    pub dropped_malformed: u64,
    pub dropped_evaluation: u64,
    pub lost_in_transit: u64,
    pub frames_evicted: u64,
    pub items_inserted: u64,
    pub items_evicted: u64,
    pub items_abandoned: u64,
    pub items_sampled: u64,
    pub priority_updates: u64,
    pub priority_updates_stale: u64,
    pub actor_incarnations: u64,
    /// Frames evicted before the slot ring reached them, to make room in
    /// the frame arena (included in `frames_evicted`).
    pub frames_evicted_for_bytes: u64,
}

/// Per-actor view for the stats file.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct StreamCounters {
    pub received: u64,
    pub lost_in_transit: u64,
    pub incarnations: u64,
    pub last_sequence: u64,
    pub episodes: u64,
}

#[derive(Debug, Clone, Copy)]
struct StepMeta {
    action: [f32; ACTION_CAPACITY],
    sparse_reward: f32,
    dense_reward: f32,
    discount: f32,
    d_score: f32,
    flags: u32,
}

#[derive(Debug)]
struct Slot {
    /// Global insertion number, `NONE` when empty.
    generation: u64,
    /// Generation of the next step of the same episode, or `NONE`.
    next: u64,
    /// Generation of the previous step of the same episode, or `NONE` at
    /// the start of its chain.
    prev: u64,
    /// Steps of the item starting here once complete (0: no item).
    item_steps: u8,
    meta: StepMeta,
    /// The compressed frame: `arena[off..off + len]`.
    off: usize,
    len: u32,
}

#[derive(Debug, Default)]
struct Stream {
    incarnation: u64,
    last_sequence: Option<u64>,
    episode_id: u64,
    last_step: u32,
    /// Generation of the newest slot of the current episode, or `NONE`.
    last_generation: u64,
    /// Incomplete items: (start generation, steps so far).
    pending: VecDeque<(u64, u8)>,
    counters: StreamCounters,
}

/// What one sampled batch was.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleInfo {
    pub items: usize,
    pub max_weight_before_normalisation: f64,
}

/// The replay table (see the module docs).
pub struct ReplayTable {
    config: TableConfig,
    slots: Vec<Slot>,
    next_generation: u64,
    tree: SumTree,
    max_priority: f64,
    streams: HashMap<u32, Stream>,
    action_dim: usize,
    counters: TableCounters,
    scratch: Vec<u8>,
    /// LZ4's hash table, reused (`compress_into` allocates one per call).
    lz4_table: lz4_flex::block::CompressTable,
    /// The compressed frames (see the module docs). While the first frames
    /// size it (`arena_limit` 0) it grows with them; from then on its
    /// length is `arena_limit`, its fixed size, and `write_pos` walks it
    /// as a ring.
    arena: Vec<u8>,
    arena_limit: usize,
    write_pos: usize,
    /// The oldest generation that may still hold bytes of the arena.
    tail: u64,
    frame_bytes_stored: u64,
    frames_in_store: u64,
    picks: Vec<(usize, f64)>,
    /// Source slot of every stored frame a batch reads, item-major: per
    /// item `frame_stack - 1` history frames, then `s_t .. s_{t+N}`
    /// (`NO_FRAME`: pad).
    frame_sources: Vec<u32>,
    /// One item's decoded frames before they are stacked (`frame_stack > 1`).
    stack_scratch: Vec<u8>,
    decode_threads: usize,
    /// Each slot's conditioning vector, `capacity x condition_len` (see
    /// the module docs).
    conditions: Vec<f32>,
}

const NO_FRAME: u32 = u32::MAX;

impl ReplayTable {
    /// An empty table. Slots are allocated up front (metadata only; frame
    /// buffers grow as frames arrive).
    pub fn new(config: TableConfig) -> Result<Self, TableError> {
        if config.capacity == 0 {
            return Err(TableError::Invalid {
                field: "replay.capacity",
                value: "0".into(),
                reason: "must be at least 1",
            });
        }
        if config.n_step == 0 || config.n_step > 255 {
            return Err(TableError::Invalid {
                field: "d4pg.n_step",
                value: config.n_step.to_string(),
                reason: "must be in 1..=255",
            });
        }
        if config.frame_stack == 0 {
            return Err(TableError::Invalid {
                field: "env.frame_stack",
                value: "0".into(),
                reason: "must be at least 1",
            });
        }
        let empty_meta = StepMeta {
            action: [0.0; ACTION_CAPACITY],
            sparse_reward: 0.0,
            dense_reward: 0.0,
            discount: 0.0,
            d_score: 0.0,
            flags: 0,
        };
        let slots = (0..config.capacity)
            .map(|_| Slot {
                generation: NONE,
                next: NONE,
                prev: NONE,
                item_steps: 0,
                meta: empty_meta,
                off: 0,
                len: 0,
            })
            .collect();
        let scratch = vec![0; lz4_flex::block::get_maximum_output_size(config.frame_bytes())];
        if config.arena_bytes > 0 && config.arena_bytes < 2 * scratch.len() {
            return Err(TableError::Invalid {
                field: "replay.frame_store_mb",
                value: format!("{} bytes", config.arena_bytes),
                reason: "must hold at least two frames at their largest compressed size",
            });
        }
        Ok(Self {
            tree: SumTree::new(config.capacity),
            slots,
            next_generation: 0,
            max_priority: 1.0,
            streams: HashMap::new(),
            action_dim: 0,
            counters: TableCounters::default(),
            scratch,
            lz4_table: if config.frame_bytes() >= u16::MAX as usize {
                lz4_flex::block::CompressTable::large()
            } else {
                lz4_flex::block::CompressTable::small()
            },
            // Written (so resident) at once: the table's memory is fixed from
            // the start.
            arena: vec![1; config.arena_bytes],
            arena_limit: config.arena_bytes,
            write_pos: 0,
            tail: 0,
            frame_bytes_stored: 0,
            frames_in_store: 0,
            picks: Vec::new(),
            frame_sources: Vec::new(),
            stack_scratch: Vec::new(),
            decode_threads: 1,
            conditions: vec![0.0; config.capacity * config.condition_len],
            config,
        })
    }

    pub fn config(&self) -> &TableConfig {
        &self.config
    }
    /// Threads that decompress a batch's frames (default 1: no thread is
    /// spawned and sampling allocates nothing; more spawn scoped threads per
    /// batch, which pays off for large batches of large frames).
    pub fn set_decode_threads(&mut self, threads: usize) {
        self.decode_threads = threads.max(1);
    }
    /// See [`ReplayTable::set_decode_threads`].
    pub fn decode_threads(&self) -> usize {
        self.decode_threads
    }
    /// Zeroes what the table counts as it goes (the table's counters and
    /// each actor stream's, but not the streams' state): a restored table
    /// counts what this process receives, as a run's summary reconciles it
    /// against what this run's actors published.
    pub fn reset_counters(&mut self) {
        self.counters = TableCounters::default();
        for s in self.streams.values_mut() {
            s.counters = StreamCounters {
                last_sequence: s.counters.last_sequence,
                ..StreamCounters::default()
            };
        }
    }
    pub fn counters(&self) -> TableCounters {
        self.counters
    }
    /// Sampleable items.
    pub fn items(&self) -> usize {
        self.tree.nonzero()
    }
    /// Frames currently held.
    pub fn frames(&self) -> u64 {
        self.frames_in_store
    }
    /// Action width seen in the data (0 before the first message).
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    /// Bytes of the compressed frames held.
    pub fn frame_bytes_stored(&self) -> u64 {
        self.frame_bytes_stored
    }
    /// The frame arena's fixed size in bytes (0 while its first frames
    /// size it).
    pub fn arena_bytes(&self) -> usize {
        self.arena_limit
    }
    /// Bytes per stored transition: compressed frames plus slot metadata and
    /// the sum-tree leaf, over the frames held.
    pub fn bytes_per_stored_transition(&self) -> f64 {
        if self.frames_in_store == 0 {
            return 0.0;
        }
        let per_slot_overhead = std::mem::size_of::<Slot>() + 2 * std::mem::size_of::<f64>();
        self.frame_bytes_stored as f64 / self.frames_in_store as f64 + per_slot_overhead as f64
    }
    /// Per-actor counters.
    pub fn stream_counters(&self) -> impl Iterator<Item = (u32, StreamCounters)> + '_ {
        self.streams.iter().map(|(id, s)| (*id, s.counters))
    }

    fn resident(&self, generation: u64) -> bool {
        generation != NONE
            && self.slots[(generation % self.config.capacity as u64) as usize].generation
                == generation
    }

    /// Stores one received message (see `protocol::actor_to_replay`):
    /// `frame` is its whole payload, the frame and then its conditioning
    /// vector, if the table has one.
    pub fn insert(&mut self, header: &TransitionHeader, frame: &[u8]) -> InsertOutcome {
        self.counters.received += 1;
        if header.protocol_version != PROTOCOL_VERSION {
            self.counters.dropped_protocol += 1;
            return InsertOutcome::Dropped(DropReason::Protocol);
        }
        let geometry = (
            header.frame_width,
            header.frame_height,
            header.frame_channels,
        );
        let ours = (
            self.config.frame_width,
            self.config.frame_height,
            self.config.frame_channels,
        );
        if geometry != ours
            || header.condition_len as usize != self.config.condition_len
            || frame.len() != header.payload_bytes()
            || header.action_dim as usize > ACTION_CAPACITY
        {
            self.counters.dropped_malformed += 1;
            return InsertOutcome::Dropped(DropReason::Malformed);
        }
        if header.action_dim > 0 && header.flags & flags::EVALUATION == 0 {
            self.action_dim = self.action_dim.max(header.action_dim as usize);
        }

        // The actor's stream: a new incarnation or a sequence gap breaks the
        // chain of the current episode.
        let mut stream = self.streams.remove(&header.actor_id).unwrap_or_default();
        let new_incarnation =
            stream.last_sequence.is_none() || stream.incarnation != header.incarnation;
        let mut broken = false;
        if new_incarnation {
            stream.incarnation = header.incarnation;
            stream.counters.incarnations += 1;
            self.counters.actor_incarnations += 1;
            broken = true;
        } else if let Some(last) = stream.last_sequence
            && header.sequence != last + 1
        {
            let lost = header.sequence.saturating_sub(last + 1);
            stream.counters.lost_in_transit += lost;
            self.counters.lost_in_transit += lost;
            broken = true;
        }
        stream.last_sequence = Some(header.sequence);
        stream.counters.last_sequence = header.sequence;
        stream.counters.received += 1;
        if header.flags & flags::EVALUATION != 0 {
            // Counted in the stream's sequence (so no gap appears), but not
            // training data and no part of any chain.
            self.streams.insert(header.actor_id, stream);
            self.counters.dropped_evaluation += 1;
            return InsertOutcome::Dropped(DropReason::Evaluation);
        }
        let continues = !broken
            && !header.is_first()
            && stream.last_generation != NONE
            && stream.episode_id == header.episode_id
            && header.step == stream.last_step.wrapping_add(1)
            && self.resident(stream.last_generation);
        if !continues {
            self.counters.items_abandoned += stream.pending.len() as u64;
            stream.pending.clear();
            stream.last_generation = NONE;
        }
        if header.is_first() {
            stream.counters.episodes += 1;
        }

        let generation = self.store(header, frame);
        // A table smaller than an episode may just have overwritten the
        // predecessor.
        let continues = if continues && !self.resident(stream.last_generation) {
            self.counters.items_abandoned += stream.pending.len() as u64;
            stream.pending.clear();
            false
        } else {
            continues
        };
        let mut completed = 0;
        if continues {
            let prev = (stream.last_generation % self.config.capacity as u64) as usize;
            self.slots[prev].next = generation;
            let this = (generation % self.config.capacity as u64) as usize;
            self.slots[this].prev = stream.last_generation;
            for p in stream.pending.iter_mut() {
                p.1 += 1;
            }
            while let Some(&(start, steps)) = stream.pending.front() {
                if steps as usize >= self.config.n_step || header.is_last() {
                    stream.pending.pop_front();
                    completed += usize::from(self.complete(start, steps));
                } else {
                    break;
                }
            }
        }
        if header.is_last() {
            stream.last_generation = NONE;
        } else {
            stream.pending.push_back((generation, 0));
            stream.last_generation = generation;
        }
        stream.episode_id = header.episode_id;
        stream.last_step = header.step;
        self.streams.insert(header.actor_id, stream);
        self.counters.stored += 1;
        InsertOutcome::Stored { items: completed }
    }

    /// Writes the frame, its conditioning and metadata into the next ring
    /// slot, evicting.
    fn store(&mut self, header: &TransitionHeader, payload: &[u8]) -> u64 {
        let generation = self.next_generation;
        self.next_generation += 1;
        let i = (generation % self.config.capacity as u64) as usize;
        if self.slots[i].generation != NONE {
            self.evict(i);
        }
        let (frame, condition) = payload.split_at(self.config.frame_bytes());
        let c = self.config.condition_len;
        for (dst, src) in self.conditions[i * c..(i + 1) * c]
            .iter_mut()
            .zip(condition.chunks_exact(4))
        {
            *dst = f32::from_le_bytes([src[0], src[1], src[2], src[3]]);
        }
        let n = match self.config.codec {
            FrameCodec::Lz4 => lz4_flex::block::compress_into_with_table(
                frame,
                &mut self.scratch,
                &mut self.lz4_table,
            )
            .expect("scratch holds the worst case"),
            FrameCodec::None => {
                self.scratch[..frame.len()].copy_from_slice(frame);
                frame.len()
            }
        };
        let off = self.make_room(n);
        let end = off + n;
        if end > self.arena.len() {
            // The arena's first lap (or its first frames, before it is sized).
            self.arena.resize(end, 0);
        }
        self.arena[off..end].copy_from_slice(&self.scratch[..n]);
        self.write_pos = end;
        self.frame_bytes_stored += n as u64;
        self.frames_in_store += 1;
        let slot = &mut self.slots[i];
        slot.off = off;
        slot.len = n as u32;
        slot.generation = generation;
        slot.next = NONE;
        slot.prev = NONE;
        slot.item_steps = 0;
        slot.meta = StepMeta {
            action: header.action,
            sparse_reward: header.sparse_reward,
            dense_reward: header.dense_reward,
            discount: header.discount,
            d_score: header.d_score,
            flags: header.flags,
        };
        if self.arena_limit == 0
            && self.frames_in_store as usize >= CALIBRATION_FRAMES.min(self.config.capacity)
        {
            self.size_arena();
        }
        generation
    }

    /// Fixes the arena's size from the frames held so far (see the module
    /// docs); the one reallocation of its lifetime.
    fn size_arena(&mut self) {
        let mean = self.frame_bytes_stored as f64 / self.frames_in_store.max(1) as f64;
        let wanted = (mean * ARENA_SLACK * self.config.capacity as f64).ceil() as usize;
        self.arena_limit = wanted
            .max(self.arena.len() + self.scratch.len())
            .max(2 * self.scratch.len());
        // All of it written now, so that the process's memory does not grow
        // again while the ring's first lap reaches pages not yet touched.
        self.arena
            .reserve_exact(self.arena_limit - self.arena.len());
        self.arena.resize(self.arena_limit, 0);
        tracing::info!(
            arena_bytes = self.arena_limit,
            mean_frame_bytes = mean,
            "replay frame arena sized"
        );
    }

    /// Where the next frame of `n` bytes goes: at the write position, or at
    /// the arena's start when it does not fit before its end, after
    /// evicting the (oldest) frames whose bytes it would overwrite.
    fn make_room(&mut self, n: usize) -> usize {
        if self.arena_limit == 0 {
            return self.write_pos;
        }
        let mut at = self.write_pos;
        if at + n > self.arena_limit {
            // The frames between here and the end are the oldest; then the
            // ring starts over.
            self.evict_bytes(at, usize::MAX);
            at = 0;
        }
        self.evict_bytes(at, at + n);
        at
    }

    /// Evicts, oldest first, the frames whose bytes meet `from..to`; stops
    /// at the first live frame that does not (the frames after it in
    /// insertion order lie after it in the ring).
    /// (Called while the newest generation, `next_generation - 1`, is
    /// being stored: the walk stops before it.)
    fn evict_bytes(&mut self, from: usize, to: usize) {
        while self.tail + 1 < self.next_generation {
            let g = self.tail;
            if !self.resident(g) {
                self.tail += 1;
                continue;
            }
            let i = (g % self.config.capacity as u64) as usize;
            let (off, len) = (self.slots[i].off, self.slots[i].len as usize);
            if off >= to || off + len <= from {
                break;
            }
            self.evict(i);
            self.counters.frames_evicted_for_bytes += 1;
            self.tail += 1;
        }
    }

    /// Removes the frame of slot `i` and the items that read it: its own
    /// and, with frame stacking, those whose history reaches back to it.
    fn evict(&mut self, i: usize) {
        self.counters.frames_evicted += 1;
        self.frames_in_store -= 1;
        self.frame_bytes_stored -= u64::from(self.slots[i].len);
        if self.slots[i].item_steps > 0 {
            self.tree.set(i, 0.0);
            self.counters.items_evicted += 1;
        }
        self.evict_stacks_over(i);
        let slot = &mut self.slots[i];
        slot.generation = NONE;
        slot.item_steps = 0;
        slot.len = 0;
    }

    /// With frame stacking, evicts the items of the `frame_stack - 1`
    /// successors of slot `i` (about to be overwritten): their stacks
    /// would reach back to it.
    fn evict_stacks_over(&mut self, i: usize) {
        let mut cur = self.slots[i].next;
        for _ in 1..self.config.frame_stack {
            if !self.resident(cur) {
                break;
            }
            let si = (cur % self.config.capacity as u64) as usize;
            if self.slots[si].item_steps > 0 {
                self.tree.set(si, 0.0);
                self.slots[si].item_steps = 0;
                self.counters.items_evicted += 1;
            }
            cur = self.slots[si].next;
        }
    }

    /// Whether the `frame_stack - 1` predecessors of `start` are resident
    /// (or its episode's chain starts within them).
    fn history_resident(&self, start: u64) -> bool {
        let mut cur = start;
        for _ in 1..self.config.frame_stack {
            let prev = self.slots[(cur % self.config.capacity as u64) as usize].prev;
            if prev == NONE {
                return true;
            }
            if !self.resident(prev) {
                return false;
            }
            cur = prev;
        }
        true
    }

    /// Makes the item starting at `start` sampleable; false if its start
    /// slot (or, with frame stacking, a frame of its first stack) was
    /// overwritten meanwhile.
    fn complete(&mut self, start: u64, steps: u8) -> bool {
        if !self.resident(start) || steps == 0 || !self.history_resident(start) {
            self.counters.items_abandoned += 1;
            return false;
        }
        let i = (start % self.config.capacity as u64) as usize;
        self.slots[i].item_steps = steps;
        self.tree.set(i, self.max_priority);
        self.counters.items_inserted += 1;
        true
    }

    /// Applies a learner priority to item `key`; false if it is gone.
    pub fn update_priority(&mut self, key: u64, priority: f32) -> bool {
        let i = (key % self.config.capacity as u64) as usize;
        if !self.resident(key) || self.slots[i].item_steps == 0 || !priority.is_finite() {
            self.counters.priority_updates_stale += 1;
            return false;
        }
        let p =
            (f64::from(priority.max(0.0)) + PRIORITY_EPSILON).powf(self.config.priority_exponent);
        self.tree.set(i, p);
        self.max_priority = self.max_priority.max(p);
        self.counters.priority_updates += 1;
        true
    }

    /// The layout of a batch of `batch_size` from this table (frames of
    /// [`TableConfig::stacked_frame_bytes`]).
    pub fn layout(&self, batch_size: usize) -> BatchLayout {
        BatchLayout::with_conditions(
            batch_size,
            self.config.n_step,
            self.action_dim,
            self.config.stacked_frame_bytes(),
            self.config.condition_len,
        )
    }

    /// The header of a batch of `batch_size` (before sampling).
    pub fn batch_header(&self, batch_size: usize, batch_seq: u64) -> BatchHeader {
        let layout = self.layout(batch_size);
        BatchHeader {
            protocol_version: PROTOCOL_VERSION,
            batch_size: batch_size as u32,
            batch_seq,
            n_step: self.config.n_step as u32,
            action_dim: self.action_dim as u32,
            frame_width: self.config.frame_width,
            frame_height: self.config.frame_height,
            frame_channels: self.config.frame_channels * self.config.frame_stack as u32,
            condition_len: self.config.condition_len as u32,
            replay_size: self.items() as u64,
            inserts: self.counters.items_inserted,
            payload_bytes: layout.total_bytes as u64,
        }
    }

    /// Draws `layout.batch_size` items proportionally to priority
    /// (stratified: one draw per equal slice of the total) and writes them,
    /// frames decompressed (and stacked, see the module docs), into `out`.
    /// Importance weights are `(n P(i))^-importance_exponent`, normalised
    /// by the batch maximum.
    pub fn sample_into<R: Rng>(
        &mut self,
        rng: &mut R,
        out: &mut BatchViewMut<'_>,
    ) -> Result<SampleInfo, TableError> {
        let b = out.layout.batch_size;
        let n_step = self.config.n_step;
        if out.layout.n_step != n_step
            || out.layout.frame_bytes != self.config.stacked_frame_bytes()
            || out.layout.action_dim != self.action_dim
            || out.layout.condition_len != self.config.condition_len
        {
            return Err(TableError::Layout(format!(
                "n_step {} / frame_bytes {} / action_dim {} / condition_len {} vs table {} / {} / {} / {}",
                out.layout.n_step,
                out.layout.frame_bytes,
                out.layout.action_dim,
                out.layout.condition_len,
                n_step,
                self.config.stacked_frame_bytes(),
                self.action_dim,
                self.config.condition_len,
            )));
        }
        let total = self.tree.total();
        let count = self.tree.nonzero();
        if count == 0 || total <= 0.0 {
            return Err(TableError::Empty);
        }
        let mut picks = std::mem::take(&mut self.picks);
        picks.clear();
        let slice = total / b as f64;
        let mut max_w: f64 = 0.0;
        for k in 0..b {
            let u = (k as f64 + rng.random::<f64>()) * slice;
            let i = self.tree.find(u).ok_or(TableError::Empty)?;
            let p = self.tree.get(i) / total;
            let w = (count as f64 * p).powf(-self.config.importance_exponent);
            max_w = max_w.max(w);
            picks.push((i, w));
        }
        let ad = self.action_dim;
        let c = self.config.condition_len;
        let per_item = n_step + 1;
        let history = self.config.frame_stack - 1;
        let window = history + per_item;
        let mut sources = std::mem::take(&mut self.frame_sources);
        sources.clear();
        sources.resize(b * window, NO_FRAME);
        for (k, &(i, w)) in picks.iter().enumerate() {
            let slot = &self.slots[i];
            let steps = slot.item_steps as usize;
            out.keys[k] = slot.generation;
            out.weights[k] = (w / max_w) as f32;
            out.steps[k] = steps as u32;
            // The history, newest first; before the chain's first slot its
            // frame repeats.
            let item_sources = &mut sources[k * window..(k + 1) * window];
            item_sources[history] = i as u32;
            let at = k * per_item * c;
            out.conditions[at..at + c].copy_from_slice(&self.conditions[i * c..(i + 1) * c]);
            let mut earliest = i;
            for h in (0..history).rev() {
                let prev = self.slots[earliest].prev;
                if prev != NONE {
                    debug_assert!(self.resident(prev), "history of a live item is live");
                    earliest = (prev % self.config.capacity as u64) as usize;
                }
                item_sources[h] = earliest as u32;
            }
            let mut cur = slot.next;
            let mut last_flags = 0;
            for j in 0..n_step {
                let r = k * n_step + j;
                if j < steps {
                    let si = (cur % self.config.capacity as u64) as usize;
                    let s = &self.slots[si];
                    debug_assert_eq!(s.generation, cur, "successor of a live item is live");
                    if j == 0 {
                        out.actions[k * ad..(k + 1) * ad].copy_from_slice(&s.meta.action[..ad]);
                    }
                    out.sparse_rewards[r] = s.meta.sparse_reward;
                    out.dense_rewards[r] = s.meta.dense_reward;
                    out.discounts[r] = s.meta.discount;
                    out.d_scores[r] = s.meta.d_score;
                    last_flags = s.meta.flags;
                    sources[k * window + history + j + 1] = si as u32;
                    cur = s.next;
                    let at = (k * per_item + j + 1) * c;
                    out.conditions[at..at + c]
                        .copy_from_slice(&self.conditions[si * c..(si + 1) * c]);
                } else {
                    out.sparse_rewards[r] = 0.0;
                    out.dense_rewards[r] = 0.0;
                    out.discounts[r] = 0.0;
                    out.d_scores[r] = 0.0;
                    let at = (k * per_item + j + 1) * c;
                    out.conditions[at..at + c].fill(0.0);
                }
            }
            out.last_flags[k] = last_flags;
        }
        let sfb = self.config.stacked_frame_bytes();
        let mut scratch = std::mem::take(&mut self.stack_scratch);
        let result = if self.decode_threads <= 1 {
            self.decode_all(&sources, out.frames, &mut scratch)
        } else {
            let threads = self.decode_threads.min(b);
            let items_per_thread = b.div_ceil(threads);
            let this = &*self;
            std::thread::scope(|scope| {
                let handles: Vec<_> = out
                    .frames
                    .chunks_mut(items_per_thread * per_item * sfb)
                    .zip(sources.chunks(items_per_thread * window))
                    .map(|(frames, sources)| {
                        scope.spawn(move || this.decode_all(sources, frames, &mut Vec::new()))
                    })
                    .collect();
                handles
                    .into_iter()
                    .try_for_each(|h| h.join().expect("decode thread panicked"))
            })
        };
        self.picks = picks;
        self.frame_sources = sources;
        self.stack_scratch = scratch;
        result?;
        self.counters.items_sampled += b as u64;
        Ok(SampleInfo {
            items: b,
            max_weight_before_normalisation: max_w,
        })
    }

    /// Decodes the frames of whole items: without stacking `sources[f]`
    /// into frame `f` of `frames`; with it, each item's window of
    /// `sources` into `scratch`, then the stack of each of its frames into
    /// `frames` (zero for padding, whose source is `NO_FRAME`).
    fn decode_all(
        &self,
        sources: &[u32],
        frames: &mut [u8],
        scratch: &mut Vec<u8>,
    ) -> Result<(), TableError> {
        let fb = self.config.frame_bytes();
        let k = self.config.frame_stack;
        if k == 1 {
            for (&src, frame) in sources.iter().zip(frames.chunks_exact_mut(fb)) {
                if src == NO_FRAME {
                    frame.fill(0);
                } else {
                    self.decode(src as usize, frame)?;
                }
            }
            return Ok(());
        }
        let per_item = self.config.n_step + 1;
        let window = k - 1 + per_item;
        let channels = self.config.frame_channels as usize;
        scratch.resize(window * fb, 0);
        for (item_sources, item_frames) in sources
            .chunks_exact(window)
            .zip(frames.chunks_exact_mut(per_item * k * fb))
        {
            for (&src, frame) in item_sources.iter().zip(scratch.chunks_exact_mut(fb)) {
                if src != NO_FRAME {
                    self.decode(src as usize, frame)?;
                }
            }
            for (j, stacked) in item_frames.chunks_exact_mut(k * fb).enumerate() {
                if item_sources[k - 1 + j] == NO_FRAME {
                    stacked.fill(0);
                } else {
                    stack_frames(&scratch[j * fb..(j + k) * fb], k, channels, stacked);
                }
            }
        }
        Ok(())
    }

    fn decode(&self, i: usize, out: &mut [u8]) -> Result<(), TableError> {
        let slot = &self.slots[i];
        let frame = &self.arena[slot.off..slot.off + slot.len as usize];
        match self.config.codec {
            FrameCodec::Lz4 => {
                let n = lz4_flex::block::decompress_into(frame, out).map_err(|e| {
                    TableError::CorruptFrame {
                        slot: i,
                        message: e.to_string(),
                    }
                })?;
                if n != out.len() {
                    return Err(TableError::CorruptFrame {
                        slot: i,
                        message: format!("{n} bytes decoded, {} expected", out.len()),
                    });
                }
            }
            FrameCodec::None => out.copy_from_slice(frame),
        }
        Ok(())
    }

    /// Convenience for a batch outside shared memory (the bench and
    /// tests): sizes `buf`, samples into it and returns the header to read
    /// it with `BatchView::new(&header, buf.as_bytes())`.
    pub fn sample_batch<R: Rng>(
        &mut self,
        rng: &mut R,
        batch_size: usize,
        batch_seq: u64,
        buf: &mut AlignedBuffer,
    ) -> Result<BatchHeader, TableError> {
        let header = self.batch_header(batch_size, batch_seq);
        buf.resize(header.payload_bytes as usize);
        let mut view = BatchViewMut::new(header.layout(), buf.as_bytes_mut())
            .map_err(|e| TableError::Layout(e.to_string()))?;
        self.sample_into(rng, &mut view)?;
        Ok(header)
    }
}

/// Writes `k` consecutive frames (`frames`, oldest first, each of pixels
/// of `channels` bytes) as one frame of `k * channels` channels per pixel:
/// each pixel holds the oldest frame's channels first, the newest's last.
pub fn stack_frames(frames: &[u8], k: usize, channels: usize, out: &mut [u8]) {
    let fb = frames.len() / k;
    debug_assert_eq!(frames.len(), out.len());
    for (f, frame) in frames.chunks_exact(fb).enumerate() {
        for (dst, src) in out
            .chunks_exact_mut(k * channels)
            .zip(frame.chunks_exact(channels))
        {
            dst[f * channels..(f + 1) * channels].copy_from_slice(src);
        }
    }
}

/// Stamps `actor_id`, `incarnation` and consecutive `sequence` numbers on
/// headers, as `protocol::transport::ActorLink` does, for code that feeds a
/// [`ReplayTable`] directly, without a link: the table's tests and `replay-server
/// bench`. No run takes this path: lockstep goes through the links too.
#[derive(Debug, Clone)]
pub struct Sequencer {
    pub actor_id: u32,
    pub incarnation: u64,
    pub next_sequence: u64,
}

impl Sequencer {
    pub fn new(actor_id: u32, incarnation: u64) -> Self {
        Self {
            actor_id,
            incarnation,
            next_sequence: 0,
        }
    }
    /// Fills the link-owned fields of `header`.
    pub fn stamp(&mut self, header: &mut TransitionHeader) {
        header.protocol_version = PROTOCOL_VERSION;
        header.actor_id = self.actor_id;
        header.incarnation = self.incarnation;
        header.sequence = self.next_sequence;
        self.next_sequence += 1;
    }
}

#[cfg(test)]
#[path = "table_tests.rs"]
mod tests;

#[path = "snapshot.rs"]
mod snapshot;
pub use snapshot::SnapshotError;
