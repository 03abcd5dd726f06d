//! Behaviour cloning, the paper's baseline (its section 7.2): the config's
//! pixel encoder on single RGB frames, an LSTM of [`BC_LSTM`] units, a
//! [`BC_HIDDEN`]-unit linear layer with ELU, then the actions (tanh, in
//! `[-1, 1]`), trained by mean squared error on the demonstrations' actions.
//! It is the only method here that sees the expert's actions.
//!
//! Training takes batches of `B` windows of `T` consecutive steps
//! (time-major: frames `[T, B, S, S, 3]`, actions `[T, B, A]`), each from a
//! zero LSTM state; acting runs one frame at a time with the state carried
//! through the episode ([`BcNetwork::reset`] at its start). With frame
//! stacking in the config, acting takes the newest frame of each stack.
//!
//! Parameters are named `bc.encoder.*`, `bc.lstm.*` and `bc.head.*`; the
//! checkpoint is a parameter blob like the learner's (see
//! [`crate::acting::write_blob`]).

use crate::AgentError;
use crate::acting::{blob_size, load_blob, write_blob};
use crate::blob::ParamBlob;
use crate::networks::{self, action_dim};
use nn::{Adam, Lstm, Module, Sequential, Tensor};
use protocol::config::{Config, Observation};
use rand::SeedableRng;

/// LSTM units (the paper's 128).
pub const BC_LSTM: usize = 128;
/// The linear layer after the LSTM (the paper's 512, ELU).
pub const BC_HIDDEN: usize = 512;

/// The behaviour-cloning network, its optimiser and its acting state.
pub struct BcNetwork {
    encoder: Sequential,
    lstm: Lstm,
    head: Sequential,
    opt: Adam,
    size: usize,
    action_dim: usize,
    stack: usize,
    frames: Tensor,
    grad: Tensor,
    h: Vec<f32>,
    c: Vec<f32>,
    pre: Vec<f32>,
    one: Vec<u8>,
    feat: Tensor,
    action: Vec<f32>,
}

impl BcNetwork {
    /// A freshly initialised network for `config` (pixels only), its
    /// weights drawn from `seed`; Adam at `d4pg.actor_lr`.
    pub fn new(config: &Config, seed: u64) -> Result<Self, AgentError> {
        if config.env.observation != Observation::Pixels {
            return Err(AgentError::Config {
                field: "env.observation",
                value: "\"state\"".into(),
                reason: "behaviour cloning learns from the demonstrations' frames: must be \"pixels\"",
            });
        }
        let size = config.env.image_size;
        networks::check_encoder_config(&config.network, size)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let net = &config.network;
        let a = action_dim(config.env.task);
        let encoder = networks::encoder("bc.encoder", net, size, 3, &mut rng);
        let lstm = Lstm::new("bc.lstm", net.feature_dim, BC_LSTM, &mut rng);
        let head = networks::mlp("bc.head", BC_LSTM, &[BC_HIDDEN], a, true, &mut rng);
        Ok(Self {
            encoder,
            lstm,
            head,
            opt: Adam::new(config.d4pg.actor_lr, 0.9, 0.999, 1e-8),
            size: size as usize,
            action_dim: a,
            stack: config.frame_stack(),
            frames: Tensor::default(),
            grad: Tensor::default(),
            h: vec![0.0; BC_LSTM],
            c: vec![0.0; BC_LSTM],
            pre: Vec::new(),
            one: Vec::new(),
            feat: Tensor::default(),
            action: vec![0.0; a],
        })
    }

    /// The action dimension.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn modules(&self) -> [&dyn Module; 3] {
        [&self.encoder, &self.lstm, &self.head]
    }

    /// Mean squared error of the predicted actions on `b` windows of `t`
    /// steps (`frames`: `t * b` RGB frames time-major, `actions`: `t * b *
    /// A` targets); with `train`, one Adam step on its gradient.
    pub fn fit(
        &mut self,
        frames: &[u8],
        actions: &[f32],
        t: usize,
        b: usize,
        train: bool,
    ) -> Result<f32, AgentError> {
        let (n, a) = (t * b, self.action_dim);
        let frame_bytes = self.size * self.size * 3;
        if frames.len() != n * frame_bytes {
            return Err(AgentError::LengthMismatch {
                name: "bc frames",
                expected: n * frame_bytes,
                got: frames.len(),
            });
        }
        if actions.len() != n * a {
            return Err(AgentError::LengthMismatch {
                name: "bc actions",
                expected: n * a,
                got: actions.len(),
            });
        }
        networks::frames_to_tensor(frames, n, self.size, 3, &mut self.frames);
        let mut feats = self.encoder.forward(&self.frames).clone();
        let f = feats.shape[1];
        feats.reshape(&[t, b, f]);
        let mut seq = self.lstm.forward(&feats).clone();
        seq.reshape(&[n, BC_LSTM]);
        let pred = self.head.forward(&seq);
        let scale = 1.0 / (n * a) as f32;
        let mut loss = 0.0f64;
        self.grad.resize(&pred.shape);
        for ((g, &y), &target) in self.grad.data.iter_mut().zip(&pred.data).zip(actions) {
            let d = y - target.clamp(-1.0, 1.0);
            loss += f64::from(d * d);
            *g = 2.0 * d * scale;
        }
        let loss = (loss * f64::from(scale)) as f32;
        if !loss.is_finite() {
            return Err(AgentError::NonFinite {
                loss: "bc_loss",
                value: loss,
                step: 0,
            });
        }
        if train {
            nn::zero_grad(&mut self.encoder);
            nn::zero_grad(&mut self.lstm);
            nn::zero_grad(&mut self.head);
            let mut g_seq = self.head.backward(&self.grad).clone();
            g_seq.reshape(&[t, b, BC_LSTM]);
            let mut g_feat = self.lstm.backward(&g_seq).clone();
            g_feat.reshape(&[n, f]);
            self.encoder.backward(&g_feat);
            self.opt.step(&mut self.encoder);
            self.opt.step(&mut self.lstm);
            self.opt.step(&mut self.head);
        }
        Ok(loss)
    }

    /// Starts an episode: a zero LSTM state.
    pub fn reset(&mut self) {
        self.h.fill(0.0);
        self.c.fill(0.0);
    }

    /// The action for the next frame of the episode (an observation as the
    /// actor stacks it: the newest of its `env.frame_stack` frames is used),
    /// carrying the LSTM state.
    pub fn act(&mut self, obs: &[u8]) -> Result<&[f32], AgentError> {
        let frame_bytes = self.size * self.size * 3;
        if obs.len() != frame_bytes * self.stack {
            return Err(AgentError::LengthMismatch {
                name: "frame",
                expected: frame_bytes * self.stack,
                got: obs.len(),
            });
        }
        // Each pixel holds the stack's frames oldest first: keep the last 3 bytes.
        self.one.clear();
        self.one.extend(
            obs.chunks_exact(3 * self.stack)
                .flat_map(|px| px[3 * (self.stack - 1)..].iter().copied()),
        );
        networks::frames_to_tensor(&self.one, 1, self.size, 3, &mut self.feat);
        let feats = self.encoder.infer(&self.feat);
        self.lstm
            .step(&feats.data, 1, &mut self.h, &mut self.c, &mut self.pre);
        let h = Tensor::from_vec([1, BC_LSTM], self.h.clone());
        let out = self.head.infer(&h);
        self.action.copy_from_slice(&out.data);
        Ok(&self.action)
    }

    /// Bytes of the parameter blob.
    pub fn blob_len(&self) -> usize {
        blob_size(&self.modules()).total()
    }

    /// The parameters as a blob (version: the training step).
    pub fn to_blob(&self, step: u64) -> Result<Vec<u8>, AgentError> {
        let mut out = vec![0u8; self.blob_len()];
        let n = write_blob(&self.modules(), step, &mut out)?;
        out.truncate(n);
        Ok(out)
    }

    /// Loads the parameters of a blob [`BcNetwork::to_blob`] wrote.
    pub fn load(&mut self, blob: &[u8]) -> Result<u64, AgentError> {
        let parsed = ParamBlob::parse(blob)?;
        let mut modules: [&mut dyn Module; 3] = [&mut self.encoder, &mut self.lstm, &mut self.head];
        load_blob(&parsed, &mut modules)?;
        Ok(parsed.param_version)
    }
}

/// Whether a parameter blob holds a behaviour-cloning network (its
/// parameter names start with `bc.`) rather than a D4PG policy.
pub fn is_bc_blob(blob: &[u8]) -> bool {
    ParamBlob::parse(blob).is_ok_and(|b| b.get("bc.lstm.weight_ih").is_ok())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> Config {
        let mut c = Config::default();
        c.env.image_size = 16;
        c.network.encoder_channels = vec![4, 4];
        c.network.convs_per_block = 1;
        c.network.feature_dim = 16;
        c.d4pg.actor_lr = 3e-3;
        c
    }

    /// A toy sequence task only memory solves: a bright frame at step 0
    /// says which sign every later action has; the later frames are grey.
    fn toy_batch(t: usize, b: usize, a: usize, offset: usize) -> (Vec<u8>, Vec<f32>) {
        let fb = 16 * 16 * 3;
        let mut frames = vec![128u8; t * b * fb];
        let mut actions = vec![0.0f32; t * b * a];
        for j in 0..b {
            let sign = if (j + offset).is_multiple_of(2) {
                1.0
            } else {
                -1.0
            };
            let cue = if sign > 0.0 { 255 } else { 0 };
            frames[j * fb..(j + 1) * fb].fill(cue);
            for step in 0..t {
                for k in 0..a {
                    actions[(step * b + j) * a + k] = 0.5 * sign;
                }
            }
        }
        (frames, actions)
    }

    #[test]
    fn fits_a_toy_sequence_task_that_needs_the_lstm_state() {
        let c = config();
        let mut net = BcNetwork::new(&c, 1).unwrap();
        let a = net.action_dim();
        let (t, b) = (6, 8);
        let (frames, actions) = toy_batch(t, b, a, 0);
        let first = net.fit(&frames, &actions, t, b, false).unwrap();
        let mut last = first;
        for _ in 0..150 {
            last = net.fit(&frames, &actions, t, b, true).unwrap();
        }
        assert!(
            last < 0.1 * first,
            "BC did not fit the toy task: loss {first} -> {last}"
        );
        // Acting step by step from the same frames gives the trained
        // actions: the state carries the cue to the last step.
        let fb = 16 * 16 * 3;
        for j in [0usize, 1] {
            net.reset();
            let mut act = 0.0;
            for step in 0..t {
                let frame = &frames[(step * b + j) * fb..(step * b + j + 1) * fb];
                act = net.act(frame).unwrap()[0];
            }
            let want = actions[((t - 1) * b + j) * a];
            assert!((act - want).abs() < 0.2, "sequence {j}: {act} vs {want}");
        }
    }

    #[test]
    fn a_blob_round_trip_gives_the_same_actions() {
        let c = config();
        let mut net = BcNetwork::new(&c, 3).unwrap();
        let blob = net.to_blob(42).unwrap();
        assert!(is_bc_blob(&blob));
        let mut other = BcNetwork::new(&c, 4).unwrap();
        assert_eq!(other.load(&blob).unwrap(), 42);
        let frame = vec![77u8; 16 * 16 * 3];
        net.reset();
        other.reset();
        for _ in 0..3 {
            let x = net.act(&frame).unwrap().to_vec();
            let y = other.act(&frame).unwrap().to_vec();
            assert_eq!(x, y);
        }
    }
}
