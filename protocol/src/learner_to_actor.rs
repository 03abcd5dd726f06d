//! Learner → actors: the newest parameter blob.
//!
//! The `[u8]` payload (8-byte aligned, so an `f32` blob can be cast with
//! bytemuck) is whatever the learner serialises; `layout_version` names its
//! format so that an actor built for another network refuses it. The
//! service keeps only the newest blob (buffer 1, history 1, overwriting):
//! an actor that joins late still gets the current parameters at once.

use iceoryx2::prelude::ZeroCopySend;

/// The user header of a parameter message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("vima::ParamsHeader")]
#[repr(C)]
pub struct ParamsHeader {
    /// [`crate::PROTOCOL_VERSION`] of the learner; filled by the link.
    pub protocol_version: u32,
    /// Format of the blob (chosen by the learner's serialiser).
    pub layout_version: u32,
    /// Monotonic parameter version (1 = first publication).
    pub param_version: u64,
    /// Learner step at which the parameters were taken.
    pub learner_step: u64,
    /// Used bytes of the payload.
    pub blob_len: u64,
    /// Identifies the learner process that published (set by the link): a
    /// learner restarted from an older checkpoint publishes versions lower
    /// than its dead predecessor's, and actors take them because this
    /// changed.
    pub learner_incarnation: u64,
}

impl Default for ParamsHeader {
    fn default() -> Self {
        Self {
            protocol_version: crate::PROTOCOL_VERSION,
            layout_version: 0,
            param_version: 0,
            learner_step: 0,
            blob_len: 0,
            learner_incarnation: 0,
        }
    }
}

impl ParamsHeader {
    /// Bytes of the header's wire form ([`ParamsHeader::write_wire`]).
    pub const WIRE_BYTES: usize = 40;

    /// Appends the header in its wire form: every field little-endian, in
    /// declaration order.
    pub fn write_wire(&self, out: &mut Vec<u8>) {
        let mut w = crate::wire::Writer(out);
        w.u32(self.protocol_version);
        w.u32(self.layout_version);
        w.u64(self.param_version);
        w.u64(self.learner_step);
        w.u64(self.blob_len);
        w.u64(self.learner_incarnation);
    }

    /// Reads a header written by [`ParamsHeader::write_wire`] off the front
    /// of `bytes`; returns it and the bytes after it (the blob).
    pub fn read_wire(bytes: &[u8]) -> Option<(Self, &[u8])> {
        let mut r = crate::wire::Reader(bytes);
        let h = ParamsHeader {
            protocol_version: r.u32()?,
            layout_version: r.u32()?,
            param_version: r.u64()?,
            learner_step: r.u64()?,
            blob_len: r.u64()?,
            learner_incarnation: r.u64()?,
        };
        Some((h, r.rest()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_wire_form_round_trips_every_field() {
        let h = ParamsHeader {
            protocol_version: 3,
            layout_version: 5,
            param_version: 77,
            learner_step: 7_700,
            blob_len: 4,
            learner_incarnation: u64::MAX - 1,
        };
        let mut bytes = Vec::new();
        h.write_wire(&mut bytes);
        assert_eq!(bytes.len(), ParamsHeader::WIRE_BYTES);
        bytes.extend_from_slice(&[1, 2, 3, 4]);
        let (back, blob) = ParamsHeader::read_wire(&bytes).unwrap();
        assert_eq!(back, h);
        assert_eq!(blob, &[1, 2, 3, 4]);
        assert!(ParamsHeader::read_wire(&bytes[..39]).is_none());
    }
}
