//! The safetensors format, streamed: `u64 LE header length N`, `N` bytes of JSON header
//! (`{"__metadata__": {str: str}, name: {"dtype", "shape", "data_offsets": [start, end]}}`,
//! padded with spaces to a multiple of 8), then the tensor data back to back, little-endian.
//! The writer emits the header first and then accepts the data incrementally; the reader parses
//! and validates only the header and reads tensors on demand. This is the product's one
//! safetensors parser: the model loader ([`crate::model::WeightFile`]), `inspect` and
//! `forward`'s inputs all go through [`parse_header_json`].

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde_json::{json, Map, Value as Json};

use super::dtype::{to_f32_vec, DType};
use crate::error::{Error, Result};

/// Largest header accepted (the same bound as the `safetensors` crate).
pub const MAX_HEADER_BYTES: u64 = 100_000_000;

/// A tensor of a safetensors header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StTensor {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<u64>,
    /// Byte range relative to the start of the data section.
    pub start: u64,
    pub end: u64,
}

/// A parsed, validated safetensors header.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StHeader {
    pub metadata: BTreeMap<String, String>,
    /// Sorted by name.
    pub tensors: Vec<StTensor>,
    /// File offset of the data section (8 + header length).
    pub data_start: u64,
}

impl StHeader {
    pub fn get(&self, name: &str) -> Option<&StTensor> {
        self.tensors
            .binary_search_by(|t| t.name.as_str().cmp(name))
            .ok()
            .map(|i| &self.tensors[i])
    }
}

/// Serialises a header for `tensors` laid out back to back **in the given order**.
/// Returns the bytes to write first (length prefix included) and the data length.
pub fn encode_header(
    tensors: &[(String, DType, Vec<u64>)],
    metadata: &BTreeMap<String, String>,
) -> Result<(Vec<u8>, u64)> {
    let mut map = Map::new();
    if !metadata.is_empty() {
        map.insert("__metadata__".into(), json!(metadata));
    }
    let mut offset = 0u64;
    for (name, dtype, shape) in tensors {
        if name == "__metadata__" {
            return Err(Error::Weights(
                "a tensor cannot be named `__metadata__`".into(),
            ));
        }
        let bytes = shape
            .iter()
            .try_fold(dtype.size() as u64, |a, &d| a.checked_mul(d))
            .ok_or_else(|| Error::Weights(format!("`{name}`: size overflows")))?;
        let entry = json!({
            "dtype": dtype.safetensors_name(),
            "shape": shape,
            "data_offsets": [offset, offset + bytes],
        });
        if map.insert(name.clone(), entry).is_some() {
            return Err(Error::Weights(format!("tensor `{name}` written twice")));
        }
        offset += bytes;
    }
    let mut header = serde_json::to_vec(&Json::Object(map))
        .map_err(|e| Error::Other(format!("encoding the safetensors header: {e}")))?;
    while (header.len() + 8) % 8 != 0 {
        header.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + header.len());
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(&header);
    Ok((out, offset))
}

/// Parses and validates the JSON header `json` of a file whose data section has `data_len`
/// bytes. Every check the format implies is made: known dtypes, sizes matching shapes, ranges
/// inside the data, tensors back to back covering it exactly.
pub fn parse_header_json(
    json: &[u8],
    data_start: u64,
    data_len: u64,
) -> std::result::Result<StHeader, String> {
    // Parsed as ordered entry lists so that a key given twice (a second `__metadata__`, a tensor
    // or a field named twice) is an error instead of silently replacing the first.
    let Obj(map) = serde_json::from_slice::<Obj<Obj<Json>>>(json)
        .map_err(|e| format!("header is not a valid JSON object: {e}"))?;
    let mut out = StHeader {
        data_start,
        ..Default::default()
    };
    for (name, Obj(fields)) in map {
        if name == "__metadata__" {
            for (k, v) in fields {
                match v {
                    Json::String(s) => {
                        out.metadata.insert(k, s);
                    }
                    other => return Err(format!("metadata `{k}` is not a string: {other}")),
                }
            }
            continue;
        }
        let t: Map<String, Json> = fields.into_iter().collect();
        let dtype = match t.get("dtype") {
            Some(Json::String(s)) => DType::from_safetensors_name(s)
                .ok_or_else(|| format!("`{name}`: unsupported dtype {s:?}"))?,
            _ => return Err(format!("`{name}`: missing dtype")),
        };
        let ints = |key: &str| -> std::result::Result<Vec<u64>, String> {
            match t.get(key) {
                Some(Json::Array(a)) => a
                    .iter()
                    .map(|x| {
                        x.as_u64()
                            .ok_or_else(|| format!("`{name}`: bad {key} entry {x}"))
                    })
                    .collect(),
                _ => Err(format!("`{name}`: missing {key}")),
            }
        };
        let shape = ints("shape")?;
        let offs = ints("data_offsets")?;
        let [start, end] = offs[..] else {
            return Err(format!("`{name}`: data_offsets must have 2 entries"));
        };
        let bytes = shape
            .iter()
            .try_fold(dtype.size() as u64, |a, &d| a.checked_mul(d))
            .ok_or_else(|| format!("`{name}`: shape {shape:?} overflows"))?;
        if end < start || end - start != bytes {
            return Err(format!(
                "`{name}`: data_offsets [{start}, {end}] do not hold {bytes} bytes for {dtype} {shape:?}"
            ));
        }
        if end > data_len {
            return Err(format!(
                "`{name}`: data ends at {end} but the file has only {data_len} data bytes (truncated?)"
            ));
        }
        out.tensors.push(StTensor {
            name,
            dtype,
            shape,
            start,
            end,
        });
    }
    let mut by_start: Vec<&StTensor> = out.tensors.iter().collect();
    by_start.sort_by_key(|t| (t.start, t.end));
    let mut pos = 0;
    for t in by_start {
        if t.start != pos {
            return Err(format!(
                "`{}`: starts at {} but the previous tensor ends at {pos} (overlap or gap)",
                t.name, t.start
            ));
        }
        pos = t.end;
    }
    if pos != data_len {
        return Err(format!(
            "the tensors cover {pos} bytes but the data section has {data_len}"
        ));
    }
    out.tensors.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// A JSON object as its entries in file order; a key that appears twice is an error.
struct Obj<V>(Vec<(String, V)>);

impl<'de, V: serde::Deserialize<'de>> serde::Deserialize<'de> for Obj<V> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Visit<V>(std::marker::PhantomData<V>);
        impl<'de, V: serde::Deserialize<'de>> serde::de::Visitor<'de> for Visit<V> {
            type Value = Obj<V>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut m: A,
            ) -> std::result::Result<Obj<V>, A::Error> {
                let mut seen = std::collections::HashSet::new();
                let mut out = Vec::new();
                while let Some(k) = m.next_key::<String>()? {
                    if !seen.insert(k.clone()) {
                        return Err(serde::de::Error::custom(format!("key `{k}` appears twice")));
                    }
                    out.push((k, m.next_value()?));
                }
                Ok(Obj(out))
            }
        }
        d.deserialize_map(Visit(std::marker::PhantomData))
    }
}

/// Parses the header of a whole in-memory safetensors file.
pub fn parse_bytes(bytes: &[u8]) -> std::result::Result<StHeader, String> {
    let (_, data_start) = header_len(bytes.get(..8), bytes.len() as u64)?;
    let json = &bytes[8..data_start as usize];
    parse_header_json(json, data_start, bytes.len() as u64 - data_start)
}

fn header_len(first8: Option<&[u8]>, file_len: u64) -> std::result::Result<(u64, u64), String> {
    let Some(b) = first8 else {
        return Err("shorter than the 8-byte header length".into());
    };
    let n = u64::from_le_bytes(b.try_into().unwrap());
    if n > MAX_HEADER_BYTES {
        return Err(format!(
            "header length {n} exceeds {MAX_HEADER_BYTES} bytes"
        ));
    }
    if 8 + n > file_len {
        return Err(format!(
            "header length {n} but the file has only {file_len} bytes (truncated?)"
        ));
    }
    Ok((n, 8 + n))
}

/// A safetensors file opened for reading: header parsed, data read on demand.
pub struct SafetensorsFile {
    pub path: PathBuf,
    pub header: StHeader,
    file: File,
}

impl SafetensorsFile {
    pub fn open(path: &Path) -> Result<Self> {
        let cerr = |msg: String| Error::Checkpoint {
            path: path.display().to_string(),
            msg: format!("not a valid safetensors file: {msg}"),
        };
        let (mut file, len) = crate::fsutil::open_regular(path)?;
        let mut b = [0u8; 8];
        if len >= 8 {
            file.read_exact(&mut b).map_err(|e| Error::io(path, e))?;
        }
        let (n, data_start) = header_len(Some(&b[..]).filter(|_| len >= 8), len).map_err(cerr)?;
        let mut json = vec![0u8; n as usize];
        file.read_exact(&mut json).map_err(|e| Error::io(path, e))?;
        let header = parse_header_json(&json, data_start, len - data_start).map_err(cerr)?;
        Ok(SafetensorsFile {
            path: path.to_path_buf(),
            header,
            file,
        })
    }

    /// The parsed header and the open file (positioned anywhere; read with positioned reads).
    pub fn into_parts(self) -> (StHeader, File) {
        (self.header, self.file)
    }

    /// The raw little-endian bytes of tensor `name`.
    pub fn read_raw(&mut self, name: &str) -> Result<Vec<u8>> {
        let t = self.header.get(name).ok_or_else(|| {
            Error::Weights(format!("`{}` has no tensor `{name}`", self.path.display()))
        })?;
        let (start, len) = (self.header.data_start + t.start, t.end - t.start);
        let path = self.path.clone();
        self.file
            .seek(SeekFrom::Start(start))
            .map_err(|e| Error::io(&path, e))?;
        let mut buf = Vec::new();
        (&mut self.file)
            .take(len)
            .read_to_end(&mut buf)
            .map_err(|e| Error::io(&path, e))?;
        if buf.len() as u64 != len {
            return Err(Error::Checkpoint {
                path: path.display().to_string(),
                msg: format!("`{name}`: file ends early"),
            });
        }
        Ok(buf)
    }

    /// Tensor `name` decoded to f32 (f16/bf16 widened exactly).
    pub fn read_f32(&mut self, name: &str) -> Result<Vec<f32>> {
        let dt = self.header.get(name).map(|t| t.dtype);
        let raw = self.read_raw(name)?;
        Ok(to_f32_vec(&raw, dt.unwrap_or(DType::U8)))
    }
}

/// Writes a safetensors file atomically ([`crate::fsutil::write::AtomicFile`]: a temporary
/// name in the output's folder, renamed on [`StWriter::finish`]); dropped unfinished, or failing,
/// it removes the temporary file and leaves any earlier file at the path untouched.
pub struct StWriter {
    out: crate::fsutil::write::AtomicFile,
    expected: u64,
    written: u64,
}

impl StWriter {
    /// Creates the file and writes `header` (from [`encode_header`]); `data_len` bytes must follow.
    pub fn create(path: &Path, header: &[u8], data_len: u64) -> Result<Self> {
        let mut out = crate::fsutil::write::AtomicFile::create(path)?;
        let tmp = out.tmp_path().to_path_buf();
        out.write_all(header).map_err(|e| Error::io(&tmp, e))?;
        Ok(StWriter {
            out,
            expected: data_len,
            written: 0,
        })
    }

    pub fn finish(self) -> Result<u64> {
        if self.written != self.expected {
            return Err(Error::Other(format!(
                "internal: wrote {} data bytes, the header announced {}",
                self.written, self.expected
            )));
        }
        let n = self.written;
        self.out.commit()?;
        Ok(n)
    }
}

impl Write for StWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.out.write(buf)?;
        self.written += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Vec<u8> {
        let tensors = vec![
            ("b".to_string(), DType::F32, vec![2, 3]),
            ("a".to_string(), DType::F16, vec![4]),
            ("empty".to_string(), DType::I64, vec![0, 5]),
        ];
        let mut md = BTreeMap::new();
        md.insert("k".to_string(), "v".to_string());
        let (mut bytes, len) = encode_header(&tensors, &md).unwrap();
        assert_eq!(len, 24 + 8);
        assert_eq!((bytes.len() - 8) % 8, 0);
        bytes.extend((0..len).map(|i| i as u8));
        bytes
    }

    #[test]
    fn round_trip_and_crate_compatibility() {
        let bytes = sample();
        let h = parse_bytes(&bytes).unwrap();
        assert_eq!(h.metadata["k"], "v");
        assert_eq!(h.get("b").unwrap().start, 0);
        assert_eq!(h.get("a").unwrap().start, 24);
        assert_eq!(h.get("empty").unwrap().shape, vec![0, 5]);
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(
            st.tensor("a").unwrap().data(),
            &bytes[h.data_start as usize + 24..][..8]
        );
        let (_, md) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(md.metadata().as_ref().unwrap()["k"], "v");
    }

    #[test]
    fn invalid_headers() {
        let good = sample();
        let n = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
        let json = std::str::from_utf8(&good[8..8 + n]).unwrap().to_string();
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (good[..5].to_vec(), "shorter"),
            (good[..good.len() - 1].to_vec(), "truncated"),
            ([&u64::MAX.to_le_bytes()[..], b"{}"].concat(), "exceeds"),
            ([&good[..], b"x"].concat(), "cover"),
            (with_json(&json.replace("\"F16\"", "\"Q7\""), 32), "unsupported dtype"),
            (with_json(&json.replace("[4]", "[5]"), 32), "do not hold"),
            (with_json("[1,2]", 0), "expected a JSON object"),
            (with_json("{\"a\":", 0), "not a valid JSON object"),
            (with_json("{\"__metadata__\":{},\"__metadata__\":{}}", 0), "key `__metadata__` appears twice"),
            (with_json("{\"__metadata__\":{\"k\":\"1\",\"k\":\"2\"}}", 0), "key `k` appears twice"),
            (with_json("{\"a\":{\"dtype\":\"F32\",\"dtype\":\"I32\",\"shape\":[1],\"data_offsets\":[0,4]}}", 4), "key `dtype` appears twice"),
            (with_json("{\"__metadata__\":{\"k\":1}}", 0), "not a string"),
            (with_json("{\"a\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[4,8]}}", 8), "gap"),
            (with_json("{\"a\":{\"dtype\":\"F32\",\"shape\":[4611686018427387904,4],\"data_offsets\":[0,8]}}", 8), "overflows"),
        ];
        for (bytes, needle) in cases {
            let e = parse_bytes(&bytes).expect_err(needle);
            assert!(e.contains(needle), "{needle}: {e}");
        }
    }

    fn with_json(json: &str, data: usize) -> Vec<u8> {
        let mut b = (json.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(json.as_bytes());
        b.extend(std::iter::repeat_n(0u8, data));
        b
    }

    #[test]
    fn writer_removes_partial_file_unless_finished() {
        let dir = std::env::temp_dir().join(format!("st-writer-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.safetensors");
        let (h, len) =
            encode_header(&[("x".into(), DType::F32, vec![1])], &BTreeMap::new()).unwrap();
        {
            let mut w = StWriter::create(&path, &h, len).unwrap();
            w.write_all(&[0, 0]).unwrap();
        }
        assert_eq!(
            std::fs::read_dir(&dir).unwrap().count(),
            0,
            "no file, no temporary left"
        );
        let mut w = StWriter::create(&path, &h, len).unwrap();
        w.write_all(&1.0f32.to_le_bytes()).unwrap();
        w.finish().unwrap();
        let mut f = SafetensorsFile::open(&path).unwrap();
        assert_eq!(f.read_f32("x").unwrap(), vec![1.0]);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
