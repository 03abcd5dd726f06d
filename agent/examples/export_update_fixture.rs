//! Writes the inputs of the PyTorch fixture of one full update: a small
//! learner's initial parameters, a batch with sequences cut by a terminal
//! state and by a time limit, expert frames, and the config (as JSON in the
//! metadata), to `agent/tests/fixtures/update_inputs.safetensors`.
//!
//! ```text
//! cargo run --release -p agent --example export_update_fixture
//! /root/.venv-torch/bin/python learner/pytorch/make_update_fixture.py
//! ```
//! The second command writes `update_torch.safetensors`, which the test
//! `update_matches_pytorch` compares against.

use agent::{BatchBuffers, Learner};
use nn::Tensor;
use protocol::config::{Config, FeatureKind, RewardKind};
use rand::{Rng, SeedableRng};
use std::collections::HashMap;

fn main() -> anyhow::Result<()> {
    let mut c = Config::default();
    c.run.seed = 7;
    c.env.image_size = 8;
    c.network.encoder_channels = vec![4, 8];
    c.network.convs_per_block = 3;
    c.network.feature_dim = 6;
    c.network.head_hidden = vec![10, 10];
    c.d4pg.batch_size = 4;
    c.d4pg.n_step = 3;
    c.d4pg.atoms = 11;
    c.d4pg.v_max = 2.0;
    c.d4pg.discount = 0.9;
    c.imitation.reward = RewardKind::SparseImitation;
    c.imitation.features = FeatureKind::Value;
    c.imitation.alpha = 0.3;

    let learner = Learner::new(&c)?;
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    learner.visit_params(&mut |p| {
        tensors.push((
            p.name.clone(),
            Tensor::from_vec(p.shape.clone(), p.value.clone()),
        ))
    });
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut b = BatchBuffers::zeros(&c);
    b.obs.iter_mut().for_each(|x| *x = rng.random());
    b.next_obs.iter_mut().for_each(|x| *x = rng.random());
    b.actions
        .iter_mut()
        .for_each(|x| *x = rng.random_range(-1.0..1.0));
    b.sparse_rewards
        .iter_mut()
        .for_each(|x| *x = f32::from(rng.random_bool(0.5)));
    b.dense_rewards
        .iter_mut()
        .for_each(|x| *x = rng.random_range(0.0..1.25));
    b.importance_weights
        .iter_mut()
        .for_each(|x| *x = rng.random_range(0.3..1.0));
    b.steps[1] = 2;
    b.bootstrap_discount[1] = 0.0; // terminal after 2 steps
    b.steps[2] = 1;
    b.bootstrap_discount[2] = c.d4pg.discount; // time limit after 1 step
    let frame = agent::learning::frame_len(&c);
    let expert: Vec<u8> = (0..c.d4pg.batch_size * frame)
        .map(|_| rng.random())
        .collect();
    let s = c.env.image_size as usize;
    let (bs, n) = (c.d4pg.batch_size, c.d4pg.n_step);
    let f32s = |v: &[u8]| v.iter().map(|&x| f32::from(x)).collect::<Vec<f32>>();
    tensors.push((
        "batch.obs".into(),
        Tensor::from_vec([bs, s, s, 3], f32s(&b.obs)),
    ));
    tensors.push((
        "batch.next_obs".into(),
        Tensor::from_vec([bs, n, s, s, 3], f32s(&b.next_obs)),
    ));
    tensors.push((
        "batch.actions".into(),
        Tensor::from_vec([bs, 9], b.actions.clone()),
    ));
    tensors.push((
        "batch.sparse_rewards".into(),
        Tensor::from_vec([bs, n], b.sparse_rewards.clone()),
    ));
    tensors.push((
        "batch.dense_rewards".into(),
        Tensor::from_vec([bs, n], b.dense_rewards.clone()),
    ));
    tensors.push((
        "batch.steps".into(),
        Tensor::from_vec([bs], b.steps.iter().map(|&x| x as f32).collect()),
    ));
    tensors.push((
        "batch.bootstrap_discount".into(),
        Tensor::from_vec([bs], b.bootstrap_discount.clone()),
    ));
    tensors.push((
        "batch.importance_weights".into(),
        Tensor::from_vec([bs], b.importance_weights.clone()),
    ));
    tensors.push((
        "expert".into(),
        Tensor::from_vec([bs, s, s, 3], f32s(&expert)),
    ));
    let meta = HashMap::from([("config".to_string(), serde_json::to_string(&c)?)]);
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/update_inputs.safetensors"
    );
    nn::write_tensors(path, &tensors, Some(meta))?;
    println!("wrote {path}");
    Ok(())
}
