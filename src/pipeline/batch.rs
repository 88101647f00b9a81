//! The batch side of `samatcher covis --pairs`: the pair file, folder keys, resume checks, the
//! output-folder lock, stale stages and interruption.
//!
//! * **Pair file.** One pair per line; blank lines and `#` comments are skipped. A line with a
//!   tab is split on tabs (names may then contain spaces); otherwise on whitespace, where a
//!   name with spaces is written in double quotes (`"my dir/a.png" b.png`). Tokens after the
//!   first two are ignored (the dloc pair files carry intrinsics and poses there).
//!   A UTF-8 byte-order mark is skipped and `\r\n`, `\n` or a lone `\r` end a line
//!   ([`crate::fsutil::text_lines`]).
//! * **Folder keys** are unique by construction and stable when lines are added or removed:
//!   [`crate::fsutil::pair_key`]. A repeated identical pair shares its folder (computed once,
//!   noted); two different pairs with one key (a 48-bit hash collision) are an error.
//! * **Writing** a pair folder follows the one staging rule of [`crate::pipeline::output`] (a
//!   new folder appears whole; an existing one is locked and swapped in, `result.json` last), as
//!   single-pair mode does.
//! * **Resume.** A folder counts as done only if its `result.json` records the same run
//!   ([`crate::pipeline::output::RunInfo::record`]: image names, image root, image content
//!   hashes, model, config, preprocessing, precision, engine version) and its files are the ones
//!   it lists. A done folder without `raw.safetensors` is computed again when `--raw` asks for
//!   it. Any other difference stops the batch with an error naming the folder and what differs,
//!   never overwriting or skipping it silently.
//! * **Lock.** A batch holds an advisory lock (`.samatcher-batch[-i-of-n].lock`, `flock`) on its
//!   output folder for its whole run; a second process on the same folder and shard refuses with a
//!   message naming the holder (`--shard i/n` is the way to run several at once).
//! * **Stale files.** The engine's temporary files (`.samatcher-tmp-<pid>-…`) and stages
//!   (`.samatcher-stage-<pid>` holding the engine's marker) of processes that no longer run are
//!   removed on start, and a pair folder's stale stage when it is written again; nothing else
//!   is ([`crate::fsutil::write`]).
//! * **Interruption.** SIGINT/SIGTERM during a batch finish the pair being written (a folder
//!   appears whole or not at all) and stop; a second signal exits at once (the folder is then
//!   marked incomplete, or still holds its previous result). Rerunning resumes with the first
//!   pair not done.

use crate::error::{Error, Result};
use std::collections::HashMap;
use std::path::Path;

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

/// The folder key of a pair (module docs): [`crate::fsutil::pair_key`].
pub use crate::fsutil::pair_key;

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

/// The pairs of a frame list (one name per line, `#` comments and blank lines skipped): each
/// frame with its `window` predecessors, `(frame[i−d], frame[i])` for d = 1..window, in frame
/// order. A repeated frame name is an error (a list, not a pair file).
pub fn sequence_batch(text: &str, window: usize) -> Result<Batch> {
    if window == 0 {
        return Err(Error::Input(
            "--window 0: each frame needs at least one predecessor".into(),
        ));
    }
    let mut frames: Vec<(usize, String)> = Vec::new();
    let mut seen: HashMap<String, usize> = HashMap::new();
    for (line, l) in crate::fsutil::text_lines(text) {
        let t = l.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let tok =
            split_line(t).map_err(|m| Error::Input(format!("frame list line {line}: {m}")))?;
        let name = tok.into_iter().next().unwrap_or_default();
        if let Some(first) = seen.insert(name.clone(), line) {
            return Err(Error::Input(format!(
                "frame list: line {line} repeats the frame `{name}` of line {first}"
            )));
        }
        frames.push((line, name));
    }
    let mut b = Batch::default();
    for i in 0..frames.len() {
        for d in 1..=window.min(i) {
            let (name0, name1) = (frames[i - d].1.clone(), frames[i].1.clone());
            let key = pair_key(&name0, &name1);
            b.pairs.push(BatchPair {
                index: b.pairs.len(),
                line: frames[i].0,
                name0,
                name1,
                key,
            });
        }
    }
    Ok(b)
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
    for (line, l) in crate::fsutil::text_lines(text) {
        let t = l.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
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
    /// No complete result (or one to compute again: see the module docs).
    No,
    /// A complete result of this run's options.
    Yes,
    /// A complete result of something else (the message says what).
    Other(String),
}

/// Whether `dir` holds the result of the run `want` ([`RunInfo::record`]) (module docs).
///
/// [`RunInfo::record`]: crate::pipeline::output::RunInfo::record
pub fn done_state(dir: &Path, want: &serde_json::Value) -> Done {
    use crate::pipeline::output::{sha256_hex, INCOMPLETE_MARK};
    let rj = dir.join("result.json");
    if !rj.is_file() || dir.join(INCOMPLETE_MARK).exists() {
        return Done::No;
    }
    let doc: serde_json::Value = match crate::fsutil::read_text(&rj, "result.json")
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
    {
        Some(d) => d,
        None => return Done::Other(format!("{} is not readable JSON", rj.display())),
    };
    let have = &doc["run"];
    if !have.is_object() {
        return Done::Other(format!(
            "{} was written by an earlier samatcher that did not record its options",
            rj.display()
        ));
    }
    let show = |v: &serde_json::Value| match v {
        serde_json::Value::Null => "none".to_string(),
        v => v.to_string(),
    };
    let mut diff = Vec::new();
    for (k, w) in want.as_object().into_iter().flatten() {
        if k == "raw" || k == "model_label" {
            continue;
        }
        // An in-memory model (no SHA-256) is compared by its label.
        if k == "model_sha256" && w.is_null() {
            if have["model_label"] != want["model_label"] {
                diff.push(format!(
                    "model {} (this run: {})",
                    show(&have["model_label"]),
                    show(&want["model_label"])
                ));
            }
            continue;
        }
        if &have[k] != w {
            diff.push(format!("{k} {} (this run: {})", show(&have[k]), show(w)));
        }
    }
    if !diff.is_empty() {
        return Done::Other(format!(
            "{} was computed with other options: {}",
            rj.display(),
            diff.join(", ")
        ));
    }
    for (name, sha) in doc["files"].as_object().into_iter().flatten() {
        let p = dir.join(name);
        let ok = crate::fsutil::read_bounded(&p, crate::decode::MAX_FILE_BYTES, "output file")
            .is_ok_and(|b| Some(sha256_hex(&b).as_str()) == sha.as_str());
        if !ok {
            return Done::Other(format!(
                "{} is missing or is not the file {} lists (edited, or mixed with another result)",
                p.display(),
                rj.display()
            ));
        }
    }
    if want["raw"] == true && have["raw"] != true {
        return Done::No;
    }
    Done::Yes
}

/// The advisory lock of a batch on its output folder, held until dropped.
pub type BatchLock = crate::fsutil::write::FileLock;

/// Takes the lock of `out` for the shard `shard` (`None`: the whole file).
pub fn lock_out_dir(out: &Path, shard: Option<(usize, usize)>) -> Result<BatchLock> {
    use crate::fsutil::write::{FileLock, Lock};
    let name = match shard {
        Some((i, n)) => format!(".samatcher-batch-{i}-of-{n}.lock"),
        None => ".samatcher-batch.lock".into(),
    };
    match FileLock::try_take(&out.join(name))? {
        Lock::Taken(l) => Ok(l),
        Lock::Busy(pid) => Err(Error::Input(format!(
            "{}: another samatcher batch ({}) is writing this folder{}: wait for it to \
             finish, or run disjoint shards with --shard i/n",
            out.display(),
            pid.map_or_else(|| "pid unknown".to_string(), |p| format!("pid {p}")),
            shard.map_or(String::new(), |(i, n)| format!(" (shard {i}/{n})"))
        ))),
    }
}

/// Removes the engine's stale temporary files and stages in `out` (module docs); returns how
/// many.
pub fn clean_stale(out: &Path) -> usize {
    crate::fsutil::write::clean_stale_temps(out) + crate::fsutil::write::clean_stale_stages(out)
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
    fn resume_compares_every_option_and_the_files() {
        let d = std::env::temp_dir().join(format!("samatcher-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        let want = serde_json::json!({"images": ["a.png", "b.png"], "image_root": "/r",
            "image_sha256": ["1", "2"], "model_sha256": "aa", "model_label": "m",
            "config_sha256": "c", "precision": "f32", "stride": 1, "bgr": false,
            "raw": false, "version": "0"});
        assert_eq!(done_state(&d, &want), Done::No);
        let write = |run: &serde_json::Value, files: serde_json::Value| {
            let doc = serde_json::json!({"run": run, "files": files});
            std::fs::write(d.join("result.json"), doc.to_string()).unwrap();
        };
        std::fs::write(d.join("mask0.png"), b"m0").unwrap();
        let files = serde_json::json!({"mask0.png": crate::pipeline::output::sha256_hex(b"m0")});
        write(&want, files.clone());
        assert_eq!(done_state(&d, &want), Done::Yes);
        // Each option that changes a result makes the folder someone else's.
        for (k, v) in [
            ("images", serde_json::json!(["z.png", "b.png"])),
            ("image_root", serde_json::json!("/other")),
            ("image_sha256", serde_json::json!(["1", "changed"])),
            ("model_sha256", serde_json::json!("bb")),
            ("config_sha256", serde_json::json!("c2")),
            ("precision", serde_json::json!("f16")),
            ("stride", serde_json::json!(8)),
            ("bgr", serde_json::json!(true)),
        ] {
            let mut other = want.clone();
            other[k] = v;
            write(&other, files.clone());
            match done_state(&d, &want) {
                Done::Other(m) => assert!(m.contains(k), "{k}: {m}"),
                s => panic!("{k}: {s:?}"),
            }
        }
        // --raw asks for more: computed again; an edited file is refused; no record: refused.
        write(&want, files.clone());
        let mut raw = want.clone();
        raw["raw"] = true.into();
        assert_eq!(done_state(&d, &raw), Done::No);
        std::fs::write(d.join("mask0.png"), b"other").unwrap();
        assert!(matches!(done_state(&d, &want), Done::Other(m) if m.contains("mask0.png")));
        std::fs::write(d.join("result.json"), "{\"views\": []}").unwrap();
        assert!(matches!(done_state(&d, &want), Done::Other(m) if m.contains("earlier")));
        // A folder marked incomplete is not done.
        std::fs::write(d.join("mask0.png"), b"m0").unwrap();
        write(&want, files);
        std::fs::write(d.join(crate::pipeline::output::INCOMPLETE_MARK), b"1").unwrap();
        assert_eq!(done_state(&d, &want), Done::No);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn lines_end_at_cr_and_a_bom_is_no_name() {
        let b = parse_batch("\u{feff}a.png b.png\rc.png d.png\r\ne.png f.png").unwrap();
        let names: Vec<(&str, usize)> =
            b.pairs.iter().map(|p| (p.name0.as_str(), p.line)).collect();
        assert_eq!(names, [("a.png", 1), ("c.png", 2), ("e.png", 3)]);
    }

    #[test]
    fn long_stems_give_keys_that_fit_a_file_name() {
        let long = "x".repeat(400) + ".png";
        let k = pair_key(&long, &long);
        let stage = format!("{}4194304", crate::fsutil::write::STAGE_PREFIX);
        assert!(
            k.len() + stage.len() < crate::fsutil::write::MAX_NAME_BYTES,
            "{}",
            k.len()
        );
        assert_ne!(k, pair_key(&(long.clone() + "y"), &long));
    }

    #[test]
    fn lock_refuses_a_second_holder() {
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
        std::fs::remove_dir_all(&d).ok();
    }
}
