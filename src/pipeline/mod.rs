//! From two image files to co-visible regions: decode (the product's one image loader,
//! [`crate::decode`]), preprocess exactly as dloc's `read_overlap_image` ([`preprocess`]), the
//! model on a backend ([`engine`]; per-image embeddings and the pair step, [`embed`], cached
//! across the pairs of a collection, [`cache`]), post-processing on the backend + refinement
//! ([`postprocess`]), outputs ([`output`], [`overlay`]) and the batch rules ([`batch`]: keys,
//! resume, lock, interruption). The model as a region source is [`crate::source::model`]; the
//! `covis` / `demo` commands live in [`crate::cli::covis`].
//!
//! ```no_run
//! use samatcher::decode::decode_file;
//! use samatcher::pipeline::engine::{CovisOpts, Engine};
//! # fn main() -> samatcher::Result<()> {
//! let engine = Engine::gpu(&samatcher::gpu::AdapterChoice::from_env()?)?;
//! let model = engine.load_model("model.safetensors".as_ref(), None)?;
//! let (a, b) = (decode_file("a.jpg".as_ref())?, decode_file("b.jpg".as_ref())?);
//! let r = engine.run(&model, &a.rgb, &b.rgb, &CovisOpts::default())?;
//! println!("{:?} {}", r.post.views[0].refined_box, r.timings.total_ms);
//! # Ok(()) }
//! ```
//!
//! Thread-safety: see [`engine`].

pub mod batch;
pub mod cache;
pub mod embed;
pub mod engine;
pub mod output;
pub mod overlay;
pub mod pair_batch;
pub mod postprocess;
pub mod preprocess;
pub mod session;

pub use embed::{EmbedKey, Embedding, RunKey};
pub use engine::{Covis, CovisOpts, Engine, Loaded, Model, RawOutput, Timings};
pub use session::{Device, Session, SessionEmbedding};
