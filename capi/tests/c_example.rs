//! `examples/c/covis.c` compiled with the system C compiler against the cdylib, run on the
//! bundled slambook frames with the golden model, its printed boxes checked against the Rust
//! API; the README's C lines run as written; a C++ program including the header, linked
//! against the staticlib, run too.

mod common;
#[path = "../../tests/support/readme.rs"]
mod readme;

use samatcher::pipeline::{CovisOpts, Device, Session};
use std::path::Path;
use std::process::Command;

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{text}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

/// The lines covis.c prints for a pair, from the Rust API (timings left out).
fn expected(model: &Path, p0: &Path, p1: &Path, device: &str) -> Vec<String> {
    let s = Session::open(model, None, &Device::parse(device).unwrap()).unwrap();
    let (c, _) = s.covis_paths(p0, p1, &CovisOpts::default()).unwrap();
    let mut lines = vec![format!(
        "samatcher {} on {} ({}), model input {}",
        env!("CARGO_PKG_VERSION"),
        s.adapter(),
        s.backend(),
        s.image_size()
    )];
    for (v, r) in c.post.views.iter().enumerate() {
        let b = r.model_box.to_array();
        let rb = r.refined_box.to_array();
        let on = r
            .soft
            .data
            .iter()
            .filter(|&&p| (p.clamp(0.0, 1.0) * 255.0).round() > 127.0)
            .count();
        lines.push(format!(
            "view {v}: {}x{} box [{:.3}, {:.3}, {:.3}, {:.3}] refined [{:.3}, {:.3}, {:.3}, {:.3}] iou {:.4} mask>0.5 {on} px",
            r.meta.orig_w, r.meta.orig_h, b[0], b[1], b[2], b[3], rb[0], rb[1], rb[2], rb[3],
            r.scores.iou_selected
        ));
    }
    lines.push(format!("degenerate {}", c.post.degenerate as i32));
    lines
}

fn check(printed: &str, want: &[String], device: &str) {
    println!("covis.c on {device}:\n{printed}");
    let got: Vec<&str> = printed.lines().collect();
    assert_eq!(got.len(), want.len(), "{printed}");
    for (g, w) in got.iter().zip(want) {
        if w.starts_with("degenerate") {
            assert!(g.starts_with(&format!("{w}, total ")), "{g} vs {w}");
        } else {
            assert_eq!(g, w);
        }
    }
}

#[test]
fn c_example_prints_the_rust_boxes() {
    let root = common::root();
    let lib = common::lib_dir();
    let d = common::tmp("c-example");
    let exe = d.join("covis");
    run(Command::new("cc")
        .args(["-std=c99", "-Wall", "-Wextra", "-Werror", "-I"])
        .arg(root.join("include"))
        .arg(root.join("examples/c/covis.c"))
        .arg("-L")
        .arg(&lib)
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .args(["-lsamatcher_capi", "-o"])
        .arg(&exe));
    let model = common::golden_model();
    let imgs = root.join("examples/images");
    let (p0, p1) = (imgs.join("slambook_1.png"), imgs.join("slambook_3.png"));
    let mut devices = vec!["cpu"];
    if common::gpu_available("c_example_prints_the_rust_boxes") {
        devices.push("gpu");
    }
    for dev in devices {
        let out = run(Command::new(&exe).arg(&model).arg(&p0).arg(&p1).arg(dev));
        check(&out, &expected(&model, &p0, &p1, dev), dev);
    }
    // Errors reach the C program as a code and the engine's message.
    let out = Command::new(&exe)
        .arg("/nonexistent/model.safetensors")
        .arg(&p0)
        .arg(&p1)
        .arg("cpu")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("samatcher_open failed (3)") && err.contains("/nonexistent/model.safetensors"),
        "{err}"
    );
    // An image that does not load: the program frees what it holds, then prints the message
    // (the cleanup calls leave it in place).
    let out = Command::new(&exe)
        .arg(&model)
        .arg(&p0)
        .arg("/nonexistent/frame.png")
        .arg("cpu")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("samatcher_load_rgb8 failed (3)") && err.contains("/nonexistent/frame.png"),
        "{err}"
    );
}

/// The README's C block (build the library, compile covis.c with an rpath, run it) as written
/// in a fresh folder holding the Quickstart's test model, `target/release` standing for the
/// library folder of this build; its output compared with the README's (numbers aside). Then
/// a model that fits no config: `samatcher_last_error` is short (< 2 kB) and names the fix.
#[test]
fn readme_c_lines_run_as_written() {
    let md = readme::readme();
    let block = readme::block(&md, "c");
    let expected = readme::block(&md, "c-output");
    let root = common::root();
    let d = common::tmp("readme-c");
    readme::link(&d, "include", &root.join("include"));
    readme::link(&d, "examples", &root.join("examples"));
    readme::link(&d, "target/release", &common::lib_dir());
    let model = d.join("tiny.safetensors");
    common::cli(&["make-test-model", "-o", model.to_str().unwrap()]);
    let out = run(Command::new("bash")
        .args(["-euo", "pipefail", "-c", &readme::script(&block)])
        // A user's shell: the README's default device choice, not the test harness's.
        .env_remove("SAMATCHER_BACKEND")
        .env_remove("SAMATCHER_ADAPTER")
        .current_dir(&d));
    println!("README C lines:\n{out}");
    readme::check_output("the README's C lines", &expected, &out, |l| {
        l.starts_with("samatcher ")
    });
    readme::odd_model(&d.join("odd.safetensors"));
    let o = Command::new(d.join("covis"))
        .args(["odd.safetensors", "examples/images/slambook_1.png"])
        .args(["examples/images/slambook_3.png", "cpu"])
        .current_dir(&d)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.len() < 2048, "{} bytes: {err}", err.len());
    assert!(
        err.contains("official config, assumed") && err.contains("samatcher_open(path"),
        "{err}"
    );
}

const CPP: &str = r#"
#include <cstdio>
#include <cstring>
#include "samatcher.h"

int main() {
    samatcher_model *m = nullptr;
    int rc = samatcher_open("/nonexistent.safetensors", nullptr, "cpu", &m);
    if (rc != SAMATCHER_ERR_NOT_FOUND || m != nullptr) return 10;
    if (std::strstr(samatcher_last_error(), "/nonexistent.safetensors") == nullptr) return 11;
    rc = samatcher_open("x", nullptr, "tpu", &m);
    if (rc != SAMATCHER_ERR_ARGUMENT) return 12;
    samatcher_covis_options o;
    samatcher_covis_options_init(&o);
    if (o.stride != 1 || o.bgr != 0) return 13;
    samatcher_close(nullptr);
    std::printf("samatcher %s from C++: ok\n", samatcher_version());
    return 0;
}
"#;

#[test]
fn cpp_includes_the_header_and_links_the_staticlib() {
    if Command::new("c++").arg("--version").output().is_err() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "no C++ compiler under CI=true (.ci/run installs g++)"
        );
        eprintln!("SKIPPING: no c++ compiler");
        return;
    }
    let root = common::root();
    let lib = common::lib_dir();
    let d = common::tmp("cpp");
    let src = d.join("smoke.cpp");
    std::fs::write(&src, CPP).unwrap();
    let exe = d.join("smoke");
    run(Command::new("c++")
        .args(["-std=c++11", "-Wall", "-Wextra", "-Werror", "-I"])
        .arg(root.join("include"))
        .arg(&src)
        .arg(lib.join("libsamatcher_capi.a"))
        .args([
            "-Wl,--gc-sections",
            "-lpthread",
            "-ldl",
            "-lm",
            "-lrt",
            "-lgcc_s",
            "-o",
        ])
        .arg(&exe));
    let out = run(&mut Command::new(&exe));
    assert!(out.contains("from C++: ok"), "{out}");
    println!("{out}");
}
