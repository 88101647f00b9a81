//! `cargo bench --bench sift [IMAGE...]`: built-in SIFT extraction (detect + describe, one
//! thread, grey BT.601) on the bundled `examples/images/` frames or the given images: median of N
//! (`SAMATCHER_BENCH_ITERS`, default 5) after one warm-up, ms and ms per megapixel. OpenCV's
//! numbers for the same frames come from `scripts/gen_sift_opencv.py --time` (README table).

use samatcher::guide::image::{load_rgb, GrayWeights};
use samatcher::guide::sift::{Sift, SiftParams};
use std::path::PathBuf;
use std::time::Instant;

fn main() {
    let iters: usize = std::env::var("SAMATCHER_BENCH_ITERS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5)
        .max(1);
    let mut paths: Vec<PathBuf> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .map(PathBuf::from)
        .collect();
    if paths.is_empty() {
        let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/images");
        paths = vec![d.join("slambook_1.png"), d.join("slambook_3.png")];
    }
    let sift = Sift::new(SiftParams::default());
    println!(
        "{:<40} {:>10} {:>8} {:>10} {:>10} {:>8}",
        "image", "size", "MP", "median ms", "ms/MP", "kpts"
    );
    for p in &paths {
        let g = match load_rgb(p) {
            Ok(img) => img.to_gray(GrayWeights::BT601),
            Err(e) => {
                eprintln!("{}: {e}", p.display());
                std::process::exit(1);
            }
        };
        let mp = (g.w * g.h) as f64 / 1e6;
        let mut n = 0;
        let mut ts = Vec::with_capacity(iters);
        for i in 0..=iters {
            let t = Instant::now();
            let (k, _) = sift.detect_and_compute(&g).expect("SIFT");
            let dt = t.elapsed().as_secs_f64() * 1e3;
            n = k.len();
            if i > 0 {
                ts.push(dt);
            }
        }
        ts.sort_by(f64::total_cmp);
        let med = ts[ts.len() / 2];
        println!(
            "{:<40} {:>10} {:>8.3} {:>10.1} {:>10.1} {:>8}",
            p.file_name().map_or("?".into(), |f| f.to_string_lossy()),
            format!("{}x{}", g.w, g.h),
            mp,
            med,
            med / mp,
            n
        );
    }
}
