use rand::Rng;

/// PyTorch's default weight initialisation for conv and linear layers
/// (`kaiming_uniform_(a = sqrt(5))`): uniform on `[-1/sqrt(fan_in), 1/sqrt(fan_in)]`.
pub fn kaiming_uniform<R: Rng + ?Sized>(len: usize, fan_in: usize, rng: &mut R) -> Vec<f32> {
    uniform_fan_in(len, fan_in, rng)
}

/// Uniform on `[-1/sqrt(fan_in), 1/sqrt(fan_in)]` (PyTorch's default bias init).
pub fn uniform_fan_in<R: Rng + ?Sized>(len: usize, fan_in: usize, rng: &mut R) -> Vec<f32> {
    let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
    (0..len).map(|_| rng.random_range(-bound..=bound)).collect()
}
