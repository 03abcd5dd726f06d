//! The layers.

mod activation;
mod container;
mod conv;
mod gru;
mod linear;
mod lstm;
mod norm;
mod recurrent;

pub(crate) use activation::sigmoid;
pub use activation::{Elu, Sigmoid, Tanh};
pub use container::{Flatten, Residual, Sequential, infer_chunk};
pub use conv::Conv2d;
pub use gru::Gru;
pub use linear::Linear;
pub use lstm::Lstm;
pub use norm::{InstanceNorm2d, LayerNorm};
