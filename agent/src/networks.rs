//! The paper's networks (section 7.5), built from one [`NetworkConfig`] for
//! every profile.
//!
//! # Encoder (the shared torso)
//!
//! Input: `[N, 3k, S, S]` frames scaled to `[0, 1]` (`k` = `env.frame_stack`
//! stacked RGB frames, oldest first; 3 channels without stacking). One
//! block per entry `C` of `encoder_channels`, each of `convs_per_block` 3x3
//! convolutions:
//!
//! ```text
//! block b:  conv(stride 2, -> C) -> InstanceNorm -> ELU
//!           then (convs_per_block - 1) / 2 residual units, each
//!           x + [conv -> InstanceNorm -> ELU -> conv -> InstanceNorm -> ELU](x)
//! then      Flatten -> Linear(C_last * (S / 2^blocks)^2 -> feature_dim) -> LayerNorm -> tanh
//! ```
//!
//! `convs_per_block` must be odd; 5 with channels `[64, 128, 256, 512]` is
//! the paper's twenty convolutional layers. The tanh after the layer norm
//! bounds the features (as Acme's layer-norm torsos do), which keeps the
//! single-layer discriminator on them well scaled.
//!
//! # Heads
//!
//! Three-layer MLPs with ELU between layers (`head_hidden` sets the hidden
//! widths, the paper's `[1024, 1024]`):
//! - critic: `[features ++ action] -> hidden -> atoms` logits of the
//!   categorical return distribution;
//! - policy: `features -> hidden -> action_dim -> tanh`, on the critic
//!   torso's features with the gradient stopped (the policy never trains the
//!   torso; Acme's pixel D4PG does the same).
//!
//! The discriminator head is `Linear(features -> 1)` (logit; `D = sigmoid`),
//! or with `discriminator_layers = L > 1`, `L - 1` hidden layers of
//! `discriminator_hidden` units with ELU first.

use crate::AgentError;
use nn::{
    Conv2d, Elu, Flatten, InstanceNorm2d, LayerNorm, Linear, Module, Residual, Sequential, Tanh,
    Tensor,
};
use protocol::config::{Config, NetworkConfig, Observation, Task};
use rand::Rng;

/// Action dimensions of the Jaco arm (6 arm joints + 3 fingers).
pub const STACK_ACTION_DIM: usize = 9;
/// Action dimensions of the planar walker.
pub const WALKER_ACTION_DIM: usize = 6;

/// The action dimension of a task.
pub fn action_dim(task: Task) -> usize {
    match task {
        Task::Stack => STACK_ACTION_DIM,
        Task::Walker => WALKER_ACTION_DIM,
    }
}

/// What the networks take in, and how observation bytes become a tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObsSpec {
    /// `stack` RGB u8 frames stacked along the channels, `[S, S, 3 * stack]`
    /// (NHWC, row 0 at the top; each pixel holds the oldest frame's RGB
    /// first, see [`crate::FrameStacker`]), fed to the residual [`encoder`]
    /// as NCHW in `[0, 1]`. `stack = 1` is one RGB frame `[S, S, 3]`.
    Pixels { size: usize, stack: usize },
    /// `dim` f32 values, little-endian, fed to the [`state_encoder`].
    State { dim: usize },
}

impl ObsSpec {
    /// The observation of a run configuration (`env.observation`,
    /// `env.frame_stack`).
    pub fn from_config(config: &Config) -> Self {
        match config.env.observation {
            Observation::Pixels => ObsSpec::Pixels {
                size: config.env.image_size as usize,
                stack: config.frame_stack(),
            },
            Observation::State => ObsSpec::State {
                dim: protocol::config::state_dim(config.env.task),
            },
        }
    }

    /// Bytes of one observation (for frames, all `stack` of them).
    pub fn bytes(&self) -> usize {
        match *self {
            ObsSpec::Pixels { size, stack } => size * size * 3 * stack,
            ObsSpec::State { dim } => dim * 4,
        }
    }

    /// Frames per observation (1 for a state vector).
    pub fn stack(&self) -> usize {
        match *self {
            ObsSpec::Pixels { stack, .. } => stack,
            ObsSpec::State { .. } => 1,
        }
    }

    /// The input tensor's shape for `n` observations.
    pub fn shape(&self, n: usize) -> Vec<usize> {
        match *self {
            ObsSpec::Pixels { size, stack } => vec![n, 3 * stack, size, size],
            ObsSpec::State { dim } => vec![n, dim],
        }
    }

    /// Converts `n` observations (`n * bytes()` bytes) into the networks'
    /// input, reusing `out`'s allocation.
    pub fn to_tensor(&self, obs: &[u8], n: usize, out: &mut Tensor) {
        match *self {
            ObsSpec::Pixels { size, stack } => frames_to_tensor(obs, n, size, 3 * stack, out),
            ObsSpec::State { dim } => states_to_tensor(obs, n, dim, out),
        }
    }

    /// `net.forward` on `n` observations: frames through
    /// [`Module::forward_pixels`] (on oneDNN the first convolution reads
    /// the bytes, `scratch` untouched), states through [`Self::to_tensor`]
    /// into `scratch`.
    pub fn forward<'a>(
        &self,
        net: &'a mut dyn Module,
        obs: &[u8],
        n: usize,
        scratch: &mut Tensor,
    ) -> &'a Tensor {
        match *self {
            ObsSpec::Pixels { size, stack } => {
                net.forward_pixels(nn::Pixels::new(obs, n, size, size, 3 * stack), scratch)
            }
            ObsSpec::State { dim } => {
                states_to_tensor(obs, n, dim, scratch);
                net.forward(scratch)
            }
        }
    }

    /// `net.infer` on `n` observations, as [`Self::forward`] is `forward`.
    pub fn infer<'a>(
        &self,
        net: &'a mut dyn Module,
        obs: &[u8],
        n: usize,
        scratch: &mut Tensor,
    ) -> &'a Tensor {
        match *self {
            ObsSpec::Pixels { size, stack } => {
                net.infer_pixels(nn::Pixels::new(obs, n, size, size, 3 * stack), scratch)
            }
            ObsSpec::State { dim } => {
                states_to_tensor(obs, n, dim, scratch);
                net.infer(scratch)
            }
        }
    }
}

/// Converts `n` state vectors of `dim` little-endian f32 into `[N, dim]`.
pub fn states_to_tensor(obs: &[u8], n: usize, dim: usize, out: &mut Tensor) {
    assert_eq!(
        obs.len(),
        n * dim * 4,
        "states: expected {n} vectors of {dim} f32"
    );
    out.resize(&[n, dim]);
    for (v, b) in out.data.iter_mut().zip(obs.chunks_exact(4)) {
        *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    }
}

/// Writes a state vector as observation bytes (little-endian f32), the
/// inverse of [`states_to_tensor`] for one observation.
pub fn state_to_bytes(state: &[f32], out: &mut [u8]) {
    assert_eq!(out.len(), state.len() * 4, "state bytes");
    for (b, v) in out.chunks_exact_mut(4).zip(state) {
        b.copy_from_slice(&v.to_le_bytes());
    }
}

/// Checks the torso's shape against the observation.
pub fn check_torso_config(net: &NetworkConfig, obs: ObsSpec) -> Result<(), AgentError> {
    match obs {
        ObsSpec::Pixels { size, .. } => check_encoder_config(net, size as u32),
        ObsSpec::State { .. } if net.feature_dim == 0 => Err(AgentError::Config {
            field: "network.feature_dim",
            value: "0".into(),
            reason: "must be at least 1",
        }),
        ObsSpec::State { .. } => Ok(()),
    }
}

/// The torso for an observation: the residual [`encoder`] on frames, or
/// the [`state_encoder`] on state vectors.
pub fn torso<R: Rng + ?Sized>(
    prefix: &str,
    net: &NetworkConfig,
    obs: ObsSpec,
    rng: &mut R,
) -> Sequential {
    match obs {
        ObsSpec::Pixels { size, stack } => encoder(prefix, net, size as u32, 3 * stack, rng),
        ObsSpec::State { dim } => state_encoder(prefix, dim, net.feature_dim, rng),
    }
}

/// The torso on a state vector: `Linear(dim -> feature_dim) -> LayerNorm
/// -> tanh` (the first layer of Acme's layer-norm MLPs), parameters named
/// `{prefix}.fc.*` and `{prefix}.fc_norm.*` like the frame encoder's last
/// layer. The heads are the same MLPs as on frames.
pub fn state_encoder<R: Rng + ?Sized>(
    prefix: &str,
    dim: usize,
    feature_dim: usize,
    rng: &mut R,
) -> Sequential {
    Sequential::new(vec![
        Box::new(Linear::new(format!("{prefix}.fc"), dim, feature_dim, rng)),
        Box::new(LayerNorm::new(format!("{prefix}.fc_norm"), feature_dim)),
        Box::new(Tanh::new()),
    ])
}

/// Checks the encoder shape against the frame size.
pub fn check_encoder_config(net: &NetworkConfig, image_size: u32) -> Result<(), AgentError> {
    if net.convs_per_block.is_multiple_of(2) {
        return Err(AgentError::Config {
            field: "network.convs_per_block",
            value: net.convs_per_block.to_string(),
            reason: "must be odd: one strided convolution plus residual pairs",
        });
    }
    let down = 1usize << net.encoder_channels.len();
    if net.encoder_channels.is_empty()
        || !(image_size as usize).is_multiple_of(down)
        || image_size == 0
    {
        return Err(AgentError::Config {
            field: "env.image_size",
            value: image_size.to_string(),
            reason: "must be a positive multiple of 2^(number of encoder blocks)",
        });
    }
    if net.feature_dim == 0 {
        return Err(AgentError::Config {
            field: "network.feature_dim",
            value: "0".into(),
            reason: "must be at least 1",
        });
    }
    Ok(())
}

/// Builds the residual encoder (see the module docs) on frames of
/// `in_channels` channels (3 per stacked RGB frame), with parameters named
/// `{prefix}.block{b}.conv{i}.*`, `{prefix}.block{b}.norm{i}.*`,
/// `{prefix}.fc.*` and `{prefix}.fc_norm.*`.
pub fn encoder<R: Rng + ?Sized>(
    prefix: &str,
    net: &NetworkConfig,
    image_size: u32,
    in_channels: usize,
    rng: &mut R,
) -> Sequential {
    let mut layers: Vec<Box<dyn Module>> = Vec::new();
    let mut in_ch = in_channels;
    for (b, &ch) in net.encoder_channels.iter().enumerate() {
        let p = format!("{prefix}.block{b}");
        let first = Conv2d::new(format!("{p}.conv0"), in_ch, ch, 2, rng).with_input_grad(b > 0);
        layers.push(Box::new(first));
        layers.push(Box::new(InstanceNorm2d::new(format!("{p}.norm0"), ch)));
        layers.push(Box::new(Elu::new()));
        for unit in 0..(net.convs_per_block - 1) / 2 {
            let i = 1 + 2 * unit;
            let j = i + 1;
            let body: Vec<Box<dyn Module>> = vec![
                Box::new(Conv2d::new(format!("{p}.conv{i}"), ch, ch, 1, rng)),
                Box::new(InstanceNorm2d::new(format!("{p}.norm{i}"), ch)),
                Box::new(Elu::new()),
                Box::new(Conv2d::new(format!("{p}.conv{j}"), ch, ch, 1, rng)),
                Box::new(InstanceNorm2d::new(format!("{p}.norm{j}"), ch)),
                Box::new(Elu::new()),
            ];
            layers.push(Box::new(Residual::new(Box::new(Sequential::new(body)))));
        }
        in_ch = ch;
    }
    let side = image_size as usize >> net.encoder_channels.len();
    layers.push(Box::new(Flatten::new()));
    layers.push(Box::new(Linear::new(
        format!("{prefix}.fc"),
        in_ch * side * side,
        net.feature_dim,
        rng,
    )));
    layers.push(Box::new(LayerNorm::new(
        format!("{prefix}.fc_norm"),
        net.feature_dim,
    )));
    layers.push(Box::new(Tanh::new()));
    Sequential::new(layers)
}

/// An MLP `in -> hidden... -> out` with ELU between layers, parameters
/// named `{prefix}.fc{i}.*`; `tanh_output` appends a tanh.
pub fn mlp<R: Rng + ?Sized>(
    prefix: &str,
    input: usize,
    hidden: &[usize],
    output: usize,
    tanh_output: bool,
    rng: &mut R,
) -> Sequential {
    let mut layers: Vec<Box<dyn Module>> = Vec::new();
    let mut width = input;
    for (i, &h) in hidden.iter().enumerate() {
        layers.push(Box::new(Linear::new(
            format!("{prefix}.fc{i}"),
            width,
            h,
            rng,
        )));
        layers.push(Box::new(Elu::new()));
        width = h;
    }
    layers.push(Box::new(Linear::new(
        format!("{prefix}.fc{}", hidden.len()),
        width,
        output,
        rng,
    )));
    if tanh_output {
        layers.push(Box::new(Tanh::new()));
    }
    Sequential::new(layers)
}

/// The discriminator head on features: `discriminator_layers` linear layers
/// ending in one logit.
pub fn discriminator_head<R: Rng + ?Sized>(
    prefix: &str,
    feature_dim: usize,
    layers: usize,
    hidden: usize,
    rng: &mut R,
) -> Sequential {
    let hidden_widths = vec![hidden; layers.saturating_sub(1)];
    mlp(prefix, feature_dim, &hidden_widths, 1, false, rng)
}

/// Converts `n` u8 frames of `channels` channels (`[N, S, S, C]`, row 0 at
/// the top, as the renderer writes RGB frames; `C = 3k` for `k` stacked
/// frames) into a tensor `[N, C, S, S]` scaled to `[0, 1]` (NCHW on faer,
/// NHWC, the frames' own order, when oneDNN runs the convolutions), reusing
/// `out`'s allocation.
pub fn frames_to_tensor(frames: &[u8], n: usize, size: usize, channels: usize, out: &mut Tensor) {
    nn::Pixels::new(frames, n, size, size, channels).to_tensor(out);
}

/// Copies every parameter value of `src` into `dst` (same architecture,
/// possibly other names), in visiting order. Allocates nothing.
pub fn copy_params(src: &dyn Module, dst: &mut dyn Module) {
    let mut i = 0;
    dst.visit_params_mut(&mut |d| {
        let mut j = 0;
        src.visit_params(&mut |s| {
            if j == i {
                assert_eq!(s.shape, d.shape, "copy_params: {} vs {}", s.name, d.name);
                d.value.copy_from_slice(&s.value);
            }
            j += 1;
        });
        i += 1;
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn paper_encoder_has_twenty_convolutions() {
        let net = NetworkConfig {
            encoder_channels: vec![64, 128, 256, 512],
            convs_per_block: 5,
            feature_dim: 2048,
            head_hidden: vec![1024, 1024],
        };
        check_encoder_config(&net, 128).unwrap();
        // Count parameters named conv*.weight without building the huge
        // network twice: build it once.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let enc = encoder("encoder", &net, 128, 3, &mut rng);
        let mut convs = 0;
        let mut fc_in = 0;
        enc.visit_params(&mut |p| {
            if p.name.contains(".conv") && p.name.ends_with(".weight") {
                convs += 1;
            }
            if p.name == "encoder.fc.weight" {
                fc_in = p.shape[1];
            }
        });
        assert_eq!(convs, 20);
        assert_eq!(fc_in, 512 * 8 * 8);
    }

    #[test]
    fn even_convs_per_block_is_rejected() {
        let net = NetworkConfig {
            convs_per_block: 4,
            ..NetworkConfig::default()
        };
        assert!(matches!(
            check_encoder_config(&net, 64),
            Err(AgentError::Config {
                field: "network.convs_per_block",
                ..
            })
        ));
    }

    #[test]
    fn encoder_output_is_bounded_features() {
        let net = NetworkConfig {
            encoder_channels: vec![4, 8],
            convs_per_block: 3,
            feature_dim: 10,
            head_hidden: vec![8],
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut enc = encoder("e", &net, 16, 3, &mut rng);
        let frames: Vec<u8> = (0..2 * 16 * 16 * 3).map(|i| (i * 7 % 256) as u8).collect();
        let mut x = Tensor::default();
        frames_to_tensor(&frames, 2, 16, 3, &mut x);
        assert_eq!(x.shape, vec![2, 3, 16, 16]);
        // channel planes: pixel 1 of frame 0, green = frames[4] / 255
        assert!((x.data[16 * 16 + 1] - frames[4] as f32 / 255.0).abs() < 1e-6);
        let y = enc.forward(&x);
        assert_eq!(y.shape, vec![2, 10]);
        assert!(y.data.iter().all(|v| v.abs() <= 1.0));
    }

    /// Three stacked frames: the torso's first convolution takes 9
    /// channels, channel `3f + c` is channel `c` of frame `f` (oldest
    /// first), and the encoder reads every frame of the stack.
    #[test]
    fn the_encoder_takes_three_channels_per_stacked_frame() {
        let net = NetworkConfig {
            encoder_channels: vec![4, 8],
            convs_per_block: 3,
            feature_dim: 10,
            head_hidden: vec![8],
        };
        let spec = ObsSpec::Pixels { size: 16, stack: 3 };
        assert_eq!(spec.bytes(), 16 * 16 * 9);
        assert_eq!(spec.shape(2), vec![2, 9, 16, 16]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut enc = torso("e", &net, spec, &mut rng);
        let mut conv0_shape = Vec::new();
        enc.visit_params(&mut |p| {
            if p.name == "e.block0.conv0.weight" {
                conv0_shape = p.shape.clone();
            }
        });
        assert_eq!(conv0_shape[..2], [4, 9], "out x in channels");
        // Frame f of the stack holds the value 10 * f + c in channel c.
        let obs: Vec<u8> = (0..2 * 16 * 16)
            .flat_map(|_| (0..3).flat_map(|f| (0..3).map(move |c| (10 * f + c) as u8)))
            .collect();
        let mut x = Tensor::default();
        spec.to_tensor(&obs, 2, &mut x);
        assert_eq!(x.shape, vec![2, 9, 16, 16]);
        for ch in 0..9 {
            let want = (10 * (ch / 3) + ch % 3) as f32 / 255.0;
            assert!((x.data[ch * 256 + 17] - want).abs() < 1e-7, "channel {ch}");
        }
        let y = enc.forward(&x).clone();
        assert_eq!(y.shape, vec![2, 10]);
        // Changing only the oldest frame changes the features.
        let mut older = obs.clone();
        for px in older.chunks_exact_mut(9) {
            px[0] = 255;
        }
        spec.to_tensor(&older, 2, &mut x);
        assert_ne!(enc.forward(&x).data, y.data);
        // One frame is the 3-channel encoder of before.
        let one = ObsSpec::Pixels { size: 16, stack: 1 };
        assert_eq!(one.shape(1), vec![1, 3, 16, 16]);
    }

    #[test]
    fn state_observations_round_trip_and_feed_the_state_torso() {
        let spec = ObsSpec::State { dim: 3 };
        assert_eq!(spec.bytes(), 12);
        let states = [0.5f32, -2.0, 1e-3, 4.0, 0.0, -0.25];
        let mut bytes = vec![0u8; 24];
        for (s, b) in states.chunks(3).zip(bytes.chunks_mut(12)) {
            state_to_bytes(s, b);
        }
        let mut x = Tensor::default();
        spec.to_tensor(&bytes, 2, &mut x);
        assert_eq!(x.shape, spec.shape(2));
        assert_eq!(x.data, states);
        let net = NetworkConfig {
            feature_dim: 5,
            ..NetworkConfig::default()
        };
        check_torso_config(&net, spec).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut t = torso("encoder", &net, spec, &mut rng);
        let y = t.forward(&x);
        assert_eq!(y.shape, vec![2, 5]);
        assert!(y.data.iter().all(|v| v.abs() <= 1.0));
        // The two rows differ: the torso reads its input.
        assert_ne!(y.data[..5], y.data[5..]);
    }

    #[test]
    fn copy_params_makes_identical_networks() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let a = mlp("a", 4, &[5], 3, true, &mut rng);
        let mut b = mlp("b", 4, &[5], 3, true, &mut rng);
        copy_params(&a, &mut b);
        let mut va = Vec::new();
        a.visit_params(&mut |p| va.extend_from_slice(&p.value));
        let mut vb = Vec::new();
        b.visit_params(&mut |p| vb.extend_from_slice(&p.value));
        assert_eq!(va, vb);
    }
}
