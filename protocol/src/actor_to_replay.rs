//! Actor → replay server: one message per environment time step.
//!
//! A message is a *time step* in the dm_env sense: the observation `s_t`
//! (the frame, in the `[u8]` slice payload, followed by its conditioning
//! vector when `imitation.cpc_condition_k > 0`) together with the action
//! `a_{t-1}`, the rewards `r_{t-1}` and the discount `d_{t-1}` that led to
//! it (all in the [`TransitionHeader`] user header). The first message of an
//! episode (`step == 0`, flag [`flags::FIRST`]) carries the reset frame and no
//! action. Each frame therefore crosses shared memory exactly once and is
//! stored once: `s'` of step `t` is `s` of step `t + 1`.
//!
//! Episode ends are marked on the last message ([`flags::LAST`]) with the
//! reason: [`flags::TERMINAL`] (a true terminal state: the actor sends
//! `discount = 0`, no bootstrap), [`flags::TRUNCATED`] (the step limit) or
//! [`flags::EARLY_TERMINATION`] (`D(s') < beta`, Algorithm 1 of the paper).
//! The step limit is *not* terminal: the actor sends `discount = 1` and the
//! learner bootstraps from the last state, as Acme does for time limits.
//! Early termination *is* terminal: the actor sends `discount = 0`, so the
//! agent loses the (non-negative) imitation reward it would have collected,
//! which is what makes leaving the expert's states costly (the paper is
//! silent; bootstrapping would make the termination invisible to the
//! critic). The replay server uses the per-step `discount` exactly as sent.

use iceoryx2::prelude::ZeroCopySend;

/// Room for the action vector: the Jaco has 9 actuators, the walker 6
/// (`action_dim` says how many are used; the rest are zero).
pub const ACTION_CAPACITY: usize = 9;

/// Bits of [`TransitionHeader::flags`].
pub mod flags {
    /// First step of an episode (the reset frame; no action, no reward).
    pub const FIRST: u32 = 1 << 0;
    /// Last step of an episode; one of the reasons below is also set.
    pub const LAST: u32 = 1 << 1;
    /// The episode reached a terminal state (discount 0).
    pub const TERMINAL: u32 = 1 << 2;
    /// The episode hit its step limit (bootstraps).
    pub const TRUNCATED: u32 = 1 << 3;
    /// The actor ended the episode because `D(s') < beta` (bootstraps
    /// unless the actor sent discount 0).
    pub const EARLY_TERMINATION: u32 = 1 << 4;
    /// Published by the evaluation actor: the replay server counts and
    /// drops it (evaluation data is not training data).
    pub const EVALUATION: u32 = 1 << 5;
}

/// The user header of an actor → replay message. The frame itself is the
/// message's `[u8]` slice payload (`height * width * channels` bytes, RGB,
/// row 0 at the top), written by the renderer straight into the loan, then
/// `condition_len` f32 of conditioning.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("vima::TransitionHeader")]
#[repr(C)]
pub struct TransitionHeader {
    /// [`crate::PROTOCOL_VERSION`] of the sender; filled by the link.
    pub protocol_version: u32,
    /// The actor's id (`--actor-id`), stable across restarts.
    pub actor_id: u32,
    /// Random per process start; a restarted actor has a new incarnation.
    /// Filled by the link.
    pub incarnation: u64,
    /// Per-incarnation message counter (0, 1, 2, ...), filled by the link:
    /// a gap seen by the replay server is a message lost on the way.
    pub sequence: u64,
    /// Episode counter of this actor (unique per incarnation).
    pub episode_id: u64,
    /// Index `t` of this observation in its episode (0 = reset frame).
    pub step: u32,
    /// [`flags`] bits.
    pub flags: u32,
    /// `a_{t-1}`: the action that led to this observation.
    pub action: [f32; ACTION_CAPACITY],
    /// Used entries of `action`.
    pub action_dim: u32,
    /// `r_{t-1}` of the sparse task reward.
    pub sparse_reward: f32,
    /// `r_{t-1}` of the dense (staged) task reward.
    pub dense_reward: f32,
    /// `d_{t-1}`: 0 at a terminal state, else 1 (multiplied by gamma in the
    /// learner).
    pub discount: f32,
    /// `D(s_t)` computed by the actor's copy of the discriminator (NaN if
    /// none).
    pub d_score: f32,
    /// Version of the parameters the acting policy used.
    pub param_version: u64,
    /// Frame geometry; `width * height * channels` must equal the payload
    /// length.
    pub frame_width: u32,
    pub frame_height: u32,
    pub frame_channels: u32,
    /// f32 values of the conditioning vector after the frame in the
    /// payload (`imitation.cpc_condition_k`'s `W_k c_t`, little-endian; 0
    /// without conditioning): the payload is `frame_bytes() +
    /// condition_bytes()` long.
    pub condition_len: u32,
}

impl Default for TransitionHeader {
    fn default() -> Self {
        Self {
            protocol_version: crate::PROTOCOL_VERSION,
            actor_id: 0,
            incarnation: 0,
            sequence: 0,
            episode_id: 0,
            step: 0,
            flags: 0,
            action: [0.0; ACTION_CAPACITY],
            action_dim: 0,
            sparse_reward: 0.0,
            dense_reward: 0.0,
            discount: 1.0,
            d_score: f32::NAN,
            param_version: 0,
            frame_width: 0,
            frame_height: 0,
            frame_channels: 3,
            condition_len: 0,
        }
    }
}

impl TransitionHeader {
    /// `true` when [`flags::FIRST`] is set.
    pub fn is_first(&self) -> bool {
        self.flags & flags::FIRST != 0
    }
    /// `true` when [`flags::LAST`] is set.
    pub fn is_last(&self) -> bool {
        self.flags & flags::LAST != 0
    }
    /// Payload length the header announces.
    pub fn frame_bytes(&self) -> usize {
        self.frame_width as usize * self.frame_height as usize * self.frame_channels as usize
    }
    /// Bytes of the conditioning vector after the frame.
    pub fn condition_bytes(&self) -> usize {
        4 * self.condition_len as usize
    }
    /// Payload length the header announces: the frame, then the
    /// conditioning vector.
    pub fn payload_bytes(&self) -> usize {
        self.frame_bytes() + self.condition_bytes()
    }
    /// The used part of the action.
    pub fn action(&self) -> &[f32] {
        &self.action[..(self.action_dim as usize).min(ACTION_CAPACITY)]
    }
}

impl TransitionHeader {
    /// Bytes of the header's wire form ([`TransitionHeader::write_wire`]).
    pub const WIRE_BYTES: usize = 120;

    /// Appends the header in its wire form: every field little-endian, in
    /// declaration order, no padding (what crosses hosts; shared memory
    /// carries the `#[repr(C)]` struct itself).
    pub fn write_wire(&self, out: &mut Vec<u8>) {
        let mut w = crate::wire::Writer(out);
        w.u32(self.protocol_version);
        w.u32(self.actor_id);
        w.u64(self.incarnation);
        w.u64(self.sequence);
        w.u64(self.episode_id);
        w.u32(self.step);
        w.u32(self.flags);
        for a in self.action {
            w.f32(a);
        }
        w.u32(self.action_dim);
        w.f32(self.sparse_reward);
        w.f32(self.dense_reward);
        w.f32(self.discount);
        w.f32(self.d_score);
        w.u64(self.param_version);
        w.u32(self.frame_width);
        w.u32(self.frame_height);
        w.u32(self.frame_channels);
        w.u32(self.condition_len);
    }

    /// Reads a header written by [`TransitionHeader::write_wire`] off the
    /// front of `bytes`; returns it and the bytes after it, or `None` when
    /// `bytes` is shorter than [`TransitionHeader::WIRE_BYTES`].
    pub fn read_wire(bytes: &[u8]) -> Option<(Self, &[u8])> {
        let mut r = crate::wire::Reader(bytes);
        let mut h = TransitionHeader {
            protocol_version: r.u32()?,
            actor_id: r.u32()?,
            incarnation: r.u64()?,
            sequence: r.u64()?,
            episode_id: r.u64()?,
            step: r.u32()?,
            flags: r.u32()?,
            ..TransitionHeader::default()
        };
        for a in &mut h.action {
            *a = r.f32()?;
        }
        h.action_dim = r.u32()?;
        h.sparse_reward = r.f32()?;
        h.dense_reward = r.f32()?;
        h.discount = r.f32()?;
        h.d_score = r.f32()?;
        h.param_version = r.u64()?;
        h.frame_width = r.u32()?;
        h.frame_height = r.u32()?;
        h.frame_channels = r.u32()?;
        h.condition_len = r.u32()?;
        Some((h, r.rest()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_wire_form_round_trips_every_field_and_keeps_the_payload_after_it() {
        let h = TransitionHeader {
            protocol_version: 7,
            actor_id: 3,
            incarnation: 0x0102_0304_0506_0708,
            sequence: 99,
            episode_id: 12,
            step: 41,
            flags: flags::LAST | flags::TRUNCATED,
            action: [0.5, -1.0, 0.25, 0.0, 1.0, -0.5, 0.125, 2.0, -2.0],
            action_dim: 6,
            sparse_reward: 1.0,
            dense_reward: 0.375,
            discount: 0.0,
            d_score: f32::NAN,
            param_version: 1234,
            frame_width: 64,
            frame_height: 48,
            frame_channels: 9,
            condition_len: 16,
        };
        let mut bytes = Vec::new();
        h.write_wire(&mut bytes);
        assert_eq!(bytes.len(), TransitionHeader::WIRE_BYTES);
        assert_eq!(&bytes[..4], &7u32.to_le_bytes(), "version first");
        bytes.extend_from_slice(b"frame");
        let (back, rest) = TransitionHeader::read_wire(&bytes).unwrap();
        assert_eq!(rest, b"frame");
        assert!(back.d_score.is_nan());
        assert_eq!(
            TransitionHeader {
                d_score: 0.0,
                ..back
            },
            TransitionHeader { d_score: 0.0, ..h }
        );
        assert!(TransitionHeader::read_wire(&bytes[..TransitionHeader::WIRE_BYTES - 1]).is_none());
    }
}
