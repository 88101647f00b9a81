//! The image-pair pipeline end to end on the golden tiny model and real images
//! (`tests/data/golden`, `tests/data/slambook_rgbd`): GPU vs CPU backend, the backend
//! post-processing vs the CPU reference of `guide::region`, the `covis` CLI (single pair, batch
//! with bad pairs, resume), and its output read back by the `--masks` region source.
//! Missing data is a failure. No GPU adapter: fail under `CI`, skip loudly otherwise.

use samatcher::backend::Backend;
use samatcher::decode::decode_file;
use samatcher::gpu::Gpu;
use samatcher::guide::image::{load_rgb, Grid};
use samatcher::guide::region::{raw_to_region, RawCovis};
use samatcher::model::Config;
use samatcher::pipeline::engine::{Covis, CovisOpts, Engine, Model};
use samatcher::source::read_region_dir;
use std::path::{Path, PathBuf};
use std::process::Command;

mod support;

fn data() -> (PathBuf, PathBuf, PathBuf) {
    (
        support::golden_file("tiny_flash_seed7"),
        support::config_file("tiny"),
        support::test_data("slambook_rgbd/color"),
    )
}

fn gpu() -> Option<Gpu> {
    match Gpu::from_env() {
        Ok(g) => Some(g),
        Err(e) => {
            if std::env::var_os("CI").is_some() {
                panic!("CI is set but no GPU adapter could be opened: {e}");
            }
            eprintln!("\n*** SKIPPING GPU pipeline test: {e} ***\n");
            None
        }
    }
}

fn rel(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let m = b
        .iter()
        .fold(0f64, |m, &v| m.max((v as f64).abs()))
        .max(1e-30);
    a.iter()
        .zip(b)
        .fold(0f64, |d, (&x, &y)| d.max((x as f64 - y as f64).abs()))
        / m
}

fn run<B: Backend>(e: &Engine<B>, m: &Model<B>, c: &Path, o: &CovisOpts) -> Covis {
    e.run_paths(m, &c.join("1.png"), &c.join("3.png"), o)
        .expect("pipeline run")
        .0
}

/// The backend post-processing equals the CPU reference (`raw_to_region`) on the same logits.
fn check_post_against_reference(c: &Covis) {
    let v = &c.post.views;
    let raw = RawCovis {
        logits: [v[0].logits.clone(), v[1].logits.clone()],
        boxes: [v[0].box_input, v[1].box_input],
    };
    let r = raw_to_region(&raw, &[v[0].meta, v[1].meta]).unwrap();
    for i in 0..2 {
        assert_eq!((v[i].soft.w, v[i].soft.h), (640, 480));
        let e = rel(&v[i].soft.data, &r.soft[i].data);
        assert!(e < 1e-5, "view {i}: post-processing vs reference {e:.2e}");
        assert_eq!(v[i].model_box, r.boxes[i]);
        // refined box ⊆ model box, and the reported mask box is the tight box of P > 0.3
        let (m, f) = (v[i].model_box, v[i].refined_box);
        assert!(f.x0 >= m.x0 && f.y0 >= m.y0 && f.x1 <= m.x1 && f.y1 <= m.y1);
        assert_eq!(
            v[i].mask_box,
            samatcher::guide::region::box_from_mask(&r.soft[i], 0.3)
        );
    }
}

#[test]
fn golden_model_on_real_images_gpu_vs_cpu() {
    let (model, cfg, color) = data();
    let cfg = Config::from_json_file(&cfg).unwrap();
    let o = CovisOpts::default();
    let ce = Engine::cpu();
    let cm = ce.load_model(&model, Some(cfg.clone())).unwrap();
    let c = run(&ce, &cm, &color, &o);
    // 640×480 → content 256×192 on the 256² canvas; logits 64×64
    assert_eq!(
        (
            c.post.views[0].meta.content_w,
            c.post.views[0].meta.content_h
        ),
        (256, 192)
    );
    assert_eq!(
        (c.post.views[0].logits.w, c.post.views[0].logits.h),
        (64, 64)
    );
    check_post_against_reference(&c);
    assert!(c.post.views.iter().all(|v| v.scores.stability.is_finite()
        && v.scores.iou_pred.iter().all(|x| (0.0..=1.0).contains(x))
        && v.scores.object_score.is_some()));
    // BGR and stride 16 change the input, hence the output
    let cb = run(
        &ce,
        &cm,
        &color,
        &CovisOpts {
            bgr: true,
            stride: 16,
            ..Default::default()
        },
    );
    assert!(rel(&cb.post.views[0].logits.data, &c.post.views[0].logits.data) > 1e-4);
    let Some(g) = gpu() else { return };
    let ge = Engine::new(g);
    let gm = ge.load_model(&model, Some(cfg)).unwrap();
    let gc = run(&ge, &gm, &color, &o);
    check_post_against_reference(&gc);
    for v in 0..2 {
        let (a, b) = (&gc.post.views[v], &c.post.views[v]);
        let e = rel(&a.logits.data, &b.logits.data);
        assert!(e < 1e-4, "view {v}: GPU vs CPU logits {e:.2e}");
        let e = rel(&a.soft.data, &b.soft.data);
        assert!(e < 1e-4, "view {v}: GPU vs CPU soft mask {e:.2e}");
        let e = rel(&a.box_input, &b.box_input);
        assert!(e < 1e-4, "view {v}: GPU vs CPU box {e:.2e}");
        assert_eq!(a.scores.mask_token, b.scores.mask_token);
        assert!((a.scores.stability - b.scores.stability).abs() < 1e-3);
    }
    assert_eq!(gc.post.degenerate, c.post.degenerate);
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_samatcher"))
}

#[test]
fn covis_cli_single_and_batch() {
    let (model, cfg, color) = data();
    let tmp = std::env::temp_dir().join(format!("samatcher-covis-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    // single pair, CPU backend, with --raw
    let pair = tmp.join("single").join("1-3");
    let out = bin()
        .args(["covis", "--cpu", "--raw", "--model"])
        .arg(&model)
        .arg("--config")
        .arg(&cfg)
        .arg(color.join("1.png"))
        .arg(color.join("3.png"))
        .arg("-o")
        .arg(&pair)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "mask0.png",
        "mask1.png",
        "overlay.png",
        "result.json",
        "raw.safetensors",
    ] {
        assert!(pair.join(f).is_file(), "{f} missing");
    }
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(pair.join("result.json")).unwrap()).unwrap();
    assert_eq!(js["backend"], "cpu");
    assert_eq!(js["model"]["sha256"].as_str().unwrap().len(), 64);
    assert_eq!(js["views"][1]["width"], 640);
    assert!(js["timings_ms"]["forward_ms"].as_f64().unwrap() > 0.0);
    let ov = image::open(pair.join("overlay.png")).unwrap();
    assert_eq!((ov.width(), ov.height()), (1280, 480));
    // the `--masks` region source reads it back: 8-bit masks, model boxes
    let (i0, i1) = (
        load_rgb(&color.join("1.png")).unwrap(),
        load_rgb(&color.join("3.png")).unwrap(),
    );
    let back = read_region_dir(&pair, &i0, &i1).unwrap();
    let raw = samatcher::model::WeightFile::open(pair.join("raw.safetensors")).unwrap();
    let m = raw.get("output.masks").unwrap().unwrap();
    assert_eq!(m.shape, vec![1, 2, 64, 64]);
    let soft0 = raw.get("orig.mask0").unwrap().unwrap();
    assert_eq!(soft0.shape, vec![480, 640]);
    let g = Grid::from_vec(640, 480, soft0.data).unwrap();
    let d = g
        .data
        .iter()
        .zip(&back.soft[0].data)
        .fold(0f32, |d, (a, b)| d.max((a - b).abs()));
    assert!(d <= 0.5 / 255.0 + 1e-6, "8-bit mask round trip {d}");
    let b0: Vec<f32> = js["bbox0"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    assert_eq!(back.boxes[0].to_array().to_vec(), b0);

    // batch: two good pairs, a missing file, a corrupt file, a short line
    let root = tmp.join("imgs");
    std::fs::create_dir_all(root.join("s")).unwrap();
    for i in [1, 2, 3] {
        std::fs::copy(
            color.join(format!("{i}.png")),
            root.join(format!("s/{i}.png")),
        )
        .unwrap();
    }
    std::fs::write(root.join("s/bad.png"), b"\x89PNG\r\n\x1a\nbroken").unwrap();
    let pf = tmp.join("pairs.txt");
    std::fs::write(
        &pf,
        "s/1.png s/2.png 1 2 3\ns/2.png s/3.png\ns/1.png s/missing.png\ns/bad.png s/3.png\nlonely\n",
    )
    .unwrap();
    let out_dir = tmp.join("batch");
    let batch = |extra: &[&str]| {
        bin()
            .args(["covis", "--cpu", "--model"])
            .arg(&model)
            .arg("--config")
            .arg(&cfg)
            .arg("--pairs")
            .arg(&pf)
            .arg("--images")
            .arg(&root)
            .arg("-o")
            .arg(&out_dir)
            .args(extra)
            .output()
            .unwrap()
    };
    let key = samatcher::pipeline::batch::pair_key;
    let (k12, k23) = (key("s/1.png", "s/2.png"), key("s/2.png", "s/3.png"));
    // shard 1/2: only index 1 (2-3) and 3 (bad-3) and the short line's report
    let o = batch(&["--shard", "1/2"]);
    assert!(!o.status.success());
    assert!(out_dir.join(&k23).join("result.json").is_file());
    assert!(!out_dir.join(&k12).exists());
    let o = batch(&[]);
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{text}");
    assert!(
        text.contains("missing.png") && text.contains("bad.png") && text.contains("line 5"),
        "{text}"
    );
    assert!(
        text.contains("1 done now, 1 already done, 3 failed"),
        "{text}"
    );
    assert!(out_dir.join(&k12).join("mask1.png").is_file());
    // nothing half-written: only complete pair folders, the failure logs (whole run and
    // shard) and the hidden lock files
    let names: Vec<String> = std::fs::read_dir(&out_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| !n.starts_with(".samatcher-batch"))
        .collect();
    let mut sorted = names.clone();
    sorted.sort();
    let mut want = vec![
        k12,
        k23,
        "covis-failures-1-of-2.txt".to_string(),
        "covis-failures.txt".to_string(),
    ];
    want.sort();
    assert_eq!(sorted, want, "{names:?}");
    std::fs::remove_dir_all(&tmp).ok();
}

#[test]
fn decode_matches_the_eval_loader_on_real_png() {
    let (_, _, color) = data();
    let d = decode_file(&color.join("2.png")).unwrap();
    let img = load_rgb(&color.join("2.png")).unwrap();
    let back = samatcher::source::model::image_to_rgb8(&img).unwrap();
    assert_eq!(d.rgb, back);
    assert_eq!(d.info.exif_orientation, 1);
}

/// A lost device (`wgpu::Device::destroy`) surfaces as a typed error, and a new `Engine` opens and
/// runs afterwards in the same process.
#[test]
fn lost_device_is_a_typed_error_and_a_new_engine_runs() {
    if gpu().is_none() {
        return;
    }
    let (model, cfg, color) = data();
    let cfg = Config::from_json_file(&cfg).unwrap();
    let o = CovisOpts::default();
    let choice = samatcher::gpu::AdapterChoice::from_env().unwrap();
    let e = Engine::gpu(&choice).unwrap();
    let m = e.load_model(&model, Some(cfg.clone())).unwrap();
    let before = run(&e, &m, &color, &o);
    e.be.device().destroy();
    match e.run_paths(&m, &color.join("1.png"), &color.join("3.png"), &o) {
        Err(samatcher::Error::DeviceLost(msg)) => eprintln!("after destroy: device lost: {msg}"),
        Err(other) => panic!("expected Error::DeviceLost, got {other:?}"),
        Ok(_) => panic!("a destroyed device produced a result"),
    }
    assert!(matches!(
        e.load_model(&model, Some(cfg.clone())),
        Err(samatcher::Error::DeviceLost(_))
    ));
    drop(m);
    drop(e);
    let e2 = Engine::gpu(&choice).expect("a new engine after a lost device");
    let m2 = e2.load_model(&model, Some(cfg)).unwrap();
    let after = run(&e2, &m2, &color, &o);
    for v in 0..2 {
        assert_eq!(
            after.post.views[v].soft.data,
            before.post.views[v].soft.data
        );
    }
}
