//! Helpers of the C ABI tests: the repository root, the golden model, the built libraries, the
//! command line run in-process (the reference the C ABI must equal).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

pub use samatcher::tensorio::golden as golden_data;

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The golden model file (tiny config, seeded weights, the official outputs inside), merged
/// from `tests/data/golden` into `$CARGO_TARGET_TMPDIR` (rewritten only when its bytes differ).
pub fn golden_model() -> PathBuf {
    static ONCE: std::sync::Mutex<Option<PathBuf>> = std::sync::Mutex::new(None);
    let mut g = ONCE.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(p) = &*g {
        return p.clone();
    }
    let dir = root().join("tests/data/golden");
    let read = |p: PathBuf| std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let bytes = golden_data::merge(
        &read(dir.join(golden_data::COMMON)),
        &read(dir.join("tiny_flash_seed7.safetensors")),
    )
    .expect("merge the golden halves");
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("capi-golden");
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join("tiny_flash_seed7.safetensors");
    if std::fs::read(&p).ok().as_deref() != Some(bytes.as_slice()) {
        let tmp = d.join(format!("golden.{}.tmp", std::process::id()));
        std::fs::write(&tmp, &bytes).unwrap();
        std::fs::rename(&tmp, &p).unwrap();
    }
    *g = Some(p.clone());
    p
}

/// The folder holding `libsamatcher_capi.{so,a}` (the test binary lives in its `deps/`).
pub fn lib_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let d = exe.parent().unwrap().parent().unwrap().to_path_buf();
    for f in ["libsamatcher_capi.so", "libsamatcher_capi.a"] {
        assert!(
            d.join(f).is_file(),
            "{} missing: run `cargo build -p samatcher-capi` before its tests (`cargo test` builds only the rlib)",
            d.join(f).display()
        );
    }
    d
}

/// A fresh temporary folder.
pub fn tmp(name: &str) -> PathBuf {
    let d =
        Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("capi-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `samatcher ARGS…`, in-process (the command line's own entry point).
pub fn cli(args: &[&str]) {
    use clap::Parser;
    let mut v = vec!["samatcher"];
    v.extend_from_slice(args);
    let c = samatcher::cli::Cli::try_parse_from(&v).unwrap_or_else(|e| panic!("{v:?}: {e}"));
    samatcher::cli::run(&c).unwrap_or_else(|e| panic!("{v:?}: {e}"));
}

/// Whether a GPU adapter opens; under `CI=true` a missing adapter is a failure, elsewhere the
/// GPU half of a test is skipped loudly.
pub fn gpu_available(test: &str) -> bool {
    match samatcher::gpu::Gpu::new(&samatcher::gpu::AdapterChoice::from_env().unwrap()) {
        Ok(_) => true,
        Err(e) => {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "{test}: no GPU adapter under CI=true: {e}"
            );
            eprintln!("SKIPPING the GPU half of {test}: {e}");
            false
        }
    }
}
