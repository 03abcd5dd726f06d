//! Elementwise and reduction kernels written so the compiler vectorises
//! them, run under `pulp`'s runtime CPU dispatch (AVX2/AVX-512 where the
//! CPU has them, though the crate is built for baseline x86-64).

/// Runs `f` compiled for the best instruction set this CPU has.
#[inline(always)]
pub(crate) fn dispatch<R>(f: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(f)
}

/// Elements per thread below which splitting work across threads costs
/// more than it saves.
const PAR_MIN: usize = 1 << 15;

/// Threads worth using for `len` elements of elementwise work (at most the
/// configured count, and 1 when that is 1).
#[inline]
pub(crate) fn threads_for(len: usize) -> usize {
    let t = crate::threads();
    if t <= 1 {
        1
    } else {
        t.min(len / PAR_MIN).max(1)
    }
}

/// `exp(x)` to about 1 ulp over the f32 range (Cephes' `expf`), branch-free.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    // Round to nearest with the 1.5 * 2^23 trick (vectorises without SSE4.1).
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let v = x * LOG2E + ROUND;
    let n = v - ROUND;
    let r = x - n * C1 - n * C2;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    // v's low mantissa bits hold n: 2^n from integer operations only.
    let exponent = v.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23;
    e * f32::from_bits(exponent)
}

/// `alpha * (exp(x) - 1)` for `x <= 0`, `x` above: ELU without a branch.
#[inline(always)]
pub(crate) fn elu(x: f32, alpha: f32) -> f32 {
    let y = x.max(0.0) + alpha * exp_m1(x.min(0.0));
    // max/min drop a NaN; keep it, so a diverging run shows in the loss.
    if x.is_nan() { x } else { y }
}

/// The logistic function, stable for large |x|, without a branch.
#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
    let e = exp(-x.abs());
    let inv = 1.0 / (1.0 + e);
    if x >= 0.0 { inv } else { e * inv }
}

/// `exp(x) - 1`, accurate near 0, branch-free in one path: with
/// `x = n ln 2 + r` (`|r| <= ln 2 / 2`), `expm1(r) = r + r^2 p(r)` (the
/// polynomial of [`exp`]) and `expm1(x) = 2^n expm1(r) + (2^n - 1)`, so
/// `|x| < ln 2 / 2` gives `expm1(r)` itself. Fused multiply-adds: call it
/// under [`dispatch`] (an FMA unit), as the ELU layers do.
#[inline(always)]
pub(crate) fn exp_m1(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let v = x.mul_add(LOG2E, ROUND);
    let n = v - ROUND;
    let r = (-n).mul_add(C1, x);
    let r = (-n).mul_add(C2, r);
    let mut p = 1.987_569_1e-4f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    p = p.mul_add(r, 0.5);
    let em1 = (p * r).mul_add(r, r);
    let exponent = v.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23;
    let scale = f32::from_bits(exponent);
    scale.mul_add(em1, scale - 1.0)
}

/// Sum with eight partial sums (vectorises; also more accurate than a chain).
#[inline(always)]
pub(crate) fn sum(x: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            acc[i] += c[i];
        }
    }
    acc.iter().sum::<f32>() + rest.iter().sum::<f32>()
}

/// `sum(x^2)` in f64, over 16 interleaved partial sums (the order is fixed,
/// so the result is the same on every run and CPU; one running sum would
/// wait on each add). Under [`dispatch`] for the wide registers.
pub(crate) fn sum_sq_f64(x: &[f32]) -> f64 {
    dispatch(
        #[inline(always)]
        || {
            let mut acc = [0.0f64; 16];
            let chunks = x.chunks_exact(16);
            let rest = chunks.remainder();
            for c in chunks {
                for i in 0..16 {
                    let v = f64::from(c[i]);
                    acc[i] += v * v;
                }
            }
            let tail: f64 = rest.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
            acc.iter().sum::<f64>() + tail
        },
    )
}

/// `sum((x - mean)^2)`.
#[inline(always)]
pub(crate) fn sum_sq_dev(x: &[f32], mean: f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            let d = c[i] - mean;
            acc[i] += d * d;
        }
    }
    acc.iter().sum::<f32>() + rest.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>()
}

/// `sum(a * b)`.
#[inline(always)]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let rest: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + rest
}

/// `dst[i] = f(src[i])` for 8-bit pixels, vectorised under [`dispatch`]
/// and split across [`crate::threads`] when large.
///
/// # Panics
/// When the slices differ in length.
#[inline(always)]
fn map_bytes<T: Send>(src: &[u8], dst: &mut [T], what: &str, f: impl Fn(u8) -> T + Sync) {
    use rayon::prelude::*;
    assert_eq!(src.len(), dst.len(), "{what}: slice lengths differ");
    let map = |dst: &mut [T], src: &[u8]| {
        dispatch(
            #[inline(always)]
            || {
                for (d, &v) in dst.iter_mut().zip(src) {
                    *d = f(v);
                }
            },
        )
    };
    let threads = threads_for(src.len());
    if threads == 1 {
        map(dst, src);
    } else {
        let chunk = src.len().div_ceil(threads);
        dst.par_chunks_mut(chunk)
            .zip(src.par_chunks(chunk))
            .for_each(|(d, s)| map(d, s));
    }
}

/// `dst[i] = src[i] / 255`: 8-bit pixels to `[0, 1]` (see [`map_bytes`]).
///
/// # Panics
/// When the slices differ in length.
pub fn bytes_to_unit(src: &[u8], dst: &mut [f32]) {
    map_bytes(src, dst, "bytes_to_unit", |v| f32::from(v) * (1.0 / 255.0));
}

/// `dst[i]` = the bf16 bits of `src[i] / 255` (the f32 quotient rounded to
/// nearest even, as oneDNN converts f32 to bf16): 8-bit pixels straight
/// into a bf16 primitive's input (see [`map_bytes`]).
///
/// # Panics
/// When the slices differ in length.
pub(crate) fn bytes_to_unit_bf16(src: &[u8], dst: &mut [u16]) {
    map_bytes(src, dst, "bytes_to_unit_bf16", |v| {
        let bits = (f32::from(v) * (1.0 / 255.0)).to_bits();
        // Round to nearest even on the 16 bits dropped (finite values in
        // [0, 1] only: no NaN or overflow to handle).
        ((bits + 0x7fff + ((bits >> 16) & 1)) >> 16) as u16
    });
}

/// The bf16 bits of `x` as oneDNN's f32-to-bf16 conversion gives them on a
/// CPU with AVX-512-BF16 (`vcvtneps2bf16`): rounded to nearest even, a
/// denormal read as a zero of its sign, a NaN kept quiet. Branch-free, so
/// it vectorises: layers write their output straight into a bf16
/// primitive's input with it ([`crate::Module::elu_into_bf16`]).
#[inline(always)]
pub(crate) fn f32_to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    let abs = bits & 0x7fff_ffff;
    let rounded = (bits.wrapping_add(0x7fff + ((bits >> 16) & 1)) >> 16) as u16;
    let quiet_nan = ((bits >> 16) | 0x0040) as u16;
    let signed_zero = ((bits >> 16) & 0x8000) as u16;
    if abs > 0x7f80_0000 {
        quiet_nan
    } else if abs < 0x0080_0000 {
        signed_zero
    } else {
        rounded
    }
}

/// `dst[i] = f32_to_bf16(src[i])`: on a CPU with AVX-512-BF16 by its
/// conversion instruction (16 values at a time), else one value at a time.
///
/// # Panics
/// When the slices differ in length.
pub(crate) fn f32s_to_bf16(src: &[f32], dst: &mut [u16]) {
    assert_eq!(src.len(), dst.len(), "f32s_to_bf16: slice lengths differ");
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512bf16") {
        // SAFETY: the CPU has AVX-512F and AVX-512-BF16 (checked above).
        unsafe { f32s_to_bf16_avx512(src, dst) };
        return;
    }
    for (d, &v) in dst.iter_mut().zip(src) {
        *d = f32_to_bf16(v);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
fn f32s_to_bf16_avx512(src: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::{__m256i, _mm256_storeu_si256, _mm512_cvtneps_pbh, _mm512_loadu_ps};
    let whole = src.len() / 16 * 16;
    for (s, d) in src[..whole]
        .chunks_exact(16)
        .zip(dst[..whole].chunks_exact_mut(16))
    {
        // SAFETY: 16 f32 to read and 16 u16 to write, unaligned access.
        unsafe {
            let v = _mm512_loadu_ps(s.as_ptr());
            let b: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(v));
            _mm256_storeu_si256(d.as_mut_ptr() as *mut __m256i, b);
        }
    }
    for (d, &v) in dst[whole..].iter_mut().zip(&src[whole..]) {
        *d = f32_to_bf16(v);
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn sum_of_squares_in_f64_matches_the_running_sum() {
        for len in [0usize, 1, 15, 16, 17, 1000, 4099] {
            let x: Vec<f32> = (0..len)
                .map(|i| ((i * 7919) % 1013) as f32 * 0.01 - 5.0)
                .collect();
            let want: f64 = x.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
            let got = super::sum_sq_f64(&x);
            assert!(
                (got - want).abs() <= 1e-12 * want.max(1.0),
                "len {len}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn slices_become_bf16_as_one_value_does() {
        // Special values and random bit patterns, a length with a tail: on
        // a CPU with AVX-512-BF16 the instruction agrees with f32_to_bf16.
        let mut bits: Vec<u32> = vec![
            0x3f80_8000,
            0x3f81_8000,
            0x3f80_8001,
            0x3f80_7fff,
            0x0000_0001,
            0x807f_ffff,
            0x7f7f_ffff,
            0x7f80_0000,
            0xff80_0000,
            0x7f80_0001,
            0xffff_ffff,
            0x0080_0000,
            0x8000_0000,
            0,
        ];
        let mut x = 0x1234_5678u32;
        for _ in 0..1000 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            bits.push(x);
        }
        let src: Vec<f32> = bits.iter().map(|&b| f32::from_bits(b)).collect();
        let mut dst = vec![0u16; src.len()];
        super::f32s_to_bf16(&src, &mut dst);
        for (i, (&v, &d)) in src.iter().zip(&dst).enumerate() {
            assert_eq!(d, super::f32_to_bf16(v), "{i}: {:#010x}", v.to_bits());
        }
    }

    #[test]
    fn f32_becomes_bf16_as_the_hardware_converts() {
        use super::f32_to_bf16 as b;
        // Ties go to even; halfway and above round up.
        assert_eq!(b(f32::from_bits(0x3f80_8000)), 0x3f80);
        assert_eq!(b(f32::from_bits(0x3f81_8000)), 0x3f82);
        assert_eq!(b(f32::from_bits(0x3f80_8001)), 0x3f81);
        assert_eq!(b(f32::from_bits(0x3f80_7fff)), 0x3f80);
        assert_eq!(b(1.0), 0x3f80);
        assert_eq!(b(-2.0), 0xc000);
        // Denormals are read as zeros of their sign.
        assert_eq!(b(f32::from_bits(0x0000_0001)), 0x0000);
        assert_eq!(b(f32::from_bits(0x807f_ffff)), 0x8000);
        // The largest finite rounds to infinity; infinities and NaNs stay.
        assert_eq!(b(f32::MAX), 0x7f80);
        assert_eq!(b(f32::INFINITY), 0x7f80);
        assert_eq!(b(f32::NEG_INFINITY), 0xff80);
        assert_eq!(b(f32::from_bits(0x7f80_0001)), 0x7fc0);
        assert_eq!(b(f32::from_bits(0xffff_ffff)), 0xffff);
    }

    #[test]
    fn pixels_become_the_nearest_bf16_ties_to_even() {
        let src: Vec<u8> = (0..=255).collect();
        let mut dst = vec![0u16; 256];
        super::bytes_to_unit_bf16(&src, &mut dst);
        for (&v, &b) in src.iter().zip(&dst) {
            let f = f32::from(v) * (1.0 / 255.0);
            let lo = f.to_bits() & 0xffff_0000;
            let (down, up) = (f32::from_bits(lo), f32::from_bits(lo + 0x1_0000));
            let want = match (f - down).partial_cmp(&(up - f)).unwrap() {
                std::cmp::Ordering::Less => down,
                std::cmp::Ordering::Greater => up,
                // A tie goes to the even bf16 mantissa.
                std::cmp::Ordering::Equal if (lo >> 16) & 1 == 0 => down,
                std::cmp::Ordering::Equal => up,
            };
            assert_eq!(f32::from_bits(u32::from(b) << 16), want, "pixel {v}");
        }
        assert_eq!(dst[0], 0);
        assert_eq!(f32::from_bits(u32::from(dst[255]) << 16), 1.0);
    }

    #[test]
    fn exp_is_accurate() {
        let mut worst = 0.0f64;
        for i in -8000..8000 {
            let x = i as f32 * 0.01;
            let want = f64::from(x).exp();
            let got = f64::from(super::exp(x));
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 3e-7, "exp relative error {worst}");
    }

    #[test]
    fn exp_m1_is_accurate_near_zero() {
        let mut worst = 0.0f64;
        for i in -3000..3000 {
            let x = i as f32 * 1e-3;
            let want = f64::from(x).exp_m1();
            let got = f64::from(super::exp_m1(x));
            worst = worst.max((got - want).abs() / want.abs().max(1e-30));
        }
        assert!(worst < 1e-6, "exp_m1 relative error {worst}");
    }

    #[test]
    fn exp_m1_is_accurate_over_the_range() {
        let mut worst = 0.0f64;
        for i in -8700..8800 {
            let x = i as f32 * 0.01 + 0.003;
            let want = f64::from(x).exp_m1();
            let got = f64::from(super::dispatch(|| super::exp_m1(x)));
            worst = worst.max((got - want).abs() / want.abs().max(1e-30));
        }
        assert!(worst < 1e-6, "exp_m1 relative error {worst}");
    }

    #[test]
    fn elu_and_sigmoid_values() {
        for i in -500..500 {
            let x = i as f32 * 0.02;
            let elu = if x > 0.0 {
                f64::from(x)
            } else {
                f64::from(x).exp_m1()
            };
            assert!(
                (f64::from(super::elu(x, 1.0)) - elu).abs() < 1e-6,
                "elu({x})"
            );
            let sig = 1.0 / (1.0 + (-f64::from(x)).exp());
            assert!(
                (f64::from(super::sigmoid(x)) - sig).abs() < 1e-6,
                "sigmoid({x})"
            );
        }
        assert!(super::sigmoid(-200.0) < 1e-30);
        assert_eq!(super::sigmoid(200.0), 1.0);
    }

    #[test]
    fn sums_match() {
        let x: Vec<f32> = (0..37).map(|i| i as f32 * 0.5 - 3.0).collect();
        let plain: f32 = x.iter().sum();
        assert!((super::sum(&x) - plain).abs() < 1e-4);
        assert!((super::dot(&x, &x) - x.iter().map(|v| v * v).sum::<f32>()).abs() < 1e-2);
        let m = plain / 37.0;
        assert!(
            (super::sum_sq_dev(&x, m) - x.iter().map(|v| (v - m) * (v - m)).sum::<f32>()).abs()
                < 1e-2
        );
    }
}
