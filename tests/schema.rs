//! The model's weight schema is the one source of the key set, the shapes and the config rules:
//! the engine, the random weights and the converter agree on every config the schema accepts,
//! the official config's keys equal the full model's key table, and a config the engine refuses
//! is refused by the converter with the same message.

mod support;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use samatcher::convert::merge::{expected_keys, schema_keys, AttentionVariant};
use samatcher::convert::{convert, ConvertOptions, FloatStorage};
use samatcher::cpu::Cpu;
use samatcher::model::random::random_weights;
use samatcher::model::schema::{self, Kind, Role};
use samatcher::model::{Config, SamMatcher, SingleAttn, WeightFile};
use samatcher::{Error, TensorLike};
use support::*;

/// The official config's schema equals the `used`/`selection` (live) and `dead` rows of the full
/// model's key table, names, shapes and kinds, for both attention variants; the `never` rows
/// lie outside the model's modules; the converter's expected keys are the live ones.
#[test]
fn official_schema_matches_the_key_table() {
    let spec = spec_dir();
    let tsv = std::fs::read_to_string(spec.join("samatcher_hiera_l_keys.tsv")).unwrap();
    let cfg = Config::official();
    for variant in [AttentionVariant::Flash, AttentionVariant::Cosine] {
        let mut table = BTreeMap::new();
        for line in tsv.lines().skip(1) {
            let c: Vec<&str> = line.split('\t').collect();
            let (key, shape, kind, usage, var) = (c[0], c[1], c[3], c[4], c[5]);
            let note = c.get(7).copied().unwrap_or("");
            if variant == AttentionVariant::Flash && var == "cosine-only" {
                continue;
            }
            let role = match usage {
                "used" | "selection" => Role::Used,
                "dead" => Role::Dead,
                "never" => {
                    assert!(
                        !schema::in_model(key),
                        "`{key}` is never run but in a module"
                    );
                    continue;
                }
                u => panic!("unknown usage `{u}` of `{key}`"),
            };
            let kind = match kind {
                "param" => Kind::Param,
                // Buffers are deterministic except the dense-PE matrix (random at construction).
                "buffer" if note.contains("only the samatcher ckpt has it") => Kind::Buffer,
                "buffer" => Kind::Derived,
                k => panic!("unknown kind `{k}` of `{key}`"),
            };
            let shape: Vec<usize> = shape.split('x').map(|d| d.parse().unwrap()).collect();
            table.insert(key.to_string(), (shape, kind, role));
        }
        let ours: BTreeMap<String, (Vec<usize>, Kind, Role)> = schema_keys(&cfg, variant)
            .into_iter()
            .map(|k| (k.name, (k.shape, k.kind, k.role)))
            .collect();
        let names = |m: &BTreeMap<String, _>| m.keys().cloned().collect::<BTreeSet<_>>();
        let missing: Vec<_> = names(&table).difference(&names(&ours)).cloned().collect();
        let extra: Vec<_> = names(&ours).difference(&names(&table)).cloned().collect();
        assert!(
            missing.is_empty() && extra.is_empty(),
            "{variant:?}: missing {missing:?}, extra {extra:?}"
        );
        for (k, v) in &table {
            assert_eq!(&ours[k], v, "{variant:?}: `{k}`");
        }
        let (req, opt) = expected_keys(&cfg, variant);
        assert!(req.is_disjoint(&opt));
        let live: BTreeSet<String> = table
            .iter()
            .filter(|(_, v)| v.2 == Role::Used)
            .map(|(k, _)| k.clone())
            .collect();
        assert_eq!(req.union(&opt).cloned().collect::<BTreeSet<_>>(), live);
    }
}

fn config(json: serde_json::Value) -> Config {
    Config::from_json(&json.to_string()).unwrap_or_else(|e| panic!("{e}: {json}"))
}

/// A representative set of configs the schema accepts: the tiny golden config, a small one,
/// and odd ones (non-power-of-two sizes, unshifted fuser windows, three double stages, fewer
/// head entries than stages, the paper variants). An unknown field is refused at every level
/// (`model::config` tests).
fn accepted_configs() -> Vec<(&'static str, serde_json::Value)> {
    let tiny: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.json"))
            .unwrap(),
    )
    .unwrap();
    let small = serde_json::json!({
        "image_size": 128,
        "trunk": {"embed_dim": 16, "num_heads": 1, "stages": [1, 1, 2, 1],
                  "global_att_blocks": [3], "window_pos_embed_bkg_spatial_size": [4, 4],
                  "window_spec": [8, 4, 4, 2]},
        "d_model": 32,
        "fuser": {"double_depths": [2, 1], "single_depths": [1, 1],
                  "num_heads": [2, 2, 4, 4], "window_size": 4}
    });
    let odd = serde_json::json!({
        "image_size": 96,
        "trunk": {"embed_dim": 12, "num_heads": 2, "stages": [2, 1, 1, 2],
                  "global_att_blocks": [], "window_pos_embed_bkg_spatial_size": [3, 5],
                  "window_spec": [6, 6, 2, 3]},
        "d_model": 16,
        "fuser": {"double_depths": [3, 1, 1], "single_depths": [2],
                  "num_heads": [2, 4], "window_size": 3},
        "paper_variant": {"view_aware_rope": true, "double_stage0_sequential": true}
    });
    let unshifted = serde_json::json!({
        "image_size": 64,
        "trunk": {"embed_dim": 8, "num_heads": 1, "stages": [1, 1, 1, 1],
                  "global_att_blocks": [0, 3], "window_pos_embed_bkg_spatial_size": [2, 2],
                  "window_spec": [4, 4, 2, 2]},
        "d_model": 16,
        "fuser": {"double_depths": [1], "single_depths": [],
                  "num_heads": [8], "window_size": 8},
        "mask_select": "token0"
    });
    vec![
        ("tiny", tiny),
        ("small", small),
        ("odd", odd),
        ("unshifted", unshifted),
    ]
}

/// Splits a model into the two official checkpoints: SAM 2.1-HQ (`image_encoder.*`) and the
/// SAMatcher one (everything), as f32 tensors.
fn checkpoints(file: &WeightFile) -> (Vec<u8>, Vec<u8>) {
    let all: Vec<(String, Vec<u64>, Vec<u8>)> = file
        .names()
        .map(|n| {
            let t = file.get(n).unwrap().unwrap();
            let bytes = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            (
                n.to_string(),
                t.shape.iter().map(|&d| d as u64).collect(),
                bytes,
            )
        })
        .collect();
    let encoder: Vec<_> = all
        .iter()
        .filter(|(n, _, _)| n.starts_with("image_encoder."))
        .cloned()
        .collect();
    let lay = Layout::default();
    (
        synth_checkpoint(&encoder, &lay, &[], &[]),
        synth_checkpoint(&all, &lay, &[], &[]),
    )
}

/// Every accepted config, in both attention variants: random weights under the schema's keys →
/// the two official checkpoints → `convert` → the engine loads the result (config from the
/// file's metadata) holding exactly the live keys, and runs it.
#[test]
fn every_accepted_config_converts_and_loads() {
    let dir = tmpdir("schema-roundtrip");
    let be = Cpu::new();
    for (name, json) in accepted_configs() {
        let cfg = config(json.clone());
        // Without single blocks there is no variant to tell apart.
        let variants = if cfg.fuser.single_depths.is_empty() {
            &[AttentionVariant::Flash][..]
        } else {
            &[AttentionVariant::Flash, AttentionVariant::Cosine][..]
        };
        for &variant in variants {
            let label = format!("{name}/{variant:?}");
            let file = random_weights(&cfg, 11, variant.single()).unwrap();
            let (sam2, sam) = checkpoints(&file);
            let (p2, ps, pc) = (
                dir.join("sam2.pt"),
                dir.join("samatcher.ckpt"),
                dir.join("config.json"),
            );
            std::fs::write(&p2, sam2).unwrap();
            std::fs::write(&ps, sam).unwrap();
            std::fs::write(&pc, json.to_string()).unwrap();
            let out = dir.join(format!("{name}-{variant:?}.safetensors"));
            let rep = convert(&ConvertOptions {
                sam2: p2,
                samatcher: ps,
                output: out.clone(),
                config: Some(pc),
                dtype: FloatStorage::F32,
                keep_all: false,
                progress: false,
            })
            .unwrap_or_else(|e| panic!("{label}: convert: {e}"));
            assert_eq!(rep.variant, variant, "{label}");
            let (req, _) = expected_keys(&cfg, variant);
            let written = WeightFile::open(&out).unwrap();
            let names: BTreeSet<String> = written.names().map(str::to_string).collect();
            assert_eq!(
                names, req,
                "{label}: the converted file holds the live keys"
            );
            let m = SamMatcher::load(&be, &written, None)
                .unwrap_or_else(|e| panic!("{label}: load: {e}"));
            assert_eq!(m.config(), &cfg, "{label}: config from the metadata");
            let want = if variant == AttentionVariant::Cosine {
                SingleAttn::Cosine
            } else {
                SingleAttn::Dot
            };
            assert!(
                m.single_attention().iter().flatten().all(|&a| a == want),
                "{label}"
            );
            if name == "unshifted" || name == "odd" {
                let s = cfg.image_size;
                let img = samatcher::cpu::CpuTensor::from_vec(
                    &[1, 3, s, s],
                    (0..3 * s * s).map(|i| (i % 7) as f32 / 7.0).collect(),
                )
                .unwrap();
                let o = m.forward(&be, &img, &img).unwrap();
                assert_eq!(o.masks.shape(), &[1, 2, s / 4, s / 4], "{label}");
                assert!(o.masks.data().iter().all(|v| v.is_finite()), "{label}");
            }
            std::fs::remove_file(&out).unwrap();
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The engine's config rules are the converter's: each refused config is refused by `convert`
/// (before any checkpoint is opened) with the engine's message.
#[test]
fn configs_the_engine_refuses_the_converter_refuses_alike() {
    let dir = tmpdir("schema-refuse");
    let (_, small) = accepted_configs().swap_remove(1);
    let edit = |f: &dyn Fn(&mut serde_json::Value)| {
        let mut v = small.clone();
        f(&mut v);
        v
    };
    let cases = [
        // A multiple of 16 but not of 32 (the converter used to accept it).
        edit(&|v| v["image_size"] = 144.into()),
        edit(&|v| v["image_size"] = 0.into()),
        edit(&|v| v["trunk"]["stages"] = serde_json::json!([1, 1, 2])),
        edit(&|v| v["trunk"]["stages"] = serde_json::json!([1, 0, 2, 1])),
        edit(&|v| v["trunk"]["num_heads"] = 3.into()),
        edit(&|v| v["trunk"]["global_att_blocks"] = serde_json::json!([9])),
        edit(&|v| v["trunk"]["window_spec"] = serde_json::json!([5, 4, 4, 2])),
        edit(&|v| v["d_model"] = 20.into()),
        edit(&|v| v["fuser"]["num_heads"] = serde_json::json!([2, 2, 4, 32])),
        edit(&|v| v["fuser"]["num_heads"] = serde_json::json!([])),
        edit(&|v| v["fuser"]["window_size"] = 3.into()),
        edit(&|v| v["fuser"]["single_depths"] = serde_json::json!([1, 0])),
        edit(&|v| v["fuser"]["extra"] = 1.into()),
        edit(&|v| {
            v.as_object_mut().unwrap().remove("d_model");
        }),
    ];
    for (i, json) in cases.iter().enumerate() {
        let engine = match Config::from_json(&json.to_string()) {
            Err(Error::Config(m)) => m,
            other => panic!("case {i}: the engine must refuse {json}, got {other:?}"),
        };
        let pc = dir.join(format!("c{i}.json"));
        std::fs::write(&pc, json.to_string()).unwrap();
        let e = convert(&ConvertOptions {
            sam2: dir.join("absent-sam2.pt"),
            samatcher: dir.join("absent-samatcher.ckpt"),
            output: dir.join("m.safetensors"),
            config: Some(pc),
            dtype: FloatStorage::F32,
            keep_all: false,
            progress: false,
        })
        .expect_err("the converter must refuse it");
        assert!(
            matches!(&e, Error::Config(m) if m.ends_with(&engine)),
            "case {i}: converter `{e}` vs engine `{engine}`"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The schema's shapes are what the config implies, key by key, for the random-weight files
/// of every accepted config (the loader and the converter check against the same list).
#[test]
fn random_weights_follow_the_schema() {
    for (name, json) in accepted_configs() {
        let cfg = config(json);
        let file = random_weights(&cfg, 3, SingleAttn::Dot).unwrap();
        let keys = schema::keys(&cfg, &schema::uniform_single(&cfg, SingleAttn::Dot));
        let params: BTreeMap<&str, &[usize]> = keys
            .iter()
            .filter(|k| k.kind != Kind::Derived)
            .map(|k| (k.name.as_str(), k.shape.as_slice()))
            .collect();
        let got: BTreeMap<&str, &[usize]> =
            file.names().map(|n| (n, file.shape(n).unwrap())).collect();
        assert_eq!(got, params, "{name}");
    }
}
