//! What the recurrent layers (LSTM, GRU) share in their backward pass: the
//! input side, done once over every step after backpropagation through time.

use crate::{Param, Tensor, gemm};

/// Adds the column sums of `rows` (rows of the bias's width) into a bias's
/// gradient, when it is trainable.
pub(crate) fn add_bias_grad(bias: &mut Param, rows: &[f32]) {
    if !bias.trainable {
        return;
    }
    for row in rows.chunks_exact(bias.value.len()) {
        for (gb, &d) in bias.grad.iter_mut().zip(row) {
            *gb += d;
        }
    }
}

/// The input side of a recurrent layer's backward, over all `T * B` rows at
/// once: with `grad_pre` the gradient at the input projection `x W_ih^T +
/// b_ih` (`[T * B, G]`), adds `grad_pre^T x` to `w_ih`'s gradient and the
/// column sums to `b_ih`'s (each when trainable), and writes the input
/// gradient `grad_pre W_ih` (`input`'s shape) into `grad_in`.
pub(crate) fn input_backward<'a>(
    w_ih: &mut Param,
    b_ih: &mut Param,
    grad_pre: &[f32],
    input: &Tensor,
    grad_in: &'a mut Tensor,
) -> &'a Tensor {
    let (g, i_dim) = (w_ih.shape[0], w_ih.shape[1]);
    let rows = grad_pre.len() / g;
    if w_ih.trainable {
        gemm(
            &mut w_ih.grad,
            g,
            i_dim,
            rows,
            grad_pre,
            true,
            &input.data,
            false,
            true,
        );
    }
    add_bias_grad(b_ih, grad_pre);
    grad_in.resize(&input.shape);
    gemm(
        &mut grad_in.data,
        rows,
        i_dim,
        g,
        grad_pre,
        false,
        &w_ih.value,
        false,
        false,
    );
    grad_in
}
