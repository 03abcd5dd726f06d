//! Times the cpu profile's encoder (64x64x3, blocks of 16/32/32 channels with
//! 3 convs each, FC 256 + layer norm, batch 64) and its layers: forward and
//! forward+backward, per thread count. Prints one JSON line per figure.
//!
//! `target/release/examples/bench_conv [batch] [image] [repeats]`
//!
//! One-thread figures are this thread's CPU time (robust on a shared
//! machine); two-thread figures are wall time.

use nn::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

fn encoder(
    channels: &[usize],
    convs_per_block: usize,
    image: usize,
    features: usize,
    rng: &mut ChaCha8Rng,
) -> Sequential {
    let mut layers: Vec<Box<dyn Module>> = Vec::new();
    let mut in_ch = 3;
    let mut side = image;
    for (b, &ch) in channels.iter().enumerate() {
        let first =
            Conv2d::new(format!("block{b}.conv0"), in_ch, ch, 2, rng).with_input_grad(b > 0);
        layers.push(Box::new(first));
        layers.push(Box::new(InstanceNorm2d::new(format!("block{b}.norm0"), ch)));
        layers.push(Box::new(Elu::new()));
        let mut inner: Vec<Box<dyn Module>> = Vec::new();
        for c in 1..convs_per_block {
            inner.push(Box::new(Conv2d::new(
                format!("block{b}.conv{c}"),
                ch,
                ch,
                1,
                rng,
            )));
            inner.push(Box::new(InstanceNorm2d::new(
                format!("block{b}.norm{c}"),
                ch,
            )));
            inner.push(Box::new(Elu::new()));
        }
        layers.push(Box::new(Residual::new(Box::new(Sequential::new(inner)))));
        in_ch = ch;
        side /= 2;
    }
    layers.push(Box::new(Flatten::new()));
    layers.push(Box::new(Linear::new(
        "fc",
        in_ch * side * side,
        features,
        rng,
    )));
    layers.push(Box::new(LayerNorm::new("ln", features)));
    Sequential::new(layers)
}

/// CPU time of the calling thread in ns (from /proc; the scheduler's own
/// accounting, so other processes on the machine do not inflate it).
fn thread_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

/// Mean milliseconds per call: CPU time of this thread with one thread
/// (robust to a loaded machine), wall time otherwise.
fn time_ms(repeats: usize, mut f: impl FnMut()) -> f64 {
    f();
    let single = threads() == 1;
    let (start, cpu) = (Instant::now(), thread_cpu_ns());
    for _ in 0..repeats {
        f();
    }
    if single {
        (thread_cpu_ns() - cpu) as f64 / 1e6 / repeats as f64
    } else {
        start.elapsed().as_secs_f64() * 1e3 / repeats as f64
    }
}

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("numbers"))
        .collect();
    let batch = args.first().copied().unwrap_or(64);
    let image = args.get(1).copied().unwrap_or(64);
    let repeats = args.get(2).copied().unwrap_or(5);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let x = Tensor::from_vec(
        [batch, 3, image, image],
        (0..batch * 3 * image * image)
            .map(|i| ((i % 251) as f32 / 125.0) - 1.0)
            .collect(),
    );
    // NN_BACKEND / NN_PRECISION pick the backend (faer by default).
    let backend = select_backend(BackendRequest::Faer, Precision::Bf16).expect("backend");
    eprintln!("bench_conv: {}", backend.detail);
    for threads in [1, 2] {
        set_threads(threads);
        let mut net = encoder(&[16, 32, 32], 3, image, 256, &mut rng);
        let fwd = time_ms(repeats, || {
            net.forward(&x);
        });
        let infer = time_ms(repeats, || {
            net.infer(&x);
        });
        let g = Tensor::from_vec([batch, 256], vec![0.01; batch * 256]);
        let fwd_bwd = time_ms(repeats, || {
            net.forward(&x);
            net.backward(&g);
        });
        println!(
            "{{\"what\":\"encoder 16/32/32 x3\",\"backend\":\"{}\",\"batch\":{batch},\"image\":{image},\"threads\":{threads},\"forward_ms\":{fwd:.2},\"infer_ms\":{infer:.2},\"forward_backward_ms\":{fwd_bwd:.2}}}",
            backend.detail
        );
        for (what, shape) in [
            ("[64,16,32,32]", [batch, 16, image / 2, image / 2]),
            ("[64,32,16,16]", [batch, 32, image / 4, image / 4]),
        ] {
            let t = Tensor::from_vec(
                shape,
                (0..shape.iter().product::<usize>())
                    .map(|i| ((i % 97) as f32 / 48.0) - 1.0)
                    .collect(),
            );
            let mut norm = InstanceNorm2d::new("n", shape[1]);
            let mut elu = Elu::new();
            let mut res = Residual::new(Box::new(Sequential::new(vec![])));
            let mut flat = Flatten::new();
            for (name, m) in [
                ("instance_norm", &mut norm as &mut dyn Module),
                ("elu", &mut elu),
                ("residual(identity)", &mut res),
                ("flatten", &mut flat),
            ] {
                let f = time_ms(repeats, || {
                    m.forward(&t);
                });
                let inf = time_ms(repeats, || {
                    m.infer(&t);
                });
                let go = m.forward(&t).clone();
                let fb = time_ms(repeats, || {
                    m.forward(&t);
                    m.backward(&go);
                });
                println!(
                    "{{\"what\":\"{name} {what}\",\"threads\":{threads},\"forward_ms\":{f:.2},\"infer_ms\":{inf:.2},\"forward_backward_ms\":{fb:.2}}}"
                );
            }
            let mut norm_elu = Sequential::new(vec![
                Box::new(InstanceNorm2d::new("n", shape[1])),
                Box::new(Elu::new()),
            ]);
            let f = time_ms(repeats, || {
                norm_elu.forward(&t);
            });
            let inf = time_ms(repeats, || {
                norm_elu.infer(&t);
            });
            println!(
                "{{\"what\":\"instance_norm+elu {what}\",\"threads\":{threads},\"forward_ms\":{f:.2},\"infer_ms\":{inf:.2}}}"
            );
        }
        if threads == 1 {
            // The three products of a 16->16 stride-1 conv at 32x32, per sample chunk, x batch.
            let (o, k, cols) = (16usize, 144usize, 1024usize);
            let w = vec![0.5f32; o * k];
            let c = vec![0.25f32; k * cols];
            let gmat = vec![0.1f32; o * cols];
            let mut out = vec![0.0f32; o * cols];
            let mut dw = vec![0.0f32; o * k];
            let mut dcols = vec![0.0f32; k * cols];
            let fwd = time_ms(repeats, || {
                (0..batch).for_each(|_| gemm(&mut out, o, cols, k, &w, false, &c, false, false))
            });
            let dwt = time_ms(repeats, || {
                (0..batch).for_each(|_| gemm(&mut dw, o, k, cols, &gmat, false, &c, true, true))
            });
            let dct = time_ms(repeats, || {
                (0..batch).for_each(|_| gemm(&mut dcols, k, cols, o, &w, true, &gmat, false, false))
            });
            println!(
                "{{\"what\":\"conv 16->16 s1 32x32 products x{batch}\",\"forward_ms\":{fwd:.2},\"weight_grad_ms\":{dwt:.2},\"col_grad_ms\":{dct:.2}}}"
            );
        }
        // Single layers at their sizes in this encoder.
        let mut side = image;
        let mut in_ch = 3;
        for &ch in &[16usize, 32, 32] {
            for (stride, cin) in [(2, in_ch), (1, ch)] {
                let out_side = side / 2;
                let input = if stride == 2 {
                    Tensor::zeros([batch, cin, side, side])
                } else {
                    Tensor::zeros([batch, cin, out_side, out_side])
                };
                let mut conv = Conv2d::new("c", cin, ch, stride, &mut rng);
                let f = time_ms(repeats, || {
                    conv.forward(&input);
                });
                let inf = time_ms(repeats, || {
                    conv.infer(&input);
                });
                let go = Tensor::zeros([batch, ch, out_side, out_side]);
                let fb = time_ms(repeats, || {
                    conv.forward(&input);
                    conv.backward(&go);
                });
                println!(
                    "{{\"what\":\"conv {cin}->{ch} s{stride} at {}x{}\",\"threads\":{threads},\"forward_ms\":{f:.2},\"infer_ms\":{inf:.2},\"forward_backward_ms\":{fb:.2}}}",
                    input.shape[2], input.shape[3]
                );
            }
            in_ch = ch;
            side /= 2;
        }
    }
}
