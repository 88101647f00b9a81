//! `cargo bench --bench sift [--variants] [IMAGE...]`: built-in SIFT extraction (detect +
//! describe, one thread, grey BT.601) on the bundled `examples/images/` frames or the given
//! images: median of N (`SAMATCHER_BENCH_ITERS`, default 5) after one warm-up, ms and ms per
//! megapixel, the keypoint count and an FNV-1a hash of every output bit (keypoint fields and
//! descriptors) so that a speed-up can be shown to leave the results bit-identical.
//! `--variants` adds, per image, an odd-sized crop and a half-size resize. OpenCV's numbers for
//! the same frames come from `scripts/gen_sift_opencv.py --time` (README table).

use samatcher::guide::image::{load_rgb, resize_cv, CvInterp, GrayWeights, Grid};
use samatcher::guide::sift::{Sift, SiftKeypoint, SiftParams};
use std::path::PathBuf;
use std::time::Instant;

fn fnv(h: &mut u64, bits: u32) {
    for b in bits.to_le_bytes() {
        *h ^= b as u64;
        *h = h.wrapping_mul(0x100_0000_01b3);
    }
}

fn hash(kps: &[SiftKeypoint], desc: &[f32]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for k in kps {
        for v in [k.x, k.y, k.size, k.angle, k.response] {
            fnv(&mut h, v.to_bits());
        }
        fnv(&mut h, k.octave as u32);
        fnv(&mut h, k.layer as u32);
    }
    for d in desc {
        fnv(&mut h, d.to_bits());
    }
    h
}

fn crop(g: &Grid, x0: usize, y0: usize, w: usize, h: usize) -> Grid {
    let mut data = Vec::with_capacity(w * h);
    for y in y0..y0 + h {
        data.extend_from_slice(&g.row(y)[x0..x0 + w]);
    }
    Grid { w, h, data }
}

fn main() {
    let iters: usize = std::env::var("SAMATCHER_BENCH_ITERS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5)
        .max(1);
    let args: Vec<String> = std::env::args().skip(1).collect();
    let variants = args.iter().any(|a| a == "--variants");
    let mut paths: Vec<PathBuf> = args
        .iter()
        .filter(|a| !a.starts_with('-'))
        .map(PathBuf::from)
        .collect();
    if paths.is_empty() {
        let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/images");
        paths = vec![d.join("slambook_1.png"), d.join("slambook_3.png")];
    }
    let sift = Sift::new(SiftParams::default());
    println!(
        "{:<40} {:>10} {:>8} {:>10} {:>10} {:>8} {:>18}",
        "image", "size", "MP", "median ms", "ms/MP", "kpts", "output hash"
    );
    for p in &paths {
        let g = match load_rgb(p) {
            Ok(img) => img.to_gray(GrayWeights::BT601),
            Err(e) => {
                eprintln!("{}: {e}", p.display());
                std::process::exit(1);
            }
        };
        let name = p.file_name().map_or("?".into(), |f| f.to_string_lossy());
        let mut inputs = vec![(name.to_string(), g.clone())];
        if variants && g.w > 16 && g.h > 16 {
            let (w, h) = (g.w - 11, g.h - 6);
            inputs.push((format!("{name} crop"), crop(&g, 3, 5, w, h)));
            let half =
                resize_cv(&g, g.w.div_ceil(2), g.h.div_ceil(2), CvInterp::Linear).expect("resize");
            inputs.push((format!("{name} half"), half));
        }
        for (label, g) in &inputs {
            let mp = (g.w * g.h) as f64 / 1e6;
            let mut n = 0;
            let mut hsh = 0;
            let mut ts = Vec::with_capacity(iters);
            for i in 0..=iters {
                let t = Instant::now();
                let (k, d) = sift.detect_and_compute(g).expect("SIFT");
                let dt = t.elapsed().as_secs_f64() * 1e3;
                n = k.len();
                hsh = hash(&k, &d);
                if i > 0 {
                    ts.push(dt);
                }
            }
            ts.sort_by(f64::total_cmp);
            let med = ts[ts.len() / 2];
            println!(
                "{:<40} {:>10} {:>8.3} {:>10.1} {:>10.1} {:>8} {:>18}",
                label,
                format!("{}x{}", g.w, g.h),
                mp,
                med,
                med / mp,
                n,
                format!("{hsh:016x}")
            );
        }
    }
}
