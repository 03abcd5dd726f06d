//! DrQ's random shift (Kostrikov et al. 2020, `d4pg.augment_shift = p`):
//! an observation is padded by `p` pixels on each side, replicating its edge
//! pixels, and cropped back to `S x S` at an offset `(dx, dy)` drawn
//! uniformly from `0..=2p` in each axis. So output pixel `(y, x)` is input
//! pixel `(clamp(y + dy - p), clamp(x + dx - p))`, for every channel of a
//! stacked observation alike.
//!
//! The offsets of an update derive from the run's seed and the learner
//! step alone ([`shift_offsets`]), so a run is reproducible and a resumed
//! learner draws what an uninterrupted one would.

use rand::{Rng, SeedableRng};
use rayon::prelude::*;

/// An offset `(dx, dy)`, each in `0..=2 * pad`.
pub type ShiftOffset = (usize, usize);

/// Which observations of an update an offset stream is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShiftStream {
    /// One offset per replay sample, for `s_t` and its bootstrap state.
    Replay = 0,
    /// Expert observations of D.
    Expert = 1,
    /// Goal observations of D_goal.
    Goal = 2,
}

/// Fills `out` with the offsets of `stream` at learner `step` of a run
/// seeded `seed`, each axis uniform in `0..=2 * pad`.
pub fn shift_offsets(
    seed: u64,
    step: u64,
    stream: ShiftStream,
    pad: usize,
    out: &mut [ShiftOffset],
) {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&step.to_le_bytes());
    key[16] = stream as u8;
    key[24..].copy_from_slice(b"drqshift");
    let mut rng = rand_chacha::ChaCha8Rng::from_seed(key);
    for o in out.iter_mut() {
        *o = (rng.random_range(0..=2 * pad), rng.random_range(0..=2 * pad));
    }
}

/// Writes `src`, one `size x size` observation of `channels` bytes per
/// pixel (HWC), shifted by `offset` with padding `pad` (see the module
/// docs), into `dst` (the same length). `pad < size`.
pub fn shift_into(
    src: &[u8],
    size: usize,
    channels: usize,
    pad: usize,
    offset: ShiftOffset,
    dst: &mut [u8],
) {
    assert_eq!(src.len(), size * size * channels, "shift_into: source size");
    assert_eq!(dst.len(), src.len(), "shift_into: destination size");
    let (dx, dy) = offset;
    debug_assert!(pad < size && dx <= 2 * pad && dy <= 2 * pad);
    let c = channels;
    let row = size * c;
    // Columns left of the image repeat column 0, right of it column S - 1.
    let left = pad.saturating_sub(dx).min(size);
    let right = dx.saturating_sub(pad).min(size - left);
    let mid = size - left - right;
    let src_x0 = left + dx - pad;
    for (y, dst_row) in dst.chunks_exact_mut(row).enumerate() {
        let sy = (y + dy).saturating_sub(pad).min(size - 1);
        let src_row = &src[sy * row..(sy + 1) * row];
        for px in dst_row[..left * c].chunks_exact_mut(c) {
            px.copy_from_slice(&src_row[..c]);
        }
        dst_row[left * c..(left + mid) * c]
            .copy_from_slice(&src_row[src_x0 * c..(src_x0 + mid) * c]);
        for px in dst_row[(left + mid) * c..].chunks_exact_mut(c) {
            px.copy_from_slice(&src_row[row - c..]);
        }
    }
}

/// Shifts each of the `offsets.len()` observations of `src` by its own
/// offset into `dst`.
pub fn shift_batch(
    src: &[u8],
    size: usize,
    channels: usize,
    pad: usize,
    offsets: &[ShiftOffset],
    dst: &mut [u8],
) {
    let len = size * size * channels;
    assert_eq!(src.len(), offsets.len() * len, "shift_batch: source size");
    assert_eq!(dst.len(), src.len(), "shift_batch: destination size");
    // Row copies: split across the threads in a few chunks of samples
    // (a batch of 128 stacks of 64x64x9 is 4.7 MB).
    let per = offsets
        .len()
        .div_ceil(rayon::current_num_threads().max(1))
        .max(8);
    src.par_chunks(per * len)
        .zip(dst.par_chunks_mut(per * len))
        .zip(offsets.par_chunks(per))
        .for_each(|((src, dst), offsets)| {
            for ((s, d), &o) in src
                .chunks_exact(len)
                .zip(dst.chunks_exact_mut(len))
                .zip(offsets)
            {
                shift_into(s, size, channels, pad, o, d);
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference: pad with edge replication, crop at the offset.
    fn pad_and_crop(
        src: &[u8],
        size: usize,
        c: usize,
        pad: usize,
        (dx, dy): ShiftOffset,
    ) -> Vec<u8> {
        let big = size + 2 * pad;
        let mut padded = vec![0u8; big * big * c];
        for y in 0..big {
            for x in 0..big {
                let sy = y.saturating_sub(pad).min(size - 1);
                let sx = x.saturating_sub(pad).min(size - 1);
                padded[(y * big + x) * c..(y * big + x + 1) * c]
                    .copy_from_slice(&src[(sy * size + sx) * c..(sy * size + sx + 1) * c]);
            }
        }
        let mut out = Vec::with_capacity(size * size * c);
        for y in 0..size {
            let at = ((y + dy) * big + dx) * c;
            out.extend_from_slice(&padded[at..at + size * c]);
        }
        out
    }

    #[test]
    fn shifts_match_padding_and_cropping_for_every_offset() {
        let (size, c, pad) = (6, 6, 2);
        let src: Vec<u8> = (0..size * size * c).map(|i| (i * 37 % 251) as u8).collect();
        let mut dst = vec![0u8; src.len()];
        for dy in 0..=2 * pad {
            for dx in 0..=2 * pad {
                shift_into(&src, size, c, pad, (dx, dy), &mut dst);
                assert_eq!(
                    dst,
                    pad_and_crop(&src, size, c, pad, (dx, dy)),
                    "offset {dx}, {dy}"
                );
            }
        }
        shift_into(&src, size, c, pad, (pad, pad), &mut dst);
        assert_eq!(dst, src, "the centre offset is the identity");
    }

    #[test]
    fn a_bright_pixel_moves_against_the_offset() {
        let (size, pad) = (8, 3);
        let mut src = vec![0u8; size * size * 3];
        let (py, px) = (4, 5);
        src[(py * size + px) * 3..(py * size + px) * 3 + 3].fill(255);
        let mut dst = vec![0u8; src.len()];
        shift_into(&src, size, 3, pad, (1, 5), &mut dst);
        // out(y, x) = in(y + 5 - 3, x + 1 - 3): the pixel lands at (2, 7).
        let lit: Vec<usize> = (0..size * size).filter(|&p| dst[3 * p] == 255).collect();
        assert_eq!(lit, vec![2 * size + 7]);
    }

    #[test]
    fn offsets_depend_on_seed_step_and_stream_only() {
        let draw = |seed, step, stream| {
            let mut o = vec![(0, 0); 64];
            shift_offsets(seed, step, stream, 4, &mut o);
            o
        };
        let a = draw(1, 7, ShiftStream::Replay);
        assert_eq!(a, draw(1, 7, ShiftStream::Replay));
        assert_ne!(a, draw(1, 8, ShiftStream::Replay));
        assert_ne!(a, draw(2, 7, ShiftStream::Replay));
        assert_ne!(a, draw(1, 7, ShiftStream::Expert));
        assert!(a.iter().all(|&(x, y)| x <= 8 && y <= 8));
        assert!(a.iter().any(|&(x, _)| x == 0) && a.iter().any(|&(x, _)| x == 8));
    }

    /// A batch (split across threads in chunks of samples, one chunk
    /// shorter) shifts each sample by its own offset, as one sample alone.
    #[test]
    fn a_batch_shifts_each_sample_by_its_offset() {
        let (size, c, pad, n) = (8, 3, 2, 37);
        let len = size * size * c;
        let src: Vec<u8> = (0..n * len).map(|i| (i * 53 % 241) as u8).collect();
        let offsets: Vec<ShiftOffset> = (0..n).map(|i| (i % 5, (i * 3) % 5)).collect();
        let mut batch = vec![0u8; n * len];
        shift_batch(&src, size, c, pad, &offsets, &mut batch);
        for (i, &o) in offsets.iter().enumerate() {
            let mut one = vec![0u8; len];
            shift_into(&src[i * len..(i + 1) * len], size, c, pad, o, &mut one);
            assert_eq!(&batch[i * len..(i + 1) * len], &one[..], "sample {i}");
        }
    }
}
