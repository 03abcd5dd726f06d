use std::path::PathBuf;

/// Errors of parameter and tensor I/O.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not valid safetensors, or could not be serialised.
    #[error("{path}: safetensors: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What the safetensors library said.
        message: String,
    },
    /// A parameter has no tensor of its name in the file.
    #[error("{path}: no tensor named {name:?}")]
    MissingTensor {
        /// The file.
        path: PathBuf,
        /// The parameter name.
        name: String,
    },
    /// A tensor in the file has another shape than the parameter.
    #[error("{path}: tensor {name:?} has shape {got:?}, the parameter has {expected:?}")]
    ShapeMismatch {
        /// The file.
        path: PathBuf,
        /// The parameter name.
        name: String,
        /// The parameter's shape.
        expected: Vec<usize>,
        /// The shape in the file.
        got: Vec<usize>,
    },
    /// A tensor in the file is not f32.
    #[error("{path}: tensor {name:?} has dtype {dtype}, expected F32")]
    DType {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        name: String,
        /// Its dtype as safetensors names it.
        dtype: String,
    },
    /// Two parameters to be saved share a name.
    #[error("two parameters are named {name:?}")]
    DuplicateName {
        /// The name.
        name: String,
    },
}
