//! The versioned parameter blob the learner publishes and actors load.
//!
//! Layout (all integers and floats little-endian):
//!
//! ```text
//! offset  size  field
//! 0       8     magic  b"VIMAPRM\0"
//! 8       4     layout_version (u32) = PARAM_BLOB_VERSION
//! 12      4     n_tensors (u32)
//! 16      8     param_version (u64): the learner step that produced it
//! 24      ...   n_tensors entries:
//!                 name_len u32, name (UTF-8, name_len bytes),
//!                 n_dims u32, dims (u32 each),
//!                 offset u64 (bytes from the start of the blob), len u64 (f32 count)
//! ...     ...   tensor data: f32, each tensor 4-byte aligned, in entry order
//! ```
//!
//! The writer fills a caller-provided buffer in place (the runtime hands it
//! the loaned shared-memory slice, so a blob is never serialised and copied
//! again); the reader borrows the bytes and copies values straight into the
//! parameters of matching name.

/// The magic bytes at the start of every blob.
pub const PARAM_BLOB_MAGIC: [u8; 8] = *b"VIMAPRM\0";
/// The layout version this build writes and accepts.
pub const PARAM_BLOB_VERSION: u32 = 1;

const FIXED_HEADER: usize = 24;

/// Errors reading or writing a parameter blob.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BlobError {
    #[error("parameter blob is {got} bytes, shorter than the {needed} its header needs")]
    Truncated { needed: usize, got: usize },
    #[error("not a parameter blob: magic {got:?}")]
    BadMagic { got: [u8; 8] },
    #[error("parameter blob layout version {got}, this build reads version {expected}")]
    VersionMismatch { expected: u32, got: u32 },
    #[error("parameter blob tensor name is not UTF-8 (entry {index})")]
    BadName { index: usize },
    #[error(
        "parameter blob tensor `{name}` has offset {offset} / len {len} outside the {blob_len}-byte blob"
    )]
    OutOfBounds {
        name: String,
        offset: u64,
        len: u64,
        blob_len: usize,
    },
    #[error("parameter blob has no tensor `{name}`")]
    Missing { name: String },
    #[error("parameter blob tensor `{name}` has shape {got:?}, the network expects {expected:?}")]
    ShapeMismatch {
        name: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    #[error("output buffer is {got} bytes, the blob needs {needed}")]
    BufferTooSmall { needed: usize, got: usize },
}

/// Accumulates the size of a blob before writing it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BlobSize {
    header: usize,
    data: usize,
    tensors: u32,
}

impl BlobSize {
    /// Adds one tensor.
    pub fn add(&mut self, name: &str, shape: &[usize]) {
        self.header += 4 + name.len() + 4 + 4 * shape.len() + 16;
        self.data += 4 * shape.iter().product::<usize>();
        self.tensors += 1;
    }

    /// Total bytes of the blob.
    pub fn total(&self) -> usize {
        align4(FIXED_HEADER + self.header) + self.data
    }

    /// Number of tensors added.
    pub fn tensors(&self) -> u32 {
        self.tensors
    }
}

fn align4(n: usize) -> usize {
    n.div_ceil(4) * 4
}

/// Writes tensors into a caller-provided buffer sized by [`BlobSize`].
pub struct BlobWriter<'a> {
    out: &'a mut [u8],
    header_pos: usize,
    data_pos: usize,
}

impl<'a> BlobWriter<'a> {
    /// Starts a blob of the given size in `out` (at least `size.total()` bytes).
    pub fn new(out: &'a mut [u8], size: BlobSize, param_version: u64) -> Result<Self, BlobError> {
        let needed = size.total();
        if out.len() < needed {
            return Err(BlobError::BufferTooSmall {
                needed,
                got: out.len(),
            });
        }
        out[0..8].copy_from_slice(&PARAM_BLOB_MAGIC);
        out[8..12].copy_from_slice(&PARAM_BLOB_VERSION.to_le_bytes());
        out[12..16].copy_from_slice(&size.tensors.to_le_bytes());
        out[16..24].copy_from_slice(&param_version.to_le_bytes());
        let data_pos = align4(FIXED_HEADER + size.header);
        out[FIXED_HEADER + size.header..data_pos].fill(0);
        Ok(Self {
            out,
            header_pos: FIXED_HEADER,
            data_pos,
        })
    }

    fn put(&mut self, bytes: &[u8]) {
        self.out[self.header_pos..self.header_pos + bytes.len()].copy_from_slice(bytes);
        self.header_pos += bytes.len();
    }

    /// Appends one tensor (must be one of those added to the [`BlobSize`], in order).
    pub fn push(&mut self, name: &str, shape: &[usize], values: &[f32]) {
        assert_eq!(
            values.len(),
            shape.iter().product::<usize>(),
            "tensor `{name}`: values do not match its shape"
        );
        self.put(&(name.len() as u32).to_le_bytes());
        self.put(name.as_bytes());
        self.put(&(shape.len() as u32).to_le_bytes());
        for &d in shape {
            self.put(&(d as u32).to_le_bytes());
        }
        self.put(&(self.data_pos as u64).to_le_bytes());
        self.put(&(values.len() as u64).to_le_bytes());
        let data = &mut self.out[self.data_pos..self.data_pos + 4 * values.len()];
        for (chunk, v) in data.chunks_exact_mut(4).zip(values) {
            chunk.copy_from_slice(&v.to_le_bytes());
        }
        self.data_pos += 4 * values.len();
    }
}

/// One tensor of a parsed blob (borrowing the blob's bytes).
#[derive(Debug, Clone, PartialEq)]
pub struct BlobTensor<'a> {
    /// Parameter name.
    pub name: &'a str,
    /// Shape.
    pub shape: Vec<usize>,
    /// Little-endian f32 bytes.
    pub bytes: &'a [u8],
}

impl BlobTensor<'_> {
    /// Copies the values into `out` (which must hold exactly `len` values).
    pub fn copy_to(&self, out: &mut [f32]) {
        assert_eq!(
            out.len() * 4,
            self.bytes.len(),
            "tensor `{}` length",
            self.name
        );
        for (o, chunk) in out.iter_mut().zip(self.bytes.chunks_exact(4)) {
            *o = f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
        }
    }
}

/// A parsed parameter blob.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamBlob<'a> {
    /// The learner step that produced these parameters.
    pub param_version: u64,
    /// The tensors, in the order they were written.
    pub tensors: Vec<BlobTensor<'a>>,
}

fn read_u32(b: &[u8], pos: &mut usize) -> Result<u32, BlobError> {
    let end = *pos + 4;
    let s = b.get(*pos..end).ok_or(BlobError::Truncated {
        needed: end,
        got: b.len(),
    })?;
    *pos = end;
    Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

fn read_u64(b: &[u8], pos: &mut usize) -> Result<u64, BlobError> {
    let lo = read_u32(b, pos)? as u64;
    let hi = read_u32(b, pos)? as u64;
    Ok(lo | (hi << 32))
}

/// Reads just the `param_version` of a blob, after checking magic and layout.
pub fn peek_param_version(blob: &[u8]) -> Result<u64, BlobError> {
    check_header(blob)?;
    let mut pos = 16;
    read_u64(blob, &mut pos)
}

fn check_header(blob: &[u8]) -> Result<(), BlobError> {
    if blob.len() < FIXED_HEADER {
        return Err(BlobError::Truncated {
            needed: FIXED_HEADER,
            got: blob.len(),
        });
    }
    let mut magic = [0u8; 8];
    magic.copy_from_slice(&blob[0..8]);
    if magic != PARAM_BLOB_MAGIC {
        return Err(BlobError::BadMagic { got: magic });
    }
    let mut pos = 8;
    let version = read_u32(blob, &mut pos)?;
    if version != PARAM_BLOB_VERSION {
        return Err(BlobError::VersionMismatch {
            expected: PARAM_BLOB_VERSION,
            got: version,
        });
    }
    Ok(())
}

impl<'a> ParamBlob<'a> {
    /// Parses and bounds-checks a blob.
    pub fn parse(blob: &'a [u8]) -> Result<Self, BlobError> {
        check_header(blob)?;
        let mut pos = 12;
        let n = read_u32(blob, &mut pos)? as usize;
        let param_version = read_u64(blob, &mut pos)?;
        let mut tensors = Vec::with_capacity(n);
        for index in 0..n {
            let name_len = read_u32(blob, &mut pos)? as usize;
            let name_bytes = blob.get(pos..pos + name_len).ok_or(BlobError::Truncated {
                needed: pos + name_len,
                got: blob.len(),
            })?;
            pos += name_len;
            let name = std::str::from_utf8(name_bytes).map_err(|_| BlobError::BadName { index })?;
            let dims = read_u32(blob, &mut pos)? as usize;
            let mut shape = Vec::with_capacity(dims);
            for _ in 0..dims {
                shape.push(read_u32(blob, &mut pos)? as usize);
            }
            let offset = read_u64(blob, &mut pos)?;
            let len = read_u64(blob, &mut pos)?;
            let out_of_bounds = || BlobError::OutOfBounds {
                name: name.to_owned(),
                offset,
                len,
                blob_len: blob.len(),
            };
            let start = usize::try_from(offset).map_err(|_| out_of_bounds())?;
            let bytes_len = usize::try_from(len)
                .ok()
                .and_then(|l| l.checked_mul(4))
                .ok_or_else(out_of_bounds)?;
            let bytes = start
                .checked_add(bytes_len)
                .and_then(|end| blob.get(start..end))
                .ok_or_else(out_of_bounds)?;
            if shape.iter().product::<usize>() as u64 != len {
                return Err(BlobError::ShapeMismatch {
                    name: name.to_owned(),
                    expected: vec![len as usize],
                    got: shape,
                });
            }
            tensors.push(BlobTensor { name, shape, bytes });
        }
        Ok(Self {
            param_version,
            tensors,
        })
    }

    /// The tensor named `name`.
    pub fn get(&self, name: &str) -> Result<&BlobTensor<'a>, BlobError> {
        self.tensors
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| BlobError::Missing {
                name: name.to_owned(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_blob(version: u64) -> Vec<u8> {
        let mut size = BlobSize::default();
        size.add("a.weight", &[2, 3]);
        size.add("b", &[1]);
        let mut out = vec![0u8; size.total()];
        let mut w = BlobWriter::new(&mut out, size, version).unwrap();
        w.push("a.weight", &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, -6.5]);
        w.push("b", &[1], &[0.25]);
        out
    }

    #[test]
    fn round_trip_keeps_names_shapes_values_and_version() {
        let bytes = sample_blob(42);
        let blob = ParamBlob::parse(&bytes).unwrap();
        assert_eq!(blob.param_version, 42);
        assert_eq!(peek_param_version(&bytes).unwrap(), 42);
        let a = blob.get("a.weight").unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        let mut v = [0.0; 6];
        a.copy_to(&mut v);
        assert_eq!(v, [1.0, 2.0, 3.0, 4.0, 5.0, -6.5]);
        let mut b = [0.0; 1];
        blob.get("b").unwrap().copy_to(&mut b);
        assert_eq!(b, [0.25]);
        assert!(matches!(blob.get("c"), Err(BlobError::Missing { .. })));
        // data is 4-byte aligned
        assert_eq!(a.bytes.as_ptr() as usize % 4, bytes.as_ptr() as usize % 4);
    }

    #[test]
    fn layout_version_mismatch_is_an_error() {
        let mut bytes = sample_blob(1);
        bytes[8..12].copy_from_slice(&(PARAM_BLOB_VERSION + 1).to_le_bytes());
        assert_eq!(
            ParamBlob::parse(&bytes).unwrap_err(),
            BlobError::VersionMismatch {
                expected: PARAM_BLOB_VERSION,
                got: PARAM_BLOB_VERSION + 1
            }
        );
    }

    #[test]
    fn corrupt_blobs_are_rejected_not_read_out_of_bounds() {
        let bytes = sample_blob(1);
        assert!(matches!(
            ParamBlob::parse(&bytes[..bytes.len() - 2]),
            Err(BlobError::OutOfBounds { .. })
        ));
        assert!(matches!(
            ParamBlob::parse(&bytes[..10]),
            Err(BlobError::Truncated { .. })
        ));
        let mut bad = bytes.clone();
        bad[0] = b'X';
        assert!(matches!(
            ParamBlob::parse(&bad),
            Err(BlobError::BadMagic { .. })
        ));
        let mut small = vec![0u8; 8];
        let mut size = BlobSize::default();
        size.add("x", &[4]);
        assert!(matches!(
            BlobWriter::new(&mut small, size, 0),
            Err(BlobError::BufferTooSmall { .. })
        ));
    }
}
