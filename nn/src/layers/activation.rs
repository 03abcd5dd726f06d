use crate::infer::{SampleSteps, Step};
use crate::{Module, Param, Tensor, kernels};
use rayon::prelude::*;

/// Shared body of the elementwise layers: output cached, input gradient from it.
#[derive(Default)]
struct Elementwise {
    out: Tensor,
    grad_in: Tensor,
    inferred: Tensor,
}

impl Elementwise {
    #[inline(always)]
    fn forward(&mut self, input: &Tensor, f: impl Fn(f32) -> f32 + Sync) -> &Tensor {
        map_into(&mut self.out, input, f);
        &self.out
    }

    /// As `forward`, into the inference buffer.
    #[inline(always)]
    fn infer(&mut self, input: &Tensor, f: impl Fn(f32) -> f32 + Sync) -> &Tensor {
        map_into(&mut self.inferred, input, f);
        &self.inferred
    }

    /// `dx = g * d(y)`, the derivative written in terms of the output.
    #[inline(always)]
    fn backward(
        &mut self,
        grad_output: &Tensor,
        d: impl Fn(f32) -> f32 + Sync,
        layer: &str,
    ) -> &Tensor {
        assert_eq!(
            grad_output.shape, self.out.shape,
            "{layer}: grad_output shape"
        );
        self.grad_in.resize(&grad_output.shape);
        self.grad_in.layout = grad_output.layout;
        let (dx, g, y) = (
            &mut self.grad_in.data[..],
            &grad_output.data[..],
            &self.out.data[..],
        );
        let map = |dx: &mut [f32], g: &[f32], y: &[f32]| {
            kernels::dispatch(
                #[inline(always)]
                || {
                    for ((dx, &g), &y) in dx.iter_mut().zip(g).zip(y) {
                        *dx = g * d(y);
                    }
                },
            )
        };
        let threads = kernels::threads_for(g.len());
        if threads == 1 {
            map(dx, g, y);
        } else {
            let chunk = g.len().div_ceil(threads);
            dx.par_chunks_mut(chunk)
                .zip(g.par_chunks(chunk))
                .zip(y.par_chunks(chunk))
                .for_each(|((dx, g), y)| map(dx, g, y));
        }
        &self.grad_in
    }
}

/// `out = f(input)` elementwise, split across threads when large.
#[inline(always)]
fn map_into(out: &mut Tensor, input: &Tensor, f: impl Fn(f32) -> f32 + Sync) {
    out.resize(&input.shape);
    out.layout = input.layout;
    let (out, x) = (&mut out.data[..], &input.data[..]);
    let map = |out: &mut [f32], x: &[f32]| {
        kernels::dispatch(
            #[inline(always)]
            || {
                for (y, &x) in out.iter_mut().zip(x) {
                    *y = f(x);
                }
            },
        )
    };
    let threads = kernels::threads_for(x.len());
    if threads == 1 {
        map(out, x);
    } else {
        let chunk = x.len().div_ceil(threads);
        out.par_chunks_mut(chunk)
            .zip(x.par_chunks(chunk))
            .for_each(|(o, x)| map(o, x));
    }
}

/// `x` for `x > 0`, else `alpha * (exp(x) - 1)` (alpha 1 by default).
pub struct Elu {
    alpha: f32,
    body: Elementwise,
}

impl Elu {
    /// ELU with alpha 1 (PyTorch's default).
    pub fn new() -> Self {
        Self::with_alpha(1.0)
    }

    /// ELU with another alpha (> 0).
    pub fn with_alpha(alpha: f32) -> Self {
        assert!(alpha > 0.0, "Elu: alpha must be positive");
        Elu {
            alpha,
            body: Elementwise::default(),
        }
    }
}

impl Default for Elu {
    fn default() -> Self {
        Self::new()
    }
}

impl Module for Elu {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        let a = self.alpha;
        self.body.forward(input, move |x| kernels::elu(x, a))
    }

    fn infer(&mut self, input: &Tensor) -> &Tensor {
        let a = self.alpha;
        self.body.infer(input, move |x| kernels::elu(x, a))
    }

    fn sample_steps<'a>(&'a self, steps: &mut SampleSteps<'a>) -> bool {
        steps.push(Step::Elu(self.alpha));
        true
    }

    fn infer_per_sample(&self) -> bool {
        true
    }

    fn elu_alpha(&self) -> Option<f32> {
        Some(self.alpha)
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        let a = self.alpha;
        self.body.backward(
            grad_output,
            move |y| if y > 0.0 { 1.0 } else { y + a },
            "Elu",
        )
    }

    fn visit_params(&self, _: &mut dyn FnMut(&Param)) {}

    fn visit_params_mut(&mut self, _: &mut dyn FnMut(&mut Param)) {}
}

/// Hyperbolic tangent.
#[derive(Default)]
pub struct Tanh {
    body: Elementwise,
}

impl Tanh {
    /// A tanh layer.
    pub fn new() -> Self {
        Self::default()
    }
}

impl Module for Tanh {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        self.body.forward(input, f32::tanh)
    }

    fn infer(&mut self, input: &Tensor) -> &Tensor {
        self.body.infer(input, f32::tanh)
    }

    fn sample_steps<'a>(&'a self, steps: &mut SampleSteps<'a>) -> bool {
        steps.push(Step::Tanh);
        true
    }

    fn infer_per_sample(&self) -> bool {
        true
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        self.body.backward(grad_output, |y| 1.0 - y * y, "Tanh")
    }

    fn visit_params(&self, _: &mut dyn FnMut(&Param)) {}

    fn visit_params_mut(&mut self, _: &mut dyn FnMut(&mut Param)) {}
}

/// The logistic function `1 / (1 + exp(-x))`.
#[derive(Default)]
pub struct Sigmoid {
    body: Elementwise,
}

impl Sigmoid {
    /// A sigmoid layer.
    pub fn new() -> Self {
        Self::default()
    }
}

/// Numerically stable logistic function.
#[inline]
pub(crate) fn sigmoid(x: f32) -> f32 {
    kernels::sigmoid(x)
}

impl Module for Sigmoid {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        self.body.forward(input, sigmoid)
    }

    fn infer(&mut self, input: &Tensor) -> &Tensor {
        self.body.infer(input, sigmoid)
    }

    fn sample_steps<'a>(&'a self, steps: &mut SampleSteps<'a>) -> bool {
        steps.push(Step::Sigmoid);
        true
    }

    fn infer_per_sample(&self) -> bool {
        true
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        self.body
            .backward(grad_output, |y| y * (1.0 - y), "Sigmoid")
    }

    fn visit_params(&self, _: &mut dyn FnMut(&Param)) {}

    fn visit_params_mut(&mut self, _: &mut dyn FnMut(&mut Param)) {}
}
