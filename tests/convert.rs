//! The checkpoint converter against the golden fixtures, synthetic layouts and bad inputs.

mod support;

use std::collections::{BTreeMap, BTreeSet};
use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::process::Command;

use half::{bf16, f16};
use samatcher::convert::torchzip::{Entry, TorchCheckpoint};
use samatcher::convert::{
    convert, inspect::inspect, AttentionVariant, ConvertOptions, DType, FloatStorage,
};
use samatcher::tensorio::stfile::SafetensorsFile;
use sha2::{Digest, Sha256};
use support::*;

fn opts(g: &Path, sam: &Path, out: &Path) -> ConvertOptions {
    ConvertOptions {
        sam2: g.join("tiny_seed7_sam2.pt"),
        samatcher: sam.to_path_buf(),
        output: out.to_path_buf(),
        config: Some(config_file("tiny")),
        dtype: FloatStorage::F32,
        keep_all: false,
        progress: false,
    }
}

/// The tensors the forward uses, stated independently of the converter: everything under
/// `image_encoder.trunk.*`, `image_encoder.neck.convs.*`, `fuser.*` except the double-stage-0
/// blocks before the last, `sam_mask_decoder.*` except `pred_obj_score_head`, the prompts and
/// the dense-PE matrix.
fn forward_names<'a>(names: impl Iterator<Item = &'a str>, double0_depth: u64) -> BTreeSet<String> {
    names
        .filter(|n| {
            let dead0 = (0..double0_depth - 1)
                .any(|j| n.starts_with(&format!("fuser.double_layers.0.{j}.")));
            n.starts_with("image_encoder.trunk.")
                || n.starts_with("image_encoder.neck.convs.")
                || (n.starts_with("fuser.") && !dead0)
                || (n.starts_with("sam_mask_decoder.")
                    && !n.starts_with("sam_mask_decoder.pred_obj_score_head."))
                || [
                    "sparse_lemb.weight",
                    "dense_lemb",
                    "sam_prompt_encoder.pe_layer.positional_encoding_gaussian_matrix",
                ]
                .contains(n)
        })
        .map(str::to_string)
        .collect()
}

/// name → (dtype, shape, raw bytes)
type Tensors = BTreeMap<String, (DType, Vec<u64>, Vec<u8>)>;

fn read_all(path: &Path) -> (BTreeMap<String, String>, Tensors) {
    let mut f = SafetensorsFile::open(path).unwrap();
    // The output must also be readable by the reference implementation.
    let bytes = std::fs::read(path).unwrap();
    safetensors::SafeTensors::deserialize(&bytes).expect("safetensors crate accepts the output");
    let names: Vec<_> = f
        .header
        .tensors
        .iter()
        .map(|t| (t.name.clone(), t.dtype, t.shape.clone()))
        .collect();
    let mut out = BTreeMap::new();
    for (n, d, s) in names {
        let raw = f.read_raw(&n).unwrap();
        out.insert(n, (d, s, raw));
    }
    (f.header.metadata.clone(), out)
}

fn sha_hex(path: &Path) -> String {
    Sha256::digest(std::fs::read(path).unwrap())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn no_leftovers(dir: &Path) {
    let left: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".safetensors"))
        .collect();
    assert!(
        left.is_empty(),
        "output left behind after a failure: {left:?}"
    );
}

#[test]
fn msd_checkpoint_converts_bitwise_exact() {
    let g = golden_dir();
    let dir = tmpdir("msd");
    let out = dir.join("m.safetensors");
    let rep = convert(&opts(&g, &g.join("tiny_seed7_samatcher_msd.ckpt"), &out)).unwrap();
    let golden = golden_weights(&golden_file("tiny_flash_seed7"));
    let (md, tensors) = read_all(&out);
    let want = forward_names(golden.iter().map(|(n, _, _)| n.as_str()), 2);
    assert_eq!(tensors.keys().cloned().collect::<BTreeSet<_>>(), want);
    for (n, shape, data) in &golden {
        if let Some((dt, s, raw)) = tensors.get(n) {
            assert_eq!((*dt, s), (DType::F32, shape), "{n}");
            assert!(raw == data, "{n} differs from the golden");
        }
    }
    // Report: the full SAMatcher state_dict wins everywhere; prompts present; flash.
    assert_eq!(rep.samatcher.wrapper.as_deref(), Some("model_state_dict"));
    assert_eq!(rep.sam2.wrapper.as_deref(), Some("model"));
    assert!(rep.from_sam2.is_empty());
    assert_eq!(rep.from_samatcher.len(), want.len());
    assert_eq!(
        rep.encoder_overridden,
        golden
            .iter()
            .filter(|(n, _, _)| n.starts_with("image_encoder."))
            .count()
    );
    assert_eq!(
        rep.sam2_ignored,
        golden
            .iter()
            .filter(|(n, _, _)| !n.starts_with("image_encoder."))
            .count()
    );
    assert_eq!(rep.dropped.len() + want.len(), golden.len());
    assert!(rep.prompts.sparse_lemb && rep.prompts.dense_lemb && rep.prompts.pe_matrix);
    assert_eq!(rep.variant, AttentionVariant::Flash);
    let text = rep.to_string();
    assert!(
        text.contains("dead compute") && text.contains("not run by the forward"),
        "{text}"
    );
    // Metadata
    assert_eq!(md["samatcher.attention_variant"], "flash");
    let cfg: serde_json::Value = serde_json::from_str(&md["samatcher.config"]).unwrap();
    let tiny: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(config_file("tiny")).unwrap()).unwrap();
    assert_eq!(cfg, tiny);
    assert_eq!(md["samatcher.dtype"], "f32");
    assert_eq!(md["samatcher.source.sam2.name"], "tiny_seed7_sam2.pt");
    assert_eq!(
        md["samatcher.source.samatcher.name"],
        "tiny_seed7_samatcher_msd.ckpt"
    );
    assert_eq!(
        md["samatcher.source.sam2.sha256"],
        sha_hex(&g.join("tiny_seed7_sam2.pt"))
    );
    assert_eq!(
        md["samatcher.source.samatcher.sha256"],
        sha_hex(&g.join("tiny_seed7_samatcher_msd.ckpt"))
    );
    assert_eq!(
        md["samatcher.source.samatcher.size"],
        std::fs::metadata(g.join("tiny_seed7_samatcher_msd.ckpt"))
            .unwrap()
            .len()
            .to_string()
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bf16_checkpoint_takes_encoder_from_sam2_and_widens_exactly() {
    let g = golden_dir();
    let dir = tmpdir("bf16");
    let out = dir.join("m.safetensors");
    let rep = convert(&opts(
        &g,
        &g.join("tiny_seed7_samatcher_raw_bf16.ckpt"),
        &out,
    ))
    .unwrap();
    let golden = golden_weights(&golden_file("tiny_flash_seed7"));
    let (_, tensors) = read_all(&out);
    let want = forward_names(golden.iter().map(|(n, _, _)| n.as_str()), 2);
    assert_eq!(tensors.keys().cloned().collect::<BTreeSet<_>>(), want);
    let mut checked = 0;
    for (n, _, data) in &golden {
        let Some((dt, _, raw)) = tensors.get(n) else {
            continue;
        };
        assert_eq!(*dt, DType::F32);
        if n.starts_with("image_encoder.") {
            assert!(
                raw == data,
                "{n}: the encoder must come bit-exactly from the SAM 2.1-HQ file"
            );
        } else {
            let expect: Vec<u8> = data
                .chunks_exact(4)
                .flat_map(|c| {
                    bf16::from_f32(f32::from_le_bytes(c.try_into().unwrap()))
                        .to_f32()
                        .to_le_bytes()
                })
                .collect();
            assert!(
                raw == &expect,
                "{n}: not the golden rounded to bf16 and widened"
            );
        }
        checked += 1;
    }
    assert_eq!(checked, want.len());
    assert_eq!(rep.samatcher.wrapper, None);
    assert_eq!(
        rep.from_sam2.len(),
        want.iter()
            .filter(|n| n.starts_with("image_encoder."))
            .count()
    );
    assert!(rep
        .from_sam2
        .iter()
        .all(|n| n.starts_with("image_encoder.")));
    assert_eq!(rep.encoder_overridden, 0);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn keep_all_and_f16_storage() {
    let g = golden_dir();
    let dir = tmpdir("keepall");
    let golden = golden_weights(&golden_file("tiny_flash_seed7"));
    let out = dir.join("all.safetensors");
    let mut o = opts(&g, &g.join("tiny_seed7_samatcher_msd.ckpt"), &out);
    o.keep_all = true;
    convert(&o).unwrap();
    let (md, tensors) = read_all(&out);
    assert_eq!(md["samatcher.selection"], "all");
    assert_eq!(tensors.len(), golden.len());
    for (n, _, data) in &golden {
        assert!(&tensors[n].2 == data, "{n}");
    }
    let out16 = dir.join("f16.safetensors");
    o.output = out16.clone();
    o.keep_all = false;
    o.dtype = FloatStorage::F16;
    convert(&o).unwrap();
    let (md, tensors) = read_all(&out16);
    assert_eq!(md["samatcher.dtype"], "f16");
    for (n, _, data) in &golden {
        let Some((dt, _, raw)) = tensors.get(n) else {
            continue;
        };
        assert_eq!(*dt, DType::F16, "{n}");
        let expect: Vec<u8> = data
            .chunks_exact(4)
            .flat_map(|c| f16::from_f32(f32::from_le_bytes(c.try_into().unwrap())).to_le_bytes())
            .collect();
        assert!(raw == &expect, "{n}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A SAMatcher checkpoint written here from the cosine golden's weights, with all tensors in
/// one shared storage, 2-D weights as transposed (non-contiguous) views, a `module.` prefix,
/// the `state_dict` wrapper and protocol-4 opcodes: the output must still be bit-exact.
#[test]
fn cosine_variant_from_shared_strided_storage() {
    let g = golden_dir();
    let dir = tmpdir("cosine");
    let golden = golden_weights(&golden_file("tiny_cosine_seed7"));
    let layout = Layout {
        name_prefix: "module.".into(),
        wrapper: Some("state_dict".into()),
        shared_storage: true,
        transpose_2d: true,
        proto4: true,
        half: false,
    };
    let ck = dir.join("cos.ckpt");
    std::fs::write(&ck, synth_checkpoint(&golden, &layout, &[], &[])).unwrap();
    let out = dir.join("m.safetensors");
    let rep = convert(&opts(&g, &ck, &out)).unwrap();
    assert_eq!(rep.variant, AttentionVariant::Cosine);
    assert_eq!(rep.samatcher.stripped, vec!["module.".to_string()]);
    assert_eq!(rep.samatcher.wrapper.as_deref(), Some("state_dict"));
    let (md, tensors) = read_all(&out);
    assert_eq!(md["samatcher.attention_variant"], "cosine");
    let want = forward_names(golden.iter().map(|(n, _, _)| n.as_str()), 2);
    assert!(want
        .iter()
        .any(|n| n.starts_with("fuser.single_layers.") && n.ends_with("logit_scale")));
    assert_eq!(tensors.keys().cloned().collect::<BTreeSet<_>>(), want);
    for (n, _, data) in &golden {
        if let Some((_, _, raw)) = tensors.get(n) {
            assert!(raw == data, "{n}");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A checkpoint saved in half precision (every float tensor f16, as `model.half()` +
/// `torch.save`): converts and loads, the stored (rounded) RoPE frequencies accepted; a real
/// mismatch of a stored `inv_freq` is refused naming the key and the difference.
#[test]
fn all_f16_checkpoint_converts_and_loads() {
    use samatcher::cpu::Cpu;
    use samatcher::model::{SamMatcher, WeightFile};
    let dir = tmpdir("half");
    let golden = golden_weights(&golden_file("tiny_flash_seed7"));
    let layout = Layout {
        wrapper: Some("model".into()),
        half: true,
        ..Default::default()
    };
    let ck = dir.join("half.pt");
    std::fs::write(&ck, synth_checkpoint(&golden, &layout, &[], &[])).unwrap();
    let key = "fuser.double_layers.0.1.attn.rope.inv_freq";
    for dtype in [FloatStorage::F32, FloatStorage::F16] {
        let out = dir.join("m.safetensors");
        let mut o = opts(&golden_dir(), &ck, &out);
        o.sam2 = ck.clone();
        o.dtype = dtype;
        convert(&o).unwrap();
        let f = WeightFile::open(&out).unwrap();
        let stored = f.get(key).unwrap().unwrap().data;
        let exact: Vec<f32> = (0..16)
            .map(|i| 1.0 / 10000f32.powf((2 * i) as f32 / 32.0))
            .collect();
        assert_ne!(
            stored, exact,
            "the f16 rounding is visible in the stored values"
        );
        SamMatcher::load(&Cpu::new(), &f, None).unwrap_or_else(|e| panic!("{dtype:?}: {e}"));
    }
    // One frequency off by 1 %: refused, naming the key and the difference.
    let tampered: Vec<_> = golden
        .iter()
        .map(|(n, s, d)| {
            let mut d = d.clone();
            if n == key {
                let v = f32::from_le_bytes(d[8..12].try_into().unwrap()) * 1.01;
                d[8..12].copy_from_slice(&v.to_le_bytes());
            }
            (n.clone(), s.clone(), d)
        })
        .collect();
    std::fs::write(&ck, synth_checkpoint(&tampered, &layout, &[], &[])).unwrap();
    let out = dir.join("bad.safetensors");
    let mut o = opts(&golden_dir(), &ck, &out);
    o.sam2 = ck.clone();
    convert(&o).unwrap();
    let e = SamMatcher::load(&Cpu::new(), &WeightFile::open(&out).unwrap(), None)
        .err()
        .expect("a wrong inv_freq must be refused")
        .to_string();
    assert!(
        e.contains(key) && e.contains("differs") && e.contains("by up to"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A uniform `model.` prefix is stripped with a warning.
#[test]
fn model_prefix_is_stripped_with_a_warning() {
    let g = golden_dir();
    let dir = tmpdir("modelprefix");
    let golden = golden_weights(&golden_file("tiny_flash_seed7"));
    let layout = Layout {
        name_prefix: "model.".into(),
        ..Default::default()
    };
    let ck = dir.join("p.ckpt");
    std::fs::write(&ck, synth_checkpoint(&golden, &layout, &[], &[])).unwrap();
    let rep = convert(&opts(&g, &ck, &dir.join("m.safetensors"))).unwrap();
    assert_eq!(rep.samatcher.stripped, vec!["model.".to_string()]);
    assert!(
        rep.warnings.iter().any(|w| w.contains("model.")),
        "{:?}",
        rep.warnings
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Storage dtypes, offsets, strides, shared storages, broadcast and empty tensors, read
/// through the archive reader.
#[test]
fn tensor_layouts_are_materialised_correctly() {
    let f32s: Vec<u8> = (0..12).flat_map(|i| (i as f32).to_le_bytes()).collect();
    let halves: Vec<u8> = (0..4)
        .flat_map(|i| f16::from_f32(i as f32 * 0.5).to_le_bytes())
        .collect();
    let bhalves: Vec<u8> = (0..4)
        .flat_map(|i| bf16::from_f32(-(i as f32) * 0.25).to_le_bytes())
        .collect();
    let longs: Vec<u8> = [5i64, -7, 1 << 40]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let t = Val::tensor;
    let entries = vec![
        (
            "whole".to_string(),
            t("FloatStorage", "0", 12, 0, &[3, 4], &[4, 1]),
        ),
        (
            "tail".to_string(),
            t("FloatStorage", "0", 12, 8, &[2, 2], &[2, 1]),
        ),
        (
            "transposed".to_string(),
            t("FloatStorage", "0", 12, 0, &[4, 3], &[1, 4]),
        ),
        (
            "column".to_string(),
            t("FloatStorage", "0", 12, 1, &[3], &[4]),
        ),
        (
            "broadcast".to_string(),
            t("FloatStorage", "0", 12, 5, &[2, 3], &[0, 1]),
        ),
        (
            "scalar".to_string(),
            t("FloatStorage", "0", 12, 11, &[], &[]),
        ),
        (
            "empty".to_string(),
            t("FloatStorage", "0", 12, 0, &[0, 4], &[4, 1]),
        ),
        ("half".to_string(), t("HalfStorage", "1", 4, 0, &[4], &[1])),
        (
            "bhalf".to_string(),
            t("BFloat16Storage", "2", 4, 1, &[3], &[1]),
        ),
        ("long".to_string(), t("LongStorage", "3", 3, 0, &[3], &[1])),
    ];
    let mut pk = Pk::new(false);
    state_dict(&mut pk, &entries);
    let bytes = torch_zip(
        "weird_top_name",
        &pk.stop(),
        &[
            ("0".into(), f32s),
            ("1".into(), halves),
            ("2".into(), bhalves),
            ("3".into(), longs),
        ],
    );
    let mut ck = TorchCheckpoint::from_reader(Cursor::new(bytes), "mem").unwrap();
    assert_eq!(ck.prefix, "weird_top_name/");
    let sd = ck.state_dict().unwrap();
    let get = |ck: &mut TorchCheckpoint<Cursor<Vec<u8>>>, name: &str, out: DType| -> Vec<f32> {
        let Some((_, Entry::Tensor(t))) = sd.entries.iter().find(|(n, _)| n == name) else {
            panic!("{name}")
        };
        let raw = ck.read_tensor(name, t, out).unwrap();
        samatcher::tensorio::dtype::to_f32_vec(&raw, out)
    };
    let r = |v: &[i32]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
    assert_eq!(
        get(&mut ck, "whole", DType::F32),
        r(&[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11])
    );
    assert_eq!(get(&mut ck, "tail", DType::F32), r(&[8, 9, 10, 11]));
    assert_eq!(
        get(&mut ck, "transposed", DType::F32),
        r(&[0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11])
    );
    assert_eq!(get(&mut ck, "column", DType::F32), r(&[1, 5, 9]));
    assert_eq!(
        get(&mut ck, "broadcast", DType::F32),
        r(&[5, 6, 7, 5, 6, 7])
    );
    assert_eq!(get(&mut ck, "scalar", DType::F32), r(&[11]));
    assert_eq!(get(&mut ck, "empty", DType::F32), Vec::<f32>::new());
    assert_eq!(get(&mut ck, "half", DType::F32), vec![0.0, 0.5, 1.0, 1.5]);
    assert_eq!(get(&mut ck, "bhalf", DType::F32), vec![-0.25, -0.5, -0.75]);
    assert_eq!(
        get(&mut ck, "transposed", DType::F16),
        r(&[0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11])
    );
    let Some((_, Entry::Tensor(lt))) = sd.entries.iter().find(|(n, _)| n == "long") else {
        panic!()
    };
    let raw = ck.read_tensor("long", lt, DType::I64).unwrap();
    let longs: Vec<i64> = raw
        .chunks(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(longs, vec![5, -7, 1 << 40]);
    // Several tensors of one storage streamed in one pass (out of offset order, too).
    let pick = |n: &str| match sd.entries.iter().find(|(k, _)| k == n) {
        Some((_, Entry::Tensor(t))) => t.clone(),
        _ => panic!(),
    };
    let (a, b, c) = (pick("tail"), pick("whole"), pick("column"));
    let mut sink = Vec::new();
    let mut stats = Default::default();
    let group = [
        ("tail", &a, DType::F32),
        ("whole", &b, DType::F32),
        ("column", &c, DType::F32),
    ];
    ck.stream_storage("0", &group, &mut sink, &mut stats, &mut |_| {})
        .unwrap();
    let v = samatcher::tensorio::dtype::to_f32_vec(&sink, DType::F32);
    assert_eq!(
        v,
        r(&[8, 9, 10, 11, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 1, 5, 9])
    );
}

/// `byteorder` = `big`: storages are byte-swapped on the way out; an unknown byte order is refused.
#[test]
fn big_endian_archives() {
    let spec = |st: &str, key: &str| {
        Val::Tensor(TensorSpec {
            storage_type: st.into(),
            key: key.into(),
            storage_numel: 3,
            offset: 0,
            shape: vec![3],
            stride: vec![1],
        })
    };
    let entries = vec![
        ("f".to_string(), spec("FloatStorage", "0")),
        ("b".to_string(), spec("BFloat16Storage", "1")),
    ];
    let mut pk = Pk::new(false);
    state_dict(&mut pk, &entries);
    let pickle = pk.stop();
    let f: Vec<u8> = [1.5f32, -2.0, 3.25]
        .iter()
        .flat_map(|v| v.to_be_bytes())
        .collect();
    let b: Vec<u8> = [0.5f32, -1.0, 4.0]
        .iter()
        .flat_map(|v| bf16::from_f32(*v).to_be_bytes())
        .collect();
    let storages = [("0".to_string(), f), ("1".to_string(), b)];
    let mut ck = TorchCheckpoint::from_reader(
        Cursor::new(torch_zip_with("be", &pickle, &storages, "big")),
        "be",
    )
    .unwrap();
    assert!(ck.big_endian);
    let sd = ck.state_dict().unwrap();
    for (name, want) in [("f", vec![1.5f32, -2.0, 3.25]), ("b", vec![0.5, -1.0, 4.0])] {
        let Some((_, Entry::Tensor(t))) = sd.entries.iter().find(|(n, _)| n == name) else {
            panic!()
        };
        let raw = ck.read_tensor(name, t, DType::F32).unwrap();
        assert_eq!(
            samatcher::tensorio::dtype::to_f32_vec(&raw, DType::F32),
            want,
            "{name}"
        );
    }
    let e = TorchCheckpoint::from_reader(
        Cursor::new(torch_zip_with("x", &pickle, &storages, "middle")),
        "x",
    )
    .err()
    .expect("unknown byte order")
    .to_string();
    assert!(e.contains("byteorder"), "{e}");
}

// ---------------------------------------------------------------------------------------------
// Refusals and bad input

fn convert_err(o: &ConvertOptions) -> String {
    let e = convert(o).expect_err("conversion must fail").to_string();
    if let Some(dir) = o.output.parent() {
        no_leftovers(dir);
    }
    e
}

#[test]
fn refuses_models_that_cannot_run() {
    let g = golden_dir();
    let dir = tmpdir("refuse");
    let golden = golden_weights(&golden_file("tiny_flash_seed7"));
    let out = dir.join("m.safetensors");
    let case = |name: &str, ck: Vec<u8>, needles: &[&str]| {
        let p = dir.join(format!("{name}.ckpt"));
        std::fs::write(&p, ck).unwrap();
        let e = convert_err(&opts(&g, &p, &out));
        for n in needles {
            assert!(e.contains(n), "{name}: `{n}` not in: {e}");
        }
    };
    let lay = Layout::default();
    // Only per-view prompts.
    case(
        "perview",
        synth_checkpoint(
            &golden,
            &lay,
            &[],
            &[
                ("sparse_lemb.weight", "sparse_lemb0.weight"),
                ("dense_lemb", "dense_lemb1"),
            ],
        ),
        &["per-view", "§12", "sparse_lemb0.weight", "random"],
    );
    // A missing SAMatcher-only tensor: never taken from the SAM 2.1-HQ file.
    let no_pe: Vec<_> = golden
        .iter()
        .filter(|(n, _, _)| !n.contains("positional_encoding_gaussian_matrix"))
        .cloned()
        .collect();
    case(
        "nope",
        synth_checkpoint(&no_pe, &lay, &[], &[]),
        &["positional_encoding_gaussian_matrix", "lacks"],
    );
    // A missing decoder tensor.
    let no_dec: Vec<_> = golden
        .iter()
        .filter(|(n, _, _)| n != "sam_mask_decoder.hf_token.weight")
        .cloned()
        .collect();
    case(
        "nodec",
        synth_checkpoint(&no_dec, &lay, &[], &[]),
        &["missing", "sam_mask_decoder.hf_token.weight"],
    );
    // Mixed attention variants.
    let mut mixed = golden.clone();
    mixed.push((
        "fuser.single_layers.0.0.attn.logit_scale".into(),
        vec![16, 1, 1],
        vec![0; 64],
    ));
    case(
        "mixed",
        synth_checkpoint(&mixed, &lay, &[], &[]),
        &["mixed attention variants"],
    );
    // The tiny weights with the official (full) config.
    let mut o = opts(&g, &g.join("tiny_seed7_samatcher_msd.ckpt"), &out);
    o.config = None;
    let e = convert_err(&o);
    assert!(e.contains("config"), "{e}");
    // A config that is not one.
    let bad = dir.join("bad.json");
    std::fs::write(&bad, "{\"image_size\": 256}").unwrap();
    o.config = Some(bad);
    let e = convert_err(&o);
    assert!(e.contains("invalid config") && e.contains("trunk"), "{e}");
    // Output = input.
    let mut o = opts(
        &g,
        &g.join("tiny_seed7_samatcher_msd.ckpt"),
        &g.join("tiny_seed7_samatcher_msd.ckpt"),
    );
    o.config = Some(config_file("tiny"));
    let e = convert(&o).unwrap_err().to_string();
    assert!(e.contains("would destroy that input"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn forbidden_globals_are_errors_naming_them() {
    let g = golden_dir();
    let dir = tmpdir("forbidden");
    let golden = golden_weights(&golden_file("tiny_flash_seed7"));
    let out = dir.join("m.safetensors");
    for stack_global in [false, true] {
        // os.system(...) as the value of a tensor the forward needs.
        let mut call = Pk::fragment(stack_global);
        call.os_system(stack_global);
        let raw = call.b.clone();
        let ck = synth_checkpoint(
            &golden,
            &Layout::default(),
            &[("sparse_lemb.weight", raw.clone())],
            &[],
        );
        let p = dir.join("evil.ckpt");
        std::fs::write(&p, ck).unwrap();
        let e = convert_err(&opts(&g, &p, &out));
        assert!(
            e.contains("os.system") && e.contains("sparse_lemb.weight"),
            "{e}"
        );
        // ... as the whole checkpoint.
        let mut whole = Pk::new(stack_global);
        whole.os_system(stack_global);
        std::fs::write(&p, torch_zip("evil", &whole.stop(), &[])).unwrap();
        let e = convert_err(&opts(&g, &p, &out));
        assert!(e.contains("os.system"), "{e}");
        // ... under `model` (a pickled nn.Module instead of a state_dict).
        let mut wrapped = Pk::new(stack_global);
        wrapped
            .op(b'}')
            .str("model")
            .os_system(stack_global)
            .op(b's');
        std::fs::write(&p, torch_zip("evil", &wrapped.stop(), &[])).unwrap();
        let e = convert_err(&opts(&g, &p, &out));
        assert!(e.contains("os.system") && e.contains("state_dict"), "{e}");
        // ... in an entry that is not written (a never-run module): skipped, not built.
        let ck = synth_checkpoint(&golden, &Layout::default(), &[("no_obj_ptr", raw)], &[]);
        std::fs::write(&p, ck).unwrap();
        let rep = convert(&opts(&g, &p, &out)).unwrap();
        assert!(rep
            .dropped
            .iter()
            .any(|(n, _, r)| n == "no_obj_ptr" && r.describe().contains("os.system")));
        std::fs::remove_file(&out).unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn huge_and_short_declared_sizes_are_refused_without_allocating() {
    let g = golden_dir();
    let dir = tmpdir("huge");
    let mut golden = golden_weights(&golden_file("tiny_flash_seed7"));
    let out = dir.join("m.safetensors");
    // A tensor outside the model's schema (whose shapes the converter checks first), written
    // with `--keep-all` so that its storage is validated.
    let key = "no_mem_embed";
    let src = golden
        .iter()
        .find(|(n, _, _)| n == "sam_mask_decoder.mask_tokens.weight")
        .unwrap()
        .clone();
    golden.push((key.to_string(), src.1, src.2));
    let idx = golden.len() - 1;
    let spec = |numel: u64, shape: &[u64], offset: u64| {
        let mut pk = Pk::fragment(false);
        pk.tensor(&TensorSpec {
            storage_type: "FloatStorage".into(),
            key: idx.to_string(),
            storage_numel: numel,
            offset,
            shape: shape.to_vec(),
            stride: contiguous_stride(shape),
        });
        pk.b
    };
    let real = (golden[idx].2.len() / 4) as u64;
    for (what, raw, needle) in [
        (
            "10^15 elements",
            spec(real, &[1_000_000_000_000_000], 0),
            "needs",
        ),
        (
            "10^15-element storage",
            spec(1_000_000_000_000_000, &[4, 64], 0),
            "archive entry has",
        ),
        (
            "storage longer than its entry",
            spec(real + 1, &[real + 1], 0),
            "archive entry has",
        ),
        (
            "tensor past its storage",
            spec(real, &[real], 3),
            "declares only",
        ),
        (
            "overflowing shape",
            spec(real, &[1 << 40, 1 << 40, 1 << 40], 0),
            "overflows",
        ),
    ] {
        let ck = synth_checkpoint(&golden, &Layout::default(), &[(key, raw)], &[]);
        let p = dir.join("huge.ckpt");
        std::fs::write(&p, ck).unwrap();
        let mut o = opts(&g, &p, &out);
        o.keep_all = true;
        let e = convert_err(&o);
        assert!(e.contains(needle) && e.contains(key), "{what}: {e}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn truncated_corrupt_and_foreign_files() {
    let g = golden_dir();
    let dir = tmpdir("corrupt");
    let out = dir.join("m.safetensors");
    let msd = std::fs::read(g.join("tiny_seed7_samatcher_msd.ckpt")).unwrap();
    let check = |name: &str, bytes: &[u8], needles: &[&str]| {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        let e = convert_err(&opts(&g, &p, &out));
        assert!(needles.iter().any(|n| e.contains(n)), "{name}: {e}");
        // inspect fails as cleanly
        if let Err(e) = inspect(&p) {
            assert!(!e.to_string().is_empty());
        }
    };
    check("trunc.ckpt", &msd[..msd.len() * 3 / 5], &["truncated"]);
    check(
        "trunc_tail.ckpt",
        &msd[..msd.len() - 30],
        &["truncated", "corrupt"],
    );
    check("empty.ckpt", b"", &["neither"]);
    check("text.ckpt", b"hello, I am not a checkpoint\n", &["neither"]);
    // Legacy torch.save: the pickled magic number first.
    check(
        "legacy.pt",
        b"\x80\x02\x8a\x0al\xfc\x9cF\xf9 j\xa8P\x19.\x80\x02M\xe9\x03.",
        &["legacy", "re-save"],
    );
    // A corrupt entry: a flipped byte inside a storage's data (caught by the CRC) ...
    let golden = golden_weights(&golden_file("tiny_flash_seed7"));
    let ck = synth_checkpoint(&golden, &Layout::default(), &[], &[]);
    let dense_data = &golden.iter().find(|(n, _, _)| n == "dense_lemb").unwrap().2;
    let at = ck.windows(64).position(|w| w == &dense_data[..64]).unwrap();
    let mut bad = ck.clone();
    bad[at + 100] ^= 0x40;
    check("crc.ckpt", &bad, &["corrupt", "checksum"]);
    // ... a damaged local header ...
    let mut bad = ck.clone();
    let sig = bad[..at]
        .windows(4)
        .rposition(|w| w == b"PK\x03\x04")
        .unwrap();
    bad[sig + 1] = b'X';
    check("header.ckpt", &bad, &["corrupt", "invalid", "Invalid"]);
    // ... and a damaged pickle.
    let pkl = ck.windows(2).position(|w| w == b"\x80\x02").unwrap();
    let mut bad = ck.clone();
    bad[pkl + 1] = 9;
    check("pickle.ckpt", &bad, &["corrupt", "checksum", "protocol"]);
    // A safetensors file given as a checkpoint.
    let e = convert_err(&opts(&g, &golden_file("tiny_flash_seed7"), &out));
    assert!(
        e.contains("safetensors file, not a PyTorch checkpoint"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---------------------------------------------------------------------------------------------
// CLI

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_samatcher"))
}

#[test]
fn cli_convert_and_inspect() {
    let g = golden_dir();
    let dir = tmpdir("cli");
    let out = dir.join("m.safetensors");
    let r = Command::new(bin())
        .args(["convert", "--sam2"])
        .arg(g.join("tiny_seed7_sam2.pt"))
        .arg("--samatcher")
        .arg(g.join("tiny_seed7_samatcher_raw_bf16.ckpt"))
        .arg("-o")
        .arg(&out)
        .arg("--config")
        .arg(config_file("tiny"))
        .args(["--dtype", "f16"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&r.stdout);
    assert!(
        r.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&r.stderr)
    );
    assert!(
        stdout.contains("from the SAM 2.1-HQ file: 102")
            && stdout.contains("attention variant: flash"),
        "{stdout}"
    );
    assert!(
        r.stderr.is_empty(),
        "no progress bars or noise off a terminal: {}",
        String::from_utf8_lossy(&r.stderr)
    );
    let r = Command::new(bin())
        .arg("inspect")
        .arg(&out)
        .output()
        .unwrap();
    let s = String::from_utf8_lossy(&r.stdout);
    assert!(r.status.success());
    assert!(
        s.contains("samatcher.dtype = f16")
            && s.contains("sparse_lemb.weight")
            && s.contains("F16"),
        "{s}"
    );
    let r = Command::new(bin())
        .arg("inspect")
        .arg(g.join("tiny_seed7_samatcher_msd.ckpt"))
        .output()
        .unwrap();
    let s = String::from_utf8_lossy(&r.stdout);
    assert!(r.status.success());
    assert!(
        s.contains("PyTorch zip checkpoint")
            && s.contains("epoch = 49")
            && s.contains("tag = \"best\""),
        "{s}"
    );
    assert!(
        s.contains("model_state_dict/dense_lemb")
            && s.contains("optimizer_state_dict/state/0/exp_avg"),
        "{s}"
    );
    assert!(s.contains("attention variant: flash"), "{s}");
    // Failure: non-zero exit, message on stderr, no output file.
    let r = Command::new(bin())
        .args(["convert", "--sam2"])
        .arg(g.join("tiny_seed7_sam2.pt"))
        .arg("--samatcher")
        .arg(g.join("tiny_seed7_samatcher_msd.ckpt"))
        .arg("-o")
        .arg(dir.join("x.safetensors"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(
        !r.status.success() && err.starts_with("error: ") && err.contains("config"),
        "{err}"
    );
    assert!(!dir.join("x.safetensors").exists());
    let r = Command::new(bin())
        .arg("inspect")
        .arg(dir.join("missing.pt"))
        .output()
        .unwrap();
    assert!(!r.status.success() && String::from_utf8_lossy(&r.stderr).contains("missing.pt"));
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---------------------------------------------------------------------------------------------
// Full-size inputs (manual)

/// Writes full-size (Hiera-L, ~0.9 GB each) checkpoints shaped like the official downloads into
/// `$SAMATCHER_FULL_DIR` (`sam2_full.pt`: `{'model': sd}`; `samatcher_full.ckpt`:
/// `{'model_state_dict': sd, 'epoch': 1}`, flash variant), with synthetic values, streaming
/// each storage to disk; then converts them with the official config. For measuring time and
/// peak memory of the CLI on realistic sizes:
/// `SAMATCHER_FULL_DIR=/tmp/full cargo test --test convert full_size -- --ignored --nocapture`,
/// then `/usr/bin/time -v samatcher convert --sam2 /tmp/full/sam2_full.pt --samatcher
/// /tmp/full/samatcher_full.ckpt -o /tmp/full/m.safetensors`.
#[test]
#[ignore]
fn full_size_checkpoints() {
    use std::io::Write;
    let spec = spec_dir();
    let Some(dir) = std::env::var_os("SAMATCHER_FULL_DIR").map(PathBuf::from) else {
        eprintln!("SKIPPED: set SAMATCHER_FULL_DIR");
        return;
    };
    std::fs::create_dir_all(&dir).unwrap();
    let tsv = std::fs::read_to_string(spec.join("samatcher_hiera_l_keys.tsv")).unwrap();
    let rows: Vec<(String, Vec<u64>)> = tsv
        .lines()
        .skip(1)
        .map(|l| l.split('\t').collect::<Vec<_>>())
        .filter(|c| c[5] != "cosine-only")
        .map(|c| {
            let shape = if c[1].is_empty() {
                vec![]
            } else {
                c[1].split('x').map(|d| d.parse().unwrap()).collect()
            };
            (c[0].to_string(), shape)
        })
        .collect();
    for (file, wrapper, top) in [
        ("sam2_full.pt", "model", "sam2_full"),
        ("samatcher_full.ckpt", "model_state_dict", "samatcher_full"),
    ] {
        let f = std::fs::File::create(dir.join(file)).unwrap();
        let mut zw = zip::ZipWriter::new(std::io::BufWriter::new(f));
        let opt = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .large_file(true);
        let mut entries = Vec::new();
        let mut chunk = Vec::with_capacity(4 << 20);
        for (i, (name, shape)) in rows.iter().enumerate() {
            let numel: u64 = shape.iter().product();
            zw.start_file(format!("{top}/data/{i}"), opt).unwrap();
            let mut done = 0u64;
            while done < numel {
                chunk.clear();
                let n = (numel - done).min(1 << 20);
                for k in done..done + n {
                    let bits = 0x3c00_0000u32 | ((k as u32).wrapping_mul(2654435761) >> 12);
                    chunk.extend_from_slice(&f32::from_bits(bits).to_le_bytes());
                }
                zw.write_all(&chunk).unwrap();
                done += n;
            }
            entries.push((
                name.clone(),
                Val::Tensor(TensorSpec {
                    storage_type: "FloatStorage".into(),
                    key: i.to_string(),
                    storage_numel: numel,
                    offset: 0,
                    shape: shape.clone(),
                    stride: contiguous_stride(shape),
                }),
            ));
        }
        let mut pk = Pk::new(false);
        pk.op(b'}').op(b'(').str(wrapper);
        state_dict(&mut pk, &entries);
        pk.str("epoch").int(1).op(b'u');
        zw.start_file(format!("{top}/data.pkl"), opt).unwrap();
        zw.write_all(&pk.stop()).unwrap();
        zw.start_file(format!("{top}/byteorder"), opt).unwrap();
        zw.write_all(b"little").unwrap();
        zw.finish().unwrap();
    }
    let o = ConvertOptions {
        sam2: dir.join("sam2_full.pt"),
        samatcher: dir.join("samatcher_full.ckpt"),
        output: dir.join("m.safetensors"),
        config: None,
        dtype: FloatStorage::F32,
        keep_all: false,
        progress: false,
    };
    let rep = convert(&o).unwrap();
    eprint!("{rep}");
    assert_eq!(rep.variant, AttentionVariant::Flash);
}

/// The converted tiny model reproduces the golden file's outputs, on the CPU and on the GPU.
#[test]
fn converted_model_reproduces_golden_outputs() {
    use samatcher::backend::Backend;
    use samatcher::model::{SamMatcher, WeightFile};
    let g = golden_dir();
    let dir = tmpdir("fwd");
    let out = dir.join("m.safetensors");
    convert(&opts(&g, &g.join("tiny_seed7_samatcher_msd.ckpt"), &out)).unwrap();
    let model_file = WeightFile::open(&out).unwrap();
    let golden = WeightFile::open(golden_file("tiny_flash_seed7")).unwrap();
    let get = |n: &str| golden.get(n).unwrap().unwrap();
    let (i0, i1) = (get("input.img0"), get("input.img1"));
    fn check<B: Backend>(
        be: &B,
        f: &WeightFile,
        golden: &WeightFile,
        i0: &samatcher::model::HostTensor,
        i1: &samatcher::model::HostTensor,
    ) {
        let m = SamMatcher::load(be, f, None)
            .expect("converted model loads (config from its metadata)");
        let o = m
            .forward(
                be,
                &be.upload(&i0.shape, &i0.data).unwrap(),
                &be.upload(&i1.shape, &i1.data).unwrap(),
            )
            .unwrap();
        for (n, t) in [
            ("output.masks", &o.masks),
            ("output.boxes0", &o.boxes0),
            ("output.boxes1", &o.boxes1),
        ] {
            let want = golden.get(n).unwrap().unwrap();
            let e = samatcher::numerics::max_rel_err(&be.download(t).unwrap(), &want.data);
            println!("{}: {n} {e:.2e}", be.name());
            assert!(e <= 1e-4, "{}: {n} off by {e:.2e}", be.name());
        }
    }
    check(&samatcher::cpu::Cpu::new(), &model_file, &golden, &i0, &i1);
    if let Some(gpu) = support::gpu_or_skip() {
        check(&gpu, &model_file, &golden, &i0, &i1);
    }
}

/// The total output is capped (a 4-byte storage viewed as a zero-stride
/// 8192×8192 tensor, kept by `--keep-all`, is refused instead of writing 256 MB), and a NaN
/// weight converts with a warning.
#[test]
fn total_output_is_capped_and_nan_weights_warn() {
    let g = golden_dir();
    let dir = tmpdir("cap");
    let golden = golden_weights(&golden_file("tiny_flash_seed7"));
    let mut bomb = golden.clone();
    let n = bomb.len();
    bomb.push((
        "extra.broadcast".into(),
        vec![1],
        1f32.to_le_bytes().to_vec(),
    ));
    let mut frag = Pk::fragment(false);
    frag.tensor(&TensorSpec {
        storage_type: "FloatStorage".into(),
        key: n.to_string(),
        storage_numel: 1,
        offset: 0,
        shape: vec![8192, 8192],
        stride: vec![0, 0],
    });
    let ck = dir.join("bomb.ckpt");
    let ckpt = synth_checkpoint(
        &bomb,
        &Layout::default(),
        &[("extra.broadcast", frag.b)],
        &[],
    );
    std::fs::write(&ck, ckpt).unwrap();
    let out = dir.join("o.safetensors");
    let mut o = opts(&g, &ck, &out);
    o.keep_all = true;
    let e = convert(&o).unwrap_err().to_string();
    assert!(e.contains("refusing") && e.contains("--keep-all"), "{e}");
    assert!(!out.exists());
    let mut nan = golden.clone();
    let i = nan
        .iter()
        .position(|(k, _, _)| k.starts_with("sam_mask_decoder."))
        .unwrap();
    nan[i].2[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let ck = dir.join("nan.ckpt");
    std::fs::write(&ck, synth_checkpoint(&nan, &Layout::default(), &[], &[])).unwrap();
    let mut o = opts(&g, &ck, &out);
    o.keep_all = true;
    let rep = convert(&o).unwrap();
    assert!(
        rep.warnings
            .iter()
            .any(|w| w.contains("NaN") && w.contains(&nan[i].0)),
        "{:?}",
        rep.warnings
    );
    std::fs::remove_dir_all(&dir).ok();
}
