//! Tensor files at the bottom of the module graph: element types ([`dtype`]) and the product's
//! one safetensors parser and streaming writer ([`stfile`]), used by the model loader, the
//! converter, `inspect` and `forward`.

pub mod dtype;
pub mod golden;
pub mod stfile;
