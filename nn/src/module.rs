use crate::infer::SampleSteps;
use crate::{Pixels, Tensor};

/// A named, trainable array with its gradient.
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    /// Hierarchical name, e.g. `encoder.block0.conv1.weight`; the key in
    /// safetensors files and optimiser state.
    pub name: String,
    /// The dimensions (PyTorch's layout: conv `[out, in, 3, 3]`, linear `[out, in]`).
    pub shape: Vec<usize>,
    /// The values, row-major.
    pub value: Vec<f32>,
    /// The accumulated gradient, same length as `value`.
    pub grad: Vec<f32>,
    /// Whether optimisers, clipping and `zero_grad` touch it (false for a
    /// frozen network such as a random projection).
    pub trainable: bool,
}

impl Param {
    /// A trainable parameter with a zero gradient.
    pub fn new(name: impl Into<String>, shape: impl Into<Vec<usize>>, value: Vec<f32>) -> Self {
        let shape = shape.into();
        let name = name.into();
        assert_eq!(
            shape.iter().product::<usize>(),
            value.len(),
            "Param {name}: shape {shape:?} does not match {} values",
            value.len()
        );
        let grad = vec![0.0; value.len()];
        Param {
            name,
            shape,
            value,
            grad,
            trainable: true,
        }
    }

    /// The number of elements.
    pub fn len(&self) -> usize {
        self.value.len()
    }

    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.value.is_empty()
    }
}

/// A differentiable layer or network.
///
/// `forward` keeps what `backward` needs; `backward` may be called more than
/// once after one `forward` (gradients from two losses through one torso),
/// each call adding to the parameter gradients.
pub trait Module: Send {
    /// Computes the output for `input`. The output lives in a buffer owned by
    /// the module, reused while the input shape is unchanged.
    fn forward(&mut self, input: &Tensor) -> &Tensor;

    /// For the last `forward`: ACCUMULATES (`+=`) dL/dparam into each
    /// parameter's `grad` and returns dL/dinput (`grad_output` is dL/doutput).
    fn backward(&mut self, grad_output: &Tensor) -> &Tensor;

    /// The output `forward` would give for `input` (bit for bit), for a
    /// pass no `backward` follows: nothing is kept for one, so it skips the
    /// copies and caches `forward` makes and fuses what it can. The output
    /// lives in a buffer of the module's own, reused while the shape is
    /// unchanged.
    ///
    /// The default calls `forward`. This crate's layers and containers
    /// override it and leave the state of the last `forward` alone: a
    /// `backward` after an `infer` still differentiates that `forward`.
    fn infer(&mut self, input: &Tensor) -> &Tensor {
        self.forward(input)
    }

    /// `forward` on 8-bit images read as `x / 255` (the result `forward`
    /// gives for [`Pixels::to_tensor`]'s tensor). The default writes that
    /// tensor into `scratch` and calls `forward`; a convolution on oneDNN
    /// (and a chain that starts with one) converts the bytes straight into
    /// its primitive's input instead, leaving `scratch` alone.
    fn forward_pixels(&mut self, pixels: Pixels<'_>, scratch: &mut Tensor) -> &Tensor {
        pixels.to_tensor(scratch);
        self.forward(scratch)
    }

    /// `infer` on 8-bit images, as [`Module::forward_pixels`] is `forward`.
    fn infer_pixels(&mut self, pixels: Pixels<'_>, scratch: &mut Tensor) -> &Tensor {
        pixels.to_tensor(scratch);
        self.infer(scratch)
    }

    /// Appends this module's per-sample inference program to `steps` and
    /// returns true, or returns false (the default) when it has none. A
    /// module's program exists when each sample's output depends on that
    /// sample alone; [`crate::Sequential::infer`] runs consecutive such
    /// modules depth-first, sample by sample. Only this crate's layers
    /// have programs (the step type is private).
    fn sample_steps<'a>(&'a self, steps: &mut SampleSteps<'a>) -> bool {
        let _ = steps;
        false
    }

    /// Whether `infer` computes each sample's output from that sample
    /// alone, by image-sized work (convolutions, instance norms, activations,
    /// residual units and chains of them, flatten). On oneDNN, where such
    /// layers run batch-wide, [`crate::Sequential::infer`] runs a stretch of
    /// them a few samples at a time, so that the activations between layers
    /// stay in the cache. False by default.
    fn infer_per_sample(&self) -> bool {
        false
    }

    /// Whether [`Module::infer_elu`] and [`Module::forward_elu`] exist:
    /// `infer` or `forward` and an ELU after it in one pass (the instance
    /// norm). False by default.
    fn fuses_elu(&self) -> bool {
        false
    }

    /// `forward` followed by an ELU of `alpha`, in one pass, bit for bit
    /// what the two modules compute; the next `backward` takes the
    /// gradient at the ELU's output and includes the ELU's backward. Only
    /// called where [`Module::fuses_elu`] is true (the default panics).
    fn forward_elu(&mut self, input: &Tensor, alpha: f32) -> &Tensor {
        let _ = (input, alpha);
        panic!("forward_elu: this module fuses no ELU (see Module::fuses_elu)")
    }

    /// `infer` followed by an ELU of `alpha`, in one pass; only called
    /// where [`Module::fuses_elu`] is true (the default panics).
    fn infer_elu(&mut self, input: &Tensor, alpha: f32) -> &Tensor {
        let _ = (input, alpha);
        panic!("infer_elu: this module fuses no ELU (see Module::fuses_elu)")
    }

    /// The ELU's alpha when this module is an ELU (for [`Module::infer_elu`]
    /// on the module before it), else None.
    fn elu_alpha(&self) -> Option<f32> {
        None
    }

    /// Visits every parameter, in a fixed order.
    fn visit_params(&self, f: &mut dyn FnMut(&Param));

    /// Visits every parameter mutably, in the same order as `visit_params`.
    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param));

    /// Marks every parameter trainable or frozen.
    fn set_trainable(&mut self, trainable: bool) {
        self.visit_params_mut(&mut |p| p.trainable = trainable);
    }

    /// The total number of parameter elements.
    fn num_params(&self) -> usize {
        let mut n = 0;
        self.visit_params(&mut |p| n += p.len());
        n
    }
}
