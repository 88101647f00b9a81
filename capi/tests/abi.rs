//! The C ABI called from Rust: `samatcher_forward` equals `samatcher forward` bit for bit and
//! the golden outputs at 1e-4, `samatcher_covis_rgb8` equals `samatcher covis` (masks byte for
//! byte, boxes and scores as result.json), bad arguments give codes and messages, the last
//! error is per thread, a panic never crosses the boundary, one model serves several threads.

mod common;

use samatcher::numerics::max_rel_err as max_rel;
use samatcher_capi::samatcher_status::*;
use samatcher_capi::*;
use std::ffi::{CStr, CString};
use std::ptr::{null, null_mut};

fn last() -> String {
    unsafe { CStr::from_ptr(samatcher_last_error()) }
        .to_str()
        .unwrap()
        .to_string()
}

fn open(path: &std::path::Path, device: &str) -> *mut samatcher_model {
    open_in(path, device, None)
}

/// samatcher_open_with in `precision` (None: NULL).
fn open_in(path: &std::path::Path, device: &str, precision: Option<&str>) -> *mut samatcher_model {
    let p = CString::new(path.to_str().unwrap()).unwrap();
    let d = CString::new(device).unwrap();
    let pr = precision.map(|s| CString::new(s).unwrap());
    let prp = pr.as_ref().map_or(null(), |c| c.as_ptr());
    let mut m = null_mut();
    let rc = unsafe { samatcher_open_with(p.as_ptr(), null(), d.as_ptr(), prp, &mut m) };
    assert_eq!(
        rc,
        SAMATCHER_OK as i32,
        "open {device} {precision:?}: {}",
        last()
    );
    assert!(!m.is_null());
    m
}

fn precision_of(m: *const samatcher_model) -> String {
    unsafe { CStr::from_ptr(samatcher_model_precision(m)) }
        .to_str()
        .unwrap()
        .to_string()
}

fn read_st(p: &std::path::Path) -> std::collections::HashMap<String, (Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .filter(|(_, t)| t.dtype() == safetensors::Dtype::F32)
        .map(|(n, t)| {
            let v = t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (n, (t.shape().to_vec(), v))
        })
        .collect()
}

/// forward through the C ABI on one device vs `samatcher forward` (same device) and the golden.
fn forward_parity(device: &str, cli_flag: Option<&str>) {
    forward_parity_in(device, None, &Vec::from_iter(cli_flag), 1e-4);
}

/// forward_parity in `precision` (None: the NULL default), against the golden at `tol`
/// (max|diff|/max|ref|) and bit for bit against `samatcher forward` with `cli_flags`.
fn forward_parity_in(device: &str, precision: Option<&str>, cli_flags: &[&str], tol: f64) {
    let model = common::golden_model();
    let g = read_st(&model);
    let (shape, img0) = g["input.img0"].clone();
    let (_, img1) = g["input.img1"].clone();
    let (b, s) = (shape[0], shape[2]);
    let m = open_in(&model, device, precision);
    assert_eq!(precision_of(m), precision.unwrap_or("f32"));
    assert_eq!(unsafe { samatcher_model_image_size(m) } as usize, s);
    // Outputs poisoned first: every value must be written.
    let mut masks = vec![f32::NAN; b * 2 * (s / 4) * (s / 4)];
    let mut b0 = vec![f32::NAN; b * 4];
    let mut b1 = vec![f32::NAN; b * 4];
    let rc = unsafe {
        samatcher_forward(
            m,
            img0.as_ptr(),
            img1.as_ptr(),
            b as u32,
            s as u32,
            masks.as_mut_ptr(),
            b0.as_mut_ptr(),
            b1.as_mut_ptr(),
        )
    };
    assert_eq!(rc, 0, "{}", last());
    for (n, got) in [
        ("output.masks", &masks),
        ("output.boxes0", &b0),
        ("output.boxes1", &b1),
    ] {
        let e = max_rel(got, &g[n].1);
        println!("{device} {precision:?}: {n} vs golden: max rel {e:.2e} (bound {tol:.0e})");
        assert!(
            e <= tol,
            "{device} {precision:?}: {n} differs from the golden output: {e:.2e}"
        );
    }
    // The command line on the same inputs: identical bits.
    let d = common::tmp(&format!(
        "fwd-{}-{}",
        device.replace(':', "_"),
        precision.unwrap_or("null")
    ));
    let inputs = d.join("in.safetensors");
    let bytes = samatcher::pipeline::output::f32_safetensors(
        &[
            ("input.img0".into(), shape.clone(), img0.clone()),
            ("input.img1".into(), shape.clone(), img1.clone()),
        ],
        None,
    )
    .unwrap();
    std::fs::write(&inputs, bytes).unwrap();
    let out = d.join("out.safetensors");
    let mut args = vec![
        "forward",
        "--model",
        model.to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ];
    args.extend(cli_flags);
    common::cli(&args);
    let c = read_st(&out);
    assert_eq!(c["output.masks"].0, vec![b, 2, s / 4, s / 4]);
    assert_eq!(
        c["output.masks"].1, masks,
        "{device}: masks differ from samatcher forward"
    );
    assert_eq!(c["output.boxes0"].1, b0);
    assert_eq!(c["output.boxes1"].1, b1);
    unsafe { samatcher_close(m) };
}

#[test]
fn forward_equals_cli_and_golden_cpu() {
    forward_parity("cpu", Some("--cpu"));
}

#[test]
fn forward_equals_cli_and_golden_gpu() {
    if common::gpu_available("forward_equals_cli_and_golden_gpu") {
        forward_parity("gpu", Some("--gpu"));
    }
}

/// Precision f16 through samatcher_open_with: the GPU forward in f16 (f16 weights) is within the
/// issue's 1e-2 of the official fp32 golden and bit-equal to `samatcher forward --precision
/// f16`; "f32" is the default's exact path.
#[test]
fn forward_in_f16_precision_gpu() {
    if common::gpu_available("forward_in_f16_precision_gpu") {
        forward_parity_in("gpu", Some("f32"), &["--gpu", "--precision", "f32"], 1e-4);
        forward_parity_in("gpu", Some("f16"), &["--gpu", "--precision", "f16"], 1e-2);
    }
}

/// Precision bf16 through samatcher_open_with on the CPU backend: bit-equal to
/// `samatcher forward --cpu --precision bf16`, within the bf16 golden bound (1.25× the
/// official bf16-autocast error, `tests/golden.rs`).
#[test]
fn forward_in_bf16_precision_cpu() {
    forward_parity_in(
        "cpu",
        Some("bf16"),
        &["--cpu", "--precision", "bf16"],
        2.7e-2,
    );
}

#[test]
fn precision_strings_are_checked() {
    let cs = |s: &str| CString::new(s).unwrap();
    let model = common::golden_model();
    let mp = cs(model.to_str().unwrap());
    let dev = cs("cpu");
    let mut m = 1 as *mut samatcher_model;
    // An unknown precision string: an argument error naming it and the valid ones.
    let bad = cs("f8");
    assert_eq!(
        unsafe { samatcher_open_with(mp.as_ptr(), null(), dev.as_ptr(), bad.as_ptr(), &mut m) },
        SAMATCHER_ERR_ARGUMENT as i32
    );
    assert!(m.is_null(), "*out is NULL after an error");
    assert!(
        last().contains("`f8`") && last().contains("f32, f16"),
        "{}",
        last()
    );
    // f16 on the CPU backend: refused with the engine's message.
    let f16 = cs("f16");
    assert_eq!(
        unsafe { samatcher_open_with(mp.as_ptr(), null(), dev.as_ptr(), f16.as_ptr(), &mut m) },
        SAMATCHER_ERR_MODEL as i32
    );
    assert!(last().contains("CPU reference runs f32"), "{}", last());
    // bf16 on the GPU path: refused before any adapter is opened.
    let (bf16, gpu) = (cs("bf16"), cs("gpu"));
    assert_eq!(
        unsafe { samatcher_open_with(mp.as_ptr(), null(), gpu.as_ptr(), bf16.as_ptr(), &mut m) },
        SAMATCHER_ERR_MODEL as i32
    );
    assert!(
        last().contains("bf16 runs on the CPU backend only"),
        "{}",
        last()
    );
    // "F32" (any case) and NULL both open in f32; NULL model → NULL precision.
    let m = open_in(&model, "cpu", Some("F32"));
    assert_eq!(precision_of(m), "f32");
    unsafe { samatcher_close(m) };
    assert!(unsafe { samatcher_model_precision(null()) }.is_null());
}

fn png_gray(p: &std::path::Path) -> (u32, u32, Vec<u8>) {
    let img = image::open(p).unwrap().into_luma8();
    (img.width(), img.height(), img.into_raw())
}

fn covis_parity(device: &str, cli_flag: Option<&str>) {
    let model = common::golden_model();
    let root = common::root().join("examples/images");
    let (p0, p1) = (root.join("slambook_1.png"), root.join("slambook_3.png"));
    let m = open(&model, device);
    let load = |p: &std::path::Path| {
        let c = CString::new(p.to_str().unwrap()).unwrap();
        let mut img = samatcher_image {
            data: null_mut(),
            width: 0,
            height: 0,
        };
        assert_eq!(
            unsafe { samatcher_load_rgb8(c.as_ptr(), &mut img) },
            0,
            "{}",
            last()
        );
        img
    };
    let (mut i0, mut i1) = (load(&p0), load(&p1));
    let mut opt = samatcher_covis_options { stride: 0, bgr: 7 };
    unsafe { samatcher_covis_options_init(&mut opt) };
    assert_eq!((opt.stride, opt.bgr), (1, 0));
    let mut r: samatcher_covis_result = unsafe { std::mem::zeroed() };
    let rc = unsafe {
        samatcher_covis_rgb8(
            m, i0.data, i0.width, i0.height, i1.data, i1.width, i1.height, &opt, &mut r,
        )
    };
    assert_eq!(rc, 0, "{}", last());
    unsafe {
        samatcher_image_free(&mut i0);
        samatcher_image_free(&mut i1);
    }
    assert!(i0.data.is_null() && i1.data.is_null());
    let d = common::tmp(&format!("covis-{}", device.replace(':', "_")));
    let mut args = vec![
        "covis",
        "--model",
        model.to_str().unwrap(),
        p0.to_str().unwrap(),
        p1.to_str().unwrap(),
        "-o",
        d.to_str().unwrap(),
    ];
    args.extend(cli_flag);
    common::cli(&args);
    let js: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("result.json")).unwrap()).unwrap();
    for v in 0..2 {
        let view = &r.views[v];
        let mask = unsafe {
            std::slice::from_raw_parts(view.mask, view.width as usize * view.height as usize)
        };
        let (w, h, png) = png_gray(&d.join(format!("mask{v}.png")));
        assert_eq!((view.width, view.height), (w, h));
        assert!(
            mask == png.as_slice(),
            "{device}: mask{v} differs from samatcher covis"
        );
        let arr = |k: &str| -> Vec<f32> {
            js[k]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect()
        };
        assert_eq!(view.model_box.to_vec(), arr(&format!("bbox{v}")));
        assert_eq!(view.refined_box.to_vec(), arr(&format!("refined_bbox{v}")));
        let jv = &js["views"][v];
        let s = &jv["scores"];
        assert_eq!(
            view.iou_selected,
            s["iou_selected"].as_f64().unwrap() as f32
        );
        assert_eq!(view.mask_token as u64, s["mask_token"].as_u64().unwrap());
        assert_eq!(view.stability, s["stability"].as_f64().unwrap() as f32);
        println!(
            "{device}: view {v} {}x{} box {:?} refined {:?}: equal to samatcher covis",
            view.width, view.height, view.model_box, view.refined_box
        );
    }
    assert_eq!(r.degenerate != 0, js["degenerate"].as_bool().unwrap());
    unsafe {
        samatcher_covis_result_free(&mut r);
        samatcher_covis_result_free(&mut r); // second call: no-op
        samatcher_close(m);
    }
    assert!(r.views[0].mask.is_null());
}

#[test]
fn covis_equals_cli_cpu() {
    covis_parity("cpu", Some("--cpu"));
}

#[test]
fn covis_equals_cli_gpu() {
    if common::gpu_available("covis_equals_cli_gpu") {
        covis_parity("gpu", Some("--gpu"));
    }
}

#[test]
fn bad_arguments_give_codes_and_messages() {
    let cs = |s: &str| CString::new(s).unwrap();
    let mut m = null_mut();
    let dev = cs("cpu");
    // NULL pointers.
    assert_eq!(
        unsafe { samatcher_open(null(), null(), dev.as_ptr(), &mut m) },
        SAMATCHER_ERR_ARGUMENT as i32
    );
    assert!(last().contains("model_path is NULL"), "{}", last());
    assert_eq!(
        unsafe { samatcher_open(dev.as_ptr(), null(), dev.as_ptr(), null_mut()) },
        SAMATCHER_ERR_ARGUMENT as i32
    );
    // A missing file.
    let missing = cs("/nonexistent/model.safetensors");
    m = 1 as *mut samatcher_model;
    assert_eq!(
        unsafe { samatcher_open(missing.as_ptr(), null(), dev.as_ptr(), &mut m) },
        SAMATCHER_ERR_NOT_FOUND as i32
    );
    assert!(m.is_null(), "*out is NULL after an error");
    assert!(
        last().contains("/nonexistent/model.safetensors"),
        "{}",
        last()
    );
    // A bad device string and a bad config.
    let model = common::golden_model();
    let mp = cs(model.to_str().unwrap());
    let bad = cs("cuda:0");
    assert_eq!(
        unsafe { samatcher_open(mp.as_ptr(), null(), bad.as_ptr(), &mut m) },
        SAMATCHER_ERR_ARGUMENT as i32
    );
    assert!(
        last().contains("cuda:0") && last().contains("\"auto\""),
        "{}",
        last()
    );
    let cfg = cs("{ not json");
    assert_eq!(
        unsafe { samatcher_open(mp.as_ptr(), cfg.as_ptr(), dev.as_ptr(), &mut m) },
        SAMATCHER_ERR_MODEL as i32
    );
    assert!(last().contains("config"), "{}", last());
    // Success clears the message.
    let m = open(&model, "cpu");
    assert_eq!(last(), "");
    // forward: wrong size, zero batch, NULL outputs, NaN input; outputs untouched on error.
    let s = unsafe { samatcher_model_image_size(m) } as usize;
    let img = vec![0.5f32; 3 * s * s];
    let mut masks = vec![-7.0f32; 2 * (s / 4) * (s / 4)];
    let (mut b0, mut b1) = (vec![-7.0f32; 4], vec![-7.0f32; 4]);
    let f = |i0: &[f32], b: u32, sz: u32, mo: *mut f32, b0: *mut f32, b1: *mut f32| unsafe {
        samatcher_forward(m, i0.as_ptr(), img.as_ptr(), b, sz, mo, b0, b1)
    };
    let (mp_, b0p, b1p) = (masks.as_mut_ptr(), b0.as_mut_ptr(), b1.as_mut_ptr());
    assert_eq!(
        f(&img, 1, s as u32 + 1, mp_, b0p, b1p),
        SAMATCHER_ERR_INPUT as i32
    );
    assert!(last().contains("image size"), "{}", last());
    assert_eq!(
        f(&img, 0, s as u32, mp_, b0p, b1p),
        SAMATCHER_ERR_INPUT as i32
    );
    assert_eq!(
        f(&img, 1, s as u32, null_mut(), b0p, b1p),
        SAMATCHER_ERR_ARGUMENT as i32
    );
    assert!(last().contains("masks_out is NULL"), "{}", last());
    let mut nan = img.clone();
    nan[17] = f32::NAN;
    assert_eq!(
        f(&nan, 1, s as u32, mp_, b0p, b1p),
        SAMATCHER_ERR_INPUT as i32
    );
    assert!(last().contains("input.img0"), "{}", last());
    assert!(masks.iter().all(|&v| v == -7.0) && b0 == [-7.0; 4] && b1 == [-7.0; 4]);
    // covis: empty image, NULL pixels, bad options, a bad stride from the engine.
    let px = vec![128u8; 3 * 20 * 10];
    let mut r: samatcher_covis_result = unsafe { std::mem::zeroed() };
    let c = |w0: u32,
             p0: *const u8,
             o: *const samatcher_covis_options,
             r: &mut samatcher_covis_result| unsafe {
        samatcher_covis_rgb8(m, p0, w0, 10, px.as_ptr(), 20, 10, o, r)
    };
    assert_eq!(
        c(0, px.as_ptr(), null(), &mut r),
        SAMATCHER_ERR_INPUT as i32
    );
    assert!(last().contains("image 0 is 0×10"), "{}", last());
    assert_eq!(c(20, null(), null(), &mut r), SAMATCHER_ERR_ARGUMENT as i32);
    let o = samatcher_covis_options { stride: 1, bgr: 2 };
    assert_eq!(
        c(20, px.as_ptr(), &o, &mut r),
        SAMATCHER_ERR_ARGUMENT as i32
    );
    let o = samatcher_covis_options { stride: 3, bgr: 0 };
    let rc = c(20, px.as_ptr(), &o, &mut r);
    assert_ne!(rc, 0, "stride 3 is refused");
    assert!(last().contains("stride"), "{}", last());
    assert!(r.views[0].mask.is_null(), "result zeroed on error");
    // A small image works (NULL options = defaults), then is freed.
    assert_eq!(c(20, px.as_ptr(), null(), &mut r), 0, "{}", last());
    assert_eq!((r.views[0].width, r.views[0].height), (20, 10));
    unsafe { samatcher_covis_result_free(&mut r) };
    // Image loader errors.
    let mut im = samatcher_image {
        data: null_mut(),
        width: 0,
        height: 0,
    };
    let nf = cs("/nonexistent.png");
    assert_eq!(
        unsafe { samatcher_load_rgb8(nf.as_ptr(), &mut im) },
        SAMATCHER_ERR_NOT_FOUND as i32
    );
    let notimg = cs(model.to_str().unwrap());
    assert_eq!(
        unsafe { samatcher_load_rgb8(notimg.as_ptr(), &mut im) },
        SAMATCHER_ERR_IMAGE as i32
    );
    assert!(im.data.is_null());
    // NULL handles are harmless.
    unsafe {
        samatcher_close(null_mut());
        samatcher_covis_result_free(null_mut());
        samatcher_image_free(null_mut());
        assert_eq!(samatcher_model_image_size(null()), 0);
        assert!(samatcher_model_backend(null()).is_null());
        assert_eq!(
            CStr::from_ptr(samatcher_model_backend(m)).to_str().unwrap(),
            "cpu"
        );
        assert_eq!(
            CStr::from_ptr(samatcher_version()).to_str().unwrap(),
            env!("CARGO_PKG_VERSION")
        );
        samatcher_close(m);
    }
}

#[test]
fn last_error_is_per_thread_and_panics_are_caught() {
    let cs = CString::new("/nonexistent/a.safetensors").unwrap();
    let dev = CString::new("cpu").unwrap();
    let mut m = null_mut();
    unsafe { samatcher_open(cs.as_ptr(), null(), dev.as_ptr(), &mut m) };
    let mine = last();
    assert!(mine.contains("/nonexistent/a.safetensors"));
    let other = std::thread::spawn(|| {
        let before = last();
        assert_eq!(panic_through_guard_for_tests(), SAMATCHER_ERR_PANIC as i32);
        (before, last())
    })
    .join()
    .unwrap();
    assert_eq!(other.0, "", "a fresh thread has no error");
    assert!(other.1.contains("deliberate test panic"), "{}", other.1);
    assert_eq!(last(), mine, "another thread's error does not leak here");
}

#[test]
fn one_model_serves_threads() {
    let model = common::golden_model();
    let m = open(&model, "cpu") as usize;
    let s = unsafe { samatcher_model_image_size(m as *mut samatcher_model) } as usize;
    let run = move |seed: u32| {
        let img: Vec<f32> = (0..3 * s * s)
            .map(|i| {
                ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 1000) as f32 / 1000.0
            })
            .collect();
        let mut masks = vec![0f32; 2 * (s / 4) * (s / 4)];
        let (mut b0, mut b1) = ([0f32; 4], [0f32; 4]);
        let rc = unsafe {
            samatcher_forward(
                m as *mut samatcher_model,
                img.as_ptr(),
                img.as_ptr(),
                1,
                s as u32,
                masks.as_mut_ptr(),
                b0.as_mut_ptr(),
                b1.as_mut_ptr(),
            )
        };
        assert_eq!(rc, 0, "{}", last());
        (masks, b0, b1)
    };
    let serial: Vec<_> = (0..3).map(run).collect();
    let threads: Vec<_> = (0..3).map(|i| std::thread::spawn(move || run(i))).collect();
    for (i, t) in threads.into_iter().enumerate() {
        assert!(
            t.join().unwrap() == serial[i],
            "thread {i} differs from the serial run"
        );
    }
    unsafe { samatcher_close(m as *mut samatcher_model) };
}

/// A batch or an image beyond the pixel limit (the image decoder's, named in the message) is
/// SAMATCHER_ERR_INPUT before anything is read or allocated: the buffers passed here are far
/// smaller than the sizes claimed, and the copies those sizes ask for would not fit in memory
/// (an abort of the host process before the limits).
#[test]
fn huge_batches_and_images_are_refused_before_any_allocation() {
    use samatcher::decode::MAX_PIXELS;
    let lim = format!("limit of {MAX_PIXELS} pixels");
    let model = common::golden_model();
    let m = open(&model, "cpu");
    let s = unsafe { samatcher_model_image_size(m) };
    let img = [0.5f32; 16];
    let (mut masks, mut b0, mut b1) = ([-7.0f32; 16], [-7.0f32; 4], [-7.0f32; 4]);
    let over = (MAX_PIXELS / (s as u64 * s as u64) + 1) as u32;
    for batch in [u32::MAX, 1 << 20, over] {
        let rc = unsafe {
            samatcher_forward(
                m,
                img.as_ptr(),
                img.as_ptr(),
                batch,
                s,
                masks.as_mut_ptr(),
                b0.as_mut_ptr(),
                b1.as_mut_ptr(),
            )
        };
        assert_eq!(rc, SAMATCHER_ERR_INPUT as i32, "batch {batch}: {}", last());
        let e = last();
        assert!(
            e.contains(&format!("batch {batch} ")) && e.contains(&lim),
            "{e}"
        );
        assert!(e.contains(&format!("at most {} pairs", over - 1)), "{e}");
    }
    assert!(masks.iter().all(|&v| v == -7.0) && b0 == [-7.0; 4] && b1 == [-7.0; 4]);
    let px = [7u8; 48];
    let side = (MAX_PIXELS as f64).sqrt() as u32;
    let mut r: samatcher_covis_result = unsafe { std::mem::zeroed() };
    for (w, h) in [(u32::MAX, u32::MAX), (1 << 20, 1 << 20), (side + 1, side)] {
        for v in 0..2 {
            let (w0, h0, w1, h1) = if v == 0 { (w, h, 4, 4) } else { (4, 4, w, h) };
            let rc = unsafe {
                samatcher_covis_rgb8(m, px.as_ptr(), w0, h0, px.as_ptr(), w1, h1, null(), &mut r)
            };
            assert_eq!(rc, SAMATCHER_ERR_INPUT as i32, "{w}×{h}: {}", last());
            let e = last();
            assert!(
                e.contains(&format!("image {v} is {w}×{h}")) && e.contains(&lim),
                "{e}"
            );
        }
    }
    assert!(r.views[0].mask.is_null());
    unsafe { samatcher_close(m) };
}

/// A batch of several pairs through samatcher_forward has exactly the bits of `samatcher
/// forward` on the whole batch (it runs as one: each pair alone agrees to 1e-5 only, as
/// tests/view_batch.rs finds, so running a batch pair by pair would not be exact); a NaN in its
/// last pair is refused with the whole batch's message.
#[test]
fn a_batch_equals_the_cli() {
    let model = common::golden_model();
    let g = read_st(&model);
    let (shape, i0) = g["input.img0"].clone();
    let (_, i1) = g["input.img1"].clone();
    let s = shape[2];
    let half: Vec<f32> = i0.iter().map(|v| v * 0.5).collect();
    let pairs = [(&i0, &i1), (&i1, &i0), (&half, &i1)];
    let b = pairs.len();
    let cat = |k: usize| -> Vec<f32> {
        pairs
            .iter()
            .flat_map(|p| if k == 0 { p.0 } else { p.1 }.iter().copied())
            .collect()
    };
    let (a0, a1) = (cat(0), cat(1));
    let m = open(&model, "cpu");
    let fwd = |x0: &[f32], x1: &[f32], n: usize| {
        let mut masks = vec![f32::NAN; n * 2 * (s / 4) * (s / 4)];
        let (mut b0, mut b1) = (vec![f32::NAN; n * 4], vec![f32::NAN; n * 4]);
        let rc = unsafe {
            samatcher_forward(
                m,
                x0.as_ptr(),
                x1.as_ptr(),
                n as u32,
                s as u32,
                masks.as_mut_ptr(),
                b0.as_mut_ptr(),
                b1.as_mut_ptr(),
            )
        };
        assert_eq!(rc, 0, "{}", last());
        (masks, b0, b1)
    };
    let (masks, b0, b1) = fwd(&a0, &a1, b);
    let mp = 2 * (s / 4) * (s / 4);
    for (p, (x0, x1)) in pairs.iter().enumerate() {
        let (m1, c0, c1) = fwd(x0, x1, 1);
        for (n, got, alone) in [
            ("masks", &masks[p * mp..][..mp], &m1[..]),
            ("boxes0", &b0[p * 4..][..4], &c0[..]),
            ("boxes1", &b1[p * 4..][..4], &c1[..]),
        ] {
            let e = max_rel(got, alone);
            println!("pair {p}: {n} in the batch vs alone: max rel {e:.2e}");
            assert!(e <= 1e-5, "pair {p}: {n} in the batch vs alone: {e:.2e}");
        }
    }
    let d = common::tmp("fwd-batch");
    let inputs = d.join("in.safetensors");
    let bshape = vec![b, 3, s, s];
    let bytes = samatcher::pipeline::output::f32_safetensors(
        &[
            ("input.img0".into(), bshape.clone(), a0.clone()),
            ("input.img1".into(), bshape, a1.clone()),
        ],
        None,
    )
    .unwrap();
    std::fs::write(&inputs, bytes).unwrap();
    let out = d.join("out.safetensors");
    common::cli(&[
        "forward",
        "--model",
        model.to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--cpu",
    ]);
    let c = read_st(&out);
    assert_eq!(c["output.masks"].0, vec![b, 2, s / 4, s / 4]);
    assert!(
        c["output.masks"].1 == masks,
        "masks differ from samatcher forward"
    );
    assert_eq!(c["output.boxes0"].1, b0);
    assert_eq!(c["output.boxes1"].1, b1);
    // A NaN in the last pair: refused, outputs untouched, the flat index over all pairs.
    let mut nan = a1.clone();
    let at = nan.len() - 5;
    nan[at] = f32::NAN;
    let mut masks2 = vec![-7.0f32; b * mp];
    let (mut c0, mut c1) = (vec![-7.0f32; b * 4], vec![-7.0f32; b * 4]);
    let rc = unsafe {
        samatcher_forward(
            m,
            a0.as_ptr(),
            nan.as_ptr(),
            b as u32,
            s as u32,
            masks2.as_mut_ptr(),
            c0.as_mut_ptr(),
            c1.as_mut_ptr(),
        )
    };
    assert_eq!(rc, SAMATCHER_ERR_INPUT as i32);
    assert!(
        last().contains("input.img1") && last().contains(&format!("flat index {at}")),
        "{}",
        last()
    );
    assert!(masks2.iter().chain(&c0).chain(&c1).all(|&v| v == -7.0));
    unsafe { samatcher_close(m) };
}

/// The cleanup calls leave the last error as it was, so that a C caller may free its objects
/// before printing it (examples/c/covis.c does).
#[test]
fn cleanup_keeps_the_last_error() {
    let model = common::golden_model();
    let m = open(&model, "cpu");
    let missing = CString::new("/nonexistent/dir/frame.png").unwrap();
    let mut img = samatcher_image {
        data: null_mut(),
        width: 0,
        height: 0,
    };
    assert_eq!(
        unsafe { samatcher_load_rgb8(missing.as_ptr(), &mut img) },
        SAMATCHER_ERR_NOT_FOUND as i32
    );
    let msg = last();
    assert!(msg.contains("/nonexistent/dir/frame.png"), "{msg}");
    let mut r: samatcher_covis_result = unsafe { std::mem::zeroed() };
    unsafe {
        samatcher_image_free(&mut img);
        samatcher_image_free(null_mut());
        samatcher_covis_result_free(&mut r);
        samatcher_covis_result_free(null_mut());
        samatcher_close(m);
        samatcher_close(null_mut());
    }
    assert_eq!(last(), msg, "a cleanup call changed the last error");
}

/// PGM (P5) and PPM (P6) files, as the header documents, decode through samatcher_load_rgb8
/// (grey replicated to RGB); PBM is refused with the reason.
#[test]
fn load_rgb8_decodes_pgm_and_ppm() {
    let d = common::tmp("pnm");
    let load = |name: &str, bytes: &[u8]| {
        let p = d.join(name);
        std::fs::write(&p, bytes).unwrap();
        let c = CString::new(p.to_str().unwrap()).unwrap();
        let mut img = samatcher_image {
            data: null_mut(),
            width: 0,
            height: 0,
        };
        let rc = unsafe { samatcher_load_rgb8(c.as_ptr(), &mut img) };
        let px = if rc == 0 {
            let n = img.width as usize * img.height as usize * 3;
            unsafe { std::slice::from_raw_parts(img.data, n) }.to_vec()
        } else {
            Vec::new()
        };
        let out = (rc, img.width, img.height, px);
        unsafe { samatcher_image_free(&mut img) };
        out
    };
    let mut pgm = b"P5\n# grey\n3 2\n255\n".to_vec();
    pgm.extend_from_slice(&[0, 40, 80, 120, 160, 255]);
    let (rc, w, h, px) = load("g.pgm", &pgm);
    assert_eq!(rc, 0, "{}", last());
    assert_eq!((w, h), (3, 2));
    let grey: Vec<u8> = [0u8, 40, 80, 120, 160, 255]
        .iter()
        .flat_map(|&v| [v; 3])
        .collect();
    assert_eq!(px, grey);
    let mut ppm = b"P6 2 2 255\n".to_vec();
    let rgb = [1u8, 2, 3, 10, 20, 30, 200, 100, 0, 255, 254, 253];
    ppm.extend_from_slice(&rgb);
    let (rc, w, h, px) = load("c.ppm", &ppm);
    assert_eq!(rc, 0, "{}", last());
    assert_eq!((w, h, px), (2, 2, rgb.to_vec()));
    let (rc, ..) = load("b.pbm", b"P4 8 1\n\x0f");
    assert_eq!(rc, SAMATCHER_ERR_IMAGE as i32);
    assert!(last().contains("PBM or PAM"), "{}", last());
}

/// Copies of a caller's buffer (within the limits) are allocated fallibly: in a child process
/// whose address space is capped 16 MiB above what it uses, an RGB8 image at the pixel limit and
/// a batch at the limit are SAMATCHER_ERR_NO_MEMORY with a message, not an abort, and the model
/// works again once memory is back. The caller's buffers are zero pages never touched (no
/// memory is used for them).
#[cfg(all(target_os = "linux", target_pointer_width = "64"))]
#[test]
fn a_copy_that_does_not_fit_is_an_error_not_an_abort() {
    const CHILD: &str = "SAMATCHER_ABI_NO_MEMORY_CHILD";
    const NAME: &str = "a_copy_that_does_not_fit_is_an_error_not_an_abort";
    if std::env::var_os(CHILD).is_none() {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args([NAME, "--exact", "--nocapture", "--test-threads=1"])
            .env(CHILD, "1")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned()
            + &String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "child {}:\n{text}", out.status);
        assert!(text.contains("no-memory child: ok"), "{text}");
        return;
    }
    #[repr(C)]
    struct Rlimit {
        cur: u64,
        max: u64,
    }
    extern "C" {
        fn setrlimit(resource: i32, rlim: *const Rlimit) -> i32;
        fn getrlimit(resource: i32, rlim: *mut Rlimit) -> i32;
    }
    const RLIMIT_AS: i32 = 9;
    let vm_bytes = || -> u64 {
        let st = std::fs::read_to_string("/proc/self/status").unwrap();
        let l = st.lines().find(|l| l.starts_with("VmSize:")).unwrap();
        l.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 1024
    };
    use samatcher::decode::MAX_PIXELS;
    let model = common::golden_model();
    let m = open(&model, "cpu");
    let s = unsafe { samatcher_model_image_size(m) } as usize;
    let (w, h) = (10_000u32, (MAX_PIXELS / 10_000) as u32);
    let batch = MAX_PIXELS as usize / (s * s);
    // Zeroed allocations: untouched pages (reading maps the shared zero page).
    let rgb = vec![0u8; w as usize * h as usize * 3];
    let floats = vec![0f32; batch * 3 * s * s];
    let mut masks = vec![0f32; batch * 2 * (s / 4) * (s / 4)];
    let (mut b0, mut b1) = (vec![0f32; batch * 4], vec![0f32; batch * 4]);
    let mut old = Rlimit { cur: 0, max: 0 };
    assert_eq!(unsafe { getrlimit(RLIMIT_AS, &mut old) }, 0);
    let cap = Rlimit {
        cur: vm_bytes() + (16 << 20),
        max: old.max,
    };
    assert_eq!(unsafe { setrlimit(RLIMIT_AS, &cap) }, 0);
    let mut r: samatcher_covis_result = unsafe { std::mem::zeroed() };
    let rc =
        unsafe { samatcher_covis_rgb8(m, rgb.as_ptr(), w, h, rgb.as_ptr(), w, h, null(), &mut r) };
    let e_covis = last();
    // A batch at the limit: the copy of its inputs does not fit in the 16 MiB left.
    let rc_fwd = unsafe {
        samatcher_forward(
            m,
            floats.as_ptr(),
            floats.as_ptr(),
            batch as u32,
            s as u32,
            masks.as_mut_ptr(),
            b0.as_mut_ptr(),
            b1.as_mut_ptr(),
        )
    };
    let e_fwd = last();
    assert_eq!(unsafe { setrlimit(RLIMIT_AS, &old) }, 0);
    assert_eq!(rc, SAMATCHER_ERR_NO_MEMORY as i32, "{e_covis}");
    assert!(
        e_covis.contains(&format!("image 0: cannot allocate {} bytes", rgb.len())),
        "{e_covis}"
    );
    assert_eq!(rc_fwd, SAMATCHER_ERR_NO_MEMORY as i32, "{e_fwd}");
    assert!(
        e_fwd.contains(&format!("img0: cannot allocate {} bytes", floats.len() * 4)),
        "{e_fwd}"
    );
    // Memory back: the same model runs.
    let px = vec![90u8; 3 * 20 * 10];
    let rc = unsafe {
        samatcher_covis_rgb8(m, px.as_ptr(), 20, 10, px.as_ptr(), 20, 10, null(), &mut r)
    };
    assert_eq!(rc, 0, "{}", last());
    unsafe {
        samatcher_covis_result_free(&mut r);
        samatcher_close(m);
    }
    println!("no-memory child: ok");
}

/// samatcher_embed_rgb8 + samatcher_covis_embedded give samatcher_covis_rgb8's result byte for
/// byte (CPU backend); other options or NULLs are refused with codes and messages; the config
/// argument takes JSON text or a path.
#[test]
fn embeddings_pair_like_covis_and_config_takes_a_path() {
    let model = common::golden_model();
    let root = common::root().join("examples/images");
    let m = open(&model, "cpu");
    let img = |p: &str| {
        let d = samatcher::decode::decode_file(&root.join(p)).unwrap().rgb;
        (d.width(), d.height(), d.into_raw())
    };
    let ((w0, h0, a), (w1, h1, b)) = (img("slambook_1.png"), img("slambook_3.png"));
    let mut opt = samatcher_covis_options { stride: 0, bgr: 0 };
    unsafe { samatcher_covis_options_init(&mut opt) };
    let mut r: samatcher_covis_result = unsafe { std::mem::zeroed() };
    let rc =
        unsafe { samatcher_covis_rgb8(m, a.as_ptr(), w0, h0, b.as_ptr(), w1, h1, &opt, &mut r) };
    assert_eq!(rc, 0, "{}", last());
    let (mut e0, mut e1) = (null_mut(), null_mut());
    unsafe {
        assert_eq!(
            samatcher_embed_rgb8(m, a.as_ptr(), w0, h0, &opt, &mut e0),
            0,
            "{}",
            last()
        );
        assert_eq!(
            samatcher_embed_rgb8(m, b.as_ptr(), w1, h1, null(), &mut e1),
            0,
            "{}",
            last()
        );
    }
    let mut q: samatcher_covis_result = unsafe { std::mem::zeroed() };
    assert_eq!(
        unsafe { samatcher_covis_embedded(m, e0, e1, &opt, &mut q) },
        0,
        "{}",
        last()
    );
    for v in 0..2 {
        let n = r.views[v].width as usize * r.views[v].height as usize;
        let (x, y) = unsafe {
            (
                std::slice::from_raw_parts(r.views[v].mask, n),
                std::slice::from_raw_parts(q.views[v].mask, n),
            )
        };
        assert_eq!(
            (q.views[v].width, q.views[v].height),
            (r.views[v].width, r.views[v].height)
        );
        assert!(x == y, "mask{v} through embeddings differs");
        assert_eq!(q.views[v].model_box, r.views[v].model_box);
    }
    // Other options than the embeddings were made with: refused.
    let other = samatcher_covis_options { stride: 16, bgr: 0 };
    let mut z: samatcher_covis_result = unsafe { std::mem::zeroed() };
    let rc = unsafe { samatcher_covis_embedded(m, e0, e1, &other, &mut z) };
    assert_eq!(rc, SAMATCHER_ERR_INPUT as i32);
    assert!(last().contains("cannot be paired"), "{}", last());
    let rc = unsafe { samatcher_covis_embedded(m, e0, null(), &opt, &mut z) };
    assert_eq!(rc, SAMATCHER_ERR_ARGUMENT as i32);
    assert!(last().contains("e1 is NULL"), "{}", last());
    unsafe {
        samatcher_covis_result_free(&mut r);
        samatcher_covis_result_free(&mut q);
        samatcher_embedding_free(e0);
        samatcher_embedding_free(e1);
        samatcher_embedding_free(null_mut());
        samatcher_close(m);
    }
    // The config as a path, like the CLI's --config; a missing file names the file.
    let p = CString::new(model.to_str().unwrap()).unwrap();
    let dev = CString::new("cpu").unwrap();
    let cfg = CString::new(common::root().join("configs/tiny.json").to_str().unwrap()).unwrap();
    let mut mm = null_mut();
    let rc = unsafe { samatcher_open(p.as_ptr(), cfg.as_ptr(), dev.as_ptr(), &mut mm) };
    assert_eq!(rc, 0, "a config path: {}", last());
    unsafe { samatcher_close(mm) };
    let missing = CString::new("/nonexistent/config.json").unwrap();
    let rc = unsafe { samatcher_open(p.as_ptr(), missing.as_ptr(), dev.as_ptr(), &mut mm) };
    assert_ne!(rc, 0);
    assert!(last().contains("/nonexistent/config.json"), "{}", last());
    assert!(!last().contains("cannot parse config JSON"), "{}", last());
}
