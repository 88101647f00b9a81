//! Roofline accounting: the work of every dispatch (FLOPs and bytes moved, from the launcher's
//! shapes) and the peak of common adapters, so that `bench` can print achieved GFLOP/s, GB/s and
//! the fraction of the hardware's peak.
//!
//! The FLOPs of a dispatch come from its kernel family's cost function (declared next to the
//! family's kernel table in `src/kernels/`, attached to the pipeline key); the bytes are the
//! family's own count when it gives one (copies: elements read + written), else the distinct
//! buffer ranges the dispatch binds (each byte read or written once: the compulsory traffic).

/// The work of one dispatch: `flops` (2 per multiply-add of the main product; 0 for data
/// movement) and, when the family counts them itself, the bytes moved.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Work {
    pub flops: f64,
    pub bytes: Option<f64>,
}

impl Work {
    pub fn flops(flops: f64) -> Work {
        Work { flops, bytes: None }
    }
}

/// A family's cost function: (entry point, parameter block, workgroup grid) → work.
pub type CostFn = fn(&str, &[u8], [u32; 3]) -> Work;

/// The cost function a pipeline key carries. Equality and hashing ignore it (it is a function
/// of the shader family, which the key already holds).
#[derive(Clone, Copy, Default)]
pub struct CostModel(pub Option<CostFn>);

impl PartialEq for CostModel {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}
impl Eq for CostModel {}
impl std::hash::Hash for CostModel {
    fn hash<H: std::hash::Hasher>(&self, _: &mut H) {}
}
impl std::fmt::Debug for CostModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "CostModel(fn)"
        } else {
            "CostModel(bytes only)"
        })
    }
}

/// Reads a `#[repr(C)]` parameter block back from its bytes (for cost functions).
pub fn read_params<T: bytemuck::Pod>(imm: &[u8]) -> Option<T> {
    (imm.len() == std::mem::size_of::<T>()).then(|| bytemuck::pod_read_unaligned(imm))
}

/// Accumulated work (and, once timed, time) of a set of dispatches.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Tally {
    pub flops: f64,
    pub bytes: f64,
    pub dispatches: usize,
}

impl Tally {
    pub fn add(&mut self, flops: f64, bytes: f64) {
        self.flops += flops;
        self.bytes += bytes;
        self.dispatches += 1;
    }
}

/// An adapter's peak: f32 (non-tensor-core) TFLOP/s and memory GB/s.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Peak {
    pub tflops: f64,
    pub gbs: f64,
    /// Where the numbers come from (`--peak-*` flags, or the table row's name).
    pub source: String,
}

impl Peak {
    /// Achieved fractions `(of peak FLOP/s, of peak bandwidth)`, in percent, for `flops` and
    /// `bytes` done in `ms`.
    pub fn percent(&self, flops: f64, bytes: f64, ms: f64) -> (f64, f64) {
        let s = ms * 1e-3;
        if s <= 0.0 {
            return (0.0, 0.0);
        }
        (
            100.0 * flops / s / (self.tflops * 1e12),
            100.0 * bytes / s / (self.gbs * 1e9),
        )
    }
}

/// Peaks of common adapters, matched by a case-insensitive substring of the adapter name
/// (first match wins, so the more specific names come first). FP32 figures are the vector
/// (CUDA-core / ALU) rate at boost clock, not tensor/matrix units; bandwidth is the memory
/// interface's. Sources: NVIDIA datasheets (H100 SXM5/PCIe/NVL "H100 Tensor Core GPU" datasheet
/// 2023: FP32 67 / 51 / 60 TFLOPS, 3.35 / 2.0 / 3.9 TB/s; H200 datasheet: FP32 67 TFLOPS,
/// 4.8 TB/s; A100 datasheet: FP32 19.5 TFLOPS, 1555 GB/s (40 GB), 2039 GB/s (80 GB SXM),
/// 1935 GB/s (80 GB PCIe); L4 datasheet: 30.3 TFLOPS, 300 GB/s; L40S datasheet: 91.6 TFLOPS,
/// 864 GB/s; L40 datasheet: 90.5 TFLOPS, 864 GB/s; A10 datasheet: 31.2 TFLOPS, 600 GB/s; T4 datasheet: 8.1 TFLOPS, 320 GB/s), the
/// GeForce RTX 4090 / 3090 specifications (82.6 / 35.6 TFLOPS, 1008 / 936 GB/s, NVIDIA product
/// pages and the Ada / Ampere whitepapers), Apple's M-series announcements (GPU TFLOPS and
/// unified-memory bandwidth: M1 2.6 / 68 GB/s, M1 Pro 5.2 / 200, M1 Max 10.4 / 400, M2 3.6 / 100,
/// M2 Pro 6.8 / 200, M2 Max 13.6 / 400, M3 4.1 / 100, M4 4.3 / 120).
pub const PEAKS: &[(&str, f64, f64)] = &[
    ("H100 PCIe", 51.0, 2000.0),
    ("H100 NVL", 60.0, 3900.0),
    ("H100", 67.0, 3350.0),
    ("H200", 67.0, 4800.0),
    ("A100-SXM4-80GB", 19.5, 2039.0),
    ("A100 80GB PCIe", 19.5, 1935.0),
    ("A100", 19.5, 1555.0),
    ("L40S", 91.6, 864.0),
    ("L40", 90.5, 864.0),
    ("L4", 30.3, 300.0),
    ("A10", 31.2, 600.0),
    ("Tesla T4", 8.1, 320.0),
    ("RTX 4090", 82.6, 1008.0),
    ("RTX 3090", 35.6, 936.0),
    ("Apple M1 Pro", 5.2, 200.0),
    ("Apple M1 Max", 10.4, 400.0),
    ("Apple M1", 2.6, 68.0),
    ("Apple M2 Pro", 6.8, 200.0),
    ("Apple M2 Max", 13.6, 400.0),
    ("Apple M2", 3.6, 100.0),
    ("Apple M3", 4.1, 100.0),
    ("Apple M4", 4.3, 120.0),
];

/// The peak for `adapter_name`: the flags when both are given, else the table row matching the
/// name (a flag given alone overrides that row's figure). `None` when neither is known.
pub fn peak(adapter_name: &str, tflops: Option<f64>, gbs: Option<f64>) -> Option<Peak> {
    let low = adapter_name.to_ascii_lowercase();
    let row = PEAKS
        .iter()
        .find(|(n, _, _)| low.contains(&n.to_ascii_lowercase()));
    match (tflops, gbs, row) {
        (Some(t), Some(g), _) => Some(Peak {
            tflops: t,
            gbs: g,
            source: "--peak-tflops/--peak-gbs".into(),
        }),
        (t, g, Some((n, rt, rg))) => Some(Peak {
            tflops: t.unwrap_or(*rt),
            gbs: g.unwrap_or(*rg),
            source: if t.is_some() || g.is_some() {
                format!("built-in table ({n}) with a flag override")
            } else {
                format!("built-in table ({n})")
            },
        }),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_matches_the_specific_name_first() {
        let h = peak("NVIDIA H100 PCIe", None, None).unwrap();
        assert_eq!((h.tflops, h.gbs), (51.0, 2000.0));
        let h = peak("NVIDIA H100 80GB HBM3", None, None).unwrap();
        assert_eq!((h.tflops, h.gbs), (67.0, 3350.0));
        let m = peak("Apple M1 Max", None, None).unwrap();
        assert_eq!(m.tflops, 10.4);
        assert!(peak("llvmpipe (LLVM 15.0.6, 256 bits)", None, None).is_none());
        let f = peak("llvmpipe", Some(0.1), Some(20.0)).unwrap();
        assert_eq!((f.tflops, f.gbs), (0.1, 20.0));
        let o = peak("NVIDIA L4", None, Some(250.0)).unwrap();
        assert_eq!((o.tflops, o.gbs), (30.3, 250.0));
        assert!(peak("llvmpipe", Some(1.0), None).is_none());
        let (pf, pb) = Peak {
            tflops: 1.0,
            gbs: 1000.0,
            source: String::new(),
        }
        .percent(1e9, 1e8, 1.0);
        assert!((pf - 100.0).abs() < 1e-9 && (pb - 10.0).abs() < 1e-9);
    }
}
