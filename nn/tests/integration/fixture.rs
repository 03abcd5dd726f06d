//! Matches PyTorch's outputs and gradients on the committed fixture
//! (`nn/scripts/make_fixture.py` wrote it; see there for the network).

use nn::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/torch_fixture.safetensors"
);

fn assert_close(name: &str, got: &[f32], want: &Tensor) {
    assert_eq!(got.len(), want.len(), "{name}: length");
    let scale = want
        .data
        .iter()
        .fold(0.0f32, |m, v| m.max(v.abs()))
        .max(1e-3);
    for (i, (&g, &w)) in got.iter().zip(&want.data).enumerate() {
        // Relative 1e-4, with a floor for elements far below the tensor's
        // scale and an absolute 1e-6 for gradients that are zero up to
        // rounding (a conv bias before instance norm).
        let bound = 1e-4 * w.abs().max(scale * 1e-2) + 1e-6;
        assert!((g - w).abs() <= bound, "{name}[{i}]: ours {g}, PyTorch {w}");
    }
}

#[test]
fn matches_pytorch_forward_and_backward() {
    let (t, _) = read_tensors(FIXTURE).expect("fixture");
    let get = |k: &str| -> &Tensor { t.get(k).unwrap_or_else(|| panic!("fixture lacks {k}")) };
    let mut r = ChaCha8Rng::seed_from_u64(0);
    let block = Sequential::new(vec![
        Box::new(Conv2d::new("block.conv1", 4, 4, 1, &mut r)),
        Box::new(InstanceNorm2d::new("block.norm1", 4)),
        Box::new(Elu::new()),
        Box::new(Conv2d::new("block.conv2", 4, 4, 1, &mut r)),
    ]);
    let mut stem = Sequential::new(vec![
        Box::new(Conv2d::new("stem", 3, 4, 1, &mut r)),
        Box::new(InstanceNorm2d::new("stem_norm", 4)),
        Box::new(Elu::new()),
    ]);
    let mut residual = Residual::new(Box::new(block));
    let mut tail = Sequential::new(vec![
        Box::new(Conv2d::new("down", 4, 4, 2, &mut r)),
        Box::new(Flatten::new()),
        Box::new(Linear::new("fc", 36, 8, &mut r)),
        Box::new(LayerNorm::new("ln", 8)),
        Box::new(Tanh::new()),
    ]);
    let mut head = Linear::new("head", 8, 5, &mut r);
    let mut disc = Linear::new("disc", 8, 1, &mut r);
    let mut sigmoid = Sigmoid::new();
    load_safetensors(
        FIXTURE,
        &mut [&mut stem, &mut residual, &mut tail, &mut head, &mut disc],
    )
    .expect("weights");

    let x = get("input/x");
    let a = stem.forward(x).clone();
    assert_close("a", &a.data, get("output/a"));
    let b = residual.forward(&a).clone();
    assert_close("b", &b.data, get("output/b"));
    let h = tail.forward(&b).clone();
    assert_close("h", &h.data, get("output/h"));
    let logits = head.forward(&h).clone();
    assert_close("logits", &logits.data, get("output/logits"));
    let mut ce_grad = Tensor::default();
    let mut ce_rows = [0.0f32; 2];
    softmax_cross_entropy(&logits, get("input/target"), &mut ce_grad, &mut ce_rows);
    assert_close("ce_rows", &ce_rows, get("output/ce_rows"));
    let d = disc.forward(&h).clone();
    assert_close("d", &d.data, get("output/d"));
    let mut bce_grad = [0.0f32; 2];
    let bce = sigmoid_bce_with_logits(&d.data, &get("input/labels").data, &mut bce_grad);
    assert_close("bce", &[bce], get("output/bce"));
    let s = sigmoid.forward(&d).clone();
    assert_close("sigmoid", &s.data, get("output/sigmoid"));
    let loss = (ce_rows[0] + ce_rows[1]) / 2.0 + bce + 0.1 * s.data.iter().sum::<f32>();
    assert_close("loss", &[loss], get("output/loss"));

    // Backward: the mean over rows is ours to apply to the per-row CE gradient.
    ce_grad.data.iter_mut().for_each(|g| *g /= 2.0);
    assert_close("grad logits", &ce_grad.data, get("grad/logits"));
    let mut dh = head.backward(&ce_grad).clone();
    let ds = sigmoid
        .backward(&Tensor::from_vec([2, 1], vec![0.1, 0.1]))
        .clone();
    let dd = Tensor::from_vec(
        [2, 1],
        vec![bce_grad[0] + ds.data[0], bce_grad[1] + ds.data[1]],
    );
    for (a, b) in dh.data.iter_mut().zip(&disc.backward(&dd).data) {
        *a += b;
    }
    assert_close("grad h", &dh.data, get("grad/h"));
    let db = tail.backward(&dh).clone();
    let da = residual.backward(&db).clone();
    let dx = stem.backward(&da);
    assert_close("grad x", &dx.data, get("grad/x"));

    let mut grads: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    let modules: [&dyn Module; 5] = [&stem, &residual, &tail, &head, &disc];
    for m in modules {
        m.visit_params(&mut |p| {
            grads.insert(p.name.clone(), p.grad.clone());
        });
    }
    assert_eq!(grads.len(), 20);
    for (name, g) in &grads {
        assert_close(&format!("grad {name}"), g, get(&format!("grad/{name}")));
    }
}
