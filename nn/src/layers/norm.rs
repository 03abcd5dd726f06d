use crate::infer::{Runner, SampleSteps, Step};
use crate::{Layout, Module, Param, Tensor, kernels};
use rayon::prelude::*;

/// PyTorch's default epsilon for both norms.
const EPS: f32 = 1e-5;

/// Normalises `x` into `xhat` (mean 0, biased variance 1); returns 1/std.
#[inline]
fn normalise(x: &[f32], xhat: &mut [f32]) -> f32 {
    kernels::dispatch(
        #[inline(always)]
        || {
            let n = x.len() as f32;
            let mean = kernels::sum(x) / n;
            let var = kernels::sum_sq_dev(x, mean) / n;
            let rstd = 1.0 / (var + EPS).sqrt();
            for (h, &v) in xhat.iter_mut().zip(x) {
                *h = (v - mean) * rstd;
            }
            rstd
        },
    )
}

/// Instance normalisation over each (sample, channel) plane of NCHW input,
/// with a learnt per-channel scale and shift (PyTorch `InstanceNorm2d(ch,
/// affine=True)`, no running statistics, eps 1e-5).
pub struct InstanceNorm2d {
    /// Scale `[ch]`, initialised to 1.
    pub weight: Param,
    /// Shift `[ch]`, initialised to 0.
    pub bias: Param,
    xhat: Vec<f32>,
    rstd: Vec<f32>,
    partial: Vec<f32>,
    out: Tensor,
    grad_in: Tensor,
    runner: Runner,
    inferred: Tensor,
    /// The layout of the last forward's input.
    layout: Layout,
    /// The alpha of the ELU the last forward applied after the norm
    /// ([`Module::forward_elu`]); its backward then starts with the ELU's.
    elu: Option<f32>,
    /// The shape of the last forward's input (and output).
    forward_shape: Vec<usize>,
    /// Whether `out` holds the last forward's output; false after
    /// [`Module::elu_into_bf16`], whose backward recomputes the ELU's
    /// output from `xhat`.
    out_kept: bool,
}

thread_local! {
    /// One sample's f32 output on its way into bf16 (per thread, reused).
    static SAMPLE: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl InstanceNorm2d {
    /// Parameters are named `{name}.weight` and `{name}.bias`.
    pub fn new(name: impl Into<String>, ch: usize) -> Self {
        let name = name.into();
        InstanceNorm2d {
            weight: Param::new(format!("{name}.weight"), [ch], vec![1.0; ch]),
            bias: Param::new(format!("{name}.bias"), [ch], vec![0.0; ch]),
            xhat: Vec::new(),
            rstd: Vec::new(),
            partial: Vec::new(),
            out: Tensor::default(),
            grad_in: Tensor::default(),
            runner: Runner::default(),
            inferred: Tensor::default(),
            layout: Layout::Nchw,
            elu: None,
            forward_shape: Vec::new(),
            out_kept: false,
        }
    }

    /// Forward over a whole batch into `out` (NCHW or NHWC, as `input`),
    /// keeping `xhat` and `rstd` (the training forward), then an ELU of
    /// `elu = Some(alpha)` in the same pass.
    fn batch_forward(
        &self,
        input: &Tensor,
        elu: Option<f32>,
        xhat: &mut Vec<f32>,
        rstd: &mut Vec<f32>,
        out: &mut Tensor,
    ) {
        let (n, c, p) = self.check_input(input);
        xhat.resize(input.len(), 0.0);
        rstd.resize(n * c, 0.0);
        out.resize(&input.shape);
        out.layout = input.layout;
        let nhwc = input.layout == Layout::Nhwc;
        let (gammas, betas) = (&self.weight.value[..], &self.bias.value[..]);
        let run = |x: &[f32], xhat: &mut [f32], out: &mut [f32], rstd: &mut [f32]| {
            kernels::dispatch(
                #[inline(always)]
                || match (nhwc, elu) {
                    (true, None) => {
                        instance_forward_nhwc(x, xhat, out, rstd, p, gammas, betas, |v| v)
                    }
                    (true, Some(a)) => {
                        instance_forward_nhwc(x, xhat, out, rstd, p, gammas, betas, |v| {
                            kernels::elu(v, a)
                        })
                    }
                    (false, None) => instance_forward(x, xhat, out, rstd, p, gammas, betas, |v| v),
                    (false, Some(a)) => {
                        instance_forward(x, xhat, out, rstd, p, gammas, betas, |v| {
                            kernels::elu(v, a)
                        })
                    }
                },
            )
        };
        let threads = kernels::threads_for(input.len()).min(n.max(1));
        let (xhat, rstd, out) = (&mut xhat[..], &mut rstd[..], &mut out.data[..]);
        if threads == 1 {
            run(&input.data, xhat, out, rstd);
        } else {
            let planes = n.div_ceil(threads) * c;
            input
                .data
                .par_chunks(planes * p)
                .zip(xhat.par_chunks_mut(planes * p))
                .zip(out.par_chunks_mut(planes * p))
                .zip(rstd.par_chunks_mut(planes))
                .for_each(|(((x, xh), o), r)| run(x, xh, o, r));
        }
    }

    /// The training forward, an ELU of `elu = Some(alpha)` after it in the
    /// same pass (its backward then in [`Module::backward`]).
    fn forward_with(&mut self, input: &Tensor, elu: Option<f32>) -> &Tensor {
        let (mut xhat, mut rstd, mut out) = (
            std::mem::take(&mut self.xhat),
            std::mem::take(&mut self.rstd),
            std::mem::take(&mut self.out),
        );
        self.batch_forward(input, elu, &mut xhat, &mut rstd, &mut out);
        (self.xhat, self.rstd, self.out) = (xhat, rstd, out);
        self.layout = input.layout;
        self.elu = elu;
        self.forward_shape.clone_from(&input.shape);
        self.out_kept = true;
        &self.out
    }

    /// The training forward with an ELU of `alpha` on NHWC input, its output
    /// written as bf16 into `out16` (see [`Module::elu_into_bf16`]): each
    /// sample goes through the f32 kernel into a sample-sized scratch and is
    /// converted while it is in the cache, so the output never exists as
    /// an f32 tensor; `xhat` and `rstd` are kept as by `forward_elu`.
    fn forward_bf16(&mut self, input: &Tensor, alpha: f32, out16: &mut [u16]) {
        let (n, c, p) = self.check_nhwc_bf16(input, out16);
        let (mut xhat, mut rstd) = (
            std::mem::take(&mut self.xhat),
            std::mem::take(&mut self.rstd),
        );
        xhat.resize(input.len(), 0.0);
        rstd.resize(n * c, 0.0);
        let (gammas, betas) = (&self.weight.value[..], &self.bias.value[..]);
        let len = c * p;
        let run = |x: &[f32], xhat: &mut [f32], out16: &mut [u16], rstd: &mut [f32]| {
            SAMPLE.with(|scratch| {
                let mut scratch = scratch.borrow_mut();
                scratch.resize(len, 0.0);
                for (((x, xh), o16), r) in x
                    .chunks_exact(len)
                    .zip(xhat.chunks_exact_mut(len))
                    .zip(out16.chunks_exact_mut(len))
                    .zip(rstd.chunks_exact_mut(c))
                {
                    kernels::dispatch(
                        #[inline(always)]
                        || {
                            instance_forward_nhwc(x, xh, &mut scratch, r, p, gammas, betas, |v| {
                                kernels::elu(v, alpha)
                            })
                        },
                    );
                    kernels::f32s_to_bf16(&scratch, o16);
                }
            })
        };
        let threads = kernels::threads_for(input.len()).min(n.max(1));
        if threads == 1 {
            run(&input.data, &mut xhat, out16, &mut rstd);
        } else {
            let per = n.div_ceil(threads);
            input
                .data
                .par_chunks(per * len)
                .zip(xhat.par_chunks_mut(per * len))
                .zip(out16.par_chunks_mut(per * len))
                .zip(rstd.par_chunks_mut(per * c))
                .for_each(|(((x, xh), o), r)| run(x, xh, o, r));
        }
        (self.xhat, self.rstd) = (xhat, rstd);
        self.layout = Layout::Nhwc;
        self.elu = Some(alpha);
        self.forward_shape.clone_from(&input.shape);
        self.out_kept = false;
    }

    /// `infer_elu` on NHWC input into bf16 `out16`, sample by sample as
    /// [`InstanceNorm2d::forward_bf16`].
    fn infer_bf16(&self, input: &Tensor, alpha: f32, out16: &mut [u16]) {
        let (n, c, p) = self.check_nhwc_bf16(input, out16);
        let (gammas, betas) = (&self.weight.value[..], &self.bias.value[..]);
        let len = c * p;
        let run = |x: &[f32], out16: &mut [u16]| {
            SAMPLE.with(|scratch| {
                let mut scratch = scratch.borrow_mut();
                scratch.resize(len, 0.0);
                for (x, o16) in x.chunks_exact(len).zip(out16.chunks_exact_mut(len)) {
                    kernels::dispatch(
                        #[inline(always)]
                        || instance_infer_nhwc(x, &mut scratch, p, gammas, betas, Some(alpha)),
                    );
                    kernels::f32s_to_bf16(&scratch, o16);
                }
            })
        };
        let threads = kernels::threads_for(input.len()).min(n.max(1));
        if threads <= 1 {
            run(&input.data, out16);
        } else {
            let per = n.div_ceil(threads) * len;
            input
                .data
                .par_chunks(per)
                .zip(out16.par_chunks_mut(per))
                .for_each(|(x, o)| run(x, o));
        }
    }

    /// [`InstanceNorm2d::check_input`] for a bf16 output: NHWC, one bf16 per
    /// input element.
    fn check_nhwc_bf16(&self, input: &Tensor, out16: &[u16]) -> (usize, usize, usize) {
        assert_eq!(
            input.layout,
            Layout::Nhwc,
            "{}: a bf16 output is NHWC",
            self.weight.name
        );
        assert_eq!(
            out16.len(),
            input.len(),
            "{}: bf16 output length",
            self.weight.name
        );
        self.check_input(input)
    }

    /// `(samples, channels, pixels per plane)` of an `[N, C, H, W]` input
    /// with this layer's channel count; panics naming the layer otherwise.
    fn check_input(&self, input: &Tensor) -> (usize, usize, usize) {
        let &[n, c, h, w] = input.shape.as_slice() else {
            panic!(
                "{}: InstanceNorm2d expects NCHW input, got {:?}",
                self.weight.name, input.shape
            );
        };
        assert_eq!(c, self.weight.len(), "{}: channel count", self.weight.name);
        (n, c, h * w)
    }

    /// `infer` over a whole batch into `out` (NCHW or NHWC, as `input`),
    /// then an ELU of `elu = Some(alpha)` in the same pass: the arithmetic
    /// of `forward` (and of `Elu::forward` after it) without writing the
    /// normalised copy a backward pass would need.
    fn infer_batch(&self, input: &Tensor, elu: Option<f32>, out: &mut Tensor) {
        let (n, c, p) = self.check_input(input);
        out.resize(&input.shape);
        out.layout = input.layout;
        let nhwc = input.layout == Layout::Nhwc;
        let (gammas, betas) = (&self.weight.value[..], &self.bias.value[..]);
        let run = |x: &[f32], out: &mut [f32]| {
            kernels::dispatch(
                #[inline(always)]
                || {
                    if nhwc {
                        instance_infer_nhwc(x, out, p, gammas, betas, elu)
                    } else {
                        instance_infer(x, out, p, gammas, betas, elu)
                    }
                },
            )
        };
        let threads = kernels::threads_for(input.len()).min(n.max(1));
        if threads <= 1 {
            run(&input.data, &mut out.data);
        } else {
            let len = n.div_ceil(threads) * c * p;
            input
                .data
                .par_chunks(len)
                .zip(out.data.par_chunks_mut(len))
                .for_each(|(x, o)| run(x, o));
        }
    }

    /// Normalises one sample's planes (`p` elements each, channel 0 first)
    /// in place, as `forward` computes them, then applies an ELU of
    /// `elu = Some(alpha)` in the same pass.
    pub(crate) fn infer_sample(&self, data: &mut [f32], p: usize, elu: Option<f32>) {
        let (gammas, betas) = (&self.weight.value[..], &self.bias.value[..]);
        kernels::dispatch(
            #[inline(always)]
            || {
                for ((plane, &gamma), &beta) in data.chunks_exact_mut(p).zip(gammas).zip(betas) {
                    let n = plane.len() as f32;
                    let mean = kernels::sum(plane) / n;
                    let var = kernels::sum_sq_dev(plane, mean) / n;
                    let rstd = 1.0 / (var + EPS).sqrt();
                    match elu {
                        Some(alpha) => {
                            for v in plane.iter_mut() {
                                *v = kernels::elu(gamma * ((*v - mean) * rstd) + beta, alpha);
                            }
                        }
                        None => {
                            for v in plane.iter_mut() {
                                *v = gamma * ((*v - mean) * rstd) + beta;
                            }
                        }
                    }
                }
            },
        )
    }
}

/// Forward over whole samples: `x`, `xhat`, `out` hold `rstd.len()` planes
/// of `p` elements, the first of channel 0; `out = act(gamma * xhat + beta)`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn instance_forward(
    x: &[f32],
    xhat: &mut [f32],
    out: &mut [f32],
    rstd: &mut [f32],
    p: usize,
    gammas: &[f32],
    betas: &[f32],
    act: impl Fn(f32) -> f32,
) {
    let c = gammas.len();
    for (plane, plane_rstd) in rstd.iter_mut().enumerate() {
        let ci = plane % c;
        let range = plane * p..(plane + 1) * p;
        *plane_rstd = normalise(&x[range.clone()], &mut xhat[range.clone()]);
        let (gamma, beta) = (gammas[ci], betas[ci]);
        for (o, &x) in out[range.clone()].iter_mut().zip(&xhat[range]) {
            *o = act(gamma * x + beta);
        }
    }
}

/// [`instance_forward`] on NHWC samples (`rstd` of sample `s`, channel `c`
/// at `s * C + c`, as there).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn instance_forward_nhwc(
    x: &[f32],
    xhat: &mut [f32],
    out: &mut [f32],
    rstd: &mut [f32],
    p: usize,
    gammas: &[f32],
    betas: &[f32],
    act: impl Fn(f32) -> f32,
) {
    let c = gammas.len();
    let mut stack = [0.0f32; 2 * STACK_CHANNELS];
    let mut heap = Vec::new();
    let (mean, var) = channel_scratch(&mut stack, &mut heap, 2, c).split_at_mut(c);
    let len = p * c;
    for (s, r) in rstd.chunks_exact_mut(c).enumerate() {
        let xs = &x[s * len..][..len];
        channel_sums(xs, c, mean, |_, x| x);
        mean.iter_mut().for_each(|m| *m /= p as f32);
        let m = &*mean;
        channel_sums(xs, c, var, |ch, x| {
            let d = x - m[ch];
            d * d
        });
        for (r, &v) in r.iter_mut().zip(var.iter()) {
            *r = 1.0 / (v / p as f32 + EPS).sqrt();
        }
        let (xh, o) = (&mut xhat[s * len..][..len], &mut out[s * len..][..len]);
        for ((opx, hpx), px) in o
            .chunks_exact_mut(c)
            .zip(xh.chunks_exact_mut(c))
            .zip(xs.chunks_exact(c))
        {
            for (((((o, hv), &x), &m), &r), (&g, &b)) in opx
                .iter_mut()
                .zip(hpx.iter_mut())
                .zip(px)
                .zip(mean.iter())
                .zip(r.iter())
                .zip(gammas.iter().zip(betas))
            {
                let h = (x - m) * r;
                *hv = h;
                *o = act(g * h + b);
            }
        }
    }
}

/// Channels a register block of [`channel_sums`] holds.
const BLOCK: usize = 16;

/// `sums[ch] = Σ_pixels f(ch, xs[pixel * c + ch])` over the pixels of one
/// NHWC sample, each channel summed over the pixels in order. Sixteen
/// channels at a time are summed in registers: a per-pixel loop over a
/// slice of sums would wait on its own stores.
#[inline(always)]
fn channel_sums(xs: &[f32], c: usize, sums: &mut [f32], f: impl Fn(usize, f32) -> f32) {
    let blocks = c / BLOCK;
    for blk in 0..blocks {
        let base = blk * BLOCK;
        let mut acc = [0.0f32; BLOCK];
        for px in xs.chunks_exact(c) {
            let v = &px[base..base + BLOCK];
            for i in 0..BLOCK {
                acc[i] += f(base + i, v[i]);
            }
        }
        sums[base..base + BLOCK].copy_from_slice(&acc);
    }
    for ch in blocks * BLOCK..c {
        let mut a = 0.0f32;
        for px in xs.chunks_exact(c) {
            a += f(ch, px[ch]);
        }
        sums[ch] = a;
    }
}

/// [`channel_sums`] of `g` and of `g * x` at once, over two NHWC samples
/// of the same shape (a gradient and the normalised input).
#[inline(always)]
fn channel_sums_g_gx(gs: &[f32], xs: &[f32], c: usize, gsum: &mut [f32], gxsum: &mut [f32]) {
    let blocks = c / BLOCK;
    for blk in 0..blocks {
        let base = blk * BLOCK;
        let (mut a, mut ax) = ([0.0f32; BLOCK], [0.0f32; BLOCK]);
        for (gp, xp) in gs.chunks_exact(c).zip(xs.chunks_exact(c)) {
            let (g, x) = (&gp[base..base + BLOCK], &xp[base..base + BLOCK]);
            for i in 0..BLOCK {
                a[i] += g[i];
                ax[i] += g[i] * x[i];
            }
        }
        gsum[base..base + BLOCK].copy_from_slice(&a);
        gxsum[base..base + BLOCK].copy_from_slice(&ax);
    }
    for ch in blocks * BLOCK..c {
        let (mut a, mut ax) = (0.0f32, 0.0f32);
        for (gp, xp) in gs.chunks_exact(c).zip(xs.chunks_exact(c)) {
            a += gp[ch];
            ax += gp[ch] * xp[ch];
        }
        gsum[ch] = a;
        gxsum[ch] = ax;
    }
}

/// Channels whose per-channel statistics the NHWC kernels keep on the
/// stack (wider layers use the heap).
const STACK_CHANNELS: usize = 64;

/// `k * c` zeros of per-channel scratch: from `stack` when it is large
/// enough, else from `heap` (so the kernels allocate nothing at the widths
/// the networks use).
fn channel_scratch<'a>(
    stack: &'a mut [f32],
    heap: &'a mut Vec<f32>,
    k: usize,
    c: usize,
) -> &'a mut [f32] {
    if k * c <= stack.len() {
        &mut stack[..k * c]
    } else {
        heap.resize(k * c, 0.0);
        heap
    }
}

/// `y = gamma * xhat + beta` (then an ELU) over whole NCHW samples, as
/// [`instance_forward`] computes it, without keeping `xhat`.
#[inline(always)]
fn instance_infer(
    x: &[f32],
    out: &mut [f32],
    p: usize,
    gammas: &[f32],
    betas: &[f32],
    elu: Option<f32>,
) {
    let c = gammas.len();
    for (plane, (x, out)) in x.chunks_exact(p).zip(out.chunks_exact_mut(p)).enumerate() {
        let n = p as f32;
        let mean = kernels::sum(x) / n;
        let var = kernels::sum_sq_dev(x, mean) / n;
        let rstd = 1.0 / (var + EPS).sqrt();
        let (gamma, beta) = (gammas[plane % c], betas[plane % c]);
        match elu {
            Some(alpha) => {
                for (o, &v) in out.iter_mut().zip(x) {
                    *o = kernels::elu(gamma * ((v - mean) * rstd) + beta, alpha);
                }
            }
            None => {
                for (o, &v) in out.iter_mut().zip(x) {
                    *o = gamma * ((v - mean) * rstd) + beta;
                }
            }
        }
    }
}

/// [`instance_infer`] on NHWC samples, with the statistics of
/// [`instance_forward_nhwc`].
#[inline(always)]
fn instance_infer_nhwc(
    x: &[f32],
    out: &mut [f32],
    p: usize,
    gammas: &[f32],
    betas: &[f32],
    elu: Option<f32>,
) {
    let c = gammas.len();
    let mut stack = [0.0f32; 3 * STACK_CHANNELS];
    let mut heap = Vec::new();
    let (mean, rest) = channel_scratch(&mut stack, &mut heap, 3, c).split_at_mut(c);
    let (var, rstd) = rest.split_at_mut(c);
    let len = p * c;
    for (xs, os) in x.chunks_exact(len).zip(out.chunks_exact_mut(len)) {
        channel_sums(xs, c, mean, |_, x| x);
        mean.iter_mut().for_each(|m| *m /= p as f32);
        let m = &*mean;
        channel_sums(xs, c, var, |ch, x| {
            let d = x - m[ch];
            d * d
        });
        for (r, &v) in rstd.iter_mut().zip(var.iter()) {
            *r = 1.0 / (v / p as f32 + EPS).sqrt();
        }
        for (opx, px) in os.chunks_exact_mut(c).zip(xs.chunks_exact(c)) {
            let channels = opx
                .iter_mut()
                .zip(px)
                .zip(mean.iter().zip(rstd.iter()))
                .zip(gammas.iter().zip(betas));
            match elu {
                Some(alpha) => {
                    for (((o, &x), (&m, &r)), (&g, &b)) in channels {
                        *o = kernels::elu(g * ((x - m) * r) + b, alpha);
                    }
                }
                None => {
                    for (((o, &x), (&m, &r)), (&g, &b)) in channels {
                        *o = g * ((x - m) * r) + b;
                    }
                }
            }
        }
    }
}

/// The ELU after the norm, as its backward sees it.
#[derive(Clone, Copy)]
enum EluGrad<'a> {
    /// No ELU.
    None,
    /// An ELU of this alpha whose output `y` the forward kept.
    Output(&'a [f32], f32),
    /// An ELU of this alpha whose output went elsewhere (as bf16,
    /// [`Module::elu_into_bf16`]): recomputed from `xhat` as the forward
    /// computed it, so the gradient is the same bit for bit.
    Recompute(f32),
}

impl EluGrad<'_> {
    /// The same ELU over `range` of the elements.
    fn slice(self, range: std::ops::Range<usize>) -> Self {
        match self {
            EluGrad::Output(y, a) => EluGrad::Output(&y[range], a),
            other => other,
        }
    }
}

/// `g * ELU'` as `Elu`'s backward computes it from the ELU's output `y`.
#[inline(always)]
fn elu_grad(g: f32, y: f32, a: f32) -> f32 {
    g * if y > 0.0 { 1.0 } else { y + a }
}

/// The gradient at the norm's output, into `d`: `g`, or with an ELU after
/// the norm, `g * ELU'`. `xhat` holds the normalised input of the same
/// elements and `gammas`, `betas` the scale and shift of their channels,
/// cycled (a plane's one channel on NCHW, all channels on NHWC).
#[inline(always)]
fn output_grad(
    g: &[f32],
    elu: EluGrad<'_>,
    xhat: &[f32],
    gammas: &[f32],
    betas: &[f32],
    d: &mut [f32],
) {
    match elu {
        EluGrad::None => d.copy_from_slice(g),
        EluGrad::Output(y, a) => {
            for ((d, &g), &y) in d.iter_mut().zip(g).zip(y) {
                *d = elu_grad(g, y, a);
            }
        }
        EluGrad::Recompute(a) => {
            let c = gammas.len();
            for ((dpx, gpx), hpx) in d
                .chunks_exact_mut(c)
                .zip(g.chunks_exact(c))
                .zip(xhat.chunks_exact(c))
            {
                for ((((d, &g), &h), &gamma), &beta) in
                    dpx.iter_mut().zip(gpx).zip(hpx).zip(gammas).zip(betas)
                {
                    *d = elu_grad(g, kernels::elu(gamma * h + beta, a), a);
                }
            }
        }
    }
}

/// [`instance_backward`] on NHWC samples.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn instance_backward_nhwc(
    g: &[f32],
    elu: EluGrad<'_>,
    xhat: &[f32],
    rstd: &[f32],
    grad_in: &mut [f32],
    bf16_out: &mut [u16],
    partial: &mut [f32],
    p: usize,
    gammas: &[f32],
    betas: &[f32],
) {
    let c = gammas.len();
    let (wgrad, bgrad) = partial.split_at_mut(c);
    let mut stack = [0.0f32; 3 * STACK_CHANNELS];
    let mut heap = Vec::new();
    let (gsum, rest) = channel_scratch(&mut stack, &mut heap, 3, c).split_at_mut(c);
    let (gxsum, scale) = rest.split_at_mut(c);
    let len = p * c;
    for (s, r) in rstd.chunks_exact(c).enumerate() {
        let (d, xs) = (&mut grad_in[s * len..][..len], &xhat[s * len..][..len]);
        output_grad(
            &g[s * len..][..len],
            elu.slice(s * len..(s + 1) * len),
            xs,
            gammas,
            betas,
            d,
        );
        channel_sums_g_gx(d, xs, c, gsum, gxsum);
        for ((((w, b), s), sx), (sc, (&g, &r))) in wgrad
            .iter_mut()
            .zip(bgrad.iter_mut())
            .zip(gsum.iter_mut())
            .zip(gxsum.iter_mut())
            .zip(scale.iter_mut().zip(gammas.iter().zip(r)))
        {
            *w += *sx;
            *b += *s;
            // Reused below as the per-channel mean terms.
            *s /= p as f32;
            *sx /= p as f32;
            *sc = g * r;
        }
        for (dpx, xpx) in d.chunks_exact_mut(c).zip(xs.chunks_exact(c)) {
            for ((((d, &x), &s), &sx), &sc) in dpx
                .iter_mut()
                .zip(xpx)
                .zip(gsum.iter())
                .zip(gxsum.iter())
                .zip(scale.iter())
            {
                *d = sc * (*d - s - x * sx);
            }
        }
        if !bf16_out.is_empty() {
            // While the sample is in the cache.
            kernels::f32s_to_bf16(d, &mut bf16_out[s * len..][..len]);
        }
    }
}

/// Backward over whole samples; adds the scale and shift gradients into
/// `partial` (`[weight grad; c] ++ [bias grad; c]`). With `elu`, the
/// gradient `g` is at the output of the ELU after the norm.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn instance_backward(
    g: &[f32],
    elu: EluGrad<'_>,
    xhat: &[f32],
    rstd: &[f32],
    grad_in: &mut [f32],
    partial: &mut [f32],
    p: usize,
    gammas: &[f32],
    betas: &[f32],
) {
    let c = gammas.len();
    let (wgrad, bgrad) = partial.split_at_mut(c);
    for (plane, &plane_rstd) in rstd.iter().enumerate() {
        let ci = plane % c;
        let range = plane * p..(plane + 1) * p;
        let d = &mut grad_in[range.clone()];
        let xhat = &xhat[range.clone()];
        output_grad(
            &g[range.clone()],
            elu.slice(range),
            xhat,
            &gammas[ci..=ci],
            &betas[ci..=ci],
            d,
        );
        let gsum = kernels::sum(d);
        let gxsum = kernels::dot(d, xhat);
        wgrad[ci] += gxsum;
        bgrad[ci] += gsum;
        let scale = gammas[ci] * plane_rstd;
        let (mg, mgx) = (gsum / p as f32, gxsum / p as f32);
        for (d, &x) in d.iter_mut().zip(xhat) {
            *d = scale * (*d - mg - x * mgx);
        }
    }
}

impl InstanceNorm2d {
    /// The backward of the last forward into `grad_in`; with `bf16_out`
    /// (NHWC only), its values also as bf16 into that, each sample while
    /// in the cache.
    fn backward_impl(&mut self, grad_output: &Tensor, mut bf16_out: Option<&mut [u16]>) {
        assert_eq!(
            grad_output.shape, self.forward_shape,
            "{}: grad_output shape",
            self.weight.name
        );
        if let Some(out) = &bf16_out {
            assert_eq!(
                self.layout,
                Layout::Nhwc,
                "{}: a bf16 input gradient is NHWC",
                self.weight.name
            );
            assert_eq!(
                out.len(),
                grad_output.len(),
                "{}: bf16 input gradient length",
                self.weight.name
            );
        }
        let c = self.weight.len();
        let n = grad_output.shape[0];
        let p = grad_output.shape[2] * grad_output.shape[3];
        self.grad_in.resize(&grad_output.shape);
        let threads = kernels::threads_for(grad_output.len()).min(n.max(1));
        let planes = n.div_ceil(threads) * c;
        let shares = (n * c).div_ceil(planes.max(1)).max(1);
        self.partial.clear();
        self.partial.resize(shares * 2 * c, 0.0);
        let (gammas, betas) = (&self.weight.value[..], &self.bias.value[..]);
        let nhwc = self.layout == Layout::Nhwc;
        let (elu, out_kept) = (self.elu, self.out_kept);
        self.grad_in.layout = self.layout;
        // Without a kept output, `y` is `xhat`: a stand-in of the same
        // length, which the recomputing ELU gradient does not read.
        let y = if out_kept {
            &self.out.data[..]
        } else {
            &self.xhat[..]
        };
        let (xhat, rstd, grad_in, partial) = (
            &self.xhat[..],
            &self.rstd[..],
            &mut self.grad_in.data[..],
            &mut self.partial[..],
        );
        let run = |g: &[f32],
                   y: &[f32],
                   xh: &[f32],
                   r: &[f32],
                   gi: &mut [f32],
                   o16: &mut [u16],
                   part: &mut [f32]| {
            let elu = match elu {
                None => EluGrad::None,
                Some(a) if out_kept => EluGrad::Output(y, a),
                Some(a) => EluGrad::Recompute(a),
            };
            kernels::dispatch(
                #[inline(always)]
                || {
                    if nhwc {
                        instance_backward_nhwc(g, elu, xh, r, gi, o16, part, p, gammas, betas)
                    } else {
                        instance_backward(g, elu, xh, r, gi, part, p, gammas, betas)
                    }
                },
            )
        };
        if shares == 1 {
            let o16 = bf16_out.as_deref_mut().unwrap_or_default();
            run(&grad_output.data, y, xhat, rstd, grad_in, o16, partial);
        } else {
            let len = planes * p;
            let parts = grad_output
                .data
                .par_chunks(len)
                .zip(y.par_chunks(len))
                .zip(xhat.par_chunks(len))
                .zip(rstd.par_chunks(planes))
                .zip(grad_in.par_chunks_mut(len))
                .zip(partial.par_chunks_mut(2 * c));
            match bf16_out {
                None => parts.for_each(|(((((g, y), xh), r), gi), part)| {
                    run(g, y, xh, r, gi, &mut [], part)
                }),
                Some(out) => parts.zip(out.par_chunks_mut(len)).for_each(
                    |((((((g, y), xh), r), gi), part), o16)| run(g, y, xh, r, gi, o16, part),
                ),
            }
        }
        for part in self.partial.chunks_exact(2 * c) {
            for ci in 0..c {
                self.weight.grad[ci] += part[ci];
                self.bias.grad[ci] += part[c + ci];
            }
        }
    }
}

impl Module for InstanceNorm2d {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        self.forward_with(input, None)
    }

    fn forward_elu(&mut self, input: &Tensor, alpha: f32) -> &Tensor {
        self.forward_with(input, Some(alpha))
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        self.backward_impl(grad_output, None);
        &self.grad_in
    }

    fn backward_into_bf16(&mut self, grad_output: &Tensor, out: &mut [u16]) {
        self.backward_impl(grad_output, Some(out));
    }

    fn infer(&mut self, input: &Tensor) -> &Tensor {
        if input.layout == Layout::Nhwc || crate::onednn::active().is_some() {
            let mut out = std::mem::take(&mut self.inferred);
            self.infer_batch(input, None, &mut out);
            self.inferred = out;
            return &self.inferred;
        }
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

    fn fuses_elu(&self) -> bool {
        true
    }

    fn infer_elu(&mut self, input: &Tensor, alpha: f32) -> &Tensor {
        let mut out = std::mem::take(&mut self.inferred);
        self.infer_batch(input, Some(alpha), &mut out);
        self.inferred = out;
        &self.inferred
    }

    fn elu_into_bf16(&mut self, input: &Tensor, alpha: f32, out: &mut [u16], train: bool) {
        if train {
            self.forward_bf16(input, alpha, out);
        } else {
            self.infer_bf16(input, alpha, out);
        }
    }

    fn sample_steps<'a>(&'a self, steps: &mut SampleSteps<'a>) -> bool {
        // On oneDNN its input may be NHWC: the batch path handles both.
        if crate::onednn::active().is_some() {
            return false;
        }
        steps.push(Step::InstanceNorm(self));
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

/// Layer normalisation over the last dimension with a learnt elementwise
/// scale and shift (PyTorch `LayerNorm(dim)`, eps 1e-5).
pub struct LayerNorm {
    /// Scale `[dim]`, initialised to 1.
    pub weight: Param,
    /// Shift `[dim]`, initialised to 0.
    pub bias: Param,
    xhat: Vec<f32>,
    rstd: Vec<f32>,
    out: Tensor,
    grad_in: Tensor,
    inferred: Tensor,
}

impl LayerNorm {
    /// Parameters are named `{name}.weight` and `{name}.bias`.
    pub fn new(name: impl Into<String>, dim: usize) -> Self {
        let name = name.into();
        LayerNorm {
            weight: Param::new(format!("{name}.weight"), [dim], vec![1.0; dim]),
            bias: Param::new(format!("{name}.bias"), [dim], vec![0.0; dim]),
            xhat: Vec::new(),
            rstd: Vec::new(),
            out: Tensor::default(),
            grad_in: Tensor::default(),
            inferred: Tensor::default(),
        }
    }

    fn check_input(&self, input: &Tensor) {
        assert_eq!(
            input.cols(),
            self.weight.len(),
            "{}: last dimension of {:?}",
            self.weight.name,
            input.shape
        );
    }
}

impl Module for LayerNorm {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        self.check_input(input);
        let d = self.weight.len();
        let rows = input.rows();
        self.xhat.resize(input.len(), 0.0);
        self.rstd.resize(rows, 0.0);
        self.out.resize(&input.shape);
        for r in 0..rows {
            let range = r * d..(r + 1) * d;
            self.rstd[r] = normalise(&input.data[range.clone()], &mut self.xhat[range.clone()]);
            for (((o, &x), &g), &b) in self.out.data[range.clone()]
                .iter_mut()
                .zip(&self.xhat[range])
                .zip(&self.weight.value)
                .zip(&self.bias.value)
            {
                *o = g * x + b;
            }
        }
        &self.out
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        assert_eq!(
            grad_output.shape, self.out.shape,
            "{}: grad_output shape",
            self.weight.name
        );
        let d = self.weight.len();
        self.grad_in.resize(&grad_output.shape);
        for r in 0..self.rstd.len() {
            let range = r * d..(r + 1) * d;
            let g = &grad_output.data[range.clone()];
            let xhat = &self.xhat[range.clone()];
            let mut s1 = 0.0f32;
            let mut s2 = 0.0f32;
            for i in 0..d {
                self.weight.grad[i] += g[i] * xhat[i];
                self.bias.grad[i] += g[i];
                let gh = g[i] * self.weight.value[i];
                s1 += gh;
                s2 += gh * xhat[i];
            }
            let (m1, m2) = (s1 / d as f32, s2 / d as f32);
            let rstd = self.rstd[r];
            let dst = &mut self.grad_in.data[range];
            for i in 0..d {
                dst[i] = rstd * (g[i] * self.weight.value[i] - m1 - xhat[i] * m2);
            }
        }
        &self.grad_in
    }

    fn infer(&mut self, input: &Tensor) -> &Tensor {
        self.check_input(input);
        let d = self.weight.len();
        self.inferred.resize(&input.shape);
        for (x, out) in input
            .data
            .chunks_exact(d)
            .zip(self.inferred.data.chunks_exact_mut(d))
        {
            normalise(x, out);
            for ((o, &g), &b) in out.iter_mut().zip(&self.weight.value).zip(&self.bias.value) {
                *o = g * *o + b;
            }
        }
        &self.inferred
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
