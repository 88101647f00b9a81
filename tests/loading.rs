//! Config validation, weight-loading errors and model behaviours (batching, mask-selection
//! modes, dead weights), on the CPU backend.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use samatcher::backend::{Backend, MaskSelect, TensorLike};
use samatcher::cpu::{Cpu, CpuTensor};
use samatcher::model::{Config, HostTensor, SamMatcher, WeightFile};
use samatcher::numerics::max_rel_err as max_rel;
use samatcher::Error;

mod support;

fn tiny_json() -> &'static str {
    r#"{"image_size": 256,
        "trunk": {"embed_dim": 24, "num_heads": 1, "stages": [1, 2, 3, 1], "global_att_blocks": [5],
                  "window_pos_embed_bkg_spatial_size": [7, 7], "window_spec": [8, 4, 6, 3]},
        "d_model": 64,
        "fuser": {"double_depths": [2, 2], "single_depths": [2, 1], "num_heads": [2, 4, 8, 16], "window_size": 8}}"#
}

fn config_err(json: &str) -> String {
    match Config::from_json(json) {
        Err(Error::Config(m)) => m,
        other => panic!("expected a config error, got {other:?}"),
    }
}

#[test]
fn official_and_tiny_configs_validate() {
    let off = Config::official();
    off.validate().unwrap();
    assert_eq!(off.feat_size(), 64);
    let blocks = off.hiera_blocks();
    assert_eq!(blocks.len(), 48);
    // q-pool blocks 2, 8, 44; window lags by one block; globals 23, 33, 43.
    let qp: Vec<usize> = blocks
        .iter()
        .enumerate()
        .filter(|(_, b)| b.q_pool)
        .map(|(i, _)| i)
        .collect();
    assert_eq!(qp, vec![2, 8, 44]);
    assert_eq!(
        (
            blocks[2].window,
            blocks[2].dim,
            blocks[2].dim_out,
            blocks[2].heads
        ),
        (8, 144, 288, 4)
    );
    assert_eq!(
        (
            blocks[8].window,
            blocks[9].window,
            blocks[44].window,
            blocks[45].window
        ),
        (4, 16, 16, 8)
    );
    assert_eq!(
        (blocks[23].window, blocks[33].window, blocks[43].window),
        (0, 0, 0)
    );
    assert_eq!(blocks[47].heads, 16);
    let d = off.double_blocks();
    assert_eq!(
        (d[0][3].heads, d[0][3].head_dim, d[0][3].shift, d[0][3].grid),
        (8, 32, 4, (64, 128))
    );
    let s = off.single_blocks();
    assert_eq!((s[1][1].heads, s[1][1].head_dim, s[1][1].shift), (64, 4, 4));
    assert_eq!(
        Config::from_json_file(support::config_file("official")).unwrap(),
        off
    );
    let tiny = Config::from_json(tiny_json()).unwrap();
    assert_eq!(tiny.mask_select, MaskSelect::Official);
    assert!(!tiny.paper_variant.view_aware_rope && !tiny.paper_variant.double_stage0_sequential);
    // Optional fields.
    let with = tiny_json().replacen(
        "\"d_model\": 64",
        "\"d_model\": 64, \"mask_select\": \"token0\", \"paper_variant\": {\"view_aware_rope\": true}",
        1,
    );
    let c = Config::from_json(&with).unwrap();
    assert_eq!(c.mask_select, MaskSelect::Token0);
    assert!(c.paper_variant.view_aware_rope && !c.paper_variant.double_stage0_sequential);
}

#[test]
fn config_validation_messages() {
    let m = config_err(&tiny_json().replace("[2, 4, 8, 16]", "[2, 4, 8, 64]"));
    assert!(m.contains("even"), "{m}");
    let m = config_err(&tiny_json().replace("\"window_size\": 8", "\"window_size\": 5"));
    assert!(m.contains("multiple of fuser.window_size"), "{m}");
    let m = config_err(&tiny_json().replace("\"image_size\": 256", "\"image_size\": 250"));
    assert!(m.contains("image_size"), "{m}");
    let m = config_err(&tiny_json().replace("[1, 2, 3, 1]", "[1, 2, 3]"));
    assert!(m.contains("trunk.stages"), "{m}");
    let m = config_err(&tiny_json().replace("\"d_model\": 64", "\"d_model\": 60"));
    assert!(m.contains("d_model"), "{m}");
    let m = config_err(
        &tiny_json().replace("\"global_att_blocks\": [5]", "\"global_att_blocks\": [9]"),
    );
    assert!(m.contains("global_att_blocks"), "{m}");
    let m =
        config_err(&tiny_json().replace("\"embed_dim\": 24", "\"embed_dim\": 24, \"bogus\": 1"));
    assert!(m.contains("bogus"), "{m}");
    let m = config_err(&tiny_json().replace(
        "\"d_model\": 64",
        "\"d_model\": 64, \"mask_select\": \"best\"",
    ));
    assert!(m.contains("best") || m.contains("variant"), "{m}");
    let m = config_err("{not json");
    assert!(m.contains("JSON"), "{m}");
    let m = config_err(&tiny_json().replace("[2, 2]", "[0, 2]"));
    assert!(m.contains("double_depths"), "{m}");
}

/// All tensors of a golden file, to be modified and re-serialised.
fn golden_map(path: &Path) -> (BTreeMap<String, HostTensor>, HashMap<String, String>) {
    let f = WeightFile::open(path).unwrap();
    let map = f
        .names()
        .map(|n| (n.to_string(), f.get(n).unwrap().unwrap()))
        .collect();
    (map, f.metadata().clone())
}

fn load_err(map: BTreeMap<String, HostTensor>, meta: HashMap<String, String>) -> String {
    let f = WeightFile::from_tensors(map, meta).unwrap();
    match SamMatcher::load(&Cpu::new(), &f, None) {
        Err(Error::Weights(m)) => m,
        Err(e) => panic!("expected a weights error, got {e}"),
        Ok(_) => panic!("expected a weights error, the model loaded"),
    }
}

#[test]
fn weight_errors_are_listed_together() {
    let p = support::golden_file("tiny_flash_seed7");
    let (map, meta) = golden_map(&p);

    let mut m = map.clone();
    m.remove("image_encoder.trunk.blocks.3.attn.qkv.weight");
    let e = load_err(m, meta.clone());
    assert!(
        e.contains("missing `image_encoder.trunk.blocks.3.attn.qkv.weight`"),
        "{e}"
    );
    assert!(e.contains("[288, 48]"), "{e}");

    let mut m = map.clone();
    m.remove("fuser.single_layers.1.0.mlp.fc2.bias");
    m.remove("sam_mask_decoder.hf_token.weight");
    m.insert(
        "sam_mask_decoder.iou_token.weight".into(),
        HostTensor::new(vec![2, 32], vec![0.0; 64]),
    );
    let e = load_err(m, meta.clone());
    assert!(e.contains("3 key problem(s)"), "{e}");
    assert!(e.contains("fuser.single_layers.1.0.mlp.fc2.bias"), "{e}");
    assert!(e.contains("sam_mask_decoder.hf_token.weight"), "{e}");
    assert!(
        e.contains("`sam_mask_decoder.iou_token.weight` has shape [2, 32], expected [1, 64]"),
        "{e}"
    );

    // Only per-view prompts → refused with the explanation.
    let mut m = map.clone();
    let s = m.remove("sparse_lemb.weight").unwrap();
    let d = m.remove("dense_lemb").unwrap();
    m.insert("sparse_lemb0.weight".into(), s.clone());
    m.insert("sparse_lemb1.weight".into(), s);
    m.insert("dense_lemb0".into(), d.clone());
    m.insert("dense_lemb1".into(), d);
    let e = load_err(m, meta.clone());
    assert!(
        e.contains("per-view prompts") && e.contains("refusing"),
        "{e}"
    );
    assert!(
        e.contains("missing `sparse_lemb.weight`") && e.contains("missing `dense_lemb`"),
        "{e}"
    );

    // The PE matrix is required and explained.
    let mut m = map.clone();
    m.remove("sam_prompt_encoder.pe_layer.positional_encoding_gaussian_matrix");
    let e = load_err(m, meta.clone());
    assert!(
        e.contains("positional_encoding_gaussian_matrix") && e.contains("SAMatcher checkpoint"),
        "{e}"
    );

    // A corrupted deterministic buffer is detected.
    let mut m = map.clone();
    let k = "fuser.double_layers.1.1.attn_mask";
    m.get_mut(k).unwrap().data[5] = 3.0;
    let e = load_err(m, meta.clone());
    assert!(e.contains(k), "{e}");

    // Config mismatch against the file: counted, the first few named, short, with the fix.
    let f = WeightFile::from_tensors(map.clone(), meta.clone()).unwrap();
    let e = match SamMatcher::load(&Cpu::new(), &f, Some(Config::official())) {
        Err(Error::Weights(m)) => m,
        other => panic!("expected a weights error, got {:?}", other.err()),
    };
    assert!(
        e.contains("image_encoder.trunk.patch_embed.proj.weight")
            && e.contains("more")
            && e.contains("the config given")
            && e.contains("shipped `tiny` config")
            && e.contains("--config FILE")
            && e.contains("config="),
        "{e}"
    );
    assert!(e.len() < 2048, "{} bytes: {e}", e.len());
}

/// The golden file without its config metadata: its shapes are those of the shipped tiny
/// config, which is recognised and used (same outputs as with the metadata).
#[test]
fn weights_without_config_metadata_are_recognised_by_their_shapes() {
    let p = support::golden_file("tiny_flash_seed7");
    let (map, meta) = golden_map(&p);
    let cpu = Cpu::new();
    let with = SamMatcher::load(
        &cpu,
        &WeightFile::from_tensors(map.clone(), meta.clone()).unwrap(),
        None,
    )
    .unwrap();
    let mut bare = meta.clone();
    bare.remove("config");
    bare.remove("samatcher.config");
    let f = WeightFile::from_tensors(map.clone(), bare.clone()).unwrap();
    assert!(f.config().unwrap().is_none());
    let m = SamMatcher::load(&cpu, &f, None).expect("the tiny shapes are recognised");
    assert_eq!(
        m.config(),
        &Config::from_json_file(support::config_file("tiny")).unwrap()
    );
    assert_eq!(m.config(), with.config());
    let (i0, i1) = (tensor(&f, "input.img0"), tensor(&f, "input.img1"));
    assert_eq!(
        m.forward(&cpu, &i0, &i1).unwrap().masks.data(),
        with.forward(&cpu, &i0, &i1).unwrap().masks.data()
    );

    // Weights that fit no shipped config (every trunk weight one column wider): the official
    // config is assumed and the error says so, short (< 2 kB), with the fix.
    let mut odd = map.clone();
    for (k, t) in odd.iter_mut() {
        if k.starts_with("image_encoder.trunk.") && t.shape.len() == 2 {
            t.shape[1] += 1;
            t.data = vec![0.0; t.shape.iter().product()];
        }
    }
    let e = load_err(odd, bare);
    assert!(
        e.contains("official config, assumed")
            && e.contains("metadata holds no config")
            && e.contains("key problem(s)")
            && e.contains(" more")
            && e.contains("--config FILE"),
        "{e}"
    );
    assert!(e.len() < 2048, "{} bytes: {e}", e.len());
}

fn tensor(f: &WeightFile, n: &str) -> CpuTensor {
    let t = f.get(n).unwrap().unwrap();
    CpuTensor::from_vec(&t.shape, t.data).unwrap()
}

#[test]
fn dead_weights_prefix_batching_and_modes() {
    let p = support::golden_file("tiny_flash_seed7");
    let cpu = Cpu::new();
    let file = WeightFile::open(&p).unwrap();
    let (i0, i1) = (tensor(&file, "input.img0"), tensor(&file, "input.img1"));
    let model = SamMatcher::load(&cpu, &file, None).unwrap();
    let base = model.forward(&cpu, &i0, &i1).unwrap();

    // Without the dead double-0 block, the object-score head and every never-run module, under a
    // uniform `model.` prefix: loads, identical outputs, and the dead intermediates are absent.
    let (map, meta) = golden_map(&p);
    let keep = |k: &str| {
        (k.starts_with("image_encoder.")
            || k.starts_with("fuser.")
            || k.starts_with("sam_mask_decoder.")
            || k.starts_with("sparse_lemb")
            || k.starts_with("dense_lemb")
            || k == "sam_prompt_encoder.pe_layer.positional_encoding_gaussian_matrix")
            && !k.starts_with("fuser.double_layers.0.0.")
            && !k.starts_with("sam_mask_decoder.pred_obj_score_head.")
    };
    let slim: BTreeMap<String, HostTensor> = map
        .into_iter()
        .filter(|(k, _)| keep(k))
        .map(|(k, v)| (format!("model.{k}"), v))
        .collect();
    let f2 = WeightFile::from_tensors(slim, meta).unwrap();
    let m2 = SamMatcher::load(&cpu, &f2, None).unwrap();
    let mut names = Vec::new();
    let o2 = m2
        .forward_with(
            &cpu,
            &i0,
            &i1,
            Some(&mut |n: &str, _t: &CpuTensor| names.push(n.to_string())),
        )
        .unwrap();
    assert_eq!(o2.masks.data(), base.masks.data());
    assert_eq!(o2.boxes1.data(), base.boxes1.data());
    assert!(names.iter().any(|n| n == "inter.fuser.double0.1"));
    assert!(!names
        .iter()
        .any(|n| n == "inter.fuser.double0.0" || n == "inter.dec.obj_score_logits"));

    // Batch of 2 pairs: (img0, img1), (img1, img0) equals the two single-pair runs.
    let swapped = model.forward(&cpu, &i1, &i0).unwrap();
    let b0 = cpu.concat(&[&i0, &i1], 0).unwrap();
    let b1 = cpu.concat(&[&i1, &i0], 0).unwrap();
    let ob = model.forward(&cpu, &b0, &b1).unwrap();
    assert_eq!(ob.masks.shape(), &[2, 2, 64, 64]);
    assert_eq!(ob.boxes0.shape(), &[2, 4]);
    let n = 2 * 64 * 64;
    assert!(max_rel(&ob.masks.data()[..n], base.masks.data()) < 1e-6);
    assert!(max_rel(&ob.masks.data()[n..], swapped.masks.data()) < 1e-6);
    assert!(max_rel(&ob.boxes0.data()[4..], swapped.boxes0.data()) < 1e-6);
    assert!(max_rel(&ob.boxes1.data()[..4], base.boxes1.data()) < 1e-6);
    // The views are not interchangeable (interleaving parity), so this is a real check.
    assert!(max_rel(swapped.masks.data(), base.masks.data()) > 1e-3);

    // Token-0 selection: the SAM part is mask token 0 (the golden takes the fallback branch).
    let mut cfg = model.config().clone();
    cfg.mask_select = MaskSelect::Token0;
    let m0 = SamMatcher::load(&cpu, &file, Some(cfg.clone())).unwrap();
    let mut rec: BTreeMap<String, CpuTensor> = BTreeMap::new();
    let o0 = m0
        .forward_with(
            &cpu,
            &i0,
            &i1,
            Some(&mut |n: &str, t: &CpuTensor| {
                rec.insert(n.to_string(), t.clone());
            }),
        )
        .unwrap();
    assert!(max_rel(o0.masks.data(), base.masks.data()) > 1e-3);
    let all = &rec["inter.dec.masks_all"];
    let hw = 64 * 64;
    let sel = rec["inter.dec.masks_sam_selected"].data();
    for s in 0..2 {
        assert_eq!(
            &sel[s * hw..(s + 1) * hw],
            &all.data()[s * 5 * hw..s * 5 * hw + hw]
        );
    }
    assert_eq!(rec["inter.dec.selected_index"].data(), &[0.0, 0.0]);
    assert_eq!(rec["inter.dec.is_stable"].data(), &[0.0, 0.0]);

    // Paper variants run and change the result.
    for (va, seq) in [(true, false), (false, true)] {
        let mut c = model.config().clone();
        c.paper_variant.view_aware_rope = va;
        c.paper_variant.double_stage0_sequential = seq;
        let mv = SamMatcher::load(&cpu, &file, Some(c)).unwrap();
        let ov = mv.forward(&cpu, &i0, &i1).unwrap();
        assert!(
            max_rel(ov.masks.data(), base.masks.data()) > 1e-4,
            "variant ({va}, {seq}) had no effect"
        );
    }

    // Bad inputs are errors, not panics.
    let small = CpuTensor::from_vec(&[1, 3, 128, 128], vec![0.0; 3 * 128 * 128]).unwrap();
    assert!(matches!(
        model.forward(&cpu, &small, &small),
        Err(Error::Input(_))
    ));
    assert!(matches!(
        model.forward(&cpu, &i0, &b1),
        Err(Error::Input(_))
    ));
}

/// Missing test data is a failure, never a skip.
#[test]
#[should_panic(expected = "test data missing")]
fn missing_test_data_is_a_failure() {
    support::test_data("golden/no-such-file.safetensors");
}
