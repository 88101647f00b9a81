//! What a run writes: atomic files, staged pair folders, locks, resume rules, unique pair keys,
//! bounded threads and switches (README, "Output guarantees"). Each case runs the real binary
//! on the CPU backend with the seeded random tiny model; a full disk is simulated with a file
//! size limit (`RLIMIT_FSIZE`, SIGXFSZ ignored), so writes past it fail with EFBIG as on a full
//! file system, without root or a special mount.

mod support;

use std::path::Path;
use std::process::{Command, Output, Stdio};

use support::cli::*;

/// `samatcher ARGS` with optional environment and file-size limit, bounded in time.
fn exec(args: &[&str], env: &[(&str, &str)], fsize: Option<u64>) -> Output {
    let mut c = Command::new(EXE);
    c.args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for (k, v) in env {
        c.env(k, v);
    }
    #[cfg(unix)]
    if let Some(limit) = fsize {
        use std::os::unix::process::CommandExt;
        // SAFETY: only async-signal-safe calls between fork and exec.
        unsafe {
            c.pre_exec(move || {
                libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
                let r = libc::rlimit {
                    rlim_cur: limit,
                    rlim_max: limit,
                };
                if libc::setrlimit(libc::RLIMIT_FSIZE, &r) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
    #[cfg(not(unix))]
    assert!(fsize.is_none(), "file size limits need unix");
    wait_bounded(c.spawn().unwrap(), 300, &args.join(" "))
}

fn ok(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what} failed: {}\n{}",
        stderr(o),
        stdout(o)
    );
}

fn fails(o: &Output, needle: &str, what: &str) {
    assert!(
        !o.status.success(),
        "{what} must fail; stdout {}",
        stdout(o)
    );
    assert!(
        stderr(o).contains(needle),
        "{what}: expected `{needle}` in: {}",
        stderr(o)
    );
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Names in `dir` the engine makes only while writing (temporary files, stages, marks).
fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| {
            n.starts_with(".samatcher-tmp-")
                || n.starts_with(".samatcher-stage-")
                || n == ".samatcher-incomplete"
        })
        .collect()
}

fn snapshot(dir: &Path, names: &[&str]) -> Vec<Option<Vec<u8>>> {
    names
        .iter()
        .map(|n| std::fs::read(dir.join(n)).ok())
        .collect()
}

const PAIR: [&str; 4] = ["mask0.png", "mask1.png", "overlay.png", "result.json"];

/// The README's output guarantees for `forward`: its output never names an input, and a
/// failing write (a full disk) keeps the earlier output and leaves no temporary file.
#[test]
fn forward_keeps_inputs_and_earlier_output() {
    let d = tmp("forward");
    let model = tiny_model(&d, None);
    let img: Vec<f32> = (0..3 * 256 * 256)
        .map(|i| (i % 251) as f32 / 251.0)
        .collect();
    let t = |n: &str| (n.to_string(), vec![1, 3, 256, 256], img.clone());
    let bytes =
        samatcher::pipeline::output::f32_safetensors(&[t("input.img0"), t("input.img1")], None)
            .unwrap();
    let inputs = d.join("inputs.safetensors");
    std::fs::write(&inputs, &bytes).unwrap();
    let model_bytes = std::fs::read(&model).unwrap();
    let args = |out: &Path| {
        vec![
            "forward".to_string(),
            "--cpu".into(),
            "--model".into(),
            s(&model).into(),
            "--inputs".into(),
            s(&inputs).into(),
            "-o".into(),
            s(out).into(),
        ]
    };
    for (out, flag) in [
        (model.clone(), "--model"),
        (d.join(".").join("inputs.safetensors"), "--inputs"),
    ] {
        let a = args(&out);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        fails(&exec(&a, &[], None), flag, "forward -o <its input>");
    }
    assert_eq!(std::fs::read(&model).unwrap(), model_bytes);
    assert_eq!(std::fs::read(&inputs).unwrap(), bytes);
    // A full disk: the earlier output stays whole, no temporary file is left.
    let out = d.join("out.safetensors");
    std::fs::write(&out, b"EARLIER").unwrap();
    let a = args(&out);
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let o = exec(&a, &[], Some(4096));
    assert!(!o.status.success(), "a write past the size limit must fail");
    assert_eq!(std::fs::read(&out).unwrap(), b"EARLIER");
    assert_eq!(leftovers(&d), Vec::<String>::new());
    ok(&exec(&a, &[], None), "forward");
    assert_ne!(std::fs::read(&out).unwrap(), b"EARLIER");
    assert_eq!(leftovers(&d), Vec::<String>::new());
    std::fs::remove_dir_all(&d).ok();
}

/// Single-pair `covis`: a failed run keeps the earlier result whole (staged folder), an
/// incomplete or mixed folder is refused by `match --masks`, a stale `raw.safetensors` goes
/// when the new result has none, and a second writer of the folder is refused.
#[test]
fn single_pair_folders_are_staged_locked_and_checked() {
    let d = tmp("single");
    let model = tiny_model(&d, None);
    for (n, seed) in [("a.png", 1), ("b.png", 2), ("c.png", 3)] {
        png(&d.join(n), 64, 48, seed);
    }
    let out = d.join("pair");
    let covis = |i0: &str, i1: &str, raw: bool, fsize: Option<u64>| {
        let (p0, p1) = (d.join(i0), d.join(i1));
        let mut a = vec![
            "covis",
            "--cpu",
            "--model",
            s(&model),
            s(&p0),
            s(&p1),
            "-o",
            s(&out),
        ];
        if raw {
            a.push("--raw");
        }
        exec(&a, &[], fsize)
    };
    ok(&covis("a.png", "b.png", true, None), "covis --raw");
    assert!(out.join("raw.safetensors").is_file());
    let first = snapshot(&out, &PAIR);
    // A full disk while writing the new result: the old one stays, whole and consistent.
    let o = covis("a.png", "c.png", false, Some(2048));
    assert!(!o.status.success(), "covis past the size limit must fail");
    assert_eq!(
        snapshot(&out, &PAIR),
        first,
        "the earlier result was touched"
    );
    assert_eq!(leftovers(&out), Vec::<String>::new());
    // The new result replaces the old entirely, raw.safetensors of the --raw run included.
    ok(&covis("a.png", "c.png", false, None), "covis");
    assert!(
        !out.join("raw.safetensors").exists(),
        "stale raw.safetensors kept"
    );
    let rj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap();
    assert!(rj["views"][1]["image"].as_str().unwrap().ends_with("c.png"));
    assert_eq!(rj["precision"], "f32");
    assert_eq!(rj["run"]["raw"], false);
    let m = |dir: &Path| {
        let (p0, p1) = (d.join("a.png"), d.join("c.png"));
        let mo = d.join("m");
        exec(
            &["match", s(&p0), s(&p1), "--masks", s(dir), "-o", s(&mo)],
            &[],
            None,
        )
    };
    ok(&m(&out), "match --masks on a complete folder");
    // A folder marked incomplete (a run killed while swapping files) is refused.
    std::fs::write(out.join(".samatcher-incomplete"), b"1").unwrap();
    fails(
        &m(&out),
        "incomplete",
        "match --masks on an incomplete folder",
    );
    std::fs::remove_file(out.join(".samatcher-incomplete")).unwrap();
    // Files of two results mixed (mask0 of another run) are refused.
    let keep = std::fs::read(out.join("mask0.png")).unwrap();
    std::fs::write(out.join("mask0.png"), first[0].as_ref().unwrap()).unwrap();
    fails(&m(&out), "not the file", "match --masks on a mixed folder");
    std::fs::write(out.join("mask0.png"), keep).unwrap();
    // Two writers of one folder: the second is refused, naming the holder.
    let held = samatcher::pipeline::output::PairDir::lock(&out).unwrap();
    fails(
        &covis("a.png", "b.png", false, None),
        "another samatcher process",
        "a second covis into a locked folder",
    );
    drop(held);
    std::fs::remove_dir_all(&d).ok();
}

/// Batch resume: every option that changes a result is compared; `--raw` recomputes; another
/// image root or an edited image is another run; CR-only pair files with a BOM read every line;
/// long stems fit a file name.
#[test]
fn batch_resume_compares_every_option() {
    let d = tmp("resume");
    let model = tiny_model(&d, None);
    let imgs = d.join("imgs");
    std::fs::create_dir_all(&imgs).unwrap();
    let long = "l".repeat(200) + ".png";
    for (i, n) in ["1.png", "2.png", long.as_str()].iter().enumerate() {
        png(&imgs.join(n), 40 + i as u32, 30, i as u32);
    }
    let pairs = d.join("pairs.txt");
    std::fs::write(&pairs, format!("\u{feff}1.png 2.png\r2.png {long}\r")).unwrap();
    let out = d.join("out");
    let batch = |root: &Path, extra: &[&str]| {
        let mut a = vec![
            "covis",
            "--cpu",
            "--model",
            s(&model),
            "--pairs",
            s(&pairs),
            "--images",
            s(root),
            "-o",
            s(&out),
        ];
        a.extend_from_slice(extra);
        exec(&a, &[], None)
    };
    let o = batch(&imgs, &[]);
    ok(&o, "batch");
    assert!(
        stdout(&o).contains("2 done now, 0 already done"),
        "{}",
        stdout(&o)
    );
    let o = batch(&imgs, &[]);
    ok(&o, "resume");
    assert!(stdout(&o).contains("0 done now, 2 already done"));
    for (extra, what) in [(&["--stride", "8"][..], "stride"), (&["--bgr"][..], "bgr")] {
        fails(&batch(&imgs, extra), what, what);
    }
    // The same files under another root are another run.
    let other = d.join("copy");
    std::fs::create_dir_all(&other).unwrap();
    for e in std::fs::read_dir(&imgs).unwrap().flatten() {
        std::fs::copy(e.path(), other.join(e.file_name())).unwrap();
    }
    fails(&batch(&other, &[]), "image_root", "another --images root");
    // --raw asks for more than was written: computed again.
    let o = batch(&imgs, &["--raw"]);
    ok(&o, "resume --raw");
    assert!(stdout(&o).contains("2 done now"), "{}", stdout(&o));
    // An image edited after its result was written.
    png(&imgs.join("1.png"), 40, 30, 9);
    fails(&batch(&imgs, &[]), "image_sha256", "an edited image");
    std::fs::remove_dir_all(&d).ok();
}

fn pair_line(n0: &str, n1: &str, tx: f32) -> String {
    format!("{n0} {n1} 500 0 320 0 500 240 0 0 1 500 0 320 0 500 240 0 0 1 1 0 0 {tx} 0 1 0 0 0 0 1 0 0 0 0 1\n")
}

/// Pairs from different folders with equal stems (`scene*/color/<n>.png`) never share a file:
/// `eval --save-matches` names match files by the unique pair key, and `--matcher file` reads a
/// stem-named file only for a pair whose stems no other pair shares. `match --pairs` refuses
/// two lines naming one pair with different poses.
#[test]
fn pair_files_are_named_by_the_unique_key() {
    let d = tmp("keys");
    let ex = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/images");
    let imgs = d.join("imgs");
    for (scene, a, b) in [
        ("s0", "slambook_1", "slambook_3"),
        ("s1", "slambook_3", "slambook_1"),
    ] {
        let c = imgs.join(scene).join("color");
        std::fs::create_dir_all(&c).unwrap();
        std::fs::copy(ex.join(format!("{a}.png")), c.join("1.png")).unwrap();
        std::fs::copy(ex.join(format!("{b}.png")), c.join("2.png")).unwrap();
    }
    let pairs = d.join("pairs.txt");
    std::fs::write(
        &pairs,
        pair_line("s0/color/1.png", "s0/color/2.png", 1.0)
            + &pair_line("s1/color/1.png", "s1/color/2.png", 1.0),
    )
    .unwrap();
    let out = d.join("eval");
    let eval = |extra: &[&str], out: &Path| {
        let mut a = vec![
            "eval",
            "--pairs",
            s(&pairs),
            "--images",
            s(&imgs),
            "--resize",
            "320",
            "-o",
            s(out),
        ];
        a.extend_from_slice(extra);
        exec(&a, &[], None)
    };
    let o = eval(&["--save-matches"], &out);
    assert!(
        !stderr(&o).contains("No such file") && out.join("metrics.json").is_file(),
        "{}",
        stderr(&o)
    );
    let method = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .find(|e| e.path().is_dir())
        .unwrap()
        .path();
    let files: Vec<String> = std::fs::read_dir(&method)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".json"))
        .collect();
    let k0 = samatcher::fsutil::pair_key("s0/color/1.png", "s0/color/2.png");
    let k1 = samatcher::fsutil::pair_key("s1/color/1.png", "s1/color/2.png");
    assert!(
        files.contains(&format!("{k0}.json")) && files.contains(&format!("{k1}.json")),
        "{files:?}"
    );
    assert_ne!(
        std::fs::read(method.join(format!("{k0}.json"))).unwrap(),
        std::fs::read(method.join(format!("{k1}.json"))).unwrap()
    );
    // A stem-named match file is ambiguous here: neither pair reads it.
    let md = d.join("matches");
    std::fs::create_dir_all(&md).unwrap();
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/opencv_matches/1-2.json"),
        md.join("1-2.json"),
    )
    .unwrap();
    let o = eval(&["--matcher", "file", "--matches", s(&md)], &d.join("e2"));
    assert!(!o.status.success());
    let fl = std::fs::read_to_string(d.join("e2/eval-failures.txt")).unwrap();
    assert!(fl.contains(&k0) && fl.contains(&k1), "{fl}");
    // With one pair only, the stem-named file is that pair's.
    std::fs::write(&pairs, pair_line("s0/color/1.png", "s0/color/2.png", 1.0)).unwrap();
    ok(
        &eval(&["--matcher", "file", "--matches", s(&md)], &d.join("e3")),
        "eval --matcher file with a stem-named file",
    );
    // match --pairs: two lines for one pair with different poses are an error; equal ones not.
    let (i0, i1) = (imgs.join("s0/color/1.png"), imgs.join("s0/color/2.png"));
    let mo = d.join("m");
    let m = || {
        exec(
            &[
                "match",
                s(&i0),
                s(&i1),
                "--pairs",
                s(&pairs),
                "--images",
                s(&imgs),
                "-o",
                s(&mo),
            ],
            &[],
            None,
        )
    };
    let l = pair_line("s0/color/1.png", "s0/color/2.png", 1.0);
    std::fs::write(&pairs, l.clone() + &l).unwrap();
    ok(&m(), "match --pairs with a repeated identical line");
    std::fs::write(
        &pairs,
        l + &pair_line("s0/color/1.png", "s0/color/2.png", 2.0),
    )
    .unwrap();
    fails(
        &m(),
        "pairs 1 and 2",
        "match --pairs with conflicting lines",
    );
    std::fs::remove_dir_all(&d).ok();
}

/// `eval` and `match` outputs are atomic: a full disk keeps the earlier files and leaves no
/// temporary file.
#[test]
fn eval_and_match_outputs_survive_a_full_disk() {
    let d = tmp("evalfull");
    let ex = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/images");
    let pairs = d.join("pairs.txt");
    std::fs::write(&pairs, pair_line("slambook_1.png", "slambook_3.png", 1.0)).unwrap();
    let out = d.join("eval");
    std::fs::create_dir_all(&out).unwrap();
    for n in ["metrics.md", "metrics.json"] {
        std::fs::write(out.join(n), b"EARLIER").unwrap();
    }
    let o = exec(
        &[
            "eval",
            "--pairs",
            s(&pairs),
            "--images",
            s(&ex),
            "--resize",
            "320",
            "-o",
            s(&out),
        ],
        &[],
        Some(64),
    );
    assert!(!o.status.success(), "eval past the size limit must fail");
    for n in ["metrics.md", "metrics.json"] {
        assert_eq!(std::fs::read(out.join(n)).unwrap(), b"EARLIER", "{n}");
    }
    assert_eq!(leftovers(&out), Vec::<String>::new());
    let mo = d.join("m");
    std::fs::create_dir_all(&mo).unwrap();
    std::fs::write(mo.join("matches.json"), b"EARLIER").unwrap();
    let (i0, i1) = (ex.join("slambook_1.png"), ex.join("slambook_3.png"));
    let o = exec(&["match", s(&i0), s(&i1), "-o", s(&mo)], &[], Some(64));
    assert!(!o.status.success(), "match past the size limit must fail");
    assert_eq!(std::fs::read(mo.join("matches.json")).unwrap(), b"EARLIER");
    assert_eq!(leftovers(&mo), Vec::<String>::new());
    std::fs::remove_dir_all(&d).ok();
}

/// One parser per variable, used by every command: bad or unbounded values are errors naming
/// the variable.
#[test]
fn thread_counts_and_switches_are_checked_everywhere() {
    let d = tmp("env");
    let model = tiny_model(&d, None);
    png(&d.join("a.png"), 40, 30, 1);
    png(&d.join("b.png"), 40, 30, 2);
    let (a, b, o) = (d.join("a.png"), d.join("b.png"), d.join("o"));
    let covis = [
        "covis",
        "--cpu",
        "--model",
        s(&model),
        s(&a),
        s(&b),
        "-o",
        s(&o),
    ];
    for (k, v) in [
        ("SAMATCHER_THREADS", "many"),
        ("SAMATCHER_THREADS", "100000"),
        ("SAMATCHER_THREADS", "0"),
        ("SAMATCHER_PRECOMPILE", "maybe"),
    ] {
        fails(
            &exec(&covis, &[(k, v)], None),
            k,
            &format!("covis with {k}={v}"),
        );
    }
    ok(
        &exec(
            &covis,
            &[("SAMATCHER_THREADS", "1"), ("SAMATCHER_PRECOMPILE", "0")],
            None,
        ),
        "covis with good values",
    );
    fails(
        &exec(
            &[
                "bench",
                "--cpu-only",
                "--model",
                "random",
                "--threads",
                "100000",
            ],
            &[],
            None,
        ),
        "more than this machine can use",
        "bench --threads 100000",
    );
    std::fs::remove_dir_all(&d).ok();
}
