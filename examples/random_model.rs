//! Writes a model file with random weights for a config (official by default) and a random
//! input pair, to time the forward pass without a real checkpoint:
//!
//! `cargo run --example random_model -- [CONFIG.json] WEIGHTS.safetensors INPUTS.safetensors`

use std::collections::{BTreeMap, HashMap};

use rand::{Rng, SeedableRng};
use samatcher::model::weights::expected_keys;
use samatcher::model::{Config, HostTensor, SingleAttn};

fn write(path: &str, tensors: &BTreeMap<String, HostTensor>, meta: HashMap<String, String>) {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                t.shape.clone(),
            )
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
        .iter()
        .map(|(k, b, s)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, Some(meta), std::path::Path::new(path)).unwrap();
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (cfg, wpath, ipath) = match args.as_slice() {
        [w, i] => (Config::official(), w.clone(), i.clone()),
        [c, w, i] => (
            Config::from_json_file(c).expect("config"),
            w.clone(),
            i.clone(),
        ),
        _ => {
            eprintln!("usage: random_model [CONFIG.json] WEIGHTS.safetensors INPUTS.safetensors");
            std::process::exit(2);
        }
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let mut tensors = BTreeMap::new();
    for (name, shape, required) in expected_keys(&cfg, SingleAttn::Dot) {
        let is_buffer = name.ends_with("attn_mask") || name.ends_with("rope.inv_freq");
        if !required && is_buffer {
            continue;
        }
        let n: usize = shape.iter().product();
        let fan_in = if shape.len() >= 2 {
            shape[1..].iter().product::<usize>()
        } else {
            1
        };
        let norm_weight = shape.len() == 1 && name.ends_with("norm1.weight")
            || name.contains("norm") && name.ends_with(".weight") && shape.len() == 1;
        let data: Vec<f32> = if norm_weight {
            (0..n).map(|_| 1.0 + rng.gen_range(-0.1..0.1)).collect()
        } else if name.ends_with("logit_scale") {
            vec![(10f32).ln(); n]
        } else {
            let a = (3.0 / fan_in as f32).sqrt();
            (0..n).map(|_| rng.gen_range(-a..a)).collect()
        };
        tensors.insert(name, HostTensor::new(shape, data));
    }
    let mut meta = HashMap::new();
    meta.insert("samatcher.config".to_string(), cfg.to_json());
    write(&wpath, &tensors, meta);
    let s = cfg.image_size;
    let mut inputs = BTreeMap::new();
    for v in ["input.img0", "input.img1"] {
        let data: Vec<f32> = (0..3 * s * s).map(|_| rng.gen_range(0.0..1.0)).collect();
        inputs.insert(v.to_string(), HostTensor::new(vec![1, 3, s, s], data));
    }
    write(&ipath, &inputs, HashMap::new());
    eprintln!(
        "wrote {} weights to {wpath} and inputs to {ipath}",
        tensors.len()
    );
}
