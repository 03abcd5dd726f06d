use faer::{Accum, MatMut, MatRef, Par};

/// Row-major matrix product on faer:
/// `dst[m x n] = op(a) * op(b)` (or `+=` when `accumulate`), where `op(a)` is
/// `m x k` and stored row-major as `[m, k]`, or as `[k, m]` when `a_t`
/// (likewise `b`: `[k, n]`, or `[n, k]` when `b_t`).
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    dst: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    accumulate: bool,
) {
    gemm_with(dst, m, n, k, a, a_t, b, b_t, accumulate, par_for(m * n * k));
}

/// [`gemm`] with an explicit parallelism.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_with(
    dst: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    accumulate: bool,
    par: Par,
) {
    assert_eq!(dst.len(), m * n, "gemm: dst");
    assert_eq!(a.len(), m * k, "gemm: a");
    assert_eq!(b.len(), k * n, "gemm: b");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
        return;
    }
    let lhs = if a_t {
        MatRef::from_row_major_slice(a, k, m).transpose()
    } else {
        MatRef::from_row_major_slice(a, m, k)
    };
    let rhs = if b_t {
        MatRef::from_row_major_slice(b, n, k).transpose()
    } else {
        MatRef::from_row_major_slice(b, k, n)
    };
    let out = MatMut::from_row_major_slice_mut(dst, m, n);
    let beta = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    faer::linalg::matmul::matmul(out, beta, lhs, rhs, 1.0f32, par);
}

/// Sequential below about a million multiply-adds, else the configured threads.
fn par_for(flops: usize) -> Par {
    let threads = crate::threads();
    if threads <= 1 || flops < (1 << 20) {
        Par::Seq
    } else {
        Par::rayon(threads)
    }
}
