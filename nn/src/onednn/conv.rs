//! 3x3 convolutions (padding 1, a stride) on oneDNN: the primitives of one
//! layer at one input shape, made once and reused.

use super::ffi::{self, ConvDesc, MemoryDesc};
use super::{Mem, PixelWrite, Precision, Prim, Stage, api, arg, dt_of, md, md_equal, ok};

/// The shape of one convolution call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct ConvShape {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub o: usize,
    pub stride: usize,
    /// Whether the input is NHWC (else NCHW); the output always is NHWC.
    pub src_nhwc: bool,
}

impl ConvShape {
    fn out(&self) -> (usize, usize) {
        (
            (self.h - 1) / self.stride + 1,
            (self.w - 1) / self.stride + 1,
        )
    }

    /// Strides, left and right padding as oneDNN wants them: the right
    /// padding that gives this crate's output size `(h - 1) / s + 1`.
    fn geometry(&self) -> ([i64; 2], [i64; 2], [i64; 2]) {
        let (ho, wo) = self.out();
        let s = self.stride as i64;
        let right = |o: usize, i: usize| ((o as i64 - 1) * s + 3 - i as i64 - 1).max(0);
        ([s, s], [1, 1], [right(ho, self.h), right(wo, self.w)])
    }

    /// Elements of the input.
    pub fn src_len(&self) -> usize {
        self.n * self.c * self.h * self.w
    }

    /// Elements of the output.
    fn dst_len(&self) -> usize {
        let (ho, wo) = self.out();
        self.n * self.o * ho * wo
    }

    /// Panics unless the weight (`[o, c, 3, 3]`) and bias (`[o]`) slices
    /// have this shape's sizes: oneDNN reads and writes them through raw
    /// pointers, so a short slice would be read or written past its end.
    fn check_params(&self, what: &str, weight: usize, bias: usize) {
        assert_eq!(
            weight,
            self.o * self.c * 9,
            "oneDNN conv {what}: weight length for {self:?}"
        );
        assert_eq!(bias, self.o, "oneDNN conv {what}: bias length for {self:?}");
    }

    /// How pixels reach `prim`'s input through `stage`.
    fn pixel_write(&self, stage: &Stage, prim: &Prim) -> PixelWrite {
        if !self.src_nhwc {
            return PixelWrite::Convert;
        }
        stage.pixel_write(
            [self.n, self.c, self.h, self.w],
            &prim.md(ffi::QUERY_SRC_MD),
        )
    }

    fn user_mds(&self) -> [MemoryDesc; 4] {
        let (ho, wo) = self.out();
        [
            md(
                &[self.n, self.c, self.h, self.w],
                ffi::DT_F32,
                if self.src_nhwc {
                    ffi::TAG_ACDB
                } else {
                    ffi::TAG_ABCD
                },
            ),
            md(&[self.o, self.c, 3, 3], ffi::DT_F32, ffi::TAG_ABCD),
            md(&[self.o], ffi::DT_F32, ffi::TAG_A),
            md(&[self.n, self.o, ho, wo], ffi::DT_F32, ffi::TAG_ACDB),
        ]
    }

    /// Whether to ask for [`ConvShape::nhwc_mds`] first: in f32 (in bf16
    /// the AMX kernels chose plain NHWC by themselves, and their choice is
    /// left as it was measured).
    fn prefer_nhwc(&self, p: Precision) -> bool {
        self.src_nhwc && p == Precision::F32
    }

    /// The input and the output (or their gradients) in plain NHWC in
    /// `p`'s type: where oneDNN has a fast kernel on them, no reorder runs
    /// before or after the primitive (on AVX2 it would otherwise pick its
    /// blocked layouts, and the reorders into and out of them cost about
    /// as much as the convolutions).
    fn nhwc_mds(&self, p: Precision) -> (MemoryDesc, MemoryDesc) {
        let (ho, wo) = self.out();
        let dt = dt_of(p);
        (
            md(&[self.n, self.c, self.h, self.w], dt, ffi::TAG_ACDB),
            md(&[self.n, self.o, ho, wo], dt, ffi::TAG_ACDB),
        )
    }

    fn any_mds(&self, p: Precision) -> [MemoryDesc; 4] {
        let (ho, wo) = self.out();
        let dt = dt_of(p);
        [
            md(&[self.n, self.c, self.h, self.w], dt, ffi::TAG_ANY),
            md(&[self.o, self.c, 3, 3], dt, ffi::TAG_ANY),
            md(&[self.o], ffi::DT_F32, ffi::TAG_A),
            md(&[self.n, self.o, ho, wo], ffi::DT_F32, ffi::TAG_ACDB),
        ]
    }
}

/// A primitive oneDNN made with a fast (not its reference) kernel.
fn fast(prim: Option<Prim>) -> Option<Prim> {
    prim.filter(|prim| !prim.is_reference())
}

/// The forward primitive, its output NHWC f32 where oneDNN has a fast
/// kernel for that, else in the layout it picks (`any`, reordered to NHWC
/// after: in f32 the training forward has only a reference kernel for a
/// fixed NHWC output).
fn forward_prim(s: &ConvShape, p: Precision, prop: i32, label: &str) -> Prim {
    let [any_src, wei, bias, nhwc_dst] = s.any_mds(p);
    let (nhwc_src, _) = s.nhwc_mds(p);
    let (ho, wo) = s.out();
    let any_dst = md(&[s.n, s.o, ho, wo], ffi::DT_F32, ffi::TAG_ANY);
    let (strides, pl, pr) = s.geometry();
    let make = |src: &MemoryDesc, dst: &MemoryDesc| {
        let mut desc = ConvDesc([0; 5976]);
        // SAFETY: valid descriptors and 2-element geometry arrays.
        ok(
            unsafe {
                (api().api.dnnl_convolution_forward_desc_init)(
                    &mut desc,
                    prop,
                    ffi::CONVOLUTION_DIRECT,
                    src,
                    &wei,
                    &bias,
                    dst,
                    strides.as_ptr(),
                    pl.as_ptr(),
                    pr.as_ptr(),
                )
            },
            "dnnl_convolution_forward_desc_init",
        );
        Prim::from_desc(&desc as *const _ as *const _, None, "")
    };
    // Plain NHWC in and out, else NHWC out from the input layout oneDNN
    // picks, else both its own; the first with a fast kernel.
    let prim = s
        .prefer_nhwc(p)
        .then(|| fast(make(&nhwc_src, &nhwc_dst)))
        .flatten()
        .or_else(|| fast(make(&any_src, &nhwc_dst)))
        .or_else(|| make(&any_src, &any_dst))
        .unwrap_or_else(|| panic!("oneDNN has no convolution for {s:?} in {}", p.name()));
    prim.record(label);
    prim
}

/// A convolution's input: f32 in the shape's layout, 8-bit pixels (NHWC,
/// read as `x / 255`), or bf16 already written into the primitive's input
/// buffer ([`ConvInfer::staged_src`]).
#[derive(Clone, Copy)]
pub(crate) enum ConvSrc<'a> {
    F32(&'a [f32]),
    Pixels(&'a [u8]),
    Staged,
}

/// Inference: a forward primitive with its input, weight and output stages.
pub(crate) struct ConvInfer {
    pub shape: ConvShape,
    precision: Precision,
    fwd: Prim,
    src: Stage,
    wei: Stage,
    bias: Mem,
    dst: Stage,
    /// How pixels reach the primitive's input.
    pixel_write: PixelWrite,
    /// Their f32 copy where they cannot be written straight in.
    pixel_scratch: Vec<f32>,
}

impl ConvInfer {
    pub fn new(shape: ConvShape, precision: Precision) -> Self {
        let label = format!("conv fwd inference {}", precision.name());
        let fwd = forward_prim(&shape, precision, ffi::FORWARD_INFERENCE, &label);
        let [u_src, u_wei, u_bias, u_dst] = shape.user_mds();
        let src = Stage::input(&u_src, &fwd.md(ffi::QUERY_SRC_MD), false);
        ConvInfer {
            pixel_write: shape.pixel_write(&src, &fwd),
            pixel_scratch: Vec::new(),
            src,
            wei: Stage::input(&u_wei, &fwd.md(ffi::QUERY_WEIGHTS_MD), false),
            bias: Mem::user(&u_bias),
            dst: Stage::output(&fwd.md(ffi::QUERY_DST_MD), &u_dst),
            fwd,
            shape,
            precision,
        }
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The primitive's input buffer, when it is bf16 in plain NHWC (the
    /// layout pixels are written in, [`PixelWrite::Bf16`]): the layer
    /// before may write its output there and run with [`ConvSrc::Staged`].
    pub fn staged_src(&mut self) -> Option<&mut [u16]> {
        if self.pixel_write != PixelWrite::Bf16 {
            return None;
        }
        let (m, _) = self.src.inner.as_ref()?;
        // SAFETY: `PixelWrite::Bf16` means the buffer is exactly one bf16
        // per input element (checked when the plan was made); the plan owns
        // it, and the slice borrows the plan mutably.
        Some(unsafe {
            std::slice::from_raw_parts_mut(m.handle() as *mut u16, self.shape.src_len())
        })
    }

    /// A closure that runs the primitive alone on library-owned buffers of
    /// its own layouts (for the roof measurement: no conversions).
    pub fn prepared(&self) -> impl Fn() + '_ {
        let s = Mem::alloc(&self.fwd.md(ffi::QUERY_SRC_MD));
        let w = Mem::alloc(&self.fwd.md(ffi::QUERY_WEIGHTS_MD));
        let b = Mem::alloc(&md(&[self.shape.o], ffi::DT_F32, ffi::TAG_A));
        let d = Mem::alloc(&self.fwd.md(ffi::QUERY_DST_MD));
        // The closure owns the buffers (a field-only capture would drop them).
        let buffers = [s, w, b, d];
        move || {
            let [s, w, b, d] = &buffers;
            self.fwd.run(&[
                arg(ffi::ARG_SRC, s.0),
                arg(ffi::ARG_WEIGHTS, w.0),
                arg(ffi::ARG_BIAS, b.0),
                arg(ffi::ARG_DST, d.0),
            ])
        }
    }

    /// `out = conv(x)`; every slice has the shape's size (checked: the
    /// library reads and writes them through raw pointers).
    pub fn run(&mut self, x: ConvSrc<'_>, weight: &[f32], bias: &[f32], out: &mut [f32]) {
        self.shape.check_params("forward", weight.len(), bias.len());
        assert_eq!(
            out.len(),
            self.shape.dst_len(),
            "oneDNN conv forward: output length for {:?}",
            self.shape
        );
        let s = match x {
            ConvSrc::F32(x) => {
                assert_eq!(
                    x.len(),
                    self.shape.src_len(),
                    "oneDNN conv forward: input length for {:?}",
                    self.shape
                );
                self.src.load(x.as_ptr())
            }
            ConvSrc::Pixels(p) => {
                assert!(self.shape.src_nhwc, "pixels are NHWC");
                assert_eq!(
                    p.len(),
                    self.shape.src_len(),
                    "pixels: one byte per input element"
                );
                self.src
                    .load_pixels(p, self.pixel_write, &mut self.pixel_scratch)
            }
            ConvSrc::Staged => {
                assert_eq!(
                    self.pixel_write,
                    PixelWrite::Bf16,
                    "a staged input needs a bf16 NHWC primitive input"
                );
                super::count_staged();
                self.src.kept().0
            }
        };
        let w = self.wei.load(weight.as_ptr());
        self.bias.point(bias.as_ptr());
        let d = self.dst.target(out.as_mut_ptr());
        self.fwd.run(&[
            arg(ffi::ARG_SRC, s),
            arg(ffi::ARG_WEIGHTS, w),
            arg(ffi::ARG_BIAS, self.bias.0),
            arg(ffi::ARG_DST, d),
        ]);
        self.dst.store();
    }
}

/// Training: forward (keeping its converted input), backward-data (unless
/// the layer needs no input gradient) and backward-weights.
pub(crate) struct ConvTrain {
    pub shape: ConvShape,
    precision: Precision,
    fwd: ConvInfer,
    /// Backward-data: the primitive, weights, output gradient, input gradient.
    data: Option<(Prim, Stage, Stage, Stage)>,
    weights: Prim,
    /// The forward's kept input in backward-weights' layout, when that differs.
    bw_src: Option<Stage>,
    /// The output gradient for backward-weights (None: the same memory as
    /// backward-data's).
    bw_diff_dst: Option<Stage>,
    diff_weights: Stage,
    diff_bias: Mem,
    /// Whether the backward passes read the output gradient from one
    /// buffer of bf16 in plain NHWC, which the layer after may write
    /// straight into ([`ConvTrain::staged_diff_dst`]).
    staged_ddst: bool,
}

impl ConvTrain {
    pub fn new(shape: ConvShape, precision: Precision, input_grad: bool) -> Self {
        let p = precision.name();
        let fwd_prim = forward_prim(
            &shape,
            precision,
            ffi::FORWARD_TRAINING,
            &format!("conv fwd {p}"),
        );
        let [u_src, u_wei, u_bias, u_dst] = shape.user_mds();
        let [a_src, a_wei, ..] = shape.any_mds(precision);
        let f32_any = shape.any_mds(Precision::F32);
        let (strides, pl, pr) = shape.geometry();
        let src = Stage::input(&u_src, &fwd_prim.md(ffi::QUERY_SRC_MD), true);
        let fwd = ConvInfer {
            pixel_write: shape.pixel_write(&src, &fwd_prim),
            pixel_scratch: Vec::new(),
            src,
            wei: Stage::input(&u_wei, &fwd_prim.md(ffi::QUERY_WEIGHTS_MD), false),
            bias: Mem::user(&u_bias),
            dst: Stage::output(&fwd_prim.md(ffi::QUERY_DST_MD), &u_dst),
            fwd: fwd_prim,
            shape,
            precision,
        };
        // diff_dst comes in our precision's type for both backward passes.
        let (ho, wo) = shape.out();
        let a_ddst = md(&[shape.n, shape.o, ho, wo], dt_of(precision), ffi::TAG_ANY);
        let (nhwc_src, nhwc_ddst) = shape.nhwc_mds(precision);
        let data = input_grad.then(|| {
            // The input gradient in our layout where a fast kernel writes
            // it, from the output gradient in plain NHWC where one reads
            // it; else from the layout oneDNN picks; else both its own
            // (reordered before and after).
            let make = |diff_src: &MemoryDesc, diff_dst: &MemoryDesc| {
                let mut desc = ConvDesc([0; 5976]);
                // SAFETY: valid descriptors and geometry arrays.
                ok(
                    unsafe {
                        (api().api.dnnl_convolution_backward_data_desc_init)(
                            &mut desc,
                            ffi::CONVOLUTION_DIRECT,
                            diff_src,
                            &a_wei,
                            diff_dst,
                            strides.as_ptr(),
                            pl.as_ptr(),
                            pr.as_ptr(),
                        )
                    },
                    "dnnl_convolution_backward_data_desc_init",
                );
                Prim::from_desc(&desc as *const _ as *const _, Some(&fwd.fwd), "")
            };
            let prim = shape
                .prefer_nhwc(precision)
                .then(|| fast(make(&u_src, &nhwc_ddst)))
                .flatten()
                .or_else(|| fast(make(&u_src, &a_ddst)))
                .or_else(|| make(&f32_any[0], &a_ddst))
                .unwrap_or_else(|| panic!("oneDNN has no backward-data convolution for {shape:?}"));
            prim.record(&format!("conv bwd-data {p}"));
            let wei = Stage::input(&u_wei, &prim.md(ffi::QUERY_WEIGHTS_MD), false);
            let ddst = Stage::input(&u_dst, &prim.md(ffi::QUERY_DIFF_DST_MD), false);
            let dsrc = Stage::output(&prim.md(ffi::QUERY_DIFF_SRC_MD), &u_src);
            (prim, wei, ddst, dsrc)
        });
        // The forward's input and the output gradient in plain NHWC where
        // a fast kernel reads them, else in the layouts oneDNN picks.
        let make = |src: &MemoryDesc, diff_dst: &MemoryDesc| {
            let mut desc = ConvDesc([0; 5976]);
            // SAFETY: valid descriptors and geometry arrays.
            ok(
                unsafe {
                    (api().api.dnnl_convolution_backward_weights_desc_init)(
                        &mut desc,
                        ffi::CONVOLUTION_DIRECT,
                        src,
                        &f32_any[1],
                        &f32_any[2],
                        diff_dst,
                        strides.as_ptr(),
                        pl.as_ptr(),
                        pr.as_ptr(),
                    )
                },
                "dnnl_convolution_backward_weights_desc_init",
            );
            Prim::from_desc(&desc as *const _ as *const _, Some(&fwd.fwd), "")
        };
        let weights = shape
            .prefer_nhwc(precision)
            .then(|| fast(make(&nhwc_src, &nhwc_ddst)))
            .flatten()
            .or_else(|| make(&a_src, &a_ddst))
            .unwrap_or_else(|| panic!("oneDNN has no backward-weights convolution for {shape:?}"));
        weights.record(&format!("conv bwd-weights {p}"));
        let fwd_src = fwd.fwd.md(ffi::QUERY_SRC_MD);
        let bw_src_md = weights.md(ffi::QUERY_SRC_MD);
        let bw_src =
            (!md_equal(&fwd_src, &bw_src_md)).then(|| Stage::input(&fwd_src, &bw_src_md, false));
        let bw_ddst_md = weights.md(ffi::QUERY_DIFF_DST_MD);
        let shares_ddst = data
            .as_ref()
            .is_some_and(|(prim, ..)| md_equal(&prim.md(ffi::QUERY_DIFF_DST_MD), &bw_ddst_md));
        let bw_diff_dst = (!shares_ddst).then(|| Stage::input(&u_dst, &bw_ddst_md, false));
        let plain_bf16 = md(&[shape.n, shape.o, ho, wo], ffi::DT_BF16, ffi::TAG_ACDB);
        // One buffer serves both passes: backward-data's, shared with
        // backward-weights, or backward-weights' alone.
        let staged_ddst = match (&data, &bw_diff_dst) {
            (Some((prim, _, ddst, _)), None) => {
                ddst.inner.is_some() && md_equal(&prim.md(ffi::QUERY_DIFF_DST_MD), &plain_bf16)
            }
            (None, Some(stage)) => stage.inner.is_some() && md_equal(&bw_ddst_md, &plain_bf16),
            _ => false,
        };
        let diff_weights = Stage::output(&weights.md(ffi::QUERY_DIFF_WEIGHTS_MD), &u_wei);
        ConvTrain {
            shape,
            precision,
            fwd,
            data,
            weights,
            bw_src,
            bw_diff_dst,
            diff_weights,
            diff_bias: Mem::user(&u_bias),
            staged_ddst,
        }
    }

    /// The buffer the backward passes read the output gradient from, when
    /// it is one buffer of bf16 in plain NHWC: the layer after may write
    /// the gradient there and call [`ConvTrain::backward`] with `None`.
    pub fn staged_diff_dst(&mut self) -> Option<&mut [u16]> {
        if !self.staged_ddst {
            return None;
        }
        let stage = match (&self.data, &self.bw_diff_dst) {
            (Some((_, _, ddst, _)), None) => ddst,
            (None, Some(stage)) => stage,
            _ => unreachable!("staged_ddst is set for these two cases only"),
        };
        let (m, _) = stage.inner.as_ref()?;
        let (ho, wo) = self.shape.out();
        let len = self.shape.n * self.shape.o * ho * wo;
        // SAFETY: `staged_ddst` means the buffer is plain NHWC bf16 of the
        // output's shape, one bf16 per element; the plan owns it and the
        // slice borrows the plan mutably.
        Some(unsafe { std::slice::from_raw_parts_mut(m.handle() as *mut u16, len) })
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// See [`ConvInfer::staged_src`]: the forward's input buffer, which
    /// backward-weights reads too.
    pub fn staged_src(&mut self) -> Option<&mut [u16]> {
        self.fwd.staged_src()
    }

    /// The forward pass; its converted input is kept for [`ConvTrain::backward`].
    pub fn forward(&mut self, x: ConvSrc<'_>, weight: &[f32], bias: &[f32], out: &mut [f32]) {
        self.fwd.run(x, weight, bias, out);
    }

    /// The backward pass of the last forward: `grad_in` (when backward-data
    /// exists) is overwritten, `weight_grad` and `bias_grad` (scratch of the
    /// parameters' sizes) are overwritten with this call's gradients.
    /// `grad_out` None: the output gradient is already in
    /// [`ConvTrain::staged_diff_dst`]'s buffer.
    pub fn backward(
        &self,
        grad_out: Option<&[f32]>,
        weight: &[f32],
        grad_in: &mut [f32],
        weight_grad: &mut [f32],
        bias_grad: &mut [f32],
    ) {
        assert!(
            grad_out.is_some() || self.staged_ddst,
            "a staged output gradient needs a staged buffer"
        );
        // The library reads and writes these through raw pointers.
        let shape = &self.shape;
        shape.check_params("backward", weight.len(), bias_grad.len());
        assert_eq!(
            weight_grad.len(),
            weight.len(),
            "oneDNN conv backward: weight gradient length for {shape:?}"
        );
        if let Some(g) = grad_out {
            assert_eq!(
                g.len(),
                shape.dst_len(),
                "oneDNN conv backward: output gradient length for {shape:?}"
            );
        }
        if self.data.is_some() {
            assert_eq!(
                grad_in.len(),
                shape.src_len(),
                "oneDNN conv backward: input gradient length for {shape:?}"
            );
        }
        if grad_out.is_none() {
            super::count_staged();
        }
        let load = |stage: &Stage| match grad_out {
            Some(g) => stage.load(g.as_ptr()),
            None => stage.kept().0,
        };
        let mut ddst_mem = None;
        if let Some((prim, wei, ddst, dsrc)) = &self.data {
            let w = wei.load(weight.as_ptr());
            let dd = load(ddst);
            ddst_mem = Some(dd);
            let ds = dsrc.target(grad_in.as_mut_ptr());
            prim.run(&[
                arg(ffi::ARG_DIFF_DST, dd),
                arg(ffi::ARG_WEIGHTS, w),
                arg(ffi::ARG_DIFF_SRC, ds),
            ]);
            dsrc.store();
        }
        let src = match &self.bw_src {
            Some(stage) => stage.load_from(self.fwd.src.kept()),
            None => self.fwd.src.kept().0,
        };
        let dd = match (&self.bw_diff_dst, ddst_mem) {
            (Some(stage), _) => load(stage),
            (None, Some(m)) => m,
            (None, None) => unreachable!("backward-weights shares a missing backward-data input"),
        };
        let dw = self.diff_weights.target(weight_grad.as_mut_ptr());
        self.diff_bias.point(bias_grad.as_ptr());
        self.weights.run(&[
            arg(ffi::ARG_SRC, src),
            arg(ffi::ARG_DIFF_DST, dd),
            arg(ffi::ARG_DIFF_WEIGHTS, dw),
            arg(ffi::ARG_DIFF_BIAS, self.diff_bias.0),
        ]);
        self.diff_weights.store();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape() -> ConvShape {
        super::super::ctx().expect("libdnnl.so.2 loads (launch/setup.sh installs it)");
        ConvShape {
            n: 2,
            c: 3,
            h: 8,
            w: 8,
            o: 4,
            stride: 2,
            src_nhwc: true,
        }
    }

    #[test]
    #[should_panic(expected = "forward: output length")]
    fn a_short_output_is_refused_before_the_library_writes_past_it() {
        let s = shape();
        let mut conv = ConvInfer::new(s, Precision::F32);
        let x = vec![1.0; s.src_len()];
        let mut out = vec![0.0; s.dst_len() - 1];
        conv.run(ConvSrc::F32(&x), &W, &[0.0; 4], &mut out);
    }

    /// A training plan of shape `s` after a forward of all-ones input with
    /// weights `W` (0.1 each) and bias 0.5, and that forward's output.
    fn after_forward(s: ConvShape) -> (ConvTrain, Vec<f32>) {
        let mut conv = ConvTrain::new(s, Precision::F32, true);
        let mut out = vec![0.0; s.dst_len()];
        conv.forward(
            ConvSrc::F32(&vec![1.0; s.src_len()]),
            &W,
            &[0.5; 4],
            &mut out,
        );
        (conv, out)
    }

    const W: [f32; 108] = [0.1; 108];

    #[test]
    #[should_panic(expected = "backward: weight gradient length")]
    fn a_short_weight_gradient_is_refused() {
        let s = shape();
        let (conv, out) = after_forward(s);
        let mut grad_in = vec![0.0; s.src_len()];
        conv.backward(Some(&out), &W, &mut grad_in, &mut [0.0; 107], &mut [0.0; 4]);
    }

    #[test]
    fn buffers_of_the_shapes_sizes_run() {
        let s = shape();
        let (conv, out) = after_forward(s);
        // The centre output pixel (1, 1) of sample 0, channel 0 (NHWC) sees
        // all 27 inputs of its 3x3 window: 27 * 0.1 + 0.5.
        let (ho, wo) = (4, 4);
        let at = (wo + 1) * 4;
        assert!((out[at] - 3.2).abs() < 1e-5, "{}", out[at]);
        assert_eq!(out.len(), 2 * 4 * ho * wo);
        let mut grad_in = vec![0.0; s.src_len()];
        let (mut dw, mut db) = ([0.0; 108], [0.0; 4]);
        conv.backward(
            Some(&vec![1.0; s.dst_len()]),
            &W,
            &mut grad_in,
            &mut dw,
            &mut db,
        );
        // Each bias gradient sums the 2 * 16 output gradients of its channel.
        assert!(db.iter().all(|&g| (g - 32.0).abs() < 1e-4), "{db:?}");
        // With padding 1, a tap in the kernel's first row (column) reads the
        // padding for output row (column) 0: it sees 3 of the 4 rows
        // (columns), the other taps all 4. So each weight gradient, a sum of
        // ones over the 2 samples' outputs its tap reads, is 2 * 3 * 3,
        // 2 * 3 * 4 or 2 * 4 * 4, whatever the layout, and they total
        // 4 outputs * 3 inputs * 2 * (3 + 4 + 4)^2.
        assert!(
            dw.iter()
                .all(|&g| [18.0, 24.0, 32.0].iter().any(|&e| (g - e).abs() < 1e-4)),
            "{dw:?}"
        );
        assert!((dw.iter().sum::<f32>() - 2904.0).abs() < 1e-2);
        // Every (output, tap) pair that reads an input gives it 0.1: the
        // input gradients total 0.1 times the weight gradients' total.
        assert!((grad_in.iter().sum::<f32>() - 290.4).abs() < 1e-2);
    }
}
