//! The `foxglove.RawImage` protobuf message, encoded and decoded by hand.
//!
//! Only two messages are needed (`foxglove.RawImage` and
//! `google.protobuf.Timestamp`) plus the `FileDescriptorSet` that describes
//! them (MCAP's `protobuf` schema encoding stores it as the schema data), so
//! a few wire-format helpers replace a protobuf code generator.
//!
//! The message layout follows the published Foxglove schema:
//!
//! ```protobuf
//! message RawImage {
//!   google.protobuf.Timestamp timestamp = 1;
//!   string frame_id = 7;
//!   fixed32 width = 2;
//!   fixed32 height = 3;
//!   string encoding = 4;
//!   fixed32 step = 5;
//!   bytes data = 6;
//! }
//! ```

/// Schema name of the frame channel.
pub const RAW_IMAGE_SCHEMA: &str = "foxglove.RawImage";

// Wire types.
const VARINT: u8 = 0;
const I64: u8 = 1;
const LEN: u8 = 2;
const I32: u8 = 5;

fn put_varint(out: &mut Vec<u8>, mut value: u64) {
    while value >= 0x80 {
        out.push((value as u8) | 0x80);
        value >>= 7;
    }
    out.push(value as u8);
}

fn varint_len(value: u64) -> usize {
    (64 - value.leading_zeros() as usize).max(1).div_ceil(7)
}

fn put_key(out: &mut Vec<u8>, field: u32, wire_type: u8) {
    put_varint(out, (u64::from(field) << 3) | u64::from(wire_type));
}

fn put_bytes(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    put_key(out, field, LEN);
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

fn put_fixed32(out: &mut Vec<u8>, field: u32, value: u32) {
    put_key(out, field, I32);
    out.extend_from_slice(&value.to_le_bytes());
}

fn put_uint(out: &mut Vec<u8>, field: u32, value: u64) {
    put_key(out, field, VARINT);
    put_varint(out, value);
}

/// Appends one encoded `foxglove.RawImage` (encoding `rgb8`, step `3 *
/// width`) to `out`. `out` is not cleared, so a caller can reuse one buffer.
pub fn encode_raw_image(
    out: &mut Vec<u8>,
    timestamp_ns: u64,
    frame_id: &str,
    width: u32,
    height: u32,
    rgb: &[u8],
) {
    let seconds = timestamp_ns / 1_000_000_000;
    let nanos = timestamp_ns % 1_000_000_000;
    // Timestamp { int64 seconds = 1; int32 nanos = 2; } nested as field 1;
    // its length is computed first so nothing is staged in a scratch buffer.
    let timestamp_len = if seconds != 0 {
        1 + varint_len(seconds)
    } else {
        0
    } + if nanos != 0 { 1 + varint_len(nanos) } else { 0 };
    put_key(out, 1, LEN);
    put_varint(out, timestamp_len as u64);
    if seconds != 0 {
        put_uint(out, 1, seconds);
    }
    if nanos != 0 {
        put_uint(out, 2, nanos);
    }
    put_fixed32(out, 2, width);
    put_fixed32(out, 3, height);
    put_bytes(out, 4, b"rgb8");
    put_fixed32(out, 5, 3 * width);
    put_bytes(out, 6, rgb);
    put_bytes(out, 7, frame_id.as_bytes());
}

/// The fields of a decoded `foxglove.RawImage`; `data` borrows from the
/// message bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawImageView<'a> {
    pub timestamp_ns: u64,
    pub frame_id: &'a str,
    pub width: u32,
    pub height: u32,
    pub encoding: &'a str,
    pub step: u32,
    pub data: &'a [u8],
}

/// Why a message is not a valid `foxglove.RawImage`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("message ends inside a field at byte {at}")]
    Truncated { at: usize },
    #[error("varint longer than 10 bytes at byte {at}")]
    VarintTooLong { at: usize },
    #[error("unsupported wire type {wire_type} for field {field}")]
    WireType { field: u64, wire_type: u8 },
    #[error("field {field} is not valid UTF-8")]
    Utf8 { field: u64 },
}

struct Cursor<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn varint(&mut self) -> Result<u64, DecodeError> {
        let start = self.at;
        let mut value = 0u64;
        for shift in (0..70).step_by(7) {
            let Some(&byte) = self.bytes.get(self.at) else {
                return Err(DecodeError::Truncated { at: self.at });
            };
            self.at += 1;
            value |= u64::from(byte & 0x7f) << shift.min(63);
            if byte < 0x80 {
                return Ok(value);
            }
        }
        Err(DecodeError::VarintTooLong { at: start })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&end| end <= self.bytes.len())
            .ok_or(DecodeError::Truncated { at: self.at })?;
        let slice = &self.bytes[self.at..end];
        self.at = end;
        Ok(slice)
    }

    fn done(&self) -> bool {
        self.at >= self.bytes.len()
    }
}

fn decode_timestamp(bytes: &[u8]) -> Result<u64, DecodeError> {
    let mut cursor = Cursor { bytes, at: 0 };
    let (mut seconds, mut nanos) = (0u64, 0u64);
    while !cursor.done() {
        let key = cursor.varint()?;
        match (key >> 3, (key & 7) as u8) {
            (1, VARINT) => seconds = cursor.varint()?,
            (2, VARINT) => nanos = cursor.varint()?,
            (field, wire_type) => skip(&mut cursor, field, wire_type)?,
        }
    }
    Ok(seconds.saturating_mul(1_000_000_000).saturating_add(nanos))
}

fn skip(cursor: &mut Cursor<'_>, field: u64, wire_type: u8) -> Result<(), DecodeError> {
    match wire_type {
        VARINT => cursor.varint().map(drop),
        I64 => cursor.take(8).map(drop),
        LEN => {
            let n = cursor.varint()? as usize;
            cursor.take(n).map(drop)
        }
        I32 => cursor.take(4).map(drop),
        _ => Err(DecodeError::WireType { field, wire_type }),
    }
}

fn utf8(bytes: &[u8], field: u64) -> Result<&str, DecodeError> {
    std::str::from_utf8(bytes).map_err(|_| DecodeError::Utf8 { field })
}

/// Decodes a `foxglove.RawImage`; unknown fields are skipped.
pub fn decode_raw_image(bytes: &[u8]) -> Result<RawImageView<'_>, DecodeError> {
    let mut cursor = Cursor { bytes, at: 0 };
    let mut view = RawImageView {
        timestamp_ns: 0,
        frame_id: "",
        width: 0,
        height: 0,
        encoding: "",
        step: 0,
        data: &[],
    };
    while !cursor.done() {
        let key = cursor.varint()?;
        let (field, wire_type) = (key >> 3, (key & 7) as u8);
        match (field, wire_type) {
            (1, LEN) => {
                let n = cursor.varint()? as usize;
                view.timestamp_ns = decode_timestamp(cursor.take(n)?)?;
            }
            (2 | 3 | 5, I32) => {
                let raw = cursor.take(4)?;
                let value = u32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]]);
                match field {
                    2 => view.width = value,
                    3 => view.height = value,
                    _ => view.step = value,
                }
            }
            (4 | 6 | 7, LEN) => {
                let n = cursor.varint()? as usize;
                let raw = cursor.take(n)?;
                match field {
                    4 => view.encoding = utf8(raw, field)?,
                    6 => view.data = raw,
                    _ => view.frame_id = utf8(raw, field)?,
                }
            }
            _ => skip(&mut cursor, field, wire_type)?,
        }
    }
    Ok(view)
}

// descriptor.proto enums.
const LABEL_OPTIONAL: u64 = 1;
const TYPE_INT64: u64 = 3;
const TYPE_INT32: u64 = 5;
const TYPE_FIXED32: u64 = 7;
const TYPE_STRING: u64 = 9;
const TYPE_MESSAGE: u64 = 11;
const TYPE_BYTES: u64 = 12;

/// One `FieldDescriptorProto`: name, number, type, type name, JSON name.
fn field_descriptor(name: &str, number: u64, ty: u64, type_name: &str, json: &str) -> Vec<u8> {
    let mut out = Vec::new();
    put_bytes(&mut out, 1, name.as_bytes());
    put_uint(&mut out, 3, number);
    put_uint(&mut out, 4, LABEL_OPTIONAL);
    put_uint(&mut out, 5, ty);
    if !type_name.is_empty() {
        put_bytes(&mut out, 6, type_name.as_bytes());
    }
    put_bytes(&mut out, 10, json.as_bytes());
    out
}

/// One `FileDescriptorProto` holding a single message.
fn file_descriptor(
    file_name: &str,
    package: &str,
    dependencies: &[&str],
    message_name: &str,
    fields: &[Vec<u8>],
) -> Vec<u8> {
    let mut message = Vec::new();
    put_bytes(&mut message, 1, message_name.as_bytes());
    for field in fields {
        put_bytes(&mut message, 2, field);
    }
    let mut file = Vec::new();
    put_bytes(&mut file, 1, file_name.as_bytes());
    put_bytes(&mut file, 2, package.as_bytes());
    for dependency in dependencies {
        put_bytes(&mut file, 3, dependency.as_bytes());
    }
    put_bytes(&mut file, 4, &message);
    put_bytes(&mut file, 12, b"proto3");
    file
}

/// The serialized `google.protobuf.FileDescriptorSet` for
/// `foxglove/RawImage.proto` and its dependency
/// `google/protobuf/timestamp.proto`: the schema data of the frame channel.
pub fn raw_image_descriptor_set() -> Vec<u8> {
    let timestamp = file_descriptor(
        "google/protobuf/timestamp.proto",
        "google.protobuf",
        &[],
        "Timestamp",
        &[
            field_descriptor("seconds", 1, TYPE_INT64, "", "seconds"),
            field_descriptor("nanos", 2, TYPE_INT32, "", "nanos"),
        ],
    );
    let raw_image = file_descriptor(
        "foxglove/RawImage.proto",
        "foxglove",
        &["google/protobuf/timestamp.proto"],
        "RawImage",
        &[
            field_descriptor(
                "timestamp",
                1,
                TYPE_MESSAGE,
                ".google.protobuf.Timestamp",
                "timestamp",
            ),
            field_descriptor("frame_id", 7, TYPE_STRING, "", "frameId"),
            field_descriptor("width", 2, TYPE_FIXED32, "", "width"),
            field_descriptor("height", 3, TYPE_FIXED32, "", "height"),
            field_descriptor("encoding", 4, TYPE_STRING, "", "encoding"),
            field_descriptor("step", 5, TYPE_FIXED32, "", "step"),
            field_descriptor("data", 6, TYPE_BYTES, "", "data"),
        ],
    );
    let mut set = Vec::new();
    put_bytes(&mut set, 1, &timestamp);
    put_bytes(&mut set, 1, &raw_image);
    set
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_image_round_trips() {
        let rgb: Vec<u8> = (0..4 * 3 * 3).map(|i| i as u8).collect();
        let mut out = vec![0xAA]; // pre-existing content is kept
        encode_raw_image(&mut out, 3_250_000_000, "agent", 4, 3, &rgb);
        assert_eq!(out[0], 0xAA);
        let view = decode_raw_image(&out[1..]).unwrap();
        assert_eq!(view.timestamp_ns, 3_250_000_000);
        assert_eq!(view.frame_id, "agent");
        assert_eq!((view.width, view.height, view.step), (4, 3, 12));
        assert_eq!(view.encoding, "rgb8");
        assert_eq!(view.data, &rgb[..]);
    }

    #[test]
    fn zero_timestamp_encodes_empty_message() {
        let mut out = Vec::new();
        encode_raw_image(&mut out, 0, "", 1, 1, &[1, 2, 3]);
        assert_eq!(&out[..2], &[0x0a, 0x00]);
        assert_eq!(decode_raw_image(&out).unwrap().timestamp_ns, 0);
    }

    #[test]
    fn varint_matches_the_wire_format() {
        let mut out = Vec::new();
        put_varint(&mut out, 300);
        assert_eq!(out, [0xAC, 0x02]);
        let mut cursor = Cursor { bytes: &out, at: 0 };
        assert_eq!(cursor.varint().unwrap(), 300);
    }

    #[test]
    fn truncated_message_is_an_error() {
        let mut out = Vec::new();
        encode_raw_image(&mut out, 1, "x", 2, 2, &[0; 12]);
        let cut = &out[..out.len() - 5];
        assert!(matches!(
            decode_raw_image(cut),
            Err(DecodeError::Truncated { .. })
        ));
    }
}
