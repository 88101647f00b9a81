//! The README's runnable snippets: fenced blocks marked `<!-- readme-test: NAME -->` on the line
//! before them (a missing mark or block is a test failure: the README drifted), turned into
//! scripts run as written, and their outputs compared with the README's, numbers aside. Shared
//! by `tests/readme.rs` and `capi/tests/c_example.rs` (included there by `#[path]`).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// The repository's README.md.
pub fn readme() -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md");
    let p = if p.is_file() {
        p
    } else {
        // capi/: the README is one folder up.
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../README.md")
    };
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The body of the fenced block right after `<!-- readme-test: NAME -->`.
pub fn block(readme: &str, name: &str) -> String {
    let mark = format!("<!-- readme-test: {name} -->");
    let mut lines = readme.lines();
    lines
        .by_ref()
        .find(|l| l.trim() == mark)
        .unwrap_or_else(|| panic!("README.md has no `{mark}` (the README drifted from its test)"));
    let open = lines.next().unwrap_or_default();
    assert!(
        open.trim_start().starts_with("```"),
        "README.md: `{mark}` must be followed by a fenced block, found `{open}`"
    );
    let mut body = Vec::new();
    for l in lines {
        if l.trim_start().starts_with("```") {
            return body.join("\n") + "\n";
        }
        body.push(l);
    }
    panic!("README.md: the block after `{mark}` is not closed");
}

/// A shell block as one script, as written, except its `cargo …` commands (the build the test
/// harness has already done): continuation lines joined first.
pub fn script(block: &str) -> String {
    let mut joined: Vec<String> = Vec::new();
    let mut cont = false;
    for l in block.lines() {
        if cont {
            let last = joined.last_mut().expect("a continued line");
            last.push(' ');
            last.push_str(l.trim());
        } else {
            joined.push(l.to_string());
        }
        cont = joined.last().is_some_and(|l| l.ends_with('\\'));
        if cont {
            let last = joined.last_mut().unwrap();
            last.pop();
        }
    }
    joined
        .into_iter()
        .filter(|l| !l.trim_start().starts_with("cargo "))
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}

/// A line with every number (`-12`, `3.5`) replaced by `#` and blanks collapsed: output lines
/// compare by their shape, so the README's numbers (timings, random-model boxes) need not be
/// reproduced to the digit.
pub fn shape(line: &str) -> String {
    let mut out = String::new();
    let mut chars = line.trim().chars().peekable();
    while let Some(c) = chars.next() {
        if c.is_ascii_digit() {
            if out.ends_with('-') {
                out.pop();
            }
            while let Some(&d) = chars.peek() {
                if d.is_ascii_digit() {
                    chars.next();
                } else if d == '.' {
                    let mut ahead = chars.clone();
                    ahead.next();
                    if ahead.peek().is_some_and(|x| x.is_ascii_digit()) {
                        chars.next();
                    } else {
                        break;
                    }
                } else {
                    break;
                }
            }
            out.push('#');
        } else if c.is_whitespace() {
            if !out.ends_with(' ') {
                out.push(' ');
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// Every line of the README's `expected` output (but those `skip` names: machine-dependent
/// ones) has a line of the same [`shape`] in `actual`; the failure lists what is missing.
pub fn check_output(what: &str, expected: &str, actual: &str, skip: impl Fn(&str) -> bool) {
    let got: Vec<String> = actual.lines().map(shape).collect();
    let missing: Vec<&str> = expected
        .lines()
        .filter(|l| !l.trim().is_empty() && !skip(l))
        .filter(|l| !got.contains(&shape(l)))
        .collect();
    assert!(
        missing.is_empty(),
        "{what}: the README's output lines {missing:#?} have no counterpart (numbers aside) in \
         what the snippet printed:\n{actual}"
    );
}

/// `dir/name` → `target`, a symbolic link (the snippets' relative paths into the repository).
pub fn link(dir: &Path, name: &str, target: &Path) -> PathBuf {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        std::fs::create_dir_all(parent).unwrap();
    }
    #[cfg(unix)]
    std::os::unix::fs::symlink(target, &p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    #[cfg(not(unix))]
    panic!("the README tests need symbolic links (unix)");
    p
}

/// The seeded tiny test model (`make-test-model`'s weights) without config metadata, written
/// to `path`; `odd`: every trunk matrix one column wider, so that no shipped config fits it.
pub fn bare_model(path: &Path, odd: bool) {
    use samatcher::model::random::random_weights;
    use samatcher::model::{Config, SingleAttn};
    let cfg = Config::shipped("tiny").unwrap();
    let f = random_weights(&cfg, 7, SingleAttn::Dot).unwrap();
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for n in f.names() {
        let mut t = f.get(n).unwrap().unwrap();
        if odd && n.starts_with("image_encoder.trunk.") && t.shape.len() == 2 {
            t.shape[1] += 1;
            t.data = vec![0.0; t.shape.iter().product()];
        }
        let bytes = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
        tensors.push((n.to_string(), t.shape, bytes));
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(n, s, b)| {
            let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .unwrap();
            (n.clone(), v)
        })
        .collect();
    safetensors::serialize_to_file(views, None, path).unwrap();
}

/// [`bare_model`] that fits no shipped config.
pub fn odd_model(path: &Path) {
    bare_model(path, true)
}
