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

    /// `forward_elu` (`train`) or `infer_elu`, its output written as bf16
    /// bits (rounded to nearest even, as oneDNN converts f32) into `out`, in `input`'s layout, instead of into a tensor of the
    /// module's own: for a module after the ELU that reads bf16 from a
    /// buffer it lends ([`Module::staged_input`]). After a training call the
    /// next `backward` is what it is after `forward_elu`, bit for bit. Only
    /// called where [`Module::fuses_elu`] is true (the default panics).
    fn elu_into_bf16(&mut self, input: &Tensor, alpha: f32, out: &mut [u16], train: bool) {
        let _ = (input, alpha, out, train);
        panic!("elu_into_bf16: this module fuses no ELU (see Module::fuses_elu)")
    }

    /// The buffer this module's next `forward` (`train`) or `infer` on an
    /// NHWC input of `dims` would convert that input into, when it is bf16
    /// in the input's own layout: the module before it may write its output
    /// there ([`Module::elu_into_bf16`]) and call [`Module::run_staged`]
    /// instead, so no f32 tensor is written and converted between the two.
    /// A oneDNN bf16 convolution lends its primitive's input; None by
    /// default (and on faer, in f32, or inside [`crate::without_staging`]).
    fn staged_input(&mut self, dims: &[usize], train: bool) -> Option<&mut [u16]> {
        let _ = (dims, train);
        None
    }

    /// `forward` (`train`) or `infer` of the NHWC input of `dims` written
    /// into [`Module::staged_input`]'s buffer: the output (and, in
    /// training, the state for `backward`) that `forward` or `infer` gives
    /// for that input. Only called right after `staged_input` of the same
    /// `dims` and `train` returned a buffer (the default panics).
    fn run_staged(&mut self, dims: &[usize], train: bool) -> &Tensor {
        let _ = (dims, train);
        panic!("run_staged: this module lends no input (see Module::staged_input)")
    }

    /// For the last `forward`: the buffer its `backward` would convert the
    /// output gradient into, when that is bf16 in the output's layout (NHWC):
    /// the module after it may write the gradient there
    /// ([`Module::backward_into_bf16`]) and call [`Module::backward_staged`]
    /// instead of `backward`. A oneDNN bf16 convolution lends it; None by
    /// default.
    fn staged_grad_output(&mut self) -> Option<&mut [u16]> {
        None
    }

    /// `backward` of the output gradient written into
    /// [`Module::staged_grad_output`]'s buffer. Only called right after
    /// that returned a buffer (the default panics).
    fn backward_staged(&mut self) -> &Tensor {
        panic!("backward_staged: this module lends no gradient buffer")
    }

    /// `backward`, with dL/dinput written as bf16 bits (rounded to nearest
    /// even) into `out`, in the input's layout, instead of into a tensor of
    /// the module's own; the parameter gradients accumulate as usual. Only
    /// called where [`Module::fuses_elu`] is true (the default panics).
    fn backward_into_bf16(&mut self, grad_output: &Tensor, out: &mut [u16]) {
        let _ = (grad_output, out);
        panic!("backward_into_bf16: not an instance norm (see Module::fuses_elu)")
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
