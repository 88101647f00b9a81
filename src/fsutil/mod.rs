//! File access for input that may be hostile: only regular files are opened (a FIFO, device or
//! directory is refused before `open()` could block on it), every read is bounded by the size
//! the file had when it was opened (so `/dev/zero`-like streams end), and the output folder is
//! checked before any work starts. Outputs are written through [`write`] (atomic files, the
//! engine's temporary and staging names, locks).

pub mod write;

use crate::error::{Error, Result};
use std::fs::{File, Metadata};
use std::io::Read;
use std::path::Path;

/// What a non-regular path is, for messages.
fn kind_of(md: &Metadata) -> &'static str {
    let ft = md.file_type();
    if ft.is_dir() {
        return "a directory";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_fifo() {
            return "a FIFO (named pipe)";
        }
        if ft.is_char_device() {
            return "a character device";
        }
        if ft.is_block_device() {
            return "a block device";
        }
        if ft.is_socket() {
            return "a socket";
        }
    }
    "not a regular file"
}

fn not_regular(path: &Path, md: &Metadata) -> Error {
    Error::Input(format!(
        "{}: is {}, not a regular file (refused: only regular files are read)",
        path.display(),
        kind_of(md)
    ))
}

/// The metadata of `path` (symlinks followed) if it is a regular file, else a clear error.
/// `stat` never blocks, unlike `open` on a FIFO.
pub fn regular_metadata(path: &Path) -> Result<Metadata> {
    let md = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !md.is_file() {
        return Err(not_regular(path, &md));
    }
    Ok(md)
}

/// Opens a regular file for reading and returns it with its size. The file is opened
/// non-blocking (so a FIFO swapped in after the check cannot hang us) and checked again
/// through the handle.
pub fn open_regular(path: &Path) -> Result<(File, u64)> {
    regular_metadata(path)?;
    let mut oo = std::fs::OpenOptions::new();
    oo.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        oo.custom_flags(libc::O_NONBLOCK);
    }
    let f = oo.open(path).map_err(|e| Error::io(path, e))?;
    let md = f.metadata().map_err(|e| Error::io(path, e))?;
    if !md.is_file() {
        return Err(not_regular(path, &md));
    }
    Ok((f, md.len()))
}

/// Fills `buf` from `file` at byte `offset` (a positioned read: the file's cursor is not
/// used, so shared handles may read concurrently); a file that ends early is an error.
pub fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileExt;
        file.read_exact_at(buf, offset)
    }
    #[cfg(not(any(unix, windows)))]
    {
        let _ = (file, buf, offset);
        Err(std::io::Error::new(
            std::io::ErrorKind::Unsupported,
            "positioned reads are not available on this platform (load the model from bytes)",
        ))
    }
    #[cfg(windows)]
    {
        use std::os::windows::fs::FileExt;
        let (mut done, mut buf) = (0u64, buf);
        while !buf.is_empty() {
            match file.seek_read(buf, offset + done) {
                Ok(0) => {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::UnexpectedEof,
                        "the file ends early",
                    ))
                }
                Ok(n) => {
                    done += n as u64;
                    buf = &mut buf[n..];
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }
}

/// Reads a whole regular file, at most `max` bytes (an error names the limit), never more than
/// the size it had when opened.
pub fn read_bounded(path: &Path, max: u64, what: &str) -> Result<Vec<u8>> {
    let (f, len) = open_regular(path)?;
    if len > max {
        return Err(Error::Input(format!(
            "{}: {what} of {len} bytes is larger than the limit of {max} bytes",
            path.display()
        )));
    }
    let mut buf = Vec::with_capacity(len as usize);
    f.take(len)
        .read_to_end(&mut buf)
        .map_err(|e| Error::io(path, e))?;
    Ok(buf)
}

/// Largest text input (pair files, configs): 1 GiB.
pub const MAX_TEXT_BYTES: u64 = 1 << 30;

/// [`read_bounded`] for UTF-8 text files.
pub fn read_text(path: &Path, what: &str) -> Result<String> {
    let b = read_bounded(path, MAX_TEXT_BYTES, what)?;
    String::from_utf8(b).map_err(|e| {
        Error::Input(format!(
            "{}: {what} is not UTF-8 text (byte {})",
            path.display(),
            e.utf8_error().valid_up_to()
        ))
    })
}

/// The lines of a text file, numbered from 1: a leading UTF-8 byte-order mark is dropped and
/// `\r\n`, `\n` and a lone `\r` (old Mac files) all end a line, so every reader of pair files
/// and lists sees the same lines.
pub fn text_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut rest = Some(text);
    std::iter::from_fn(move || {
        let r = rest?;
        match r.find(['\r', '\n']) {
            Some(i) => {
                let skip = if r[i..].starts_with("\r\n") { 2 } else { 1 };
                let tail = &r[i + skip..];
                rest = (!tail.is_empty()).then_some(tail);
                Some(&r[..i])
            }
            None => {
                rest = None;
                (!r.is_empty()).then_some(r)
            }
        }
    })
    .enumerate()
    .map(|(i, l)| (i + 1, l))
}

/// Checks that `out` can be an output folder before any work is done: an existing path must be
/// a writable directory (a file there is named as such); a missing one must have a writable
/// existing ancestor (it is created). Returns after creating the folder.
pub fn prepare_out_dir(out: &Path) -> Result<()> {
    match std::fs::metadata(out) {
        Ok(md) if !md.is_dir() => {
            return Err(Error::Input(format!(
                "-o {}: exists and is {}, not a directory: choose a folder",
                out.display(),
                if md.is_file() {
                    "a regular file"
                } else {
                    kind_of(&md)
                }
            )))
        }
        Ok(_) => {}
        Err(_) => {
            std::fs::create_dir_all(out).map_err(|e| {
                Error::Input(format!(
                    "-o {}: cannot create the output folder: {e}",
                    out.display()
                ))
            })?;
        }
    }
    probe_writable(out, out)
}

/// Creates and removes a probe file in `dir` (the folder of the output `out`).
fn probe_writable(dir: &Path, out: &Path) -> Result<()> {
    let probe = dir.join(format!(".samatcher-write-probe-{}", std::process::id()));
    match File::create(&probe) {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(Error::Input(format!(
            "-o {}: the folder {} is not writable: {e}",
            out.display(),
            dir.display()
        ))),
    }
}

/// Checks that `out` can be written as an output file before any work is done: not a
/// directory or other non-regular file, in an existing writable folder.
pub fn prepare_out_file(out: &Path) -> Result<()> {
    if let Ok(md) = std::fs::metadata(out) {
        if !md.is_file() {
            return Err(Error::Input(format!(
                "-o {}: is {}, not a file to write",
                out.display(),
                kind_of(&md)
            )));
        }
    }
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    match std::fs::metadata(parent) {
        Ok(md) if md.is_dir() => {}
        _ => {
            return Err(Error::Input(format!(
                "-o {}: the folder {} does not exist",
                out.display(),
                parent.display()
            )))
        }
    }
    probe_writable(parent, out)
}

/// `a * b * c ...` for sizes read from files, `None` on overflow.
pub fn checked_product(dims: &[u64]) -> Option<u64> {
    dims.iter().try_fold(1u64, |a, &d| a.checked_mul(d))
}

/// SHA-256 (hex) and length of a regular file, streamed in 1 MiB chunks, never reading more
/// than its size at open (`/dev/zero` would never end); `progress` gets each chunk's length.
pub fn sha256_file_progress(path: &Path, mut progress: impl FnMut(u64)) -> Result<(String, u64)> {
    use sha2::{Digest, Sha256};
    let (f, len) = open_regular(path)?;
    let mut f = f.take(len);
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut total = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
        total += n as u64;
        progress(n as u64);
    }
    Ok((
        h.finalize().iter().map(|b| format!("{b:02x}")).collect(),
        total,
    ))
}

/// SHA-256 (hex) of a regular file ([`sha256_file_progress`]).
pub fn sha256_file(path: &Path) -> Result<String> {
    Ok(sha256_file_progress(path, |_| {})?.0)
}

/// Longest stem (bytes) a pair key keeps of each name: with the hash and the staging names the
/// engine adds, a key always fits one file name ([`write::MAX_NAME_BYTES`]).
pub const KEY_STEM_BYTES: usize = 80;

/// The unique key of a pair, used wherever a pair names a file or folder (`covis --pairs`
/// folders, `eval --save-matches` and `--matcher file` match files, `--masks` folders):
/// `<stem0>-<stem1>-<h>`, where `h` is 12 hex digits of SHA-256 over the two full names, so
/// pairs from different folders with equal stems (`scene*/color/1.jpg`) never share a key and
/// a key depends only on its own pair. Stems longer than [`KEY_STEM_BYTES`] are cut (the hash
/// keeps the key unique); path separators and control characters become `_`, and a key never
/// starts with `.`.
pub fn pair_key(name0: &str, name1: &str) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update((name0.len() as u64).to_le_bytes());
    h.update(name0.as_bytes());
    h.update(name1.as_bytes());
    let d = h.finalize();
    let hex: String = d[..6].iter().map(|b| format!("{b:02x}")).collect();
    let clean = |s: String| -> String {
        let c: String = s
            .chars()
            .map(|c| {
                if c == '/' || c == '\\' || c.is_control() {
                    '_'
                } else {
                    c
                }
            })
            .collect();
        write::truncate_bytes(&c, KEY_STEM_BYTES).to_string()
    };
    let key = format!("{}-{}-{hex}", clean(stem(name0)), clean(stem(name1)));
    if key.starts_with('.') {
        format!("_{key}")
    } else {
        key
    }
}

/// The older, stem-only key `<stem0>-<stem1>` (dloc's mask folders, match files made
/// elsewhere): read as a fallback only where no other pair of the same run shares it.
pub fn stem_key(name0: &str, name1: &str) -> String {
    format!("{}-{}", stem(name0), stem(name1))
}

/// The file stem of a pair-file name (`"a/b/1.png"` → `"1"`), the name itself when it has none.
pub fn stem(name: &str) -> String {
    Path::new(name)
        .file_stem()
        .map_or_else(|| name.to_string(), |s| s.to_string_lossy().into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let d =
            std::env::temp_dir().join(format!("samatcher-fsutil-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[cfg(unix)]
    #[test]
    fn fifo_and_devices_are_refused_without_blocking() {
        let d = tmp("fifo");
        let fifo = d.join("pipe");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = read_bounded(&fifo, 1 << 20, "image")
            .unwrap_err()
            .to_string();
        assert!(e.contains("FIFO"), "{e}");
        let e = read_bounded(Path::new("/dev/zero"), 1 << 20, "model")
            .unwrap_err()
            .to_string();
        assert!(e.contains("character device"), "{e}");
        let e = read_bounded(&d, 1 << 20, "x").unwrap_err().to_string();
        assert!(e.contains("directory"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn reads_are_bounded() {
        let d = tmp("bounded");
        let f = d.join("f");
        std::fs::write(&f, vec![7u8; 100]).unwrap();
        assert_eq!(read_bounded(&f, 100, "x").unwrap().len(), 100);
        let e = read_bounded(&f, 99, "pair file").unwrap_err().to_string();
        assert!(e.contains("limit of 99"), "{e}");
        std::fs::write(&f, [0xff, 0xfe]).unwrap();
        assert!(read_text(&f, "pair file")
            .unwrap_err()
            .to_string()
            .contains("UTF-8"));
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn output_folder_is_checked_first() {
        let d = tmp("out");
        let file = d.join("a-file");
        std::fs::write(&file, b"x").unwrap();
        let e = prepare_out_dir(&file).unwrap_err().to_string();
        assert!(e.contains("regular file, not a directory"), "{e}");
        let e = prepare_out_dir(&file.join("sub")).unwrap_err().to_string();
        assert!(e.contains("cannot create"), "{e}");
        prepare_out_dir(&d.join("new/nested")).unwrap();
        assert!(d.join("new/nested").is_dir());
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn lines_end_at_any_line_break_and_skip_a_bom() {
        let got: Vec<(usize, &str)> = text_lines("\u{feff}a b\rc d\r\ne f\n\ng h").collect();
        assert_eq!(
            got,
            [(1, "a b"), (2, "c d"), (3, "e f"), (4, ""), (5, "g h")]
        );
        assert_eq!(text_lines("x\n").count(), 1);
        assert_eq!(text_lines("").count(), 0);
        // Only a leading BOM is dropped.
        assert_eq!(text_lines("a\n\u{feff}b").nth(1), Some((2, "\u{feff}b")));
    }

    #[test]
    fn products_are_checked() {
        assert_eq!(checked_product(&[2, 3, 4]), Some(24));
        assert_eq!(checked_product(&[1 << 32, 1 << 32, 2]), None);
    }
}
