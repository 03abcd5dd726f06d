//! `Module::infer` gives `forward`'s output bit for bit, for every layer and
//! for a full encoder, at one and two threads, and leaves the state of the
//! last `forward` alone (a backward after an infer is unchanged).

use nn::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random(shape: &[usize], seed: u64) -> Tensor {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let len = shape.iter().product();
    Tensor::from_vec(
        shape,
        (0..len).map(|_| r.random_range(-1.0f32..1.0)).collect(),
    )
}

/// An instance norm with a scale and shift that are not the identity.
fn norm(name: &str, ch: usize, seed: u64) -> InstanceNorm2d {
    let mut n = InstanceNorm2d::new(name, ch);
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    n.weight.value = (0..ch).map(|_| r.random_range(0.5f32..1.5)).collect();
    n.bias.value = (0..ch).map(|_| r.random_range(-0.5f32..0.5)).collect();
    n
}

/// The cpu profile's encoder shape, small: blocks of `channels`, each a
/// strided conv + IN + ELU and one residual unit of two such convs, then
/// Flatten, Linear, LayerNorm, tanh (agent/src/networks.rs).
fn encoder(channels: &[usize], image: usize, features: usize, seed: u64) -> Sequential {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let mut layers: Vec<Box<dyn Module>> = Vec::new();
    let mut in_ch = 3;
    for (b, &ch) in channels.iter().enumerate() {
        layers.push(Box::new(
            Conv2d::new(format!("b{b}.conv0"), in_ch, ch, 2, &mut r).with_input_grad(b > 0),
        ));
        layers.push(Box::new(norm(
            &format!("b{b}.norm0"),
            ch,
            seed + 10 + b as u64,
        )));
        layers.push(Box::new(Elu::new()));
        let body: Vec<Box<dyn Module>> = vec![
            Box::new(Conv2d::new(format!("b{b}.conv1"), ch, ch, 1, &mut r)),
            Box::new(norm(&format!("b{b}.norm1"), ch, seed + 20 + b as u64)),
            Box::new(Elu::new()),
            Box::new(Conv2d::new(format!("b{b}.conv2"), ch, ch, 1, &mut r)),
            Box::new(norm(&format!("b{b}.norm2"), ch, seed + 30 + b as u64)),
            Box::new(Elu::new()),
        ];
        layers.push(Box::new(Residual::new(Box::new(Sequential::new(body)))));
        in_ch = ch;
    }
    let side = image >> channels.len();
    layers.push(Box::new(Flatten::new()));
    layers.push(Box::new(Linear::new(
        "fc",
        in_ch * side * side,
        features,
        &mut r,
    )));
    layers.push(Box::new(LayerNorm::new("fc_norm", features)));
    layers.push(Box::new(Tanh::new()));
    Sequential::new(layers)
}

/// `infer(x) == forward(x)` exactly (compared as bits), at 1 and 2 threads,
/// twice (the second call on reused buffers).
fn assert_infer_is_forward(name: &str, m: &mut dyn Module, x: &Tensor) {
    for threads in [1, 2] {
        crate::with_threads(threads, || {
            let want = m.forward(x).clone();
            for round in 0..2 {
                let got = m.infer(x);
                assert_eq!(got.shape, want.shape, "{name}: shape ({threads} threads)");
                let bits = |t: &Tensor| t.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(got),
                    bits(&want),
                    "{name}: infer differs from forward ({threads} threads, call {round})"
                );
            }
        });
    }
}

#[test]
fn every_layer_infers_what_it_forwards() {
    let mut r = ChaCha8Rng::seed_from_u64(1);
    let image = random(&[5, 4, 9, 7], 2);
    let cases: Vec<(&str, Box<dyn Module>, &Tensor)> = vec![
        (
            "conv s1",
            Box::new(Conv2d::new("c", 4, 6, 1, &mut r)),
            &image,
        ),
        (
            "conv s2",
            Box::new(Conv2d::new("c", 4, 6, 2, &mut r)),
            &image,
        ),
        (
            "conv s3",
            Box::new(Conv2d::new("c", 4, 3, 3, &mut r)),
            &image,
        ),
        ("instance norm", Box::new(norm("n", 4, 3)), &image),
        ("elu", Box::new(Elu::with_alpha(0.7)), &image),
        ("tanh", Box::new(Tanh::new()), &image),
        ("sigmoid", Box::new(Sigmoid::new()), &image),
        ("flatten", Box::new(Flatten::new()), &image),
        (
            "residual conv",
            Box::new(Residual::new(Box::new(Conv2d::new("c", 4, 4, 1, &mut r)))),
            &image,
        ),
        (
            "residual identity",
            Box::new(Residual::new(Box::new(Sequential::new(vec![])))),
            &image,
        ),
        (
            "nested residuals",
            Box::new(Sequential::new(vec![
                Box::new(Residual::new(Box::new(Sequential::new(vec![
                    Box::new(Conv2d::new("c1", 4, 4, 1, &mut r)),
                    Box::new(norm("n1", 4, 4)),
                    Box::new(Residual::new(Box::new(Sequential::new(vec![
                        Box::new(Elu::new()),
                        Box::new(Conv2d::new("c2", 4, 4, 1, &mut r)),
                    ])))),
                    Box::new(Tanh::new()),
                ])))),
                Box::new(Sigmoid::new()),
            ])),
            &image,
        ),
        (
            "conv, linear between, conv",
            Box::new(Sequential::new(vec![
                Box::new(Conv2d::new("c1", 4, 2, 1, &mut r)),
                Box::new(Linear::new("fc", 7, 7, &mut r)),
                Box::new(norm("n", 2, 5)),
                Box::new(Elu::new()),
                Box::new(Conv2d::new("c2", 2, 3, 2, &mut r)),
            ])),
            &image,
        ),
        (
            "empty sequential",
            Box::new(Sequential::new(vec![])),
            &image,
        ),
    ];
    for (name, mut m, x) in cases {
        assert_infer_is_forward(name, m.as_mut(), x);
    }
    let rows = random(&[6, 10], 7);
    let mut rr = ChaCha8Rng::seed_from_u64(8);
    let mut ln = LayerNorm::new("ln", 10);
    ln.weight.value = (0..10).map(|i| 0.5 + i as f32 * 0.1).collect();
    ln.bias.value = (0..10).map(|i| i as f32 * 0.05 - 0.2).collect();
    let flat: Vec<(&str, Box<dyn Module>)> = vec![
        ("linear", Box::new(Linear::new("fc", 10, 4, &mut rr))),
        ("layer norm", Box::new(ln)),
        ("elu rows", Box::new(Elu::new())),
        (
            "mlp",
            Box::new(Sequential::new(vec![
                Box::new(Linear::new("fc0", 10, 8, &mut rr)),
                Box::new(Elu::new()),
                Box::new(Linear::new("fc1", 8, 3, &mut rr)),
                Box::new(Tanh::new()),
            ])),
        ),
    ];
    for (name, mut m) in flat {
        assert_infer_is_forward(name, m.as_mut(), &rows);
    }
}

#[test]
fn encoder_infers_what_it_forwards() {
    // 32x32 frames, blocks of 8/16/16: planes of 16x16, 8x8 and 4x4.
    let mut enc = encoder(&[8, 16, 16], 32, 24, 3);
    let x = random(&[7, 3, 32, 32], 4);
    assert_infer_is_forward("encoder", &mut enc, &x);
    // Another batch size through the same buffers, and one sample.
    assert_infer_is_forward("encoder, batch 3", &mut enc, &random(&[3, 3, 32, 32], 5));
    assert_infer_is_forward("encoder, batch 1", &mut enc, &random(&[1, 3, 32, 32], 6));
}

#[test]
fn infer_leaves_the_last_forward_to_backward() {
    let mut enc = encoder(&[4, 8], 16, 6, 9);
    let x = random(&[3, 3, 16, 16], 10);
    let g = random(&[3, 6], 11);
    let run = |enc: &mut Sequential, between: Option<&Tensor>| {
        zero_grad(enc);
        let y = enc.forward(&x).clone();
        if let Some(z) = between {
            enc.infer(z);
        }
        let dx = enc.backward(&g).clone();
        let mut grads = Vec::new();
        enc.visit_params(&mut |p| grads.extend_from_slice(&p.grad));
        (y, dx, grads)
    };
    let plain = crate::with_threads(1, || run(&mut enc, None));
    // A different batch size too: every forward cache must be untouched.
    let other = random(&[5, 3, 16, 16], 12);
    let with_infer = crate::with_threads(1, || run(&mut enc, Some(&other)));
    assert_eq!(plain.0, with_infer.0);
    assert_eq!(plain.1, with_infer.1, "input gradient");
    assert_eq!(plain.2, with_infer.2, "parameter gradients");
}

#[test]
#[should_panic(expected = "c.weight: input has 3 channels, expected 4")]
fn infer_names_the_layer_on_a_bad_shape() {
    let mut r = ChaCha8Rng::seed_from_u64(13);
    let mut net = Sequential::new(vec![
        Box::new(Conv2d::new("c", 4, 4, 1, &mut r)),
        Box::new(Elu::new()),
    ]);
    net.infer(&random(&[1, 3, 5, 5], 14));
}
