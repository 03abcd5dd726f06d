//! Small, fast f32 neural-network building blocks on faer, with explicit
//! forward and backward passes.
//!
//! Everything the learner needs lives here: [`Tensor`] (row-major, images in
//! NCHW), [`Param`] (a named value with its gradient), the [`Module`] trait,
//! the layers ([`Conv2d`], [`InstanceNorm2d`], [`Elu`], [`Linear`],
//! [`LayerNorm`], [`Lstm`] (backpropagation through time), [`Tanh`], [`Sigmoid`], [`Residual`], [`Sequential`],
//! [`Flatten`]), the losses ([`softmax_cross_entropy`],
//! [`sigmoid_bce_with_logits`]), [`Adam`], gradient clipping, safetensors I/O
//! and a finite-difference [`grad_check`].
//!
//! # Example
//! ```
//! use nn::*;
//! use rand::SeedableRng;
//!
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! let mut net = Sequential::new(vec![
//!     Box::new(Conv2d::new("enc.conv0", 3, 8, 2, &mut rng).with_input_grad(false)),
//!     Box::new(InstanceNorm2d::new("enc.norm0", 8)),
//!     Box::new(Elu::new()),
//!     Box::new(Flatten::new()),
//!     Box::new(Linear::new("enc.fc", 8 * 4 * 4, 5, &mut rng)),
//! ]);
//! let frames = Tensor::zeros([2, 3, 8, 8]);
//! let target = Tensor::from_vec([2, 5], vec![0.2; 10]);
//! let mut adam = Adam::new(1e-3, 0.9, 0.999, 1e-8);
//! let (mut grad, mut row_loss) = (Tensor::default(), [0.0f32; 2]);
//!
//! zero_grad(&mut net);
//! let logits = net.forward(&frames);
//! softmax_cross_entropy(logits, &target, &mut grad, &mut row_loss);
//! grad.data.iter_mut().for_each(|g| *g /= 2.0); // mean over the batch
//! net.backward(&grad);
//! let norm_before = clip_grad_global_norm(&mut net, 40.0);
//! adam.step(&mut net);
//! # let dir = tempfile::tempdir().unwrap();
//! # let path = dir.path().join("enc.safetensors");
//! save_safetensors(&path, &[&net]).unwrap();
//! load_safetensors(&path, &mut [&mut net]).unwrap();
//! # assert!(norm_before.is_finite());
//! ```
//!
//! # Threads
//! [`set_threads`] (default 1) sets how many threads the math uses: a
//! convolution splits its batch across them, a large linear layer's matrix
//! product is parallel inside faer. Elementwise layers run on one thread,
//! compiled for the CPU's widest vector unit at run time.
//!
//! # Inference
//! [`Module::infer`] gives `forward`'s output bit for bit for a pass no
//! backward follows (target networks, scores, acting): it keeps no caches
//! and leaves the last `forward`'s state to its `backward`. In a
//! [`Sequential`], a stretch of convolutions, instance norms, activations,
//! residual units and flatten runs depth-first: each thread carries one
//! sample of its share of the batch through every layer in cache-sized
//! buffers, with an instance norm and the ELU after it fused into one pass.
//!
//! # Memory
//! Every module owns its output and input-gradient buffers and reuses them:
//! once a network has seen one batch of a given size, further forward and
//! backward passes of that size allocate nothing.
//!
//! # Sequence modules
//! The [`Module`] trait makes no assumption that a module is stateless or
//! that its input is 2-D or 4-D: a recurrent layer (GRU, LSTM) can implement
//! it over a `[T, N, D]` input, keep its per-step activations in its own
//! buffers during `forward` and run backpropagation through time in
//! `backward`.

#![warn(missing_docs)]

mod error;
mod gemm;
mod gradcheck;
mod infer;
mod init;
mod io;
mod kernels;
mod layers;
mod loss;
mod module;
mod onednn;
mod optim;
mod tensor;

pub use error::NnError;
pub use gemm::gemm;
pub use gradcheck::grad_check;
pub use infer::SampleSteps;
pub use init::{kaiming_uniform, uniform_fan_in};
pub use io::{
    Metadata, NamedTensors, load_safetensors, read_tensors, save_safetensors, write_tensors,
};
pub use kernels::bytes_to_unit;
pub use layers::{
    Conv2d, Elu, Flatten, Gru, InstanceNorm2d, LayerNorm, Linear, Lstm, Residual, Sequential,
    Sigmoid, Tanh, infer_chunk,
};
pub use loss::{info_nce, sigmoid_bce_with_logits, softmax_cross_entropy};
pub use module::{Module, Param};
pub use onednn::{
    Backend, BackendChoice, BackendRequest, Precision, available as onednn_available,
    bf16_supported, current_backend, kernels as onednn_kernels, roof_gflops, select_backend,
    staged_runs, with_backend, without_staging,
};
pub use optim::{
    Adam, clip_grad_global_norm, clip_grad_global_norm_many, global_grad_norm, zero_grad,
};
pub use tensor::{Layout, Pixels, Tensor};

use std::sync::atomic::{AtomicUsize, Ordering};

static THREADS: AtomicUsize = AtomicUsize::new(1);

/// Sets how many threads the matrix products use (1 = sequential, the
/// default). Threads come from rayon's global pool.
pub fn set_threads(n: usize) {
    THREADS.store(n.max(1), Ordering::Relaxed);
}

thread_local! {
    static FLOPS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// Floating-point operations (2 per multiply-add) of every convolution and
/// linear layer's products run so far by the calling thread, forward,
/// infer and backward, counted from the layer shapes (elementwise work,
/// norms and losses are not counted). Layers count on the thread that
/// calls them, whatever threads their products are split across, so a
/// benchmark (or a test, beside other tests) reads it before and after a
/// piece of work and sees that work only.
pub fn flops() -> u64 {
    FLOPS.with(|f| f.get())
}

pub(crate) fn count_flops(multiply_adds: usize) {
    FLOPS.with(|f| f.set(f.get() + 2 * multiply_adds as u64));
}

/// The thread count set by [`set_threads`].
pub fn threads() -> usize {
    THREADS.load(Ordering::Relaxed)
}
