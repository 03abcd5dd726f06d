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

/// A global allocator that counts the allocations of threads that ask for it.
mod counter {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;
    use std::sync::atomic::{AtomicUsize, Ordering};

    pub struct CountingAllocator;
    static COUNT: AtomicUsize = AtomicUsize::new(0);
    thread_local! {
        static ON: Cell<bool> = const { Cell::new(false) };
    }

    fn note() {
        // try_with: the thread-local may be gone while a thread exits.
        if ON.try_with(Cell::get).unwrap_or(false) {
            COUNT.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Allocations made on this thread while running `f`.
    pub fn allocations_in(f: impl FnOnce()) -> usize {
        ON.with(|on| on.set(true));
        let before = COUNT.load(Ordering::Relaxed);
        f();
        let n = COUNT.load(Ordering::Relaxed) - before;
        ON.with(|on| on.set(false));
        n
    }

    // SAFETY: every call goes to the system allocator unchanged; counting is
    // only a side effect.
    unsafe impl GlobalAlloc for CountingAllocator {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            note();
            // SAFETY: the caller upholds alloc's contract, passed on as is.
            unsafe { System.alloc(layout) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: ptr came from System.alloc/realloc with this layout.
            unsafe { System.dealloc(ptr, layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            note();
            // SAFETY: as for alloc and dealloc.
            unsafe { System.realloc(ptr, layout, new_size) }
        }
    }
}

#[global_allocator]
static ALLOCATOR: counter::CountingAllocator = counter::CountingAllocator;

#[test]
fn steady_state_training_step_allocates_nothing() {
    let mut r = ChaCha8Rng::seed_from_u64(1);
    let block = Sequential::new(vec![
        Box::new(Conv2d::new("c1", 4, 4, 1, &mut r)),
        Box::new(InstanceNorm2d::new("n1", 4)),
        Box::new(Elu::new()),
    ]);
    let mut net = Sequential::new(vec![
        Box::new(Conv2d::new("stem", 3, 4, 2, &mut r).with_input_grad(false)),
        Box::new(Residual::new(Box::new(block))),
        Box::new(Flatten::new()),
        Box::new(Linear::new("fc", 4 * 64 * 64, 6, &mut r)),
        Box::new(LayerNorm::new("ln", 6)),
        Box::new(Tanh::new()),
    ]);
    let mut adam = Adam::new(1e-3, 0.9, 0.999, 1e-8);
    // 128x128 makes [4, 4, 64, 64] activations: big enough for the
    // multi-threaded paths of the norms and activations too.
    let x = Tensor::from_vec(
        [4, 3, 128, 128],
        (0..4 * 3 * 128 * 128)
            .map(|i| (i as f32 * 0.11).cos())
            .collect(),
    );
    let target = Tensor::from_vec([4, 6], vec![1.0 / 6.0; 24]);
    let mut grad = Tensor::default();
    let mut rows = [0.0f32; 4];
    let mut bce_grad = [0.0f32; 24];
    let labels = [1.0f32; 24];
    let mut step = |net: &mut Sequential| {
        zero_grad(net);
        let y = net.forward(&x);
        softmax_cross_entropy(y, &target, &mut grad, &mut rows);
        sigmoid_bce_with_logits(&y.data, &labels, &mut bce_grad);
        net.backward(&grad);
        clip_grad_global_norm(net, 1.0);
        adam.step(net);
    };
    // The probe: the counter does count.
    assert!(counter::allocations_in(|| drop(std::hint::black_box(vec![0u8; 16]))) > 0);
    // One thread: nothing at all.
    let single = crate::with_threads(1, || {
        step(&mut net);
        counter::allocations_in(|| {
            for _ in 0..3 {
                step(&mut net);
            }
        })
    });
    assert_eq!(
        single, 0,
        "1 thread: {single} allocations in 3 steady-state steps"
    );
    // Two threads: our buffers are reused just the same (the calling thread
    // runs a share of every parallel region). Rayon's global job queue itself
    // allocates one block per 63 jobs injected from outside its pool, so
    // the 24 parallel regions of 3 steps may show one such block; a
    // per-call allocation anywhere would show dozens.
    let two = crate::with_threads(2, || {
        step(&mut net);
        counter::allocations_in(|| {
            for _ in 0..3 {
                step(&mut net);
            }
        })
    });
    assert!(
        two <= 1,
        "2 threads: {two} allocations in 3 steady-state steps"
    );
}

#[test]
fn steady_state_infer_allocates_nothing() {
    let mut r = ChaCha8Rng::seed_from_u64(2);
    let block = Sequential::new(vec![
        Box::new(Conv2d::new("c1", 4, 4, 1, &mut r)),
        Box::new(InstanceNorm2d::new("n1", 4)),
        Box::new(Elu::new()),
    ]);
    let mut net = Sequential::new(vec![
        Box::new(Conv2d::new("stem", 3, 4, 2, &mut r)),
        Box::new(InstanceNorm2d::new("n0", 4)),
        Box::new(Elu::new()),
        Box::new(Residual::new(Box::new(block))),
        Box::new(Flatten::new()),
        Box::new(Linear::new("fc", 4 * 16 * 16, 6, &mut r)),
        Box::new(LayerNorm::new("ln", 6)),
        Box::new(Tanh::new()),
    ]);
    let x = Tensor::from_vec(
        [4, 3, 32, 32],
        (0..4 * 3 * 32 * 32)
            .map(|i| (i as f32 * 0.13).sin())
            .collect(),
    );
    let small = Tensor::from_vec([1, 3, 32, 32], x.data[..3 * 32 * 32].to_vec());
    for threads in [1, 2] {
        let n = crate::with_threads(threads, || {
            net.infer(&x);
            let address = net.infer(&x).data.as_ptr();
            let n = counter::allocations_in(|| {
                for _ in 0..3 {
                    std::hint::black_box(net.infer(&x));
                    std::hint::black_box(net.infer(&small));
                }
            });
            assert_eq!(net.infer(&x).data.as_ptr(), address, "output buffer reused");
            n
        });
        // Two threads: rayon's job queue may allocate one block (see above).
        assert!(
            n <= usize::from(threads > 1),
            "{threads} threads: {n} allocations in 6 steady-state infers"
        );
    }
}
