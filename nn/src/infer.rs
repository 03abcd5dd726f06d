//! Inference without caches: [`crate::Module::infer`].
//!
//! The convolutional part of a network (convolutions, instance norms,
//! elementwise activations, residual units, flatten) has an output per
//! sample that depends on that sample only. [`Sequential`](crate::Sequential)
//! compiles such a run of modules into a list of [`Step`]s once per call and
//! runs it depth-first: each thread takes a contiguous share of the batch
//! and carries one sample at a time through every layer of the run, in
//! three per-thread buffers that stay in the cache, with no
//! synchronisation between layers. An instance norm followed by an ELU is
//! one pass over the data, normalised in place; a residual sum is added in
//! place; nothing is kept for a backward pass.
//!
//! Every step performs the same floating-point operations, in the same
//! order, as the module's `forward`, so `infer` gives bit-identical
//! outputs (the tests check it).

use crate::layers::{Conv2d, InstanceNorm2d};
use crate::{Tensor, kernels};
use rayon::prelude::*;

/// One per-sample operation of a compiled run.
#[derive(Clone, Copy)]
pub(crate) enum Step<'a> {
    Conv(&'a Conv2d),
    InstanceNorm(&'a InstanceNorm2d),
    Elu(f32),
    Tanh,
    Sigmoid,
    /// Remember the current activation for a residual sum.
    SkipBegin,
    /// Add the remembered activation to the current one.
    SkipEnd,
    /// `[C, H, W]` to `[C*H*W]`: a change of shape only.
    Flatten,
}

/// The per-sample program a module contributes to a compiled run (see
/// [`crate::Module::sample_steps`]). Opaque: only this crate's layers fill it.
pub struct SampleSteps<'a> {
    steps: Vec<Step<'a>>,
    dry: bool,
}

impl<'a> SampleSteps<'a> {
    /// Records nothing: asks only whether a module has a program.
    pub(crate) fn probe() -> Self {
        SampleSteps {
            steps: Vec::new(),
            dry: true,
        }
    }

    pub(crate) fn push(&mut self, step: Step<'a>) {
        if !self.dry {
            self.steps.push(step);
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.steps.len()
    }

    pub(crate) fn truncate(&mut self, len: usize) {
        self.steps.truncate(len);
    }

    /// Whether the steps do spatial work (a run of activations alone is
    /// left to the modules' own batch `infer`).
    fn is_spatial(&self) -> bool {
        self.steps
            .iter()
            .any(|s| matches!(s, Step::Conv(_) | Step::InstanceNorm(_)))
    }
}

/// Per-thread working memory of a run.
#[derive(Default)]
struct ThreadScratch {
    /// Activations (current, next, and one per open residual).
    bufs: Vec<Vec<f32>>,
    /// A convolution's im2col matrix.
    cols: Vec<f32>,
    /// The activations open residual units will add back.
    skips: Vec<Src>,
}

/// Where the current activation of a sample lies.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Src {
    /// The caller's input sample.
    Input,
    /// `bufs[i]`.
    Buf(usize),
}

/// The shape of one sample as it flows through a run.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Shape {
    Image { c: usize, h: usize, w: usize },
    Flat(usize),
}

impl Shape {
    fn len(&self) -> usize {
        match *self {
            Shape::Image { c, h, w } => c * h * w,
            Shape::Flat(d) => d,
        }
    }
}

/// Runs compiled programs; owns the per-thread scratch and keeps the step
/// list's allocation between calls.
#[derive(Default)]
pub(crate) struct Runner {
    scratch: Vec<ThreadScratch>,
    /// An empty list whose allocation the next call reuses.
    spare: Vec<Step<'static>>,
}

impl Runner {
    /// An empty step list (reusing the spare allocation).
    pub(crate) fn steps<'a>(&mut self) -> SampleSteps<'a> {
        // Vec<Step<'static>> is a Vec<Step<'a>> (covariance): no copy.
        let steps: Vec<Step<'a>> = std::mem::take(&mut self.spare);
        SampleSteps { steps, dry: false }
    }

    /// Gives a step list's allocation back for the next call.
    pub(crate) fn recycle(&mut self, mut steps: SampleSteps<'_>) {
        steps.steps.clear();
        // In-place collection of an empty vector of a same-layout type
        // keeps its allocation.
        self.spare = steps.steps.into_iter().map(|_| unreachable!()).collect();
    }

    /// Runs one layer's own program on `input` into `out` (a layer's
    /// `infer` when it is not inside a [`crate::Sequential`]).
    pub(crate) fn run_module(
        &mut self,
        module: &dyn crate::Module,
        input: &Tensor,
        out: &mut Tensor,
    ) {
        let mut steps = self.steps();
        let has_program = module.sample_steps(&mut steps);
        assert!(
            has_program,
            "run_module: the module has no per-sample program"
        );
        self.run(&steps, input, out);
        self.recycle(steps);
    }

    /// Whether `steps` is worth running as a program (see [`SampleSteps::is_spatial`]).
    pub(crate) fn worth_running(steps: &SampleSteps<'_>) -> bool {
        steps.is_spatial()
    }

    /// Runs `steps` on every sample of `input` (`[N, ...]`) into `out`.
    pub(crate) fn run(&mut self, steps: &SampleSteps<'_>, input: &Tensor, out: &mut Tensor) {
        let steps = &steps.steps[..];
        let Some((&n, sample_dims)) = input.shape.split_first() else {
            panic!("infer: 0-D input");
        };
        let in_shape = match *sample_dims {
            [c, h, w] => Shape::Image { c, h, w },
            [d] => Shape::Flat(d),
            _ => panic!(
                "infer: expected [N, C, H, W] or [N, D] input, got {:?}",
                input.shape
            ),
        };
        let (out_shape, depth, macs) = plan(steps, in_shape);
        crate::count_flops(n * macs);
        match out_shape {
            Shape::Image { c, h, w } => out.resize(&[n, c, h, w]),
            Shape::Flat(d) => out.resize(&[n, d]),
        }
        out.layout = crate::Layout::Nchw;
        let (in_len, out_len) = (in_shape.len(), out_shape.len());
        if n == 0 {
            return;
        }
        let threads = crate::threads().min(n).max(1);
        let per = n.div_ceil(threads);
        let threads = n.div_ceil(per);
        if self.scratch.len() < threads {
            self.scratch.resize_with(threads, ThreadScratch::default);
        }
        for s in &mut self.scratch[..threads] {
            if s.bufs.len() < depth + 2 {
                s.bufs.resize_with(depth + 2, Vec::new);
            }
        }
        let x = &input.data[..];
        let share = |s: &mut ThreadScratch, first: usize, dst: &mut [f32]| {
            for (i, y) in dst.chunks_exact_mut(out_len).enumerate() {
                let sample = first + i;
                run_sample(steps, &x[sample * in_len..][..in_len], in_shape, y, s);
            }
        };
        if threads == 1 {
            share(&mut self.scratch[0], 0, &mut out.data);
        } else {
            self.scratch[..threads]
                .par_iter_mut()
                .zip(out.data.par_chunks_mut(per * out_len))
                .enumerate()
                .for_each(|(t, (s, dst))| share(s, t * per, dst));
        }
    }
}

/// Checks the program against the input shape; returns the output shape,
/// the deepest residual nesting and the convolutions' multiply-adds per sample.
fn plan(steps: &[Step<'_>], mut shape: Shape) -> (Shape, usize, usize) {
    let (mut depth, mut max_depth, mut macs) = (0usize, 0usize, 0usize);
    for step in steps {
        match *step {
            Step::Conv(conv) => {
                let Shape::Image { c, h, w } = shape else {
                    panic!("{}: Conv2d expects NCHW input", conv.weight.name);
                };
                assert_eq!(
                    c,
                    conv.in_channels(),
                    "{}: input has {c} channels, expected {}",
                    conv.weight.name,
                    conv.in_channels()
                );
                let (ho, wo) = conv.output_size(h, w);
                macs += conv.out_channels() * ho * wo * c * 9;
                shape = Shape::Image {
                    c: conv.out_channels(),
                    h: ho,
                    w: wo,
                };
            }
            Step::InstanceNorm(norm) => {
                let Shape::Image { c, .. } = shape else {
                    panic!("{}: InstanceNorm2d expects NCHW input", norm.weight.name);
                };
                assert_eq!(c, norm.weight.len(), "{}: channel count", norm.weight.name);
            }
            Step::Elu(_) | Step::Tanh | Step::Sigmoid => {}
            Step::SkipBegin => {
                depth += 1;
                max_depth = max_depth.max(depth);
            }
            Step::SkipEnd => depth -= 1,
            Step::Flatten => shape = Shape::Flat(shape.len()),
        }
    }
    (shape, max_depth, macs)
}

/// The first buffer neither `cur` nor an open residual holds.
fn free_buffer(bufs: usize, cur: Src, skips: &[Src]) -> usize {
    (0..bufs)
        .find(|&i| cur != Src::Buf(i) && !skips.contains(&Src::Buf(i)))
        .expect("infer: a buffer per open residual")
}

/// `(bufs[src] or the input, &mut bufs[dst])` for `src != dst`.
fn read_write<'b>(
    bufs: &'b mut [Vec<f32>],
    x: &'b [f32],
    src: Src,
    dst: usize,
) -> (&'b [f32], &'b mut Vec<f32>) {
    match src {
        Src::Input => (x, &mut bufs[dst]),
        Src::Buf(i) => {
            assert_ne!(i, dst);
            if i < dst {
                let (lo, hi) = bufs.split_at_mut(dst);
                (&lo[i], &mut hi[0])
            } else {
                let (lo, hi) = bufs.split_at_mut(i);
                (&hi[0], &mut lo[dst])
            }
        }
    }
}

/// Makes the current activation a buffer the next step may overwrite in
/// place (copying the input, or a buffer an open residual still needs).
fn writable(s: &mut ThreadScratch, x: &[f32], cur: Src, len: usize) -> usize {
    match cur {
        Src::Buf(i) if !s.skips.contains(&cur) => i,
        _ => {
            let dst = free_buffer(s.bufs.len(), cur, &s.skips);
            let (src, out) = read_write(&mut s.bufs, x, cur, dst);
            grow(out, len);
            out[..len].copy_from_slice(&src[..len]);
            dst
        }
    }
}

/// Carries one sample through `steps` into `y`.
fn run_sample(
    steps: &[Step<'_>],
    x: &[f32],
    mut shape: Shape,
    y: &mut [f32],
    s: &mut ThreadScratch,
) {
    let mut cur = Src::Input;
    s.skips.clear();
    let mut i = 0;
    while i < steps.len() {
        match steps[i] {
            Step::Conv(conv) => {
                let Shape::Image { h, w, .. } = shape else {
                    unreachable!("checked by plan")
                };
                let dst = free_buffer(s.bufs.len(), cur, &s.skips);
                let (src, out) = read_write(&mut s.bufs, x, cur, dst);
                let (ho, wo) = conv.output_size(h, w);
                let len = conv.out_channels() * ho * wo;
                grow(out, len);
                conv.forward_sample(&src[..shape.len()], h, w, &mut out[..len], &mut s.cols);
                shape = Shape::Image {
                    c: conv.out_channels(),
                    h: ho,
                    w: wo,
                };
                cur = Src::Buf(dst);
            }
            Step::InstanceNorm(norm) => {
                let len = shape.len();
                let Shape::Image { h, w, .. } = shape else {
                    unreachable!("checked by plan")
                };
                let b = writable(s, x, cur, len);
                // An ELU right after is applied in the same pass.
                let elu = match steps.get(i + 1) {
                    Some(&Step::Elu(alpha)) => {
                        i += 1;
                        Some(alpha)
                    }
                    _ => None,
                };
                norm.infer_sample(&mut s.bufs[b][..len], h * w, elu);
                cur = Src::Buf(b);
            }
            Step::Elu(alpha) => {
                let b = writable(s, x, cur, shape.len());
                map_in_place(&mut s.bufs[b][..shape.len()], |v| kernels::elu(v, alpha));
                cur = Src::Buf(b);
            }
            Step::Tanh => {
                let b = writable(s, x, cur, shape.len());
                map_in_place(&mut s.bufs[b][..shape.len()], f32::tanh);
                cur = Src::Buf(b);
            }
            Step::Sigmoid => {
                let b = writable(s, x, cur, shape.len());
                map_in_place(&mut s.bufs[b][..shape.len()], kernels::sigmoid);
                cur = Src::Buf(b);
            }
            Step::SkipBegin => s.skips.push(cur),
            Step::SkipEnd => {
                let skip = s.skips.pop().expect("checked by plan");
                let len = shape.len();
                let b = writable(s, x, cur, len);
                let (from, to) = if skip == Src::Buf(b) {
                    unreachable!("writable never returns an open residual's buffer")
                } else {
                    read_write(&mut s.bufs, x, skip, b)
                };
                // forward computes skip + inner; addition commutes exactly.
                add_in_place(&mut to[..len], &from[..len]);
                cur = Src::Buf(b);
            }
            Step::Flatten => shape = Shape::Flat(shape.len()),
        }
        i += 1;
    }
    let len = shape.len();
    match cur {
        Src::Input => y.copy_from_slice(&x[..len]),
        Src::Buf(b) => y.copy_from_slice(&s.bufs[b][..len]),
    }
}

/// Lengthens `buf` to at least `len` (buffers serve layers of every size
/// and never shrink, so steady state writes no zeros).
#[inline]
fn grow(buf: &mut Vec<f32>, len: usize) {
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
}

#[inline]
fn map_in_place(v: &mut [f32], f: impl Fn(f32) -> f32) {
    kernels::dispatch(
        #[inline(always)]
        || {
            for x in v.iter_mut() {
                *x = f(*x);
            }
        },
    )
}

#[inline]
fn add_in_place(dst: &mut [f32], src: &[f32]) {
    kernels::dispatch(
        #[inline(always)]
        || {
            for (d, &s) in dst.iter_mut().zip(src) {
                *d += s;
            }
        },
    )
}
