use nn::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn net(seed: u64) -> Sequential {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    Sequential::new(vec![
        Box::new(Conv2d::new("encoder.block0.conv1", 3, 4, 2, &mut r)),
        Box::new(InstanceNorm2d::new("encoder.block0.norm1", 4)),
        Box::new(Flatten::new()),
        Box::new(Linear::new("encoder.fc", 4 * 4 * 4, 5, &mut r)),
        Box::new(LayerNorm::new("encoder.ln", 5)),
    ])
}

fn params(m: &dyn Module) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let mut v = Vec::new();
    m.visit_params(&mut |p| v.push((p.name.clone(), p.shape.clone(), p.value.clone())));
    v
}

#[test]
fn safetensors_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.safetensors");
    let a = net(1);
    let head = Linear::new("head", 5, 2, &mut ChaCha8Rng::seed_from_u64(9));
    save_safetensors(&path, &[&a, &head]).unwrap();
    let mut b = net(2);
    let mut head_b = Linear::new("head", 5, 2, &mut ChaCha8Rng::seed_from_u64(10));
    assert_ne!(params(&a), params(&b));
    load_safetensors(&path, &mut [&mut b, &mut head_b]).unwrap();
    assert_eq!(params(&a), params(&b));
    assert_eq!(params(&head), params(&head_b));
    assert!(!dir.path().join("net.safetensors.tmp").exists());
}

#[test]
fn load_names_the_missing_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.safetensors");
    save_safetensors(&path, &[&net(1)]).unwrap();
    let mut extra = Linear::new("critic.fc", 5, 2, &mut ChaCha8Rng::seed_from_u64(3));
    let before = params(&extra);
    match load_safetensors(&path, &mut [&mut extra]) {
        Err(NnError::MissingTensor { name, .. }) => assert_eq!(name, "critic.fc.weight"),
        other => panic!("expected MissingTensor, got {other:?}"),
    }
    assert_eq!(before, params(&extra));
}

#[test]
fn load_rejects_a_shape_mismatch_without_changing_anything() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.safetensors");
    save_safetensors(&path, &[&net(1)]).unwrap();
    let mut r = ChaCha8Rng::seed_from_u64(4);
    let mut other = Sequential::new(vec![
        Box::new(Conv2d::new("encoder.block0.conv1", 3, 4, 2, &mut r)),
        Box::new(Linear::new("encoder.fc", 4 * 4 * 4, 6, &mut r)),
    ]);
    let before = params(&other);
    let err = load_safetensors(&path, &mut [&mut other]).unwrap_err();
    match &err {
        NnError::ShapeMismatch {
            name,
            expected,
            got,
            ..
        } => {
            assert_eq!(name, "encoder.fc.weight");
            assert_eq!(expected, &[6, 64]);
            assert_eq!(got, &[5, 64]);
        }
        other => panic!("expected ShapeMismatch, got {other:?}"),
    }
    assert!(err.to_string().contains("encoder.fc.weight"));
    assert_eq!(before, params(&other));
}

#[test]
fn duplicate_names_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let a = Linear::new("fc", 2, 2, &mut ChaCha8Rng::seed_from_u64(5));
    let b = Linear::new("fc", 2, 2, &mut ChaCha8Rng::seed_from_u64(6));
    let err = save_safetensors(dir.path().join("x.safetensors"), &[&a, &b]).unwrap_err();
    assert!(
        matches!(err, NnError::DuplicateName { ref name } if name == "fc.weight"),
        "{err:?}"
    );
}

#[test]
fn files_load_in_python_safetensors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.safetensors");
    let a = net(7);
    save_safetensors(&path, &[&a]).unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/read_safetensors.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(&path)
        .output()
        .expect("python3 not found: install it (launch/setup.sh)");
    assert!(
        out.status.success(),
        "Python could not read the file (missing packages? run `python3 -m pip install safetensors numpy` or launch/setup.sh): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut want: Vec<(String, Vec<usize>, Vec<f32>)> = params(&a);
    want.sort_by(|x, y| x.0.cmp(&y.0));
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), want.len(), "{text}");
    for (line, (name, shape, value)) in lines.iter().zip(&want) {
        let fields: Vec<&str> = line.split(' ').collect();
        assert_eq!(fields[0], name);
        assert_eq!(fields[1], "float32");
        let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
        assert_eq!(fields[2], dims.join("x"));
        let sum: f64 = value.iter().map(|&v| f64::from(v)).sum();
        let got: f64 = fields[3].parse().unwrap();
        assert!(
            (got - sum).abs() < 1e-4,
            "{name}: python sum {got}, ours {sum}"
        );
    }
}

#[test]
fn metadata_survives_a_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.safetensors");
    let t = Tensor::from_vec([2, 2], vec![1.0, 2.0, 3.0, 4.0]);
    let meta = [("step".to_string(), "42".to_string())]
        .into_iter()
        .collect();
    write_tensors(&path, &[("x".into(), t.clone())], Some(meta)).unwrap();
    let (back, meta) = read_tensors(&path).unwrap();
    assert_eq!(back["x"], t);
    assert_eq!(meta["step"], "42");
}

#[test]
fn load_ignores_other_tensors_of_other_dtypes() {
    // A file written by Python's safetensors with an extra int64 tensor.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mixed.safetensors");
    let a = Linear::new("fc", 2, 2, &mut ChaCha8Rng::seed_from_u64(11));
    let mut views = Vec::new();
    let mut blobs: Vec<(String, Vec<usize>, safetensors::Dtype, Vec<u8>)> = Vec::new();
    a.visit_params(&mut |p| {
        blobs.push((
            p.name.clone(),
            p.shape.clone(),
            safetensors::Dtype::F32,
            p.value.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ))
    });
    blobs.push((
        "step".into(),
        vec![1],
        safetensors::Dtype::I64,
        7i64.to_le_bytes().to_vec(),
    ));
    for (name, shape, dtype, data) in &blobs {
        views.push((
            name.clone(),
            safetensors::tensor::TensorView::new(*dtype, shape.clone(), data).unwrap(),
        ));
    }
    safetensors::serialize_to_file(views, None, &path).unwrap();
    let mut b = Linear::new("fc", 2, 2, &mut ChaCha8Rng::seed_from_u64(12));
    load_safetensors(&path, &mut [&mut b]).unwrap();
    assert_eq!(params(&a), params(&b));
    // read_tensors, which returns everything, names the tensor it cannot convert.
    assert!(matches!(read_tensors(&path), Err(NnError::DType { ref name, .. }) if name == "step"));
}
