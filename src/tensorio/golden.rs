//! How the golden files are stored in `tests/data/golden/` (see `tests/data/README.md`): the
//! tensors both attention variants share (weights, inputs, the trunk/neck intermediates) once in
//! [`COMMON`], each variant's own tensors and metadata in `<variant>.safetensors`. [`split`]
//! makes that layout from the official files (`examples/make_test_data.rs`), [`merge`] turns it
//! back into one file per variant for the tests (and the browser page's golden check).

use std::collections::{BTreeMap, HashMap};

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

/// The shared half of the two golden files.
pub const COMMON: &str = "tiny_seed7_common.safetensors";
/// The golden variants (file stems).
pub const VARIANTS: [&str; 2] = ["tiny_flash_seed7", "tiny_cosine_seed7"];

/// Tensors no test reads (dropped from the stored copies).
pub fn unused(name: &str) -> bool {
    name.starts_with("dloc.bbox")
}

/// Tensors that belong to one variant even when their values happen to agree.
fn per_variant(name: &str) -> bool {
    name.starts_with("output.") || name.starts_with("dloc.")
}

/// One tensor, owned: dtype, shape, raw little-endian bytes.
pub type Owned = (Dtype, Vec<usize>, Vec<u8>);

pub fn read(bytes: &[u8]) -> Result<(BTreeMap<String, Owned>, HashMap<String, String>), String> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let (_, md) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
    let map = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, (t.dtype(), t.shape().to_vec(), t.data().to_vec())))
        .collect();
    Ok((map, md.metadata().clone().unwrap_or_default()))
}

pub fn write(
    map: &BTreeMap<String, Owned>,
    md: HashMap<String, String>,
) -> Result<Vec<u8>, String> {
    let views = map
        .iter()
        .map(|(n, (dt, shape, data))| {
            TensorView::new(*dt, shape.clone(), data)
                .map(|v| (n.clone(), v))
                .map_err(|e| e.to_string())
        })
        .collect::<Result<Vec<_>, _>>()?;
    let md = (!md.is_empty()).then_some(md);
    safetensors::tensor::serialize(views, md).map_err(|e| e.to_string())
}

/// The official variant files → (common tensors, per-variant tensors + metadata).
#[allow(clippy::type_complexity)]
pub fn split(
    files: &[(BTreeMap<String, Owned>, HashMap<String, String>)],
) -> (
    BTreeMap<String, Owned>,
    Vec<(BTreeMap<String, Owned>, HashMap<String, String>)>,
) {
    let (first, _) = &files[0];
    let common: BTreeMap<String, Owned> = first
        .iter()
        .filter(|(n, t)| {
            !unused(n) && !per_variant(n) && files.iter().all(|(m, _)| m.get(*n) == Some(t))
        })
        .map(|(n, t)| (n.clone(), t.clone()))
        .collect();
    let own = files
        .iter()
        .map(|(m, md)| {
            let m = m
                .iter()
                .filter(|(n, _)| !unused(n) && !common.contains_key(*n))
                .map(|(n, t)| (n.clone(), t.clone()))
                .collect();
            (m, md.clone())
        })
        .collect();
    (common, own)
}

/// Common + one variant's own tensors → that variant's golden file (its metadata).
pub fn merge(common: &[u8], own: &[u8]) -> Result<Vec<u8>, String> {
    let (mut map, _) = read(common)?;
    let (mine, md) = read(own)?;
    for (n, t) in mine {
        if map.insert(n.clone(), t).is_some() {
            return Err(format!("{n} is stored twice"));
        }
    }
    write(&map, md)
}
