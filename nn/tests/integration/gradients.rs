use nn::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn random(shape: &[usize], seed: u64) -> Tensor {
    let mut r = rng(seed);
    let len = shape.iter().product();
    Tensor::from_vec(
        shape,
        (0..len).map(|_| r.random_range(-1.0f32..1.0)).collect(),
    )
}

const TOL: f32 = 2e-2;

fn check(name: &str, module: &mut dyn Module, input: &Tensor) {
    let err = grad_check(module, input, 1e-2);
    assert!(err < TOL, "{name}: max relative gradient error {err}");
}

#[test]
fn conv_stride_1_gradients() {
    let mut m = Conv2d::new("c", 3, 4, 1, &mut rng(1));
    check("conv s1", &mut m, &random(&[2, 3, 5, 6], 2));
}

#[test]
fn conv_stride_2_gradients() {
    let mut m = Conv2d::new("c", 2, 3, 2, &mut rng(3));
    check("conv s2 even", &mut m, &random(&[2, 2, 6, 6], 4));
    check("conv s2 odd", &mut m, &random(&[1, 2, 7, 5], 5));
}

#[test]
fn conv_matches_direct_convolution() {
    let mut m = Conv2d::new("c", 2, 3, 2, &mut rng(6));
    let x = random(&[2, 2, 7, 6], 7);
    let y = m.forward(&x).clone();
    let (ho, wo) = (4, 3);
    assert_eq!(y.shape, [2, 3, ho, wo]);
    for n in 0..2 {
        for o in 0..3 {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut s = m.bias.value[o];
                    for c in 0..2 {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let iy = (oy * 2 + ky) as isize - 1;
                                let ix = (ox * 2 + kx) as isize - 1;
                                if iy < 0 || ix < 0 || iy >= 7 || ix >= 6 {
                                    continue;
                                }
                                s += m.weight.value[((o * 2 + c) * 3 + ky) * 3 + kx]
                                    * x.data[((n * 2 + c) * 7 + iy as usize) * 6 + ix as usize];
                            }
                        }
                    }
                    let got = y.data[((n * 3 + o) * ho + oy) * wo + ox];
                    assert!((got - s).abs() < 1e-5, "({n},{o},{oy},{ox}): {got} vs {s}");
                }
            }
        }
    }
}

#[test]
fn conv_without_input_grad_keeps_weight_grads() {
    let x = random(&[2, 3, 4, 4], 8);
    let g = random(&[2, 4, 4, 4], 9);
    let mut a = Conv2d::new("c", 3, 4, 1, &mut rng(10));
    let mut b = Conv2d::new("c", 3, 4, 1, &mut rng(10)).with_input_grad(false);
    a.forward(&x);
    a.backward(&g);
    b.forward(&x);
    let dx = b.backward(&g);
    assert!(dx.data.iter().all(|&v| v == 0.0));
    assert_eq!(dx.shape, x.shape);
    // Equal up to summation order (another test may switch threads meanwhile).
    let close = |x: &[f32], y: &[f32]| {
        x.iter()
            .zip(y)
            .all(|(x, y)| (x - y).abs() <= 1e-5 * (1.0 + x.abs()))
    };
    assert!(close(&a.weight.grad, &b.weight.grad));
    assert!(close(&a.bias.grad, &b.bias.grad));
    // Nothing writes the zeros again: a larger batch, then a smaller one,
    // still gets zeros of its own shape.
    for n in [5, 1] {
        let x = random(&[n, 3, 4, 4], 20 + n as u64);
        let y = b.forward(&x).clone();
        let dx = b.backward(&random(&y.shape, 30 + n as u64));
        assert_eq!(dx.shape, x.shape);
        assert!(dx.data.iter().all(|&v| v == 0.0));
    }
}

#[test]
fn instance_norm_gradients() {
    let mut m = InstanceNorm2d::new("n", 3);
    m.weight.value = vec![0.5, 1.5, -1.0];
    m.bias.value = vec![0.1, -0.2, 0.3];
    check("instance norm", &mut m, &random(&[2, 3, 4, 3], 11));
}

#[test]
fn instance_norm_normalises_each_plane() {
    let mut m = InstanceNorm2d::new("n", 2);
    let x = random(&[3, 2, 5, 5], 12);
    let y = m.forward(&x);
    for plane in y.data.chunks(25) {
        let mean: f32 = plane.iter().sum::<f32>() / 25.0;
        let var: f32 = plane.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / 25.0;
        assert!(
            mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-3,
            "mean {mean} var {var}"
        );
    }
}

#[test]
fn layer_norm_gradients() {
    let mut m = LayerNorm::new("ln", 7);
    let mut r = rng(13);
    m.weight
        .value
        .iter_mut()
        .for_each(|w| *w = r.random_range(0.5..1.5));
    m.bias
        .value
        .iter_mut()
        .for_each(|b| *b = r.random_range(-0.5..0.5));
    check("layer norm", &mut m, &random(&[4, 7], 14));
}

#[test]
fn linear_gradients() {
    let mut m = Linear::new("fc", 6, 5, &mut rng(15));
    check("linear", &mut m, &random(&[4, 6], 16));
    check("linear 3-D", &mut m, &random(&[2, 3, 6], 17));
}

#[test]
fn activation_gradients() {
    check("elu", &mut Elu::new(), &random(&[3, 8], 18));
    // Away from 0, where ELU's derivative jumps unless alpha is 1.
    let mut x = random(&[3, 8], 19);
    x.data.iter_mut().for_each(|v| *v += 0.1f32.copysign(*v));
    check("elu alpha", &mut Elu::with_alpha(0.5), &x);
    check("tanh", &mut Tanh::new(), &random(&[3, 8], 20));
    check("sigmoid", &mut Sigmoid::new(), &random(&[3, 8], 21));
}

#[test]
fn activation_values() {
    let x = Tensor::from_vec([4], vec![-2.0, -0.5, 0.0, 1.5]);
    let y = Elu::new().forward(&x).clone();
    let want = [(-2.0f32).exp() - 1.0, (-0.5f32).exp() - 1.0, 0.0, 1.5];
    for (a, b) in y.data.iter().zip(want) {
        assert!((a - b).abs() < 1e-6);
    }
    let s = Sigmoid::new()
        .forward(&Tensor::from_vec([3], vec![-100.0, 0.0, 100.0]))
        .clone();
    assert!(
        s.data[0] < 1e-37 && s.data[1] == 0.5 && s.data[2] == 1.0,
        "{:?}",
        s.data
    );
}

#[test]
fn residual_and_sequential_gradients() {
    let mut r = rng(22);
    let block = Sequential::new(vec![
        Box::new(Conv2d::new("b.c1", 2, 2, 1, &mut r)),
        Box::new(InstanceNorm2d::new("b.n1", 2)),
        Box::new(Elu::new()),
        Box::new(Conv2d::new("b.c2", 2, 2, 1, &mut r)),
    ]);
    let mut net = Sequential::new(vec![
        Box::new(Conv2d::new("stem", 1, 2, 2, &mut r)),
        Box::new(Residual::new(Box::new(block))),
        Box::new(Flatten::new()),
        Box::new(Linear::new("fc", 2 * 3 * 3, 4, &mut r)),
        Box::new(LayerNorm::new("ln", 4)),
        Box::new(Tanh::new()),
    ]);
    // Norms over 9 and 4 elements curve sharply: a smaller step keeps the
    // finite-difference truncation error (not the gradient) in bounds.
    let err = grad_check(&mut net, &random(&[2, 1, 6, 6], 23), 3e-3);
    assert!(err < TOL, "network: max relative gradient error {err}");
    let mut names = Vec::new();
    net.visit_params(&mut |p| names.push(p.name.clone()));
    assert_eq!(names[0], "stem.weight");
    assert_eq!(names[2], "b.c1.weight");
    assert_eq!(names.last().unwrap(), "ln.bias");
}

#[test]
fn frozen_params_are_not_checked_or_cleared() {
    let mut m = Linear::new("fc", 3, 2, &mut rng(24));
    m.set_trainable(false);
    m.weight.grad.fill(5.0);
    zero_grad(&mut m);
    assert!(m.weight.grad.iter().all(|&g| g == 5.0));
    let before = m.weight.value.clone();
    m.weight.grad.fill(1.0);
    Adam::new(0.1, 0.9, 0.999, 1e-8).step(&mut m);
    assert_eq!(before, m.weight.value);
}

#[test]
fn backward_twice_accumulates() {
    let mut m = Linear::new("fc", 3, 2, &mut rng(25));
    let x = random(&[4, 3], 26);
    let g = random(&[4, 2], 27);
    m.forward(&x);
    m.backward(&g);
    let once = m.weight.grad.clone();
    m.backward(&g);
    for (a, b) in m.weight.grad.iter().zip(&once) {
        assert!((a - 2.0 * b).abs() < 1e-6);
    }
}

/// Central differences of a scalar function of a slice, in f64.
fn numeric_grad(x: &[f32], eps: f32, mut f: impl FnMut(&[f32]) -> f64) -> Vec<f64> {
    let mut x = x.to_vec();
    (0..x.len())
        .map(|i| {
            let orig = x[i];
            x[i] = orig + eps;
            let p = f(&x);
            x[i] = orig - eps;
            let m = f(&x);
            x[i] = orig;
            (p - m) / (2.0 * f64::from(eps))
        })
        .collect()
}

#[test]
fn softmax_cross_entropy_gradient_and_values() {
    let logits = random(&[3, 5], 28);
    let mut r = rng(29);
    let mut t: Vec<f32> = (0..15).map(|_| r.random_range(0.0f32..1.0)).collect();
    for row in t.chunks_mut(5) {
        let s: f32 = row.iter().sum();
        row.iter_mut().for_each(|v| *v /= s);
    }
    let target = Tensor::from_vec([3, 5], t);
    let mut grad = Tensor::default();
    let mut loss = [0.0f32; 3];
    softmax_cross_entropy(&logits, &target, &mut grad, &mut loss);
    // Row 0 by hand.
    let z = &logits.data[..5];
    let lse = z.iter().map(|v| v.exp()).sum::<f32>().ln();
    let want: f32 = -(0..5).map(|a| target.data[a] * (z[a] - lse)).sum::<f32>();
    assert!((loss[0] - want).abs() < 1e-5);
    // Gradient of the weighted sum of row losses.
    let w = [0.3f32, -1.2, 2.0];
    let numeric = numeric_grad(&logits.data, 1e-2, |x| {
        let mut g = Tensor::default();
        let mut l = [0.0f32; 3];
        softmax_cross_entropy(
            &Tensor::from_vec([3, 5], x.to_vec()),
            &target,
            &mut g,
            &mut l,
        );
        l.iter().zip(w).map(|(&l, w)| f64::from(l * w)).sum()
    });
    for (i, n) in numeric.iter().enumerate() {
        let a = f64::from(grad.data[i] * w[i / 5]);
        assert!((a - n).abs() < 1e-3, "element {i}: {a} vs {n}");
    }
}

#[test]
fn info_nce_by_hand_and_its_gradients() {
    // Two rows of one dimension: scores s_ij = p_i z_j.
    let (p, z) = ([1.0f32, 0.5], [2.0f32, 0.5]);
    let (mut gp, mut gz, mut scratch) = ([0.0f32; 2], [0.0f32; 2], Vec::new());
    let (loss, acc) = info_nce(&p, &z, 2, 1, &mut gp, &mut gz, &mut scratch);
    let row = |i: usize| {
        let s = [p[i] * z[0], p[i] * z[1]];
        let lse = (s[0].exp() + s[1].exp()).ln();
        lse - s[i]
    };
    let want = (row(0) + row(1)) / 2.0;
    assert!((loss - want).abs() < 1e-6, "{loss} vs {want}");
    // Row 0 scores (2, 0.5): its own target wins; row 1 (1, 0.25): not.
    assert_eq!(acc, 0.5);
    // Gradients against finite differences, on a larger random case.
    let (m, d) = (5, 3);
    let pred = random(&[m, d], 30).data;
    let targ = random(&[m, d], 31).data;
    let (mut gp, mut gz) = (vec![0.0f32; m * d], vec![0.0f32; m * d]);
    info_nce(&pred, &targ, m, d, &mut gp, &mut gz, &mut scratch);
    let loss_of = |p: &[f32], t: &[f32]| {
        let (mut a, mut b, mut s) = (vec![0.0; m * d], vec![0.0; m * d], Vec::new());
        f64::from(info_nce(p, t, m, d, &mut a, &mut b, &mut s).0)
    };
    let np = numeric_grad(&pred, 1e-2, |x| loss_of(x, &targ));
    let nz = numeric_grad(&targ, 1e-2, |x| loss_of(&pred, x));
    for i in 0..m * d {
        assert!(
            (f64::from(gp[i]) - np[i]).abs() < 1e-3,
            "pred {i}: {} vs {}",
            gp[i],
            np[i]
        );
        assert!(
            (f64::from(gz[i]) - nz[i]).abs() < 1e-3,
            "targets {i}: {} vs {}",
            gz[i],
            nz[i]
        );
    }
}

#[test]
fn softmax_cross_entropy_is_stable_for_large_logits() {
    let logits = Tensor::from_vec([1, 3], vec![1000.0, 0.0, -1000.0]);
    let target = Tensor::from_vec([1, 3], vec![1.0, 0.0, 0.0]);
    let mut g = Tensor::default();
    let mut l = [0.0];
    softmax_cross_entropy(&logits, &target, &mut g, &mut l);
    assert!(l[0].abs() < 1e-6);
    assert!(g.data.iter().all(|v| v.abs() < 1e-6));
}

#[test]
fn bce_with_logits_gradient_and_values() {
    let z = [-30.0f32, -1.0, 0.0, 0.7, 30.0];
    let y = [0.0f32, 1.0, 0.5, 0.0, 1.0];
    let mut g = [0.0f32; 5];
    let loss = sigmoid_bce_with_logits(&z, &y, &mut g);
    let want: f64 = z
        .iter()
        .zip(y)
        .map(|(&z, y)| {
            let p = 1.0 / (1.0 + (-f64::from(z)).exp());
            -(f64::from(y) * p.ln() + (1.0 - f64::from(y)) * (1.0 - p).ln())
        })
        .sum::<f64>()
        / 5.0;
    assert!((f64::from(loss) - want).abs() < 1e-5, "{loss} vs {want}");
    let numeric = numeric_grad(&z, 1e-2, |x| {
        f64::from(sigmoid_bce_with_logits(x, &y, &mut [0.0; 5]))
    });
    for (a, n) in g.iter().zip(numeric) {
        assert!((f64::from(*a) - n).abs() < 1e-4, "{a} vs {n}");
    }
}

#[test]
fn conv_threads_and_chunks_agree_with_one_thread() {
    // Batch 5 over 2 threads splits 3 + 2; at 32x32 with 6 channels a chunk
    // holds 2 samples, so a thread runs several chunks.
    for (stride, side) in [(1, 32), (2, 32)] {
        let x = random(&[5, 6, side, side], 30);
        let out = side / stride;
        let g = random(&[5, 7, out, out], 31);
        let run = |threads: usize| {
            crate::with_threads(threads, || {
                let mut m = Conv2d::new("c", 6, 7, stride, &mut rng(32));
                let y = m.forward(&x).clone();
                let dx = m.backward(&g).clone();
                (y, dx, m.weight.grad.clone(), m.bias.grad.clone())
            })
        };
        let one = run(1);
        let two = run(2);
        let close = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .all(|(a, b)| (a - b).abs() <= 1e-4 * (1.0 + a.abs()))
        };
        assert!(
            close(&one.0.data, &two.0.data),
            "stride {stride}: outputs differ"
        );
        assert!(
            close(&one.1.data, &two.1.data),
            "stride {stride}: input gradients differ"
        );
        assert!(
            close(&one.2, &two.2),
            "stride {stride}: weight gradients differ"
        );
        assert!(
            close(&one.3, &two.3),
            "stride {stride}: bias gradients differ"
        );
    }
}

#[test]
fn conv_matches_direct_convolution_over_many_chunks() {
    // 3 samples of 64x64: chunks of one sample each.
    let mut m = Conv2d::new("c", 4, 2, 1, &mut rng(33));
    let x = random(&[3, 4, 64, 64], 34);
    let y = m.forward(&x).clone();
    for &(n, o, oy, ox) in &[(0, 0, 0, 0), (1, 1, 63, 63), (2, 0, 31, 0), (2, 1, 17, 40)] {
        let mut s = m.bias.value[o];
        for c in 0..4 {
            for ky in 0..3 {
                for kx in 0..3 {
                    let (iy, ix) = (oy as isize + ky as isize - 1, ox as isize + kx as isize - 1);
                    if (0..64).contains(&iy) && (0..64).contains(&ix) {
                        s += m.weight.value[((o * 4 + c) * 3 + ky) * 3 + kx]
                            * x.data[((n * 4 + c) * 64 + iy as usize) * 64 + ix as usize];
                    }
                }
            }
        }
        let got = y.data[((n * 2 + o) * 64 + oy) * 64 + ox];
        assert!((got - s).abs() < 1e-5, "({n},{o},{oy},{ox}): {got} vs {s}");
    }
}

#[test]
fn conv_gradients_on_tiny_planes() {
    for (stride, h, w) in [
        (1, 1, 1),
        (1, 2, 1),
        (1, 1, 3),
        (2, 1, 1),
        (2, 3, 2),
        (1, 3, 2),
    ] {
        let mut m = Conv2d::new("c", 2, 2, stride, &mut rng(40));
        let err = grad_check(&mut m, &random(&[2, 2, h, w], 41), 1e-2);
        assert!(
            err < TOL,
            "stride {stride}, {h}x{w}: max relative gradient error {err}"
        );
    }
}

#[test]
fn norms_and_activations_agree_across_threads() {
    // 65536 elements: two threads' worth of elementwise work.
    let x = random(&[4, 4, 64, 64], 50);
    let g = random(&[4, 4, 64, 64], 51);
    let run = |threads: usize, m: &mut dyn Module| {
        zero_grad(m);
        let (y, dx) =
            crate::with_threads(threads, || (m.forward(&x).clone(), m.backward(&g).clone()));
        let mut grads = Vec::new();
        m.visit_params(&mut |p| grads.extend_from_slice(&p.grad));
        (y.data, dx.data, grads)
    };
    let close = |a: &[f32], b: &[f32]| {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(a, b)| (a - b).abs() <= 1e-4 * (1.0 + a.abs()))
    };
    let mut norm = InstanceNorm2d::new("n", 4);
    norm.weight.value = vec![0.5, 1.0, 1.5, -1.0];
    let modules: Vec<(&str, Box<dyn Module>)> = vec![
        ("instance norm", Box::new(norm)),
        ("elu", Box::new(Elu::new())),
        ("sigmoid", Box::new(Sigmoid::new())),
        ("tanh", Box::new(Tanh::new())),
    ];
    for (name, mut m) in modules {
        let one = run(1, m.as_mut());
        let two = run(2, m.as_mut());
        assert!(close(&one.0, &two.0), "{name}: outputs differ");
        assert!(close(&one.1, &two.1), "{name}: input gradients differ");
        assert!(close(&one.2, &two.2), "{name}: parameter gradients differ");
    }
}

#[test]
fn nan_propagates_through_every_layer_and_loss() {
    let mut r = rng(60);
    let mut x = random(&[1, 2, 4, 4], 61);
    x.data[5] = f32::NAN;
    let mut layers: Vec<(&str, Box<dyn Module>)> = vec![
        ("conv", Box::new(Conv2d::new("c", 2, 2, 1, &mut r))),
        ("instance norm", Box::new(InstanceNorm2d::new("n", 2))),
        ("elu", Box::new(Elu::new())),
        ("tanh", Box::new(Tanh::new())),
        ("sigmoid", Box::new(Sigmoid::new())),
        ("flatten", Box::new(Flatten::new())),
        ("residual", Box::new(Residual::new(Box::new(Elu::new())))),
    ];
    for (name, m) in &mut layers {
        assert!(
            m.forward(&x).data.iter().any(|v| v.is_nan()),
            "{name} swallowed a NaN"
        );
    }
    let row = Tensor::from_vec([1, 4], vec![0.1, f32::NAN, 0.3, 0.2]);
    assert!(
        Linear::new("fc", 4, 3, &mut r)
            .forward(&row)
            .data
            .iter()
            .any(|v| v.is_nan()),
        "linear swallowed a NaN"
    );
    assert!(
        LayerNorm::new("ln", 4)
            .forward(&row)
            .data
            .iter()
            .any(|v| v.is_nan()),
        "layer norm swallowed a NaN"
    );
    let target = Tensor::from_vec([1, 4], vec![0.25; 4]);
    let (mut grad, mut loss) = (Tensor::default(), [0.0f32]);
    softmax_cross_entropy(&row, &target, &mut grad, &mut loss);
    assert!(loss[0].is_nan(), "cross-entropy swallowed a NaN");
    let bce = sigmoid_bce_with_logits(&[f32::NAN, 0.0], &[1.0, 0.0], &mut [0.0; 2]);
    assert!(bce.is_nan(), "BCE swallowed a NaN");
}

#[test]
fn conv_forward_in_row_tiles_matches_direct_convolution() {
    // im2col matrices of 180 x 4096 and 360 x 4096 floats: built and
    // multiplied a few output rows at a time (uneven last tiles included).
    for &(c, side, stride) in &[(20usize, 64usize, 1usize), (40, 128, 2)] {
        let o = 2;
        let mut m = Conv2d::new("c", c, o, stride, &mut rng(40 + stride as u64));
        let x = random(&[1, c, side, side], 41);
        let y = m.forward(&x).clone();
        let out_side = (side - 1) / stride + 1;
        assert_eq!(y.shape, [1, o, out_side, out_side]);
        for oc in 0..o {
            for oy in 0..out_side {
                for ox in 0..out_side {
                    let mut s = f64::from(m.bias.value[oc]);
                    for ci in 0..c {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let iy = (oy * stride + ky) as isize - 1;
                                let ix = (ox * stride + kx) as isize - 1;
                                if (0..side as isize).contains(&iy)
                                    && (0..side as isize).contains(&ix)
                                {
                                    s += f64::from(
                                        m.weight.value[((oc * c + ci) * 3 + ky) * 3 + kx],
                                    ) * f64::from(
                                        x.data[(ci * side + iy as usize) * side + ix as usize],
                                    );
                                }
                            }
                        }
                    }
                    let got = y.data[(oc * out_side + oy) * out_side + ox];
                    assert!(
                        (f64::from(got) - s).abs() < 1e-4,
                        "c {c} stride {stride} ({oc},{oy},{ox}): {got} vs {s}"
                    );
                }
            }
        }
    }
}

/// A chain runs an instance norm and the ELU after it as one pass
/// (`Module::forward_elu`, its backward inside the norm's): the output, the
/// input gradient and the norm's parameter gradients are bit for bit those
/// of the two modules run one after the other, in both layouts, and a
/// module after the pair still gets its own backward.
#[test]
fn fused_norm_and_elu_match_the_two_modules() {
    for layout in [Layout::Nchw, Layout::Nhwc] {
        let x = random(&[3, 5, 4, 6], 40).to_layout(layout);
        let g = random(&[3, 5, 4, 6], 41).to_layout(layout);
        let mut norm = InstanceNorm2d::new("n", 5);
        norm.weight.value = vec![0.5, -1.0, 2.0, 1.5, 0.0];
        norm.bias.value = vec![0.1, -0.3, 0.0, 0.7, -0.2];
        let (mut elu, mut tanh) = (Elu::with_alpha(0.7), Tanh::new());
        let y = tanh.forward(elu.forward(norm.forward(&x))).clone();
        let gx = norm.backward(elu.backward(tanh.backward(&g))).clone();

        let mut fused_norm = InstanceNorm2d::new("n", 5);
        fused_norm.weight.value = norm.weight.value.clone();
        fused_norm.bias.value = norm.bias.value.clone();
        let mut chain = Sequential::new(vec![
            Box::new(fused_norm),
            Box::new(Elu::with_alpha(0.7)),
            Box::new(Tanh::new()),
        ]);
        assert_eq!(chain.forward(&x).data, y.data, "{layout:?}: output");
        assert_eq!(
            chain.backward(&g).data,
            gx.data,
            "{layout:?}: input gradient"
        );
        let mut grads = Vec::new();
        chain.visit_params(&mut |p| grads.push(p.grad.clone()));
        assert_eq!(
            grads,
            vec![norm.weight.grad.clone(), norm.bias.grad.clone()]
        );
        // Negative inputs of the ELU were reached (its derivative matters).
        assert!(y.data.iter().filter(|&&v| v < 0.0).count() > 10);
    }
}
