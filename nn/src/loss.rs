use crate::Tensor;
use crate::layers::sigmoid;

/// Cross-entropy of `softmax(logits)` against target distributions, row by
/// row, for `[B, A]` tensors (any leading dimensions are rows).
///
/// Writes `per_row_loss[b] = -sum_a target[b, a] * log_softmax(logits)[b, a]`
/// and `grad[b, :]` = the gradient of `per_row_loss[b]` (NOT of a mean) with
/// respect to `logits[b, :]`, i.e. `softmax * sum(target) - target`. The
/// caller weights and averages rows (importance weights, 1/B) itself. `grad`
/// is resized to the logits' shape.
pub fn softmax_cross_entropy(
    logits: &Tensor,
    target_probs: &Tensor,
    grad: &mut Tensor,
    per_row_loss: &mut [f32],
) {
    assert_eq!(
        logits.shape, target_probs.shape,
        "softmax_cross_entropy: logits and targets differ in shape"
    );
    let a = logits.cols();
    let rows = logits.rows();
    assert_eq!(
        per_row_loss.len(),
        rows,
        "softmax_cross_entropy: per_row_loss length"
    );
    grad.resize(&logits.shape);
    for (r, row_loss) in per_row_loss.iter_mut().enumerate() {
        let z = &logits.data[r * a..(r + 1) * a];
        let t = &target_probs.data[r * a..(r + 1) * a];
        let g = &mut grad.data[r * a..(r + 1) * a];
        let max = z.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        let mut sum = 0.0f32;
        for (gi, &zi) in g.iter_mut().zip(z) {
            *gi = (zi - max).exp();
            sum += *gi;
        }
        let log_sum = sum.ln();
        let inv = 1.0 / sum;
        let total: f32 = t.iter().sum();
        let mut loss = 0.0f32;
        for ((gi, &zi), &ti) in g.iter_mut().zip(z).zip(t) {
            loss -= ti * (zi - max - log_sum);
            *gi = *gi * inv * total - ti;
        }
        *row_loss = loss;
    }
}

/// Mean binary cross-entropy of `sigmoid(logits)` against `labels` (in
/// [0, 1]), computed stably from the logits. Writes into `grad` the gradient
/// of that mean, `(sigmoid(z) - y) / n`, and returns the mean.
pub fn sigmoid_bce_with_logits(logits: &[f32], labels: &[f32], grad: &mut [f32]) -> f32 {
    assert_eq!(
        logits.len(),
        labels.len(),
        "sigmoid_bce_with_logits: logits and labels differ in length"
    );
    assert_eq!(
        logits.len(),
        grad.len(),
        "sigmoid_bce_with_logits: grad length"
    );
    let n = logits.len() as f32;
    let mut total = 0.0f64;
    for ((g, &z), &y) in grad.iter_mut().zip(logits).zip(labels) {
        total += f64::from(z.max(0.0) - z * y + (-z.abs()).exp().ln_1p());
        *g = (sigmoid(z) - y) / n;
    }
    (total / f64::from(n)) as f32
}

/// InfoNCE (contrastive predictive coding's loss, van den Oord et al.
/// 2018) for `m` predictions `pred` (`[M, D]`, row `i` = `W_k c_{t_i}`)
/// against `m` targets `targets` (`[M, D]`, row `i` = `z_{t_i + k}`): row
/// `i`'s scores are `z_j^T pred_i` over every target `j` of the minibatch
/// (its own is the positive, the others, other time steps and sequences,
/// the negatives), and its loss `-log softmax_j(scores)[i]`.
///
/// Returns the mean loss over rows and the fraction of rows whose own
/// target scores highest; writes the gradients of that mean into
/// `grad_pred` and `grad_targets` (overwritten, `[M, D]` each). `scores`
/// is scratch (`M * M`).
pub fn info_nce(
    pred: &[f32],
    targets: &[f32],
    m: usize,
    d: usize,
    grad_pred: &mut [f32],
    grad_targets: &mut [f32],
    scores: &mut Vec<f32>,
) -> (f32, f32) {
    for (what, len) in [
        ("pred", pred.len()),
        ("targets", targets.len()),
        ("grad_pred", grad_pred.len()),
        ("grad_targets", grad_targets.len()),
    ] {
        assert_eq!(len, m * d, "info_nce: {what} must hold {m} x {d} values");
    }
    assert!(m > 0, "info_nce: no rows");
    scores.resize(m * m, 0.0);
    // scores[i, j] = pred_i . z_j
    crate::gemm(scores, m, m, d, pred, false, targets, true, false);
    let mut total = 0.0f64;
    let mut correct = 0usize;
    let inv_m = 1.0 / m as f32;
    for (i, row) in scores.chunks_exact_mut(m).enumerate() {
        let max = row.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
        let best =
            row.iter().enumerate().fold(
                (0, f32::NEG_INFINITY),
                |b, (j, &v)| if v > b.1 { (j, v) } else { b },
            );
        correct += usize::from(best.0 == i);
        let own = row[i];
        let mut sum = 0.0f32;
        for v in row.iter_mut() {
            *v = (*v - max).exp();
            sum += *v;
        }
        total += f64::from(sum.ln() + max - own);
        // d(mean loss)/d(score) = (softmax - onehot) / M, kept in `row`.
        for v in row.iter_mut() {
            *v *= inv_m / sum;
        }
        row[i] -= inv_m;
    }
    // dL/dpred = dS Z, dL/dZ = dS^T pred.
    crate::gemm(grad_pred, m, d, m, scores, false, targets, false, false);
    crate::gemm(grad_targets, m, d, m, scores, true, pred, false, false);
    ((total / m as f64) as f32, correct as f32 / m as f32)
}
