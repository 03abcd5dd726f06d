//! Replay server → learner: one prioritized batch of N-step sequences per
//! message, assembled by the replay server straight into the loaned sample.
//!
//! The `[u8]` payload (8-byte aligned) holds the regions of
//! [`BatchLayout`], each starting at a multiple of 64 bytes, in this order
//! (`B` = `batch_size`, `N` = `n_step`, `A` = `action_dim`, `F` = bytes per
//! frame):
//!
//! | region | type | shape | meaning |
//! |---|---|---|---|
//! | `keys` | u64 | B | item key, sent back with its new priority |
//! | `weights` | f32 | B | importance weight `(n P(i))^-beta / max` |
//! | `steps` | u32 | B | actual steps `k` of the item, `1..=N` |
//! | `last_flags` | u32 | B | flags of the item's last step (TERMINAL, LAST, ...) |
//! | `actions` | f32 | B x A | `a_t` |
//! | `sparse_rewards` | f32 | B x N | `r_t .. r_{t+k-1}`, 0 after `k` |
//! | `dense_rewards` | f32 | B x N | likewise for the dense reward |
//! | `discounts` | f32 | B x N | per-step discount `d_{t+j}` (0 at a terminal), 0 after `k` |
//! | `d_scores` | f32 | B x N | actor-side `D(s_{t+j+1})` (NaN if none), 0 after `k` |
//! | `conditions` | f32 | B x (N+1) x C | the conditioning vectors of `s_t .. s_{t+k}` (`C` = `condition_len`, 0 without `imitation.cpc_condition_k`), zero after `k` |
//! | `frames` | u8 | B x (N+1) x F | `s_t, s_{t+1} .. s_{t+k}` (HWC RGB), zero after `k` |
//!
//! The N-step target of item `b` is
//! `sum_{j<k} gamma^j (prod_{i<j} d_i) r_j + gamma^k (prod_{i<k} d_i) Q(s_{t+k})`:
//! a terminal inside the sequence zeroes the bootstrap, and so does an early
//! termination by `D(s') < beta` (the actor sends it with discount 0); a
//! truncation at the step limit bootstraps from `s_{t+k}`.

use crate::PROTOCOL_VERSION;
use iceoryx2::prelude::ZeroCopySend;

/// The user header of a batch message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("vima::BatchHeader")]
#[repr(C)]
pub struct BatchHeader {
    /// [`PROTOCOL_VERSION`] of the replay server.
    pub protocol_version: u32,
    pub batch_size: u32,
    /// Counter of batches sent by this replay server.
    pub batch_seq: u64,
    pub n_step: u32,
    pub action_dim: u32,
    pub frame_width: u32,
    pub frame_height: u32,
    pub frame_channels: u32,
    /// f32 values of each observation's conditioning vector (0: none).
    pub condition_len: u32,
    /// Items in the table when the batch was drawn.
    pub replay_size: u64,
    /// Items inserted so far (for sample-age statistics).
    pub inserts: u64,
    /// Payload bytes ([`BatchLayout::total_bytes`]).
    pub payload_bytes: u64,
}

impl Default for BatchHeader {
    fn default() -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            batch_size: 0,
            batch_seq: 0,
            n_step: 0,
            action_dim: 0,
            frame_width: 0,
            frame_height: 0,
            frame_channels: 3,
            condition_len: 0,
            replay_size: 0,
            inserts: 0,
            payload_bytes: 0,
        }
    }
}

impl BatchHeader {
    /// Bytes per frame.
    pub fn frame_bytes(&self) -> usize {
        self.frame_width as usize * self.frame_height as usize * self.frame_channels as usize
    }
    /// The payload layout this header describes.
    pub fn layout(&self) -> BatchLayout {
        BatchLayout::with_conditions(
            self.batch_size as usize,
            self.n_step as usize,
            self.action_dim as usize,
            self.frame_bytes(),
            self.condition_len as usize,
        )
    }
}

/// Errors reading a batch payload.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum BatchError {
    #[error("batch payload: `{field}` expected {expected} bytes, got {got}")]
    LengthMismatch {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("batch payload: region `{field}` at byte {offset} is not aligned for its type")]
    Misaligned { field: &'static str, offset: usize },
    #[error("batch protocol version {theirs} does not match this process's {ours}")]
    VersionMismatch { ours: u32, theirs: u32 },
}

/// Byte offsets of the regions of a batch payload (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchLayout {
    pub batch_size: usize,
    pub n_step: usize,
    pub action_dim: usize,
    pub frame_bytes: usize,
    /// f32 values per observation's conditioning vector.
    pub condition_len: usize,
    pub keys: usize,
    pub weights: usize,
    pub steps: usize,
    pub last_flags: usize,
    pub actions: usize,
    pub sparse_rewards: usize,
    pub dense_rewards: usize,
    pub discounts: usize,
    pub d_scores: usize,
    pub conditions: usize,
    pub frames: usize,
    pub total_bytes: usize,
}

const REGION_ALIGN: usize = 64;

fn align_up(x: usize) -> usize {
    x.div_ceil(REGION_ALIGN) * REGION_ALIGN
}

impl BatchLayout {
    /// The layout for `batch_size` items of up to `n_step` steps, without
    /// conditioning vectors.
    pub fn new(batch_size: usize, n_step: usize, action_dim: usize, frame_bytes: usize) -> Self {
        Self::with_conditions(batch_size, n_step, action_dim, frame_bytes, 0)
    }

    /// As [`BatchLayout::new`], with `condition_len` f32 of conditioning
    /// per observation.
    pub fn with_conditions(
        batch_size: usize,
        n_step: usize,
        action_dim: usize,
        frame_bytes: usize,
        condition_len: usize,
    ) -> Self {
        let b = batch_size;
        let mut at = 0usize;
        let mut region = |bytes: usize| {
            let start = at;
            at = align_up(at + bytes);
            start
        };
        let keys = region(8 * b);
        let weights = region(4 * b);
        let steps = region(4 * b);
        let last_flags = region(4 * b);
        let actions = region(4 * b * action_dim);
        let sparse_rewards = region(4 * b * n_step);
        let dense_rewards = region(4 * b * n_step);
        let discounts = region(4 * b * n_step);
        let d_scores = region(4 * b * n_step);
        let conditions = region(4 * b * (n_step + 1) * condition_len);
        let frames = region(b * (n_step + 1) * frame_bytes);
        Self {
            batch_size,
            n_step,
            action_dim,
            frame_bytes,
            condition_len,
            keys,
            weights,
            steps,
            last_flags,
            actions,
            sparse_rewards,
            dense_rewards,
            discounts,
            d_scores,
            conditions,
            frames,
            total_bytes: at,
        }
    }

    /// Offset of frame `j` (0 = `s_t`) of item `b` inside the payload.
    pub fn frame_offset(&self, item: usize, j: usize) -> usize {
        self.frames + (item * (self.n_step + 1) + j) * self.frame_bytes
    }
}

fn cast<'a, T: bytemuck::Pod>(
    bytes: &'a [u8],
    field: &'static str,
    offset: usize,
    count: usize,
) -> Result<&'a [T], BatchError> {
    let len = count * std::mem::size_of::<T>();
    let region = bytes
        .get(offset..offset + len)
        .ok_or(BatchError::LengthMismatch {
            field,
            expected: offset + len,
            got: bytes.len(),
        })?;
    bytemuck::try_cast_slice(region).map_err(|_| BatchError::Misaligned { field, offset })
}

fn cast_mut<'a, T: bytemuck::Pod>(
    bytes: &'a mut [u8],
    field: &'static str,
    offset: usize,
    count: usize,
) -> Result<&'a mut [T], BatchError> {
    let len = count * std::mem::size_of::<T>();
    let got = bytes.len();
    let region = bytes
        .get_mut(offset..offset + len)
        .ok_or(BatchError::LengthMismatch {
            field,
            expected: offset + len,
            got,
        })?;
    bytemuck::try_cast_slice_mut(region).map_err(|_| BatchError::Misaligned { field, offset })
}

/// Read-only typed view of a batch payload (what the learner uses).
#[derive(Debug, Clone, Copy)]
pub struct BatchView<'a> {
    pub header: BatchHeader,
    pub layout: BatchLayout,
    pub keys: &'a [u64],
    pub weights: &'a [f32],
    pub steps: &'a [u32],
    pub last_flags: &'a [u32],
    /// `B x action_dim`, row-major.
    pub actions: &'a [f32],
    /// `B x n_step`, row-major; likewise the next three.
    pub sparse_rewards: &'a [f32],
    pub dense_rewards: &'a [f32],
    pub discounts: &'a [f32],
    pub d_scores: &'a [f32],
    /// `B x (n_step + 1) x condition_len` (empty without conditioning).
    pub conditions: &'a [f32],
    /// `B x (n_step + 1) x frame_bytes`.
    pub frames: &'a [u8],
}

impl<'a> BatchView<'a> {
    /// Checks the version and the length and alignment of every region.
    pub fn new(header: &BatchHeader, bytes: &'a [u8]) -> Result<Self, BatchError> {
        if header.protocol_version != PROTOCOL_VERSION {
            return Err(BatchError::VersionMismatch {
                ours: PROTOCOL_VERSION,
                theirs: header.protocol_version,
            });
        }
        let l = header.layout();
        if bytes.len() < l.total_bytes {
            return Err(BatchError::LengthMismatch {
                field: "payload",
                expected: l.total_bytes,
                got: bytes.len(),
            });
        }
        let (b, n) = (l.batch_size, l.n_step);
        Ok(Self {
            header: *header,
            layout: l,
            keys: cast(bytes, "keys", l.keys, b)?,
            weights: cast(bytes, "weights", l.weights, b)?,
            steps: cast(bytes, "steps", l.steps, b)?,
            last_flags: cast(bytes, "last_flags", l.last_flags, b)?,
            actions: cast(bytes, "actions", l.actions, b * l.action_dim)?,
            sparse_rewards: cast(bytes, "sparse_rewards", l.sparse_rewards, b * n)?,
            dense_rewards: cast(bytes, "dense_rewards", l.dense_rewards, b * n)?,
            discounts: cast(bytes, "discounts", l.discounts, b * n)?,
            d_scores: cast(bytes, "d_scores", l.d_scores, b * n)?,
            conditions: cast(
                bytes,
                "conditions",
                l.conditions,
                b * (n + 1) * l.condition_len,
            )?,
            frames: &bytes[l.frames..l.frames + b * (n + 1) * l.frame_bytes],
        })
    }

    /// Frame `j` of item `item` (`j = 0` is `s_t`, `j = k` is the bootstrap state).
    pub fn frame(&self, item: usize, j: usize) -> &'a [u8] {
        let at = self.layout.frame_offset(item, j) - self.layout.frames;
        &self.frames[at..at + self.layout.frame_bytes]
    }
}

/// Mutable typed view of a batch payload (what the replay server fills).
#[derive(Debug)]
pub struct BatchViewMut<'a> {
    pub layout: BatchLayout,
    pub keys: &'a mut [u64],
    pub weights: &'a mut [f32],
    pub steps: &'a mut [u32],
    pub last_flags: &'a mut [u32],
    pub actions: &'a mut [f32],
    pub sparse_rewards: &'a mut [f32],
    pub dense_rewards: &'a mut [f32],
    pub discounts: &'a mut [f32],
    pub d_scores: &'a mut [f32],
    pub conditions: &'a mut [f32],
    pub frames: &'a mut [u8],
}

impl<'a> BatchViewMut<'a> {
    /// Splits `bytes` (at least `layout.total_bytes`, 8-byte aligned) into regions.
    pub fn new(layout: BatchLayout, bytes: &'a mut [u8]) -> Result<Self, BatchError> {
        if bytes.len() < layout.total_bytes {
            return Err(BatchError::LengthMismatch {
                field: "payload",
                expected: layout.total_bytes,
                got: bytes.len(),
            });
        }
        let l = layout;
        let (b, n) = (l.batch_size, l.n_step);
        let (head, frames) = bytes.split_at_mut(l.frames);
        let (head, conditions) = head.split_at_mut(l.conditions);
        let (head, d_scores) = head.split_at_mut(l.d_scores);
        let (head, discounts) = head.split_at_mut(l.discounts);
        let (head, dense) = head.split_at_mut(l.dense_rewards);
        let (head, sparse) = head.split_at_mut(l.sparse_rewards);
        let (head, actions) = head.split_at_mut(l.actions);
        let (head, last_flags) = head.split_at_mut(l.last_flags);
        let (head, steps) = head.split_at_mut(l.steps);
        let (keys, weights) = head.split_at_mut(l.weights);
        Ok(Self {
            layout,
            keys: cast_mut(keys, "keys", 0, b)?,
            weights: cast_mut(weights, "weights", 0, b)?,
            steps: cast_mut(steps, "steps", 0, b)?,
            last_flags: cast_mut(last_flags, "last_flags", 0, b)?,
            actions: cast_mut(actions, "actions", 0, b * l.action_dim)?,
            sparse_rewards: cast_mut(sparse, "sparse_rewards", 0, b * n)?,
            dense_rewards: cast_mut(dense, "dense_rewards", 0, b * n)?,
            discounts: cast_mut(discounts, "discounts", 0, b * n)?,
            d_scores: cast_mut(d_scores, "d_scores", 0, b * n)?,
            conditions: cast_mut(conditions, "conditions", 0, b * (n + 1) * l.condition_len)?,
            frames: &mut frames[..b * (n + 1) * l.frame_bytes],
        })
    }

    /// Frame `j` of item `item`, to be written.
    pub fn frame_mut(&mut self, item: usize, j: usize) -> &mut [u8] {
        let at = self.layout.frame_offset(item, j) - self.layout.frames;
        &mut self.frames[at..at + self.layout.frame_bytes]
    }
}

/// A heap buffer with the payload's alignment, for a batch that does not
/// go through shared memory (tests, benches).
#[derive(Debug, Clone, Default)]
pub struct AlignedBuffer {
    words: Vec<u64>,
    len: usize,
}

impl AlignedBuffer {
    /// `len` zero bytes, 8-byte aligned.
    pub fn new(len: usize) -> Self {
        Self {
            words: vec![0; len.div_ceil(8)],
            len,
        }
    }
    /// Resizes to `len` bytes (keeps the allocation when it shrinks).
    pub fn resize(&mut self, len: usize) {
        self.words.resize(len.div_ceil(8), 0);
        self.len = len;
    }
    pub fn as_bytes(&self) -> &[u8] {
        &bytemuck::cast_slice(&self.words)[..self.len]
    }
    pub fn as_bytes_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut(&mut self.words)[..self.len]
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regions_do_not_overlap_and_round_trip() {
        let l = BatchLayout::new(3, 2, 9, 12);
        let mut buf = AlignedBuffer::new(l.total_bytes);
        {
            let mut v = BatchViewMut::new(l, buf.as_bytes_mut()).unwrap();
            v.keys.copy_from_slice(&[1, 2, 3]);
            v.weights.fill(0.5);
            v.steps.copy_from_slice(&[2, 1, 2]);
            v.last_flags.fill(7);
            v.actions.fill(-1.0);
            v.sparse_rewards.fill(1.0);
            v.dense_rewards.fill(2.0);
            v.discounts.fill(3.0);
            v.d_scores.fill(4.0);
            v.frame_mut(2, 2).fill(9);
        }
        let h = BatchHeader {
            batch_size: 3,
            n_step: 2,
            action_dim: 9,
            frame_width: 2,
            frame_height: 2,
            ..Default::default()
        };
        let v = BatchView::new(&h, buf.as_bytes()).unwrap();
        assert_eq!(v.keys, &[1, 2, 3]);
        assert_eq!(v.steps, &[2, 1, 2]);
        assert!(v.weights.iter().all(|&w| w == 0.5));
        assert!(v.actions.iter().all(|&a| a == -1.0));
        assert!(v.d_scores.iter().all(|&a| a == 4.0));
        assert!(v.frame(2, 2).iter().all(|&p| p == 9));
        assert!(v.frame(2, 1).iter().all(|&p| p == 0));
        assert_eq!(v.frames.len(), 3 * 3 * 12);
        assert!(v.conditions.is_empty());
    }

    #[test]
    fn conditions_sit_between_the_scores_and_the_frames() {
        let l = BatchLayout::with_conditions(3, 2, 9, 12, 5);
        assert!(l.conditions >= l.d_scores + 4 * 3 * 2);
        assert!(l.frames >= l.conditions + 4 * 3 * 3 * 5);
        let mut buf = AlignedBuffer::new(l.total_bytes);
        {
            let mut v = BatchViewMut::new(l, buf.as_bytes_mut()).unwrap();
            v.d_scores.fill(4.0);
            for (i, c) in v.conditions.iter_mut().enumerate() {
                *c = i as f32;
            }
            v.frame_mut(0, 0).fill(9);
        }
        let h = BatchHeader {
            batch_size: 3,
            n_step: 2,
            action_dim: 9,
            frame_width: 2,
            frame_height: 2,
            condition_len: 5,
            ..Default::default()
        };
        let v = BatchView::new(&h, buf.as_bytes()).unwrap();
        assert_eq!(v.layout, l);
        assert_eq!(v.conditions.len(), 3 * 3 * 5);
        assert!(v.conditions.iter().enumerate().all(|(i, &c)| c == i as f32));
        assert!(v.d_scores.iter().all(|&d| d == 4.0));
        assert!(v.frame(0, 0).iter().all(|&p| p == 9));
    }

    #[test]
    fn short_payload_is_named() {
        let h = BatchHeader {
            batch_size: 4,
            n_step: 5,
            action_dim: 9,
            frame_width: 8,
            frame_height: 8,
            ..Default::default()
        };
        let buf = AlignedBuffer::new(100);
        let err = BatchView::new(&h, buf.as_bytes()).unwrap_err();
        assert!(matches!(
            err,
            BatchError::LengthMismatch {
                field: "payload",
                ..
            }
        ));
    }
}
