//! The table on disk: [`ReplayTable::write_snapshot`] and
//! [`ReplayTable::read_snapshot`], so that a run resumed in a later sitting
//! keeps its experience (the learner resumes from its checkpoint, the
//! replay server from its snapshot).
//!
//! The format is this crate's own, little-endian, versioned by its magic:
//! the table's settings (checked against the run's on restore), its
//! counters, every actor stream (so an item still waiting for its N-th
//! step completes when that step arrives), then every slot with its
//! links, its item's priority (the sum tree's leaf), its conditioning
//! vector when the table has one, and its frame as stored (compressed;
//! written and read back without recompressing). A table without
//! conditioning writes exactly the format of before conditioning existed.

use super::{
    NONE, ReplayTable, Slot, StepMeta, Stream, StreamCounters, TableConfig, TableCounters,
    TableError,
};
use protocol::actor_to_replay::ACTION_CAPACITY;
use std::io::{self, Read, Write};

/// The first bytes of a snapshot (format version 1).
const MAGIC: &[u8; 12] = b"D4PGREPLAY01";
/// The last bytes: a snapshot cut short (a full disk) is refused.
const END: &[u8; 4] = b"END1";

/// Why a snapshot cannot be restored.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    #[error("cannot read the replay snapshot: {0}")]
    Io(#[from] io::Error),
    #[error("not a replay snapshot of this version (magic {0:?})")]
    Magic(Vec<u8>),
    #[error(
        "the replay snapshot was taken with {field} = {snapshot}, the run has {config}: \
         start without it (delete the file) or use the run's old setting"
    )]
    Mismatch {
        field: &'static str,
        snapshot: String,
        config: String,
    },
    #[error("the replay snapshot is corrupt: {0}")]
    Corrupt(String),
    #[error(transparent)]
    Table(#[from] TableError),
}

struct Out<W: Write>(W);

impl<W: Write> Out<W> {
    fn u8(&mut self, v: u8) -> io::Result<()> {
        self.0.write_all(&[v])
    }
    fn u32(&mut self, v: u32) -> io::Result<()> {
        self.0.write_all(&v.to_le_bytes())
    }
    fn u64(&mut self, v: u64) -> io::Result<()> {
        self.0.write_all(&v.to_le_bytes())
    }
    fn f32(&mut self, v: f32) -> io::Result<()> {
        self.0.write_all(&v.to_le_bytes())
    }
    fn f64(&mut self, v: f64) -> io::Result<()> {
        self.0.write_all(&v.to_le_bytes())
    }
}

struct In<R: Read>(R);

impl<R: Read> In<R> {
    fn bytes<const N: usize>(&mut self) -> io::Result<[u8; N]> {
        let mut b = [0u8; N];
        self.0.read_exact(&mut b)?;
        Ok(b)
    }
    fn u8(&mut self) -> io::Result<u8> {
        Ok(self.bytes::<1>()?[0])
    }
    fn u32(&mut self) -> io::Result<u32> {
        Ok(u32::from_le_bytes(self.bytes()?))
    }
    fn u64(&mut self) -> io::Result<u64> {
        Ok(u64::from_le_bytes(self.bytes()?))
    }
    fn f32(&mut self) -> io::Result<f32> {
        Ok(f32::from_le_bytes(self.bytes()?))
    }
    fn f64(&mut self) -> io::Result<f64> {
        Ok(f64::from_le_bytes(self.bytes()?))
    }
}

/// The name of the setting a table with conditioning vectors adds.
const CONDITION_SETTING: &str =
    "conditioning values per frame (imitation.cpc_dim with cpc_condition_k > 0)";

/// The settings a snapshot must share with the table it is restored into,
/// by name, as text (for the error): 8, and a ninth with conditioning.
fn settings(c: &TableConfig) -> Vec<(&'static str, String)> {
    let mut s = vec![
        ("replay.capacity", c.capacity.to_string()),
        ("d4pg.n_step", c.n_step.to_string()),
        ("replay.priority_exponent", c.priority_exponent.to_string()),
        ("replay.frame_codec", format!("{:?}", c.codec)),
        ("frame width", c.frame_width.to_string()),
        ("frame height", c.frame_height.to_string()),
        ("frame channels", c.frame_channels.to_string()),
        ("env.frame_stack", c.frame_stack.to_string()),
    ];
    if c.condition_len > 0 {
        s.push((CONDITION_SETTING, c.condition_len.to_string()));
    }
    s
}

fn counters_list(c: &TableCounters) -> [u64; 15] {
    [
        c.received,
        c.stored,
        c.dropped_protocol,
        c.dropped_malformed,
        c.dropped_evaluation,
        c.lost_in_transit,
        c.frames_evicted,
        c.items_inserted,
        c.items_evicted,
        c.items_abandoned,
        c.items_sampled,
        c.priority_updates,
        c.priority_updates_stale,
        c.actor_incarnations,
        c.frames_evicted_for_bytes, // 0 in snapshots from before the frame arena
    ]
}

fn counters_from(v: [u64; 15]) -> TableCounters {
    TableCounters {
        received: v[0],
        stored: v[1],
        dropped_protocol: v[2],
        dropped_malformed: v[3],
        dropped_evaluation: v[4],
        lost_in_transit: v[5],
        frames_evicted: v[6],
        items_inserted: v[7],
        items_evicted: v[8],
        items_abandoned: v[9],
        items_sampled: v[10],
        priority_updates: v[11],
        priority_updates_stale: v[12],
        actor_incarnations: v[13],
        frames_evicted_for_bytes: v[14],
    }
}

impl ReplayTable {
    /// Writes the whole table to `w` (buffer it: many small writes).
    pub fn write_snapshot<W: Write>(&self, w: W) -> io::Result<()> {
        let mut o = Out(w);
        o.0.write_all(MAGIC)?;
        let s = settings(&self.config);
        o.u64(s.len() as u64)?;
        for (_, value) in &s {
            o.u32(value.len() as u32)?;
            o.0.write_all(value.as_bytes())?;
        }
        o.u64(self.next_generation)?;
        o.f64(self.max_priority)?;
        o.u64(self.action_dim as u64)?;
        for v in counters_list(&self.counters) {
            o.u64(v)?;
        }
        // Streams in id order (the map's order is not fixed).
        let mut ids: Vec<u32> = self.streams.keys().copied().collect();
        ids.sort_unstable();
        o.u64(ids.len() as u64)?;
        for id in ids {
            let st = &self.streams[&id];
            o.u32(id)?;
            o.u64(st.incarnation)?;
            o.u8(u8::from(st.last_sequence.is_some()))?;
            o.u64(st.last_sequence.unwrap_or(0))?;
            o.u64(st.episode_id)?;
            o.u32(st.last_step)?;
            o.u64(st.last_generation)?;
            o.u64(st.pending.len() as u64)?;
            for &(start, steps) in &st.pending {
                o.u64(start)?;
                o.u8(steps)?;
            }
            let c = &st.counters;
            for v in [
                c.received,
                c.lost_in_transit,
                c.incarnations,
                c.last_sequence,
                c.episodes,
            ] {
                o.u64(v)?;
            }
        }
        o.u64(self.slots.len() as u64)?;
        for (i, slot) in self.slots.iter().enumerate() {
            o.u64(slot.generation)?;
            if slot.generation == NONE {
                continue;
            }
            o.u64(slot.next)?;
            o.u64(slot.prev)?;
            o.u8(slot.item_steps)?;
            o.f64(self.tree.get(i))?;
            let m = &slot.meta;
            for &a in &m.action {
                o.f32(a)?;
            }
            for v in [m.sparse_reward, m.dense_reward, m.discount, m.d_score] {
                o.f32(v)?;
            }
            o.u32(m.flags)?;
            let c = self.config.condition_len;
            for &v in &self.conditions[i * c..(i + 1) * c] {
                o.f32(v)?;
            }
            o.u32(slot.len)?;
            o.0.write_all(&self.arena[slot.off..slot.off + slot.len as usize])?;
        }
        o.0.write_all(END)?;
        o.0.flush()
    }

    /// A table of `config` holding the snapshot `r` (buffer it). Fails when
    /// the snapshot was taken with other settings (naming the first that
    /// differs), is cut short, or is not a snapshot.
    pub fn read_snapshot<R: Read>(config: TableConfig, r: R) -> Result<Self, SnapshotError> {
        let mut table = ReplayTable::new(config)?;
        let mut i = In(r);
        let magic: [u8; 12] = i.bytes()?;
        if &magic != MAGIC {
            return Err(SnapshotError::Magic(magic.to_vec()));
        }
        let ours = settings(&table.config);
        let n = i.u64()? as usize;
        if n != ours.len() && n.abs_diff(ours.len()) == 1 && n.min(ours.len()) == 8 {
            return Err(SnapshotError::Mismatch {
                field: CONDITION_SETTING,
                snapshot: if n > 8 { "a vector" } else { "none" }.into(),
                config: table.config.condition_len.to_string(),
            });
        }
        if n != ours.len() {
            return Err(SnapshotError::Corrupt(format!(
                "{n} settings, expected {}",
                ours.len()
            )));
        }
        for (field, value) in &ours {
            let len = i.u32()? as usize;
            if len > 256 {
                return Err(SnapshotError::Corrupt(format!("a setting of {len} bytes")));
            }
            let mut b = vec![0u8; len];
            i.0.read_exact(&mut b)?;
            let theirs = String::from_utf8_lossy(&b).into_owned();
            if &theirs != value {
                return Err(SnapshotError::Mismatch {
                    field,
                    snapshot: theirs,
                    config: value.clone(),
                });
            }
        }
        table.next_generation = i.u64()?;
        table.max_priority = i.f64()?;
        table.action_dim = i.u64()? as usize;
        let mut counters = [0u64; 15];
        for c in &mut counters {
            *c = i.u64()?;
        }
        table.counters = counters_from(counters);
        let streams = i.u64()?;
        for _ in 0..streams {
            let id = i.u32()?;
            let mut st = Stream {
                incarnation: i.u64()?,
                ..Default::default()
            };
            let has_last = i.u8()? != 0;
            let last = i.u64()?;
            st.last_sequence = has_last.then_some(last);
            st.episode_id = i.u64()?;
            st.last_step = i.u32()?;
            st.last_generation = i.u64()?;
            let pending = i.u64()?;
            if pending > table.config.capacity as u64 {
                return Err(SnapshotError::Corrupt(format!(
                    "actor {id} has {pending} pending items"
                )));
            }
            for _ in 0..pending {
                let start = i.u64()?;
                let steps = i.u8()?;
                st.pending.push_back((start, steps));
            }
            st.counters = StreamCounters {
                received: i.u64()?,
                lost_in_transit: i.u64()?,
                incarnations: i.u64()?,
                last_sequence: i.u64()?,
                episodes: i.u64()?,
            };
            table.streams.insert(id, st);
        }
        let slots = i.u64()? as usize;
        if slots != table.slots.len() {
            return Err(SnapshotError::Corrupt(format!(
                "{slots} slots, the table has {}",
                table.slots.len()
            )));
        }
        let max_frame = table.scratch.len();
        // Frames go into the arena in slot order; `newest_end` is where the
        // slots of the ring's current lap (below `next_generation %
        // capacity`) end, the older lap's start.
        let newest_run = (table.next_generation % slots as u64) as usize;
        table.arena.clear();
        let mut newest_end = None;
        for idx in 0..slots {
            if idx == newest_run {
                newest_end = Some(table.arena.len());
            }
            let generation = i.u64()?;
            if generation == NONE {
                continue;
            }
            if (generation % slots as u64) as usize != idx || generation >= table.next_generation {
                return Err(SnapshotError::Corrupt(format!(
                    "slot {idx} holds generation {generation}"
                )));
            }
            let next = i.u64()?;
            let prev = i.u64()?;
            let item_steps = i.u8()?;
            let priority = i.f64()?;
            let mut action = [0.0f32; ACTION_CAPACITY];
            for a in &mut action {
                *a = i.f32()?;
            }
            let meta = StepMeta {
                action,
                sparse_reward: i.f32()?,
                dense_reward: i.f32()?,
                discount: i.f32()?,
                d_score: i.f32()?,
                flags: i.u32()?,
            };
            let c = table.config.condition_len;
            for k in 0..c {
                table.conditions[idx * c + k] = i.f32()?;
            }
            let len = i.u32()? as usize;
            if len > max_frame {
                return Err(SnapshotError::Corrupt(format!(
                    "slot {idx} holds a frame of {len} bytes (at most {max_frame})"
                )));
            }
            let off = table.arena.len();
            table.arena.resize(off + len, 0);
            i.0.read_exact(&mut table.arena[off..])?;
            table.frame_bytes_stored += len as u64;
            table.frames_in_store += 1;
            if item_steps > 0 {
                if !(priority.is_finite() && priority > 0.0) {
                    return Err(SnapshotError::Corrupt(format!(
                        "item {generation} has priority {priority}"
                    )));
                }
                table.tree.set(idx, priority);
            }
            table.slots[idx] = Slot {
                generation,
                next,
                prev,
                item_steps,
                meta,
                off,
                len: len as u32,
            };
        }
        let end: [u8; 4] = i.bytes()?;
        if &end != END {
            return Err(SnapshotError::Corrupt("no end marker".into()));
        }
        table.order_arena(newest_end.unwrap_or(table.arena.len()));
        Ok(table)
    }

    /// After a restore: rotates the arena (written in slot order) so that
    /// its frames lie in insertion order, the older lap's (from `split`)
    /// first, and sizes it as [`ReplayTable::new`] would.
    fn order_arena(&mut self, split: usize) {
        let total = self.arena.len();
        self.arena.rotate_left(split);
        let cap = self.config.capacity as u64;
        for slot in &mut self.slots {
            if slot.generation == NONE {
                continue;
            }
            if slot.generation >= self.next_generation - self.next_generation % cap {
                slot.off += total - split;
            } else {
                slot.off -= split;
            }
        }
        self.write_pos = total;
        self.tail = self.next_generation.saturating_sub(cap);
        if self.config.arena_bytes > 0 {
            self.arena_limit = self.config.arena_bytes.max(total);
            self.arena.resize(self.arena_limit, 0);
        } else if self.frames_in_store as usize
            >= super::CALIBRATION_FRAMES.min(self.config.capacity)
        {
            self.size_arena();
        }
    }
}
