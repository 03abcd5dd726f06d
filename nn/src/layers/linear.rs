use crate::onednn::{LinearPlan, Precision, matmul::MIN_MACS};
use crate::{Module, Param, Tensor, gemm, init};
use rand::Rng;

/// A fully connected layer `y = x W^T + b` over the last dimension.
pub struct Linear {
    /// `[out, in]` (PyTorch's layout).
    pub weight: Param,
    /// `[out]`.
    pub bias: Param,
    input: Tensor,
    out: Tensor,
    grad_in: Tensor,
    out_shape: Vec<usize>,
    inferred: Tensor,
    /// oneDNN plans for training (the last forward's row count) and
    /// inference (the last few), and whether the last forward used one.
    dnnl_train: Option<LinearPlan>,
    dnnl_forward: bool,
    dnnl_infer: Vec<LinearPlan>,
    dw_scratch: Vec<f32>,
}

impl Linear {
    /// A layer with PyTorch's default initialisation; parameters are named
    /// `{name}.weight` and `{name}.bias`.
    pub fn new<R: Rng + ?Sized>(
        name: impl Into<String>,
        in_dim: usize,
        out_dim: usize,
        rng: &mut R,
    ) -> Self {
        let name = name.into();
        Linear {
            weight: Param::new(
                format!("{name}.weight"),
                [out_dim, in_dim],
                init::kaiming_uniform(out_dim * in_dim, in_dim, rng),
            ),
            bias: Param::new(
                format!("{name}.bias"),
                [out_dim],
                init::uniform_fan_in(out_dim, in_dim, rng),
            ),
            input: Tensor::default(),
            out: Tensor::default(),
            grad_in: Tensor::default(),
            out_shape: Vec::new(),
            inferred: Tensor::default(),
            dnnl_train: None,
            dnnl_forward: false,
            dnnl_infer: Vec::new(),
            dw_scratch: Vec::new(),
        }
    }

    /// Input features.
    pub fn in_dim(&self) -> usize {
        self.weight.shape[1]
    }

    /// Output features.
    pub fn out_dim(&self) -> usize {
        self.weight.shape[0]
    }
}

/// The oneDNN precision when oneDNN is in use and a product of `rows`
/// rows is large enough to pay for its conversions.
fn dnnl_for(weight: &Param, rows: usize) -> Option<Precision> {
    let p = crate::onednn::active()?;
    (rows * weight.len() >= MIN_MACS).then_some(p)
}

/// Sets `out`'s shape to `input`'s with the last dimension `o`.
fn out_shape_of(input: &Tensor, o: usize, out_shape: &mut Vec<usize>, out: &mut Tensor) {
    out_shape.clear();
    out_shape.extend_from_slice(&input.shape[..input.shape.len().saturating_sub(1)]);
    out_shape.push(o);
    out.resize(out_shape);
}

/// `out = input W^T + b` over the last dimension (`out_shape` is scratch).
fn apply(
    weight: &Param,
    bias: &Param,
    input: &Tensor,
    out_shape: &mut Vec<usize>,
    out: &mut Tensor,
) {
    let (o, i) = (weight.shape[0], weight.shape[1]);
    let rows = input.rows();
    out_shape_of(input, o, out_shape, out);
    gemm(
        &mut out.data,
        rows,
        o,
        i,
        &input.data,
        false,
        &weight.value,
        true,
        false,
    );
    for row in out.data.chunks_exact_mut(o) {
        for (y, &b) in row.iter_mut().zip(&bias.value) {
            *y += b;
        }
    }
}

impl Linear {
    fn check_input(&self, input: &Tensor) {
        assert_eq!(
            input.cols(),
            self.in_dim(),
            "{}: input shape {:?}, expected last dimension {}",
            self.weight.name,
            input.shape,
            self.in_dim()
        );
    }
}

impl Module for Linear {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        self.check_input(input);
        let rows = input.rows();
        crate::count_flops(rows * self.weight.len());
        if let Some(p) = dnnl_for(&self.weight, rows) {
            let (i, o) = (self.in_dim(), self.out_dim());
            if !matches!(&self.dnnl_train, Some(t) if t.rows == rows && t.precision == p) {
                self.dnnl_train = Some(LinearPlan::new(rows, i, o, p, true));
            }
            out_shape_of(input, o, &mut self.out_shape, &mut self.out);
            let plan = self.dnnl_train.as_ref().expect("made above");
            plan.forward(
                &input.data,
                &self.weight.value,
                &self.bias.value,
                &mut self.out.data,
            );
            self.dnnl_forward = true;
            self.input.resize(&input.shape);
            return &self.out;
        }
        self.dnnl_forward = false;
        apply(
            &self.weight,
            &self.bias,
            input,
            &mut self.out_shape,
            &mut self.out,
        );
        self.input.copy_from(input);
        &self.out
    }

    fn infer(&mut self, input: &Tensor) -> &Tensor {
        self.check_input(input);
        let rows = input.rows();
        crate::count_flops(rows * self.weight.len());
        if let Some(p) = dnnl_for(&self.weight, rows) {
            let (i, o) = (self.in_dim(), self.out_dim());
            let plan = crate::onednn::cached_plan(
                &mut self.dnnl_infer,
                |t| t.rows == rows && t.precision == p,
                || LinearPlan::new(rows, i, o, p, false),
            );
            out_shape_of(input, o, &mut self.out_shape, &mut self.inferred);
            plan.forward(
                &input.data,
                &self.weight.value,
                &self.bias.value,
                &mut self.inferred.data,
            );
            return &self.inferred;
        }
        apply(
            &self.weight,
            &self.bias,
            input,
            &mut self.out_shape,
            &mut self.inferred,
        );
        &self.inferred
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        let (i, o) = (self.in_dim(), self.out_dim());
        assert_eq!(
            grad_output.shape, self.out.shape,
            "{}: grad_output shape",
            self.weight.name
        );
        let rows = self.input.rows();
        crate::count_flops(2 * rows * self.weight.len());
        for row in grad_output.data.chunks_exact(o) {
            for (gb, &g) in self.bias.grad.iter_mut().zip(row) {
                *gb += g;
            }
        }
        self.grad_in.resize(&self.input.shape);
        if self.dnnl_forward {
            self.dw_scratch.resize(o * i, 0.0);
            let plan = self.dnnl_train.as_mut().expect("the forward made it");
            plan.backward(
                &grad_output.data,
                &self.weight.value,
                &mut self.dw_scratch,
                &mut self.grad_in.data,
            );
            for (a, &b) in self.weight.grad.iter_mut().zip(&self.dw_scratch) {
                *a += b;
            }
            return &self.grad_in;
        }
        gemm(
            &mut self.weight.grad,
            o,
            i,
            rows,
            &grad_output.data,
            true,
            &self.input.data,
            false,
            true,
        );
        gemm(
            &mut self.grad_in.data,
            rows,
            i,
            o,
            &grad_output.data,
            false,
            &self.weight.value,
            false,
            false,
        );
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
