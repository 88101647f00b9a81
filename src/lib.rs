//! samatcher: the SAMatcher co-visibility model on the GPU (WGSL via wgpu) with a CPU reference
//! backend. See `README.md`.

pub mod backend;
pub mod error;
pub mod eval;
pub mod guide;

pub use backend::{Backend, TensorLike};
pub use error::{Error, Result};
