//! The learner's update step: D4PG critic and policy, the discriminator `D`
//! and the goal discriminator `D_goal`, on one sampled batch (paper
//! Algorithm 2, sections 2, 3 and 7.6).
//!
//! # One update, in order
//!
//! 1. `D(s')` (and `D_goal(s')` when the reward needs it) on each of the N
//!    next states of every sampled sequence, with the current
//!    discriminators; the per-step rewards are mixed from them
//!    ([`crate::reward::mix_reward`]).
//! 2. The target distribution: the target torso, target policy and target
//!    critic on the bootstrap state `s_{t+steps}`, projected onto the fixed
//!    support after the shift `R + discount * z` ([`Support::project`]).
//! 3. The policy loss `-mean Q(s, pi(s))` through the critic head (the
//!    torso features stop-gradient), giving the policy gradient; the critic
//!    gradients this leaves behind are discarded.
//! 4. The critic loss `mean_b w_b * H(Phi(Z'_b), Z(s_b, a_b))` with the
//!    importance weights `w_b`; its unweighted per-sample values are the new
//!    priorities.
//! 5. `D` by Eq. 4 as a standard GAN cross-entropy: expert frames labelled 1,
//!    replay states `s_t` labelled 0, so `D(s') -> 1` where the agent looks
//!    like the expert and the reward `D(s')` rises as it does. `D_goal`
//!    likewise with expert frames from the last 1/M of each demonstration.
//! 6. Finite checks of every loss and gradient norm (an error names the
//!    first bad one and nothing is changed), global-norm clipping of the
//!    critic gradient (torso + head), Adam steps, and every
//!    `target_update_period` steps a copy into the target networks.
//!
//! With `d4pg.augment_shift = p > 0` (DrQ, [`crate::augment`]) the replay
//! observations `s_t` (steps 3 to 5) and the bootstrap states `s_{t+steps}`
//! (step 2) are randomly shifted, one offset per sample for both, and the
//! expert and goal observations of step 5 by offsets of their own, so `D`
//! sees shifted frames on both sides and cannot tell them apart by the
//! replicated borders. The next states scored for the reward (step 1) are
//! not shifted, as the actor's `D(s')` is not. Offsets derive from
//! `run.seed` and the learner step.
//!
//! All losses and gradients are computed from the parameters as they were
//! before this update (as Acme's D4PG learner does). Every pass no backward
//! follows (steps 1 and 2, expert and goal features without a gradient,
//! frozen feature networks) runs through [`Module::infer`]: the same
//! outputs, bit for bit, without the caches a backward would need.
//!
//! # Discriminator features
//!
//! - `value`: the critic torso's features. With
//!   `discriminator_grad_to_torso` D's gradient is added into the torso's
//!   (and applied at the critic's learning rate, inside the critic's clip).
//! - `pixels`: a second encoder of the same architecture trained by D's loss
//!   ("GAIL pixels"; `discriminator_clip_norm` clips D and it together).
//! - `random`: a second encoder, randomly initialised and frozen.
//! - `cpc`: a frozen [`FeatureExtractor`] supplied by the caller.
//!
//! `D_goal` sees the same features as `D`, detached: only its head learns.

use crate::AgentError;
use crate::augment::{ShiftOffset, ShiftStream, shift_batch, shift_offsets};
use crate::distributional::{Support, softmax};
use crate::networks::{self, ObsSpec, action_dim, copy_params};
use crate::reward::{StepSignals, mix_reward, uses_discriminator, uses_goal_discriminator};
use nn::{
    Adam, Module, Sequential, Tensor, clip_grad_global_norm_many, global_grad_norm, zero_grad,
};
use protocol::config::{Config, FeatureKind};
use rand::SeedableRng;
use serde::Serialize;

/// A frozen feature network for the discriminator (the CPC encoder of the
/// next issue): NCHW frames in `[0, 1]` to `[N, feature_dim]`.
pub trait FeatureExtractor: Module {
    /// Width of the features.
    fn feature_dim(&self) -> usize;
}

/// One sampled batch of N-step sequences, borrowed from wherever it lies
/// (the replay server's shared-memory sample, or a [`BatchBuffers`]).
///
/// Observations are RGB u8 frames, `[S, S, 3k]` each for `k =
/// env.frame_stack` stacked frames (NHWC, row 0 at the top, see
/// [`crate::frame_stack`]), or state vectors. `B` is `d4pg.batch_size`,
/// `N` is `d4pg.n_step`, `A` the action dimension.
#[derive(Debug, Clone, Copy)]
pub struct Batch<'a> {
    /// `s_t`: `[B, S, S, 3k]`.
    pub obs: &'a [u8],
    /// `a_t`: `[B, A]`, in `[-1, 1]`.
    pub actions: &'a [f32],
    /// Sparse task reward of each step: `[B, N]`.
    pub sparse_rewards: &'a [f32],
    /// Dense task reward of each step: `[B, N]`.
    pub dense_rewards: &'a [f32],
    /// `s_{t+1} .. s_{t+N}`: `[B, N, S, S, 3k]`. Entries past a sequence's
    /// `steps` are padding (any frame; repeating the last is customary) and
    /// are ignored.
    pub next_obs: &'a [u8],
    /// Actual steps of each sequence, `1..=N` (fewer than N when an episode
    /// ended first): `[B]`. `next_obs[b, steps - 1]` is the bootstrap state.
    pub steps: &'a [u32],
    /// Discount of the bootstrap value: `gamma^steps`, or 0 when the
    /// sequence ended in a terminal state: `[B]`.
    pub bootstrap_discount: &'a [f32],
    /// Prioritized-replay importance weights (normalised by the replay
    /// server, typically to a maximum of 1): `[B]`.
    pub importance_weights: &'a [f32],
    /// The `D(s_{t+j+1})` each actor computed for early termination, NaN
    /// where it computed none: `[B, N]`. Read only with
    /// `imitation.reward_from_actor_scores`.
    pub actor_scores: &'a [f32],
    /// The conditioning vectors the actors sent with `s_t` (`j = 0`) and
    /// `s_{t+j}` (`j = 1..=N`): `[B, N + 1, C]` with `C` =
    /// `Config::condition_len` (`imitation.cpc_condition_k`); empty
    /// without conditioning. Entries past a sequence's `steps` are ignored.
    pub conditions: &'a [f32],
}

/// An owned batch, for tests, benchmarks and the lockstep mode.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchBuffers {
    pub obs: Vec<u8>,
    pub actions: Vec<f32>,
    pub sparse_rewards: Vec<f32>,
    pub dense_rewards: Vec<f32>,
    pub next_obs: Vec<u8>,
    pub steps: Vec<u32>,
    pub bootstrap_discount: Vec<f32>,
    pub importance_weights: Vec<f32>,
    pub actor_scores: Vec<f32>,
    pub conditions: Vec<f32>,
}

impl BatchBuffers {
    /// A zero batch of the config's shape (full N-step sequences, unit weights).
    pub fn zeros(config: &Config) -> Self {
        let b = config.d4pg.batch_size;
        let n = config.d4pg.n_step;
        let frame = frame_len(config);
        Self {
            obs: vec![0; b * frame],
            actions: vec![0.0; b * action_dim(config.env.task)],
            sparse_rewards: vec![0.0; b * n],
            dense_rewards: vec![0.0; b * n],
            next_obs: vec![0; b * n * frame],
            steps: vec![n as u32; b],
            bootstrap_discount: vec![config.d4pg.discount.powi(n as i32); b],
            importance_weights: vec![1.0; b],
            actor_scores: vec![f32::NAN; b * n],
            conditions: vec![0.0; b * (n + 1) * config.condition_len()],
        }
    }

    /// Borrows it as a [`Batch`].
    pub fn as_batch(&self) -> Batch<'_> {
        Batch {
            obs: &self.obs,
            actions: &self.actions,
            sparse_rewards: &self.sparse_rewards,
            dense_rewards: &self.dense_rewards,
            next_obs: &self.next_obs,
            steps: &self.steps,
            bootstrap_discount: &self.bootstrap_discount,
            importance_weights: &self.importance_weights,
            actor_scores: &self.actor_scores,
            conditions: &self.conditions,
        }
    }
}

/// Bytes of one observation of the config as the networks take it
/// (`env.frame_stack` frames of `env.image_size`, or a state vector:
/// [`Config::stacked_observation_len`]).
pub fn frame_len(config: &Config) -> usize {
    config.stacked_observation_len()
}

/// What one update measured.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct UpdateMetrics {
    /// The learner step after this update (1 after the first).
    pub step: u64,
    /// Importance-weighted mean cross-entropy of the critic.
    pub critic_loss: f32,
    /// `-mean Q(s, pi(s))`.
    pub policy_loss: f32,
    /// Mean `Q(s, pi(s))`.
    pub mean_q: f32,
    /// D's loss (Eq. 4: the sum of the agent and expert mean cross-entropies).
    pub d_loss: f32,
    /// Fraction of replay states D scores below 0.5.
    pub d_accuracy_agent: f32,
    /// Fraction of expert frames D scores above 0.5.
    pub d_accuracy_expert: f32,
    /// D_goal's loss (0 when the reward does not use it).
    pub goal_d_loss: f32,
    /// Fraction of goal frames D_goal scores above 0.5.
    pub goal_d_accuracy_expert: f32,
    /// Mean `D(s')` over the valid next states of the batch.
    pub mean_imitation_reward: f32,
    /// Mean mixed reward per valid step.
    pub mean_reward: f32,
    /// Critic gradient norm before clipping.
    pub critic_grad_norm: f32,
    /// Policy gradient norm.
    pub policy_grad_norm: f32,
    /// D's gradient norm before its optional clip.
    pub d_grad_norm: f32,
}

/// Wall time of the phases of the last update, in milliseconds (for
/// benchmarks; measured with a monotonic clock, no allocation).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct PhaseTimes {
    /// Step 1: `D(s')` (and `D_goal(s')`) on the N next states.
    pub next_state_scores_ms: f64,
    /// Step 2: the target networks and the projection.
    pub target_ms: f64,
    /// Expert (and goal) features computed before the torso pass.
    pub expert_features_ms: f64,
    /// Step 3: the torso forward on `s_t` and the policy loss and backward.
    pub policy_ms: f64,
    /// Step 4: the critic loss and its backward through the torso.
    pub critic_ms: f64,
    /// Step 5: the discriminators' losses and backward passes.
    pub discriminator_ms: f64,
    /// Step 6: checks, clipping, Adam steps, target copies.
    pub apply_ms: f64,
}

fn lap(clock: &mut std::time::Instant) -> f64 {
    let now = std::time::Instant::now();
    let ms = (now - *clock).as_secs_f64() * 1e3;
    *clock = now;
    ms
}

enum DiscFeatures {
    /// The critic torso.
    Value,
    /// A separate network: trained (pixels) or frozen (random, CPC).
    Own {
        net: Box<dyn Module>,
        trainable: bool,
    },
}

/// Preallocated work buffers; sized once at construction.
struct Buffers {
    frames: Tensor,
    /// The next states' frames of step 1 (apart from `frames`, whose
    /// batch-sized shape would otherwise grow and shrink every update).
    next_frames: Tensor,
    gather: Vec<u8>,
    obs: Tensor,
    features: Tensor,
    /// The heads' input `[features ++ condition]` with conditioning (unused
    /// without: the heads read `features`).
    head_in: Tensor,
    critic_in: Tensor,
    target: Tensor,
    logit_grad: Tensor,
    probs: Vec<f32>,
    row_loss: Vec<f32>,
    feat_grad: Tensor,
    act_grad: Tensor,
    d_next: Vec<f32>,
    goal_next: Vec<f32>,
    /// The items whose next states this update scores with D (`[<= B]`).
    scored_items: Vec<usize>,
    agent_feats: Tensor,
    expert_feats: Tensor,
    goal_feats: Tensor,
    d_agent_grad: Tensor,
    d_expert_grad: Tensor,
    d_logits: Vec<f32>,
    d_grad: Tensor,
    zeros: Vec<f32>,
    ones: Vec<f32>,
    priorities: Vec<f32>,
    /// `d4pg.augment_shift > 0` only (empty otherwise): the shifted
    /// observations and their offsets ([`crate::augment`]).
    shift: ShiftBuffers,
}

#[derive(Default)]
struct ShiftBuffers {
    /// One offset per replay sample (for `s_t` and its bootstrap state),
    /// per expert and per goal observation.
    replay_offsets: Vec<ShiftOffset>,
    expert_offsets: Vec<ShiftOffset>,
    goal_offsets: Vec<ShiftOffset>,
    obs: Vec<u8>,
    bootstrap: Vec<u8>,
    expert: Vec<u8>,
    goal: Vec<u8>,
}

/// The learner's networks, optimisers and counters.
pub struct Learner {
    pub(crate) config: Config,
    support: Support,
    action_dim: usize,
    obs: ObsSpec,
    pub(crate) encoder: Sequential,
    pub(crate) critic: Sequential,
    pub(crate) policy: Sequential,
    pub(crate) target_encoder: Sequential,
    pub(crate) target_critic: Sequential,
    pub(crate) target_policy: Sequential,
    pub(crate) disc: Sequential,
    pub(crate) goal_disc: Sequential,
    disc_features: DiscFeatures,
    pub(crate) critic_opt: Adam,
    pub(crate) policy_opt: Adam,
    pub(crate) disc_opt: Adam,
    pub(crate) step: u64,
    buf: Buffers,
    phases: PhaseTimes,
}

/// Adam's moment decays and epsilon (PyTorch's and Sonnet's defaults).
const ADAM_BETAS: (f32, f32) = (0.9, 0.999);
const ADAM_EPS: f32 = 1e-8;

/// Whether an update computes D (and D_goal) on every next state of one
/// batch item with `k` steps and the actors' scores `scores` (the item's
/// `N` entries of `Batch::actor_scores`), and so reads every next frame of
/// it (`Batch::next_obs`). It does unless the reward has no discriminator,
/// or `imitation.reward_from_actor_scores` gives the item a finite score at
/// each of its `k` steps (`goal-imitation` always computes: actors score no
/// D_goal); an item it does not score is read only at its bootstrap frame,
/// that of its last step. Decided per item, so the few items actors sent
/// unscored (those collected before the first parameters reached them)
/// cost their own frames, not the whole batch's.
pub fn scores_item(cfg: &Config, k: u32, scores: &[f32]) -> bool {
    let kind = cfg.imitation.reward;
    if !uses_discriminator(kind) {
        return false;
    }
    let actor_scored = !uses_goal_discriminator(kind)
        && cfg.imitation.reward_from_actor_scores
        && (0..k as usize).all(|j| scores.get(j).is_some_and(|v| v.is_finite()));
    !actor_scored
}

fn check_len(name: &'static str, expected: usize, got: usize) -> Result<(), AgentError> {
    if expected == got {
        Ok(())
    } else {
        Err(AgentError::LengthMismatch {
            name,
            expected,
            got,
        })
    }
}

fn check_finite(loss: &'static str, value: f32, step: u64) -> Result<(), AgentError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(AgentError::NonFinite { loss, value, step })
    }
}

/// Writes `[a_rows ++ b_rows]` row by row into `out` (`[B, Fa + Fb]`).
fn concat_rows(a: &[f32], fa: usize, b: &[f32], fb: usize, out: &mut Tensor) {
    let rows = a.len() / fa;
    out.resize(&[rows, fa + fb]);
    for (r, dst) in out.data.chunks_exact_mut(fa + fb).enumerate() {
        dst[..fa].copy_from_slice(&a[r * fa..(r + 1) * fa]);
        dst[fa..].copy_from_slice(&b[r * fb..(r + 1) * fb]);
    }
}

/// `[features ++ condition]` row by row into `out` (`[B, F + C]`): the
/// heads' input with conditioning. Sample `s` takes the vector of its
/// observation `j(s)` (0 = `s_t`, `k` = `s_{t+k}`) from `conditions`
/// (`[B, N + 1, C]`, see [`Batch::conditions`]).
fn with_conditions<'t>(
    features: &Tensor,
    conditions: &[f32],
    c: usize,
    n: usize,
    j: impl Fn(usize) -> usize,
    out: &'t mut Tensor,
) -> &'t Tensor {
    let f = features.shape[1];
    let rows = features.shape[0];
    out.resize(&[rows, f + c]);
    for (s, dst) in out.data.chunks_exact_mut(f + c).enumerate() {
        dst[..f].copy_from_slice(&features.data[s * f..(s + 1) * f]);
        let at = (s * (n + 1) + j(s)) * c;
        dst[f..].copy_from_slice(&conditions[at..at + c]);
    }
    out
}

/// Most frames of next states scored in one pass of step 1: every step of
/// the paper's batch (256 x 5) in one (the layers between the frames and
/// the features hold a few samples at a time, so only the frames
/// themselves grow with the pass).
const NEXT_STATE_FRAMES: usize = 1280;

/// Steps of the N next states scored per pass: as many as fit in
/// [`NEXT_STATE_FRAMES`] frames (at least one), spread evenly over the
/// passes (5 steps of 64 frames: 3 + 2).
fn next_state_steps_per_pass(b: usize, n: usize) -> usize {
    let most = (NEXT_STATE_FRAMES / b.max(1)).clamp(1, n.max(1));
    n.div_ceil(n.div_ceil(most).max(1)).max(1)
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Forward and backward of one half of a discriminator loss: features of
/// one set (agent: `positive = false`, expert: `true`) through `head`, the
/// mean sigmoid cross-entropy against the set's label, gradients accumulated
/// into the head and (when asked) dL/dfeatures copied into `feat_grad`.
/// Returns (loss, accuracy).
fn disc_half(
    head: &mut Sequential,
    feats: &Tensor,
    positive: bool,
    buf_logits: &mut [f32],
    buf_grad: &mut Tensor,
    labels: &[f32],
    feat_grad: Option<&mut Tensor>,
) -> (f32, f32) {
    let out = head.forward(feats);
    buf_logits.copy_from_slice(&out.data);
    buf_grad.resize(&out.shape);
    let loss = nn::sigmoid_bce_with_logits(buf_logits, labels, &mut buf_grad.data);
    let correct = buf_logits
        .iter()
        .filter(|&&z| if positive { z > 0.0 } else { z < 0.0 })
        .count();
    let grad_in = head.backward(buf_grad);
    if let Some(g) = feat_grad {
        g.copy_from(grad_in);
    }
    (loss, correct as f32 / buf_logits.len() as f32)
}

impl Learner {
    /// Builds every network from `config` (seeded by `run.seed`), the target
    /// networks as copies of the online ones. CPC features come from the
    /// frozen encoder of `imitation.cpc_checkpoint`
    /// ([`crate::cpc::CpcFeatures`]; or [`Learner::with_feature_extractor`]).
    pub fn new(config: &Config) -> Result<Self, AgentError> {
        if config.imitation.features == FeatureKind::Cpc {
            let features = crate::cpc::CpcFeatures::from_config(config)?;
            return Self::build(config, Some(Box::new(features)));
        }
        Self::build(config, None)
    }

    /// Builds the learner with a frozen pretrained feature extractor for D
    /// (`imitation.features = "cpc"`).
    pub fn with_feature_extractor(
        config: &Config,
        extractor: Box<dyn FeatureExtractor>,
    ) -> Result<Self, AgentError> {
        Self::build(config, Some(extractor))
    }

    fn build(
        config: &Config,
        extractor: Option<Box<dyn FeatureExtractor>>,
    ) -> Result<Self, AgentError> {
        let net = &config.network;
        let d = &config.d4pg;
        let im = &config.imitation;
        let obs = ObsSpec::from_config(config);
        networks::check_torso_config(net, obs)?;
        if d.augment_shift > 0
            && !matches!(obs, ObsSpec::Pixels { size, .. } if (d.augment_shift as usize) < size)
        {
            return Err(AgentError::Config {
                field: "d4pg.augment_shift",
                value: d.augment_shift.to_string(),
                reason: "shifts frames: needs env.observation = \"pixels\" and less than env.image_size",
            });
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(config.run.seed);
        let a = action_dim(config.env.task);
        let f = net.feature_dim;
        // The heads' input: the torso's features, then the conditioning
        // vector (imitation.cpc_condition_k; none by default).
        let h = f + config.condition_len();
        let encoder = networks::torso("encoder", net, obs, &mut rng);
        let critic = networks::mlp("critic", h + a, &net.head_hidden, d.atoms, false, &mut rng);
        let policy = networks::mlp("policy", h, &net.head_hidden, a, true, &mut rng);
        let mut target_encoder = networks::torso("target_encoder", net, obs, &mut rng);
        let mut target_critic = networks::mlp(
            "target_critic",
            h + a,
            &net.head_hidden,
            d.atoms,
            false,
            &mut rng,
        );
        let mut target_policy =
            networks::mlp("target_policy", h, &net.head_hidden, a, true, &mut rng);
        copy_params(&encoder, &mut target_encoder);
        copy_params(&critic, &mut target_critic);
        copy_params(&policy, &mut target_policy);
        for t in [&mut target_encoder, &mut target_critic, &mut target_policy] {
            t.set_trainable(false);
        }
        let (disc_features, fd) = match (im.features, extractor) {
            (FeatureKind::Value, _) => (DiscFeatures::Value, f),
            (FeatureKind::Pixels, _) => (
                DiscFeatures::Own {
                    net: Box::new(networks::torso("discriminator_encoder", net, obs, &mut rng)),
                    trainable: true,
                },
                f,
            ),
            (FeatureKind::Random, _) => {
                let mut e = networks::torso("discriminator_encoder", net, obs, &mut rng);
                e.set_trainable(false);
                (
                    DiscFeatures::Own {
                        net: Box::new(e),
                        trainable: false,
                    },
                    f,
                )
            }
            (FeatureKind::Cpc, Some(mut x)) => {
                let dim = x.feature_dim();
                x.set_trainable(false);
                (
                    DiscFeatures::Own {
                        net: Box::new(ExtractorModule(x)),
                        trainable: false,
                    },
                    dim,
                )
            }
            (FeatureKind::Cpc, None) => return Err(AgentError::MissingFeatureExtractor),
        };
        let disc = networks::discriminator_head(
            "discriminator",
            fd,
            im.discriminator_layers,
            im.discriminator_hidden,
            &mut rng,
        );
        let goal_disc = networks::discriminator_head(
            "goal_discriminator",
            fd,
            im.discriminator_layers,
            im.discriminator_hidden,
            &mut rng,
        );
        let b = d.batch_size;
        let n = d.n_step;
        let frame = frame_len(config);
        let buf = Buffers {
            frames: Tensor::zeros(obs.shape(b)),
            next_frames: Tensor::zeros(obs.shape(next_state_steps_per_pass(b, n) * b)),
            gather: vec![0; next_state_steps_per_pass(b, n) * b * frame],
            obs: Tensor::zeros(obs.shape(b)),
            features: Tensor::zeros([b, f]),
            head_in: Tensor::zeros([b, h]),
            critic_in: Tensor::zeros([b, h + a]),
            target: Tensor::zeros([b, d.atoms]),
            logit_grad: Tensor::zeros([b, d.atoms]),
            probs: vec![0.0; d.atoms],
            row_loss: vec![0.0; b],
            feat_grad: Tensor::zeros([b, f]),
            act_grad: Tensor::zeros([b, a]),
            d_next: vec![0.0; b * n],
            goal_next: vec![0.0; b * n],
            scored_items: Vec::with_capacity(b),
            agent_feats: Tensor::zeros([b, fd]),
            expert_feats: Tensor::zeros([b, fd]),
            goal_feats: Tensor::zeros([b, fd]),
            d_agent_grad: Tensor::zeros([b, fd]),
            d_expert_grad: Tensor::zeros([b, fd]),
            d_logits: vec![0.0; b],
            d_grad: Tensor::zeros([b, 1]),
            zeros: vec![0.0; b],
            ones: vec![1.0; b],
            priorities: vec![0.0; b],
            shift: if d.augment_shift > 0 {
                ShiftBuffers {
                    replay_offsets: vec![(0, 0); b],
                    expert_offsets: vec![(0, 0); b],
                    goal_offsets: vec![(0, 0); b],
                    obs: vec![0; b * frame],
                    bootstrap: vec![0; b * frame],
                    expert: vec![0; b * frame],
                    goal: vec![0; b * frame],
                }
            } else {
                ShiftBuffers::default()
            },
        };
        Ok(Self {
            config: config.clone(),
            support: Support::new(d.v_min, d.v_max, d.atoms),
            action_dim: a,
            obs,
            encoder,
            critic,
            policy,
            target_encoder,
            target_critic,
            target_policy,
            disc,
            goal_disc,
            disc_features,
            critic_opt: Adam::new(d.critic_lr, ADAM_BETAS.0, ADAM_BETAS.1, ADAM_EPS),
            policy_opt: Adam::new(d.actor_lr, ADAM_BETAS.0, ADAM_BETAS.1, ADAM_EPS),
            disc_opt: Adam::new(im.discriminator_lr, ADAM_BETAS.0, ADAM_BETAS.1, ADAM_EPS),
            step: 0,
            buf,
            phases: PhaseTimes::default(),
        })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Learner steps taken (updates applied).
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The priorities of the last update's samples: the unweighted
    /// per-sample critic cross-entropy, in batch order.
    pub fn priorities(&self) -> &[f32] {
        &self.buf.priorities
    }

    /// How long the phases of the last update took.
    pub fn phase_times(&self) -> PhaseTimes {
        self.phases
    }

    /// `D(s')` of the last update's next states, `[B, N]`.
    pub fn imitation_rewards(&self) -> &[f32] {
        &self.buf.d_next
    }

    /// Every module, with a stable name, for checkpoints.
    pub(crate) fn modules(&self) -> Vec<(&'static str, &dyn Module)> {
        let mut v: Vec<(&'static str, &dyn Module)> = vec![
            ("encoder", &self.encoder),
            ("critic", &self.critic),
            ("policy", &self.policy),
            ("target_encoder", &self.target_encoder),
            ("target_critic", &self.target_critic),
            ("target_policy", &self.target_policy),
            ("discriminator", &self.disc),
            ("goal_discriminator", &self.goal_disc),
        ];
        if let DiscFeatures::Own { net, .. } = &self.disc_features {
            v.push(("discriminator_features", net.as_ref()));
        }
        v
    }

    /// Every module, mutably, in the order of [`Learner::modules`].
    pub(crate) fn modules_mut(&mut self) -> Vec<&mut dyn Module> {
        let mut v: Vec<&mut dyn Module> = vec![
            &mut self.encoder,
            &mut self.critic,
            &mut self.policy,
            &mut self.target_encoder,
            &mut self.target_critic,
            &mut self.target_policy,
            &mut self.disc,
            &mut self.goal_disc,
        ];
        if let DiscFeatures::Own { net, .. } = &mut self.disc_features {
            v.push(net.as_mut());
        }
        v
    }

    /// The modules an actor needs (policy + D), in blob order: the torso,
    /// the policy head, D's head and, for non-value features, D's own network.
    pub fn acting_modules(&self) -> Vec<&dyn Module> {
        let mut v: Vec<&dyn Module> = vec![&self.encoder, &self.policy, &self.disc];
        if let DiscFeatures::Own { net, .. } = &self.disc_features {
            v.push(net.as_ref());
        }
        v
    }

    /// Bytes of the parameter blob [`Learner::write_blob`] writes.
    pub fn blob_len(&self) -> usize {
        crate::acting::blob_size(&self.acting_modules()).total()
    }

    /// Writes the acting parameters, versioned by the learner step, into
    /// `out` (at least [`Learner::blob_len`] bytes; typically a loaned
    /// shared-memory slice). Returns the bytes written.
    pub fn write_blob(&self, out: &mut [u8]) -> Result<usize, AgentError> {
        crate::acting::write_blob(&self.acting_modules(), self.step, out)
    }

    fn check_inputs(
        &self,
        batch: &Batch<'_>,
        expert: &[u8],
        goal: &[u8],
    ) -> Result<(), AgentError> {
        let b = self.config.d4pg.batch_size;
        let n = self.config.d4pg.n_step;
        let frame = frame_len(&self.config);
        check_len("batch.obs", b * frame, batch.obs.len())?;
        check_len("batch.actions", b * self.action_dim, batch.actions.len())?;
        check_len("batch.sparse_rewards", b * n, batch.sparse_rewards.len())?;
        check_len("batch.dense_rewards", b * n, batch.dense_rewards.len())?;
        check_len("batch.next_obs", b * n * frame, batch.next_obs.len())?;
        check_len("batch.steps", b, batch.steps.len())?;
        check_len(
            "batch.bootstrap_discount",
            b,
            batch.bootstrap_discount.len(),
        )?;
        check_len(
            "batch.importance_weights",
            b,
            batch.importance_weights.len(),
        )?;
        check_len("batch.actor_scores", b * n, batch.actor_scores.len())?;
        check_len(
            "batch.conditions",
            b * (n + 1) * self.config.condition_len(),
            batch.conditions.len(),
        )?;
        check_len("expert_frames", b * frame, expert.len())?;
        if uses_goal_discriminator(self.config.imitation.reward) {
            check_len("goal_frames", b * frame, goal.len())?;
        }
        if let Some(&s) = batch.steps.iter().find(|&&s| s == 0 || s as usize > n) {
            return Err(AgentError::Config {
                field: "batch.steps",
                value: s.to_string(),
                reason: "every sequence needs 1..=n_step steps",
            });
        }
        Ok(())
    }

    /// One learner step on `batch`, with `expert_frames` (`[B, S, S, 3k]`,
    /// sampled from the demonstrations and stacked like the batch's, see
    /// [`crate::ExpertFrames::with_frame_stack`]) and `goal_frames` (the same shape,
    /// from the last 1/M of each demonstration; may be empty unless the
    /// reward is `goal-imitation`). On success the parameters have moved and
    /// [`Learner::priorities`] holds the new priorities; on a non-finite loss
    /// or gradient the error names it and no parameter has changed.
    pub fn update(
        &mut self,
        batch: &Batch<'_>,
        expert_frames: &[u8],
        goal_frames: &[u8],
    ) -> Result<UpdateMetrics, AgentError> {
        let mut metrics = self.gradients(batch, expert_frames, goal_frames)?;
        let mut clock = std::time::Instant::now();
        self.apply_gradients();
        self.phases.apply_ms = lap(&mut clock);
        metrics.step = self.step;
        Ok(metrics)
    }

    /// Steps 1 to 5 of an update and the finite checks: every loss and
    /// gradient of this batch, accumulated into the parameters' `grad`
    /// (unclipped), with the parameters themselves left unchanged. The
    /// metrics' `step` is the current step. For gradient checks and
    /// debugging; [`Learner::update`] is this plus the optimiser steps.
    pub fn gradients(
        &mut self,
        batch: &Batch<'_>,
        expert_frames: &[u8],
        goal_frames: &[u8],
    ) -> Result<UpdateMetrics, AgentError> {
        self.check_inputs(batch, expert_frames, goal_frames)?;
        let cfg = &self.config;
        let b = cfg.d4pg.batch_size;
        let n = cfg.d4pg.n_step;
        let gamma = cfg.d4pg.discount;
        let kind = cfg.imitation.reward;
        let alpha = cfg.imitation.alpha;
        let use_d = uses_discriminator(kind);
        let use_goal = uses_goal_discriminator(kind);
        let grad_to_torso = cfg.imitation.discriminator_grad_to_torso;
        let frame = frame_len(cfg);
        let obs = self.obs;
        let f = cfg.network.feature_dim;
        let c = cfg.condition_len();
        // Width of the heads' input: features, then the conditioning vector.
        let h = f + c;
        let a = self.action_dim;
        let atoms = cfg.d4pg.atoms;
        let step = self.step;
        let shift_pad = cfg.d4pg.augment_shift as usize;
        let seed = cfg.run.seed;
        let buf = &mut self.buf;

        for m in [
            &mut self.encoder,
            &mut self.critic,
            &mut self.policy,
            &mut self.disc,
            &mut self.goal_disc,
        ] {
            zero_grad(m);
        }
        if let DiscFeatures::Own { net, .. } = &mut self.disc_features {
            zero_grad(net.as_mut());
        }

        let mut clock = std::time::Instant::now();
        let mut phases = PhaseTimes::default();

        // 1. D(s') and D_goal(s') on the next states of the items that need
        //    them (`scores_item`: all, unless imitation.reward_from_actor_scores
        //    gives an item the actors' own scores), up to a pass's frames at a
        //    time (each frame's score is the same per-sample computation).
        if use_d {
            let scored = &mut buf.scored_items;
            scored.clear();
            for s in 0..b {
                let row = s * n..(s + 1) * n;
                if scores_item(cfg, batch.steps[s], &batch.actor_scores[row.clone()]) {
                    scored.push(s);
                } else {
                    buf.d_next[row.clone()].copy_from_slice(&batch.actor_scores[row]);
                }
            }
            let per_pass = next_state_steps_per_pass(b, n) * b;
            let entries = scored.len() * n;
            for first in (0..entries).step_by(per_pass.max(1)) {
                let pass = first..(first + per_pass).min(entries);
                let frames = pass.len();
                // Entry e is step e % n of the (e / n)-th scored item.
                for (j, e) in pass.clone().enumerate() {
                    let src = (scored[e / n] * n + e % n) * frame;
                    buf.gather[j * frame..(j + 1) * frame]
                        .copy_from_slice(&batch.next_obs[src..src + frame]);
                }
                let next = &buf.gather[..frames * frame];
                let feats = match &mut self.disc_features {
                    DiscFeatures::Value => {
                        obs.infer(&mut self.encoder, next, frames, &mut buf.next_frames)
                    }
                    DiscFeatures::Own { net, .. } => {
                        obs.infer(net.as_mut(), next, frames, &mut buf.next_frames)
                    }
                };
                let logits = self.disc.infer(feats);
                for (j, e) in pass.clone().enumerate() {
                    buf.d_next[scored[e / n] * n + e % n] = sigmoid(logits.data[j]);
                }
                if use_goal {
                    let logits = self.goal_disc.infer(feats);
                    for (j, e) in pass.clone().enumerate() {
                        buf.goal_next[scored[e / n] * n + e % n] = sigmoid(logits.data[j]);
                    }
                }
            }
        }

        phases.next_state_scores_ms = lap(&mut clock);

        // The random shift of s_t and the bootstrap states (one offset per
        // sample for both), and of the expert and goal observations.
        let (shift, obs_bytes, expert_frames, goal_frames) = if shift_pad > 0 {
            let ObsSpec::Pixels { size, stack } = obs else {
                unreachable!("Learner::build refuses d4pg.augment_shift without frames")
            };
            let sh = &mut buf.shift;
            let channels = 3 * stack;
            for (stream, offsets) in [
                (ShiftStream::Replay, &mut sh.replay_offsets),
                (ShiftStream::Expert, &mut sh.expert_offsets),
                (ShiftStream::Goal, &mut sh.goal_offsets),
            ] {
                shift_offsets(seed, step, stream, shift_pad, offsets);
            }
            let o = &sh.replay_offsets;
            shift_batch(batch.obs, size, channels, shift_pad, o, &mut sh.obs);
            let o = &sh.expert_offsets;
            shift_batch(expert_frames, size, channels, shift_pad, o, &mut sh.expert);
            if use_goal {
                let o = &sh.goal_offsets;
                shift_batch(goal_frames, size, channels, shift_pad, o, &mut sh.goal);
            }
            (
                Some((size, channels)),
                &buf.shift.obs[..],
                &buf.shift.expert[..],
                if use_goal {
                    &buf.shift.goal[..]
                } else {
                    goal_frames
                },
            )
        } else {
            (None, batch.obs, expert_frames, goal_frames)
        };

        // 2. The projected N-step target distribution.
        for s in 0..b {
            let last = batch.steps[s] as usize - 1;
            let src = (s * n + last) * frame;
            buf.gather[s * frame..(s + 1) * frame]
                .copy_from_slice(&batch.next_obs[src..src + frame]);
        }
        let bootstrap = match shift {
            Some((size, channels)) => {
                let (o, out) = (&buf.shift.replay_offsets, &mut buf.shift.bootstrap);
                shift_batch(&buf.gather[..b * frame], size, channels, shift_pad, o, out);
                &buf.shift.bootstrap[..]
            }
            None => &buf.gather[..b * frame],
        };
        let target_feats = obs.infer(&mut self.target_encoder, bootstrap, b, &mut buf.frames);
        let target_in = if c > 0 {
            with_conditions(
                target_feats,
                batch.conditions,
                c,
                n,
                |s| batch.steps[s] as usize,
                &mut buf.head_in,
            )
        } else {
            target_feats
        };
        let target_actions = self.target_policy.infer(target_in);
        concat_rows(
            &target_in.data,
            h,
            &target_actions.data,
            a,
            &mut buf.critic_in,
        );
        let target_logits = self.target_critic.infer(&buf.critic_in);
        let mut reward_sum = 0.0f64;
        let mut imitation_sum = 0.0f64;
        let mut valid_steps = 0usize;
        for s in 0..b {
            let steps = batch.steps[s] as usize;
            // Mix the per-step rewards into the (reused) d_next row of this sample.
            let mut ret = 0.0f32;
            let mut weight = 1.0f32;
            for k in 0..steps {
                let i = s * n + k;
                let signals = StepSignals {
                    sparse: batch.sparse_rewards[i],
                    dense: batch.dense_rewards[i],
                    imitation: if use_d { buf.d_next[i] } else { 0.0 },
                    goal: if use_goal { buf.goal_next[i] } else { 0.0 },
                };
                let r = mix_reward(kind, alpha, signals);
                reward_sum += f64::from(r);
                imitation_sum += f64::from(signals.imitation);
                ret += weight * r;
                weight *= gamma;
            }
            valid_steps += steps;
            softmax(
                &target_logits.data[s * atoms..(s + 1) * atoms],
                &mut buf.probs,
            );
            let row = &mut buf.target.data[s * atoms..(s + 1) * atoms];
            self.support
                .project(&buf.probs, ret, batch.bootstrap_discount[s], row);
        }

        phases.target_ms = lap(&mut clock);

        // Expert and goal features that do not need the torso's cache
        // (none when the reward uses no discriminator: D is not trained then).
        let value_feats = use_d && matches!(self.disc_features, DiscFeatures::Value);
        if value_feats {
            if !grad_to_torso {
                let feats = obs.infer(&mut self.encoder, expert_frames, b, &mut buf.frames);
                buf.expert_feats.copy_from(feats);
            }
            if use_goal {
                let feats = obs.infer(&mut self.encoder, goal_frames, b, &mut buf.frames);
                buf.goal_feats.copy_from(feats);
            }
        }

        phases.expert_features_ms = lap(&mut clock);

        // 3. The torso on s_t (kept for its backward), then the policy loss.
        buf.features
            .copy_from(obs.forward(&mut self.encoder, obs_bytes, b, &mut buf.obs));
        let head_in = if c > 0 {
            with_conditions(
                &buf.features,
                batch.conditions,
                c,
                n,
                |_| 0,
                &mut buf.head_in,
            )
        } else {
            &buf.features
        };
        let policy_actions = self.policy.forward(head_in);
        concat_rows(
            &head_in.data,
            h,
            &policy_actions.data,
            a,
            &mut buf.critic_in,
        );
        let logits = self.critic.forward(&buf.critic_in);
        buf.logit_grad.resize(&logits.shape);
        let mut q_sum = 0.0f64;
        for s in 0..b {
            softmax(&logits.data[s * atoms..(s + 1) * atoms], &mut buf.probs);
            let q = self.support.mean(&buf.probs);
            q_sum += f64::from(q);
            let g = &mut buf.logit_grad.data[s * atoms..(s + 1) * atoms];
            for (i, gi) in g.iter_mut().enumerate() {
                *gi = -buf.probs[i] * (self.support.atom(i) - q) / b as f32;
            }
        }
        let mean_q = (q_sum / b as f64) as f32;
        let policy_loss = -mean_q;
        let d_input = self.critic.backward(&buf.logit_grad);
        buf.act_grad.resize(&[b, a]);
        for s in 0..b {
            buf.act_grad.data[s * a..(s + 1) * a]
                .copy_from_slice(&d_input.data[s * (h + a) + h..(s + 1) * (h + a)]);
        }
        self.policy.backward(&buf.act_grad);
        zero_grad(&mut self.critic);

        phases.policy_ms = lap(&mut clock);

        // 5a. D's agent half on value features (before the torso's backward).
        let mut d_loss = 0.0;
        let mut acc_agent = 0.0;
        let mut acc_expert = 0.0;
        if value_feats {
            let (l, acc) = disc_half(
                &mut self.disc,
                &buf.features,
                false,
                &mut buf.d_logits,
                &mut buf.d_grad,
                &buf.zeros,
                grad_to_torso.then_some(&mut buf.d_agent_grad),
            );
            d_loss += l;
            acc_agent = acc;
            buf.agent_feats.copy_from(&buf.features);
        }

        phases.discriminator_ms = lap(&mut clock);

        // 4. The critic loss and its backward into the torso.
        let head_in = if c > 0 { &buf.head_in } else { &buf.features };
        concat_rows(&head_in.data, h, batch.actions, a, &mut buf.critic_in);
        let logits = self.critic.forward(&buf.critic_in);
        nn::softmax_cross_entropy(logits, &buf.target, &mut buf.logit_grad, &mut buf.row_loss);
        let mut critic_sum = 0.0f64;
        for s in 0..b {
            let w = batch.importance_weights[s];
            critic_sum += f64::from(w * buf.row_loss[s]);
            buf.priorities[s] = buf.row_loss[s];
            for g in &mut buf.logit_grad.data[s * atoms..(s + 1) * atoms] {
                *g *= w / b as f32;
            }
        }
        let critic_loss = (critic_sum / b as f64) as f32;
        let d_input = self.critic.backward(&buf.logit_grad);
        buf.feat_grad.resize(&[b, f]);
        for s in 0..b {
            buf.feat_grad.data[s * f..(s + 1) * f]
                .copy_from_slice(&d_input.data[s * (h + a)..s * (h + a) + f]);
        }
        if value_feats && grad_to_torso {
            for (g, d) in buf.feat_grad.data.iter_mut().zip(&buf.d_agent_grad.data) {
                *g += d;
            }
        }
        self.encoder.backward(&buf.feat_grad);

        phases.critic_ms = lap(&mut clock);

        // 5b. The rest of D (and D_goal).
        let disc_features = if use_d {
            Some(&mut self.disc_features)
        } else {
            None
        };
        match disc_features {
            None => {}
            Some(DiscFeatures::Value) => {
                if grad_to_torso {
                    let feats = obs.forward(&mut self.encoder, expert_frames, b, &mut buf.frames);
                    buf.expert_feats.copy_from(feats);
                }
                let (l, acc) = disc_half(
                    &mut self.disc,
                    &buf.expert_feats,
                    true,
                    &mut buf.d_logits,
                    &mut buf.d_grad,
                    &buf.ones,
                    grad_to_torso.then_some(&mut buf.d_expert_grad),
                );
                d_loss += l;
                acc_expert = acc;
                if grad_to_torso {
                    self.encoder.backward(&buf.d_expert_grad);
                }
            }
            Some(DiscFeatures::Own { net, trainable }) => {
                let trainable = *trainable;
                buf.agent_feats.copy_from(if trainable {
                    obs.forward(net.as_mut(), obs_bytes, b, &mut buf.obs)
                } else {
                    obs.infer(net.as_mut(), obs_bytes, b, &mut buf.obs)
                });
                let (l, acc) = disc_half(
                    &mut self.disc,
                    &buf.agent_feats,
                    false,
                    &mut buf.d_logits,
                    &mut buf.d_grad,
                    &buf.zeros,
                    trainable.then_some(&mut buf.d_agent_grad),
                );
                d_loss += l;
                acc_agent = acc;
                if trainable {
                    net.backward(&buf.d_agent_grad);
                }
                buf.expert_feats.copy_from(if trainable {
                    obs.forward(net.as_mut(), expert_frames, b, &mut buf.frames)
                } else {
                    obs.infer(net.as_mut(), expert_frames, b, &mut buf.frames)
                });
                let (l, acc) = disc_half(
                    &mut self.disc,
                    &buf.expert_feats,
                    true,
                    &mut buf.d_logits,
                    &mut buf.d_grad,
                    &buf.ones,
                    trainable.then_some(&mut buf.d_expert_grad),
                );
                d_loss += l;
                acc_expert = acc;
                if trainable {
                    net.backward(&buf.d_expert_grad);
                }
                if use_goal {
                    let feats = obs.infer(net.as_mut(), goal_frames, b, &mut buf.frames);
                    buf.goal_feats.copy_from(feats);
                }
            }
        }
        let (mut goal_loss, mut goal_acc) = (0.0, 0.0);
        if use_goal {
            let (l0, _) = disc_half(
                &mut self.goal_disc,
                &buf.agent_feats,
                false,
                &mut buf.d_logits,
                &mut buf.d_grad,
                &buf.zeros,
                None,
            );
            let (l1, acc) = disc_half(
                &mut self.goal_disc,
                &buf.goal_feats,
                true,
                &mut buf.d_logits,
                &mut buf.d_grad,
                &buf.ones,
                None,
            );
            goal_loss = l0 + l1;
            goal_acc = acc;
        }

        phases.discriminator_ms += lap(&mut clock);
        self.phases = phases;

        // 6. Checks, clipping, steps.
        check_finite("critic_loss", critic_loss, step)?;
        check_finite("policy_loss", policy_loss, step)?;
        check_finite("d_loss", d_loss, step)?;
        check_finite("goal_d_loss", goal_loss, step)?;
        let critic_norm = nn::global_grad_norm(&[&self.encoder, &self.critic]);
        check_finite("critic_grad_norm", critic_norm, step)?;
        let policy_norm = global_grad_norm(&[&self.policy]);
        check_finite("policy_grad_norm", policy_norm, step)?;
        let d_norm = match &self.disc_features {
            DiscFeatures::Own {
                net,
                trainable: true,
            } => global_grad_norm(&[&self.disc, net.as_ref()]),
            _ => global_grad_norm(&[&self.disc]),
        };
        check_finite("d_grad_norm", d_norm, step)?;

        let valid = valid_steps.max(1) as f64;
        Ok(UpdateMetrics {
            step,
            critic_loss,
            policy_loss,
            mean_q,
            d_loss,
            d_accuracy_agent: acc_agent,
            d_accuracy_expert: acc_expert,
            goal_d_loss: goal_loss,
            goal_d_accuracy_expert: goal_acc,
            mean_imitation_reward: (imitation_sum / valid) as f32,
            mean_reward: (reward_sum / valid) as f32,
            critic_grad_norm: critic_norm,
            policy_grad_norm: policy_norm,
            d_grad_norm: d_norm,
        })
    }

    /// Clips and applies the gradients [`Learner::gradients`] left, steps
    /// the counter and refreshes the target networks when due.
    fn apply_gradients(&mut self) {
        let cfg = &self.config;
        let use_goal = uses_goal_discriminator(cfg.imitation.reward);
        // A clip norm of 0 is "off", for the critic as for D.
        if cfg.d4pg.critic_clip_norm > 0.0 {
            clip_grad_global_norm_many(
                &mut [&mut self.encoder, &mut self.critic],
                cfg.d4pg.critic_clip_norm,
            );
        }
        let d_clip = cfg.imitation.discriminator_clip_norm;
        if d_clip > 0.0 {
            match &mut self.disc_features {
                DiscFeatures::Own {
                    net,
                    trainable: true,
                } => {
                    clip_grad_global_norm_many(&mut [&mut self.disc, net.as_mut()], d_clip);
                }
                _ => {
                    clip_grad_global_norm_many(&mut [&mut self.disc], d_clip);
                }
            }
        }
        self.critic_opt.step(&mut self.encoder);
        self.critic_opt.step(&mut self.critic);
        self.policy_opt.step(&mut self.policy);
        self.disc_opt.step(&mut self.disc);
        if let DiscFeatures::Own {
            net,
            trainable: true,
        } = &mut self.disc_features
        {
            self.disc_opt.step(net.as_mut());
        }
        if use_goal {
            self.disc_opt.step(&mut self.goal_disc);
        }
        self.step += 1;
        if self
            .step
            .is_multiple_of(cfg.d4pg.target_update_period.max(1))
        {
            copy_params(&self.encoder, &mut self.target_encoder);
            copy_params(&self.critic, &mut self.target_critic);
            copy_params(&self.policy, &mut self.target_policy);
        }
    }

    /// Visits every parameter of every network (online, target, D, D_goal,
    /// D's own features), in a fixed order.
    pub fn visit_params(&self, f: &mut dyn FnMut(&nn::Param)) {
        for (_, m) in self.modules() {
            m.visit_params(f);
        }
    }

    /// Visits every parameter mutably, in the order of [`Learner::visit_params`].
    pub fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut nn::Param)) {
        for m in self.modules_mut() {
            m.visit_params_mut(f);
        }
    }

    /// The deterministic policy `pi(s)` for `B` observations (`[B, S, S, 3k]`),
    /// written into `out` (`[B, A]`). Not for a conditioned policy
    /// (`imitation.cpc_condition_k > 0`), which acts through
    /// [`crate::ActingNetworks::act_with`].
    pub fn policy_actions(&mut self, frames: &[u8], out: &mut [f32]) -> Result<(), AgentError> {
        if self.config.condition_len() > 0 {
            return Err(AgentError::Config {
                field: "imitation.cpc_condition_k",
                value: self.config.imitation.cpc_condition_k.to_string(),
                reason: "Learner::policy_actions takes no conditioning vectors",
            });
        }
        let b = self.config.d4pg.batch_size;
        check_len("frames", b * frame_len(&self.config), frames.len())?;
        check_len("out", b * self.action_dim, out.len())?;
        let feats = self
            .obs
            .infer(&mut self.encoder, frames, b, &mut self.buf.frames);
        out.copy_from_slice(&self.policy.infer(feats).data);
        Ok(())
    }

    /// `D(s)` for `B` observations (`[B, S, S, 3k]`), with the current
    /// discriminator; written into `out` (`[B]`). Used by tests and
    /// evaluation; the actor uses [`crate::ActingNetworks`].
    pub fn discriminator_scores(
        &mut self,
        frames: &[u8],
        out: &mut [f32],
    ) -> Result<(), AgentError> {
        let b = self.config.d4pg.batch_size;
        check_len("frames", b * frame_len(&self.config), frames.len())?;
        check_len("out", b, out.len())?;
        let scratch = &mut self.buf.frames;
        let feats = match &mut self.disc_features {
            DiscFeatures::Value => self.obs.infer(&mut self.encoder, frames, b, scratch),
            DiscFeatures::Own { net, .. } => self.obs.infer(net.as_mut(), frames, b, scratch),
        };
        let logits = self.disc.infer(feats);
        for (o, &z) in out.iter_mut().zip(&logits.data) {
            *o = sigmoid(z);
        }
        Ok(())
    }
}

/// Adapts a boxed [`FeatureExtractor`] to a boxed [`Module`].
pub(crate) struct ExtractorModule(pub(crate) Box<dyn FeatureExtractor>);

impl Module for ExtractorModule {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        self.0.forward(input)
    }
    fn infer(&mut self, input: &Tensor) -> &Tensor {
        self.0.infer(input)
    }
    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        self.0.backward(grad_output)
    }
    fn visit_params(&self, f: &mut dyn FnMut(&nn::Param)) {
        self.0.visit_params(f)
    }
    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut nn::Param)) {
        self.0.visit_params_mut(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn steps_per_pass_cover_every_step_evenly() {
        assert_eq!(next_state_steps_per_pass(64, 5), 5);
        assert_eq!(next_state_steps_per_pass(256, 5), 5);
        assert_eq!(next_state_steps_per_pass(300, 5), 3);
        assert_eq!(next_state_steps_per_pass(1000, 5), 1);
        assert_eq!(next_state_steps_per_pass(4, 5), 5);
        assert_eq!(next_state_steps_per_pass(500, 5), 2);
        assert_eq!(next_state_steps_per_pass(8, 1), 1);
    }

    /// `d4pg.augment_shift`: a single bright pixel of `s_t` and the same
    /// pixel of its bootstrap state land at the same shifted place (the
    /// offset drawn for the sample), in observations of the same shape;
    /// the networks read the shifted `s_t`; the same seed gives the same
    /// update, bit for bit.
    #[test]
    fn random_shift_moves_s_and_its_bootstrap_state_alike() {
        let mut c = Config::default();
        c.env.image_size = 8;
        c.env.frame_stack = 2;
        c.network.encoder_channels = vec![4];
        c.network.feature_dim = 6;
        c.network.head_hidden = vec![8];
        c.d4pg.batch_size = 16;
        c.d4pg.n_step = 2;
        c.d4pg.augment_shift = 2;
        c.run.seed = 9;
        let (b, n, size, ch, pad) = (16, 2, 8, 6, 2);
        let frame = frame_len(&c);
        assert_eq!(frame, size * size * ch);
        let mut batch = BatchBuffers::zeros(&c);
        let lit = |s: usize| (2 + s % 4, 2 + (s / 4) % 4);
        for s in 0..b {
            let (y, x) = lit(s);
            let at = (y * size + x) * ch;
            batch.obs[s * frame + at..s * frame + at + ch].fill(255);
            // steps = n: the bootstrap state is next_obs[s, n - 1].
            let boot = (s * n + n - 1) * frame + at;
            batch.next_obs[boot..boot + ch].fill(255);
        }
        let expert = vec![7u8; b * frame];
        let mut learner = Learner::new(&c).unwrap();
        let m1 = learner.update(&batch.as_batch(), &expert, &[]).unwrap();
        let sh = &learner.buf.shift;
        assert_eq!(sh.obs.len(), batch.obs.len());
        assert_eq!(sh.bootstrap.len(), b * frame);
        let find = |obs: &[u8]| -> Vec<(usize, usize)> {
            (0..size * size)
                .filter(|&p| obs[p * ch..(p + 1) * ch].iter().all(|&v| v == 255))
                .map(|p| (p / size, p % size))
                .collect()
        };
        let mut moved = 0;
        for s in 0..b {
            let (y, x) = lit(s);
            let (dx, dy) = sh.replay_offsets[s];
            let want = (y + pad - dy, x + pad - dx);
            let got_s = find(&sh.obs[s * frame..(s + 1) * frame]);
            let got_next = find(&sh.bootstrap[s * frame..(s + 1) * frame]);
            assert_eq!(got_s, vec![want], "sample {s}: s_t");
            assert_eq!(got_next, vec![want], "sample {s}: its bootstrap state");
            moved += usize::from(want != (y, x));
            // The torso's input is the shifted s_t (NCHW, channel 0).
            let plane = size * size;
            let v = learner.buf.obs.data[s * ch * plane + want.0 * size + want.1];
            assert!(
                (v - 1.0).abs() < 1e-6,
                "sample {s}: the network reads the shifted frame"
            );
        }
        assert!(moved > b / 2, "most samples move ({moved} of {b})");
        // The same seed: the same update; another seed: other offsets.
        let mut again = Learner::new(&c).unwrap();
        let m2 = again.update(&batch.as_batch(), &expert, &[]).unwrap();
        assert_eq!(m1, m2);
        let mut o = vec![(0, 0); b];
        crate::augment::shift_offsets(10, 0, ShiftStream::Replay, pad, &mut o);
        assert_ne!(o, learner.buf.shift.replay_offsets);
    }

    /// The scores of step 1, several steps per pass, are `D(s')` of each
    /// step's frames in their places (batch 100, 5 steps: passes of 2, 2, 1).
    #[test]
    fn next_state_scores_are_each_frames_score() {
        let mut c = Config::default();
        c.env.image_size = 8;
        c.network.encoder_channels = vec![4];
        c.network.feature_dim = 6;
        c.network.head_hidden = vec![8];
        c.d4pg.batch_size = 100;
        c.d4pg.n_step = 5;
        let (b, n, frame) = (100, 5, frame_len(&c));
        let mut learner = Learner::new(&c).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut batch = BatchBuffers::zeros(&c);
        batch.next_obs.iter_mut().for_each(|x| *x = rng.random());
        batch.obs.iter_mut().for_each(|x| *x = rng.random());
        let expert: Vec<u8> = (0..b * frame).map(|_| rng.random()).collect();
        learner.gradients(&batch.as_batch(), &expert, &[]).unwrap();
        let scored = learner.imitation_rewards().to_vec();
        let mut frames = vec![0u8; b * frame];
        let mut want = vec![0.0f32; b];
        for k in 0..n {
            for s in 0..b {
                let src = (s * n + k) * frame;
                frames[s * frame..(s + 1) * frame]
                    .copy_from_slice(&batch.next_obs[src..src + frame]);
            }
            learner.discriminator_scores(&frames, &mut want).unwrap();
            for s in 0..b {
                let got = scored[s * n + k];
                assert!(
                    (got - want[s]).abs() <= 1e-6,
                    "sample {s}, step {k}: {got} vs {}",
                    want[s]
                );
            }
        }
    }
}
