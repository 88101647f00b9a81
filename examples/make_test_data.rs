//! Regenerates `tests/data/` from the project's shared data folder (golden files from the
//! official code, converter fixtures, the key table, the slambook RGB-D frames):
//!
//!     cargo run --example make_test_data -- SHARED_DIR [OUT_DIR]
//!
//! `OUT_DIR` defaults to `tests/data`. The two golden files are split into the tensors they share
//! (stored once) and each variant's own, without the tensors no test reads; the split is checked
//! to merge back into exactly the originals' tensors and metadata. Everything else is copied
//! byte for byte. `tests/data/README.md` says what each file is.

use samatcher::tensorio::golden as golden_data;

use std::path::{Path, PathBuf};

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}

fn read(p: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()))
}

fn write(p: &Path, bytes: &[u8]) -> Result<(), String> {
    if let Some(d) = p.parent() {
        std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
    }
    std::fs::write(p, bytes).map_err(|e| format!("{}: {e}", p.display()))?;
    println!("{:>10}  {}", bytes.len(), p.display());
    Ok(())
}

fn copy(src: &Path, dst: &Path) -> Result<(), String> {
    write(dst, &read(src)?)
}

/// Same JSON value in both files (the repository's `configs/` copy is the one tests read).
fn same_json(a: &Path, b: &Path) -> Result<(), String> {
    let parse = |p: &Path| -> Result<serde_json::Value, String> {
        serde_json::from_slice(&read(p)?).map_err(|e| format!("{}: {e}", p.display()))
    };
    if parse(a)? != parse(b)? {
        return Err(format!("{} and {} differ", a.display(), b.display()));
    }
    Ok(())
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(src) = args.first().map(PathBuf::from) else {
        return Err("usage: make_test_data SHARED_DIR [OUT_DIR]".into());
    };
    let out = args
        .get(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data"));
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    same_json(
        &src.join("golden/tiny.json"),
        &repo.join("configs/tiny.json"),
    )?;
    same_json(
        &src.join("spec/official_config.json"),
        &repo.join("configs/official.json"),
    )?;

    // Golden files: split, write, check that they merge back.
    let originals = golden_data::VARIANTS
        .iter()
        .map(|v| golden_data::read(&read(&src.join(format!("golden/{v}.safetensors")))?))
        .collect::<Result<Vec<_>, _>>()?;
    let (common, own) = golden_data::split(&originals);
    let common_bytes = golden_data::write(&common, Default::default())?;
    write(&out.join("golden").join(golden_data::COMMON), &common_bytes)?;
    for ((v, (map, md)), orig) in golden_data::VARIANTS.iter().zip(own).zip(&originals) {
        let own_bytes = golden_data::write(&map, md)?;
        let (back, back_md) = golden_data::read(&golden_data::merge(&common_bytes, &own_bytes)?)?;
        let want: std::collections::BTreeMap<_, _> = orig
            .0
            .iter()
            .filter(|(n, _)| !golden_data::unused(n))
            .map(|(n, t)| (n.clone(), t.clone()))
            .collect();
        if back != want || back_md != orig.1 {
            return Err(format!(
                "{v}: the split does not merge back into the original"
            ));
        }
        write(&out.join(format!("golden/{v}.safetensors")), &own_bytes)?;
    }

    // Converter fixtures (real `torch.save` output) and the key table, as they are.
    for f in [
        "tiny_seed7_sam2.pt",
        "tiny_seed7_samatcher_msd.ckpt",
        "tiny_seed7_samatcher_raw_bf16.ckpt",
    ] {
        copy(&src.join("golden").join(f), &out.join("golden").join(f))?;
    }
    copy(
        &src.join("spec/samatcher_hiera_l_keys.tsv"),
        &out.join("spec/samatcher_hiera_l_keys.tsv"),
    )?;

    // The slambook RGB-D subset.
    let sb = src.join("data/slambook_rgbd");
    for f in [
        "pairs.txt",
        "intrinsics.txt",
        "pose_Twc_txyz_qxyzw.txt",
        "LICENSE.slambook.txt",
    ] {
        copy(&sb.join(f), &out.join("slambook_rgbd").join(f))?;
    }
    for i in 1..=5 {
        for f in [format!("color/{i}.png"), format!("depth/{i}.pgm")] {
            copy(&sb.join(&f), &out.join("slambook_rgbd").join(&f))?;
        }
    }
    Ok(())
}
