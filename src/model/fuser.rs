//! SymSwinFuser (`fuser.*`, MODEL.md §5).

use super::config::{consts, Config, FuserBlockSpec};
use super::schema::{self, SingleAttn};
use super::weights::{HostTensor, Taker};
use super::{up, Lin, Norm, Rec, Views};
use crate::backend::{
    Act, AttnScale, AttnSpec, Backend, Qkv, Rope, TensorLike, WinGrid, WindowAttn,
};
use crate::error::{Error, Result};

/// The Swin shift mask `(nW, ws², ws²)` of a `(h, w)` grid: 0 inside a region, −100 across
/// regions, regions labelled in the rolled frame (MODEL.md §5.1 step 6).
pub(crate) fn shift_mask(h: usize, w: usize, ws: usize, shift: usize) -> HostTensor {
    let region = |i: usize, n: usize| {
        if i < n - ws {
            0
        } else if i < n - shift {
            1
        } else {
            2
        }
    };
    let (nwh, nww, n) = (h / ws, w / ws, ws * ws);
    let mut out = vec![0f32; nwh * nww * n * n];
    for wy in 0..nwh {
        for wx in 0..nww {
            let lab: Vec<usize> = (0..n)
                .map(|t| 3 * region(wy * ws + t / ws, h) + region(wx * ws + t % ws, w))
                .collect();
            let base = (wy * nww + wx) * n * n;
            for i in 0..n {
                for j in 0..n {
                    out[base + i * n + j] = if lab[i] == lab[j] {
                        0.0
                    } else {
                        consts::SHIFT_MASK_VALUE
                    };
                }
            }
        }
    }
    HostTensor::new(vec![nwh * nww, n, n], out)
}

/// The frequencies a block runs with: a checkpoint's stored `attn.rope.inv_freq` (what the
/// official code computes with) when it matches `1/10000^(2i/d)` within the rounding of the
/// narrowest float type that holds it exactly (a `model.half()` or bf16 checkpoint stores the
/// rounded values), else an error naming the key and the largest difference; the formula when the
/// file has no such buffer.
pub(crate) fn block_inv_freq(stored: Option<(&str, &[f32])>, d: usize) -> Result<Vec<f32>> {
    let want = crate::rope::inv_freq(consts::ROPE_BASE, d);
    let Some((key, got)) = stored else {
        return Ok(want);
    };
    if got.len() != want.len() {
        return Err(Error::Weights(format!(
            "`{key}` holds {} values, head dim {d} needs {}",
            got.len(),
            want.len()
        )));
    }
    let exact_in = |round: fn(f32) -> f32| got.iter().all(|&v| round(v) == v);
    // Relative rounding step (one unit in the last place) of the source type, with f32 slack.
    let rel = if exact_in(|v| half::bf16::from_f32(v).to_f32()) {
        2f64.powi(-7)
    } else if exact_in(|v| half::f16::from_f32(v).to_f32()) {
        2f64.powi(-10)
    } else {
        1e-6
    };
    let (mut worst, mut worst_rel) = (0f64, 0f64);
    for (&a, &b) in got.iter().zip(&want) {
        let diff = (a as f64 - b as f64).abs();
        let diff = if diff.is_nan() { f64::INFINITY } else { diff };
        worst = worst.max(diff);
        worst_rel = worst_rel.max(diff / (b as f64).abs());
    }
    if worst_rel > rel {
        return Err(Error::Weights(format!(
            "`{key}` differs from 1/10000^(2i/{d}) by up to {worst:.3e} (relative {worst_rel:.3e}, \
             more than the {rel:.1e} rounding of the type it is stored in): {got:?} vs {want:?}"
        )));
    }
    Ok(got.to_vec())
}

pub(crate) struct Block<B: Backend> {
    spec: FuserBlockSpec,
    /// RoPE frequencies ([`block_inv_freq`]).
    inv_freq: std::sync::Arc<[f32]>,
    norm1: Norm<B>,
    qkv: Lin<B>,
    proj: Lin<B>,
    /// Present → cosine attention, absent → scaled dot product.
    logit_scale: Option<B::Tensor>,
    mask: Option<B::Tensor>,
    norm2: Norm<B>,
    fc1: Lin<B>,
    fc2: Lin<B>,
}

impl<B: Backend> Block<B> {
    fn load(be: &B, tk: &Taker<'_>, p: &str, spec: FuserBlockSpec, cosine: bool) -> Result<Self> {
        // Deterministic buffers: verify when the file has them.
        let inv_key = schema::rope_inv_freq_key(p);
        let stored = if tk.has(&inv_key) {
            Some(tk.get(&inv_key)?.data)
        } else {
            None
        };
        let inv_freq = block_inv_freq(
            stored.as_deref().map(|s| (inv_key.as_str(), s)),
            spec.head_dim,
        )
        .map_err(|e| match e {
            Error::Weights(m) => Error::Weights(format!("{}: {m}", tk.file.label())),
            e => e,
        })?;
        let mask = if spec.shift > 0 {
            let m = shift_mask(spec.grid.0, spec.grid.1, spec.window, spec.shift);
            let key = schema::attn_mask_key(p);
            if tk.has(&key) && tk.get(&key)?.data != m.data {
                return Err(Error::Weights(format!(
                    "{}: `{key}` differs from the Swin shift mask of a {}×{} grid (window {}, shift {})",
                    tk.file.label(),
                    spec.grid.0,
                    spec.grid.1,
                    spec.window,
                    spec.shift
                )));
            }
            Some(up(be, m)?)
        } else {
            None
        };
        Ok(Block {
            spec,
            inv_freq: inv_freq.into(),
            norm1: Norm::load(be, tk, &format!("{p}.norm1"))?,
            qkv: Lin::load(be, tk, &format!("{p}.attn.qkv"))?,
            proj: Lin::load(be, tk, &format!("{p}.attn.proj"))?,
            logit_scale: if cosine {
                Some(up(be, tk.get(&format!("{p}.attn.logit_scale"))?)?)
            } else {
                None
            },
            mask,
            norm2: Norm::load(be, tk, &format!("{p}.norm2"))?,
            fc1: Lin::load(be, tk, &format!("{p}.mlp.fc1"))?,
            fc2: Lin::load(be, tk, &format!("{p}.mlp.fc2"))?,
        })
    }

    /// `z (B, H·W, C)` tokens on the block's grid; RoPE position offsets `(even, odd)`.
    fn forward(
        &self,
        be: &B,
        z: &B::Tensor,
        (offset_even, offset_odd): (f32, f32),
    ) -> Result<B::Tensor> {
        let sp = self.spec;
        let (h, w) = sp.grid;
        let (b, l, c) = (z.shape()[0], z.shape()[1], z.shape()[2]);
        if l != h * w {
            return Err(Error::shape(
                "fuser",
                format!("{l} tokens do not form the {h}×{w} grid"),
            ));
        }
        // qkv (on norm1(z) via `layer_norm_linear`) is per token, so it runs on the grid and
        // the attention kernel does the (shifted) window partition in its loads; a padded
        // token (zero after norm1) has q/k/v = the bias.
        let qkv = self
            .qkv
            .fwd_ln(be, z, &self.norm1, consts::FUSER_LN_EPS, Act::None, None)?;
        let scale = match &self.logit_scale {
            Some(ls) => AttnScale::Cosine { logit_scale: ls },
            None => AttnScale::Dot(1.0 / (sp.head_dim as f32).sqrt()),
        };
        let spec = AttnSpec {
            reduced: false,
            heads: sp.heads,
            head_dim: sp.head_dim,
            scale,
            rope: Some(Rope {
                inv_freq: self.inv_freq.clone(),
                offset_even,
                offset_odd,
            }),
            mask: self.mask.as_ref(),
        };
        let grid = WinGrid {
            h,
            w,
            ws: sp.window,
        };
        let padded = h % sp.window != 0 || w % sp.window != 0;
        let win = WindowAttn {
            batch: b,
            q: grid,
            kv: grid,
            shift: sp.shift,
            q_pool: false,
            pad: if padded { self.qkv.b.as_ref() } else { None },
        };
        let o = be.window_attention(Qkv::packed(&qkv, c), &spec, &win)?;
        let o = be.reshape(&o, &[b, l, c])?;
        // proj is per token (commutes with the window reassembly); the residual is fused.
        let z1 = self.proj.fwd(be, &o, Act::None, Some(z))?;
        super::mlp(
            be,
            &z1,
            Some((&self.norm2, consts::FUSER_LN_EPS)),
            (&self.fc1, Act::Gelu, &self.fc2),
            Some(&z1),
        )
    }
}

pub(crate) struct Fuser<B: Backend> {
    feat: usize,
    /// Live double blocks per stage, with their index in the stage.
    double: Vec<Vec<(usize, Block<B>)>>,
    /// Dead double-stage-0 blocks (official quirk), loaded when present; run only to record
    /// their outputs as intermediates.
    dead0: Vec<(usize, Block<B>)>,
    single: Vec<Vec<Block<B>>>,
    view_aware: bool,
    seq0: bool,
}

impl<B: Backend> Fuser<B> {
    pub fn load(
        be: &B,
        cfg: &Config,
        tk: &Taker<'_>,
        single_attn: &[Vec<SingleAttn>],
    ) -> Result<Self> {
        let seq0 = cfg.paper_variant.double_stage0_sequential;
        let mut double = Vec::new();
        let mut dead0 = Vec::new();
        for (i, st) in cfg.double_blocks().into_iter().enumerate() {
            let mut live = Vec::new();
            for (j, spec) in st.into_iter().enumerate() {
                let p = format!("fuser.double_layers.{i}.{j}");
                if schema::double_block_dead(cfg, i, j) {
                    // Dead: load only if every key is present (they cannot affect outputs).
                    let keys = schema::fuser_block_params(&p, cfg.d_model, spec.heads, true);
                    let all = keys.iter().all(|k| tk.has(&k.name));
                    if all {
                        dead0.push((j, Block::load(be, tk, &p, spec, true)?));
                    }
                    continue;
                }
                live.push((j, Block::load(be, tk, &p, spec, true)?));
            }
            double.push(live);
        }
        let mut single = Vec::new();
        for (i, st) in cfg.single_blocks().into_iter().enumerate() {
            let mut blocks = Vec::new();
            for (j, spec) in st.into_iter().enumerate() {
                let cos = single_attn.get(i).and_then(|s| s.get(j)) == Some(&SingleAttn::Cosine);
                blocks.push(Block::load(
                    be,
                    tk,
                    &format!("fuser.single_layers.{i}.{j}"),
                    spec,
                    cos,
                )?);
            }
            single.push(blocks);
        }
        Ok(Fuser {
            feat: cfg.feat_size(),
            double,
            dead0,
            single,
            view_aware: cfg.paper_variant.view_aware_rope,
            seq0,
        })
    }

    /// `l2 (2B, C, f, f)`, both views stacked along the batch (`[view 0 …, view 1 …]`) →
    /// fused image embeddings `(2B, C, f, f)` in the same order.
    pub fn forward(
        &self,
        be: &B,
        l2: &B::Tensor,
        rec: &mut Rec<'_, '_, B::Tensor>,
    ) -> Result<B::Tensor> {
        let f = self.feat;
        let s = l2.shape().to_vec();
        if s.len() != 4 || s[0] % 2 != 0 || s[2] != f || s[3] != f {
            return Err(Error::shape(
                "fuser",
                format!("input {s:?} must be (2B, C, {f}, {f}): both views stacked"),
            ));
        }
        let (b, c) = (s[0] / 2, s[1]);
        let l = f * f;
        let both = Views::both();
        if rec.on() {
            let t = be.reshape(&be.permute(l2, &[0, 2, 3, 1])?, &[2 * b, l, c])?;
            both.put(be, rec, |v| format!("inter.fuser.in{v}"), &t)?;
        }
        let off = if self.view_aware {
            consts::VIEW_OFFSET
        } else {
            0.0
        };
        let rope_double = (0.0, off);
        // Tokens `(2B, f·f, C)`, view-major like the input.
        let x = if !self.double.is_empty() {
            // Width interleaving `X[b, y, 2x+v] = view v[b, y, x]` straight from NCHW: one copy.
            let v5 = be.reshape(l2, &[2, b, c, f, f])?;
            let input = be.reshape(&be.permute(&v5, &[1, 3, 4, 0, 2])?, &[b, 2 * l, c])?;
            let mut x = input.clone();
            for (i, stage) in self.double.iter().enumerate() {
                if i == 0 && !self.seq0 {
                    // Official quirk: every stage-0 block reads the original input; the last wins.
                    if rec.on() {
                        for (j, blk) in &self.dead0 {
                            let y = blk.forward(be, &input, rope_double)?;
                            rec.put(&format!("inter.fuser.double0.{j}"), &y);
                        }
                    }
                    for (j, blk) in stage {
                        x = blk.forward(be, &input, rope_double)?;
                        if rec.on() {
                            rec.put(&format!("inter.fuser.double0.{j}"), &x);
                        }
                    }
                } else {
                    for (j, blk) in stage {
                        x = blk.forward(be, &x, rope_double)?;
                        if rec.on() {
                            rec.put(&format!("inter.fuser.double{i}.{j}"), &x);
                        }
                    }
                }
            }
            // De-interleave back to view-major: one copy.
            let x5 = be.reshape(&x, &[b, f, f, 2, c])?;
            be.reshape(&be.permute(&x5, &[3, 0, 1, 2, 4])?, &[2 * b, l, c])?
        } else {
            be.reshape(&be.permute(l2, &[0, 2, 3, 1])?, &[2 * b, l, c])?
        };
        let x = if self.single.iter().all(|st| st.is_empty()) {
            x
        } else if off == 0.0 {
            // Both views run the same single blocks with the same RoPE: one batch.
            let mut x = x;
            for (i, stage) in self.single.iter().enumerate() {
                for (j, blk) in stage.iter().enumerate() {
                    x = blk.forward(be, &x, (0.0, 0.0))?;
                    both.put(be, rec, |v| format!("inter.fuser.single{i}.{j}.v{v}"), &x)?;
                }
            }
            x
        } else {
            // View-aware RoPE: view 1's positions are offset, so the views run one by one.
            let mut x0 = be.narrow(&x, 0, 0, b)?;
            let mut x1 = be.narrow(&x, 0, b, b)?;
            drop(x);
            for (i, stage) in self.single.iter().enumerate() {
                for (j, blk) in stage.iter().enumerate() {
                    x0 = blk.forward(be, &x0, (0.0, 0.0))?;
                    x1 = blk.forward(be, &x1, (off, off))?;
                    if rec.on() {
                        rec.put(&format!("inter.fuser.single{i}.{j}.v0"), &x0);
                        rec.put(&format!("inter.fuser.single{i}.{j}.v1"), &x1);
                    }
                }
            }
            be.concat(&[&x0, &x1], 0)?
        };
        both.put(be, rec, |v| format!("inter.fuser.out{v}"), &x)?;
        let t = be.reshape(&x, &[2 * b, f, f, c])?;
        be.permute(&t, &[0, 3, 1, 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stored_inv_freq_within_its_rounding_is_used() {
        let exact = crate::rope::inv_freq(consts::ROPE_BASE, 32);
        assert_eq!(block_inv_freq(None, 32).unwrap(), exact);
        assert_eq!(block_inv_freq(Some(("k", &exact)), 32).unwrap(), exact);
        for round in [
            |v: f32| half::f16::from_f32(v).to_f32(),
            |v: f32| half::bf16::from_f32(v).to_f32(),
        ] {
            let r: Vec<f32> = exact.iter().map(|&v| round(v)).collect();
            assert_ne!(r, exact);
            assert_eq!(
                block_inv_freq(Some(("k", &r)), 32).unwrap(),
                r,
                "stored values used"
            );
        }
        // f32 values off by more than f32 rounding, and f16 values off by a few f16 steps.
        let mut off = exact.clone();
        off[3] *= 1.0 + 1e-4;
        let e = block_inv_freq(Some(("fuser.x.inv_freq", &off)), 32).unwrap_err();
        assert!(e.to_string().contains("fuser.x.inv_freq"), "{e}");
        let f16_off: Vec<f32> = exact
            .iter()
            .map(|&v| half::f16::from_f32(v * 1.01).to_f32())
            .collect();
        assert!(block_inv_freq(Some(("k", &f16_off)), 32).is_err());
        assert!(block_inv_freq(Some(("k", &exact[..4])), 32).is_err());
        let mut nan = exact.clone();
        nan[0] = f32::NAN;
        assert!(block_inv_freq(Some(("k", &nan)), 32).is_err());
    }
}
