//! Contrastive predictive coding on video (the paper's sections 3.2 and
//! 7.3; van den Oord et al. 2018): an encoder maps each frame `x_t` to
//! `z_t = g_enc(x_t)`, a GRU summarises `z_{<=t}` into the context `c_t`,
//! and one bilinear map `W_k` per prediction step `k = 1..K` scores a
//! candidate `z` by `z^T W_k c_t`. The loss is InfoNCE ([`nn::info_nce`]):
//! for each `k`, `z_{t+k}` against every other `z_{t'+k}` of the minibatch
//! (other time steps and other sequences) as negatives, averaged over `k`.
//!
//! The encoder is the config's pixel encoder on single RGB frames (CPC
//! trains on frames, not stacks) with `dim` output features (128 in the
//! paper, so a single-layer D on them has 128 weights and a bias); the GRU
//! and the `W_k` are `dim` wide too.
//!
//! Training takes `B` windows of `T` consecutive frames, time-major
//! (`[T, B, S, S, 3]`), each from a zero GRU state. Parameters are named
//! `cpc.encoder.*`, `cpc.gru.*` and `cpc.w{k}.*`.
//!
//! [`CpcFeatures`] is D's view through the frozen encoder of a checkpoint
//! (`imitation.features = "cpc"`, `imitation.cpc_checkpoint`).
//! [`CpcConditioner`] is the k-step prediction conditioning of the paper's
//! Figure 5c (`imitation.cpc_condition_k`): `W_k c_t` along an episode.

use crate::AgentError;
use crate::networks;
use nn::{Adam, Gru, Linear, Module, Pixels, Sequential, Tensor};
use protocol::config::NetworkConfig;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The weights of a CPC checkpoint directory (safetensors, parameters by name).
pub const CPC_WEIGHTS: &str = "cpc.safetensors";
/// Its manifest ([`CpcManifest`], JSON).
pub const CPC_MANIFEST: &str = "cpc.json";
/// The manifest's format version.
pub const CPC_FORMAT: u32 = 1;

/// What a CPC checkpoint is: enough to rebuild the model it was saved from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CpcManifest {
    /// [`CPC_FORMAT`].
    pub format: u32,
    /// Frame side in pixels.
    pub image_size: u32,
    /// The encoder's shape (its `feature_dim` is `dim`).
    pub network: NetworkConfig,
    /// Width of `z` and `c`.
    pub dim: usize,
    /// Prediction steps `K`.
    pub steps: usize,
    /// Adam updates it was trained for.
    pub trained_steps: u64,
}

/// The shape of a CPC model.
#[derive(Clone, Debug, PartialEq)]
pub struct CpcSettings {
    /// Width of `z` and `c` (the paper's 128).
    pub dim: usize,
    /// Prediction steps `K`.
    pub steps: usize,
    /// Adam's learning rate.
    pub lr: f32,
}

impl Default for CpcSettings {
    fn default() -> Self {
        CpcSettings {
            dim: 128,
            steps: 5,
            lr: 2e-4,
        }
    }
}

/// What one training (or evaluation) step measured.
#[derive(Clone, Debug, PartialEq)]
pub struct CpcMetrics {
    /// InfoNCE averaged over the prediction steps.
    pub loss: f32,
    /// Per prediction step `k = 1..=K`: the fraction of anchors whose own
    /// `z_{t+k}` scored highest among the minibatch's candidates.
    pub accuracy: Vec<f32>,
    /// Candidates per anchor for each `k` (`(T - k) * B`: chance is one
    /// over it).
    pub candidates: Vec<usize>,
}

/// The CPC model and its optimiser.
pub struct Cpc {
    encoder: Sequential,
    gru: Gru,
    /// `W_k` for k = 1..=K: `c_t -> W_k c_t` (no bias: the score is bilinear).
    maps: Vec<Linear>,
    opt: Adam,
    settings: CpcSettings,
    /// The encoder's shape, as given (for the manifest).
    network: NetworkConfig,
    size: usize,
    scratch: Tensor,
    z_grad: Tensor,
    c_grad: Tensor,
    grad_pred: Vec<f32>,
    grad_targets: Vec<f32>,
    scores: Vec<f32>,
}

impl Cpc {
    /// A freshly initialised model for frames of `image_size` with the
    /// encoder of `net` (its `feature_dim` replaced by `settings.dim`),
    /// weights drawn from `seed`.
    pub fn new(
        net: &NetworkConfig,
        image_size: u32,
        settings: CpcSettings,
        seed: u64,
    ) -> Result<Self, AgentError> {
        networks::check_encoder_config(net, image_size)?;
        if settings.dim == 0 || settings.steps == 0 {
            return Err(AgentError::Config {
                field: "cpc",
                value: format!("dim {}, steps {}", settings.dim, settings.steps),
                reason: "the latent width and the prediction steps must be at least 1",
            });
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut enc_net = net.clone();
        enc_net.feature_dim = settings.dim;
        let encoder = networks::encoder("cpc.encoder", &enc_net, image_size, 3, &mut rng);
        let gru = Gru::new("cpc.gru", settings.dim, settings.dim, &mut rng);
        let maps = (1..=settings.steps)
            .map(|k| {
                let mut w = Linear::new(format!("cpc.w{k}"), settings.dim, settings.dim, &mut rng);
                w.bias.value.fill(0.0);
                w.bias.trainable = false;
                w
            })
            .collect();
        Ok(Cpc {
            encoder,
            gru,
            maps,
            opt: Adam::new(settings.lr, 0.9, 0.999, 1e-8),
            settings,
            network: net.clone(),
            size: image_size as usize,
            scratch: Tensor::default(),
            z_grad: Tensor::default(),
            c_grad: Tensor::default(),
            grad_pred: Vec::new(),
            grad_targets: Vec::new(),
            scores: Vec::new(),
        })
    }

    /// The model's shape.
    pub fn settings(&self) -> &CpcSettings {
        &self.settings
    }

    /// `t * b` after checking that `frames` holds `b` windows of `t` RGB
    /// frames of the model's size and that a window is longer than the
    /// prediction steps.
    fn check_windows(&self, frames: &[u8], t: usize, b: usize) -> Result<usize, AgentError> {
        if t <= self.settings.steps {
            return Err(AgentError::Config {
                field: "cpc",
                value: format!("windows of {t} frames"),
                reason: "a window must be longer than the prediction steps",
            });
        }
        let (n, s) = (t * b, self.size);
        if frames.len() != n * s * s * 3 {
            return Err(AgentError::LengthMismatch {
                name: "cpc frames",
                expected: n * s * s * 3,
                got: frames.len(),
            });
        }
        Ok(n)
    }

    /// InfoNCE on `b` windows of `t` frames (`frames`: `t * b` RGB frames
    /// of the model's size, time-major); with `train`, one Adam step on its
    /// gradient. Needs `t > K`.
    pub fn fit(
        &mut self,
        frames: &[u8],
        t: usize,
        b: usize,
        train: bool,
    ) -> Result<CpcMetrics, AgentError> {
        let (s, d, steps) = (self.size, self.settings.dim, self.settings.steps);
        let n = self.check_windows(frames, t, b)?;
        let px = Pixels::new(frames, n, s, s, 3);
        let mut z = if train {
            self.encoder.forward_pixels(px, &mut self.scratch).clone()
        } else {
            self.encoder.infer_pixels(px, &mut self.scratch).clone()
        };
        z.reshape(&[t, b, d]);
        let c = if train {
            self.gru.forward(&z).clone()
        } else {
            self.gru.infer(&z).clone()
        };
        if train {
            nn::zero_grad(&mut self.encoder);
            nn::zero_grad(&mut self.gru);
            for w in &mut self.maps {
                nn::zero_grad(w);
            }
        }
        self.z_grad.resize(&[t, b, d]);
        self.z_grad.fill(0.0);
        self.c_grad.resize(&[t, b, d]);
        self.c_grad.fill(0.0);
        let mut metrics = CpcMetrics {
            loss: 0.0,
            accuracy: Vec::with_capacity(steps),
            candidates: Vec::with_capacity(steps),
        };
        let inv_k = 1.0 / steps as f32;
        for (i, w) in self.maps.iter_mut().enumerate() {
            let k = i + 1;
            // Time-major rows: anchors c_t for t < T - k are the first
            // (T - k) * B rows of c, their targets z_{t+k} the rows from k * B.
            let m = (t - k) * b;
            let anchors = Tensor::from_vec([m, d], c.data[..m * d].to_vec());
            let pred = if train {
                w.forward(&anchors)
            } else {
                w.infer(&anchors)
            };
            self.grad_pred.resize(m * d, 0.0);
            self.grad_targets.resize(m * d, 0.0);
            let (loss, acc) = nn::info_nce(
                &pred.data,
                &z.data[k * b * d..],
                m,
                d,
                &mut self.grad_pred,
                &mut self.grad_targets,
                &mut self.scores,
            );
            metrics.loss += loss * inv_k;
            metrics.accuracy.push(acc);
            metrics.candidates.push(m);
            if train {
                for (g, &v) in self.z_grad.data[k * b * d..]
                    .iter_mut()
                    .zip(&self.grad_targets)
                {
                    *g += v * inv_k;
                }
                self.grad_pred.iter_mut().for_each(|g| *g *= inv_k);
                let gp = Tensor::from_vec([m, d], self.grad_pred.clone());
                let gc = w.backward(&gp);
                for (g, &v) in self.c_grad.data[..m * d].iter_mut().zip(&gc.data) {
                    *g += v;
                }
            }
        }
        if !metrics.loss.is_finite() {
            return Err(AgentError::NonFinite {
                loss: "cpc_loss",
                value: metrics.loss,
                step: 0,
            });
        }
        if train {
            let gz = self.gru.backward(&self.c_grad);
            for (g, &v) in self.z_grad.data.iter_mut().zip(&gz.data) {
                *g += v;
            }
            self.z_grad.reshape(&[n, d]);
            self.encoder.backward(&self.z_grad);
            self.opt.step(&mut self.encoder);
            self.opt.step(&mut self.gru);
            for w in &mut self.maps {
                self.opt.step(w);
            }
        }
        Ok(metrics)
    }

    /// The paper's Figure 5 on `b` windows of `t` frames (time-major, as
    /// [`Cpc::fit`] takes them): a `K x K` matrix, row `k` the prediction
    /// step (`W_k`), column `j` the candidate `z_{t+j}`, each entry the
    /// softmax over `j = 1..=K` of `z_{t+j}^T W_k c_t`, averaged over the
    /// anchors `t = 0..T-K` of every window. Row-major, `K * K` values;
    /// a model that predicts well puts its mass on the diagonal.
    pub fn prediction_matrix(
        &mut self,
        frames: &[u8],
        t: usize,
        b: usize,
    ) -> Result<Vec<f32>, AgentError> {
        let (s, d, steps) = (self.size, self.settings.dim, self.settings.steps);
        let n = self.check_windows(frames, t, b)?;
        let mut z = self
            .encoder
            .infer_pixels(Pixels::new(frames, n, s, s, 3), &mut self.scratch)
            .clone();
        z.reshape(&[t, b, d]);
        let c = self.gru.infer(&z).clone();
        let anchors = (t - steps) * b;
        let ctx = Tensor::from_vec([anchors, d], c.data[..anchors * d].to_vec());
        let mut matrix = vec![0.0f64; steps * steps];
        let mut row = vec![0.0f32; steps];
        for (ki, w) in self.maps.iter_mut().enumerate() {
            let pred = w.infer(&ctx);
            for a in 0..anchors {
                let p = &pred.data[a * d..(a + 1) * d];
                for (j, r) in row.iter_mut().enumerate() {
                    // The anchor's own window, j + 1 steps ahead (time-major rows).
                    let target = &z.data[(a + (j + 1) * b) * d..][..d];
                    *r = p.iter().zip(target).map(|(x, y)| x * y).sum();
                }
                let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
                let sum: f32 = row.iter().map(|&v| (v - max).exp()).sum();
                for (j, &v) in row.iter().enumerate() {
                    matrix[ki * steps + j] += f64::from((v - max).exp() / sum);
                }
            }
        }
        Ok(matrix
            .into_iter()
            .map(|v| (v / anchors as f64) as f32)
            .collect())
    }

    /// Writes `dir/cpc.safetensors` and `dir/cpc.json` (the directory is
    /// created); `trained_steps` goes into the manifest.
    pub fn save(&self, dir: &Path, trained_steps: u64) -> Result<(), AgentError> {
        std::fs::create_dir_all(dir).map_err(|source| AgentError::Io {
            path: dir.to_owned(),
            source,
        })?;
        nn::save_safetensors(dir.join(CPC_WEIGHTS), &self.modules())?;
        let manifest = CpcManifest {
            format: CPC_FORMAT,
            image_size: self.size as u32,
            network: self.network.clone(),
            dim: self.settings.dim,
            steps: self.settings.steps,
            trained_steps,
        };
        let path = dir.join(CPC_MANIFEST);
        std::fs::write(
            &path,
            serde_json::to_vec_pretty(&manifest).expect("the manifest serialises"),
        )
        .map_err(|source| AgentError::Io { path, source })
    }

    /// The model saved in `dir` by [`Cpc::save`], and its manifest.
    pub fn load(dir: &Path) -> Result<(Self, CpcManifest), AgentError> {
        let path = dir.join(CPC_MANIFEST);
        let text = std::fs::read(&path).map_err(|source| AgentError::Io {
            path: path.clone(),
            source,
        })?;
        let manifest: CpcManifest =
            serde_json::from_slice(&text).map_err(|e| AgentError::Manifest {
                path: path.clone(),
                message: e.to_string(),
            })?;
        if manifest.format != CPC_FORMAT {
            return Err(AgentError::Manifest {
                path,
                message: format!("format {} (this build reads {CPC_FORMAT})", manifest.format),
            });
        }
        let settings = CpcSettings {
            dim: manifest.dim,
            steps: manifest.steps,
            ..CpcSettings::default()
        };
        let mut cpc = Cpc::new(&manifest.network, manifest.image_size, settings, 0)?;
        nn::load_safetensors(dir.join(CPC_WEIGHTS), &mut cpc.modules_mut())?;
        Ok((cpc, manifest))
    }

    fn modules(&self) -> Vec<&dyn Module> {
        let mut all: Vec<&dyn Module> = vec![&self.encoder, &self.gru];
        all.extend(self.maps.iter().map(|m| m as &dyn Module));
        all
    }

    fn modules_mut(&mut self) -> Vec<&mut dyn Module> {
        let mut all: Vec<&mut dyn Module> = vec![&mut self.encoder, &mut self.gru];
        all.extend(self.maps.iter_mut().map(|m| m as &mut dyn Module));
        all
    }

    /// `z` for `n` RGB frames of the model's size (`[N, dim]`): the features
    /// a CPC discriminator sees.
    pub fn embed(&mut self, frames: &[u8], n: usize) -> &Tensor {
        let s = self.size;
        self.encoder
            .infer_pixels(Pixels::new(frames, n, s, s, 3), &mut self.scratch)
    }
}

/// D's features from a frozen CPC encoder (`imitation.features = "cpc"`):
/// `z` of the newest frame of each observation (CPC trains on single
/// frames; with `env.frame_stack = k` the last 3 of the 3k channels).
/// Its parameters (`cpc.encoder.*`) travel in the acting blob like any
/// other D features'.
pub struct CpcFeatures {
    encoder: Sequential,
    dim: usize,
    newest: Tensor,
    /// The last `forward`'s input shape, and zeros of it for `backward`.
    in_shape: Vec<usize>,
    zeros: Tensor,
}

impl CpcFeatures {
    /// The encoder of the checkpoint `imitation.cpc_checkpoint` names,
    /// checked against the run's frames; its parameters frozen.
    pub fn from_config(config: &protocol::config::Config) -> Result<Self, AgentError> {
        let dir = &config.imitation.cpc_checkpoint;
        if dir.as_os_str().is_empty() {
            return Err(AgentError::MissingFeatureExtractor);
        }
        let bad = |reason: String| AgentError::CpcCheckpoint {
            path: dir.clone(),
            reason,
        };
        let (cpc, manifest) = Cpc::load(dir).map_err(|e| bad(e.to_string()))?;
        if manifest.image_size != config.env.image_size {
            return Err(bad(format!(
                "trained on {0}x{0} frames, env.image_size is {1}",
                manifest.image_size, config.env.image_size
            )));
        }
        let mut encoder = cpc.encoder;
        encoder.set_trainable(false);
        Ok(CpcFeatures {
            encoder,
            dim: manifest.dim,
            newest: Tensor::default(),
            in_shape: Vec::new(),
            zeros: Tensor::default(),
        })
    }

    /// The newest frame's 3 channels of `input` (`[N, 3k, S, S]`, either
    /// layout) into `self.newest`, in the same layout.
    fn select_newest(&mut self, input: &Tensor) {
        let &[n, c, h, w] = input.shape.as_slice() else {
            panic!(
                "CPC features take frames [N, C, H, W], got {:?}",
                input.shape
            );
        };
        assert!(
            c >= 3 && c % 3 == 0,
            "CPC features: {c} channels are no RGB stack"
        );
        self.newest.resize(&[n, 3, h, w]);
        self.newest.layout = input.layout;
        let plane = h * w;
        match input.layout {
            nn::Layout::Nchw => {
                for (dst, src) in self
                    .newest
                    .data
                    .chunks_exact_mut(3 * plane)
                    .zip(input.data.chunks_exact(c * plane))
                {
                    dst.copy_from_slice(&src[(c - 3) * plane..]);
                }
            }
            nn::Layout::Nhwc => {
                for (dst, src) in self
                    .newest
                    .data
                    .chunks_exact_mut(3)
                    .zip(input.data.chunks_exact(c))
                {
                    dst.copy_from_slice(&src[c - 3..]);
                }
            }
        }
    }
}

impl Module for CpcFeatures {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        self.select_newest(input);
        self.in_shape.clone_from(&input.shape);
        self.encoder.forward(&self.newest)
    }

    fn infer(&mut self, input: &Tensor) -> &Tensor {
        self.select_newest(input);
        self.encoder.infer(&self.newest)
    }

    /// The features are frozen: no gradient reaches the frames (zeros).
    fn backward(&mut self, _grad_output: &Tensor) -> &Tensor {
        self.zeros.resize(&self.in_shape);
        self.zeros.fill(0.0);
        &self.zeros
    }

    fn visit_params(&self, f: &mut dyn FnMut(&nn::Param)) {
        self.encoder.visit_params(f)
    }

    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut nn::Param)) {
        self.encoder.visit_params_mut(f)
    }
}

impl crate::FeatureExtractor for CpcFeatures {
    fn feature_dim(&self) -> usize {
        self.dim
    }
}

/// k-step prediction conditioning (`imitation.cpc_condition_k = k`, the
/// paper's Figure 5c): along an episode, the frozen CPC model of
/// `imitation.cpc_checkpoint` embeds each newest frame (`z_t`), its GRU
/// carries the context `c_t` from the episode's first frame on (a zero
/// state at the reset frame, as each training window starts), and `W_k c_t`
/// (`imitation.cpc_dim` values), CPC's prediction of the latent `k` steps
/// ahead, goes to the policy and the critic beside the torso's features.
/// The actor computes it (it holds the history) and sends it with each
/// observation. DEVIATION (the paper is silent): training windows are
/// `--seq-len` frames long, an episode's context runs over all of its steps.
pub struct CpcConditioner {
    encoder: Sequential,
    gru: Gru,
    map: Linear,
    size: usize,
    h: Vec<f32>,
    gi: Vec<f32>,
    gh: Vec<f32>,
    scratch: Tensor,
    context: Tensor,
    out: Vec<f32>,
}

impl CpcConditioner {
    /// The conditioner of `config`, or `None` when
    /// `imitation.cpc_condition_k` is 0. The checkpoint must have been
    /// trained on the run's frame size with `imitation.cpc_dim` latents and
    /// at least `k` prediction steps (errors name the key and the
    /// directory).
    pub fn from_config(config: &protocol::config::Config) -> Result<Option<Self>, AgentError> {
        let im = &config.imitation;
        let k = im.cpc_condition_k;
        if k == 0 {
            return Ok(None);
        }
        let dir = &im.cpc_checkpoint;
        let bad = |reason: String| AgentError::CpcCheckpoint {
            path: dir.clone(),
            reason,
        };
        if dir.as_os_str().is_empty() {
            return Err(bad(
                "imitation.cpc_condition_k > 0 needs imitation.cpc_checkpoint".into(),
            ));
        }
        let (cpc, manifest) = Cpc::load(dir).map_err(|e| bad(e.to_string()))?;
        if manifest.image_size != config.env.image_size {
            return Err(bad(format!(
                "trained on {0}x{0} frames, env.image_size is {1}",
                manifest.image_size, config.env.image_size
            )));
        }
        if manifest.dim != im.cpc_dim {
            return Err(bad(format!(
                "its latents are {} wide, imitation.cpc_dim is {}",
                manifest.dim, im.cpc_dim
            )));
        }
        if k > manifest.steps {
            return Err(bad(format!(
                "imitation.cpc_condition_k = {k}, but it predicts at most {} steps ahead",
                manifest.steps
            )));
        }
        let Cpc {
            mut encoder,
            gru,
            maps,
            ..
        } = cpc;
        encoder.set_trainable(false);
        let map = maps.into_iter().nth(k - 1).expect("k <= steps");
        let d = manifest.dim;
        Ok(Some(Self {
            encoder,
            gru,
            map,
            size: config.env.image_size as usize,
            h: vec![0.0; d],
            gi: Vec::new(),
            gh: Vec::new(),
            scratch: Tensor::default(),
            context: Tensor::zeros([1, d]),
            out: vec![0.0; d],
        }))
    }

    /// Values of the conditioning vector (`imitation.cpc_dim`).
    pub fn dim(&self) -> usize {
        self.out.len()
    }

    /// Starts an episode: a zero context.
    pub fn begin_episode(&mut self) {
        self.h.fill(0.0);
    }

    /// Takes the episode's next frame (one RGB frame `[S, S, 3]`, the
    /// newest of the observation) and returns `W_k c_t` for it.
    pub fn step(&mut self, frame: &[u8]) -> Result<&[f32], AgentError> {
        let s = self.size;
        if frame.len() != s * s * 3 {
            return Err(AgentError::LengthMismatch {
                name: "cpc conditioning frame",
                expected: s * s * 3,
                got: frame.len(),
            });
        }
        let z = self
            .encoder
            .infer_pixels(Pixels::new(frame, 1, s, s, 3), &mut self.scratch);
        self.gru
            .step(&z.data, 1, &mut self.h, &mut self.gi, &mut self.gh);
        self.context.data.copy_from_slice(&self.h);
        let p = self.map.infer(&self.context);
        self.out.copy_from_slice(&p.data);
        Ok(&self.out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// `b` windows of `t` 16x16 frames, time-major: a 2x2 white dot on
    /// black, moving one pixel per frame in a direction and from a start
    /// drawn per window (wrapping at the edges).
    fn moving_dot(t: usize, b: usize, rng: &mut impl Rng) -> Vec<u8> {
        let s = 16;
        let mut frames = vec![0u8; t * b * s * s * 3];
        for w in 0..b {
            let (mut y, mut x) = (rng.random_range(0..s), rng.random_range(0..s));
            let dirs = [(0i32, 1i32), (1, 0), (0, -1), (-1, 0)];
            let (dy, dx) = dirs[rng.random_range(0..4)];
            for step in 0..t {
                let f = &mut frames[(step * b + w) * s * s * 3..][..s * s * 3];
                for (oy, ox) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    let (py, pxl) = ((y + oy) % s, (x + ox) % s);
                    f[(py * s + pxl) * 3..][..3].fill(255);
                }
                y = (y as i32 + dy).rem_euclid(s as i32) as usize;
                x = (x as i32 + dx).rem_euclid(s as i32) as usize;
            }
        }
        frames
    }

    fn small() -> NetworkConfig {
        NetworkConfig {
            encoder_channels: vec![8, 16],
            convs_per_block: 1,
            feature_dim: 16,
            ..NetworkConfig::default()
        }
    }

    /// The conditioner's `W_k c_t` along an episode is what the trained
    /// model computes over the same frames as one window (its GRU run
    /// step by step from a zero state), and starts over at a new episode;
    /// checkpoints that do not fit the run are refused, naming the key.
    #[test]
    fn the_conditioner_predicts_what_the_model_does_along_an_episode() {
        let settings = CpcSettings {
            dim: 8,
            steps: 3,
            lr: 1e-2,
        };
        let mut cpc = Cpc::new(&small(), 16, settings, 5).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        for _ in 0..3 {
            cpc.fit(&moving_dot(6, 4, &mut rng), 6, 4, true).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        cpc.save(dir.path(), 3).unwrap();
        let mut config = protocol::config::Config::default();
        config.env.image_size = 16;
        config.imitation.cpc_checkpoint = dir.path().to_path_buf();
        config.imitation.cpc_dim = 8;
        config.imitation.cpc_condition_k = 2;
        let mut cond = CpcConditioner::from_config(&config)
            .unwrap()
            .expect("k = 2");
        assert_eq!(cond.dim(), 8);

        let t = 5;
        let frames = moving_dot(t, 1, &mut rng);
        let fb = 16 * 16 * 3;
        let mut z = cpc.embed(&frames, t).clone();
        z.reshape(&[t, 1, 8]);
        let c = cpc.gru.infer(&z).clone();
        let want = cpc.maps[1]
            .infer(&Tensor::from_vec([t, 8], c.data.clone()))
            .clone();
        for episode in 0..2 {
            cond.begin_episode();
            for step in 0..t {
                let got = cond.step(&frames[step * fb..(step + 1) * fb]).unwrap();
                let w = &want.data[step * 8..(step + 1) * 8];
                for (g, w) in got.iter().zip(w) {
                    assert!(
                        (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                        "episode {episode}, step {step}: {got:?} against {w:?}"
                    );
                }
            }
        }
        assert!(cond.step(&frames[..fb - 1]).is_err(), "a short frame");

        config.imitation.cpc_condition_k = 4;
        let err = CpcConditioner::from_config(&config)
            .err()
            .expect("k > steps")
            .to_string();
        assert!(err.contains("imitation.cpc_condition_k"), "{err}");
        config.imitation.cpc_condition_k = 1;
        config.imitation.cpc_dim = 128;
        let err = CpcConditioner::from_config(&config)
            .err()
            .expect("dim")
            .to_string();
        assert!(err.contains("imitation.cpc_dim"), "{err}");
        config.imitation.cpc_condition_k = 0;
        assert!(CpcConditioner::from_config(&config).unwrap().is_none());
    }

    #[test]
    fn cpc_learns_to_predict_a_moving_dot_far_above_chance() {
        let settings = CpcSettings {
            dim: 16,
            steps: 2,
            lr: 3e-3,
        };
        let mut cpc = Cpc::new(&small(), 16, settings, 1).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let (t, b) = (6, 8);
        let first = cpc.fit(&moving_dot(t, b, &mut rng), t, b, false).unwrap();
        for _ in 0..1000 {
            cpc.fit(&moving_dot(t, b, &mut rng), t, b, true).unwrap();
        }
        let held_out = moving_dot(t, b, &mut rng);
        let after = cpc.fit(&held_out, t, b, false).unwrap();
        for k in 0..2 {
            let chance = 1.0 / after.candidates[k] as f32;
            assert!(
                after.accuracy[k] > 10.0 * chance,
                "k = {}: accuracy {} against chance {chance} (before training {})",
                k + 1,
                after.accuracy[k],
                first.accuracy[k]
            );
        }
        assert!(after.loss < first.loss, "{} -> {}", first.loss, after.loss);
    }

    #[test]
    fn a_checkpoint_round_trip_gives_the_same_embeddings() {
        let settings = CpcSettings {
            dim: 8,
            steps: 2,
            lr: 1e-2,
        };
        let mut cpc = Cpc::new(&small(), 16, settings, 3).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        // A few updates, so the saved weights are not the initial ones.
        for _ in 0..3 {
            cpc.fit(&moving_dot(4, 2, &mut rng), 4, 2, true).unwrap();
        }
        let frames = moving_dot(3, 1, &mut rng);
        let want = cpc.embed(&frames, 3).clone();
        let dir = tempfile::tempdir().unwrap();
        cpc.save(dir.path(), 3).unwrap();
        let (mut back, manifest) = Cpc::load(dir.path()).unwrap();
        assert_eq!(manifest.trained_steps, 3);
        assert_eq!(
            (manifest.dim, manifest.steps, manifest.image_size),
            (8, 2, 16)
        );
        assert_eq!(back.embed(&frames, 3).data, want.data);
        let fresh = Cpc::new(&small(), 16, back.settings().clone(), 0)
            .unwrap()
            .embed(&frames, 3)
            .clone();
        assert_ne!(
            fresh.data, want.data,
            "the weights were loaded, not re-drawn"
        );
    }

    #[test]
    fn the_prediction_matrix_has_rows_of_probabilities_and_a_trained_diagonal() {
        let settings = CpcSettings {
            dim: 16,
            steps: 2,
            lr: 3e-3,
        };
        let mut cpc = Cpc::new(&small(), 16, settings, 1).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (t, b) = (6, 8);
        let held_out = moving_dot(t, b, &mut rng);
        let before = cpc.prediction_matrix(&held_out, t, b).unwrap();
        for _ in 0..1000 {
            cpc.fit(&moving_dot(t, b, &mut rng), t, b, true).unwrap();
        }
        let m = cpc.prediction_matrix(&held_out, t, b).unwrap();
        assert_eq!(m.len(), 4);
        for row in m.chunks(2).chain(before.chunks(2)) {
            let sum: f32 = row.iter().sum();
            assert!((sum - 1.0).abs() < 1e-4, "{m:?}");
        }
        // Training moves mass onto the diagonal; W_1 picks z_{t+1} clearly.
        let diag = |m: &[f32]| (m[0] + m[3]) / 2.0;
        assert!(diag(&m) > diag(&before) + 0.1, "{before:?} -> {m:?}");
        assert!(m[0] > 0.7, "{m:?}");
    }

    #[test]
    fn d_sees_the_newest_frame_of_each_stack_through_the_frozen_encoder() {
        let settings = CpcSettings {
            dim: 8,
            steps: 2,
            lr: 1e-3,
        };
        let mut cpc = Cpc::new(&small(), 16, settings, 3).unwrap();
        let dir = tempfile::tempdir().unwrap();
        cpc.save(dir.path(), 0).unwrap();
        let mut config = protocol::Config::default();
        config.env.image_size = 16;
        config.env.frame_stack = 2;
        config.network = small();
        config.imitation.features = protocol::config::FeatureKind::Cpc;
        config.imitation.cpc_checkpoint = dir.path().to_owned();
        let mut features = CpcFeatures::from_config(&config).unwrap();
        // Two stacked observations: per pixel the older frame's RGB, then
        // the newest's (a moving dot); the older frames are noise.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let newest = moving_dot(2, 1, &mut rng);
        let mut obs = Vec::new();
        for px in newest.chunks_exact(3) {
            obs.extend((0..3).map(|_| rng.random::<u8>()));
            obs.extend_from_slice(px);
        }
        let mut x = Tensor::default();
        Pixels::new(&obs, 2, 16, 16, 6).to_tensor(&mut x);
        let got = features.infer(&x).clone();
        assert_eq!(got.shape, [2, 8]);
        assert_eq!(got.data, cpc.embed(&newest, 2).data);
        // Frames of another size than the checkpoint's are refused by key.
        config.env.image_size = 32;
        let err = CpcFeatures::from_config(&config)
            .err()
            .expect("16 is not 32");
        assert!(
            err.to_string().contains("imitation.cpc_checkpoint"),
            "{err}"
        );
    }

    #[test]
    fn a_missing_checkpoint_names_its_file() {
        let dir = tempfile::tempdir().unwrap();
        let err = Cpc::load(dir.path()).err().expect("no checkpoint there");
        assert!(err.to_string().contains(CPC_MANIFEST), "{err}");
    }

    #[test]
    fn windows_no_longer_than_the_prediction_steps_are_refused() {
        let settings = CpcSettings {
            dim: 8,
            steps: 3,
            lr: 1e-3,
        };
        let mut cpc = Cpc::new(&small(), 16, settings, 1).unwrap();
        let frames = vec![0u8; 3 * 2 * 16 * 16 * 3];
        let err = cpc.fit(&frames, 3, 2, true).unwrap_err();
        assert!(
            err.to_string().contains("longer than the prediction steps"),
            "{err}"
        );
    }
}
