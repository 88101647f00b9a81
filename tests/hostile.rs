//! The hostile-input corpus, generated small inside each test (nothing is stored):
//! FIFOs and devices as inputs, pickle bombs, overflowing image headers, batch folder-key
//! collisions, resume of another pair's or model's folder, two writers on one folder, stale
//! stages, signals mid-batch, NaN inputs and weights, failing eval pairs, `-o` naming a file,
//! integer-relabelled weights, bad safetensors headers (inspect and loader agree), overflowing
//! configs, swapped `convert` inputs, JPEGs claiming more than they hold.
//! Each case asserts a clear error (or the documented behaviour) and that nothing hangs.
//!
//! The RSS measurement of a 1000-pair batch is the ignored test `batch_rss_is_flat_1000_pairs`
//! (`cargo test --release --test hostile -- --ignored --nocapture`).

mod support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use samatcher::model::Config;
use support::cli::*;

#[cfg(unix)]
fn mkfifo(p: &Path) {
    let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
}

/// A FIFO as model, image or `inspect` path and `/dev/zero` as the model are
/// refused at once (they used to block in `open()` or hash forever).
#[cfg(unix)]
#[test]
fn fifos_and_devices_never_hang() {
    let d = tmp("fifo");
    let fifo = d.join("pipe.safetensors");
    mkfifo(&fifo);
    let f = fifo.to_str().unwrap();
    fails_with(&["inspect", f], "FIFO");
    let o = d.join("out");
    let o = o.to_str().unwrap();
    fails_with(
        &["covis", "--cpu", "--model", f, "a.png", "b.png", "-o", o],
        "FIFO",
    );
    fails_with(
        &[
            "covis",
            "--cpu",
            "--model",
            "/dev/zero",
            "a.png",
            "b.png",
            "-o",
            o,
        ],
        "character device",
    );
    let m = tiny_model(&d, None);
    let img = d.join("a.png");
    png(&img, 40, 30, 1);
    let fifo_img = d.join("b.png");
    mkfifo(&fifo_img);
    fails_with(
        &[
            "covis",
            "--cpu",
            "--model",
            m.to_str().unwrap(),
            img.to_str().unwrap(),
            fifo_img.to_str().unwrap(),
            "-o",
            o,
        ],
        "FIFO",
    );
    // In a batch the FIFO pair fails alone; the other pair is computed.
    let pairs = d.join("pairs.txt");
    std::fs::write(&pairs, "a.png b.png\na.png a.png\n").unwrap();
    let out = d.join("batch");
    let r = run(
        &[
            "covis",
            "--cpu",
            "--model",
            m.to_str().unwrap(),
            "--pairs",
            pairs.to_str().unwrap(),
            "--images",
            d.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ],
        120,
    );
    assert!(!r.status.success());
    let fails = std::fs::read_to_string(out.join("covis-failures.txt")).unwrap();
    assert!(
        fails.contains("FIFO") && fails.lines().count() == 1,
        "{fails}"
    );
    std::fs::remove_dir_all(&d).ok();
}

/// A pickle bomb: 0.2 MB feeding one big list to `OrderedDict` 20000 times (the copies
/// are charged against the budget) is refused by the reader and by `inspect` on a checkpoint
/// holding it (it used to reach 8 GB and abort).
#[test]
fn pickle_bomb_is_a_clear_error() {
    let d = tmp("bomb");
    let mut b = b"\x80\x02ccollections\nOrderedDict\nq\x00(".to_vec();
    b.extend(std::iter::repeat_n(b'N', 100_000));
    b.extend_from_slice(b"lq\x01");
    for _ in 0..20_000 {
        b.extend_from_slice(b"h\x00h\x01\x85R0");
    }
    b.extend_from_slice(b"N.");
    let e = samatcher::convert::pickle::parse(&b).unwrap_err();
    assert!(
        e.msg.contains("amplifying") && e.msg.contains("32 bytes per"),
        "{e}"
    );
    let ck = d.join("bomb.pt");
    std::fs::write(&ck, support::torch_zip("bomb", &b, &[])).unwrap();
    fails_with(&["inspect", ck.to_str().unwrap()], "amplifying");
    std::fs::remove_dir_all(&d).ok();
}

/// A PGM depth map whose dimensions overflow `w*h*bpp` is an error, not a panic.
#[test]
fn pgm_with_overflowing_dimensions() {
    use samatcher::eval::dataset::{read_depth, read_pgm};
    for hdr in [
        &b"P5\n4294967296 4294967296\n65535\n"[..],
        b"P5\n18446744073709551615 2\n255\n",
        b"P5\n100000 100000\n255\n\x00\x00",
    ] {
        let e = read_pgm(hdr).unwrap_err();
        assert!(e.contains("larger") || e.contains("bad PGM"), "{e}");
    }
    let d = tmp("pgm");
    let p = d.join("depth.pgm");
    std::fs::write(&p, b"P5\n4294967296 4294967296\n65535\n").unwrap();
    assert!(read_depth(&p, 1000.0).is_err());
    std::fs::remove_dir_all(&d).ok();
}

/// `-o` naming an existing file is refused before anything is computed.
#[test]
fn output_must_be_a_writable_folder() {
    let d = tmp("out");
    let file = d.join("exists.txt");
    std::fs::write(&file, b"x").unwrap();
    let f = file.to_str().unwrap();
    let t0 = Instant::now();
    fails_with(
        &[
            "covis",
            "--cpu",
            "--model",
            "none.safetensors",
            "a.png",
            "b.png",
            "-o",
            f,
        ],
        "not a directory",
    );
    fails_with(
        &[
            "eval",
            "--pairs",
            "p.txt",
            "--images",
            ".",
            "--no-guide",
            "-o",
            f,
        ],
        "not a directory",
    );
    fails_with(
        &[
            "forward",
            "--cpu",
            "--model",
            "m",
            "--inputs",
            "i",
            "-o",
            d.to_str().unwrap(),
        ],
        "not a file to write",
    );
    assert!(t0.elapsed() < Duration::from_secs(30));
    std::fs::remove_dir_all(&d).ok();
}

struct BatchDir {
    dir: PathBuf,
    model: PathBuf,
    pairs: PathBuf,
    out: PathBuf,
}

impl BatchDir {
    fn new(name: &str, lines: &str, images: &[&str]) -> Self {
        let dir = tmp(name);
        let model = tiny_model(&dir, None);
        for (i, n) in images.iter().enumerate() {
            let p = dir.join(n);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            png(&p, 48 + i as u32, 36, i as u32);
        }
        let pairs = dir.join("pairs.txt");
        std::fs::write(&pairs, lines).unwrap();
        let out = dir.join("out");
        BatchDir {
            dir,
            model,
            pairs,
            out,
        }
    }

    fn cmd(&self) -> Command {
        let mut c = Command::new(EXE);
        c.args(["covis", "--cpu", "--model"])
            .arg(&self.model)
            .arg("--pairs")
            .arg(&self.pairs)
            .arg("--images")
            .arg(&self.dir)
            .arg("-o")
            .arg(&self.out)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        c
    }

    fn run(&self) -> Output {
        wait_bounded(self.cmd().spawn().unwrap(), 300, "batch")
    }

    /// Complete pair folders and leftover stages.
    fn folders(&self) -> (Vec<String>, Vec<String>) {
        let (mut done, mut partial) = (Vec::new(), Vec::new());
        for e in std::fs::read_dir(&self.out).into_iter().flatten().flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            if n.starts_with(".partial-")
                || n.starts_with(".samatcher-tmp-")
                || n.starts_with(".samatcher-stage-")
            {
                partial.push(n);
            } else if e.path().is_dir() {
                assert!(e.path().join("result.json").is_file(), "{n} is incomplete");
                done.push(n);
            }
        }
        done.sort();
        (done, partial)
    }

    fn result_images(&self, key: &str) -> (String, String) {
        let t = std::fs::read_to_string(self.out.join(key).join("result.json")).unwrap();
        let v: serde_json::Value = serde_json::from_str(&t).unwrap();
        (
            v["views"][0]["image"].as_str().unwrap().to_string(),
            v["views"][1]["image"].as_str().unwrap().to_string(),
        )
    }
}

/// Batch folder keys: the trio that collided under the old `-<index:06>` scheme; keys unique,
/// stable when a line is added, every folder holding its own pair; resume refuses a folder of
/// another pair.
#[test]
fn batch_keys_resume_lock_and_stale_stages() {
    let b = BatchDir::new(
        "keys",
        "1.png 2.png\n1.png 2.png\n1.png 2-000001.png\n",
        &["1.png", "2.png", "2-000001.png"],
    );
    let o = b.run();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("line 2 repeats the pair of line 1"));
    let (done, partial) = b.folders();
    assert_eq!(done.len(), 2, "{done:?}");
    assert!(partial.is_empty());
    let pairs = samatcher::pipeline::batch::read_batch(&b.pairs)
        .unwrap()
        .pairs;
    for p in &pairs {
        assert_eq!(b.result_images(&p.key), (p.name0.clone(), p.name1.clone()));
    }
    // Adding a line keeps the existing folders; only the new pair is computed.
    std::fs::write(
        &b.pairs,
        "2.png 1.png\n1.png 2.png\n1.png 2.png\n1.png 2-000001.png\n",
    )
    .unwrap();
    // A stale temporary file of a dead process (pid above Linux's pid_max) is removed on start;
    // a user's folder that merely looks like an old stage name is not.
    std::fs::write(
        b.out.join(".samatcher-tmp-4194999-0-covis-failures.txt"),
        b"x",
    )
    .unwrap();
    std::fs::create_dir_all(b.out.join(".partial-x-y-0-4194999")).unwrap();
    let o = b.run();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("1 done now, 2 already done"),
        "{}",
        stdout(&o)
    );
    let (done, partial) = b.folders();
    assert_eq!(done.len(), 3, "{done:?}");
    assert_eq!(
        partial,
        [".partial-x-y-0-4194999"],
        "only the engine's stale temp goes"
    );
    std::fs::remove_dir_all(b.out.join(".partial-x-y-0-4194999")).unwrap();
    // A folder holding another pair's result is not taken as done.
    let victim = b.out.join(&pairs[0].key).join("result.json");
    let t = std::fs::read_to_string(&victim).unwrap();
    std::fs::write(&victim, t.replacen("\"1.png\"", "\"9.png\"", 1)).unwrap();
    let o = b.run();
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("computed with other options: images"),
        "{}",
        stderr(&o)
    );
    std::fs::write(&victim, t).unwrap();
    // A second writer on the same folder (and shard) is refused with a clear message.
    let lock = samatcher::pipeline::batch::lock_out_dir(&b.out, None).unwrap();
    let o = b.run();
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("another samatcher batch"),
        "{}",
        stderr(&o)
    );
    drop(lock);
    std::fs::remove_dir_all(&b.dir).ok();
}

/// SIGTERM / SIGINT mid-batch leave no partial folder, and the rerun resumes with
/// exactly the pairs not done.
#[cfg(unix)]
#[test]
fn interrupted_batch_resumes_exactly() {
    let names: Vec<String> = (0..6).map(|i| format!("img{i}.png")).collect();
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let lines: String = (0..12)
        .map(|k| format!("{} {}\n", names[k % 6], names[(k / 6 + k + 1) % 6]))
        .collect();
    let b = BatchDir::new("signal", &lines, &refs);
    let total = samatcher::pipeline::batch::read_batch(&b.pairs)
        .unwrap()
        .pairs
        .len();
    for sig in [libc::SIGTERM, libc::SIGINT] {
        let child = b.cmd().spawn().unwrap();
        let pid = child.id() as i32;
        let t0 = Instant::now();
        // Wait for the first folder, then signal.
        while b.folders().0.len() < 1 + (sig == libc::SIGINT) as usize {
            assert!(t0.elapsed() < Duration::from_secs(240), "no progress");
            std::thread::sleep(Duration::from_millis(10));
        }
        unsafe { libc::kill(pid, sig) };
        let o = wait_bounded(child, 120, "interrupted batch");
        assert!(!o.status.success(), "an interrupted batch exits non-zero");
        assert!(
            stderr(&o).contains("interrupted by signal"),
            "{}",
            stderr(&o)
        );
        let (done, partial) = b.folders();
        assert!(partial.is_empty(), "partial stages left: {partial:?}");
        assert!(
            done.len() < total,
            "the signal came too late to test anything"
        );
        println!("signal {sig}: {} of {total} pairs done", done.len());
    }
    let before = b.folders().0.len();
    let o = b.run();
    assert!(o.status.success(), "{}", stderr(&o));
    let want = format!("{} done now, {before} already done", total - before);
    assert!(stdout(&o).contains(&want), "{want}: {}", stdout(&o));
    assert_eq!(b.folders().0.len(), total);
    std::fs::remove_dir_all(&b.dir).ok();
}

/// NaN weights are refused at load by `covis` and `forward`; NaN inputs by
/// `forward`; `convert`'s warning is covered in the converter tests.
#[test]
fn nan_weights_and_inputs_are_errors() {
    let d = tmp("nan");
    let m = tiny_model(&d, Some(f32::NAN));
    let (a, bb) = (d.join("a.png"), d.join("b.png"));
    png(&a, 40, 30, 1);
    png(&bb, 40, 30, 2);
    let o = d.join("o");
    fails_with(
        &[
            "covis",
            "--cpu",
            "--model",
            m.to_str().unwrap(),
            a.to_str().unwrap(),
            bb.to_str().unwrap(),
            "-o",
            o.to_str().unwrap(),
        ],
        "NaN",
    );
    // forward: finite weights, one NaN input pixel.
    let good = tiny_model(&d, None);
    let s = tiny_cfg().image_size;
    let mut img = vec![0.1f32; 3 * s * s];
    img[5] = f32::NAN;
    let f32s: Vec<u8> = img.iter().flat_map(|v| v.to_le_bytes()).collect();
    let u8s = vec![1u8; 3 * s * s];
    let inputs = d.join("in.safetensors");
    // (dtype, bytes, expected message): a NaN pixel; integer inputs are refused, not converted.
    for (dt, bytes, needle) in [
        (
            safetensors::Dtype::F32,
            &f32s,
            "input.img0 holds non-finite values",
        ),
        (safetensors::Dtype::U8, &u8s, "not a float tensor"),
    ] {
        let view = || safetensors::tensor::TensorView::new(dt, vec![1, 3, s, s], bytes).unwrap();
        let views = vec![("input.img0", view()), ("input.img1", view())];
        safetensors::serialize_to_file(views, None, &inputs).unwrap();
        fails_with(
            &[
                "forward",
                "--cpu",
                "--model",
                good.to_str().unwrap(),
                "--inputs",
                inputs.to_str().unwrap(),
                "-o",
                d.join("out.safetensors").to_str().unwrap(),
            ],
            needle,
        );
    }
    std::fs::remove_dir_all(&d).ok();
}

/// `eval` with a failing pair (missing image) exits non-zero, lists it in
/// `eval-failures.txt`, and `metrics.json` writes its pose error as `"inf"` (a NaN as `"NaN"`).
#[test]
fn eval_failures_are_reported() {
    let d = tmp("eval");
    png(&d.join("a.png"), 64, 48, 1);
    png(&d.join("b.png"), 64, 48, 2);
    let k = "50 0 32 0 50 24 0 0 1";
    let t = "1 0 0 0.1 0 1 0 0 0 0 1 0 0 0 0 1";
    std::fs::write(
        d.join("pairs.txt"),
        format!("a.png b.png {k} {k} {t}\na.png missing.png {k} {k} {t}\n"),
    )
    .unwrap();
    let out = d.join("out");
    let o = run(
        &[
            "eval",
            "--pairs",
            d.join("pairs.txt").to_str().unwrap(),
            "--images",
            d.to_str().unwrap(),
            "--no-guide",
            "-o",
            out.to_str().unwrap(),
        ],
        120,
    );
    assert!(
        !o.status.success(),
        "a failed pair makes eval exit non-zero"
    );
    let fails = std::fs::read_to_string(out.join("eval-failures.txt")).unwrap();
    assert!(
        fails.contains("missing.png") && fails.lines().count() == 1,
        "{fails}"
    );
    let pairs = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .find(|e| e.path().join("pairs.jsonl").is_file())
        .unwrap()
        .path()
        .join("pairs.jsonl");
    let recs = std::fs::read_to_string(pairs).unwrap();
    let failed = recs.lines().find(|l| l.contains("missing.png")).unwrap();
    assert!(failed.contains("\"pose_error\":\"inf\""), "{failed}");
    std::fs::remove_dir_all(&d).ok();
}

/// PyTorch's NaN semantics on both backends: ReLU, GELU (standalone and fused into `linear`)
/// and max-pool propagate NaN; the GPU agrees with the CPU on every NaN position and on the
/// finite values. Random odd sizes from a printed seed (`SAMATCHER_SEED` replays).
#[test]
fn nan_propagates_on_both_backends() {
    use rand::{Rng, SeedableRng};
    use samatcher::backend::Act;
    use samatcher::cpu::Cpu;
    use samatcher::Backend;
    let seed = samatcher::numerics::fresh_seed();
    println!("seed {seed}");
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let data = |n: usize, rng: &mut rand::rngs::StdRng| -> Vec<f32> {
        (0..n)
            .map(|_| match rng.gen_range(0..10) {
                0 => f32::NAN,
                1 => {
                    if rng.gen() {
                        f32::INFINITY
                    } else {
                        f32::NEG_INFINITY
                    }
                }
                _ => rng.gen_range(-3.0..3.0),
            })
            .collect()
    };
    let cpu = Cpu::new();
    // The CPU reference against PyTorch's rules.
    let x = cpu.upload(&[4], &[f32::NAN, -1.0, 2.0, -0.0]).unwrap();
    let r = cpu.download(&cpu.unary(&x, Act::Relu).unwrap()).unwrap();
    assert!(r[0].is_nan() && r[1] == 0.0 && r[2] == 2.0);
    let g = cpu.download(&cpu.unary(&x, Act::Gelu).unwrap()).unwrap();
    assert!(g[0].is_nan());
    let p = cpu
        .upload(&[1, 2, 2, 1], &[1.0, f32::NAN, 3.0, 0.0])
        .unwrap();
    assert!(cpu.download(&cpu.maxpool2x2(&p).unwrap()).unwrap()[0].is_nan());
    let Some(gpu) = support::gpu_or_skip() else {
        return;
    };
    let same = |what: &str, a: &[f32], b: &[f32]| {
        assert_eq!(a.len(), b.len());
        for (i, (&c, &g)) in a.iter().zip(b).enumerate() {
            let ok = if c.is_nan() {
                g.is_nan()
            } else if c.is_infinite() {
                g == c
            } else {
                (c - g).abs() <= 1e-4 * (1.0 + c.abs())
            };
            assert!(ok, "{what} seed {seed}: index {i}: cpu {c} gpu {g}");
        }
    };
    for round in 0..3 {
        let n = rng.gen_range(1..5000);
        let v = data(n, &mut rng);
        for op in [Act::Relu, Act::Gelu] {
            let c = cpu.download(&cpu.unary(&cpu.upload(&[n], &v).unwrap(), op).unwrap());
            let gp = gpu.download(&gpu.unary(&gpu.upload(&[n], &v).unwrap(), op).unwrap());
            same(
                &format!("unary {op:?} n={n} round {round}"),
                &c.unwrap(),
                &gp.unwrap(),
            );
        }
        let (b, h, w, ch) = (
            rng.gen_range(1..3),
            rng.gen_range(2..19),
            rng.gen_range(2..19),
            rng.gen_range(1..9),
        );
        let v = data(b * h * w * ch, &mut rng);
        let s = [b, h, w, ch];
        let c = cpu.download(&cpu.maxpool2x2(&cpu.upload(&s, &v).unwrap()).unwrap());
        let gp = gpu.download(&gpu.maxpool2x2(&gpu.upload(&s, &v).unwrap()).unwrap());
        same(&format!("maxpool {s:?}"), &c.unwrap(), &gp.unwrap());
        // linear with a fused activation: a NaN in a row of x makes that output row NaN.
        let (m, k, nn) = (
            rng.gen_range(1..37),
            rng.gen_range(1..45),
            rng.gen_range(1..29),
        );
        let mut xv: Vec<f32> = (0..m * k).map(|_| rng.gen_range(-1.0..1.0)).collect();
        xv[rng.gen_range(0..m * k)] = f32::NAN;
        let wv: Vec<f32> = (0..nn * k).map(|_| rng.gen_range(-1.0..1.0)).collect();
        for act in [Act::Relu, Act::Gelu] {
            let c = {
                let x = cpu.upload(&[m, k], &xv).unwrap();
                let w = cpu.upload(&[nn, k], &wv).unwrap();
                cpu.download(&cpu.linear(&x, &w, None, act, None).unwrap())
                    .unwrap()
            };
            let gp = {
                let x = gpu.upload(&[m, k], &xv).unwrap();
                let w = gpu.upload(&[nn, k], &wv).unwrap();
                gpu.download(&gpu.linear(&x, &w, None, act, None).unwrap())
                    .unwrap()
            };
            assert!(
                c.iter().any(|v| v.is_nan()),
                "the NaN row propagates on the CPU"
            );
            same(&format!("linear {m}x{k}·{nn} {act:?}"), &c, &gp);
        }
    }
}

/// A long batch's memory stays flat, measured on demand (not a CI test): a 1000-pair batch on
/// the tiny model, RSS sampled every 200 ms. The peak over the last quarter of the pairs must be
/// within 5 % of the peak over pairs 50–250 (both windows hold whole pair batches of the size
/// `--pair-batch auto` settled on; the first 50 pairs also hold its trials).
/// `SAMATCHER_RSS_CPU=1` runs the CPU backend instead of the GPU.
#[cfg(target_os = "linux")]
#[test]
#[ignore]
fn batch_rss_is_flat_1000_pairs() {
    let n_img = 46; // 46·45/2 = 1035 distinct pairs
    let names: Vec<String> = (0..n_img).map(|i| format!("im{i:02}.png")).collect();
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let mut lines = String::new();
    let mut count = 0;
    'o: for i in 0..n_img {
        for j in i + 1..n_img {
            lines.push_str(&format!("{} {}\n", names[i], names[j]));
            count += 1;
            if count == 1000 {
                break 'o;
            }
        }
    }
    let b = BatchDir::new("rss", &lines, &refs);
    let mut cmd = Command::new(EXE);
    cmd.arg("covis");
    if std::env::var_os("SAMATCHER_RSS_CPU").is_some() {
        cmd.arg("--cpu");
    } else {
        // The GPU path on any adapter (lavapipe included), as this measurement always meant.
        cmd.arg("--gpu");
    }
    let child = cmd
        .arg("--model")
        .arg(&b.model)
        .arg("--pairs")
        .arg(&b.pairs)
        .arg("--images")
        .arg(&b.dir)
        .arg("-o")
        .arg(&b.out)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let rss = || -> Option<u64> {
        let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        let l = s.lines().find(|l| l.starts_with("VmRSS:"))?;
        l.split_whitespace().nth(1)?.parse().ok()
    };
    let count_done = || {
        std::fs::read_dir(&b.out)
            .map(|r| {
                r.flatten()
                    .filter(|e| e.path().join("result.json").is_file())
                    .count()
            })
            .unwrap_or(0)
    };
    let t0 = Instant::now();
    let mut samples: Vec<(usize, u64)> = Vec::new();
    let mut child = child;
    while child.try_wait().unwrap().is_none() {
        if let Some(r) = rss() {
            samples.push((count_done(), r));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let at = |k: usize| samples.iter().find(|s| s.0 >= k).map(|s| s.1).unwrap();
    let r50 = at(50);
    let end = samples
        .iter()
        .rev()
        .find(|s| s.0 >= 990)
        .map(|s| s.1)
        .unwrap();
    let peak_in = |lo: usize, hi: usize| {
        samples
            .iter()
            .filter(|s| s.0 >= lo && s.0 < hi)
            .map(|s| s.1)
            .max()
            .unwrap_or_else(|| panic!("no RSS sample between pairs {lo} and {hi}"))
    };
    let (early, late) = (peak_in(50, 250), peak_in(750, usize::MAX));
    println!(
        "{}: 1000 pairs in {:.0} s; RSS after 50 pairs {} KiB, after 250 {} KiB, 500 {} KiB, \
         750 {} KiB, at the end {end} KiB; peak over pairs 50-250 {early} KiB, over the last \
         quarter {late} KiB ({:+.2} %)",
        stdout(&o).lines().last().unwrap_or(""),
        t0.elapsed().as_secs_f64(),
        r50,
        at(250),
        at(500),
        at(750),
        (late as f64 / early as f64 - 1.0) * 100.0
    );
    assert!(
        late as f64 <= early as f64 * 1.05,
        "RSS grew by more than 5 % over the run"
    );
    std::fs::remove_dir_all(&b.dir).ok();
}

/// Odd values that used to pass silently are refused with a message.
#[test]
fn odd_values_are_refused() {
    use samatcher::eval::dataset::{parse_pair_line, PairFormat};
    let id = "1 0 0 0 1 0 0 0 1";
    let t = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1";
    let line = |k0: &str, t: &str| format!("a.png b.png {k0} {id} {t}");
    assert!(parse_pair_line(&line(id, t), PairFormat::Dloc, 0).is_ok());
    for (l, needle) in [
        (line("-5 0 0 0 5 0 0 0 1", t), "negative focal"),
        (line("5 0 0 0 5 0 0 0 0", t), "singular"),
        (line(id, "2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"), "not a rigid"),
        (line(id, "1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1"), "not a rigid"),
        (
            format!("a.png b.png 0 0 {id} {id} {t}"),
            "--superglue-format",
        ),
    ] {
        let e = parse_pair_line(&l, PairFormat::Dloc, 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains(needle), "{l}: {e}");
    }
    for kind in [
        samatcher::cli::matcher_args::MatcherKind::SiftMnn,
        samatcher::cli::matcher_args::MatcherKind::SiftRatio,
    ] {
        let e = samatcher::cli::matcher_args::MatcherArgs {
            matcher: kind,
            max_distance: Some(f32::NAN),
            ..Default::default()
        }
        .build();
        assert!(e.err().unwrap().to_string().contains("--max-distance"));
    }
    for bad in ["abc", "-5", "1e20", "12"] {
        let o = Command::new(EXE)
            .arg("info")
            .env("SAMATCHER_MAX_BINDING", bad)
            .output()
            .unwrap();
        let err = stderr(&o);
        // Without an adapter `info` fails anyway; with one the value must be named.
        if support::gpu_or_skip().is_some() {
            assert!(
                !o.status.success() && err.contains("SAMATCHER_MAX_BINDING"),
                "{bad}: {err}"
            );
        }
    }
}

/// Config sums and magnitudes are checked, never wrapped (stages
/// `[2^63, 2^63, 1, 1]` used to report "the trunk has only 2 blocks").
#[test]
fn config_arithmetic_is_checked() {
    let base: serde_json::Value = serde_json::from_str(&Config::official().to_json()).unwrap();
    let half = 1u64 << 63;
    let cases: [(&str, serde_json::Value, &str); 5] = [
        (
            "/trunk/stages",
            serde_json::json!([half, half, 1, 1]),
            "the sum overflows",
        ),
        (
            "/trunk/stages",
            serde_json::json!([u64::MAX, 1, 1, 1]),
            "the sum overflows",
        ),
        (
            "/trunk/stages",
            serde_json::json!([1_000_000, 1, 1, 1]),
            "more than the supported",
        ),
        (
            "/fuser/double_depths",
            serde_json::json!([half, half]),
            "the sum overflows",
        ),
        (
            "/trunk/embed_dim",
            serde_json::json!(half),
            "more than the supported",
        ),
    ];
    for (ptr, val, needle) in cases {
        let mut v = base.clone();
        *v.pointer_mut(ptr).unwrap() = val.clone();
        let e = Config::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(e.contains(needle), "{ptr} = {val}: {e}");
    }
}

/// A copy of the safetensors file `src` whose header is rewritten by `edit` (data unchanged).
fn edit_header(src: &Path, dst: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let b = std::fs::read(src).unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let mut h: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
    edit(&mut h);
    let mut json = serde_json::to_vec(&h).unwrap();
    while !json.len().is_multiple_of(8) {
        json.push(b' ');
    }
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&json);
    out.extend_from_slice(&b[8 + n..]);
    std::fs::write(dst, out).unwrap();
}

/// `covis` with `model` on two small images (the model is loaded, nothing else is odd).
fn covis_args(d: &Path, model: &Path) -> Vec<String> {
    let (a, b) = (d.join("a.png"), d.join("b.png"));
    png(&a, 40, 30, 1);
    png(&b, 40, 30, 2);
    ["covis", "--cpu", "--model"]
        .iter()
        .map(|s| s.to_string())
        .chain(
            [model, &a, &b, Path::new("-o"), &d.join("o")]
                .iter()
                .map(|p| p.display().to_string()),
        )
        .collect()
}

/// A weight relabelled F32→I32 (same bytes) is refused, naming the key and dtype,
/// not read as integers; U32 and BOOL are refused by the header parser.
#[test]
fn integer_weights_are_refused() {
    let d = tmp("intweights");
    let m = tiny_model(&d, None);
    let key = samatcher::model::WeightFile::open(&m)
        .unwrap()
        .names()
        .next()
        .unwrap()
        .to_string();
    for (dt, needle) in [
        (
            "I32",
            format!("`{key}` has dtype I32; model parameters and buffers must be float"),
        ),
        ("U32", format!("`{key}`: unsupported dtype \"U32\"")),
        ("BOOL", format!("`{key}`: data_offsets")),
    ] {
        let bad = d.join(format!("{dt}.safetensors"));
        edit_header(&m, &bad, |h| h[&key]["dtype"] = dt.into());
        let args = covis_args(&d, &bad);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        fails_with(&args, &needle);
    }
    std::fs::remove_dir_all(&d).ok();
}

/// `inspect` and the model loader share one safetensors parser and report the
/// same message: a duplicate `__metadata__`, a corrupt header length, an unknown dtype.
#[test]
fn inspect_and_loader_agree_on_bad_safetensors() {
    let d = tmp("stagree");
    let m = tiny_model(&d, None);
    let key = samatcher::model::WeightFile::open(&m)
        .unwrap()
        .names()
        .next()
        .unwrap()
        .to_string();
    let dup = d.join("dup.safetensors");
    let json = br#"{"__metadata__":{"a":"b"},"__metadata__":{"c":"d"}}"#;
    let mut b = (json.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(json);
    std::fs::write(&dup, b).unwrap();
    let long = d.join("long.safetensors");
    let mut b = std::fs::read(&m).unwrap();
    b[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
    std::fs::write(&long, b).unwrap();
    let short = d.join("short.safetensors");
    let mut b = std::fs::read(&m).unwrap();
    let past_end = b.len() as u64;
    b[..8].copy_from_slice(&past_end.to_le_bytes());
    std::fs::write(&short, b).unwrap();
    let u32s = d.join("u32.safetensors");
    edit_header(&m, &u32s, |h| h[&key]["dtype"] = "U32".into());
    for (file, needle) in [
        (&dup, "key `__metadata__` appears twice".to_string()),
        (&long, format!("header length {} exceeds", 1u64 << 40)),
        (
            &short,
            format!("header length {past_end} but the file has only"),
        ),
        (&u32s, "unsupported dtype \"U32\"".to_string()),
    ] {
        fails_with(&["inspect", file.to_str().unwrap()], &needle);
        let args = covis_args(&d, file);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        fails_with(&args, &needle);
    }
    std::fs::remove_dir_all(&d).ok();
}

/// A small JPEG whose frame header claims 9000×9000 cannot hold that image (a
/// baseline block needs ≥ 2 bits, a progressive one ≥ 1): refused before decoding, naming the
/// claimed size and the file size. Honest JPEGs of smooth content still decode.
#[test]
fn jpeg_claiming_more_than_it_holds() {
    use samatcher::decode::decode_bytes;
    let jpeg = |img: &image::RgbImage| {
        let mut buf = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, 90)
            .encode_image(img)
            .unwrap();
        buf
    };
    // Smooth content is the cheapest to code: a uniform 1024×768 image must still pass.
    let flat = jpeg(&image::RgbImage::from_pixel(
        1024,
        768,
        image::Rgb([90, 90, 90]),
    ));
    assert_eq!(
        decode_bytes(&flat, "flat").unwrap().rgb.dimensions(),
        (1024, 768)
    );
    let small = jpeg(&image::RgbImage::from_fn(16, 16, |x, y| {
        image::Rgb([(x * 16) as u8, (y * 16) as u8, 7])
    }));
    assert!(decode_bytes(&small, "small").is_ok());
    let sof = small
        .windows(2)
        .position(|w| w == [0xff, 0xc0])
        .expect("a baseline SOF0");
    for marker in [0xc0u8, 0xc2] {
        let mut bomb = small.clone();
        bomb[sof + 1] = marker;
        bomb[sof + 5..sof + 7].copy_from_slice(&9000u16.to_be_bytes());
        bomb[sof + 7..sof + 9].copy_from_slice(&9000u16.to_be_bytes());
        let e = decode_bytes(&bomb, "bomb.jpg").unwrap_err().to_string();
        assert!(
            e.contains("bomb.jpg")
                && e.contains("JPEG claims 9000×9000")
                && e.contains(&format!("the file of {} bytes", bomb.len())),
            "SOF {marker:#x}: {e}"
        );
    }
}

/// `convert` with the two checkpoints swapped is refused with a message that
/// suggests the swap (rule in `convert::merge::swapped_inputs`); the right order converts.
#[test]
fn convert_refuses_swapped_inputs() {
    let g = support::golden_dir();
    let d = tmp("swap");
    // Like the official SAM 2.1-HQ file: no `fuser.*`, in `{'model': sd}`.
    let no_fuser: Vec<_> = support::golden_weights(&support::golden_file("tiny_flash_seed7"))
        .into_iter()
        .filter(|(n, _, _)| !n.starts_with("fuser."))
        .collect();
    let layout = support::Layout {
        wrapper: Some("model".into()),
        ..Default::default()
    };
    let sam2_like = d.join("sam2_like.pt");
    std::fs::write(
        &sam2_like,
        support::synth_checkpoint(&no_fuser, &layout, &[], &[]),
    )
    .unwrap();
    let (sam2, msd, raw) = (
        g.join("tiny_seed7_sam2.pt"),
        g.join("tiny_seed7_samatcher_msd.ckpt"),
        g.join("tiny_seed7_samatcher_raw_bf16.ckpt"),
    );
    let cfg = support::config_file("tiny");
    let out = d.join("m.safetensors");
    let convert = |a: &Path, b: &Path| {
        run(
            &[
                "convert",
                "--sam2",
                a.to_str().unwrap(),
                "--samatcher",
                b.to_str().unwrap(),
                "-o",
                out.to_str().unwrap(),
                "--config",
                cfg.to_str().unwrap(),
            ],
            120,
        )
    };
    for (a, b) in [(&msd, &sam2), (&raw, &sam2), (&msd, &sam2_like)] {
        let o = convert(a, b);
        let hint = format!(
            "Did you mean `--sam2 {} --samatcher {}`?",
            b.display(),
            a.display()
        );
        assert!(
            !o.status.success()
                && stderr(&o).contains("look swapped")
                && stderr(&o).contains(&hint),
            "{} / {}: {}",
            a.display(),
            b.display(),
            stderr(&o)
        );
        assert!(!out.exists());
    }
    for b in [&msd, &raw] {
        let o = convert(&sam2, b);
        assert!(o.status.success(), "{}: {}", b.display(), stderr(&o));
        std::fs::remove_file(&out).unwrap();
    }
    std::fs::remove_dir_all(&d).ok();
}
