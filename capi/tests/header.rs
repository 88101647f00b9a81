//! `include/samatcher.h` is cbindgen's output for `capi/src/lib.rs` (`capi/cbindgen.toml`),
//! byte for byte. `SAMATCHER_BLESS=1 cargo test -p samatcher-capi --test header` rewrites it.

use std::path::Path;

#[test]
fn header_is_up_to_date() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cfg = cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let mut out = Vec::new();
    cbindgen::Builder::new()
        .with_config(cfg)
        .with_src(crate_dir.join("src/lib.rs"))
        .generate()
        .expect("cbindgen generates the header")
        .write(&mut out);
    let path = crate_dir.join("../include/samatcher.h");
    if std::env::var("SAMATCHER_BLESS").as_deref() == Ok("1") {
        std::fs::write(&path, &out).expect("write include/samatcher.h");
    }
    let committed = std::fs::read(&path).unwrap_or_default();
    assert!(
        committed == out,
        "include/samatcher.h is not cbindgen's output for capi/src/lib.rs; regenerate it with \
         SAMATCHER_BLESS=1 cargo test -p samatcher-capi --test header"
    );
    // Every exported function is documented in the header: a comment right above it.
    let text = String::from_utf8(out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let mut n = 0;
    for (i, l) in lines.iter().enumerate() {
        let decl = !l.starts_with(' ') && !l.starts_with("//") && l.contains(" samatcher_")
            || l.contains(" *samatcher_");
        if decl && l.contains('(') {
            n += 1;
            assert!(
                i > 0 && lines[i - 1].starts_with("//"),
                "undocumented function in the header: {l}"
            );
        }
    }
    assert!(
        n >= 14,
        "expected every exported function in the header, found {n}"
    );
}
