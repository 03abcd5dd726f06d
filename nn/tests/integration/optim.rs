use nn::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[test]
fn adam_matches_hand_computed_steps() {
    let mut m = Linear::new("fc", 1, 1, &mut ChaCha8Rng::seed_from_u64(0));
    m.weight.value = vec![1.0];
    m.bias.value = vec![0.0];
    let mut adam = Adam::new(0.1, 0.9, 0.999, 1e-8);
    let grads = [0.5f32, -0.2, 0.3];
    let (mut w, mut mo, mut v) = (1.0f64, 0.0f64, 0.0f64);
    for (t, &g) in grads.iter().enumerate() {
        m.weight.grad = vec![g];
        m.bias.grad = vec![0.0];
        adam.step(&mut m);
        let g = f64::from(g);
        mo = 0.9 * mo + 0.1 * g;
        v = 0.999 * v + 0.001 * g * g;
        let t = (t + 1) as i32;
        let mhat = mo / (1.0 - 0.9f64.powi(t));
        let vhat = v / (1.0 - 0.999f64.powi(t));
        w -= 0.1 * mhat / (vhat.sqrt() + 1e-8);
        assert!(
            (f64::from(m.weight.value[0]) - w).abs() < 1e-6,
            "step {t}: {} vs {w}",
            m.weight.value[0]
        );
    }
    assert_eq!(adam.steps("fc.weight"), 3);
    // A zero gradient from the start leaves the bias in place.
    assert_eq!(m.bias.value, [0.0]);
}

#[test]
fn adam_state_round_trip_resumes_identically() {
    let make = || Linear::new("fc", 3, 2, &mut ChaCha8Rng::seed_from_u64(1));
    let mut a = make();
    let mut adam = Adam::new(0.01, 0.9, 0.999, 1e-8);
    let set = |m: &mut Linear, s: f32| {
        m.weight
            .grad
            .iter_mut()
            .enumerate()
            .for_each(|(i, g)| *g = s * (i as f32 - 2.0));
        m.bias.grad.iter_mut().for_each(|g| *g = s);
    };
    set(&mut a, 1.0);
    adam.step(&mut a);
    let (tensors, meta) = adam.state_tensors();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("adam.safetensors");
    write_tensors(&path, &tensors, Some(meta)).unwrap();
    let mut b = make();
    b.weight.value = a.weight.value.clone();
    b.bias.value = a.bias.value.clone();
    let (t, meta) = read_tensors(&path).unwrap();
    let mut adam_b = Adam::new(0.01, 0.9, 0.999, 1e-8);
    adam_b.load_state_tensors(&t, &meta).unwrap();
    set(&mut a, -0.5);
    set(&mut b, -0.5);
    adam.step(&mut a);
    adam_b.step(&mut b);
    assert_eq!(a.weight.value, b.weight.value);
    assert_eq!(adam_b.steps("fc.bias"), 2);
}

#[test]
fn clipping_scales_to_max_norm_and_reports_the_norm() {
    let mut m = Linear::new("fc", 2, 2, &mut ChaCha8Rng::seed_from_u64(2));
    m.weight.grad = vec![3.0, 0.0, 0.0, 0.0];
    m.bias.grad = vec![0.0, 4.0];
    let norm = clip_grad_global_norm(&mut m, 1.0);
    assert!((norm - 5.0).abs() < 1e-6);
    let after = global_grad_norm(&[&m]);
    assert!((after - 1.0).abs() < 1e-5, "{after}");
    assert!((m.weight.grad[0] - 0.6).abs() < 1e-5);
    // Below the threshold nothing changes.
    let norm = clip_grad_global_norm(&mut m, 10.0);
    assert!((norm - 1.0).abs() < 1e-5);
    assert!((m.bias.grad[1] - 0.8).abs() < 1e-5);
}

#[test]
fn clipping_many_shares_one_norm() {
    let mut a = Linear::new("a", 1, 1, &mut ChaCha8Rng::seed_from_u64(3));
    let mut b = Linear::new("b", 1, 1, &mut ChaCha8Rng::seed_from_u64(4));
    a.weight.grad = vec![3.0];
    a.bias.grad = vec![0.0];
    b.weight.grad = vec![4.0];
    b.bias.grad = vec![0.0];
    let norm = clip_grad_global_norm_many(&mut [&mut a, &mut b], 2.5);
    assert!((norm - 5.0).abs() < 1e-6);
    assert!((a.weight.grad[0] - 1.5).abs() < 1e-5 && (b.weight.grad[0] - 2.0).abs() < 1e-5);
}

#[test]
fn adam_minimises_a_quadratic() {
    let mut m = Linear::new("fc", 4, 1, &mut ChaCha8Rng::seed_from_u64(5));
    let x = Tensor::from_vec([1, 4], vec![1.0, -1.0, 0.5, 2.0]);
    let mut adam = Adam::new(0.05, 0.9, 0.999, 1e-8);
    let mut last = f32::MAX;
    for _ in 0..300 {
        zero_grad(&mut m);
        let y = m.forward(&x).data[0];
        last = (y - 3.0) * (y - 3.0);
        m.backward(&Tensor::from_vec([1, 1], vec![2.0 * (y - 3.0)]));
        adam.step(&mut m);
    }
    assert!(last < 1e-4, "loss {last}");
}
