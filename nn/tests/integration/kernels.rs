//! The public elementwise kernels.

use crate::with_threads;

#[test]
fn bytes_to_unit_scales_every_pixel_on_any_thread_count() {
    // Long enough to be split across two threads, with an odd tail.
    let src: Vec<u8> = (0..200_003u32).map(|i| (i * 7 % 256) as u8).collect();
    for threads in [1, 2] {
        let mut dst = vec![f32::NAN; src.len()];
        with_threads(threads, || nn::bytes_to_unit(&src, &mut dst));
        for (i, (&v, &d)) in src.iter().zip(&dst).enumerate() {
            assert_eq!(
                d,
                f32::from(v) * (1.0 / 255.0),
                "element {i}, {threads} threads"
            );
        }
        assert_eq!(dst[0], 0.0);
        assert!(dst.contains(&1.0));
    }
}

#[test]
#[should_panic(expected = "lengths differ")]
fn bytes_to_unit_rejects_slices_of_other_lengths() {
    nn::bytes_to_unit(&[1, 2, 3], &mut [0.0; 2]);
}
