//! Model configuration: the JSON schema of `tiny.json` / `official_config.json`, plus optional
//! behaviour switches that default to the official inference code.

use serde::{Deserialize, Serialize};

use crate::backend::MaskSelect;
use crate::error::{Error, Result};

/// The official configuration (`sam2.1_hiera_l_sammatcher.yaml` + the hard-coded fuser),
/// embedded at compile time.
pub const OFFICIAL_CONFIG_JSON: &str = include_str!("../../configs/official.json");

/// The configs shipped in `configs/` (name, JSON), embedded at compile time: the official one
/// first. A weight file without config metadata is matched against them by its shapes
/// ([`crate::model::SamMatcher::load`]).
pub const SHIPPED_CONFIGS: [(&str, &str); 3] = [
    ("official", OFFICIAL_CONFIG_JSON),
    ("small", include_str!("../../configs/small.json")),
    ("tiny", include_str!("../../configs/tiny.json")),
];

/// Hiera trunk hyper-parameters (`image_encoder.trunk`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrunkConfig {
    pub embed_dim: usize,
    pub num_heads: usize,
    pub stages: Vec<usize>,
    pub global_att_blocks: Vec<usize>,
    pub window_pos_embed_bkg_spatial_size: Vec<usize>,
    pub window_spec: Vec<usize>,
}

/// SymSwinFuser hyper-parameters (`fuser`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FuserConfig {
    pub double_depths: Vec<usize>,
    pub single_depths: Vec<usize>,
    pub num_heads: Vec<usize>,
    pub window_size: usize,
}

/// Variants described in the paper but not done by the official code (all off by default).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PaperVariant {
    /// View-aware RoPE: position offset δ = 0.1 on view-1 tokens (odd positions of interleaved
    /// windows in double blocks; every position of view 1 in single blocks).
    pub view_aware_rope: bool,
    /// Apply the double-stage-0 blocks one after the other (like every later stage) instead of
    /// the official quirk where each block reads the original input and only the last counts.
    pub double_stage0_sequential: bool,
}

/// The model configuration. An unknown field is an error at every level (a misspelt field
/// would otherwise be silently ignored).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Input side length (inputs are `image_size²`).
    pub image_size: usize,
    pub trunk: TrunkConfig,
    /// Width of the FPN, fuser and mask decoder.
    pub d_model: usize,
    pub fuser: FuserConfig,
    /// How the SAM part of the final mask is chosen (default: the official dynamic stability).
    #[serde(default)]
    pub mask_select: MaskSelect,
    #[serde(default)]
    pub paper_variant: PaperVariant,
}

/// Fixed architecture constants of the official code (not part of the config schema).
/// Largest `image_size` and window side accepted (the official model uses 1024).
const MAX_IMAGE_SIZE: usize = 1 << 15;
/// Largest channel width / head count accepted (official: 144 and 256).
const MAX_WIDTH: usize = 1 << 16;
/// Largest block count of the trunk, and of the fuser, accepted (official: 48 and 8).
const MAX_BLOCKS: usize = 4096;

/// The sum of the config list `field`, or an error naming it when the sum overflows.
fn checked_sum(vals: &[usize], field: &str) -> Result<usize> {
    vals.iter()
        .try_fold(0usize, |a, &v| a.checked_add(v))
        .ok_or_else(|| Error::Config(format!("{field} {vals:?}: the sum overflows")))
}

pub mod consts {
    /// Hiera: number of q-pool stage transitions, q stride, dim/head multipliers, MLP ratio.
    pub const Q_POOL: usize = 3;
    pub const HIERA_MLP_RATIO: usize = 4;
    pub const HIERA_LN_EPS: f32 = 1e-6;
    /// Fuser: MLP ratio, LayerNorm eps (PyTorch default), RoPE base, view offset.
    pub const FUSER_MLP_RATIO: usize = 4;
    pub const FUSER_LN_EPS: f32 = 1e-5;
    pub const ROPE_BASE: f32 = 10000.0;
    pub const VIEW_OFFSET: f32 = 0.1;
    pub const SHIFT_MASK_VALUE: f32 = -100.0;
    /// Mask decoder: TwoWayTransformer depth, heads, MLP width, attention downsample rate.
    pub const TWOWAY_DEPTH: usize = 2;
    pub const TWOWAY_HEADS: usize = 8;
    pub const TWOWAY_MLP: usize = 2048;
    pub const TWOWAY_DOWNSAMPLE: usize = 2;
    pub const TWOWAY_LN_EPS: f32 = 1e-5;
    pub const LN2D_EPS: f32 = 1e-6;
    /// IoU / box / object-score head hidden width and depth.
    pub const HEAD_HIDDEN: usize = 256;
    pub const NUM_MASK_TOKENS: usize = 4;
    /// Dynamic multimask via stability.
    pub const STABILITY_DELTA: f32 = 0.05;
    pub const STABILITY_THRESH: f32 = 0.98;
    /// Backbone stride of the fuser/decoder grid.
    pub const BACKBONE_STRIDE: usize = 16;
}

/// One Hiera block's static schedule (MODEL.md §3.2).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HieraBlockSpec {
    pub dim: usize,
    pub dim_out: usize,
    pub heads: usize,
    /// 0 = global attention.
    pub window: usize,
    pub q_pool: bool,
}

/// One fuser block's static schedule.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FuserBlockSpec {
    pub heads: usize,
    pub head_dim: usize,
    pub window: usize,
    pub shift: usize,
    /// Grid the block runs on, `(H, W)`.
    pub grid: (usize, usize),
}

impl Config {
    /// The official configuration ([`OFFICIAL_CONFIG_JSON`]).
    pub fn official() -> Config {
        Config::from_json(OFFICIAL_CONFIG_JSON)
            .expect("the embedded official config is valid (tested)")
    }

    /// A config shipped in `configs/` by name (`official`, `small`, `tiny`:
    /// [`SHIPPED_CONFIGS`]).
    pub fn shipped(name: &str) -> Result<Config> {
        let (_, json) = SHIPPED_CONFIGS
            .iter()
            .find(|(n, _)| *n == name)
            .ok_or_else(|| {
                let names: Vec<&str> = SHIPPED_CONFIGS.iter().map(|(n, _)| *n).collect();
                Error::Input(format!(
                    "no shipped config `{name}` (shipped: {})",
                    names.join(", ")
                ))
            })?;
        Config::from_json(json)
    }

    /// Parses and validates a config from JSON text; an unknown field at any level is an error.
    pub fn from_json(text: &str) -> Result<Config> {
        let c: Config = serde_json::from_str(text)
            .map_err(|e| Error::Config(format!("cannot parse config JSON: {e}")))?;
        c.validate()?;
        Ok(c)
    }

    /// Reads, parses and validates a config JSON file.
    pub fn from_json_file(path: impl AsRef<std::path::Path>) -> Result<Config> {
        let p = path.as_ref();
        let text = std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?;
        Config::from_json(&text).map_err(|e| match e {
            Error::Config(m) => Error::Config(format!("{}: {m}", p.display())),
            e => e,
        })
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    /// Token grid after the patch embedding (`image_size / 4`).
    pub fn patch_grid(&self) -> usize {
        self.image_size / 4
    }

    /// Grid of the fuser / decoder image embedding (`image_size / 16`).
    pub fn feat_size(&self) -> usize {
        self.image_size / consts::BACKBONE_STRIDE
    }

    /// Mask output side (`image_size / 4`).
    pub fn mask_size(&self) -> usize {
        4 * self.feat_size()
    }

    /// Per-block schedule of the Hiera trunk.
    pub fn hiera_blocks(&self) -> Vec<HieraBlockSpec> {
        let t = &self.trunk;
        let stage_ends = self.stage_ends();
        let q_pool_blocks: Vec<usize> = stage_ends[..stage_ends.len().saturating_sub(1)]
            .iter()
            .map(|e| e + 1)
            .take(consts::Q_POOL)
            .collect();
        // Saturating: `validate` bounds the sum (MAX_BLOCKS) before anything relies on it.
        let depth = t.stages.iter().fold(0usize, |a, &b| a.saturating_add(b));
        let (mut dim, mut heads, mut cur) = (t.embed_dim, t.num_heads, 1usize);
        let mut out = Vec::with_capacity(depth.min(MAX_BLOCKS));
        for i in 0..depth {
            let mut window = t.window_spec.get(cur - 1).copied().unwrap_or(0);
            if t.global_att_blocks.contains(&i) {
                window = 0;
            }
            let mut dim_out = dim;
            if i > 0 && stage_ends.contains(&(i - 1)) {
                dim_out = 2 * dim;
                heads *= 2;
                cur += 1;
            }
            out.push(HieraBlockSpec {
                dim,
                dim_out,
                heads,
                window,
                q_pool: q_pool_blocks.contains(&i),
            });
            dim = dim_out;
        }
        out
    }

    /// Cumulative stage ends (`[1, 7, 43, 47]` officially).
    pub fn stage_ends(&self) -> Vec<usize> {
        let mut acc = 0;
        self.trunk
            .stages
            .iter()
            .map(|&s| {
                // Saturating: `validate` refuses sums that overflow before anything relies on them.
                acc = usize::saturating_add(acc, s);
                acc.saturating_sub(1)
            })
            .collect()
    }

    /// Channel width of each trunk stage output.
    pub fn stage_dims(&self) -> Vec<usize> {
        (0..self.trunk.stages.len())
            .map(|i| self.trunk.embed_dim << i)
            .collect()
    }

    /// Window/shift of fuser block `j` on a grid `(h, w)` (the official adjustment: a window not
    /// smaller than the grid's short side becomes that side, without shift).
    fn fuser_block(&self, heads: usize, j: usize, grid: (usize, usize)) -> FuserBlockSpec {
        let ws = self.fuser.window_size;
        let mut shift = if j.is_multiple_of(2) { 0 } else { ws / 2 };
        let mut window = ws;
        if grid.0.min(grid.1) <= ws {
            shift = 0;
            window = grid.0.min(grid.1);
        }
        FuserBlockSpec {
            heads,
            head_dim: self.d_model / heads.max(1),
            window,
            shift,
            grid,
        }
    }

    fn fuser_heads(&self, idx: usize) -> usize {
        let h = &self.fuser.num_heads;
        h.get(idx.min(h.len().saturating_sub(1)))
            .copied()
            .unwrap_or(0)
    }

    /// Schedules of the double stages (`[stage][block]`), grid `(feat, 2·feat)`.
    pub fn double_blocks(&self) -> Vec<Vec<FuserBlockSpec>> {
        let f = self.feat_size();
        self.fuser
            .double_depths
            .iter()
            .enumerate()
            .map(|(i, &d)| {
                (0..d)
                    .map(|j| self.fuser_block(self.fuser_heads(i), j, (f, 2 * f)))
                    .collect()
            })
            .collect()
    }

    /// Schedules of the single stages (`[stage][block]`), grid `(feat, feat)`.
    pub fn single_blocks(&self) -> Vec<Vec<FuserBlockSpec>> {
        let f = self.feat_size();
        let nd = self.fuser.double_depths.len();
        self.fuser
            .single_depths
            .iter()
            .enumerate()
            .map(|(i, &d)| {
                (0..d)
                    .map(|j| self.fuser_block(self.fuser_heads(nd + i), j, (f, f)))
                    .collect()
            })
            .collect()
    }

    /// Refuses values so large that the schedules and weight shapes derived from them (sums of
    /// block counts, `embed_dim·2³`, `4·d_model`, window², `image_size²`) would overflow or
    /// describe a model no file could hold. Sums are computed checked.
    fn check_magnitudes(&self) -> Result<()> {
        let t = &self.trunk;
        let f = &self.fuser;
        let caps: [(&str, &[usize], usize); 9] = [
            ("image_size", &[self.image_size], MAX_IMAGE_SIZE),
            ("trunk.embed_dim", &[t.embed_dim], MAX_WIDTH),
            ("trunk.num_heads", &[t.num_heads], MAX_WIDTH),
            ("d_model", &[self.d_model], MAX_WIDTH),
            ("trunk.window_spec", &t.window_spec, MAX_IMAGE_SIZE),
            (
                "trunk.window_pos_embed_bkg_spatial_size",
                &t.window_pos_embed_bkg_spatial_size,
                MAX_IMAGE_SIZE,
            ),
            ("fuser.window_size", &[f.window_size], MAX_IMAGE_SIZE),
            ("fuser.num_heads", &f.num_heads, MAX_WIDTH),
            ("trunk.global_att_blocks", &t.global_att_blocks, MAX_BLOCKS),
        ];
        for (field, vals, cap) in caps {
            if let Some(v) = vals.iter().find(|&&v| v > cap) {
                return Err(Error::Config(format!(
                    "{field} contains {v}, more than the supported {cap}"
                )));
            }
        }
        let blocks = [
            ("trunk.stages", checked_sum(&t.stages, "trunk.stages")?),
            (
                "fuser.double_depths + fuser.single_depths",
                checked_sum(&f.double_depths, "fuser.double_depths")?
                    .checked_add(checked_sum(&f.single_depths, "fuser.single_depths")?)
                    .ok_or_else(|| {
                        Error::Config("fuser.double_depths + fuser.single_depths overflows".into())
                    })?,
            ),
        ];
        for (field, n) in blocks {
            if n > MAX_BLOCKS {
                return Err(Error::Config(format!(
                    "{field} sum to {n} blocks, more than the supported {MAX_BLOCKS}"
                )));
            }
        }
        Ok(())
    }

    /// Checks everything the forward pass relies on; the message names the offending field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        let t = &self.trunk;
        let s = self.image_size;
        if s == 0 || !s.is_multiple_of(32) {
            return bad(format!(
                "image_size {s} must be a positive multiple of 32 (patch stride 4 × three 2× poolings, \
                 and the FPN top-down ×2 must meet the stride-16 level)"
            ));
        }
        self.check_magnitudes()?;
        if t.stages.len() != 4 {
            return bad(format!(
                "trunk.stages has {} entries; the FPN neck needs exactly 4 stages",
                t.stages.len()
            ));
        }
        if let Some(i) = t.stages.iter().position(|&n| n == 0) {
            return bad(format!(
                "trunk.stages[{i}] is 0; every stage needs at least one block"
            ));
        }
        if t.window_spec.len() != t.stages.len() {
            return bad(format!(
                "trunk.window_spec has {} entries but trunk.stages has {}",
                t.window_spec.len(),
                t.stages.len()
            ));
        }
        if t.embed_dim == 0 || t.num_heads == 0 || !t.embed_dim.is_multiple_of(t.num_heads) {
            return bad(format!(
                "trunk.embed_dim {} must be a positive multiple of trunk.num_heads {}",
                t.embed_dim, t.num_heads
            ));
        }
        if t.window_pos_embed_bkg_spatial_size.len() != 2
            || t.window_pos_embed_bkg_spatial_size.contains(&0)
        {
            return bad(format!(
                "trunk.window_pos_embed_bkg_spatial_size must be two positive sizes, got {:?}",
                t.window_pos_embed_bkg_spatial_size
            ));
        }
        let depth = checked_sum(&t.stages, "trunk.stages")?;
        if let Some(b) = t.global_att_blocks.iter().find(|&&b| b >= depth) {
            return bad(format!(
                "trunk.global_att_blocks contains {b} but the trunk has only {depth} blocks"
            ));
        }
        let g = self.patch_grid();
        let w0 = t.window_spec[0];
        if w0 == 0 || !g.is_multiple_of(w0) {
            return bad(format!(
                "the patch grid {g} (image_size/4) must be a multiple of trunk.window_spec[0] = {w0} \
                 (the window position embedding is tiled over it)"
            ));
        }
        // Window sizes and q-pool reassembly: ceil(H/ws) windows must also tile the pooled grid.
        let mut grid = g;
        for (i, b) in self.hiera_blocks().iter().enumerate() {
            if b.heads == 0 || b.dim_out % b.heads != 0 {
                return bad(format!(
                    "Hiera block {i}: width {} is not divisible by {} heads",
                    b.dim_out, b.heads
                ));
            }
            if b.q_pool {
                let out = grid / 2;
                if b.window > 0 {
                    let half = b.window / 2;
                    if half == 0 || grid.div_ceil(b.window) != out.div_ceil(half) {
                        return bad(format!(
                            "Hiera q-pool block {i}: window {} on a {grid}² grid cannot be reassembled on the \
                             pooled {out}² grid (window {half})",
                            b.window
                        ));
                    }
                }
                grid = out;
            }
        }
        let d = self.d_model;
        if d == 0 || !d.is_multiple_of(8) {
            return bad(format!(
                "d_model {d} must be a positive multiple of 8 (decoder upscaling to d/4 and d/8 channels)"
            ));
        }
        if !d.is_multiple_of(consts::TWOWAY_HEADS)
            || !(d / consts::TWOWAY_DOWNSAMPLE).is_multiple_of(consts::TWOWAY_HEADS)
        {
            return bad(format!(
                "d_model {d}: the decoder's {} attention heads must divide both d_model and d_model/2",
                consts::TWOWAY_HEADS
            ));
        }
        let f = &self.fuser;
        if f.num_heads.is_empty() {
            return bad("fuser.num_heads is empty".into());
        }
        if let Some(i) = f.double_depths.iter().position(|&n| n == 0) {
            return bad(format!(
                "fuser.double_depths[{i}] is 0; every stage needs at least one block"
            ));
        }
        if let Some(i) = f.single_depths.iter().position(|&n| n == 0) {
            return bad(format!(
                "fuser.single_depths[{i}] is 0; every stage needs at least one block"
            ));
        }
        if f.window_size == 0 {
            return bad("fuser.window_size must be ≥ 1".into());
        }
        let nstages = f.double_depths.len() + f.single_depths.len();
        for idx in 0..nstages {
            let h = self.fuser_heads(idx);
            if h == 0 || !d.is_multiple_of(h) {
                return bad(format!(
                    "fuser stage {idx}: d_model {d} is not divisible by {h} heads (fuser.num_heads)"
                ));
            }
            if !(d / h).is_multiple_of(2) {
                return bad(format!(
                    "fuser stage {idx}: head dim d_model/heads = {d}/{h} = {} must be even (RoPE rotates halves)",
                    d / h
                ));
            }
        }
        let fs = self.feat_size();
        for b in self
            .double_blocks()
            .iter()
            .chain(self.single_blocks().iter())
            .flatten()
        {
            if b.grid.0 % b.window != 0 || b.grid.1 % b.window != 0 {
                return bad(format!(
                    "the fuser grid {fs} (image_size/16) must be a multiple of fuser.window_size {} \
                     (the fuser windows are not padded)",
                    f.window_size
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_fields_are_errors_at_every_level() {
        let mut v: serde_json::Value = serde_json::from_str(OFFICIAL_CONFIG_JSON).unwrap();
        v["image_sise"] = 1024.into();
        let e = Config::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(e.contains("unknown field `image_sise`"), "{e}");
        let mut v: serde_json::Value = serde_json::from_str(OFFICIAL_CONFIG_JSON).unwrap();
        v["trunk"]["embed_dimm"] = 1.into();
        let e = Config::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(e.contains("unknown field `embed_dimm`"), "{e}");
    }
}
