//! Bounded-time mutation fuzzing of the pickle reader, the torch archive reader, the
//! safetensors header parser, the image decoders (PNG, JPEG, BMP, TIFF, PGM depth maps) and the
//! pair-file parsers (batch and eval formats): seeded byte flips, "interesting" length values, truncations,
//! insertions, deletions and duplications of real fixture bytes. Asserts no panic and no
//! oversized allocation (this test binary tracks the largest single allocation request).
//! Crashers are written to `tests/fixtures/` and replayed by `fixtures_regressions`.

mod support;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;
use std::io::{Cursor, Read};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use samatcher::convert::inspect::walk;
use samatcher::convert::pickle;
use samatcher::convert::torchzip::{state_dict_of, Entry, TorchCheckpoint};
use samatcher::tensorio::dtype::DType;
use samatcher::tensorio::stfile::{encode_header, parse_bytes, parse_header_json};
use support::*;

struct Tracking;

thread_local! {
    /// Largest allocation request of this thread since the last reset (const-initialised,
    /// no destructor: safe to touch from the allocator).
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

fn note(size: usize) {
    let _ = LARGEST.try_with(|c| c.set(c.get().max(size)));
}

fn reset_largest() {
    LARGEST.with(|c| c.set(0));
}

fn largest() -> usize {
    LARGEST.with(|c| c.get())
}

unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        note(l.size());
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        note(l.size());
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        note(new);
        unsafe { System.realloc(p, l, new) }
    }
}

#[global_allocator]
static GLOBAL: Tracking = Tracking;

/// No single allocation while fuzzing may exceed this (inputs are at most ~60 kB).
const ALLOC_LIMIT: usize = 32 << 20;
/// Time per fuzz target; `SAMATCHER_FUZZ_SECS` overrides it (and lifts the iteration caps)
/// and `SAMATCHER_FUZZ_SEED` shifts the seeds, for longer local runs.
fn budget() -> (Duration, bool) {
    match std::env::var("SAMATCHER_FUZZ_SECS")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
    {
        Some(s) => (Duration::from_secs_f64(s), true),
        None => (Duration::from_millis(2500), false),
    }
}

fn seed_offset() -> u64 {
    std::env::var("SAMATCHER_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0)
}

fn mutate(rng: &mut StdRng, base: &[u8], max_mutations: u32) -> Vec<u8> {
    let mut m = base.to_vec();
    let n = rng.gen_range(1..=max_mutations);
    for _ in 0..n {
        if m.is_empty() {
            m.push(rng.gen());
            continue;
        }
        let at = rng.gen_range(0..m.len());
        match rng.gen_range(0..8) {
            0 | 1 => m[at] = rng.gen(),
            2 => m[at] ^= 1 << rng.gen_range(0..8),
            3 => {
                // an "interesting" little-endian value over a possible length field
                let vals: [u32; 6] = [0, 1, 0x7fff_ffff, 0xffff_ffff, 0x8000_0000, 0x0100_0000];
                let v = vals[rng.gen_range(0..vals.len())].to_le_bytes();
                for (i, b) in v.iter().enumerate() {
                    if at + i < m.len() {
                        m[at + i] = *b;
                    }
                }
            }
            4 => m.truncate(at),
            5 => {
                let k = rng.gen_range(1..=16);
                let ins: Vec<u8> = (0..k).map(|_| rng.gen()).collect();
                m.splice(at..at, ins);
            }
            6 => {
                let end = (at + rng.gen_range(1..=64)).min(m.len());
                m.drain(at..end);
            }
            _ => {
                let end = (at + rng.gen_range(1..=64)).min(m.len());
                let chunk = m[at..end].to_vec();
                let to = rng.gen_range(0..=m.len());
                m.splice(to..to, chunk);
            }
        }
    }
    m
}

fn fixtures_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// Runs `target` on mutations of `bases` for a bounded time; panics (after saving the input)
/// on a crash or an oversized allocation.
fn fuzz(name: &str, seed: u64, bases: &[Vec<u8>], max_iters: usize, target: fn(&[u8])) -> usize {
    let seed = seed + 1000 * seed_offset();
    let mut rng = StdRng::seed_from_u64(seed);
    let (budget, long_run) = budget();
    let max_iters = if long_run { usize::MAX } else { max_iters };
    let t0 = Instant::now();
    let mut iters = 0;
    while iters < max_iters && t0.elapsed() < budget {
        let base = &bases[iters % bases.len()];
        let input = mutate(
            &mut rng,
            base,
            if name.ends_with("-pickle") { 2 } else { 6 },
        );
        reset_largest();
        let r = catch_unwind(AssertUnwindSafe(|| target(&input)));
        let largest = largest();
        if r.is_err() || largest > ALLOC_LIMIT {
            let path = fixtures_dir().join(format!("{name}-crash-{seed}-{iters}.bin"));
            std::fs::write(&path, &input).unwrap();
            panic!(
                "{name}: {} on iteration {iters}; input saved to {}",
                if r.is_err() {
                    "panic".to_string()
                } else {
                    format!("allocation of {largest} bytes")
                },
                path.display()
            );
        }
        iters += 1;
    }
    eprintln!(
        "{name}: {iters} inputs in {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    iters
}

fn pickle_target(data: &[u8]) {
    if let Ok(pk) = pickle::parse(data) {
        let (tensors, meta) = walk(&pk);
        std::hint::black_box((tensors.len(), meta.len()));
        if let Ok(sd) = state_dict_of(&pk, "fuzz") {
            for (_, e) in &sd.entries {
                if let Entry::Tensor(t) = e {
                    std::hint::black_box((t.numel(), t.storage_end(), t.is_contiguous()));
                }
            }
        }
    }
}

/// Inputs that got as far as reading tensors (to check the fuzzing reaches deep code).
static READS: AtomicUsize = AtomicUsize::new(0);

fn archive_target(data: &[u8]) {
    let Ok(mut ck) = TorchCheckpoint::from_reader(Cursor::new(data.to_vec()), "fuzz") else {
        return;
    };
    let Ok(sd) = ck.state_dict() else { return };
    for (name, e) in &sd.entries {
        if let Entry::Tensor(t) = e {
            READS.fetch_add(1, Ordering::Relaxed);
            for dt in [DType::F32, DType::F16] {
                let out = if t.dtype().is_float() { dt } else { t.dtype() };
                let _ = ck.read_tensor(name, t, out);
            }
        }
    }
}

/// The input is a pickle: wrapped into a valid archive with the small archive's storages
/// (the first byte picks full or truncated storages), then read like `archive_target`.
fn pickle_in_archive_target(data: &[u8]) {
    let mut storages = small_storages();
    if data.first().is_some_and(|b| b & 1 == 1) {
        for (_, s) in storages.iter_mut() {
            s.truncate(s.len() / 2 + 1);
        }
    }
    archive_target(&torch_zip("small", data, &storages));
}

fn safetensors_target(data: &[u8]) {
    if let Ok(h) = parse_bytes(data) {
        for t in &h.tensors {
            // every validated range must lie inside the input
            let s = &data[(h.data_start + t.start) as usize..(h.data_start + t.end) as usize];
            std::hint::black_box(s.len());
        }
    }
}

fn data_pkl(path: &Path) -> Vec<u8> {
    let mut z = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
    let name = z
        .file_names()
        .find(|n| n.ends_with("/data.pkl"))
        .unwrap()
        .to_string();
    let mut v = Vec::new();
    z.by_name(&name).unwrap().read_to_end(&mut v).unwrap();
    v
}

fn small_storages() -> Vec<(String, Vec<u8>)> {
    let f32s: Vec<u8> = (0..12).flat_map(|i| (i as f32).to_le_bytes()).collect();
    let halves: Vec<u8> = (0..4u16).flat_map(|i| (0x3c00 + i).to_le_bytes()).collect();
    let longs: Vec<u8> = [5i64, -7, 9].iter().flat_map(|v| v.to_le_bytes()).collect();
    vec![
        ("0".into(), f32s),
        ("1".into(), halves),
        ("2".into(), longs),
    ]
}

/// A small archive with every storage type, offsets, strides and a shared storage.
fn small_archive(proto4: bool) -> Vec<u8> {
    let t = Val::tensor;
    let entries = vec![
        (
            "module.a".to_string(),
            t("FloatStorage", "0", 12, 0, &[3, 4], &[4, 1]),
        ),
        (
            "module.b".to_string(),
            t("FloatStorage", "0", 12, 2, &[2, 3], &[1, 4]),
        ),
        (
            "module.c".to_string(),
            t("FloatStorage", "0", 12, 5, &[2, 3], &[0, 1]),
        ),
        (
            "module.h".to_string(),
            t("HalfStorage", "1", 4, 1, &[3], &[1]),
        ),
        (
            "module.g".to_string(),
            t("BFloat16Storage", "1", 4, 0, &[2, 2], &[1, 2]),
        ),
        (
            "module.l".to_string(),
            t("LongStorage", "2", 3, 0, &[3], &[1]),
        ),
    ];
    let mut pk = Pk::new(proto4);
    pk.op(b'}').op(b'(').str("state_dict");
    state_dict(&mut pk, &entries);
    pk.str("epoch")
        .int(7)
        .str("lr")
        .raw(b"G?\xb9\x99\x99\x99\x99\x99\x9a");
    pk.str("np")
        .raw(b"cnumpy.core.multiarray\nscalar\n)R")
        .op(b'u');
    torch_zip("small", &pk.stop(), &small_storages())
}

fn small_safetensors() -> Vec<u8> {
    let tensors = vec![
        ("w".to_string(), DType::F32, vec![3, 4]),
        ("b".to_string(), DType::F32, vec![4]),
        ("h".to_string(), DType::F16, vec![2, 2, 2]),
        ("i".to_string(), DType::I64, vec![2]),
        ("z".to_string(), DType::BF16, vec![0]),
    ];
    let mut md = BTreeMap::new();
    md.insert(
        "samatcher.config".to_string(),
        "{\"d_model\":64}".to_string(),
    );
    md.insert(
        "samatcher.attention_variant".to_string(),
        "flash".to_string(),
    );
    let (mut bytes, len) = encode_header(&tensors, &md).unwrap();
    bytes.extend((0..len).map(|i| i as u8));
    bytes
}

#[test]
fn fuzz_pickle_reader() {
    let mut bases = vec![
        pickle_of(&small_archive(false)),
        pickle_of(&small_archive(true)),
    ];
    let g = golden_dir();
    bases.push(data_pkl(&g.join("tiny_seed7_samatcher_msd.ckpt")));
    bases.push(data_pkl(&g.join("tiny_seed7_samatcher_raw_bf16.ckpt")));
    for b in &bases {
        assert!(pickle::parse(b).is_ok(), "the unmutated bases parse");
    }
    let n = fuzz("pickle", 1, &bases, 4000, pickle_target);
    assert!(n >= 200, "too few iterations ({n}) to mean anything");
}

fn pickle_of(archive: &[u8]) -> Vec<u8> {
    let mut z = zip::ZipArchive::new(Cursor::new(archive)).unwrap();
    let mut v = Vec::new();
    z.by_name("small/data.pkl")
        .unwrap()
        .read_to_end(&mut v)
        .unwrap();
    v
}

#[test]
fn fuzz_archive_reader() {
    let bases = vec![small_archive(false), small_archive(true)];
    for b in &bases {
        let mut ck = TorchCheckpoint::from_reader(Cursor::new(b.clone()), "base").unwrap();
        let sd = ck.state_dict().unwrap();
        assert_eq!(sd.tensor_count(), 6);
        for (n, e) in &sd.entries {
            let Entry::Tensor(t) = e else { panic!() };
            ck.read_tensor(n, t, t.dtype()).unwrap();
        }
    }
    let n = fuzz("archive", 2, &bases, 3000, archive_target);
    assert!(n >= 200, "too few iterations ({n})");
    // Structure-aware: mutated pickles inside valid archives reach the tensor reads.
    let pickles: Vec<Vec<u8>> = bases.iter().map(|b| pickle_of(b)).collect();
    let before = READS.load(Ordering::Relaxed);
    let n = fuzz(
        "archive-pickle",
        4,
        &pickles,
        3000,
        pickle_in_archive_target,
    );
    let reads = READS.load(Ordering::Relaxed) - before;
    assert!(
        n >= 200 && reads >= n / 4,
        "too shallow: {reads} tensor reads in {n} inputs"
    );
}

#[test]
fn fuzz_safetensors_header() {
    let mut bases = vec![small_safetensors()];
    {
        let mut f = std::fs::File::open(golden_file("tiny_cosine_seed7")).unwrap();
        let mut n = [0u8; 8];
        f.read_exact(&mut n).unwrap();
        let n = u64::from_le_bytes(n) as usize;
        let mut head = vec![0u8; n];
        f.read_exact(&mut head).unwrap();
        let total = f.metadata().unwrap().len();
        let h = parse_header_json(&head, 8 + n as u64, total - 8 - n as u64).unwrap();
        // keep the base small: re-encode part of the golden header, with a small data section
        let tensors: Vec<_> = h
            .tensors
            .iter()
            .take(40)
            .map(|t| (t.name.clone(), t.dtype, t.shape.clone()))
            .collect();
        let (mut small, len) = encode_header(&tensors, &h.metadata).unwrap();
        small.resize(small.len() + len as usize, 7);
        bases.push(small);
    }
    for b in &bases {
        parse_bytes(b).unwrap();
    }
    let n = fuzz("safetensors", 3, &bases, 4000, safetensors_target);
    assert!(n >= 200, "too few iterations ({n})");
}

/// Every saved input under `tests/fixtures/` goes through its target without panicking.
#[test]
fn fixtures_regressions() {
    let Ok(dir) = std::fs::read_dir(fixtures_dir()) else {
        return;
    };
    for e in dir.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let data = std::fs::read(e.path()).unwrap();
        let target: fn(&[u8]) = if name.starts_with("pickle-") {
            pickle_target
        } else if name.starts_with("archive-pickle-") {
            pickle_in_archive_target
        } else if name.starts_with("archive-") {
            archive_target
        } else if name.starts_with("safetensors-") {
            safetensors_target
        } else if name.starts_with("image-") {
            image_target
        } else if name.starts_with("pairs-") {
            pairs_target
        } else {
            continue;
        };
        reset_largest();
        let r = catch_unwind(AssertUnwindSafe(|| target(&data)));
        assert!(r.is_ok(), "{name} panics");
        assert!(largest() <= ALLOC_LIMIT, "{name} allocates too much");
    }
}

/// Images: decoded under a small pixel limit and decode budget (so that no accepted header can
/// legally ask for more than the allocation limit); PGM through the depth reader.
fn image_target(data: &[u8]) {
    let _ = samatcher::decode::decode_bytes_with(data, "fuzz", 1 << 18, 8 << 20);
    if data.starts_with(b"P5") {
        if let Ok(g) = samatcher::eval::dataset::read_pgm(data) {
            assert_eq!(g.data.len(), g.w * g.h);
        }
    }
}

fn image_bases() -> Vec<Vec<u8>> {
    use image::{DynamicImage, ImageFormat};
    let rgb = image::RgbImage::from_fn(13, 7, |x, y| image::Rgb([x as u8 * 19, y as u8 * 37, 200]));
    let enc = |img: DynamicImage, f: ImageFormat| {
        let mut c = Cursor::new(Vec::new());
        img.write_to(&mut c, f).unwrap();
        c.into_inner()
    };
    let l16 = DynamicImage::ImageLuma16(image::ImageBuffer::from_fn(9, 5, |x, y| {
        image::Luma([(x * 7000 + y * 300) as u16])
    }));
    let mut pgm = b"P5\n# depth\n5 3\n65535\n".to_vec();
    pgm.extend((0..15u16).flat_map(|v| (v * 1000).to_be_bytes()));
    vec![
        enc(DynamicImage::ImageRgb8(rgb.clone()), ImageFormat::Png),
        enc(DynamicImage::ImageRgb8(rgb.clone()), ImageFormat::Jpeg),
        enc(DynamicImage::ImageRgb8(rgb.clone()), ImageFormat::Bmp),
        enc(DynamicImage::ImageRgb8(rgb), ImageFormat::Tiff),
        enc(l16, ImageFormat::Png),
        pgm,
    ]
}

#[test]
fn fuzz_image_decoders() {
    let bases = image_bases();
    for b in &bases {
        if b.starts_with(b"P5") {
            samatcher::eval::dataset::read_pgm(b).unwrap();
        } else {
            samatcher::decode::decode_bytes_with(b, "base", 1 << 18, 8 << 20).unwrap();
        }
    }
    let n = fuzz("image", 5, &bases, 1500, image_target);
    assert!(n >= 100, "too few iterations ({n})");
}

/// Pair files: the batch reader (quotes, tabs, keys) and the eval line parser (both formats).
fn pairs_target(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    if let Ok(b) = samatcher::pipeline::batch::parse_batch(&text) {
        for p in &b.pairs {
            assert!(
                !p.key.contains('/'),
                "a key is one path component: {:?}",
                p.key
            );
        }
    }
    use samatcher::eval::dataset::{parse_pair_line, PairFormat};
    for (i, l) in text.lines().enumerate() {
        for f in [PairFormat::Dloc, PairFormat::SuperGlue] {
            let _ = std::hint::black_box(parse_pair_line(l, f, i));
        }
    }
}

#[test]
fn fuzz_pair_files() {
    let id = "1 0 0 0 1 0 0 0 1";
    let t = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1";
    let bases = vec![
        format!("# dloc\nscene/color/1.png scene/color/2.png {id} {id} {t}\n").into_bytes(),
        format!("a/1.jpg\tb c/2.jpg\t0 0 {id} {id} {t}\n\"q d/3.png\" e.png\n").into_bytes(),
        b"1.png 2.png\n1.png 2.png\n1.png 2-000001.png\nonly-one\n".to_vec(),
    ];
    let n = fuzz("pairs", 6, &bases, 4000, pairs_target);
    assert!(n >= 200, "too few iterations ({n})");
}
