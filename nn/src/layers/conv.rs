use crate::infer::{Runner, SampleSteps, Step};
use crate::onednn::{ConvInfer, ConvSrc, ConvTrain, conv::ConvShape};
use crate::{Layout, Module, Param, Pixels, Tensor, init};
use rand::Rng;

/// A 3x3 convolution with padding 1 and a stride, on NCHW input.
///
/// Forward (and [`Module::infer`], which shares the kernel and so agrees bit
/// for bit) builds each sample's im2col matrix `[C*9, Ho*Wo]` and runs one
/// matrix product with the `[O, C*9]` weights, straight into the output on
/// top of the bias. The backward pass cuts the batch into chunks of a few
/// samples whose im2col matrix fits in the L2 cache, rebuilds each chunk's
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
    /// Whether `backward` computes dL/dinput. When false, `grad_in` holds
    /// zeros only: nothing writes it, and growing it appends zeros.
    input_grad: bool,
    geometry: Geometry,
    input: Tensor,
    scratch: Vec<Scratch>,
    out: Tensor,
    grad_in: Tensor,
    runner: Runner,
    inferred: Tensor,
    /// oneDNN primitives for training at the last forward's shape, and
    /// whether that forward ran on them.
    dnnl_train: Option<ConvTrain>,
    dnnl_forward: bool,
    /// oneDNN inference primitives by shape (the few most recent).
    dnnl_infer: Vec<ConvInfer>,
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
            runner: Runner::default(),
            inferred: Tensor::default(),
            dnnl_train: None,
            dnnl_forward: false,
            dnnl_infer: Vec::new(),
        }
    }

    /// Whether `backward` computes dL/dinput (default true). A first layer on
    /// pixels does not need it: turning it off skips a matrix product and
    /// col2im, and `backward` then returns zeros.
    pub fn with_input_grad(mut self, input_grad: bool) -> Self {
        self.input_grad = input_grad;
        if !input_grad {
            self.grad_in.fill(0.0);
        }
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

    /// One sample's output `[O, Ho, Wo]` for its input `[C, h, w]`, as
    /// `forward` computes it (`cols` is scratch).
    pub(crate) fn forward_sample(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        out: &mut [f32],
        cols: &mut Vec<f32>,
    ) {
        let (ho, wo) = self.output_size(h, w);
        let g = Geometry {
            n: 1,
            c: self.in_ch,
            h,
            w,
            ho,
            wo,
            stride: self.stride,
        };
        conv_sample(&self.weight.value, &self.bias.value, &g, x, out, cols);
    }

    /// `[N, C, H, W]` of an input, checked against the layer.
    fn check_input(&self, input: &Tensor) -> [usize; 4] {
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
        [n, c, h, w]
    }

    /// Multiply-adds of one forward at `g`.
    fn macs(&self, g: &Geometry) -> usize {
        g.n * self.out_ch * g.pixels() * g.c * 9
    }

    fn dnnl_shape(&self, n: usize, h: usize, w: usize, layout: Layout) -> ConvShape {
        ConvShape {
            n,
            c: self.in_ch,
            h,
            w,
            o: self.out_ch,
            stride: self.stride,
            src_nhwc: layout == Layout::Nhwc,
        }
    }

    /// The backward pass of a forward that ran on oneDNN (`grad_output`
    /// None: staged, [`Module::staged_grad_output`]).
    fn backward_dnnl(&mut self, grad_output: Option<&Tensor>) {
        let plan = self.dnnl_train.as_ref().expect("the forward made it");
        self.scratch.resize_with(1, Scratch::default);
        let s = &mut self.scratch[0];
        s.weight_grad.resize(self.weight.len(), 0.0);
        s.bias_grad.resize(self.bias.len(), 0.0);
        plan.backward(
            grad_output.map(|g| &g.data[..]),
            &self.weight.value,
            &mut self.grad_in.data,
            &mut s.weight_grad,
            &mut s.bias_grad,
        );
        for (a, &b) in self.weight.grad.iter_mut().zip(&s.weight_grad) {
            *a += b;
        }
        for (a, &b) in self.bias.grad.iter_mut().zip(&s.bias_grad) {
            *a += b;
        }
    }

    /// `infer` on oneDNN of an input `[n, c, h, w]` in `layout`, with
    /// primitives kept for the last few shapes.
    fn infer_dnnl(
        &mut self,
        [n, c, h, w]: [usize; 4],
        layout: Layout,
        input: ConvSrc<'_>,
        precision: crate::onednn::Precision,
    ) {
        let shape = self.dnnl_shape(n, h, w, layout);
        let (ho, wo) = self.output_size(h, w);
        let plan = crate::onednn::cached_plan(
            &mut self.dnnl_infer,
            |p| p.shape == shape && p.precision() == precision,
            || ConvInfer::new(shape, precision),
        );
        crate::count_flops(n * self.out_ch * ho * wo * c * 9);
        self.inferred.resize(&[n, self.out_ch, ho, wo]);
        self.inferred.layout = Layout::Nhwc;
        plan.run(
            input,
            &self.weight.value,
            &self.bias.value,
            &mut self.inferred.data,
        );
    }

    /// The FLOPs and input-gradient buffer of the last forward's backward.
    fn start_backward(&mut self) {
        let g = self.geometry;
        crate::count_flops(self.macs(&g) * if self.input_grad { 2 } else { 1 });
        self.grad_in.resize(&[g.n, g.c, g.h, g.w]);
    }

    /// The input `[n, c, h, w]` of a forward: its geometry, FLOPs and
    /// output buffer.
    fn start_forward(&mut self, [n, c, h, w]: [usize; 4]) {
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
        crate::count_flops(self.macs(&g));
        self.out.resize(&[n, self.out_ch, ho, wo]);
    }

    /// `forward` on oneDNN (after [`Conv2d::start_forward`]).
    fn forward_dnnl(
        &mut self,
        layout: Layout,
        input: ConvSrc<'_>,
        precision: crate::onednn::Precision,
    ) -> &Tensor {
        let g = self.geometry;
        let shape = self.dnnl_shape(g.n, g.h, g.w, layout);
        if !matches!(&self.dnnl_train, Some(t) if t.shape == shape && t.precision() == precision) {
            self.dnnl_train = Some(ConvTrain::new(shape, precision, self.input_grad));
        }
        let plan = self.dnnl_train.as_mut().expect("made above");
        plan.forward(
            input,
            &self.weight.value,
            &self.bias.value,
            &mut self.out.data,
        );
        self.dnnl_forward = true;
        self.out.layout = Layout::Nhwc;
        self.grad_in.layout = layout;
        &self.out
    }

    /// Pixels' `[n, c, h, w]`, checked against the layer.
    fn check_pixels(&self, pixels: &Pixels<'_>) -> [usize; 4] {
        assert_eq!(
            pixels.c, self.in_ch,
            "{}: pixels have {} channels, expected {}",
            self.weight.name, pixels.c, self.in_ch
        );
        pixels.shape()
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
        let dims = self.check_input(input);
        self.start_forward(dims);
        let g = self.geometry;
        let [n, c, ..] = dims;
        if let Some(precision) = crate::onednn::active() {
            return self.forward_dnnl(input.layout, ConvSrc::F32(&input.data), precision);
        }
        assert_eq!(
            input.layout,
            Layout::Nchw,
            "{}: the faer convolution takes NCHW input",
            self.weight.name
        );
        self.out.layout = Layout::Nchw;
        self.grad_in.layout = Layout::Nchw;
        self.dnnl_forward = false;
        self.input.copy_from(input);
        let (threads, per) = Self::split(n);
        self.scratch.resize_with(threads, Scratch::default);
        let (o, p) = (self.out_ch, g.pixels());
        let (weight, bias) = (&self.weight.value[..], &self.bias.value[..]);
        let x = &self.input.data;
        let in_len = c * g.in_plane();
        for_each_share(
            &mut self.scratch,
            per,
            n,
            &mut self.out.data,
            o * p,
            |s, first, count, out| {
                for (i, y) in out[..count * o * p].chunks_exact_mut(o * p).enumerate() {
                    let sample = &x[(first + i) * in_len..][..in_len];
                    conv_sample(weight, bias, &g, sample, y, &mut s.cols);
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
        self.start_backward();
        if self.dnnl_forward {
            self.backward_dnnl(Some(grad_output));
            return &self.grad_in;
        }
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
                    // The chunk's output gradient as [O, m*P] (one sample's is
                    // already that, in place); bias gradient its row sums.
                    let gmat: &[f32] = if m == 1 {
                        &gy[(first + done) * o * p..][..o * p]
                    } else {
                        s.mat.resize(o * cols, 0.0);
                        for oi in 0..o {
                            let row = &mut s.mat[oi * cols..(oi + 1) * cols];
                            for si in 0..m {
                                row[si * p..(si + 1) * p].copy_from_slice(
                                    &gy[((first + done + si) * o + oi) * p..][..p],
                                );
                            }
                        }
                        &s.mat
                    };
                    for (bg, row) in s.bias_grad.iter_mut().zip(gmat.chunks_exact(cols)) {
                        *bg += crate::kernels::sum(row);
                    }
                    // dW[O, K] += G[O, mP] * cols^T.
                    gemm_seq(
                        &mut s.weight_grad,
                        o,
                        k,
                        cols,
                        gmat,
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
                            gmat,
                            false,
                            false,
                        );
                        col2im(
                            &mut s.grad_cols,
                            &g,
                            m,
                            &mut dx[done * g.c * g.in_plane()..][..m * g.c * g.in_plane()],
                        );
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

    /// On oneDNN, the bytes go straight into the primitive's input (bf16
    /// or f32 NHWC); on faer, through [`Pixels::to_tensor`] and `forward`.
    fn forward_pixels(&mut self, pixels: Pixels<'_>, scratch: &mut Tensor) -> &Tensor {
        let Some(precision) = crate::onednn::active() else {
            pixels.to_tensor(scratch);
            return self.forward(scratch);
        };
        let dims = self.check_pixels(&pixels);
        self.start_forward(dims);
        self.forward_dnnl(Layout::Nhwc, ConvSrc::Pixels(pixels.data), precision)
    }

    /// As [`Conv2d::forward_pixels`], for `infer`.
    fn infer_pixels(&mut self, pixels: Pixels<'_>, scratch: &mut Tensor) -> &Tensor {
        let Some(precision) = crate::onednn::active() else {
            pixels.to_tensor(scratch);
            return self.infer(scratch);
        };
        let dims = self.check_pixels(&pixels);
        self.infer_dnnl(dims, Layout::Nhwc, ConvSrc::Pixels(pixels.data), precision);
        &self.inferred
    }

    fn infer(&mut self, input: &Tensor) -> &Tensor {
        if let Some(precision) = crate::onednn::active() {
            let dims = self.check_input(input);
            self.infer_dnnl(dims, input.layout, ConvSrc::F32(&input.data), precision);
            return &self.inferred;
        }
        assert_eq!(
            input.layout,
            Layout::Nchw,
            "{}: the faer convolution takes NCHW input",
            self.weight.name
        );
        // Runner and output leave `self` while its program borrows it.
        let mut runner = std::mem::take(&mut self.runner);
        let mut out = std::mem::take(&mut self.inferred);
        runner.run_module(self, input, &mut out);
        (self.runner, self.inferred) = (runner, out);
        &self.inferred
    }

    fn infer_per_sample(&self) -> bool {
        true
    }

    /// On oneDNN in bf16, the primitive's input buffer for `dims`, when it
    /// is plain NHWC bf16 (the primitives for `dims` are made here if
    /// they were not).
    fn staged_input(&mut self, dims: &[usize], train: bool) -> Option<&mut [u16]> {
        if !crate::onednn::staging() {
            return None;
        }
        let &[n, c, h, w] = dims else {
            return None;
        };
        if c != self.in_ch {
            return None;
        }
        let precision = crate::onednn::Precision::Bf16;
        let shape = self.dnnl_shape(n, h, w, Layout::Nhwc);
        if train {
            if !matches!(&self.dnnl_train, Some(t) if t.shape == shape && t.precision() == precision)
            {
                self.dnnl_train = Some(ConvTrain::new(shape, precision, self.input_grad));
            }
            self.dnnl_train.as_mut().expect("made above").staged_src()
        } else {
            crate::onednn::cached_plan(
                &mut self.dnnl_infer,
                |p| p.shape == shape && p.precision() == precision,
                || ConvInfer::new(shape, precision),
            )
            .staged_src()
        }
    }

    /// On oneDNN in bf16, after a forward on oneDNN: the buffer both
    /// backward passes read the output gradient from, when it is plain NHWC
    /// bf16.
    fn staged_grad_output(&mut self) -> Option<&mut [u16]> {
        if !self.dnnl_forward || !crate::onednn::staging() {
            return None;
        }
        self.dnnl_train.as_mut()?.staged_diff_dst()
    }

    fn backward_staged(&mut self) -> &Tensor {
        assert!(
            self.dnnl_forward,
            "{}: a staged backward follows a oneDNN forward",
            self.weight.name
        );
        self.start_backward();
        self.backward_dnnl(None);
        &self.grad_in
    }

    fn run_staged(&mut self, dims: &[usize], train: bool) -> &Tensor {
        let &[n, c, h, w] = dims else {
            panic!(
                "{}: a staged input is [n, c, h, w], got {dims:?}",
                self.weight.name
            );
        };
        let precision = crate::onednn::Precision::Bf16;
        if train {
            self.start_forward([n, c, h, w]);
            self.forward_dnnl(Layout::Nhwc, ConvSrc::Staged, precision)
        } else {
            self.infer_dnnl([n, c, h, w], Layout::Nhwc, ConvSrc::Staged, precision);
            &self.inferred
        }
    }

    fn sample_steps<'a>(&'a self, steps: &mut SampleSteps<'a>) -> bool {
        // On oneDNN a convolution runs batch-wide, layer by layer.
        if crate::onednn::active().is_some() {
            return false;
        }
        steps.push(Step::Conv(self));
        true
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

/// One sample of `g`'s shape: `out[O, P] = bias + W[O, K] * im2col(x)[K, P]`
/// (forward and infer share this, so they agree bit for bit): stride 2 by
/// [`conv_sample_phases`], other strides by [`conv_sample_im2col`].
fn conv_sample(
    weight: &[f32],
    bias: &[f32],
    g: &Geometry,
    x: &[f32],
    out: &mut [f32],
    scratch: &mut Vec<f32>,
) {
    if g.stride == 2 {
        conv_sample_phases(weight, bias, g, x, out, scratch);
    } else {
        conv_sample_im2col(weight, bias, g, x, out, scratch);
    }
}

/// Stride 2 from the zero-padded input split into its four phase planes
/// (even/odd rows and columns). On a "wide" output grid of `Ho x (Wo + 1)`
/// (the extra column garbage) every row of the im2col matrix is one
/// contiguous copy from one phase plane, with no gathers, row edges or
/// padding handled per output row; the product runs on the wide grid and
/// the valid columns are copied out, in row tiles as
/// [`conv_sample_im2col`] does.
fn conv_sample_phases(
    weight: &[f32],
    bias: &[f32],
    g: &Geometry,
    x: &[f32],
    out: &mut [f32],
    scratch: &mut Vec<f32>,
) {
    let (o, k, p) = (bias.len(), g.c * 9, g.pixels());
    // Phase planes of `rows x cw` (+2 so the last wide copy stays inside).
    let (rows, cw) = (g.ho + 1, g.wo + 1);
    let plane = rows * cw + 2;
    let rows_per_tile = tile_rows(k * cw, cw, g.ho);
    let tile = rows_per_tile * cw;
    let pad_len = g.c * 4 * plane;
    // Grow only: one scratch serves layers of every size.
    let need = pad_len + (k + o) * tile;
    if scratch.len() < need {
        scratch.resize(need, 0.0);
    }
    let (pad, rest) = scratch.split_at_mut(pad_len);
    let (cols, wide) = rest.split_at_mut(k * tile);
    crate::kernels::dispatch(
        #[inline(always)]
        || phase_planes(x, g, rows, cw, plane, pad),
    );
    let mut y0 = 0;
    while y0 < g.ho {
        let y1 = (y0 + rows_per_tile).min(g.ho);
        let n = (y1 - y0) * cw;
        let (cols, wide) = (&mut cols[..k * n], &mut wide[..o * n]);
        crate::kernels::dispatch(
            #[inline(always)]
            || {
                for (r, dst) in cols.chunks_exact_mut(n).enumerate() {
                    let (ci, ky, kx) = (r / 9, r / 3 % 3, r % 3);
                    let src = &pad[(ci * 4 + (ky % 2) * 2 + kx % 2) * plane..][..plane];
                    let start = (ky / 2 + y0) * cw + kx / 2;
                    copy(dst, &src[start..start + n]);
                }
            },
        );
        for (row, &b) in wide.chunks_exact_mut(n).zip(bias) {
            row.fill(b);
        }
        gemm_seq(wide, o, n, k, weight, false, cols, false, true);
        for (dst, src) in out.chunks_exact_mut(p).zip(wide.chunks_exact(n)) {
            for (d, line) in dst[y0 * g.wo..y1 * g.wo]
                .chunks_exact_mut(g.wo)
                .zip(src.chunks_exact(cw))
            {
                d.copy_from_slice(&line[..g.wo]);
            }
        }
        y0 = y1;
    }
}

/// The zero-padded input of a stride-2 convolution split by phase: plane
/// `(c, a, b)` holds `P[r][j] = x[c][2 r + a - 1][2 j + b - 1]` (zero outside
/// the input) for `r < rows`, `j < cw`, then zeros.
#[inline(always)]
fn phase_planes(x: &[f32], g: &Geometry, rows: usize, cw: usize, plane: usize, pad: &mut [f32]) {
    for (ci, planes) in pad.chunks_exact_mut(4 * plane).enumerate() {
        let src = &x[ci * g.in_plane()..][..g.in_plane()];
        for (phase, dst) in planes.chunks_exact_mut(plane).enumerate() {
            let (a, b) = (phase / 2, phase % 2);
            dst.fill(0.0);
            for r in 0..rows {
                let Some(iy) = (2 * r + a).checked_sub(1).filter(|&iy| iy < g.h) else {
                    continue;
                };
                let line = &src[iy * g.w..][..g.w];
                let drow = &mut dst[r * cw..][..cw];
                if b == 1 {
                    // x[iy][2 j]
                    drow.iter_mut()
                        .zip(line.iter().step_by(2))
                        .for_each(|(d, &v)| *d = v);
                } else {
                    // x[iy][2 j - 1], j >= 1
                    drow[1..]
                        .iter_mut()
                        .zip(line.iter().skip(1).step_by(2))
                        .for_each(|(d, &v)| *d = v);
                }
            }
        }
    }
}

/// Output rows per tile for an im2col matrix of `floats_per_row` floats
/// per output row (`width` pixels): whole while under [`TILE_FLOATS`],
/// else at least [`TILE_MIN_PIXELS`] per tile, the tiles as even as can be
/// (32 rows in tiles of at most 14 is 11 + 11 + 10, not 14 + 14 + 4).
fn tile_rows(floats_per_row: usize, width: usize, rows: usize) -> usize {
    let most = (TILE_FLOATS / floats_per_row.max(1))
        .max(TILE_MIN_PIXELS.div_ceil(width.max(1)))
        .clamp(1, rows.max(1));
    let tiles = rows.div_ceil(most).max(1);
    rows.div_ceil(tiles).max(1)
}

/// [`conv_sample`] by an explicit im2col matrix, in tiles of whole output
/// rows ([`tile_rows`]); a single tile's product lands in place, on top of
/// the bias.
fn conv_sample_im2col(
    weight: &[f32],
    bias: &[f32],
    g: &Geometry,
    x: &[f32],
    out: &mut [f32],
    cols: &mut Vec<f32>,
) {
    let (o, k, p) = (bias.len(), g.c * 9, g.pixels());
    let rows_per_tile = tile_rows(k * g.wo, g.wo, g.ho);
    if rows_per_tile >= g.ho {
        // Grow only: one scratch serves layers of every size (im2col writes
        // every element, padding included).
        if cols.len() < k * p {
            cols.resize(k * p, 0.0);
        }
        let cols = &mut cols[..k * p];
        im2col(x, g, 0, 1, cols);
        for (row, &b) in out.chunks_exact_mut(p).zip(bias) {
            row.fill(b);
        }
        gemm_seq(out, o, p, k, weight, false, cols, false, true);
        return;
    }
    // A tile's matrix, then its product [O, n], then copied into place.
    let tile_pixels = rows_per_tile * g.wo;
    let need = (k + o) * tile_pixels;
    if cols.len() < need {
        cols.resize(need, 0.0);
    }
    let (tile_cols, tile_out) = cols.split_at_mut(k * tile_pixels);
    let mut y0 = 0;
    while y0 < g.ho {
        let y1 = (y0 + rows_per_tile).min(g.ho);
        let n = (y1 - y0) * g.wo;
        let (tc, to) = (&mut tile_cols[..k * n], &mut tile_out[..o * n]);
        im2col_rows(x, g, 0, 1, y0..y1, tc);
        for (row, &b) in to.chunks_exact_mut(n).zip(bias) {
            row.fill(b);
        }
        gemm_seq(to, o, n, k, weight, false, tc, false, true);
        for (dst, src) in out.chunks_exact_mut(p).zip(to.chunks_exact(n)) {
            dst[y0 * g.wo..y1 * g.wo].copy_from_slice(src);
        }
        y0 = y1;
    }
}

/// Largest forward im2col matrix built whole, in floats (640 KB: the cpu
/// profile's biggest, 144 x 1024, stays one product; the paper's 9 MB are cut).
const TILE_FLOATS: usize = 160 * 1024;

/// Fewest output pixels per forward tile.
const TILE_MIN_PIXELS: usize = 256;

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
    im2col_rows(input, g, first, m, 0..g.ho, cols);
}

/// [`im2col`] of the output rows `rows` only: `[C*9, m*len(rows)*Wo]`.
fn im2col_rows(
    input: &[f32],
    g: &Geometry,
    first: usize,
    m: usize,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
) {
    crate::kernels::dispatch(
        #[inline(always)]
        move || im2col_impl(input, g, first, m, rows, cols),
    );
}

#[inline(always)]
fn im2col_impl(
    input: &[f32],
    g: &Geometry,
    first: usize,
    m: usize,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
) {
    let p = rows.len() * g.wo;
    let width = m * p;
    for ci in 0..g.c {
        for ky in 0..3 {
            for kx in 0..3 {
                let row = &mut cols[((ci * 3 + ky) * 3 + kx) * width..][..width];
                for si in 0..m {
                    let plane = &input[((first + si) * g.c + ci) * g.in_plane()..][..g.in_plane()];
                    let dst = &mut row[si * p..(si + 1) * p];
                    if g.stride == 1 {
                        shifted_rows_copy(dst, plane, g.w, g.h, rows.clone(), ky, kx);
                        continue;
                    }
                    for (oy, drow) in rows.clone().zip(dst.chunks_exact_mut(g.wo)) {
                        match source_index(oy, ky, g.stride, g.h) {
                            // A constant stride 2 lets the compiler vectorise the gather.
                            Some(iy) if g.stride == 2 => {
                                stride2_copy(drow, &plane[iy * g.w..(iy + 1) * g.w], kx)
                            }
                            Some(iy) => {
                                strided_copy(drow, &plane[iy * g.w..(iy + 1) * g.w], kx, g.stride)
                            }
                            None => drow.fill(0.0),
                        }
                    }
                }
            }
        }
    }
}

/// Stride 1, output rows `rows` of a plane of `h` rows of width `w`:
/// `dst[y - rows.start, x] = src[y + ky - 1, x + kx - 1]`, zero outside.
/// The valid rows are one flat shifted copy; the elements that wrapped
/// around a row edge are then zeroed.
#[inline(always)]
fn shifted_rows_copy(
    dst: &mut [f32],
    src: &[f32],
    w: usize,
    h: usize,
    rows: std::ops::Range<usize>,
    ky: usize,
    kx: usize,
) {
    let (v0, v1) = valid_rows(h, ky);
    let (y0, y1) = (v0.max(rows.start), v1.min(rows.end));
    if y0 >= y1 {
        dst.fill(0.0);
        return;
    }
    let (a, b) = ((y0 - rows.start) * w, (y1 - rows.start) * w);
    dst[..a].fill(0.0);
    dst[b..].fill(0.0);
    // Source of dst[a + j] is src[base + j + kx - 1].
    let base = (y0 + ky) * w - w;
    match kx {
        1 => copy(&mut dst[a..b], &src[base..base + (b - a)]),
        0 => {
            copy(&mut dst[a + 1..b], &src[base..base + (b - a) - 1]);
            for y in 0..y1 - y0 {
                dst[a + y * w] = 0.0;
            }
        }
        _ => {
            copy(&mut dst[a..b - 1], &src[base + 1..base + (b - a)]);
            for y in 0..y1 - y0 {
                dst[a + y * w + w - 1] = 0.0;
            }
        }
    }
}

/// Output rows `y0..y1` of a stride-1 plane of `h` rows whose input row
/// `y + ky - 1` exists.
#[inline(always)]
fn valid_rows(h: usize, ky: usize) -> (usize, usize) {
    (
        usize::from(ky == 0),
        if ky == 2 { h.saturating_sub(1) } else { h },
    )
}

/// An inlined element copy (short rows make a `memcpy` call cost more than the copy).
#[inline(always)]
fn copy(dst: &mut [f32], src: &[f32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = s;
    }
}

/// Stride 1, the adjoint of [`shifted_plane_copy`]: adds `src[y, x]` into
/// `dst[y + ky - 1, x + kx - 1]` where that exists. Zeroes the padding
/// entries of `src` (scratch) so one flat add serves the whole plane.
#[inline(always)]
fn shifted_plane_add(dst: &mut [f32], src: &mut [f32], w: usize, ky: usize, kx: usize) {
    let h = src.len() / w;
    let (y0, y1) = valid_rows(h, ky);
    if y0 >= y1 {
        return;
    }
    let (a, b) = (y0 * w, y1 * w);
    let base = (a + ky * w) - w;
    let add = |d: &mut [f32], s: &[f32]| {
        for (d, &s) in d.iter_mut().zip(s) {
            *d += s;
        }
    };
    match kx {
        1 => add(&mut dst[base..base + (b - a)], &src[a..b]),
        0 => {
            for y in y0..y1 {
                src[y * w] = 0.0;
            }
            add(&mut dst[base..base + (b - a) - 1], &src[a + 1..b]);
        }
        _ => {
            for y in y0..y1 {
                src[y * w + w - 1] = 0.0;
            }
            add(&mut dst[base + 1..base + (b - a)], &src[a..b - 1]);
        }
    }
}

/// The output columns `ox` whose input column `ox * stride + kx - 1` lies
/// inside a row of `w`.
#[inline(always)]
fn valid_columns(wo: usize, w: usize, kx: usize, stride: usize) -> std::ops::Range<usize> {
    let start = usize::from(kx == 0);
    // ox * stride + kx - 1 <= w - 1  <=>  ox <= (w - kx) / stride (for kx <= w).
    let end = if kx > w {
        0
    } else {
        ((w - kx) / stride + 1).min(wo)
    };
    start..end.max(start)
}

/// Stride 2: `dst[ox] = src[2 ox + kx - 1]`, zero outside. An even row
/// is a sequence of pairs, so each output takes one element of a pair
/// (no index arithmetic or bounds checks); an odd row goes the general way.
#[inline(always)]
fn stride2_copy(dst: &mut [f32], src: &[f32], kx: usize) {
    if !src.len().is_multiple_of(2) || dst.len() != src.len() / 2 {
        strided_copy(dst, src, kx, 2);
        return;
    }
    let pairs = src.chunks_exact(2);
    match kx {
        // src[2 ox]
        1 => dst.iter_mut().zip(pairs).for_each(|(d, p)| *d = p[0]),
        // src[2 ox + 1]
        2 => dst.iter_mut().zip(pairs).for_each(|(d, p)| *d = p[1]),
        // src[2 ox - 1], padding at ox = 0
        _ => {
            dst[0] = 0.0;
            dst[1..].iter_mut().zip(pairs).for_each(|(d, p)| *d = p[1]);
        }
    }
}

/// Any stride: `dst[ox] = src[ox * stride + kx - 1]`, zero outside.
#[inline(always)]
fn strided_copy(dst: &mut [f32], src: &[f32], kx: usize, stride: usize) {
    let valid = valid_columns(dst.len(), src.len(), kx, stride);
    dst[..valid.start].fill(0.0);
    let end = valid.end;
    for (ox, d) in dst[valid.clone()].iter_mut().enumerate() {
        *d = src[(ox + valid.start) * stride + kx - 1];
    }
    dst[end..].fill(0.0);
}

/// Any stride: `dst[ox * stride + kx - 1] += src[ox]` inside the row
/// (stride 2 on an even row by pairs, as [`stride2_copy`]).
#[inline(always)]
fn strided_add(dst: &mut [f32], src: &[f32], kx: usize, stride: usize) {
    if stride == 2 && dst.len().is_multiple_of(2) && src.len() == dst.len() / 2 {
        let pairs = dst.chunks_exact_mut(2);
        match kx {
            1 => pairs.zip(src).for_each(|(p, &v)| p[0] += v),
            2 => pairs.zip(src).for_each(|(p, &v)| p[1] += v),
            _ => pairs.zip(&src[1..]).for_each(|(p, &v)| p[1] += v),
        }
        return;
    }
    let valid = valid_columns(src.len(), dst.len(), kx, stride);
    for ox in valid {
        dst[ox * stride + kx - 1] += src[ox];
    }
}

/// Scatter-adds the column gradient of `m` samples into their NCHW gradient
/// (overwrites `grad_in`, which holds exactly those samples). Clobbers the
/// padding entries of `cols`.
fn col2im(cols: &mut [f32], g: &Geometry, m: usize, grad_in: &mut [f32]) {
    crate::kernels::dispatch(
        #[inline(always)]
        move || col2im_impl(cols, g, m, grad_in),
    );
}

#[inline(always)]
fn col2im_impl(cols: &mut [f32], g: &Geometry, m: usize, grad_in: &mut [f32]) {
    {
        grad_in.fill(0.0);
        let p = g.pixels();
        let width = m * p;
        for ci in 0..g.c {
            for ky in 0..3 {
                for kx in 0..3 {
                    let row = &mut cols[((ci * 3 + ky) * 3 + kx) * width..][..width];
                    for si in 0..m {
                        let plane = &mut grad_in[(si * g.c + ci) * g.in_plane()..][..g.in_plane()];
                        let src = &mut row[si * p..(si + 1) * p];
                        if g.stride == 1 {
                            shifted_plane_add(plane, src, g.w, ky, kx);
                            continue;
                        }
                        for oy in 0..g.ho {
                            if let Some(iy) = source_index(oy, ky, g.stride, g.h) {
                                strided_add(
                                    &mut plane[iy * g.w..(iy + 1) * g.w],
                                    &src[oy * g.wo..(oy + 1) * g.wo],
                                    kx,
                                    g.stride,
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
