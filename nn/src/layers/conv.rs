use crate::{Module, Param, Tensor, init};
use rand::Rng;

/// A 3x3 convolution with padding 1 and a stride, on NCHW input.
///
/// The batch is cut into chunks of a few samples whose im2col matrix
/// `[C*9, S*Ho*Wo]` fits in the L2 cache; each chunk is one matrix product
/// with the `[O, C*9]` weights. The backward pass rebuilds each chunk's
/// matrix from a copy of the input and runs one product for dW and one for
/// the column gradient, which col2im scatters into dX. With
/// [`crate::set_threads`] above 1 the batch is split across threads, each
/// with its own scratch and weight-gradient accumulator.
pub struct Conv2d {
    /// `[out_ch, in_ch, 3, 3]`.
    pub weight: Param,
    /// `[out_ch]`.
    pub bias: Param,
    in_ch: usize,
    out_ch: usize,
    stride: usize,
    input_grad: bool,
    geometry: Geometry,
    input: Tensor,
    scratch: Vec<Scratch>,
    out: Tensor,
    grad_in: Tensor,
}

/// Per-thread working memory.
#[derive(Default)]
struct Scratch {
    cols: Vec<f32>,
    mat: Vec<f32>,
    grad_cols: Vec<f32>,
    weight_grad: Vec<f32>,
    bias_grad: Vec<f32>,
}

#[derive(Clone, Copy, Default, Debug, PartialEq)]
struct Geometry {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    stride: usize,
}

impl Geometry {
    fn pixels(&self) -> usize {
        self.ho * self.wo
    }

    fn in_plane(&self) -> usize {
        self.h * self.w
    }

    /// Samples per chunk: an im2col matrix of about 128K floats (512 KB).
    fn chunk(&self) -> usize {
        (CHUNK_FLOATS / (self.c * 9 * self.pixels()).max(1)).clamp(1, self.n.max(1))
    }
}

/// Target size of one chunk's im2col matrix, in floats.
const CHUNK_FLOATS: usize = 128 * 1024;

impl Conv2d {
    /// A convolution with PyTorch's default initialisation; parameters are
    /// named `{name}.weight` and `{name}.bias`.
    pub fn new<R: Rng + ?Sized>(
        name: impl Into<String>,
        in_ch: usize,
        out_ch: usize,
        stride: usize,
        rng: &mut R,
    ) -> Self {
        assert!(stride >= 1, "Conv2d: stride must be at least 1");
        let name = name.into();
        let fan_in = in_ch * 9;
        let weight = Param::new(
            format!("{name}.weight"),
            [out_ch, in_ch, 3, 3],
            init::kaiming_uniform(out_ch * fan_in, fan_in, rng),
        );
        let bias = Param::new(
            format!("{name}.bias"),
            [out_ch],
            init::uniform_fan_in(out_ch, fan_in, rng),
        );
        Conv2d {
            weight,
            bias,
            in_ch,
            out_ch,
            stride,
            input_grad: true,
            geometry: Geometry::default(),
            input: Tensor::default(),
            scratch: Vec::new(),
            out: Tensor::default(),
            grad_in: Tensor::default(),
        }
    }

    /// Whether `backward` computes dL/dinput (default true). A first layer on
    /// pixels does not need it: turning it off skips a matrix product and
    /// col2im, and `backward` then returns zeros.
    pub fn with_input_grad(mut self, input_grad: bool) -> Self {
        self.input_grad = input_grad;
        self
    }

    /// The stride.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.out_ch
    }

    /// Input channels.
    pub fn in_channels(&self) -> usize {
        self.in_ch
    }

    /// Output spatial size for an input of `h x w`.
    pub fn output_size(&self, h: usize, w: usize) -> (usize, usize) {
        ((h - 1) / self.stride + 1, (w - 1) / self.stride + 1)
    }

    /// Threads to use and samples per thread for a batch of `n`.
    fn split(n: usize) -> (usize, usize) {
        let threads = crate::threads().min(n).max(1);
        let per = n.div_ceil(threads).max(1);
        (n.div_ceil(per).max(1), per)
    }
}

/// Runs `f(thread_index, scratch, first_sample, samples, out_part, in_part)`
/// on each thread's contiguous share of the batch.
fn for_each_share<F>(
    scratch: &mut [Scratch],
    per: usize,
    n: usize,
    out: &mut [f32],
    out_per_sample: usize,
    f: F,
) where
    F: Fn(&mut Scratch, usize, usize, &mut [f32]) + Sync,
{
    if scratch.len() == 1 {
        f(&mut scratch[0], 0, n, out);
        return;
    }
    use rayon::prelude::*;
    scratch
        .par_iter_mut()
        .zip(out.par_chunks_mut(per * out_per_sample))
        .enumerate()
        .for_each(|(t, (s, part))| {
            let first = t * per;
            f(s, first, per.min(n.saturating_sub(first)), part);
        });
}

impl Module for Conv2d {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        let &[n, c, h, w] = input.shape.as_slice() else {
            panic!(
                "{}: Conv2d expects NCHW input, got shape {:?}",
                self.weight.name, input.shape
            );
        };
        assert_eq!(
            c, self.in_ch,
            "{}: input has {c} channels, expected {}",
            self.weight.name, self.in_ch
        );
        let (ho, wo) = self.output_size(h, w);
        let g = Geometry {
            n,
            c,
            h,
            w,
            ho,
            wo,
            stride: self.stride,
        };
        self.geometry = g;
        self.input.copy_from(input);
        self.out.resize(&[n, self.out_ch, ho, wo]);
        let (threads, per) = Self::split(n);
        self.scratch.resize_with(threads, Scratch::default);
        let (o, k, p) = (self.out_ch, c * 9, g.pixels());
        let weight = &self.weight.value;
        let bias = &self.bias.value;
        let x = &self.input.data;
        for_each_share(
            &mut self.scratch,
            per,
            n,
            &mut self.out.data,
            o * p,
            |s, first, count, out| {
                let chunk = g.chunk();
                let mut done = 0;
                while done < count {
                    let m = chunk.min(count - done);
                    let cols = m * p;
                    s.cols.resize(k * cols, 0.0);
                    im2col(x, &g, first + done, m, &mut s.cols);
                    s.mat.resize(o * cols, 0.0);
                    gemm_seq(&mut s.mat, o, cols, k, weight, false, &s.cols, false, false);
                    for (oi, &b) in bias.iter().enumerate() {
                        let row = &s.mat[oi * cols..(oi + 1) * cols];
                        for si in 0..m {
                            let dst = &mut out[((done + si) * o + oi) * p..][..p];
                            for (d, &v) in dst.iter_mut().zip(&row[si * p..(si + 1) * p]) {
                                *d = v + b;
                            }
                        }
                    }
                    done += m;
                }
            },
        );
        &self.out
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        let g = self.geometry;
        let o = self.out_ch;
        assert_eq!(
            grad_output.shape,
            [g.n, o, g.ho, g.wo],
            "{}: grad_output shape",
            self.weight.name
        );
        let (k, p) = (g.c * 9, g.pixels());
        self.grad_in.resize(&[g.n, g.c, g.h, g.w]);
        let (_, per) = Self::split(g.n);
        let weight = &self.weight.value;
        let x = &self.input.data;
        let gy = &grad_output.data;
        let input_grad = self.input_grad;
        for_each_share(
            &mut self.scratch,
            per,
            g.n,
            &mut self.grad_in.data,
            g.c * g.in_plane(),
            |s, first, count, dx| {
                s.weight_grad.clear();
                s.weight_grad.resize(o * k, 0.0);
                s.bias_grad.clear();
                s.bias_grad.resize(o, 0.0);
                let chunk = g.chunk();
                let mut done = 0;
                while done < count {
                    let m = chunk.min(count - done);
                    let cols = m * p;
                    s.cols.resize(k * cols, 0.0);
                    im2col(x, &g, first + done, m, &mut s.cols);
                    // The chunk's output gradient as [O, m*P]; bias gradient its row sums.
                    s.mat.resize(o * cols, 0.0);
                    for oi in 0..o {
                        let row = &mut s.mat[oi * cols..(oi + 1) * cols];
                        for si in 0..m {
                            row[si * p..(si + 1) * p]
                                .copy_from_slice(&gy[((first + done + si) * o + oi) * p..][..p]);
                        }
                        s.bias_grad[oi] += row.iter().sum::<f32>();
                    }
                    // dW[O, K] += G[O, mP] * cols^T.
                    gemm_seq(
                        &mut s.weight_grad,
                        o,
                        k,
                        cols,
                        &s.mat,
                        false,
                        &s.cols,
                        true,
                        true,
                    );
                    if input_grad {
                        // dcols[K, mP] = W^T * G, scattered into dX.
                        s.grad_cols.resize(k * cols, 0.0);
                        gemm_seq(
                            &mut s.grad_cols,
                            k,
                            cols,
                            o,
                            weight,
                            true,
                            &s.mat,
                            false,
                            false,
                        );
                        col2im(
                            &s.grad_cols,
                            &g,
                            m,
                            &mut dx[done * g.c * g.in_plane()..][..m * g.c * g.in_plane()],
                        );
                    } else {
                        dx[done * g.c * g.in_plane()..][..m * g.c * g.in_plane()].fill(0.0);
                    }
                    done += m;
                }
            },
        );
        for s in &self.scratch {
            for (a, &b) in self.weight.grad.iter_mut().zip(&s.weight_grad) {
                *a += b;
            }
            for (a, &b) in self.bias.grad.iter_mut().zip(&s.bias_grad) {
                *a += b;
            }
        }
        &self.grad_in
    }

    fn visit_params(&self, f: &mut dyn FnMut(&Param)) {
        f(&self.weight);
        f(&self.bias);
    }

    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param)) {
        f(&mut self.weight);
        f(&mut self.bias);
    }
}

/// A sequential product (the threads split the batch, not the product).
#[allow(clippy::too_many_arguments)]
#[inline]
fn gemm_seq(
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
    crate::gemm::gemm_with(dst, m, n, k, a, a_t, b, b_t, accumulate, faer::Par::Seq);
}

/// The input column index for output column `o` and kernel offset `kx` (0..3),
/// or None in the padding.
#[inline]
fn source_index(o: usize, kx: usize, stride: usize, w: usize) -> Option<usize> {
    let i = (o * stride + kx).checked_sub(1)?;
    (i < w).then_some(i)
}

/// Writes the im2col matrix `[C*9, m*Ho*Wo]` of samples `first..first+m`,
/// row `(c*3 + ky)*3 + kx`.
fn im2col(input: &[f32], g: &Geometry, first: usize, m: usize, cols: &mut [f32]) {
    let p = g.pixels();
    let width = m * p;
    for ci in 0..g.c {
        for ky in 0..3 {
            for kx in 0..3 {
                let row = &mut cols[((ci * 3 + ky) * 3 + kx) * width..][..width];
                for si in 0..m {
                    let plane = &input[((first + si) * g.c + ci) * g.in_plane()..][..g.in_plane()];
                    let dst = &mut row[si * p..(si + 1) * p];
                    for oy in 0..g.ho {
                        let drow = &mut dst[oy * g.wo..(oy + 1) * g.wo];
                        let Some(iy) = source_index(oy, ky, g.stride, g.h) else {
                            drow.fill(0.0);
                            continue;
                        };
                        let srow = &plane[iy * g.w..(iy + 1) * g.w];
                        if g.stride == 1 {
                            shifted_copy(drow, srow, kx);
                        } else {
                            for (ox, d) in drow.iter_mut().enumerate() {
                                *d = match source_index(ox, kx, g.stride, g.w) {
                                    Some(ix) => srow[ix],
                                    None => 0.0,
                                };
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Stride 1: `dst[x] = src[x + kx - 1]`, zero outside.
#[inline]
fn shifted_copy(dst: &mut [f32], src: &[f32], kx: usize) {
    let w = dst.len();
    match kx {
        0 => {
            dst[0] = 0.0;
            dst[1..].copy_from_slice(&src[..w - 1]);
        }
        1 => dst.copy_from_slice(src),
        _ => {
            dst[..w - 1].copy_from_slice(&src[1..]);
            dst[w - 1] = 0.0;
        }
    }
}

/// Stride 1: `dst[x + kx - 1] += src[x]` inside the row.
#[inline]
fn shifted_add(dst: &mut [f32], src: &[f32], kx: usize) {
    let w = dst.len();
    let (d, s) = match kx {
        0 => (&mut dst[..w - 1], &src[1..]),
        1 => (&mut dst[..], src),
        _ => (&mut dst[1..], &src[..w - 1]),
    };
    for (d, &s) in d.iter_mut().zip(s) {
        *d += s;
    }
}

/// Scatter-adds the column gradient of `m` samples into their NCHW gradient
/// (overwrites `grad_in`, which holds exactly those samples).
fn col2im(cols: &[f32], g: &Geometry, m: usize, grad_in: &mut [f32]) {
    grad_in.fill(0.0);
    let p = g.pixels();
    let width = m * p;
    for ci in 0..g.c {
        for ky in 0..3 {
            for kx in 0..3 {
                let row = &cols[((ci * 3 + ky) * 3 + kx) * width..][..width];
                for si in 0..m {
                    let plane = &mut grad_in[(si * g.c + ci) * g.in_plane()..][..g.in_plane()];
                    let src = &row[si * p..(si + 1) * p];
                    for oy in 0..g.ho {
                        let Some(iy) = source_index(oy, ky, g.stride, g.h) else {
                            continue;
                        };
                        let srow = &src[oy * g.wo..(oy + 1) * g.wo];
                        let drow = &mut plane[iy * g.w..(iy + 1) * g.w];
                        if g.stride == 1 {
                            shifted_add(drow, srow, kx);
                        } else {
                            for (ox, &s) in srow.iter().enumerate() {
                                if let Some(ix) = source_index(ox, kx, g.stride, g.w) {
                                    drow[ix] += s;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}
