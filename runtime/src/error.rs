//! Typed errors. Every error that a file or a caller can provoke names what was wrong and where.

use std::path::PathBuf;

/// Result alias used throughout the runtime.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong while loading or running a policy.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path}: required file is missing ({what})")]
    MissingFile { path: PathBuf, what: &'static str },

    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    #[error("{path}: {msg}")]
    Config { path: PathBuf, msg: String },

    #[error("{file}: {msg}")]
    Safetensors { file: PathBuf, msg: String },

    #[error("{file}: tensor `{tensor}`: expected shape {expected:?}, found {found:?}")]
    ShapeMismatch { file: PathBuf, tensor: String, expected: Vec<usize>, found: Vec<usize> },

    #[error("{file}: tensor `{tensor}`: unsupported dtype {found} (expected BF16, F16 or F32)")]
    DtypeUnsupported { file: PathBuf, tensor: String, found: String },

    #[error("{dir}: tensor `{tensor}` is required by the config but is in no shard")]
    MissingTensor { dir: PathBuf, tensor: String },

    #[error("{file}: tensor `{tensor}` is not part of the architecture described by config.json")]
    UnexpectedTensor { file: PathBuf, tensor: String },

    #[error("{path}: tokenizer: {msg}")]
    Tokenizer { path: PathBuf, msg: String },

    #[error("image: {0}")]
    Image(String),

    #[error("action statistics: {0}")]
    Stats(String),

    #[error("invalid input: {0}")]
    Input(String),

    #[error("backend {backend}: {msg}")]
    Backend { backend: &'static str, msg: String },
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
    pub(crate) fn config(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::Config { path: path.into(), msg: msg.into() }
    }
    pub(crate) fn st(file: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::Safetensors { file: file.into(), msg: msg.into() }
    }
}
