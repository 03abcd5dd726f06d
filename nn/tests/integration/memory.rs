//! Steady state allocates nothing: after a warm-up pass every buffer keeps
//! its address and capacity.

use nn::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Addresses of the module's output and input gradient: stable buffers mean
/// no reallocation.
fn pass(net: &mut dyn Module, x: &Tensor) -> (usize, usize, usize, usize) {
    let y = net.forward(x);
    let (yp, yc) = (y.data.as_ptr() as usize, y.data.capacity());
    let g = Tensor::from_vec(y.shape.clone(), vec![0.1; y.len()]);
    let dx = net.backward(&g);
    (yp, yc, dx.data.as_ptr() as usize, dx.data.capacity())
}

#[test]
fn steady_state_reuses_every_buffer() {
    let mut r = ChaCha8Rng::seed_from_u64(0);
    let block = Sequential::new(vec![
        Box::new(Conv2d::new("c1", 4, 4, 1, &mut r)),
        Box::new(InstanceNorm2d::new("n1", 4)),
        Box::new(Elu::new()),
    ]);
    let mut net = Sequential::new(vec![
        Box::new(Conv2d::new("stem", 3, 4, 2, &mut r)),
        Box::new(Residual::new(Box::new(block))),
        Box::new(Flatten::new()),
        Box::new(Linear::new("fc", 4 * 4 * 4, 8, &mut r)),
        Box::new(LayerNorm::new("ln", 8)),
        Box::new(Tanh::new()),
        Box::new(Sigmoid::new()),
    ]);
    let x = Tensor::from_vec(
        [2, 3, 8, 8],
        (0..384).map(|i| (i as f32 * 0.37).sin()).collect(),
    );
    let first = pass(&mut net, &x);
    for _ in 0..3 {
        assert_eq!(pass(&mut net, &x), first);
    }
    // A smaller batch fits in the same buffers too.
    let small = Tensor::from_vec([1, 3, 8, 8], x.data[..192].to_vec());
    let (yp, _, dxp, _) = pass(&mut net, &small);
    assert_eq!((yp, dxp), (first.0, first.2));
}
