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

/// `out = input W^T + b` over the last dimension (`out_shape` is scratch).
fn apply(
    weight: &Param,
    bias: &Param,
    input: &Tensor,
    out_shape: &mut Vec<usize>,
    out: &mut Tensor,
) {
    let (o, i) = (weight.shape[0], weight.shape[1]);
    assert_eq!(
        input.cols(),
        i,
        "{}: input shape {:?}, expected last dimension {i}",
        weight.name,
        input.shape
    );
    let rows = input.rows();
    out_shape.clear();
    out_shape.extend_from_slice(&input.shape[..input.shape.len().saturating_sub(1)]);
    out_shape.push(o);
    out.resize(out_shape);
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

impl Module for Linear {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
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
        for row in grad_output.data.chunks_exact(o) {
            for (gb, &g) in self.bias.grad.iter_mut().zip(row) {
                *gb += g;
            }
        }
        self.grad_in.resize(&self.input.shape);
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
