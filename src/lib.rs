//! samatcher: the SAMatcher co-visibility model on the GPU (WGSL via wgpu) with a CPU reference
//! backend, co-visibility-guided matching and pose evaluation. See `README.md`.

pub mod backend;
pub mod cli;
pub mod convert;
pub mod cpu;
pub mod decode;
pub mod env;
pub mod error;
pub mod eval;
pub mod finite;
pub mod fsutil;
pub mod gpu;
pub mod guide;
pub mod kernels;
pub mod model;
pub mod numerics;
pub mod pipeline;
pub mod rope;
pub mod shape;
pub mod source;
pub mod tensorio;
pub mod validate;

pub use backend::{Backend, ParamRole, TensorLike};
pub use error::{Error, Result};
