//! Small, fast f32 neural-network building blocks on faer, with explicit
//! forward and backward passes.
//!
//! Everything the learner needs lives here: [`Tensor`] (row-major, images in
//! NCHW), [`Param`] (a named value with its gradient), the [`Module`] trait,
//! the layers ([`Conv2d`], [`InstanceNorm2d`], [`Elu`], [`Linear`],
//! [`LayerNorm`], [`Tanh`], [`Sigmoid`], [`Residual`], [`Sequential`],
//! [`Flatten`]), the losses ([`softmax_cross_entropy`],
//! [`sigmoid_bce_with_logits`]), [`Adam`], gradient clipping, safetensors I/O
//! and a finite-difference [`grad_check`].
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

mod error;
mod gemm;
mod gradcheck;
mod init;
mod io;
mod kernels;
mod layers;
mod loss;
mod module;
mod optim;
mod tensor;

pub use error::NnError;
pub use gemm::gemm;
pub use gradcheck::grad_check;
pub use init::{kaiming_uniform, uniform_fan_in};
pub use io::{
    Metadata, NamedTensors, load_safetensors, read_tensors, save_safetensors, write_tensors,
};
pub use layers::{
    Conv2d, Elu, Flatten, InstanceNorm2d, LayerNorm, Linear, Residual, Sequential, Sigmoid, Tanh,
};
pub use loss::{sigmoid_bce_with_logits, softmax_cross_entropy};
pub use module::{Module, Param};
pub use optim::{
    Adam, clip_grad_global_norm, clip_grad_global_norm_many, global_grad_norm, zero_grad,
};
pub use tensor::Tensor;

use std::sync::atomic::{AtomicUsize, Ordering};

static THREADS: AtomicUsize = AtomicUsize::new(1);

/// Sets how many threads the matrix products use (1 = sequential, the
/// default). Threads come from rayon's global pool.
pub fn set_threads(n: usize) {
    THREADS.store(n.max(1), Ordering::Relaxed);
}

/// The thread count set by [`set_threads`].
pub fn threads() -> usize {
    THREADS.load(Ordering::Relaxed)
}
