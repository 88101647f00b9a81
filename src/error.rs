//! One error type for the whole crate: every failure names the problem.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum Error {
    #[error("no GPU adapter found{0}")]
    NoAdapter(String),
    #[error("GPU device error: {0}")]
    Device(String),
    #[error("GPU device lost: {0}")]
    DeviceLost(String),
    #[error("GPU out of memory while {0}")]
    OutOfMemory(String),
    #[error("shader `{shader}` failed to compile: {msg}")]
    Shader { shader: String, msg: String },
    #[error("shape error in {op}: {msg}")]
    Shape { op: &'static str, msg: String },
    #[error("invalid config: {0}")]
    Config(String),
    #[error("weights: {0}")]
    Weights(String),
    #[error("checkpoint `{path}`: {msg}")]
    Checkpoint { path: String, msg: String },
    #[error("image `{path}`: {msg}")]
    Image { path: String, msg: String },
    #[error("invalid input: {0}")]
    Input(String),
    #[error("{0}")]
    Other(String),
    #[error("I/O error on `{path}`: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn shape(op: &'static str, msg: impl Into<String>) -> Self {
        Error::Shape {
            op,
            msg: msg.into(),
        }
    }
    pub fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().display().to_string(),
            source,
        }
    }
}

/// Return a shape error unless `cond` holds.
#[macro_export]
macro_rules! ensure_shape {
    ($cond:expr, $op:expr, $($fmt:tt)+) => {
        if !($cond) {
            return Err($crate::error::Error::shape($op, format!($($fmt)+)));
        }
    };
}
