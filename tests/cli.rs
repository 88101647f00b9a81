//! `samatcher forward` end to end on a golden file.

use std::process::Command;

use samatcher::model::WeightFile;

mod support;

#[test]
fn forward_subcommand_writes_outputs_and_intermediates() {
    let g = support::golden_file("tiny_cosine_seed7");
    let dir = std::env::temp_dir().join(format!("samatcher-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("out.safetensors");
    let exe = env!("CARGO_BIN_EXE_samatcher");
    let st = Command::new(exe)
        .args(["forward", "--model"])
        .arg(&g)
        .arg("--inputs")
        .arg(&g)
        .arg("-o")
        .arg(&out)
        .args(["--cpu", "--intermediates"])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let got = WeightFile::open(&out).unwrap();
    let refs = WeightFile::open(&g).unwrap();
    for name in [
        "output.masks",
        "output.boxes0",
        "output.boxes1",
        "inter.trunk0.block3",
        "inter.dec.hs",
    ] {
        let a = got
            .get(name)
            .unwrap()
            .unwrap_or_else(|| panic!("{name} not written"));
        let b = refs.get(name).unwrap().unwrap();
        assert_eq!(a.shape, b.shape, "{name}");
        let m = b.data.iter().fold(0f32, |m, v| m.max(v.abs()));
        let d = a
            .data
            .iter()
            .zip(&b.data)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(d / m < 1e-4, "{name}: relative error {}", d / m);
    }
    assert!(got.metadata().contains_key("samatcher.config"));
    // Errors are reported, not panicked: missing model file, and a missing backend flag.
    let o = Command::new(exe)
        .args(["forward", "--model", "/nonexistent.safetensors", "--inputs"])
        .arg(&g)
        .arg("-o")
        .arg(&out)
        .arg("--cpu")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("/nonexistent.safetensors"), "{err}");
    // With --gpu the GPU path runs (lavapipe in CI: a CPU adapter, which the default would
    // leave for the CPU backend) and agrees with the CPU output.
    let out_gpu = dir.join("out_gpu.safetensors");
    let o = Command::new(exe)
        .args(["forward", "--gpu", "--model"])
        .arg(&g)
        .arg("--inputs")
        .arg(&g)
        .arg("-o")
        .arg(&out_gpu)
        .output()
        .unwrap();
    if o.status.success() {
        let gg = WeightFile::open(&out_gpu)
            .unwrap()
            .get("output.masks")
            .unwrap()
            .unwrap();
        let cc = got.get("output.masks").unwrap().unwrap();
        let m = cc.data.iter().fold(0f32, |m, v| m.max(v.abs()));
        let d = gg
            .data
            .iter()
            .zip(&cc.data)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(d / m < 1e-4, "GPU vs CPU forward: {}", d / m);
    } else {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            std::env::var_os("CI").is_none(),
            "GPU forward failed under CI: {err}"
        );
        assert!(err.contains("adapter"), "{err}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `bench --model … --json`: stdout is exactly one JSON document; and no `error:` line on
/// stderr of a successful run on a headless machine.
#[test]
fn bench_json_stdout_is_one_document_and_no_error_lines() {
    let exe = env!("CARGO_BIN_EXE_samatcher");
    let r = Command::new(exe)
        .args([
            "bench", "--gpu", "--model", "random", "--iters", "1", "--no-cpu", "--json",
        ])
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("DISPLAY")
        .output()
        .unwrap();
    let (out, err) = (
        String::from_utf8_lossy(&r.stdout),
        String::from_utf8_lossy(&r.stderr),
    );
    if !r.status.success() && err.contains("no GPU adapter") && std::env::var_os("CI").is_none() {
        eprintln!("\n*** SKIPPING: {err} ***\n");
        return;
    }
    assert!(r.status.success(), "{err}");
    let v: serde_json::Value = serde_json::from_str(&out)
        .unwrap_or_else(|e| panic!("stdout is not one JSON document ({e}):\n{out}"));
    assert!(v["model"]["gpu"]["forward_ms_median"].is_number(), "{v}");
    assert!(
        err.contains("forward median"),
        "the human lines go to stderr: {err}"
    );
    let bad: Vec<_> = err.lines().filter(|l| l.starts_with("error:")).collect();
    assert!(bad.is_empty(), "error lines on a successful run: {bad:?}");
    let r = Command::new(exe)
        .args(["info", "--json"])
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("DISPLAY")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success(), "{err}");
    serde_json::from_slice::<serde_json::Value>(&r.stdout).unwrap();
    assert!(
        !err.lines().any(|l| l.starts_with("error:")),
        "error lines from `info`: {err}"
    );
}

/// `--precision f16` where it cannot run is a clear error, before anything is computed: the
/// CPU backend runs f32 only (forward, demo, covis), an unknown `--precision` or
/// `SAMATCHER_PRECISION` value names the valid ones.
#[test]
fn precision_f16_on_the_cpu_backend_is_a_clear_error() {
    let g = support::golden_file("tiny_cosine_seed7");
    let exe = env!("CARGO_BIN_EXE_samatcher");
    let dir = std::env::temp_dir().join(format!("samatcher-cli-prec-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let run = |args: &[&str], env: Option<&str>| {
        let mut c = Command::new(exe);
        c.args(args).env_remove("SAMATCHER_PRECISION");
        if let Some(v) = env {
            c.env("SAMATCHER_PRECISION", v);
        }
        let o = c.output().unwrap();
        assert!(!o.status.success(), "{args:?} succeeded");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let out = dir.join("o.safetensors");
    let (gs, os) = (g.to_str().unwrap(), out.to_str().unwrap());
    let fwd = ["forward", "--cpu", "--model", gs, "--inputs", gs, "-o", os];
    let mut with_flag = fwd.to_vec();
    with_flag.extend(["--precision", "f16"]);
    let e = run(&with_flag, None);
    assert!(e.contains("the CPU reference runs f32"), "{e}");
    assert!(!out.exists(), "forward wrote an output");
    let e = run(&fwd, Some("f16"));
    assert!(e.contains("the CPU reference runs f32"), "{e}");
    let e = run(&fwd, Some("fp8"));
    assert!(
        e.contains("unknown precision `fp8`") && e.contains("SAMATCHER_PRECISION"),
        "{e}"
    );
    let d = dir.join("demo");
    let e = run(
        &[
            "demo",
            "--cpu",
            "--precision",
            "f16",
            "-o",
            d.to_str().unwrap(),
        ],
        None,
    );
    assert!(e.contains("the CPU reference runs f32"), "{e}");
    let e = run(&["demo", "--cpu", "--precision", "half"], None);
    assert!(e.contains("unknown precision `half`"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--precision bf16` (or `SAMATCHER_PRECISION=bf16`) on the GPU path is a clear error before
/// any adapter is opened; without `--gpu`/`--cpu` bf16 picks the CPU backend, whose forward
/// differs from the f32 one (bf16 really in force) and stays within the bf16 golden bound.
#[test]
fn precision_bf16_runs_on_the_cpu_backend_only() {
    let g = support::golden_file("tiny_cosine_seed7");
    let exe = env!("CARGO_BIN_EXE_samatcher");
    let dir = std::env::temp_dir().join(format!("samatcher-cli-bf16-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let gs = g.to_str().unwrap();
    let run = |args: &[&str], env: Option<&str>| {
        let mut c = Command::new(exe);
        c.args(args).env_remove("SAMATCHER_PRECISION");
        if let Some(v) = env {
            c.env("SAMATCHER_PRECISION", v);
        }
        c.output().unwrap()
    };
    let out = |name: &str| dir.join(name);
    let fwd = |o: &std::path::Path| {
        vec![
            "forward".to_string(),
            "--model".into(),
            gs.into(),
            "--inputs".into(),
            gs.into(),
            "-o".into(),
            o.to_str().unwrap().to_string(),
        ]
    };
    for (flags, env) in [
        (&["--gpu", "--precision", "bf16"][..], None),
        (&["--gpu"][..], Some("bf16")),
    ] {
        let o = out("gpu.safetensors");
        let mut args = fwd(&o);
        args.extend(flags.iter().map(|s| s.to_string()));
        let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
        let r = run(&a, env);
        let e = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success(), "{a:?} succeeded");
        assert!(
            e.contains("precision bf16 runs on the CPU backend only"),
            "{e}"
        );
        assert!(!o.exists(), "forward wrote an output");
    }
    let read = |p: &std::path::Path| samatcher::model::WeightFile::open(p).unwrap();
    let mut outs = Vec::new();
    for p in ["f32", "bf16"] {
        let o = out(&format!("{p}.safetensors"));
        let mut args = fwd(&o);
        args.extend(["--precision".to_string(), p.to_string()]);
        let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
        let r = run(&a, None);
        assert!(
            r.status.success(),
            "{a:?}: {}",
            String::from_utf8_lossy(&r.stderr)
        );
        let so = String::from_utf8_lossy(&r.stdout);
        assert!(
            so.contains(&format!(
                "cpu ({}",
                if p == "f32" { "reference" } else { "bf16" }
            )),
            "{so}"
        );
        outs.push(read(&o).get("output.masks").unwrap().unwrap().data);
    }
    assert_ne!(outs[0], outs[1], "the bf16 forward equals the f32 one");
    let golden = read(&g).get("output.masks").unwrap().unwrap().data;
    let e = samatcher::numerics::max_rel_err(&outs[1], &golden);
    assert!(e <= 2.7e-2, "bf16 masks vs golden {e:e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The default backend (no --cpu/--gpu, no adapter named): a real GPU adapter, else the CPU
/// backend — never a software rasteriser unless asked for; the choice and its reason on stderr;
/// the bindings' `Device::Auto` follows the same rule; `--cpu --gpu` is refused.
#[test]
fn the_default_backend_is_a_real_gpu_else_the_cpu_backend() {
    use samatcher::gpu::device::auto_pick;
    use samatcher::gpu::AdapterChoice;
    use samatcher::pipeline::{Device, Session};
    let dir = support::tmpdir("cli-auto");
    let model = support::cli::tiny_model(&dir, None);
    let imgs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/images");
    // What the child processes see (SAMATCHER_BACKEND / _ADAPTER removed).
    let plain = AdapterChoice::default();
    let want = auto_pick(&plain).unwrap();
    let exe = env!("CARGO_BIN_EXE_samatcher");
    let covis = |extra: &[&str]| {
        Command::new(exe)
            .arg("covis")
            .args(extra)
            .arg("--model")
            .arg(&model)
            .arg(imgs.join("slambook_1.png"))
            .arg(imgs.join("slambook_3.png"))
            .arg("-o")
            .arg(dir.join("out"))
            .env_remove("SAMATCHER_BACKEND")
            .env_remove("SAMATCHER_ADAPTER")
            .output()
            .unwrap()
    };
    let o = covis(&[]);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{err}");
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("out/result.json")).unwrap())
            .unwrap();
    assert_eq!(js["backend"], want.backend, "auto: {want:?}; stderr {err}");
    let line = err
        .lines()
        .find(|l| l.starts_with("backend: "))
        .unwrap_or("");
    assert!(
        line.contains("auto: ") && line.contains(&want.reason),
        "{err}"
    );
    let adapters = samatcher::gpu::device::enumerate(&plain).unwrap();
    if adapters
        .iter()
        .all(|a| a.device_type == samatcher::gpu::device::DeviceKind::Cpu)
    {
        // lavapipe/llvmpipe (CI) or nothing: the CPU backend, not the software rasteriser.
        assert_eq!(js["backend"], "cpu", "{err}");
    }
    // The bindings' "auto" picks the same (it reads this process's environment).
    if std::env::var_os("SAMATCHER_BACKEND").is_none()
        && std::env::var_os("SAMATCHER_ADAPTER").is_none()
    {
        let s = Session::open(&model, None, &Device::Auto).unwrap();
        assert_eq!(s.backend(), want.backend);
    }
    // `info` says what auto picks and why.
    let o = Command::new(exe)
        .args(["info", "--json"])
        .env_remove("SAMATCHER_BACKEND")
        .env_remove("SAMATCHER_ADAPTER")
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["auto"]["backend"], want.backend, "{v}");
    assert_eq!(v["auto"]["reason"], want.reason.as_str(), "{v}");
    // Contradicting flags are refused before anything runs.
    let o = covis(&["--cpu", "--gpu"]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--gpu and --cpu contradict"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
}
