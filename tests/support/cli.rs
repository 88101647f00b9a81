//! Helpers of the tests that run the `samatcher` binary: temporary folders, bounded waits (a
//! hang fails the test), the seeded random tiny model as a file, small test images.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use samatcher::model::random::random_weights;
use samatcher::model::{Config, SingleAttn};

/// The binary under test (only test targets of the root crate see it).
pub const EXE: &str = env!("CARGO_BIN_EXE_samatcher");

/// A fresh, empty temporary folder for one test ([`super::tmpdir`]).
pub fn tmp(name: &str) -> PathBuf {
    super::tmpdir(name)
}

/// Waits for `child` at most `secs`; a hang is a test failure (the child is killed).
pub fn wait_bounded(mut child: Child, secs: u64, what: &str) -> Output {
    let t0 = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            return child.wait_with_output().unwrap();
        }
        if t0.elapsed() > Duration::from_secs(secs) {
            let _ = child.kill();
            let o = child.wait_with_output().unwrap();
            panic!(
                "{what}: still running after {secs} s (a hang); stderr: {}",
                String::from_utf8_lossy(&o.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

pub fn run(args: &[&str], secs: u64) -> Output {
    let child = Command::new(EXE)
        .args(args)
        .env("SAMATCHER_BACKEND", "vulkan")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_bounded(child, secs, &args.join(" "))
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn fails_with(args: &[&str], needle: &str) {
    let o = run(args, 60);
    assert!(
        !o.status.success(),
        "{args:?} must fail; stdout {}",
        stdout(&o)
    );
    assert!(
        stderr(&o).contains(needle),
        "{args:?}: expected `{needle}` in: {}",
        stderr(&o)
    );
}

pub fn tiny_cfg() -> Config {
    Config::from_json(include_str!("../../configs/tiny.json")).unwrap()
}

/// The seeded random tiny model as a safetensors file (optionally with one poisoned weight).
pub fn tiny_model(dir: &Path, poison: Option<f32>) -> PathBuf {
    let cfg = tiny_cfg();
    let f = random_weights(&cfg, 7, SingleAttn::Dot).unwrap();
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (i, n) in f.names().enumerate() {
        let mut t = f.get(n).unwrap().unwrap();
        if i == 3 {
            if let Some(v) = poison {
                t.data[0] = v;
            }
        }
        tensors.push((
            n.to_string(),
            t.shape.clone(),
            t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ));
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    let path = dir.join(if poison.is_some() {
        "poisoned.safetensors"
    } else {
        "tiny.safetensors"
    });
    safetensors::serialize_to_file(views, Some(f.metadata().clone()), &path).unwrap();
    path
}

pub fn png(path: &Path, w: u32, h: u32, seed: u32) {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x * 7 + seed * 31) as u8,
            (y * 5 + seed * 17) as u8,
            ((x ^ y) + seed) as u8,
        ])
    });
    img.save(path).unwrap();
}
