use crate::{Module, Tensor, zero_grad};
use rand::{Rng, SeedableRng};

/// Most elements checked per parameter or input; larger ones are sampled at
/// an even stride.
const MAX_CHECKED: usize = 400;

/// Gradient denominators below this count as this (absolute error for tiny
/// gradients, relative error otherwise).
const FLOOR: f64 = 1e-2;

/// Checks `module`'s backward pass against central finite differences of
/// the scalar `L = sum(forward(input) * R)` for a fixed random `R`, on the
/// input and on every trainable parameter (up to 400 evenly spaced elements
/// each). Returns the largest `|analytic - numeric| / max(|analytic|,
/// |numeric|, 0.01)`. The loss is summed in f64; the module computes in f32,
/// so `eps` around 1e-2 to 1e-3 suits. Parameter values are restored and
/// gradients zeroed afterwards.
pub fn grad_check(module: &mut dyn Module, input: &Tensor, eps: f32) -> f32 {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x9e37_79b9);
    let out_len = module.forward(input).len();
    let out_shape = module.forward(input).shape.clone();
    let r = Tensor::from_vec(
        out_shape,
        (0..out_len)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect(),
    );
    let loss = |m: &mut dyn Module, x: &Tensor| -> f64 {
        m.forward(x)
            .data
            .iter()
            .zip(&r.data)
            .map(|(&y, &w)| f64::from(y) * f64::from(w))
            .sum()
    };

    zero_grad(module);
    module.forward(input);
    let input_grad = module.backward(&r).clone();
    let mut param_grads = Vec::new();
    module.visit_params(&mut |p| {
        param_grads.push(if p.trainable {
            Some(p.grad.clone())
        } else {
            None
        })
    });

    let mut worst = 0.0f64;
    let mut record = |analytic: f32, numeric: f64| {
        let a = f64::from(analytic);
        let err = (a - numeric).abs() / a.abs().max(numeric.abs()).max(FLOOR);
        worst = worst.max(err);
    };

    let mut x = input.clone();
    for i in sampled(x.len()) {
        let orig = x.data[i];
        x.data[i] = orig + eps;
        let plus = loss(module, &x);
        x.data[i] = orig - eps;
        let minus = loss(module, &x);
        x.data[i] = orig;
        record(input_grad.data[i], (plus - minus) / (2.0 * f64::from(eps)));
    }

    for (index, grads) in param_grads.iter().enumerate() {
        let Some(grads) = grads else { continue };
        for i in sampled(grads.len()) {
            let orig = param_value(module, index, i);
            set_param_value(module, index, i, orig + eps);
            let plus = loss(module, input);
            set_param_value(module, index, i, orig - eps);
            let minus = loss(module, input);
            set_param_value(module, index, i, orig);
            record(grads[i], (plus - minus) / (2.0 * f64::from(eps)));
        }
    }
    zero_grad(module);
    worst as f32
}

fn sampled(len: usize) -> impl Iterator<Item = usize> {
    let stride = len.div_ceil(MAX_CHECKED).max(1);
    (0..len).step_by(stride)
}

fn param_value(module: &dyn Module, index: usize, i: usize) -> f32 {
    let mut k = 0;
    let mut v = 0.0;
    module.visit_params(&mut |p| {
        if k == index {
            v = p.value[i];
        }
        k += 1;
    });
    v
}

fn set_param_value(module: &mut dyn Module, index: usize, i: usize, value: f32) {
    let mut k = 0;
    module.visit_params_mut(&mut |p| {
        if k == index {
            p.value[i] = value;
        }
        k += 1;
    });
}
