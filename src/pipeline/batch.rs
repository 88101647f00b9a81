//! The batch side of `samatcher covis --pairs`: the pair file, folder keys, resume checks, the
//! output-folder lock, stale stages and interruption.
//!
//! * **Pair file.** One pair per line; blank lines and `#` comments are skipped. A line with a
//!   tab is split on tabs (names may then contain spaces); otherwise on whitespace, where a
//!   name with spaces is written in double quotes (`"my dir/a.png" b.png`). Tokens after the
//!   first two are ignored (the dloc pair files carry intrinsics and poses there).
//! * **Folder keys** are unique by construction and stable when lines are added or removed:
//!   `<stem0>-<stem1>-<h>`, where `h` is 12 hex digits of SHA-256 over the two names, so a key
//!   depends only on its own pair. A repeated identical pair shares its folder (computed once,
//!   noted); two different pairs with one key (a 48-bit hash collision) are an error.
//! * **Resume.** A folder counts as done only if its `result.json` names the same two images and
//!   the same model (SHA-256, or label for in-memory weights); otherwise the batch stops with an
//!   error naming the folder, never overwriting or skipping it silently.
//! * **Lock.** A batch holds an advisory lock (`.samatcher-batch[-i-of-n].lock`, `flock`) on its
//!   output folder for its whole run; a second process on the same folder and shard refuses with a
//!   message naming the holder (`--shard i/n` is the way to run several at once).
//! * **Stale stages** `.partial-<key>-<pid>` of processes that no longer run (killed mid-write)
//!   are removed on start.
//! * **Interruption.** SIGINT/SIGTERM during a batch finish the pair being written (a folder
//!   appears whole or not at all) and stop; a second signal exits at once (its stage is a stale
//!   stage for the next run). Rerunning resumes with the first pair not done.

use crate::error::{Error, Result};
use crate::fsutil::stem;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};

/// One batch line.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchPair {
    /// 0-based index among the non-blank, non-comment lines (as the pair-file readers count).
    pub index: usize,
    pub line: usize,
    pub name0: String,
    pub name1: String,
    /// Folder name, see [`pair_key`].
    pub key: String,
}

/// The folder key of a pair (module docs).
pub fn pair_key(name0: &str, name1: &str) -> String {
    let mut h = Sha256::new();
    h.update((name0.len() as u64).to_le_bytes());
    h.update(name0.as_bytes());
    h.update(name1.as_bytes());
    let d = h.finalize();
    let hex: String = d[..6].iter().map(|b| format!("{b:02x}")).collect();
    // One path component whatever the names: separators and control characters become `_`,
    // and a key never starts with `.` (hidden, or mistaken for a `.partial-` stage).
    let clean = |s: String| -> String {
        s.chars()
            .map(|c| {
                if c == '/' || c == '\\' || c.is_control() {
                    '_'
                } else {
                    c
                }
            })
            .collect()
    };
    let key = format!("{}-{}-{hex}", clean(stem(name0)), clean(stem(name1)));
    if key.starts_with('.') {
        format!("_{key}")
    } else {
        key
    }
}

/// The tokens of one pair-file line (module docs), or a message.
pub fn split_line(t: &str) -> std::result::Result<Vec<String>, String> {
    if t.contains('\t') {
        return Ok(t
            .split('\t')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(String::from)
            .collect());
    }
    let mut out = Vec::new();
    let mut chars = t.chars().peekable();
    while let Some(&c) = chars.peek() {
        if c.is_whitespace() {
            chars.next();
            continue;
        }
        let mut tok = String::new();
        if c == '"' {
            chars.next();
            let mut closed = false;
            for c in chars.by_ref() {
                if c == '"' {
                    closed = true;
                    break;
                }
                tok.push(c);
            }
            if !closed {
                return Err("unterminated double quote".into());
            }
        } else {
            while let Some(&c) = chars.peek() {
                if c.is_whitespace() {
                    break;
                }
                if c == '"' {
                    return Err("a double quote inside a name (quote the whole name)".into());
                }
                tok.push(c);
                chars.next();
            }
        }
        out.push(tok);
    }
    Ok(out)
}

/// A parsed batch file.
#[derive(Debug, Default)]
pub struct Batch {
    /// The distinct pairs, in file order.
    pub pairs: Vec<BatchPair>,
    /// Lines that are not pairs: `(line, message)`, reported as failures.
    pub bad: Vec<(usize, String)>,
    /// Repeated identical pairs: `(line, first line)`, computed once.
    pub repeats: Vec<(usize, usize)>,
}

/// Reads a batch pair file (module docs).
pub fn read_batch(path: &Path) -> Result<Batch> {
    let text = crate::fsutil::read_text(path, "pair file")?;
    parse_batch(&text)
}

/// [`read_batch`] on the file's text.
pub fn parse_batch(text: &str) -> Result<Batch> {
    let mut b = Batch::default();
    let mut by_key: HashMap<String, usize> = HashMap::new();
    let mut index = 0;
    for (ln, l) in text.lines().enumerate() {
        let t = l.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let line = ln + 1;
        match split_line(t) {
            Err(m) => b.bad.push((line, format!("line {line}: {m}"))),
            Ok(tok) if tok.len() < 2 => b.bad.push((
                line,
                format!("line {line}: needs two image paths (quote names with spaces or use tabs)"),
            )),
            Ok(tok) => {
                let key = pair_key(&tok[0], &tok[1]);
                if let Some(&i) = by_key.get(&key) {
                    let first = &b.pairs[i];
                    if first.name0 == tok[0] && first.name1 == tok[1] {
                        b.repeats.push((line, first.line));
                    } else {
                        return Err(Error::Input(format!(
                            "pair file: lines {} and {line} are different pairs with the same \
                             folder key `{key}` (hash collision): rename one image",
                            first.line
                        )));
                    }
                } else {
                    by_key.insert(key.clone(), b.pairs.len());
                    b.pairs.push(BatchPair {
                        index,
                        line,
                        name0: tok[0].clone(),
                        name1: tok[1].clone(),
                        key,
                    });
                }
            }
        }
        index += 1;
    }
    Ok(b)
}

/// What an existing pair folder holds.
#[derive(Debug, PartialEq)]
pub enum Done {
    /// No complete result.
    No,
    /// A complete result for this pair and model.
    Yes,
    /// A complete result of something else (the message says what).
    Other(String),
}

/// Whether `dir` holds the result of `p` computed by the model `model` (its `result.json`'s
/// `model` object: `sha256` compared when both have one, else `label`).
pub fn done_state(dir: &Path, p: &BatchPair, model: &serde_json::Value) -> Done {
    let rj = dir.join("result.json");
    if !rj.is_file() {
        return Done::No;
    }
    let doc: serde_json::Value = match crate::fsutil::read_text(&rj, "result.json")
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
    {
        Some(d) => d,
        None => return Done::Other(format!("{} is not readable JSON", rj.display())),
    };
    let img = |v: usize| doc["views"][v]["image"].as_str().map(String::from);
    if img(0).as_deref() != Some(&p.name0) || img(1).as_deref() != Some(&p.name1) {
        return Done::Other(format!(
            "{} is the result of the pair {:?} {:?}, not {} {}",
            rj.display(),
            img(0).unwrap_or_default(),
            img(1).unwrap_or_default(),
            p.name0,
            p.name1
        ));
    }
    let m = &doc["model"];
    let same = match (m["sha256"].as_str(), model["sha256"].as_str()) {
        (Some(a), Some(b)) => a == b,
        _ => m["label"] == model["label"],
    };
    if !same {
        return Done::Other(format!(
            "{} was computed by another model ({}), not {}",
            rj.display(),
            m["label"],
            model["label"]
        ));
    }
    Done::Yes
}

/// The advisory lock of a batch on its output folder, held until dropped.
#[derive(Debug)]
pub struct BatchLock {
    _file: File,
    pub path: PathBuf,
}

/// Takes the lock of `out` for the shard `shard` (`None`: the whole file).
pub fn lock_out_dir(out: &Path, shard: Option<(usize, usize)>) -> Result<BatchLock> {
    let name = match shard {
        Some((i, n)) => format!(".samatcher-batch-{i}-of-{n}.lock"),
        None => ".samatcher-batch.lock".into(),
    };
    let path = out.join(name);
    let f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| Error::io(&path, e))?;
    match f.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let holder = std::fs::read_to_string(&path).unwrap_or_default();
            return Err(Error::Input(format!(
                "{}: another samatcher batch ({}) is writing this folder{}: wait for it to \
                 finish, or run disjoint shards with --shard i/n",
                out.display(),
                if holder.trim().is_empty() {
                    "pid unknown".to_string()
                } else {
                    format!("pid {}", holder.trim())
                },
                shard.map_or(String::new(), |(i, n)| format!(" (shard {i}/{n})"))
            )));
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(Error::io(&path, e)),
    }
    let _ = f.set_len(0);
    let _ = std::fs::write(&path, std::process::id().to_string());
    Ok(BatchLock { _file: f, path })
}

/// Whether process `pid` runs (Linux: `/proc/<pid>`; elsewhere assumed running, so nothing of
/// another process is ever removed).
fn pid_alive(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        true
    }
}

/// Removes `.partial-<key>-<pid>` stages (and `.<name>.tmp<pid>` files) of dead processes in
/// `out`; returns how many.
pub fn clean_stale(out: &Path) -> usize {
    let Ok(rd) = std::fs::read_dir(out) else {
        return 0;
    };
    let me = std::process::id();
    let mut n = 0;
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let pid = if let Some(rest) = name.strip_prefix(".partial-") {
            rest.rsplit('-').next().and_then(|p| p.parse::<u32>().ok())
        } else if name.starts_with('.') && name.contains(".tmp") {
            name.rsplit(".tmp")
                .next()
                .and_then(|p| p.parse::<u32>().ok())
        } else {
            None
        };
        let Some(pid) = pid else { continue };
        if pid != me && pid_alive(pid) {
            continue;
        }
        let p = e.path();
        let r = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        if r.is_ok() {
            n += 1;
        }
    }
    n
}

static INTERRUPTED: std::sync::atomic::AtomicI32 = std::sync::atomic::AtomicI32::new(0);

/// The signal that interrupted the batch (0: none).
pub fn interrupted() -> i32 {
    INTERRUPTED.load(std::sync::atomic::Ordering::SeqCst)
}

#[cfg(unix)]
extern "C" fn on_signal(sig: libc::c_int) {
    if INTERRUPTED.swap(sig, std::sync::atomic::Ordering::SeqCst) != 0 {
        // Second signal: leave now (async-signal-safe).
        unsafe { libc::_exit(128 + sig) };
    }
}

/// Routes SIGINT and SIGTERM to [`interrupted`] for the rest of the process (module docs).
pub fn catch_interrupts() {
    #[cfg(unix)]
    unsafe {
        let h = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        libc::signal(libc::SIGINT, h);
        libc::signal(libc::SIGTERM, h);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_unique_and_stable() {
        // The colliding trio of the old scheme: three distinct folders, or one shared by repeats.
        let b = parse_batch("1.png 2.png\n1.png 2.png\n1.png 2-000001.png\n").unwrap();
        assert_eq!(b.pairs.len(), 2);
        assert_eq!(b.repeats, vec![(2, 1)]);
        assert_ne!(b.pairs[0].key, b.pairs[1].key);
        // Adding lines (a duplicate, another pair) does not rename existing folders.
        let b2 =
            parse_batch("x.png y.png\n1.png 2.png\n1.png 2.png\n1.png 2-000001.png\n").unwrap();
        assert_eq!(b2.pairs[1].key, b.pairs[0].key);
        assert_eq!(b2.pairs[2].key, b.pairs[1].key);
        // Stems joined by '-' cannot collide either.
        assert_ne!(pair_key("a-b.png", "c.png"), pair_key("a.png", "b-c.png"));
        assert!(pair_key("d/1.png", "e/2.png").starts_with("1-2-"));
        // Always one path component, never hidden.
        for (a, b) in [
            ("x/..", "y"),
            ("..", "."),
            (".partial", "1"),
            ("a\\b", "c\n"),
        ] {
            let k = pair_key(a, b);
            assert!(
                !k.contains(['/', '\\', '\n']) && !k.starts_with('.'),
                "{k:?}"
            );
        }
    }

    #[test]
    fn names_with_spaces_by_quotes_or_tabs() {
        let b = parse_batch("\"my dir/a.png\" b.png 1 2\nc d.png\te.png\n\"open b.png\n").unwrap();
        assert_eq!(b.pairs[0].name0, "my dir/a.png");
        assert_eq!(b.pairs[0].name1, "b.png");
        assert_eq!(b.pairs[1].name0, "c d.png");
        assert_eq!(b.pairs[1].name1, "e.png");
        assert_eq!(b.bad.len(), 1);
        assert!(b.bad[0].1.contains("unterminated"), "{:?}", b.bad);
    }

    #[test]
    fn resume_checks_pair_and_model() {
        let d = std::env::temp_dir().join(format!("samatcher-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        let p = parse_batch("a.png b.png\n").unwrap().pairs.remove(0);
        let model = serde_json::json!({"label": "m", "sha256": "aa"});
        assert_eq!(done_state(&d, &p, &model), Done::No);
        let doc = |i0: &str, sha: &str| {
            serde_json::json!({"views": [{"image": i0}, {"image": "b.png"}],
                               "model": {"label": "m", "sha256": sha}})
            .to_string()
        };
        std::fs::write(d.join("result.json"), doc("a.png", "aa")).unwrap();
        assert_eq!(done_state(&d, &p, &model), Done::Yes);
        std::fs::write(d.join("result.json"), doc("z.png", "aa")).unwrap();
        assert!(matches!(done_state(&d, &p, &model), Done::Other(m) if m.contains("z.png")));
        std::fs::write(d.join("result.json"), doc("a.png", "bb")).unwrap();
        assert!(
            matches!(done_state(&d, &p, &model), Done::Other(m) if m.contains("another model"))
        );
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn lock_refuses_a_second_holder_and_stale_stages_go() {
        let d = std::env::temp_dir().join(format!("samatcher-lock-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        let l = lock_out_dir(&d, None).unwrap();
        let e = lock_out_dir(&d, None).unwrap_err().to_string();
        assert!(
            e.contains("another samatcher batch") && e.contains("--shard"),
            "{e}"
        );
        // Another shard has its own lock.
        let _s = lock_out_dir(&d, Some((0, 2))).unwrap();
        drop(l);
        let _l = lock_out_dir(&d, None).unwrap();
        // A stage of a dead pid (pid_max is below 2^22 on Linux) goes, a live one stays.
        std::fs::create_dir_all(d.join(".partial-a-b-0123-4194999")).unwrap();
        std::fs::write(d.join(".partial-a-b-0123-4194999/mask0.png"), b"x").unwrap();
        std::fs::write(d.join(".covis-failures.txt.tmp4194999"), b"x").unwrap();
        // pid 1 always runs.
        std::fs::create_dir_all(d.join(".partial-k-1")).unwrap();
        let n = clean_stale(&d);
        if cfg!(target_os = "linux") {
            assert_eq!(n, 2);
            assert!(!d.join(".partial-a-b-0123-4194999").exists());
        }
        assert!(d.join(".partial-k-1").exists());
        std::fs::remove_dir_all(&d).ok();
    }
}
