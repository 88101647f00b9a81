//! Seeded random weights for any config: every parameter of the model's weight schema, under the
//! official names, drawn at sensible scales (fan-in scaled weights, LayerNorm γ ≈ 1, logit
//! scales near ln 10, N(0,1) PE matrix). For benchmarks, demos and GPU-vs-CPU tests only: the
//! outputs of such a model mean nothing.

use std::collections::{BTreeMap, HashMap};

use rand::{Rng, SeedableRng};

use super::schema::{self, Kind, SingleAttn};
use super::weights::{HostTensor, WeightFile};
use super::Config;
use crate::error::Result;

/// Builds an in-memory model file for `cfg` with the given single-block attention variant.
pub fn random_weights(cfg: &Config, seed: u64, single: SingleAttn) -> Result<WeightFile> {
    cfg.validate()?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut tensors = BTreeMap::new();
    for k in schema::keys(cfg, &schema::uniform_single(cfg, single)) {
        // Deterministic buffers are recomputed by the loader when absent.
        if k.kind == Kind::Derived {
            continue;
        }
        let n: usize = k.shape.iter().product();
        let fan_in: usize = if k.shape.len() >= 2 {
            k.shape[1..].iter().product()
        } else {
            1
        };
        let last = k.name.rsplit('.').next().unwrap_or("");
        let is_norm = k.name.contains("norm")
            || k.name.contains("output_upscaling.1")
            || k.name.contains("embedding_maskfeature.1");
        let data: Vec<f32> = (0..n)
            .map(|_| {
                if last == "logit_scale" {
                    rng.gen_range(1.5..3.0)
                } else if k.name.ends_with("positional_encoding_gaussian_matrix")
                    || k.name.starts_with("sparse_lemb")
                {
                    rng.gen_range(-1.7..1.7)
                } else if is_norm && last == "weight" {
                    rng.gen_range(0.8..1.2)
                } else if last == "bias" || is_norm {
                    rng.gen_range(-0.05..0.05)
                } else {
                    let s = (3.0 / fan_in.max(1) as f32).sqrt();
                    rng.gen_range(-s..s)
                }
            })
            .collect();
        tensors.insert(k.name, HostTensor::new(k.shape, data));
    }
    let mut meta = HashMap::new();
    meta.insert(
        "samatcher.config".to_string(),
        serde_json::to_string(cfg).unwrap_or_default(),
    );
    meta.insert("samatcher.random_seed".to_string(), seed.to_string());
    WeightFile::from_tensors(tensors, meta)
}

/// The benchmark's two input images, `(3, s, s)` each: a fixed pattern and its reverse
/// (`samatcher bench --model`, the browser page's bench; `scripts/bench_pytorch.py` builds the
/// same two).
pub fn bench_images(s: usize) -> [Vec<f32>; 2] {
    let img: Vec<f32> = (0..3 * s * s)
        .map(|i| ((i * 7919) % 255) as f32 / 255.0)
        .collect();
    let rev = img.iter().rev().copied().collect();
    [img, rev]
}
