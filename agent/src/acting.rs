//! The acting side: the policy and `D(s')` on one frame, from a parameter
//! blob, for the actor process (early termination when `D(s') < beta`).

use crate::AgentError;
use crate::blob::{BlobError, BlobSize, BlobWriter, ParamBlob};
use crate::learning::FeatureExtractor;
use crate::networks::{self, ObsSpec, action_dim};
use nn::{Module, Sequential, Tensor};
use protocol::config::{Config, FeatureKind};
use rand::SeedableRng;

/// The blob size of `modules`' parameters.
pub fn blob_size(modules: &[&dyn Module]) -> BlobSize {
    let mut size = BlobSize::default();
    for m in modules {
        m.visit_params(&mut |p| size.add(&p.name, &p.shape));
    }
    size
}

/// Writes `modules`' parameters as a blob of `param_version` into `out`;
/// returns the bytes written.
pub fn write_blob(
    modules: &[&dyn Module],
    param_version: u64,
    out: &mut [u8],
) -> Result<usize, AgentError> {
    let size = blob_size(modules);
    let mut w = BlobWriter::new(out, size, param_version)?;
    for m in modules {
        m.visit_params(&mut |p| w.push(&p.name, &p.shape, &p.value));
    }
    Ok(size.total())
}

/// Loads every parameter of `modules` from the blob tensor of its name,
/// checking all names and shapes first (nothing changes on error).
pub fn load_blob(blob: &ParamBlob<'_>, modules: &mut [&mut dyn Module]) -> Result<(), AgentError> {
    let mut problem: Option<BlobError> = None;
    for m in modules.iter() {
        m.visit_params(&mut |p| {
            if problem.is_some() {
                return;
            }
            match blob.get(&p.name) {
                Err(e) => problem = Some(e),
                Ok(t) if t.shape != p.shape => {
                    problem = Some(BlobError::ShapeMismatch {
                        name: p.name.clone(),
                        expected: p.shape.clone(),
                        got: t.shape.clone(),
                    })
                }
                Ok(_) => {}
            }
        });
    }
    if let Some(e) = problem {
        return Err(e.into());
    }
    for m in modules.iter_mut() {
        m.visit_params_mut(&mut |p| {
            if let Ok(t) = blob.get(&p.name) {
                t.copy_to(&mut p.value);
            }
        });
    }
    Ok(())
}

/// The policy and the discriminator, for one frame at a time.
pub struct ActingNetworks {
    encoder: Sequential,
    policy: Sequential,
    disc: Sequential,
    disc_net: Option<Box<dyn Module>>,
    obs: ObsSpec,
    frame: Tensor,
    /// `[features ++ condition]` for a conditioned policy.
    head_in: Tensor,
    /// f32 of conditioning the policy takes (`Config::condition_len`).
    condition_len: usize,
    action: Vec<f32>,
    param_version: u64,
    /// A behaviour-cloning policy ([`crate::bc`]) instead of the D4PG
    /// networks above (which are then empty).
    bc: Option<Box<crate::bc::BcNetwork>>,
}

impl ActingNetworks {
    /// Builds the acting networks of `config` and loads them from `blob`:
    /// the D4PG policy (and D), or a behaviour-cloning network when the
    /// blob holds one ([`crate::bc::is_bc_blob`]).
    /// CPC features need [`ActingNetworks::with_feature_extractor`].
    pub fn from_blob(blob: &[u8], config: &Config) -> Result<Self, AgentError> {
        if crate::bc::is_bc_blob(blob) {
            let mut net = crate::bc::BcNetwork::new(config, 0)?;
            let param_version = net.load(blob)?;
            return Ok(Self {
                encoder: Sequential::new(Vec::new()),
                policy: Sequential::new(Vec::new()),
                disc: Sequential::new(Vec::new()),
                disc_net: None,
                obs: ObsSpec::from_config(config),
                frame: Tensor::default(),
                head_in: Tensor::default(),
                condition_len: 0,
                action: vec![0.0; net.action_dim()],
                param_version,
                bc: Some(Box::new(net)),
            });
        }
        let disc_net: Option<Box<dyn Module>> = match config.imitation.features {
            FeatureKind::Value => None,
            FeatureKind::Pixels | FeatureKind::Random => {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
                Some(Box::new(networks::torso(
                    "discriminator_encoder",
                    &config.network,
                    ObsSpec::from_config(config),
                    &mut rng,
                )))
            }
            FeatureKind::Cpc => {
                let features = crate::cpc::CpcFeatures::from_config(config)?;
                return Self::with_feature_extractor(blob, config, Box::new(features));
            }
        };
        Self::build(blob, config, disc_net, config.network.feature_dim)
    }

    /// As [`ActingNetworks::from_blob`], with D on a caller-built extractor
    /// (whose parameters are also loaded from the blob).
    pub fn with_feature_extractor(
        blob: &[u8],
        config: &Config,
        extractor: Box<dyn FeatureExtractor>,
    ) -> Result<Self, AgentError> {
        let dim = extractor.feature_dim();
        Self::build(
            blob,
            config,
            Some(Box::new(crate::learning::ExtractorModule(extractor))),
            dim,
        )
    }

    fn build(
        blob: &[u8],
        config: &Config,
        disc_net: Option<Box<dyn Module>>,
        disc_dim: usize,
    ) -> Result<Self, AgentError> {
        let obs = ObsSpec::from_config(config);
        networks::check_torso_config(&config.network, obs)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let net = &config.network;
        let a = action_dim(config.env.task);
        let im = &config.imitation;
        let encoder = networks::torso("encoder", net, obs, &mut rng);
        let condition_len = config.condition_len();
        let policy = networks::mlp(
            "policy",
            net.feature_dim + condition_len,
            &net.head_hidden,
            a,
            true,
            &mut rng,
        );
        let disc = networks::discriminator_head(
            "discriminator",
            disc_dim,
            im.discriminator_layers,
            im.discriminator_hidden,
            &mut rng,
        );
        let mut me = Self {
            encoder,
            policy,
            disc,
            disc_net,
            obs,
            frame: Tensor::zeros(obs.shape(1)),
            head_in: Tensor::zeros([1, net.feature_dim + condition_len]),
            condition_len,
            action: vec![0.0; a],
            param_version: 0,
            bc: None,
        };
        me.load(blob)?;
        Ok(me)
    }

    /// Replaces the parameters with those of a newer blob.
    pub fn load(&mut self, blob: &[u8]) -> Result<(), AgentError> {
        if let Some(bc) = &mut self.bc {
            self.param_version = bc.load(blob)?;
            return Ok(());
        }
        let parsed = ParamBlob::parse(blob)?;
        let mut modules: Vec<&mut dyn Module> =
            vec![&mut self.encoder, &mut self.policy, &mut self.disc];
        if let Some(n) = &mut self.disc_net {
            modules.push(n.as_mut());
        }
        load_blob(&parsed, &mut modules)?;
        self.param_version = parsed.param_version;
        Ok(())
    }

    /// Starts an episode: resets a recurrent policy's state (behaviour
    /// cloning's LSTM); nothing for the feed-forward D4PG policy.
    pub fn begin_episode(&mut self) {
        if let Some(bc) = &mut self.bc {
            bc.reset();
        }
    }

    /// The learner step of the loaded parameters.
    pub fn param_version(&self) -> u64 {
        self.param_version
    }

    /// The action dimension.
    pub fn action_dim(&self) -> usize {
        self.action.len()
    }

    fn check_frame(&self, frame: &[u8]) -> Result<(), AgentError> {
        let expected = self.obs.bytes();
        if frame.len() == expected {
            Ok(())
        } else {
            Err(AgentError::LengthMismatch {
                name: "frame",
                expected,
                got: frame.len(),
            })
        }
    }

    /// The deterministic policy action `pi(s)` (in `[-1, 1]`, no
    /// exploration noise) for one observation: `env.frame_stack` stacked
    /// RGB frames `[S, S, 3k]` ([`crate::FrameStacker::observation`]; one
    /// frame `[S, S, 3]` without stacking), or a state vector's bytes (see
    /// [`ObsSpec`]).
    pub fn act(&mut self, frame: &[u8]) -> Result<&[f32], AgentError> {
        self.act_with(frame, &[])
    }

    /// As [`Self::act`] for a policy conditioned on `condition`
    /// (`imitation.cpc_condition_k > 0`: [`crate::cpc::CpcConditioner`]'s
    /// `W_k c_t` for this observation, `Config::condition_len` values;
    /// empty for any other policy).
    pub fn act_with(&mut self, frame: &[u8], condition: &[f32]) -> Result<&[f32], AgentError> {
        self.check_frame(frame)?;
        if condition.len() != self.condition_len {
            return Err(AgentError::LengthMismatch {
                name: "condition",
                expected: self.condition_len,
                got: condition.len(),
            });
        }
        if let Some(bc) = &mut self.bc {
            let a = bc.act(frame)?;
            self.action.copy_from_slice(a);
            return Ok(&self.action);
        }
        let feats = self.obs.infer(&mut self.encoder, frame, 1, &mut self.frame);
        let input = if self.condition_len > 0 {
            let f = feats.data.len();
            self.head_in.data[..f].copy_from_slice(&feats.data);
            self.head_in.data[f..].copy_from_slice(condition);
            &self.head_in
        } else {
            feats
        };
        let action = self.policy.infer(input);
        self.action.copy_from_slice(&action.data);
        Ok(&self.action)
    }

    /// `D(s)` in (0, 1) for one observation, stacked like [`Self::act`]'s
    /// (the actor compares `D(s')` with `imitation.early_termination_beta`).
    pub fn discriminator_score(&mut self, frame: &[u8]) -> Result<f32, AgentError> {
        self.check_frame(frame)?;
        if self.bc.is_some() {
            // Behaviour cloning has no discriminator: never below beta.
            return Ok(f32::NAN);
        }
        let feats = match &mut self.disc_net {
            None => self.obs.infer(&mut self.encoder, frame, 1, &mut self.frame),
            Some(n) => self.obs.infer(n.as_mut(), frame, 1, &mut self.frame),
        };
        let logit = self.disc.infer(feats).data[0];
        Ok(1.0 / (1.0 + (-logit).exp()))
    }
}
