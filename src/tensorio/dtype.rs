//! Element types of checkpoint storages and model files, and the exact conversions between them.

use half::{bf16, f16};

/// An element type as found in a PyTorch storage or a safetensors file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DType {
    F64,
    F32,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F64 | DType::I64 => 8,
            DType::F32 | DType::I32 => 4,
            DType::F16 | DType::BF16 | DType::I16 => 2,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, DType::F64 | DType::F32 | DType::F16 | DType::BF16)
    }

    /// The dtype of a `torch.*Storage` class (`FloatStorage`, `HalfStorage`, ...).
    /// `UntypedStorage` holds raw bytes.
    pub fn from_torch_storage(name: &str) -> Option<DType> {
        Some(match name {
            "DoubleStorage" => DType::F64,
            "FloatStorage" => DType::F32,
            "HalfStorage" => DType::F16,
            "BFloat16Storage" => DType::BF16,
            "LongStorage" => DType::I64,
            "IntStorage" => DType::I32,
            "ShortStorage" => DType::I16,
            "CharStorage" => DType::I8,
            "ByteStorage" | "UntypedStorage" => DType::U8,
            "BoolStorage" => DType::Bool,
            _ => return None,
        })
    }

    /// The dtype of a `torch.<name>` dtype global (`float32`, `bfloat16`, `long`, ...).
    pub fn from_torch_dtype(name: &str) -> Option<DType> {
        Some(match name {
            "float64" | "double" => DType::F64,
            "float32" | "float" => DType::F32,
            "float16" | "half" => DType::F16,
            "bfloat16" => DType::BF16,
            "int64" | "long" => DType::I64,
            "int32" | "int" => DType::I32,
            "int16" | "short" => DType::I16,
            "int8" => DType::I8,
            "uint8" => DType::U8,
            "bool" => DType::Bool,
            _ => return None,
        })
    }

    /// The safetensors dtype string.
    pub fn safetensors_name(self) -> &'static str {
        match self {
            DType::F64 => "F64",
            DType::F32 => "F32",
            DType::F16 => "F16",
            DType::BF16 => "BF16",
            DType::I64 => "I64",
            DType::I32 => "I32",
            DType::I16 => "I16",
            DType::I8 => "I8",
            DType::U8 => "U8",
            DType::Bool => "BOOL",
        }
    }

    pub fn from_safetensors_name(name: &str) -> Option<DType> {
        Some(match name {
            "F64" => DType::F64,
            "F32" => DType::F32,
            "F16" => DType::F16,
            "BF16" => DType::BF16,
            "I64" => DType::I64,
            "I32" => DType::I32,
            "I16" => DType::I16,
            "I8" => DType::I8,
            "U8" => DType::U8,
            "BOOL" => DType::Bool,
            _ => return None,
        })
    }

    /// PyTorch's name, for reports.
    pub fn torch_name(self) -> &'static str {
        match self {
            DType::F64 => "float64",
            DType::F32 => "float32",
            DType::F16 => "float16",
            DType::BF16 => "bfloat16",
            DType::I64 => "int64",
            DType::I32 => "int32",
            DType::I16 => "int16",
            DType::I8 => "int8",
            DType::U8 => "uint8",
            DType::Bool => "bool",
        }
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.safetensors_name())
    }
}

/// Floating-point storage of a converted model file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FloatStorage {
    /// 32-bit floats: f32 copied, f16/bf16 widened exactly (f64 rounded to nearest).
    #[default]
    F32,
    /// 16-bit IEEE halves: f16 copied, everything else rounded to nearest even.
    F16,
}

impl FloatStorage {
    /// The dtype a tensor of type `from` is written as. Integer and bool tensors keep their type.
    pub fn output_dtype(self, from: DType) -> DType {
        if !from.is_float() {
            return from;
        }
        match self {
            FloatStorage::F32 => DType::F32,
            FloatStorage::F16 => DType::F16,
        }
    }
}

/// Counts of lossy events while converting.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ConvStats {
    /// Elements whose value changed (rounded) on the way to the output type.
    pub rounded: u64,
    /// Finite source elements that became infinite (out of range of the output type).
    pub overflowed: u64,
}

impl ConvStats {
    pub fn add(&mut self, o: ConvStats) {
        self.rounded += o.rounded;
        self.overflowed += o.overflowed;
    }
}

/// Reads element `i` of `src` (dtype `from`, given byte order) as raw little-endian bytes.
#[inline]
fn le_bytes<const N: usize>(src: &[u8], i: usize, big_endian: bool) -> [u8; N] {
    let mut b = [0u8; N];
    b.copy_from_slice(&src[i * N..(i + 1) * N]);
    if big_endian {
        b.reverse();
    }
    b
}

/// Converts whole elements of `src` (dtype `from`, stored little- or big-endian) to dtype `to`,
/// appending little-endian bytes to `out`. `to` must be `from` or, for floats, F32/F16.
/// `src.len()` must be a multiple of `from.size()` (trailing bytes are ignored).
pub fn convert_elements(
    src: &[u8],
    from: DType,
    big_endian: bool,
    to: DType,
    out: &mut Vec<u8>,
    stats: &mut ConvStats,
) {
    let n = src.len() / from.size();
    out.reserve(n * to.size());
    if from == to {
        if big_endian && from.size() > 1 {
            let s = from.size();
            for chunk in src[..n * s].chunks_exact(s) {
                out.extend(chunk.iter().rev());
            }
        } else {
            out.extend_from_slice(&src[..n * from.size()]);
        }
        return;
    }
    debug_assert!(from.is_float() && matches!(to, DType::F32 | DType::F16));
    match to {
        DType::F32 => {
            for i in 0..n {
                let v = match from {
                    DType::F16 => f16::from_le_bytes(le_bytes(src, i, big_endian)).to_f32(),
                    DType::BF16 => bf16::from_le_bytes(le_bytes(src, i, big_endian)).to_f32(),
                    DType::F64 => {
                        let d = f64::from_le_bytes(le_bytes(src, i, big_endian));
                        let v = d as f32;
                        if (v as f64) != d && !d.is_nan() {
                            stats.rounded += 1;
                            if v.is_infinite() && d.is_finite() {
                                stats.overflowed += 1;
                            }
                        }
                        v
                    }
                    _ => f32::from_le_bytes(le_bytes(src, i, big_endian)),
                };
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        _ => {
            for i in 0..n {
                let (h, exact, finite_src) = match from {
                    DType::F32 => {
                        let v = f32::from_le_bytes(le_bytes(src, i, big_endian));
                        let h = f16::from_f32(v);
                        (h, h.to_f32() == v || v.is_nan(), v.is_finite())
                    }
                    DType::BF16 => {
                        let v = bf16::from_le_bytes(le_bytes(src, i, big_endian)).to_f32();
                        let h = f16::from_f32(v);
                        (h, h.to_f32() == v || v.is_nan(), v.is_finite())
                    }
                    DType::F64 => {
                        let v = f64::from_le_bytes(le_bytes(src, i, big_endian));
                        let h = f16::from_f64(v);
                        (h, h.to_f64() == v || v.is_nan(), v.is_finite())
                    }
                    _ => (f16::from_le_bytes(le_bytes(src, i, big_endian)), true, true),
                };
                if !exact {
                    stats.rounded += 1;
                    if h.is_infinite() && finite_src {
                        stats.overflowed += 1;
                    }
                }
                out.extend_from_slice(&h.to_le_bytes());
            }
        }
    }
}

/// Decodes little-endian bytes of dtype `dt` to f32 (ints converted by value, bools as 0/1).
pub fn to_f32_vec(bytes: &[u8], dt: DType) -> Vec<f32> {
    let n = bytes.len() / dt.size();
    let mut v = Vec::with_capacity(n);
    for i in 0..n {
        v.push(match dt {
            DType::F64 => f64::from_le_bytes(le_bytes(bytes, i, false)) as f32,
            DType::F32 => f32::from_le_bytes(le_bytes(bytes, i, false)),
            DType::F16 => f16::from_le_bytes(le_bytes(bytes, i, false)).to_f32(),
            DType::BF16 => bf16::from_le_bytes(le_bytes(bytes, i, false)).to_f32(),
            DType::I64 => i64::from_le_bytes(le_bytes(bytes, i, false)) as f32,
            DType::I32 => i32::from_le_bytes(le_bytes(bytes, i, false)) as f32,
            DType::I16 => i16::from_le_bytes(le_bytes(bytes, i, false)) as f32,
            DType::I8 => bytes[i] as i8 as f32,
            DType::U8 => bytes[i] as f32,
            DType::Bool => (bytes[i] != 0) as u8 as f32,
        });
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn conv(src: &[u8], from: DType, be: bool, to: DType) -> (Vec<u8>, ConvStats) {
        let mut out = Vec::new();
        let mut st = ConvStats::default();
        convert_elements(src, from, be, to, &mut out, &mut st);
        (out, st)
    }

    #[test]
    fn bf16_and_f16_widen_exactly() {
        let vals = [1.0f32, -2.5, 1e-3, 65504.0, -0.0, 3.0e38];
        for &v in &vals {
            let b = bf16::from_f32(v);
            let (out, st) = conv(&b.to_le_bytes(), DType::BF16, false, DType::F32);
            assert_eq!(f32::from_le_bytes(out[..4].try_into().unwrap()), b.to_f32());
            assert_eq!(st, ConvStats::default());
            // bf16 widening is a 16-bit shift
            assert_eq!(
                f32::from_le_bytes(out[..4].try_into().unwrap()).to_bits(),
                (b.to_bits() as u32) << 16
            );
            let h = f16::from_f32(v);
            let (out, _) = conv(&h.to_le_bytes(), DType::F16, false, DType::F32);
            assert_eq!(f32::from_le_bytes(out[..4].try_into().unwrap()), h.to_f32());
        }
    }

    #[test]
    fn f32_to_f16_rounds_and_counts_overflow() {
        let src: Vec<u8> = [1.0f32, 0.1, 1e6]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let (out, st) = conv(&src, DType::F32, false, DType::F16);
        let h: Vec<f16> = out
            .chunks(2)
            .map(|c| f16::from_le_bytes([c[0], c[1]]))
            .collect();
        assert_eq!(h[0], f16::ONE);
        assert_eq!(h[1], f16::from_f32(0.1));
        assert!(h[2].is_infinite());
        assert_eq!(
            st,
            ConvStats {
                rounded: 2,
                overflowed: 1
            }
        );
    }

    #[test]
    fn big_endian_sources_are_swapped() {
        let v = 1.5f32;
        let (out, _) = conv(&v.to_be_bytes(), DType::F32, true, DType::F32);
        assert_eq!(out, v.to_le_bytes());
        let (out, _) = conv(&7i64.to_be_bytes(), DType::I64, true, DType::I64);
        assert_eq!(out, 7i64.to_le_bytes());
        let b = bf16::from_f32(-3.0);
        let (out, _) = conv(&b.to_be_bytes(), DType::BF16, true, DType::F32);
        assert_eq!(out, (-3.0f32).to_le_bytes());
    }

    #[test]
    fn ints_keep_their_type() {
        for fs in [FloatStorage::F32, FloatStorage::F16] {
            assert_eq!(fs.output_dtype(DType::I64), DType::I64);
            assert_eq!(fs.output_dtype(DType::Bool), DType::Bool);
        }
        assert_eq!(FloatStorage::F16.output_dtype(DType::BF16), DType::F16);
        assert_eq!(FloatStorage::F32.output_dtype(DType::F64), DType::F32);
    }

    #[test]
    fn names_round_trip() {
        for d in [
            DType::F64,
            DType::F32,
            DType::F16,
            DType::BF16,
            DType::I64,
            DType::I32,
            DType::I16,
            DType::I8,
            DType::U8,
            DType::Bool,
        ] {
            assert_eq!(DType::from_safetensors_name(d.safetensors_name()), Some(d));
        }
        assert_eq!(
            DType::from_torch_storage("BFloat16Storage"),
            Some(DType::BF16)
        );
        assert_eq!(DType::from_torch_storage("ComplexFloatStorage"), None);
    }
}
