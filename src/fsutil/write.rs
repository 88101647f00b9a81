//! The one way the product writes a file, and the names it uses while doing so.
//!
//! * **Atomic files.** Every output file is written to a temporary name in its own folder,
//!   flushed to disk and renamed over the final name ([`write_atomic`], or [`AtomicFile`] for
//!   files streamed in pieces). A full disk, an error or a kill leaves the previous file as it
//!   was; a failed write removes its temporary file (a kill leaves it behind, for
//!   [`clean_stale_temps`]).
//! * **Engine-made names.** Temporary files are `.samatcher-tmp-<pid>-<n>-<name>` and staging
//!   folders `.samatcher-stage-<pid>` (with a `.samatcher-stage` marker inside). Cleanup removes
//!   only names of exactly this form whose process no longer runs — never a user's file that
//!   merely looks similar.
//! * **Outputs are never inputs.** [`refuse_input_as_output`] stops a command before it starts
//!   when its output names one of its own input files (the same file through another path or
//!   a hard link included).

use crate::error::{Error, Result};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The prefix of every temporary file the engine makes.
pub const TMP_PREFIX: &str = ".samatcher-tmp-";
/// The prefix of every staging folder the engine makes.
pub const STAGE_PREFIX: &str = ".samatcher-stage-";
/// The marker file inside a staging folder.
pub const STAGE_MARKER: &str = ".samatcher-stage";

/// Longest file name (bytes) the engine creates: the common limit of Linux, macOS and Windows
/// file systems.
pub const MAX_NAME_BYTES: usize = 255;

static TMP_SEQ: AtomicU64 = AtomicU64::new(0);

/// `s` cut to at most `max` bytes on a character boundary.
pub fn truncate_bytes(s: &str, max: usize) -> &str {
    if s.len() <= max {
        return s;
    }
    let mut end = max;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    &s[..end]
}

/// The temporary name for `path` in its own folder (module docs). The final name is cut so the
/// temporary name stays within [`MAX_NAME_BYTES`].
fn tmp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map_or_else(|| "out".to_string(), |n| n.to_string_lossy().into_owned());
    let head = format!(
        "{TMP_PREFIX}{}-{}-",
        std::process::id(),
        TMP_SEQ.fetch_add(1, Ordering::Relaxed)
    );
    let room = MAX_NAME_BYTES.saturating_sub(head.len());
    path.with_file_name(format!("{head}{}", truncate_bytes(&name, room)))
}

/// A file being written under its temporary name; [`AtomicFile::commit`] renames it into place,
/// dropping it uncommitted removes the temporary file.
pub struct AtomicFile {
    out: Option<std::io::BufWriter<File>>,
    tmp: PathBuf,
    path: PathBuf,
}

impl AtomicFile {
    /// Starts writing `path` (the folder must exist).
    pub fn create(path: &Path) -> Result<Self> {
        let tmp = tmp_path(path);
        let f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
            .map_err(|e| Error::io(&tmp, e))?;
        Ok(AtomicFile {
            out: Some(std::io::BufWriter::with_capacity(1 << 20, f)),
            tmp,
            path: path.to_path_buf(),
        })
    }

    /// The final path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The temporary path (for messages).
    pub fn tmp_path(&self) -> &Path {
        &self.tmp
    }

    /// Flushes, syncs and renames the file into place. On error the temporary file is removed
    /// and the previous file at the final path is untouched.
    pub fn commit(mut self) -> Result<()> {
        let out = self.out.take().expect("committed once");
        let r = out
            .into_inner()
            .map_err(|e| Error::io(&self.tmp, e.into_error()))
            .and_then(|f| f.sync_all().map_err(|e| Error::io(&self.tmp, e)))
            .and_then(|()| {
                std::fs::rename(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e))
            });
        if r.is_err() {
            let _ = std::fs::remove_file(&self.tmp);
        }
        r
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.out.as_mut().expect("uncommitted").write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.out.as_mut().expect("uncommitted").flush()
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.out.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Writes `bytes` to `path` atomically (module docs).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    let tmp = f.tmp_path().to_path_buf();
    f.write_all(bytes).map_err(|e| Error::io(&tmp, e))?;
    f.commit()
}

/// Whether process `pid` runs (Linux: `/proc/<pid>`; elsewhere assumed running, so nothing of
/// another process is ever removed).
pub fn pid_alive(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        pid == std::process::id()
    }
}

/// The pid in an engine-made temporary name (`.samatcher-tmp-<pid>-<n>-<name>`), if `name` is one.
pub fn tmp_owner(name: &str) -> Option<u32> {
    let rest = name.strip_prefix(TMP_PREFIX)?;
    let mut it = rest.splitn(3, '-');
    let pid = it.next()?;
    let seq = it.next()?;
    let tail = it.next()?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    (digits(pid) && digits(seq) && !tail.is_empty())
        .then(|| pid.parse().ok())
        .flatten()
}

/// The pid in an engine-made staging folder name (`.samatcher-stage-<pid>`), if `name` is one.
pub fn stage_owner(name: &str) -> Option<u32> {
    let pid = name.strip_prefix(STAGE_PREFIX)?;
    (!pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
        .then(|| pid.parse().ok())
        .flatten()
}

/// Removes the engine's temporary files of processes that no longer run from `dir`; returns
/// how many. Only regular files named exactly as [`AtomicFile`] names them are touched.
pub fn clean_stale_temps(dir: &Path) -> usize {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut n = 0;
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = tmp_owner(&name) else {
            continue;
        };
        if pid_alive(pid) || !e.file_type().is_ok_and(|t| t.is_file()) {
            continue;
        }
        if std::fs::remove_file(e.path()).is_ok() {
            n += 1;
        }
    }
    n
}

/// A staging folder `dir/.samatcher-stage-<pid>` (marker inside), removed when dropped.
pub struct Stage {
    pub dir: PathBuf,
}

impl Stage {
    /// Creates the staging folder of this process in `dir`, first removing stale ones
    /// ([`clean_stale_stages`]).
    pub fn create(dir: &Path) -> Result<Stage> {
        clean_stale_stages(dir);
        let s = dir.join(format!("{STAGE_PREFIX}{}", std::process::id()));
        if s.exists() {
            std::fs::remove_dir_all(&s).map_err(|e| Error::io(&s, e))?;
        }
        std::fs::create_dir(&s).map_err(|e| Error::io(&s, e))?;
        let st = Stage { dir: s };
        std::fs::write(st.dir.join(STAGE_MARKER), std::process::id().to_string())
            .map_err(|e| Error::io(&st.dir, e))?;
        Ok(st)
    }
}

impl Drop for Stage {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Removes staging folders of processes that no longer run from `dir`: only folders named
/// `.samatcher-stage-<pid>` that hold the engine's marker file. Returns how many.
pub fn clean_stale_stages(dir: &Path) -> usize {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut n = 0;
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = stage_owner(&name) else {
            continue;
        };
        let p = e.path();
        let ours = e.file_type().is_ok_and(|t| t.is_dir()) && p.join(STAGE_MARKER).is_file();
        if !ours || pid_alive(pid) {
            continue;
        }
        if std::fs::remove_dir_all(&p).is_ok() {
            n += 1;
        }
    }
    n
}

/// Whether `a` and `b` are one file (same device and inode; else the same canonical path).
pub fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// Refuses an output path that is one of the command's input files: `inputs` are
/// `(flag, path)` pairs, named in the message.
pub fn refuse_input_as_output(out: &Path, inputs: &[(&str, &Path)]) -> Result<()> {
    for (flag, p) in inputs {
        if same_file(out, p) {
            return Err(Error::Input(format!(
                "the output {} is the {flag} input {}: writing it would destroy that input; \
                 choose another output path",
                out.display(),
                p.display()
            )));
        }
    }
    Ok(())
}

/// An advisory lock (`flock`) on `path` (created if missing), held until dropped; the file
/// holds the holder's pid for messages.
#[derive(Debug)]
pub struct FileLock {
    _file: File,
    pub path: PathBuf,
}

/// Outcome of [`FileLock::try_take`].
pub enum Lock {
    Taken(FileLock),
    /// Another process holds it (its pid if it wrote one).
    Busy(Option<u32>),
}

impl FileLock {
    /// Takes the lock without waiting.
    pub fn try_take(path: &Path) -> Result<Lock> {
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(|e| Error::io(path, e))?;
        match f.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(path).unwrap_or_default();
                return Ok(Lock::Busy(holder.trim().parse().ok()));
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(Error::io(path, e)),
        }
        let _ = f.set_len(0);
        let _ = (&f).write_all(std::process::id().to_string().as_bytes());
        Ok(Lock::Taken(FileLock {
            _file: f,
            path: path.to_path_buf(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("samatcher-write-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn names(d: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn atomic_write_replaces_or_keeps() {
        let d = tmp("atomic");
        let p = d.join("out.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(names(&d), ["out.json"]);
        // Dropped uncommitted: the temporary file goes, the old file stays.
        let mut f = AtomicFile::create(&p).unwrap();
        f.write_all(b"half").unwrap();
        drop(f);
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(names(&d), ["out.json"]);
        // A failing rename (the target is a non-empty folder) removes the temporary file.
        let q = d.join("sub");
        std::fs::create_dir_all(q.join("x")).unwrap();
        assert!(write_atomic(&q, b"x").is_err());
        assert_eq!(names(&d), ["out.json", "sub"]);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn long_names_stay_within_the_limit() {
        let d = tmp("long");
        let name = "é".repeat(120) + ".json"; // 245 bytes
        let p = d.join(&name);
        write_atomic(&p, b"x").unwrap();
        assert_eq!(names(&d), [name]);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn only_engine_names_of_dead_processes_are_cleaned() {
        let d = tmp("clean");
        let dead = 4_194_999u32; // above Linux's pid_max default range in practice
        let me = std::process::id();
        let keep = [
            // a user's files that look similar
            format!(".covis-failures.txt.tmp{dead}"),
            format!(".samatcher-tmp-{dead}"),
            format!(".samatcher-tmp-{dead}-x-name"),
            format!(".partial-a-b-{dead}"),
            // a live process's temp
            format!(".samatcher-tmp-{me}-0-out.json"),
        ];
        for k in &keep {
            std::fs::write(d.join(k), b"x").unwrap();
        }
        std::fs::write(d.join(format!(".samatcher-tmp-{dead}-3-out.json")), b"x").unwrap();
        // a stage folder without the marker is a user's; with it, the engine's
        std::fs::create_dir_all(d.join(format!(".samatcher-stage-{dead}"))).unwrap();
        let n = clean_stale_temps(&d);
        let m = clean_stale_stages(&d);
        if cfg!(target_os = "linux") {
            assert_eq!((n, m), (1, 0));
        }
        let mut want: Vec<String> = keep.to_vec();
        want.push(format!(".samatcher-stage-{dead}"));
        want.sort();
        assert_eq!(names(&d), want);
        let s = d.join(format!(".samatcher-stage-{dead}"));
        std::fs::write(s.join(STAGE_MARKER), b"1").unwrap();
        assert_eq!(
            clean_stale_stages(&d),
            usize::from(cfg!(target_os = "linux"))
        );
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn an_input_is_never_an_output() {
        let d = tmp("same");
        let a = d.join("model.safetensors");
        std::fs::write(&a, b"x").unwrap();
        let link = d.join("link.safetensors");
        std::fs::hard_link(&a, &link).unwrap();
        let other = d.join("other");
        let e = refuse_input_as_output(&d.join("./model.safetensors"), &[("--model", &a)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("--model"), "{e}");
        assert!(refuse_input_as_output(&link, &[("--model", &a)]).is_err());
        refuse_input_as_output(&other, &[("--model", &a)]).unwrap();
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn locks_exclude_each_other() {
        let d = tmp("lock");
        let p = d.join(".lock");
        let Lock::Taken(l) = FileLock::try_take(&p).unwrap() else {
            panic!("free lock refused")
        };
        match FileLock::try_take(&p).unwrap() {
            Lock::Busy(pid) => assert_eq!(pid, Some(std::process::id())),
            Lock::Taken(_) => panic!("lock taken twice"),
        }
        drop(l);
        assert!(matches!(FileLock::try_take(&p).unwrap(), Lock::Taken(_)));
        std::fs::remove_dir_all(&d).ok();
    }
}
