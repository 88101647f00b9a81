//! Test helpers: locate the golden data, emit PyTorch-style pickles by hand, build torch zip
//! archives with the `zip` crate, read golden weights with the `safetensors` crate.
#![allow(dead_code)]

use std::collections::HashMap;
use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};

pub mod cli;
pub mod parity;
pub use samatcher::tensorio::golden as golden_data;

/// `tests/data/<rel>` (see `tests/data/README.md`). Missing data is a test failure, always.
pub fn test_data(rel: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel);
    assert!(
        p.exists(),
        "test data missing at {} (it ships with the repository: see tests/data/README.md)",
        p.display()
    );
    p
}

/// `tests/data/golden`: the golden model's split files and the converter fixtures.
pub fn golden_dir() -> PathBuf {
    test_data("golden")
}

/// `tests/data/spec` (holding the key table).
pub fn spec_dir() -> PathBuf {
    test_data("spec")
}

/// A model config of the repository (`configs/<name>.json`).
pub fn config_file(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("configs")
        .join(format!("{name}.json"));
    assert!(p.is_file(), "config missing at {}", p.display());
    p
}

/// The whole golden file of `variant` (`tiny_flash_seed7` or `tiny_cosine_seed7`: weights,
/// inputs, outputs, intermediates, metadata), merged from its stored halves into
/// `$CARGO_TARGET_TMPDIR/golden/` (rewritten, atomically, only when its bytes differ).
pub fn golden_file(variant: &str) -> PathBuf {
    static MERGED: std::sync::Mutex<Vec<(String, PathBuf)>> = std::sync::Mutex::new(Vec::new());
    let mut merged = MERGED.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, p)) = merged.iter().find(|(v, _)| v == variant) {
        return p.clone();
    }
    assert!(
        golden_data::VARIANTS.contains(&variant),
        "unknown golden variant {variant}"
    );
    let dir = golden_dir();
    let read = |p: PathBuf| std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let bytes = golden_data::merge(
        &read(dir.join(golden_data::COMMON)),
        &read(dir.join(format!("{variant}.safetensors"))),
    )
    .unwrap_or_else(|e| panic!("golden data {variant}: {e}"));
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("golden");
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(format!("{variant}.safetensors"));
    if std::fs::read(&p).ok().as_deref() != Some(bytes.as_slice()) {
        let tmp = d.join(format!("{variant}.{}.tmp", std::process::id()));
        std::fs::write(&tmp, &bytes).unwrap();
        std::fs::rename(&tmp, &p).unwrap();
    }
    merged.push((variant.to_string(), p.clone()));
    p
}

/// A fresh, empty temporary directory for one test.
pub fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "samatcher-test-{}-{}-{name}",
        env!("CARGO_CRATE_NAME"),
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A hand-written pickle emitter producing what `torch.save` produces (protocol 2), or the
/// protocol 4 forms (`FRAME`, `SHORT_BINUNICODE`, `STACK_GLOBAL`, `MEMOIZE`).
pub struct Pk {
    pub b: Vec<u8>,
    proto4: bool,
    memo: HashMap<String, u32>,
    next_memo: u32,
    no_memo: bool,
}

impl Pk {
    pub fn new(proto4: bool) -> Self {
        let mut b = vec![0x80, if proto4 { 4 } else { 2 }];
        if proto4 {
            b.push(0x95);
            b.extend_from_slice(&0u64.to_le_bytes()); // frame length is advisory
        }
        Pk {
            b,
            proto4,
            memo: HashMap::new(),
            next_memo: 0,
            no_memo: false,
        }
    }
    pub fn op(&mut self, o: u8) -> &mut Self {
        self.b.push(o);
        self
    }
    pub fn raw(&mut self, bytes: &[u8]) -> &mut Self {
        self.b.extend_from_slice(bytes);
        self
    }
    /// Bytes of one object to splice into another pickle: no header, no memo use.
    pub fn fragment(proto4: bool) -> Self {
        Pk {
            b: Vec::new(),
            proto4,
            memo: HashMap::new(),
            next_memo: 0,
            no_memo: true,
        }
    }
    fn memoize(&mut self) {
        if self.no_memo {
            return;
        }
        if self.proto4 {
            self.b.push(0x94);
        } else if self.next_memo < 256 {
            self.b.extend_from_slice(&[b'q', self.next_memo as u8]);
        } else {
            self.b.push(b'r');
            self.b.extend_from_slice(&self.next_memo.to_le_bytes());
        }
        self.next_memo += 1;
    }
    fn get(&mut self, idx: u32) {
        if idx < 256 {
            self.b.extend_from_slice(&[b'h', idx as u8]);
        } else {
            self.b.push(b'j');
            self.b.extend_from_slice(&idx.to_le_bytes());
        }
    }
    pub fn str(&mut self, s: &str) -> &mut Self {
        if self.proto4 && s.len() < 256 {
            self.b.extend_from_slice(&[0x8c, s.len() as u8]);
        } else {
            self.b.push(b'X');
            self.b.extend_from_slice(&(s.len() as u32).to_le_bytes());
        }
        self.b.extend_from_slice(s.as_bytes());
        self
    }
    pub fn int(&mut self, v: u64) -> &mut Self {
        if v < 256 {
            self.b.extend_from_slice(&[b'K', v as u8]);
        } else if v < 65536 {
            self.b.push(b'M');
            self.b.extend_from_slice(&(v as u16).to_le_bytes());
        } else if v < (1 << 31) {
            self.b.push(b'J');
            self.b.extend_from_slice(&(v as u32).to_le_bytes());
        } else {
            self.b.extend_from_slice(&[0x8a, 9]);
            self.b.extend_from_slice(&v.to_le_bytes());
            self.b.push(0);
        }
        self
    }
    /// A global, memoised on first use like the real pickler.
    pub fn global(&mut self, module: &str, name: &str) -> &mut Self {
        let key = format!("{module}\n{name}");
        if let Some(&i) = self.memo.get(&key).filter(|_| !self.no_memo) {
            self.get(i);
            return self;
        }
        if self.proto4 {
            self.str(module).str(name).op(0x93);
        } else {
            self.b.push(b'c');
            self.b.extend_from_slice(key.as_bytes());
            self.b.push(b'\n');
        }
        self.memo.insert(key, self.next_memo);
        self.memoize();
        self
    }
    pub fn int_tuple(&mut self, v: &[u64]) -> &mut Self {
        match v.len() {
            0 => {
                self.op(b')');
            }
            1..=3 => {
                for &x in v {
                    self.int(x);
                }
                self.op(0x84 + v.len() as u8);
            }
            _ => {
                self.op(b'(');
                for &x in v {
                    self.int(x);
                }
                self.op(b't');
            }
        }
        self
    }
    /// `_rebuild_tensor_v2(persistent_load(('storage', torch.<storage>, key, 'cpu', numel)),
    /// offset, shape, stride, False, OrderedDict())`.
    pub fn tensor(&mut self, t: &TensorSpec) -> &mut Self {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.op(b'(');
        self.op(b'(')
            .str("storage")
            .global("torch", &t.storage_type)
            .str(&t.key)
            .str("cpu");
        self.int(t.storage_numel).op(b't').op(b'Q');
        self.int(t.offset)
            .int_tuple(&t.shape)
            .int_tuple(&t.stride)
            .op(0x89);
        self.global("collections", "OrderedDict").op(b')').op(b'R');
        self.op(b't').op(b'R');
        self
    }
    /// An `os.system('echo pwned')` call, through GLOBAL or STACK_GLOBAL.
    pub fn os_system(&mut self, stack_global: bool) -> &mut Self {
        if stack_global {
            self.str("os").str("system").op(0x93);
        } else {
            self.raw(b"cos\nsystem\n");
        }
        self.str("echo pwned").op(0x85).op(b'R');
        self
    }
    pub fn stop(&mut self) -> Vec<u8> {
        self.b.push(b'.');
        self.b.clone()
    }
}

/// One tensor of a synthetic checkpoint.
#[derive(Debug, Clone)]
pub struct TensorSpec {
    pub storage_type: String,
    pub key: String,
    pub storage_numel: u64,
    pub offset: u64,
    pub shape: Vec<u64>,
    pub stride: Vec<u64>,
}

pub fn contiguous_stride(shape: &[u64]) -> Vec<u64> {
    let mut s = vec![1u64; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1].wrapping_mul(shape[i + 1]);
    }
    s
}

/// A state_dict value: a tensor or raw pickle bytes of some other object.
pub enum Val {
    Tensor(TensorSpec),
    Raw(Vec<u8>),
}

impl Val {
    /// A tensor view of storage `key` (`storage_type`, `numel` elements) at element `offset`.
    pub fn tensor(
        storage_type: &str,
        key: &str,
        numel: u64,
        offset: u64,
        shape: &[u64],
        stride: &[u64],
    ) -> Val {
        Val::Tensor(TensorSpec {
            storage_type: storage_type.into(),
            key: key.into(),
            storage_numel: numel,
            offset,
            shape: shape.to_vec(),
            stride: stride.to_vec(),
        })
    }
}

/// Emits `OrderedDict` + `SETITEMS` of `entries`.
pub fn state_dict(pk: &mut Pk, entries: &[(String, Val)]) {
    pk.global("collections", "OrderedDict").op(b')').op(b'R');
    pk.op(b'(');
    for (k, v) in entries {
        pk.str(k);
        match v {
            Val::Tensor(t) => {
                pk.tensor(t);
            }
            Val::Raw(r) => {
                pk.raw(r);
            }
        }
    }
    pk.op(b'u');
}

/// A torch-style zip archive: `<top>/data.pkl`, `<top>/byteorder`, `<top>/data/<key>`,
/// `<top>/version`, all stored uncompressed.
pub fn torch_zip(top: &str, pickle: &[u8], storages: &[(String, Vec<u8>)]) -> Vec<u8> {
    torch_zip_with(top, pickle, storages, "little")
}

pub fn torch_zip_with(
    top: &str,
    pickle: &[u8],
    storages: &[(String, Vec<u8>)],
    byteorder: &str,
) -> Vec<u8> {
    let mut zw = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let opt =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zw.start_file(format!("{top}/data.pkl"), opt).unwrap();
    zw.write_all(pickle).unwrap();
    zw.start_file(format!("{top}/byteorder"), opt).unwrap();
    zw.write_all(byteorder.as_bytes()).unwrap();
    for (k, data) in storages {
        zw.start_file(format!("{top}/data/{k}"), opt).unwrap();
        zw.write_all(data).unwrap();
    }
    zw.start_file(format!("{top}/version"), opt).unwrap();
    zw.write_all(b"3\n").unwrap();
    zw.finish().unwrap().into_inner()
}

/// Weight tensors of a golden file (without `input.*`, `output.*`, `inter.*`, `dloc.*`):
/// name → (shape, raw little-endian f32 bytes), sorted by name.
pub fn golden_weights(path: &Path) -> Vec<(String, Vec<u64>, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<_> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| {
            !["input.", "output.", "inter.", "dloc."]
                .iter()
                .any(|p| n.starts_with(p))
        })
        .map(|(n, t)| {
            assert_eq!(t.dtype(), safetensors::Dtype::F32, "{n}");
            (
                n,
                t.shape().iter().map(|&d| d as u64).collect(),
                t.data().to_vec(),
            )
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// How a synthetic SAMatcher checkpoint lays out its tensors.
#[derive(Debug, Clone, Default)]
pub struct Layout {
    /// Prefix added to every name (`module.`, `model.`).
    pub name_prefix: String,
    /// Top-level key holding the state_dict (`None`: a bare state_dict).
    pub wrapper: Option<String>,
    /// All tensors in one storage at increasing offsets (like a flat parameter buffer).
    pub shared_storage: bool,
    /// 2-D tensors stored transposed: views with strides `(1, rows)`.
    pub transpose_2d: bool,
    pub proto4: bool,
    /// Every tensor stored as f16 (`HalfStorage`, rounded to nearest), as `model.half()` +
    /// `torch.save` writes it.
    pub half: bool,
}

/// A torch zip checkpoint holding `weights` (f32) with the given layout; `replace` substitutes
/// raw pickle bytes for the named entries, `rename` renames entries.
pub fn synth_checkpoint(
    weights: &[(String, Vec<u64>, Vec<u8>)],
    layout: &Layout,
    replace: &[(&str, Vec<u8>)],
    rename: &[(&str, &str)],
) -> Vec<u8> {
    let mut storages: Vec<(String, Vec<u8>)> = Vec::new();
    let mut entries = Vec::new();
    let mut shared = Vec::new();
    let elem = if layout.half { 2 } else { 4 };
    for (i, (name, shape, data)) in weights.iter().enumerate() {
        let data = &if layout.half {
            data.chunks_exact(4)
                .flat_map(|b| {
                    half::f16::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]])).to_le_bytes()
                })
                .collect()
        } else {
            data.clone()
        };
        let name = rename
            .iter()
            .find(|(a, _)| a == name)
            .map(|(_, b)| b.to_string())
            .unwrap_or(name.clone());
        let full = format!("{}{}", layout.name_prefix, name);
        if let Some((_, raw)) = replace.iter().find(|(n, _)| *n == name) {
            // The original data stays in the archive as storage `i` (unshared).
            if !layout.shared_storage {
                storages.push((i.to_string(), data.clone()));
            }
            entries.push((full, Val::Raw(raw.clone())));
            continue;
        }
        let numel = (data.len() / elem) as u64;
        let (bytes, stride) =
            if layout.transpose_2d && shape.len() == 2 && shape[0] > 1 && shape[1] > 1 {
                let (r, c) = (shape[0] as usize, shape[1] as usize);
                let mut t = vec![0u8; data.len()];
                for i in 0..r {
                    for j in 0..c {
                        let src = (i * c + j) * elem;
                        let dst = (j * r + i) * elem;
                        t[dst..dst + elem].copy_from_slice(&data[src..src + elem]);
                    }
                }
                (t, vec![1, r as u64])
            } else {
                (data.clone(), contiguous_stride(shape))
            };
        let (key, offset) = if layout.shared_storage {
            let off = (shared.len() / elem) as u64;
            shared.extend_from_slice(&bytes);
            ("0".to_string(), off)
        } else {
            storages.push((i.to_string(), bytes));
            (i.to_string(), 0)
        };
        entries.push((
            full,
            Val::Tensor(TensorSpec {
                storage_type: if layout.half {
                    "HalfStorage"
                } else {
                    "FloatStorage"
                }
                .into(),
                key,
                storage_numel: if layout.shared_storage { 0 } else { numel },
                offset,
                shape: shape.clone(),
                stride,
            }),
        ));
    }
    if layout.shared_storage {
        let total = (shared.len() / elem) as u64;
        for (_, v) in entries.iter_mut() {
            if let Val::Tensor(t) = v {
                t.storage_numel = total;
            }
        }
        storages.push(("0".into(), shared));
    }
    let mut pk = Pk::new(layout.proto4);
    if let Some(w) = &layout.wrapper {
        pk.op(b'}').op(b'(').str(w);
        state_dict(&mut pk, &entries);
        pk.str("epoch").int(3).op(b'u');
    } else {
        state_dict(&mut pk, &entries);
    }
    let pickle = pk.stop();
    torch_zip("synthetic_ckpt", &pickle, &storages)
}

/// The default GPU adapter, or `None` (skip, loudly) when none opens; panics under `CI`.
pub fn gpu_or_skip() -> Option<samatcher::gpu::Gpu> {
    match samatcher::gpu::Gpu::from_env() {
        Ok(g) => Some(g),
        Err(e) => {
            if std::env::var_os("CI").is_some() {
                panic!("CI is set but no GPU adapter could be opened: {e}");
            }
            eprintln!("\n*** SKIPPING GPU TEST: {e} ***\n");
            None
        }
    }
}

/// Whether this adapter runs the cooperative-matrix GEMM; `None` with the reason printed when
/// it does not. Under `SAMATCHER_EXPECT_COOP=1` (set by `scripts/test.sh` for its mesa-coop
/// pass) an adapter without it fails the test instead of skipping.
pub fn coop_or_skip(g: &samatcher::gpu::Gpu, what: &str) -> Option<()> {
    match g.info.coop_unsupported() {
        None => Some(()),
        Some(why) => {
            assert!(
                std::env::var("SAMATCHER_EXPECT_COOP").as_deref() != Ok("1"),
                "{what}: SAMATCHER_EXPECT_COOP=1 but `{}` cannot run the coop GEMM: {why}",
                g.adapter_name()
            );
            println!("{what}: skipped, coop GEMM not supported here ({why})");
            None
        }
    }
}
