use crate::{Module, NnError, Param, Tensor};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;

/// Tensors by name, as read from a file.
pub type NamedTensors = BTreeMap<String, Tensor>;

/// A safetensors file's string metadata.
pub type Metadata = HashMap<String, String>;

/// Writes named f32 tensors (and optional string metadata) as a safetensors
/// file, atomically: to a temporary file beside it, synced, then renamed, so
/// a crash mid-write leaves the previous file intact.
pub fn write_tensors(
    path: impl AsRef<Path>,
    tensors: &[(String, Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<(), NnError> {
    let path = path.as_ref();
    let format = |e: &dyn std::fmt::Display| NnError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut seen = HashSet::new();
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(name, t)| {
            if !seen.insert(name.as_str()) {
                return Err(NnError::DuplicateName { name: name.clone() });
            }
            Ok((
                name.clone(),
                t.shape.clone(),
                t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ))
        })
        .collect::<Result<_, _>>()?;
    let views = bytes
        .iter()
        .map(|(name, shape, data)| {
            TensorView::new(Dtype::F32, shape.clone(), data).map(|v| (name.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format(&e))?;
    let buffer = safetensors::serialize(views, metadata).map_err(|e| format(&e))?;
    let io = |source| NnError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut tmp_name = path.file_name().unwrap_or_default().to_os_string();
    tmp_name.push(".tmp");
    let tmp = path.with_file_name(tmp_name);
    {
        use std::io::Write;
        let mut file = std::fs::File::create(&tmp).map_err(io)?;
        file.write_all(&buffer).map_err(io)?;
        file.sync_all().map_err(io)?;
    }
    std::fs::rename(&tmp, path).map_err(io)?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        // Make the rename itself durable; not every filesystem supports it.
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Reads every tensor of a safetensors file (f32 only) and its metadata.
pub fn read_tensors(path: impl AsRef<Path>) -> Result<(NamedTensors, Metadata), NnError> {
    let path = path.as_ref();
    let buffer = std::fs::read(path).map_err(|source| NnError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let format = |e: &dyn std::fmt::Display| NnError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let (_, header) = SafeTensors::read_metadata(&buffer).map_err(|e| format(&e))?;
    let metadata = header.metadata().clone().unwrap_or_default();
    let st = SafeTensors::deserialize(&buffer).map_err(|e| format(&e))?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(NnError::DType {
                path: path.to_path_buf(),
                name,
                dtype: format!("{:?}", view.dtype()),
            });
        }
        let data = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        out.insert(name, Tensor::from_vec(view.shape().to_vec(), data));
    }
    Ok((out, metadata))
}

/// Saves every parameter of `modules` under its name (readable by Python's
/// `safetensors.numpy.load_file`). Fails if two parameters share a name.
pub fn save_safetensors(path: impl AsRef<Path>, modules: &[&dyn Module]) -> Result<(), NnError> {
    let mut tensors = Vec::new();
    for m in modules {
        m.visit_params(&mut |p: &Param| {
            tensors.push((
                p.name.clone(),
                Tensor::from_vec(p.shape.clone(), p.value.clone()),
            ))
        });
    }
    write_tensors(path, &tensors, None)
}

/// Loads every parameter of `modules` from the tensor of its name. Checks
/// all names, dtypes (F32) and shapes before changing anything; tensors in
/// the file that no parameter names are ignored, whatever their dtype.
pub fn load_safetensors(
    path: impl AsRef<Path>,
    modules: &mut [&mut dyn Module],
) -> Result<(), NnError> {
    let path = path.as_ref();
    let buffer = std::fs::read(path).map_err(|source| NnError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let st = SafeTensors::deserialize(&buffer).map_err(|e| NnError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let mut problem = None;
    for m in modules.iter() {
        m.visit_params(&mut |p| {
            if problem.is_some() {
                return;
            }
            problem = match st.tensor(&p.name) {
                Err(_) => Some(NnError::MissingTensor {
                    path: path.to_path_buf(),
                    name: p.name.clone(),
                }),
                Ok(t) if t.dtype() != Dtype::F32 => Some(NnError::DType {
                    path: path.to_path_buf(),
                    name: p.name.clone(),
                    dtype: format!("{:?}", t.dtype()),
                }),
                Ok(t) if t.shape() != p.shape.as_slice() => Some(NnError::ShapeMismatch {
                    path: path.to_path_buf(),
                    name: p.name.clone(),
                    expected: p.shape.clone(),
                    got: t.shape().to_vec(),
                }),
                Ok(_) => None,
            };
        });
    }
    if let Some(e) = problem {
        return Err(e);
    }
    for m in modules.iter_mut() {
        m.visit_params_mut(&mut |p| {
            let t = st.tensor(&p.name).expect("checked above");
            for (v, b) in p.value.iter_mut().zip(t.data().chunks_exact(4)) {
                *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
        });
    }
    Ok(())
}
