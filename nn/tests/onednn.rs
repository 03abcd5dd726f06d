//! The oneDNN backend against faer: every layer oneDNN runs (convolutions
//! of every stride and shape the networks use, linear layers above the
//! size threshold) and a small encoder, forward, infer and backward
//! (input and parameter gradients), at 1 and 2 threads, in f32 (relative
//! L2 error at most 1e-5) and bf16 (at most 1e-2).
//!
//! Skipped, with a line on stderr, on a machine without `libdnnl.so.2`
//! (CI installs it with `launch/setup.sh`, so it runs there).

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

fn rel_l2(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len());
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (&g, &w) in got.iter().zip(want) {
        num += f64::from(g - w).powi(2);
        den += f64::from(w).powi(2);
    }
    (num / den.max(1e-30)).sqrt()
}

fn tolerance(p: Precision) -> f64 {
    match p {
        Precision::F32 => 1e-5,
        Precision::Bf16 => 1e-2,
    }
}

fn have_onednn() -> bool {
    match onednn_available() {
        Ok(_) => true,
        Err(e) => {
            eprintln!("skipped: {e}");
            false
        }
    }
}

/// Holds the process's thread count (`nn::set_threads`) for one test at a
/// time: a test that compares two passes bit for bit needs both at the
/// same count.
fn lock_threads() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Everything a forward + backward gives: output, infer output, input
/// gradient and every parameter gradient (concatenated).
struct Pass {
    out: Vec<f32>,
    inferred: Vec<f32>,
    grad_in: Vec<f32>,
    grads: Vec<f32>,
}

fn pass(net: &mut dyn Module, x: &Tensor, gy_seed: u64) -> Pass {
    zero_grad(net);
    let y = net.forward(x).clone();
    let out = y.to_nchw();
    // The output gradient in the output's layout (NHWC after a oneDNN
    // convolution), the same values as on faer.
    let gy = random(&out.shape, gy_seed).to_layout(y.layout);
    let inferred = net.infer(x).to_nchw().data;
    let gi = net.backward(&gy);
    assert_eq!(
        gi.layout, x.layout,
        "the input gradient has the input's layout"
    );
    let grad_in = gi.to_nchw().data;
    let mut grads = Vec::new();
    net.visit_params(&mut |p| grads.extend_from_slice(&p.grad));
    Pass {
        out: out.data,
        inferred,
        grad_in,
        grads,
    }
}

/// Runs `make()`'s network on faer and on oneDNN at `precision` with the
/// same parameters and input, and checks every output of [`pass`].
fn compare_in(
    label: &str,
    make: &dyn Fn() -> Box<dyn Module>,
    x: &Tensor,
    threads: usize,
    layout: Layout,
    bf16_products: bool,
) {
    let _threads = lock_threads();
    set_threads(threads);
    let want = with_backend(Backend::Faer, Precision::F32, || {
        pass(make().as_mut(), x, 7)
    })
    .unwrap();
    let xl = x.to_layout(layout);
    for precision in [Precision::F32, Precision::Bf16] {
        let got =
            with_backend(Backend::OneDnn, precision, || pass(make().as_mut(), &xl, 7)).unwrap();
        let tol = tolerance(precision);
        // With products on oneDNN, bf16 rounding shows in the output: the
        // oneDNN path really ran (agreeing with faer alone would also hold
        // for faer itself).
        // (Without bf16 units, bf16 runs in f32: nothing to see.)
        if bf16_products && precision == Precision::Bf16 && bf16_supported() {
            assert!(
                rel_l2(&got.out, &want.out) > 0.0,
                "{label}: bf16 output equals faer's bit for bit"
            );
        }
        for (what, g, w) in [
            ("forward", &got.out, &want.out),
            ("infer", &got.inferred, &want.out),
            ("input gradient", &got.grad_in, &want.grad_in),
            ("parameter gradients", &got.grads, &want.grads),
        ] {
            let e = rel_l2(g, w);
            assert!(
                e <= tol,
                "{label}, {} threads, {}: {what} relative L2 error {e:.2e} > {tol:.0e}",
                threads,
                precision.name()
            );
        }
    }
    set_threads(1);
}

fn compare(label: &str, make: &dyn Fn() -> Box<dyn Module>, x: &Tensor, threads: usize) {
    compare_in(label, make, x, threads, Layout::Nchw, true);
}

fn conv(c: usize, o: usize, stride: usize, seed: u64) -> Box<dyn Module> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    Box::new(Conv2d::new("conv", c, o, stride, &mut r))
}

#[test]
fn convolutions_agree_with_faer() {
    if !have_onednn() {
        return;
    }
    // (batch, in, out, side, stride): the encoders' first (3 channels,
    // stride 2), strided and unit convolutions, an odd side.
    for &(n, c, o, side, stride) in &[
        (4, 3, 16, 64, 2),
        (3, 16, 32, 32, 2),
        (5, 32, 32, 16, 1),
        (2, 8, 8, 9, 2),
        (2, 6, 5, 7, 1),
    ] {
        for threads in [1, 2] {
            let x = random(&[n, c, side, side], 1);
            for layout in [Layout::Nchw, Layout::Nhwc] {
                compare_in(
                    &format!(
                        "conv {c}->{o} {side}x{side} stride {stride} batch {n} {layout:?} input"
                    ),
                    &|| conv(c, o, stride, 3),
                    &x,
                    threads,
                    layout,
                    true,
                );
            }
        }
    }
}

#[test]
fn first_convolution_without_input_gradient_returns_zeros() {
    if !have_onednn() {
        return;
    }
    let x = random(&[2, 3, 16, 16], 2);
    for precision in [Precision::F32, Precision::Bf16] {
        let (grad_in, weight_grad) = with_backend(Backend::OneDnn, precision, || {
            let mut r = ChaCha8Rng::seed_from_u64(4);
            let mut c = Conv2d::new("c", 3, 8, 2, &mut r).with_input_grad(false);
            let y = c.forward(&x).clone();
            let g = c.backward(&random(&y.shape, 5)).data.clone();
            (g, c.weight.grad.clone())
        })
        .unwrap();
        assert!(grad_in.iter().all(|&v| v == 0.0));
        assert!(weight_grad.iter().any(|&v| v != 0.0));
    }
}

#[test]
fn linear_layers_agree_with_faer() {
    if !have_onednn() {
        return;
    }
    // Above the size threshold (2^21 multiply-adds), so oneDNN runs them:
    // the encoder's FC and a head layer at a large batch.
    for &(rows, i, o) in &[(64, 2048, 256), (320, 256, 256)] {
        for threads in [1, 2] {
            let x = random(&[rows, i], 3);
            compare(
                &format!("linear {i}->{o} rows {rows}"),
                &|| {
                    let mut r = ChaCha8Rng::seed_from_u64(9);
                    Box::new(Linear::new("fc", i, o, &mut r))
                },
                &x,
                threads,
            );
        }
    }
}

/// A small residual encoder as `agent` builds it: strided conv, instance
/// norm, ELU, a residual unit, flatten, linear, layer norm, tanh.
fn encoder(seed: u64) -> Box<dyn Module> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let mut layers: Vec<Box<dyn Module>> = Vec::new();
    let mut in_ch = 3;
    for (b, &ch) in [16usize, 32].iter().enumerate() {
        layers.push(Box::new(
            Conv2d::new(format!("b{b}.conv0"), in_ch, ch, 2, &mut r).with_input_grad(b > 0),
        ));
        layers.push(Box::new(InstanceNorm2d::new(format!("b{b}.norm0"), ch)));
        layers.push(Box::new(Elu::new()));
        let body: Vec<Box<dyn Module>> = vec![
            Box::new(Conv2d::new(format!("b{b}.conv1"), ch, ch, 1, &mut r)),
            Box::new(InstanceNorm2d::new(format!("b{b}.norm1"), ch)),
            Box::new(Elu::new()),
        ];
        layers.push(Box::new(Residual::new(Box::new(Sequential::new(body)))));
        in_ch = ch;
    }
    layers.push(Box::new(Flatten::new()));
    layers.push(Box::new(Linear::new("fc", in_ch * 8 * 8, 256, &mut r)));
    layers.push(Box::new(LayerNorm::new("ln", 256)));
    layers.push(Box::new(Tanh::new()));
    Box::new(Sequential::new(layers))
}

#[test]
fn an_encoder_agrees_with_faer() {
    if !have_onednn() {
        return;
    }
    let x = random(&[8, 3, 32, 32], 6);
    for threads in [1, 2] {
        compare("encoder", &|| encoder(11), &x, threads);
    }
    // A batch that is no power of two.
    let x = random(&[37, 3, 32, 32], 7);
    compare("encoder, batch 37", &|| encoder(12), &x, 2);
    // A batch whose inference runs in chunks (`nn::infer_chunk`, 64 unless
    // NN_INFER_CHUNK says otherwise), the last one short.
    let n = infer_chunk() + 6;
    let x = random(&[n, 3, 32, 32], 8);
    compare(
        &format!("encoder, batch {n} (chunked)"),
        &|| encoder(13),
        &x,
        2,
    );
}

/// Output, inference output and parameter gradients of `net` on 8-bit
/// images, read either through `forward_pixels` / `infer_pixels` or as the
/// f32 tensor `Pixels::to_tensor` gives.
fn pixel_pass(net: &mut dyn Module, px: Pixels<'_>, through_bytes: bool) -> Pass {
    zero_grad(net);
    let mut scratch = Tensor::default();
    let x = {
        let mut x = Tensor::default();
        px.to_tensor(&mut x);
        x
    };
    let y = if through_bytes {
        net.forward_pixels(px, &mut scratch).clone()
    } else {
        net.forward(&x).clone()
    };
    let gy = random(&y.to_nchw().shape, 41).to_layout(y.layout);
    let inferred = if through_bytes {
        net.infer_pixels(px, &mut scratch).to_nchw().data
    } else {
        net.infer(&x).to_nchw().data
    };
    net.backward(&gy);
    let mut grads = Vec::new();
    net.visit_params(&mut |p| grads.extend_from_slice(&p.grad));
    Pass {
        out: y.to_nchw().data,
        inferred,
        grad_in: Vec::new(),
        grads,
    }
}

#[test]
fn pixels_read_by_the_first_convolution_give_what_their_tensor_gives() {
    if !have_onednn() {
        return;
    }
    let _threads = lock_threads();
    set_threads(2);
    // 3 stacked RGB frames (9 channels); one batch under the inference
    // chunk and one over it (chunked, the last chunk short).
    for n in [5, infer_chunk() + 3] {
        let mut r = ChaCha8Rng::seed_from_u64(n as u64);
        let bytes: Vec<u8> = (0..n * 32 * 32 * 9).map(|_| r.random()).collect();
        let px = Pixels::new(&bytes, n, 32, 32, 9);
        let encoder9 = || -> Box<dyn Module> {
            let mut r = ChaCha8Rng::seed_from_u64(21);
            Box::new(Sequential::new(vec![
                Box::new(Conv2d::new("c0", 9, 16, 2, &mut r).with_input_grad(false)),
                Box::new(InstanceNorm2d::new("n0", 16)),
                Box::new(Elu::new()),
                Box::new(Conv2d::new("c1", 16, 16, 1, &mut r)),
                Box::new(Flatten::new()),
                Box::new(Linear::new("fc", 16 * 16 * 16, 8, &mut r)),
            ]))
        };
        for backend in [
            (Backend::Faer, Precision::F32),
            (Backend::OneDnn, Precision::F32),
            (Backend::OneDnn, Precision::Bf16),
        ] {
            let (direct, via_tensor) = with_backend(backend.0, backend.1, || {
                let (mut a, mut b) = (encoder9(), encoder9());
                (
                    pixel_pass(a.as_mut(), px, true),
                    pixel_pass(b.as_mut(), px, false),
                )
            })
            .unwrap();
            // Bit for bit: the bytes are converted as oneDNN converts the
            // f32 tensor (x / 255, rounded to nearest even in bf16).
            let label = format!("batch {n}, {backend:?}");
            assert_eq!(direct.out, via_tensor.out, "{label}: forward");
            assert_eq!(direct.inferred, via_tensor.inferred, "{label}: infer");
            assert_eq!(direct.grads, via_tensor.grads, "{label}: gradients");
            assert!(direct.grads.iter().any(|&g| g != 0.0), "{label}");
        }
    }
    set_threads(1);
}

#[test]
fn instance_norm_on_nhwc_agrees_with_nchw() {
    if !have_onednn() {
        return;
    }
    // An instance norm with a non-trivial scale and shift, then an ELU, on
    // an NHWC input (what follows a oneDNN convolution).
    let make = || -> Box<dyn Module> {
        let mut n = InstanceNorm2d::new("n", 5);
        n.weight.value = vec![0.5, 1.5, 1.0, 2.0, 0.7];
        n.bias.value = vec![0.1, -0.2, 0.0, 0.3, -0.4];
        Box::new(Sequential::new(vec![Box::new(n), Box::new(Elu::new())]))
    };
    let x = random(&[3, 5, 6, 7], 8);
    for threads in [1, 2] {
        compare_in(
            "instance norm + ELU",
            &make,
            &x,
            threads,
            Layout::Nhwc,
            false,
        );
    }
}

#[test]
fn kernels_are_named() {
    if !have_onednn() {
        return;
    }
    with_backend(Backend::OneDnn, Precision::F32, || {
        let _ = conv(8, 8, 1, 1).forward(&random(&[1, 8, 8, 8], 1));
    })
    .unwrap();
    let names = onednn_kernels();
    assert!(
        names.iter().any(|k| k.starts_with("conv fwd f32: ")),
        "{names:?}"
    );
}

#[test]
fn norms_writing_bf16_into_the_next_convolution_change_no_bit() {
    if !have_onednn() {
        return;
    }
    if !bf16_supported() {
        eprintln!("skipped: the CPU has no bf16 units (no bf16 convolutions to stage into)");
        return;
    }
    let _threads = lock_threads();
    set_threads(2);
    // The pixel encoder of configs/walker-pixels.toml, narrower: each norm
    // and its ELU before a convolution write bf16 straight into that
    // convolution's input (the last one before Flatten cannot).
    let make = || -> Box<dyn Module> {
        let mut r = ChaCha8Rng::seed_from_u64(31);
        let mut n0 = InstanceNorm2d::new("n0", 16);
        n0.weight.value = (0..16).map(|i| 0.5 + 0.1 * i as f32).collect();
        n0.bias.value = (0..16).map(|i| 0.05 * i as f32 - 0.4).collect();
        Box::new(Sequential::new(vec![
            Box::new(Conv2d::new("c0", 9, 16, 2, &mut r).with_input_grad(false)),
            Box::new(n0),
            Box::new(Elu::new()),
            Box::new(Conv2d::new("c1", 16, 32, 2, &mut r)),
            Box::new(InstanceNorm2d::new("n1", 32)),
            Box::new(Elu::new()),
            Box::new(Conv2d::new("c2", 32, 32, 1, &mut r)),
            Box::new(InstanceNorm2d::new("n2", 32)),
            Box::new(Elu::new()),
            Box::new(Flatten::new()),
            Box::new(Linear::new("fc", 32 * 8 * 8, 8, &mut r)),
        ]))
    };
    for n in [5, infer_chunk() + 3] {
        let mut r = ChaCha8Rng::seed_from_u64(n as u64 + 100);
        let bytes: Vec<u8> = (0..n * 32 * 32 * 9).map(|_| r.random()).collect();
        let px = Pixels::new(&bytes, n, 32, 32, 9);
        let x = {
            let mut x = Tensor::default();
            px.to_tensor(&mut x);
            x.to_layout(Layout::Nhwc)
        };
        let (staged, plain, runs) = with_backend(Backend::OneDnn, Precision::Bf16, || {
            let before = staged_runs();
            let (mut a, mut b) = (make(), make());
            let staged = (pixel_pass(a.as_mut(), px, true), pass(a.as_mut(), &x, 9));
            let runs = staged_runs() - before;
            let plain =
                without_staging(|| (pixel_pass(b.as_mut(), px, true), pass(b.as_mut(), &x, 9)));
            (staged, plain, runs)
        })
        .unwrap();
        // Per pass (two per model): c1 and c2 read a staged input in the
        // forward and in each inference chunk, and c0, c1, c2 a staged
        // output gradient in the backward. Exact: every other test here that
        // stages holds the thread lock this one holds.
        let chunks = if n > infer_chunk() {
            n.div_ceil(infer_chunk())
        } else {
            1
        };
        let expected = 2 * (2 + 2 * chunks + 3) as u64;
        // Staging needs the primitive's bf16 buffer in plain NHWC. On AMX
        // (brgconv) every one of these convolutions keeps NHWC; with
        // AVX-512-BF16 alone oneDNN 2.6 picks blocked layouts for some
        // (seen: 4 of 14 staged on a Zen 5), which then run unstaged, still
        // bit for bit as checked below.
        let amx = onednn_kernels()
            .iter()
            .any(|k| k.starts_with("conv") && k.contains("amx"));
        if amx {
            assert_eq!(runs, expected, "batch {n}: staged runs");
        } else {
            eprintln!("batch {n}: {runs} of {expected} convolution runs staged (no AMX kernels)");
            assert!(
                (1..=expected).contains(&runs),
                "batch {n}: staged runs {runs}, expected 1 to {expected}"
            );
        }
        for (label, s, p) in [
            ("pixels", &staged.0, &plain.0),
            ("tensor", &staged.1, &plain.1),
        ] {
            assert_eq!(s.out, p.out, "batch {n}, {label}: forward");
            assert_eq!(s.inferred, p.inferred, "batch {n}, {label}: infer");
            assert_eq!(s.grad_in, p.grad_in, "batch {n}, {label}: input gradient");
            assert_eq!(s.grads, p.grads, "batch {n}, {label}: gradients");
            assert!(s.grads.iter().any(|&g| g != 0.0), "batch {n}, {label}");
        }
    }
    set_threads(1);
}
