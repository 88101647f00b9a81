//! `samatcher covis --pairs … --shard i/n`, the way the job files under `examples/slurm` and
//! `examples/k8s` run it: two shards at once into one output folder give, file for file, the
//! unsharded run (the shards are started through the Slurm script itself). Compared byte for byte, except two things that must differ:
//! * `result.json`'s `timings_ms` (wall-clock milliseconds of that run) — compared with it
//!   removed, every other field equal;
//! * the batch lock files `.samatcher-batch[-i-of-n].lock`, named by shard on purpose (one
//!   writer per shard) — listed separately and checked by name — and each pair folder's lock
//!   file `.samatcher.lock` (it holds the writer's pid).

mod support;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};

fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

fn is_lock(p: &Path) -> bool {
    let n = p.file_name().unwrap_or_default().to_string_lossy();
    (n.starts_with(".samatcher-batch") && n.ends_with(".lock")) || n == ".samatcher.lock"
}

fn covis(model: &Path, out: &Path) -> std::process::Child {
    let data = support::test_data("slambook_rgbd");
    let mut c = Command::new(env!("CARGO_BIN_EXE_samatcher"));
    c.args(["covis", "--cpu", "--model"])
        .arg(model)
        .arg("--pairs")
        .arg(data.join("pairs.txt"))
        .arg("--images")
        .arg(&data)
        .arg("-o")
        .arg(out);
    c.spawn().unwrap()
}

/// Array task `task` of a 2-task array of `script` (under `examples/slurm/`): the Slurm script
/// itself, run by bash with the variables Slurm sets; `cache` is the embedding cache of the
/// two-stage job.
fn slurm(script: &str, model: &Path, out: &Path, task: usize, cache: Option<&Path>) -> Child {
    let data = support::test_data("slambook_rgbd");
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples/slurm")
        .join(script);
    let mut c = Command::new("bash");
    if let Some(d) = cache {
        c.env("CACHE", d).env("LIST", data.join("pairs.txt"));
    }
    c.arg(script)
        .env("SLURM_ARRAY_TASK_ID", task.to_string())
        .env("SLURM_ARRAY_TASK_MAX", "1")
        .env("SAMATCHER", env!("CARGO_BIN_EXE_samatcher"))
        .env("SAMATCHER_FLAGS", "--cpu")
        .env("MODEL", model)
        .env("PAIRS", data.join("pairs.txt"))
        .env("IMAGES", &data)
        .env("OUT", out)
        .spawn()
        .unwrap()
}

fn slurm_task(model: &Path, out: &Path, task: usize) -> Child {
    slurm("covis-array.sbatch", model, out, task, None)
}

/// The Kubernetes manifest runs the same command with `--shard INDEX/SHARDS`, and its
/// completions, parallelism and SHARDS agree.
#[test]
fn k8s_manifest_is_consistent() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/k8s/covis-indexed-job.yaml");
    let y = std::fs::read_to_string(p).unwrap();
    let field = |k: &str| -> String {
        let l = y
            .lines()
            .find(|l| l.trim_start().starts_with(k))
            .unwrap_or_else(|| panic!("{k}"));
        l.split_once(':')
            .unwrap()
            .1
            .trim()
            .trim_matches('"')
            .to_string()
    };
    assert_eq!(field("completionMode:"), "Indexed");
    let n = field("completions:");
    assert_eq!(field("parallelism:"), n);
    let shards = y
        .lines()
        .skip_while(|l| !l.contains("name: SHARDS"))
        .nth(1)
        .unwrap();
    assert_eq!(
        shards.split_once(':').unwrap().1.trim().trim_matches('"'),
        n
    );
    assert!(y.contains("samatcher covis") && y.contains("--pairs"));
    assert!(y.contains(r#"--shard "${JOB_COMPLETION_INDEX}/${SHARDS}""#));
}

#[test]
fn two_shards_equal_the_unsharded_run() {
    let model = support::golden_file("tiny_flash_seed7");
    let d = support::tmpdir("shards");
    let (full, sharded) = (d.join("full"), d.join("sharded"));
    std::fs::create_dir_all(&sharded).unwrap();
    // The two shards run at the same time into one folder, as array tasks on a shared disk do.
    let mut jobs = vec![
        covis(&model, &full),
        slurm_task(&model, &sharded, 0),
        slurm_task(&model, &sharded, 1),
    ];
    for j in &mut jobs {
        assert!(j.wait().unwrap().success(), "a covis run failed");
    }
    assert_same_run(&full, &sharded);
}

/// The two-stage collection job: `embed-array.sbatch` as two concurrent tasks into one cache,
/// then `covis-array.sbatch` with that cache as two concurrent tasks: the union equals the
/// single-process run without a cache, file for file, and the second stage computes no trunk.
#[test]
fn two_stage_collection_job_equals_the_single_run() {
    let model = support::golden_file("tiny_flash_seed7");
    let d = support::tmpdir("two-stage");
    let (full, sharded, cache) = (d.join("full"), d.join("sharded"), d.join("cache"));
    let mut jobs = vec![
        covis(&model, &full),
        slurm("embed-array.sbatch", &model, &cache, 0, Some(&cache)),
        slurm("embed-array.sbatch", &model, &cache, 1, Some(&cache)),
    ];
    for j in &mut jobs {
        assert!(j.wait().unwrap().success(), "a stage-1 run failed");
    }
    let entries = files(&cache).len();
    assert!(entries >= 2, "{entries} cache entries");
    let out = |t: usize| {
        slurm("covis-array.sbatch", &model, &sharded, t, Some(&cache))
            .wait_with_output()
            .unwrap()
    };
    std::fs::create_dir_all(&sharded).unwrap();
    let (o0, o1) = std::thread::scope(|s| {
        let a = s.spawn(|| out(0));
        let b = s.spawn(|| out(1));
        (a.join().unwrap(), b.join().unwrap())
    });
    for o in [&o0, &o1] {
        assert!(o.status.success(), "a stage-2 task failed");
    }
    assert_eq!(
        files(&cache).len(),
        entries,
        "stage 2 embedded images again"
    );
    assert_same_run(&full, &sharded);
}

/// `full` (one process) and `sharded` (two shards) hold the same results, file for file.
fn assert_same_run(full: &Path, sharded: &Path) {
    let (a, b) = (files(full), files(sharded));
    let locks = |m: &BTreeMap<PathBuf, Vec<u8>>| -> Vec<String> {
        m.keys()
            .filter(|p| is_lock(p) && p.components().count() == 1)
            .map(|p| p.display().to_string())
            .collect()
    };
    for l in locks(&a) {
        assert_eq!(l, ".samatcher-batch.lock");
    }
    for l in locks(&b) {
        assert!(
            l == ".samatcher-batch-0-of-2.lock" || l == ".samatcher-batch-1-of-2.lock",
            "{l}"
        );
    }
    let strip = |m: BTreeMap<PathBuf, Vec<u8>>| -> BTreeMap<PathBuf, Vec<u8>> {
        m.into_iter().filter(|(p, _)| !is_lock(p)).collect()
    };
    let (a, b) = (strip(a), strip(b));
    let names = |m: &BTreeMap<PathBuf, Vec<u8>>| m.keys().cloned().collect::<Vec<_>>();
    assert_eq!(names(&a), names(&b), "the shards' union holds other files");
    let pairs = a.keys().filter(|p| p.ends_with("result.json")).count();
    assert_eq!(pairs, 10, "the 10 slambook pairs");
    for (p, x) in &a {
        let y = &b[p];
        if p.ends_with("result.json") {
            let mut jx: serde_json::Value = serde_json::from_slice(x).unwrap();
            let mut jy: serde_json::Value = serde_json::from_slice(y).unwrap();
            for j in [&mut jx, &mut jy] {
                assert!(j.as_object_mut().unwrap().remove("timings_ms").is_some());
            }
            assert_eq!(jx, jy, "{}: differs beyond timings_ms", p.display());
        } else {
            assert!(x == y, "{}: bytes differ", p.display());
        }
    }
    println!(
        "shards 0/2 + 1/2 = unsharded: {} files in {pairs} pair folders equal",
        a.len()
    );
}
