//! The README walked as a new user would: its Quickstart, Python and C snippets (fenced blocks
//! marked `<!-- readme-test: NAME -->`) run as written in a fresh folder with the test model
//! (`samatcher make-test-model`), their output compared with the README's (numbers aside). The
//! `cargo …` build lines are skipped (the harness built everything); `samatcher` is the binary
//! under test, put first on `PATH`. Python runs where a `samatcher` module imports
//! (`SAMATCHER_PYTHON`, else `python3`; scripts/test.sh points it at its venv), C where the C
//! ABI library is built next to the binary (capi/tests/c_example.rs runs the C lines after
//! building it); otherwise each prints why it skipped. All on the CPU backend where no real GPU
//! exists (the README's default), a few seconds in all.

#[path = "support/readme.rs"]
mod readme;
mod support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use support::cli::{wait_bounded, EXE};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A fresh folder with the repository's `examples/` linked in and `bin/samatcher` = the
/// binary under test.
fn workdir(name: &str) -> PathBuf {
    let d = support::tmpdir(name);
    readme::link(&d, "examples", &repo().join("examples"));
    readme::link(&d, "bin/samatcher", Path::new(EXE));
    d
}

fn path_with(dir: &Path) -> std::ffi::OsString {
    let mut p = std::ffi::OsString::from(dir.join("bin"));
    if let Some(old) = std::env::var_os("PATH") {
        p.push(":");
        p.push(old);
    }
    p
}

fn run_in(dir: &Path, prog: &str, args: &[&str], what: &str) -> Output {
    let child = Command::new(prog)
        .args(args)
        .current_dir(dir)
        .env("PATH", path_with(dir))
        // A user's shell: the README's default device choice, not the test harness's.
        .env_remove("SAMATCHER_BACKEND")
        .env_remove("SAMATCHER_ADAPTER")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{what}: {prog}: {e}"));
    wait_bounded(child, 300, what)
}

fn text(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr)
}

fn ok(o: &Output, what: &str) -> String {
    let t = text(o);
    assert!(o.status.success(), "{what} failed ({}):\n{t}", o.status);
    t
}

/// The test model of the Quickstart in `dir` (`tiny.safetensors`).
fn test_model(dir: &Path) {
    ok(
        &run_in(
            dir,
            EXE,
            &["make-test-model", "-o", "tiny.safetensors"],
            "make-test-model",
        ),
        "make-test-model",
    );
}

#[test]
fn output_shapes_ignore_numbers_and_blanks() {
    use readme::{script, shape};
    assert_eq!(shape("  box [1.5, -2]  x"), shape("box [13.25, 7] x"));
    assert_eq!(shape("mask0.png"), "mask#.png");
    assert_ne!(shape("view 0: a"), shape("view 0: b"));
    assert_eq!(script("a \\\n  b\ncargo build\nc\n"), "a  b\nc\n");
}

#[test]
fn quickstart_runs_as_written() {
    let md = readme::readme();
    let block = readme::block(&md, "quickstart");
    assert!(
        block.contains("cargo build --release") && block.contains("samatcher covis"),
        "the Quickstart builds and runs covis:\n{block}"
    );
    let d = workdir("readme-quickstart");
    let o = run_in(
        &d,
        "bash",
        &["-euo", "pipefail", "-c", &readme::script(&block)],
        "the Quickstart",
    );
    let out = ok(&o, "the Quickstart");
    println!("{out}");
    for f in ["mask0.png", "mask1.png", "overlay.png", "result.json"] {
        assert!(d.join("out").join(f).is_file(), "out/{f} missing:\n{out}");
    }
    // Machine-dependent lines: the backend choice and the header naming the adapter.
    readme::check_output(
        "Quickstart",
        &readme::block(&md, "quickstart-output"),
        &out,
        |l| l.starts_with("backend:") || l.contains(" → "),
    );
}

/// Where the Python snippet can run: `SAMATCHER_PYTHON` (must import `samatcher`), else
/// `python3` if it imports it.
fn python() -> Option<String> {
    let explicit = std::env::var("SAMATCHER_PYTHON")
        .ok()
        .filter(|s| !s.is_empty());
    let py = explicit.clone().unwrap_or_else(|| "python3".into());
    let imports = Command::new(&py)
        .args(["-c", "import samatcher"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    match (imports, explicit) {
        (true, _) => Some(py),
        (false, Some(p)) => panic!("SAMATCHER_PYTHON={p} cannot import samatcher"),
        (false, None) => {
            eprintln!(
                "\n*** SKIP the README's Python snippet: `python3 -c 'import samatcher'` fails \
                 (install the wheel: pip install ./python; scripts/test.sh runs it with its venv \
                 through SAMATCHER_PYTHON) ***\n"
            );
            None
        }
    }
}

#[test]
fn python_snippet_runs_as_written() {
    let md = readme::readme();
    let block = readme::block(&md, "python");
    let expected = readme::block(&md, "python-output");
    let Some(py) = python() else { return };
    let d = workdir("readme-python");
    test_model(&d);
    std::fs::write(d.join("snippet.py"), &block).unwrap();
    let out = ok(
        &run_in(&d, &py, &["snippet.py"], "the README's Python snippet"),
        "the README's Python snippet",
    );
    println!("{out}");
    readme::check_output("Python snippet", &expected, &out, |_| false);
    // A model that fits no config: a short exception naming the fix (RuntimeError today: the
    // binding maps weight errors so).
    readme::odd_model(&d.join("odd.safetensors"));
    let probe = "import samatcher\ntry:\n    samatcher.Model('odd.safetensors', device='cpu')\n    print('LOADED')\nexcept Exception as e:\n    print(len(str(e)))\n    print(e)\n";
    let t = ok(
        &run_in(&d, &py, &["-c", probe], "Python: odd model"),
        "Python: odd model",
    );
    let n: usize = t
        .lines()
        .next()
        .unwrap_or("")
        .trim()
        .parse()
        .unwrap_or(usize::MAX);
    assert!(
        n < 2048 && t.contains("--config FILE") && t.contains("config="),
        "{t}"
    );
}

/// The C library built next to the binary under test (`cargo build -p samatcher-capi`).
fn capi_lib_dir() -> Option<PathBuf> {
    let dir = Path::new(EXE).parent()?.to_path_buf();
    if dir.join("libsamatcher_capi.so").is_file() {
        return Some(dir);
    }
    eprintln!(
        "\n*** SKIP the README's C lines here: no {} (cargo build -p samatcher-capi builds it; \
         capi/tests/c_example.rs runs these lines after building it) ***\n",
        dir.join("libsamatcher_capi.so").display()
    );
    None
}

#[test]
fn c_lines_run_as_written() {
    let md = readme::readme();
    let block = readme::block(&md, "c");
    let expected = readme::block(&md, "c-output");
    assert!(
        block.contains("cargo build -p samatcher-capi --release") && block.contains("-Wl,-rpath,"),
        "the C lines build the library and record its folder:\n{block}"
    );
    let Some(lib) = capi_lib_dir() else { return };
    if Command::new("cc").arg("--version").output().is_err() {
        assert!(std::env::var_os("CI").is_none(), "no cc under CI");
        eprintln!("\n*** SKIP the README's C lines: no cc ***\n");
        return;
    }
    let d = workdir("readme-c");
    readme::link(&d, "include", &repo().join("include"));
    readme::link(&d, "target/release", &lib);
    test_model(&d);
    let out = ok(
        &run_in(
            &d,
            "bash",
            &["-euo", "pipefail", "-c", &readme::script(&block)],
            "the README's C lines",
        ),
        "the README's C lines",
    );
    println!("{out}");
    readme::check_output("C lines", &expected, &out, |l| l.starts_with("samatcher "));
}

/// A model file that fits no shipped config and carries none: the CLI's error is short (under
/// 2 kB on stderr), says what was assumed and names the fix; the same file without its
/// metadata but with the tiny shapes loads (recognised).
#[test]
fn a_model_without_a_fitting_config_is_a_short_error_naming_the_fix() {
    let d = workdir("readme-odd");
    readme::odd_model(&d.join("odd.safetensors"));
    let o = run_in(
        &d,
        EXE,
        &[
            "covis",
            "--cpu",
            "--model",
            "odd.safetensors",
            "examples/images/slambook_1.png",
            "examples/images/slambook_3.png",
            "-o",
            "out",
        ],
        "covis on odd weights",
    );
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "{err}");
    assert!(err.len() < 2048, "{} bytes of stderr:\n{err}", err.len());
    assert!(
        err.contains("official config, assumed")
            && err.contains(" more")
            && err.contains("--config FILE"),
        "{err}"
    );
    // The tiny weights without metadata: recognised, loaded, run.
    readme::bare_model(&d.join("bare.safetensors"), false);
    let o = run_in(
        &d,
        EXE,
        &[
            "covis",
            "--cpu",
            "--model",
            "bare.safetensors",
            "examples/images/slambook_1.png",
            "examples/images/slambook_3.png",
            "-o",
            "out",
        ],
        "covis on bare tiny weights",
    );
    ok(&o, "covis on tiny weights without config metadata");
}
