//! Image collections (README, "Collections"): each image's trunk once, every pair after it.
//! `covis --pairs` through the embedding cache writes exactly the folders single-pair `covis`
//! writes; `embed` fills the on-disk cache (resumable, sharded: the union of two shards is the
//! single run, file for file); a corrupt, edited or foreign cache entry is computed again with a
//! warning, never used; `covis --sequence` pairs each frame with its predecessors, embedding
//! each frame once. All on the CPU backend with the seeded random tiny model.

mod support;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use support::cli::*;

fn exec(args: &[&str]) -> Output {
    let c = Command::new(EXE)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_bounded(c, 300, &args.join(" "))
}

fn ok(o: &Output, what: &str) -> String {
    assert!(
        o.status.success(),
        "{what} failed: {}\n{}",
        stderr(o),
        stdout(o)
    );
    stdout(o)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Every file under `root` (relative path → bytes), `result.json` without its wall-clock
/// timings, lock files left out (they hold a pid).
fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if p.is_dir() {
                stack.push(p);
            } else if !name.ends_with(".lock") {
                let mut b = std::fs::read(&p).unwrap();
                if name == "result.json" {
                    let mut v: serde_json::Value = serde_json::from_slice(&b).unwrap();
                    v.as_object_mut().unwrap().remove("timings_ms");
                    b = serde_json::to_vec(&v).unwrap();
                }
                out.insert(p.strip_prefix(root).unwrap().to_path_buf(), b);
            }
        }
    }
    out
}

struct Collection {
    dir: PathBuf,
    model: PathBuf,
    imgs: PathBuf,
    names: Vec<String>,
}

impl Collection {
    fn new(name: &str, n: usize) -> Self {
        let dir = tmp(name);
        let model = tiny_model(&dir, None);
        let imgs = dir.join("imgs");
        std::fs::create_dir_all(imgs.join("sub")).unwrap();
        let names: Vec<String> = (0..n)
            .map(|i| {
                if i % 2 == 0 {
                    format!("f{i}.png")
                } else {
                    format!("sub/f{i}.png")
                }
            })
            .collect();
        for (i, n) in names.iter().enumerate() {
            png(&imgs.join(n), 48 + 3 * i as u32, 36 + i as u32, i as u32);
        }
        Collection {
            dir,
            model,
            imgs,
            names,
        }
    }

    fn covis(&self, extra: &[&str]) -> Output {
        let mut a = vec![
            "covis",
            "--cpu",
            "--model",
            s(&self.model),
            "--images",
            s(&self.imgs),
        ];
        a.extend_from_slice(extra);
        exec(&a)
    }
}

/// `covis --pairs` (cached embeddings, pairs regrouped by image) writes, file for file, what
/// single-pair `covis` writes for each pair; each image is embedded once.
#[test]
fn cached_batch_equals_the_per_pair_path() {
    let c = Collection::new("batch", 4);
    let pairs = c.dir.join("pairs.txt");
    let lines = [(2, 3), (0, 1), (0, 2), (1, 3), (3, 0), (1, 2)];
    let text: String = lines
        .iter()
        .map(|&(i, j)| format!("{} {}\n", c.names[i], c.names[j]))
        .collect();
    std::fs::write(&pairs, text).unwrap();
    let out = c.dir.join("out");
    let so = ok(&c.covis(&["--pairs", s(&pairs), "-o", s(&out)]), "batch");
    assert!(
        so.contains("embeddings: 4 computed, 8 from memory"),
        "each image embedded once: {so}"
    );
    // The per-pair path: single-pair covis of each pair, its folder named by the pair key.
    let single = c.dir.join("single");
    for &(i, j) in &lines {
        let key = samatcher::fsutil::pair_key(&c.names[i], &c.names[j]);
        let (p0, p1) = (c.imgs.join(&c.names[i]), c.imgs.join(&c.names[j]));
        ok(
            &c.covis(&[s(&p0), s(&p1), "-o", s(&single.join(&key))]),
            "single",
        );
    }
    // In fixed batches of 4 (groups of 4 and 2) and of 1 the files are the same too (the
    // default `auto` above tried 1 and 2): every op treats batch rows independently.
    let mut runs = vec![("auto", out.clone())];
    for n in ["4", "1"] {
        let o = c.dir.join(format!("out-b{n}"));
        let so = ok(
            &c.covis(&["--pairs", s(&pairs), "-o", s(&o), "--pair-batch", n]),
            "batched",
        );
        assert!(so.contains(&format!("pair batch {n}")), "{so}");
        runs.push((n, o));
    }
    let b = files(&single);
    for (what, out) in &runs {
        let a = files(out);
        let keys = |m: &BTreeMap<PathBuf, Vec<u8>>| m.keys().cloned().collect::<Vec<_>>();
        assert_eq!(keys(&a), keys(&b), "pair batch {what}");
        for (p, x) in &a {
            if p.ends_with("result.json") {
                // The run records differ where single mode names paths and batch mode a root.
                let strip = |b: &[u8]| {
                    let mut v: serde_json::Value = serde_json::from_slice(b).unwrap();
                    for k in ["run", "views"] {
                        v.as_object_mut().unwrap().remove(k);
                    }
                    v
                };
                assert_eq!(strip(x), strip(&b[p]), "pair batch {what}: {}", p.display());
                let (vx, vy): (serde_json::Value, serde_json::Value) = (
                    serde_json::from_slice(x).unwrap(),
                    serde_json::from_slice(&b[p]).unwrap(),
                );
                for v in 0..2 {
                    assert_eq!(vx["views"][v]["model_box"], vy["views"][v]["model_box"]);
                    assert_eq!(vx["views"][v]["scores"], vy["views"][v]["scores"]);
                }
            } else {
                assert!(x == &b[p], "pair batch {what}: {} differs", p.display());
            }
        }
    }
    // Not a size: a clear error before any work.
    let e = c.covis(&[
        "--pairs",
        s(&pairs),
        "-o",
        s(&c.dir.join("bad")),
        "--pair-batch",
        "0",
    ]);
    assert!(!e.status.success());
    let err = String::from_utf8_lossy(&e.stderr);
    assert!(
        err.contains("auto, or a number of pairs from 1 to 16"),
        "{err}"
    );
    // A budget of 0 keeps nothing in memory: every pair embeds its two images again.
    let out0 = c.dir.join("out0");
    let so = ok(
        &c.covis(&["--pairs", s(&pairs), "-o", s(&out0), "--cache-bytes", "0"]),
        "batch without memory",
    );
    assert!(
        so.contains("embeddings: 12 computed, 0 from memory"),
        "{so}"
    );
    assert_eq!(files(&out0), files(&out));
    std::fs::remove_dir_all(&c.dir).ok();
}

/// `embed` fills the disk cache (two shards = one run, file for file; a rerun computes
/// nothing); `covis --cache` then computes no trunk; a truncated, edited or foreign entry is
/// refused with a warning and computed again, the outputs unchanged.
#[test]
fn disk_cache_is_shared_checked_and_never_trusted_blindly() {
    let c = Collection::new("disk", 4);
    let embed = |out: &Path, extra: &[&str]| {
        let mut a = vec![
            "embed",
            "--cpu",
            "--model",
            s(&c.model),
            "--images",
            s(&c.imgs),
            "-o",
            s(out),
        ];
        a.extend_from_slice(extra);
        exec(&a)
    };
    let whole = c.dir.join("cache-whole");
    let so = ok(&embed(&whole, &[]), "embed");
    assert!(so.contains("4 embedded now, 0 already"), "{so}");
    let so = ok(&embed(&whole, &[]), "embed again");
    assert!(so.contains("0 embedded now, 4 already"), "{so}");
    let sharded = c.dir.join("cache-shards");
    for sh in ["0/2", "1/2"] {
        ok(&embed(&sharded, &["--shard", sh]), "embed shard");
    }
    assert_eq!(
        files(&sharded),
        files(&whole),
        "two shards differ from one run"
    );
    let entries: Vec<PathBuf> = files(&whole).keys().map(|p| whole.join(p)).collect();
    assert_eq!(entries.len(), 4);
    // covis --pairs over the cache computes no embedding.
    let pairs = c.dir.join("pairs.txt");
    std::fs::write(
        &pairs,
        format!(
            "{} {}\n{} {}\n",
            c.names[0], c.names[1], c.names[2], c.names[3]
        ),
    )
    .unwrap();
    let out = c.dir.join("out");
    let so = ok(
        &c.covis(&["--pairs", s(&pairs), "-o", s(&out), "--cache", s(&whole)]),
        "covis --cache",
    );
    assert!(
        so.contains("embeddings: 0 computed, 0 from memory, 4 from"),
        "{so}"
    );
    let reference = files(&out);
    // A truncated entry and one whose key was edited: refused, computed again, rewritten.
    let b = std::fs::read(&entries[0]).unwrap();
    std::fs::write(&entries[0], &b[..b.len() / 2]).unwrap();
    let t = std::fs::read(&entries[1]).unwrap();
    // The key sits in the header as an escaped JSON string: `\"stride\":1`.
    let edited = String::from_utf8_lossy(&t).replacen(r#"\"stride\":1"#, r#"\"stride\":8"#, 1);
    assert_ne!(edited.as_bytes(), &t[..], "the key holds the stride");
    std::fs::write(&entries[1], edited.as_bytes()).unwrap();
    std::fs::remove_dir_all(&out).unwrap();
    let o = c.covis(&["--pairs", s(&pairs), "-o", s(&out), "--cache", s(&whole)]);
    let so = ok(&o, "covis over a damaged cache");
    assert!(
        so.contains("2 computed") && so.contains("2 refused"),
        "{so}"
    );
    assert!(stderr(&o).contains("not usable"), "{}", stderr(&o));
    assert_eq!(files(&out), reference, "outputs changed");
    assert_eq!(
        std::fs::read(&entries[0]).unwrap(),
        b,
        "the entry was not rewritten"
    );
    // Another model's cache entries are not found (another key), so nothing is reused.
    let other = c.dir.join("other");
    std::fs::create_dir_all(&other).unwrap();
    let model2 = tiny_model(&other, Some(0.5));
    let out2 = c.dir.join("out2");
    let so = ok(
        &exec(&[
            "covis",
            "--cpu",
            "--model",
            s(&model2),
            "--images",
            s(&c.imgs),
            "--pairs",
            s(&pairs),
            "-o",
            s(&out2),
            "--cache",
            s(&whole),
        ]),
        "covis with another model",
    );
    assert!(so.contains("embeddings: 4 computed"), "{so}");
    std::fs::remove_dir_all(&c.dir).ok();
}

/// `covis --sequence LIST --window K`: each frame against its K predecessors, each frame
/// embedded once; the folders are those of the equivalent pair file.
#[test]
fn sequences_pair_each_frame_with_its_window() {
    let c = Collection::new("seq", 5);
    let list = c.dir.join("frames.txt");
    std::fs::write(&list, c.names.join("\n") + "\n").unwrap();
    let out = c.dir.join("out");
    let so = ok(
        &c.covis(&["--sequence", s(&list), "--window", "2", "-o", s(&out)]),
        "sequence",
    );
    // 5 frames, window 2: 1 + 2 + 2 + 2 = 7 pairs, 5 embeddings.
    assert!(so.contains("7 done now"), "{so}");
    assert!(so.contains("embeddings: 5 computed"), "{so}");
    let pairs = c.dir.join("pairs.txt");
    let mut text = String::new();
    for i in 1..5 {
        for d in 1..=2.min(i) {
            text.push_str(&format!("{} {}\n", c.names[i - d], c.names[i]));
        }
    }
    std::fs::write(&pairs, text).unwrap();
    let out2 = c.dir.join("out2");
    ok(&c.covis(&["--pairs", s(&pairs), "-o", s(&out2)]), "pairs");
    assert_eq!(files(&out), files(&out2));
    // A repeated frame is an error naming both lines.
    std::fs::write(
        &list,
        format!("{}\n{}\n{}\n", c.names[0], c.names[1], c.names[0]),
    )
    .unwrap();
    let o = c.covis(&["--sequence", s(&list), "-o", s(&out)]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("line 3 repeats"), "{}", stderr(&o));
    std::fs::remove_dir_all(&c.dir).ok();
}

fn tsv(path: &Path) -> Vec<(String, String, f64, bool)> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let c: Vec<&str> = l.split('\t').collect();
            (c[0].into(), c[1].into(), c[2].parse().unwrap(), c[7] == "1")
        })
        .collect()
}

/// `pairs --gt-covis` on the slambook sequence: the ground-truth score falls with the frame
/// gap for every image, `scores.tsv` is sorted, and `pairs.txt` keeps each image's best.
#[test]
fn pair_selection_ranks_by_ground_truth_overlap() {
    let data = support::test_data("slambook_rgbd");
    let d = tmp("pairs-gt");
    let out = d.join("out");
    let o = exec(&[
        "pairs",
        "--gt-covis",
        "--pairs",
        s(&data.join("pairs.txt")),
        "--images",
        s(&data),
        "--top-k",
        "2",
        "-o",
        s(&out),
    ]);
    ok(&o, "pairs --gt-covis");
    let rows = tsv(&out.join("scores.tsv"));
    assert_eq!(rows.len(), 10);
    assert!(rows.windows(2).all(|w| w[0].2 >= w[1].2), "not sorted");
    let frame = |n: &str| -> usize {
        n.trim_start_matches("color/")
            .trim_end_matches(".png")
            .parse()
            .unwrap()
    };
    let score = |a: usize, b: usize| {
        rows.iter()
            .find(|r| frame(&r.0) == a && frame(&r.1) == b)
            .unwrap()
            .2
    };
    for a in 1..=3 {
        for b in a + 1..5 {
            assert!(
                score(a, b) > score(a, b + 1),
                "frame {a}: gap {} scores {} ≤ gap {} {}",
                b - a,
                score(a, b),
                b + 1 - a,
                score(a, b + 1)
            );
        }
    }
    let kept: Vec<String> = std::fs::read_to_string(out.join("pairs.txt"))
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    assert_eq!(kept.len(), rows.iter().filter(|r| r.3).count());
    for f in 1..=5 {
        let n = format!("color/{f}.png");
        let mine = kept.iter().filter(|l| l.split(' ').any(|x| x == n)).count();
        assert!(mine >= 2, "{n} keeps {mine} pairs");
    }
    std::fs::remove_dir_all(&d).ok();
}

/// `pairs --exhaustive --model`: every pair of the folder scored once through the embedding
/// cache (each image embedded once), the hloc file in `name0 name1` lines.
#[test]
fn pair_selection_with_the_model_is_plumbed_through() {
    let c = Collection::new("pairs-model", 4);
    let out = c.dir.join("out");
    let o = exec(&[
        "pairs",
        "--cpu",
        "--model",
        s(&c.model),
        "--exhaustive",
        "--images",
        s(&c.imgs),
        "--top-k",
        "1",
        "-o",
        s(&out),
    ]);
    ok(&o, "pairs --model");
    let rows = tsv(&out.join("scores.tsv"));
    assert_eq!(rows.len(), 6, "4 images: 6 pairs");
    assert!(rows.iter().all(|r| (0.0..=1.0).contains(&r.2)));
    let lines = std::fs::read_to_string(out.join("pairs.txt")).unwrap();
    for l in lines.lines() {
        let t: Vec<&str> = l.split(' ').collect();
        assert!(t.len() == 2 && c.names.contains(&t[0].to_string()), "{l}");
    }
    assert!(!lines.is_empty());
    std::fs::remove_dir_all(&c.dir).ok();
}

/// On the GPU (lavapipe in CI): `covis --pairs` in batches of 3 pairs per pair step (groups of
/// 3 and 2) writes the same files as one pair per step.
#[test]
fn gpu_pair_batches_equal_one_by_one() {
    if support::gpu_or_skip().is_none() {
        return;
    }
    let c = Collection::new("gpu-batch", 4);
    let pairs = c.dir.join("pairs.txt");
    let text: String = [(0, 1), (2, 3), (0, 2), (1, 3), (3, 0)]
        .iter()
        .map(|&(i, j)| format!("{} {}\n", c.names[i], c.names[j]))
        .collect();
    std::fs::write(&pairs, text).unwrap();
    let run = |n: &str| {
        let out = c.dir.join(format!("out-b{n}"));
        let so = ok(
            &exec(&[
                "covis",
                "--gpu",
                "--model",
                s(&c.model),
                "--images",
                s(&c.imgs),
                "--pairs",
                s(&pairs),
                "-o",
                s(&out),
                "--pair-batch",
                n,
            ]),
            "gpu batch",
        );
        assert!(so.contains(&format!("pair batch {n}")), "{so}");
        assert!(so.contains("5 done now"), "{so}");
        files(&out)
    };
    let (one, three) = (run("1"), run("3"));
    assert_eq!(
        one.keys().collect::<Vec<_>>(),
        three.keys().collect::<Vec<_>>()
    );
    for (p, x) in &one {
        assert!(
            x == &three[p],
            "{} differs between pair batches 1 and 3",
            p.display()
        );
    }
}

/// `bench --collection` runs on the CPU backend and on the GPU path (lavapipe in CI): one JSON
/// document whose stage times add up, whose outputs agree both ways and across pair batches.
#[test]
fn collection_bench_runs_on_both_backends() {
    // Bad sizes are errors naming the flag (a sample larger than the pairs is not clamped).
    for (flag, val, want) in [
        ("--pairs-per-image", "0", "at least one partner"),
        (
            "--per-pair-sample",
            "0",
            "from 1 to the collection's 6 pairs",
        ),
        (
            "--per-pair-sample",
            "7",
            "from 1 to the collection's 6 pairs",
        ),
    ] {
        let base = [
            "bench",
            "--model",
            "random",
            "--cpu-only",
            "--collection",
            "4",
        ];
        let mut args = base.to_vec();
        if flag == "--per-pair-sample" {
            args.extend(["--pairs-per-image", "2"]);
        }
        args.extend([flag, val]);
        let o = exec(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(&format!("{flag} {val}")) && err.contains(want),
            "{flag} {val}: {err}"
        );
        assert!(!err.contains("panicked"), "{flag} {val}: {err}");
    }
    let mut backends = vec![vec!["--cpu-only"]];
    if support::gpu_or_skip().is_some() {
        backends.push(vec!["--gpu"]);
    }
    for extra in backends {
        let mut args = vec![
            "bench",
            "--model",
            "random",
            "--collection",
            "4",
            "--pairs-per-image",
            "2",
            "--json",
        ];
        args.extend_from_slice(&extra);
        let so = ok(&exec(&args), "bench --collection");
        let v: serde_json::Value = serde_json::from_str(&so).expect("one JSON document");
        assert_eq!(v["images"], 4, "{extra:?}: {v}");
        // Each image with its next 2, cyclically: (0,2) and (2,0) are one pair, so are (1,3), (3,1).
        assert_eq!(v["pairs"], 6, "{extra:?}: {v}");
        assert_eq!(v["per_pair_sample"], 3, "{extra:?}: {v}");
        for k in ["per_pair_s", "embed_s_per_image", "pair_step_s", "cached_s"] {
            let x = v[k].as_f64().unwrap_or(f64::NAN);
            assert!(x > 0.0 && x.is_finite(), "{extra:?}: {k} = {x}");
        }
        assert_eq!(v["max_abs_logit_diff"], 0.0, "{extra:?}: {v}");
        let b = v["pair_batches"].as_array().expect("pair batches");
        // Batches of 1, 2 and 4 (8 > 6 pairs).
        assert_eq!(b.len(), 3, "{extra:?}: {v}");
        for r in b {
            assert_eq!(r["max_abs_logit_diff"], 0.0, "{extra:?}: {r}");
        }
    }
}
