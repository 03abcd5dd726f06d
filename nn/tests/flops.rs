//! `nn::flops` counts 2 per multiply-add of every convolution and linear
//! product, forward, infer and backward, from the layer shapes, on the
//! thread that runs the layer: tests running beside each other each see
//! their own work only.

use nn::*;
use rand::SeedableRng;

#[test]
fn the_flop_count_of_a_small_network_equals_a_hand_count() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    // conv 3 -> 4, 3x3, stride 2 on 8x8 (out 4x4), flatten, linear 64 -> 5.
    let mut net = Sequential::new(vec![
        Box::new(Conv2d::new("c", 3, 4, 2, &mut rng)),
        Box::new(Elu::new()),
        Box::new(Flatten::new()),
        Box::new(Linear::new("fc", 4 * 4 * 4, 5, &mut rng)),
    ]);
    let n = 2;
    let x = Tensor::from_vec([n, 3, 8, 8], vec![0.5; n * 3 * 64]);
    let conv = n * 4 * (4 * 4) * (3 * 9); // multiply-adds of one conv forward
    let fc = n * 64 * 5;
    let f0 = flops();
    net.forward(&x);
    assert_eq!(flops() - f0, 2 * (conv + fc) as u64, "forward");
    let f0 = flops();
    net.infer(&x);
    assert_eq!(flops() - f0, 2 * (conv + fc) as u64, "infer");
    let f0 = flops();
    net.backward(&Tensor::from_vec([n, 5], vec![1.0; n * 5]));
    // Each layer's backward: weight gradient and input gradient, each a
    // product the size of the forward's.
    assert_eq!(flops() - f0, 2 * (2 * conv + 2 * fc) as u64, "backward");
}

/// Work on another thread (another test, say) does not reach this
/// thread's count; the same work here does.
#[test]
fn the_flop_count_belongs_to_the_calling_thread() {
    let run = || {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut fc = Linear::new("fc", 16, 8, &mut rng);
        fc.forward(&Tensor::from_vec([4, 16], vec![0.25; 64]));
    };
    let f0 = flops();
    std::thread::spawn(run).join().unwrap();
    assert_eq!(flops(), f0, "another thread's work");
    run();
    assert_eq!(flops() - f0, 2 * 4 * 16 * 8, "this thread's work");
}
