//! A linear layer's three products on oneDNN matmul: `y = x W^T + b`,
//! `dW = gy^T x`, `dx = gy W`, at one row count.

use super::ffi::{self, MatmulDesc, MemoryDesc};
use super::{Mem, Precision, Prim, Stage, api, arg, dt_of, md, ok};

/// Multiply-adds of a product below which a linear layer stays on faer
/// (the conversions and calls cost more than the product saves).
pub(crate) const MIN_MACS: usize = 1 << 21;

pub(super) fn matmul(
    src: &MemoryDesc,
    wei: &MemoryDesc,
    bias: Option<&MemoryDesc>,
    dst: &MemoryDesc,
    label: &str,
) -> Prim {
    let mut desc = MatmulDesc([0; 2800]);
    // SAFETY: initialised descriptors (a null bias is "none").
    ok(
        unsafe {
            (api().api.dnnl_matmul_desc_init)(
                &mut desc,
                src,
                wei,
                bias.map_or(std::ptr::null(), |b| b as *const _),
                dst,
            )
        },
        "dnnl_matmul_desc_init",
    );
    Prim::from_desc(&desc as *const _ as *const _, None, label)
        .unwrap_or_else(|| panic!("oneDNN has no matmul for {label}"))
}

/// The primitives of one linear layer at one row count.
pub(crate) struct LinearPlan {
    pub rows: usize,
    pub precision: Precision,
    fwd: Prim,
    x: Stage,
    w: Stage,
    bias: Mem,
    y: Stage,
    /// Backward (made on first use): dW and dx.
    bwd: Option<Backward>,
    dims: (usize, usize),
}

struct Backward {
    dw: Prim,
    gy_t: Stage,
    x_kept: Stage,
    dw_out: Stage,
    dx: Prim,
    gy: Stage,
    w: Stage,
    dx_out: Stage,
}

impl LinearPlan {
    /// `rows x input -> rows x output`; `train`: keeps the converted input
    /// for [`LinearPlan::backward`] (an inference plan does not).
    pub fn new(
        rows: usize,
        input: usize,
        output: usize,
        precision: Precision,
        train: bool,
    ) -> Self {
        let dt = dt_of(precision);
        let p = precision.name();
        let f = ffi::DT_F32;
        let x_user = md(&[rows, input], f, ffi::TAG_AB);
        let x_prim = md(&[rows, input], dt, ffi::TAG_AB);
        // W is [output, input] row-major: [input, output] in "ba".
        let w_user = md(&[input, output], f, ffi::TAG_BA);
        let w_any = md(&[input, output], dt, ffi::TAG_ANY);
        let b_md = md(&[1, output], f, ffi::TAG_AB);
        let y_md = md(&[rows, output], f, ffi::TAG_AB);
        let fwd = matmul(&x_prim, &w_any, Some(&b_md), &y_md, &format!("matmul {p}"));
        LinearPlan {
            x: Stage::input(&x_user, &x_prim, train),
            w: Stage::input(&w_user, &fwd.md(ffi::QUERY_WEIGHTS_MD), false),
            bias: Mem::user(&b_md),
            y: Stage::output(&fwd.md(ffi::QUERY_DST_MD), &y_md),
            fwd,
            rows,
            precision,
            bwd: None,
            dims: (input, output),
        }
    }

    /// Panics unless each `(name, length, expected)` matches: the library
    /// reads and writes the slices through raw pointers, so a short one
    /// would be read or written past its end.
    fn check(&self, what: &str, lengths: &[(&str, usize, usize)]) {
        for &(name, len, want) in lengths {
            assert_eq!(
                len, want,
                "oneDNN matmul {what}: {name} length (rows {}, input {}, output {})",
                self.rows, self.dims.0, self.dims.1
            );
        }
    }

    /// `y = x W^T + b`; keeps the converted `x` for the backward pass.
    pub fn forward(&self, x: &[f32], weight: &[f32], bias: &[f32], y: &mut [f32]) {
        let ((input, output), rows) = (self.dims, self.rows);
        self.check(
            "forward",
            &[
                ("input", x.len(), rows * input),
                ("weight", weight.len(), output * input),
                ("bias", bias.len(), output),
                ("output", y.len(), rows * output),
            ],
        );
        let xs = self.x.load(x.as_ptr());
        let w = self.w.load(weight.as_ptr());
        self.bias.point(bias.as_ptr());
        let out = self.y.target(y.as_mut_ptr());
        self.fwd.run(&[
            arg(ffi::ARG_SRC, xs),
            arg(ffi::ARG_WEIGHTS, w),
            arg(ffi::ARG_BIAS, self.bias.0),
            arg(ffi::ARG_DST, out),
        ]);
        self.y.store();
    }

    /// For the last forward: `weight_grad = gy^T x` and `grad_in = gy W`
    /// (both overwritten).
    pub fn backward(
        &mut self,
        gy: &[f32],
        weight: &[f32],
        weight_grad: &mut [f32],
        grad_in: &mut [f32],
    ) {
        let (input, output) = self.dims;
        let rows = self.rows;
        self.check(
            "backward",
            &[
                ("output gradient", gy.len(), rows * output),
                ("weight", weight.len(), output * input),
                ("weight gradient", weight_grad.len(), output * input),
                ("input gradient", grad_in.len(), rows * input),
            ],
        );
        let precision = self.precision;
        let bwd = self.bwd.get_or_insert_with(|| {
            let dt = dt_of(precision);
            let p = precision.name();
            let f = ffi::DT_F32;
            // dW [output, input] = gy^T [output, rows] x [rows, input].
            let gyt_user = md(&[output, rows], f, ffi::TAG_BA);
            let gyt_prim = md(&[output, rows], dt, ffi::TAG_AB);
            let x_prim = md(&[rows, input], dt, ffi::TAG_AB);
            let dw_md = md(&[output, input], f, ffi::TAG_AB);
            let dw = matmul(&gyt_prim, &x_prim, None, &dw_md, &format!("matmul dW {p}"));
            // dx [rows, input] = gy [rows, output] W [output, input].
            let gy_user = md(&[rows, output], f, ffi::TAG_AB);
            let gy_prim = md(&[rows, output], dt, ffi::TAG_AB);
            let w_user = md(&[output, input], f, ffi::TAG_AB);
            let w_any = md(&[output, input], dt, ffi::TAG_ANY);
            let dx_md = md(&[rows, input], f, ffi::TAG_AB);
            let dx = matmul(&gy_prim, &w_any, None, &dx_md, &format!("matmul dx {p}"));
            Backward {
                gy_t: Stage::input(&gyt_user, &gyt_prim, false),
                x_kept: Stage::input(&x_prim, &dw.md(ffi::QUERY_WEIGHTS_MD), false),
                dw_out: Stage::output(&dw.md(ffi::QUERY_DST_MD), &dw_md),
                dw,
                gy: Stage::input(&gy_user, &gy_prim, false),
                w: Stage::input(&w_user, &dx.md(ffi::QUERY_WEIGHTS_MD), false),
                dx_out: Stage::output(&dx.md(ffi::QUERY_DST_MD), &dx_md),
                dx,
            }
        });
        let g = bwd.gy_t.load(gy.as_ptr());
        let xk = bwd.x_kept.load_from(self.x.kept());
        let out = bwd.dw_out.target(weight_grad.as_mut_ptr());
        bwd.dw.run(&[
            arg(ffi::ARG_SRC, g),
            arg(ffi::ARG_WEIGHTS, xk),
            arg(ffi::ARG_DST, out),
        ]);
        bwd.dw_out.store();
        let g = bwd.gy.load(gy.as_ptr());
        let w = bwd.w.load(weight.as_ptr());
        let out = bwd.dx_out.target(grad_in.as_mut_ptr());
        bwd.dx.run(&[
            arg(ffi::ARG_SRC, g),
            arg(ffi::ARG_WEIGHTS, w),
            arg(ffi::ARG_DST, out),
        ]);
        bwd.dx_out.store();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plan of 4 rows, 8 inputs and 3 outputs on oneDNN f32.
    fn plan() -> LinearPlan {
        super::super::ctx().expect("libdnnl.so.2 loads (launch/setup.sh installs it)");
        LinearPlan::new(4, 8, 3, Precision::F32, true)
    }

    #[test]
    fn forward_and_backward_accept_buffers_of_the_plans_sizes() {
        let mut p = plan();
        let (x, w, b) = (vec![1.0; 32], vec![0.5; 24], vec![0.25; 3]);
        let mut y = vec![0.0; 12];
        p.forward(&x, &w, &b, &mut y);
        assert!(y.iter().all(|&v| (v - 4.25).abs() < 1e-6), "{y:?}");
        let (mut dw, mut dx) = (vec![0.0; 24], vec![0.0; 32]);
        p.backward(&[1.0; 12], &w, &mut dw, &mut dx);
        assert!(dw.iter().all(|&v| (v - 4.0).abs() < 1e-6), "{dw:?}");
        assert!(dx.iter().all(|&v| (v - 1.5).abs() < 1e-6), "{dx:?}");
    }

    #[test]
    #[should_panic(expected = "forward: output length")]
    fn a_short_output_is_refused_before_the_library_writes_past_it() {
        let (x, w, b) = (vec![1.0; 32], vec![0.5; 24], vec![0.25; 3]);
        plan().forward(&x, &w, &b, &mut [0.0; 11]);
    }

    #[test]
    #[should_panic(expected = "backward: input gradient length")]
    fn a_short_input_gradient_is_refused() {
        let mut p = plan();
        let (x, w, b) = (vec![1.0; 32], vec![0.5; 24], vec![0.25; 3]);
        p.forward(&x, &w, &b, &mut [0.0; 12]);
        p.backward(&[1.0; 12], &w, &mut [0.0; 24], &mut [0.0; 31]);
    }
}
