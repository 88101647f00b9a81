//! SymSwinFuser (`fuser.*`, MODEL.md §5).

use super::config::{consts, Config, FuserBlockSpec};
use super::schema::{self, SingleAttn};
use super::weights::{HostTensor, Taker};
use super::{up, Lin, Norm, Rec};
use crate::backend::{Act, AttnScale, AttnSpec, Backend, Cols, Rope, TensorLike};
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

/// The RoPE frequencies `1 / 10000^(2i/d)` (f32), as the `attn.rope.inv_freq` buffer holds them.
pub(crate) fn rope_inv_freq(d: usize) -> Vec<f32> {
    crate::rope::inv_freq(consts::ROPE_BASE, d)
}

pub(crate) struct Block<B: Backend> {
    spec: FuserBlockSpec,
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
        let inv_key = format!("{p}.attn.rope.inv_freq");
        if tk.has(&inv_key) {
            let got = tk.get(&inv_key)?;
            let want = rope_inv_freq(spec.head_dim);
            if got
                .data
                .iter()
                .zip(&want)
                .any(|(a, b)| (a - b).abs() > 1e-6 * b.abs())
            {
                return Err(Error::Weights(format!(
                    "{}: `{inv_key}` = {:?} differs from 1/10000^(2i/{}) = {want:?}",
                    tk.file.label(),
                    got.data,
                    spec.head_dim
                )));
            }
        }
        let mask = if spec.shift > 0 {
            let m = shift_mask(spec.grid.0, spec.grid.1, spec.window, spec.shift);
            let key = format!("{p}.attn_mask");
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

    /// `z (B, H·W, C)` tokens on the block's grid.
    fn forward(&self, be: &B, z: &B::Tensor, rope: Rope) -> Result<B::Tensor> {
        let sp = self.spec;
        let (h, w) = sp.grid;
        let (b, l, c) = (z.shape()[0], z.shape()[1], z.shape()[2]);
        if l != h * w {
            return Err(Error::shape(
                "fuser",
                format!("{l} tokens do not form the {h}×{w} grid"),
            ));
        }
        let u = self.norm1.ln(be, z, consts::FUSER_LN_EPS)?;
        let u = be.reshape(&u, &[b, h, w, c])?;
        let t = be.window_partition(&u, sp.window, sp.shift)?;
        let qkv = self.qkv.fwd(be, &t, Act::None, None)?;
        let scale = match &self.logit_scale {
            Some(ls) => AttnScale::Cosine { logit_scale: ls },
            None => AttnScale::Dot(1.0 / (sp.head_dim as f32).sqrt()),
        };
        let spec = AttnSpec {
            heads: sp.heads,
            head_dim: sp.head_dim,
            scale,
            rope: Some(rope),
            mask: self.mask.as_ref(),
        };
        let o = be.attention(
            Cols::new(&qkv, 0, c),
            Cols::new(&qkv, c, c),
            Cols::new(&qkv, 2 * c, c),
            &spec,
        )?;
        let o = be.window_unpartition(&o, b, h, w, sp.window, sp.shift)?;
        let o = be.reshape(&o, &[b, l, c])?;
        // proj is per token (commutes with the window reassembly); the residual is fused.
        let z1 = self.proj.fwd(be, &o, Act::None, Some(z))?;
        let m = self.fc1.fwd(
            be,
            &self.norm2.ln(be, &z1, consts::FUSER_LN_EPS)?,
            Act::Gelu,
            None,
        )?;
        self.fc2.fwd(be, &m, Act::None, Some(&z1))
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

fn rope(offset_even: f32, offset_odd: f32) -> Rope {
    Rope {
        base: consts::ROPE_BASE,
        offset_even,
        offset_odd,
    }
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

    /// Width interleaving: `X[y, 2x] = e0[y, x]`, `X[y, 2x+1] = e1[y, x]`.
    fn interleave(&self, be: &B, e0: &B::Tensor, e1: &B::Tensor) -> Result<B::Tensor> {
        let (b, l, c) = (e0.shape()[0], e0.shape()[1], e0.shape()[2]);
        let f = self.feat;
        let a = be.reshape(e0, &[b, f, f, 1, c])?;
        let d = be.reshape(e1, &[b, f, f, 1, c])?;
        let x = be.concat(&[&a, &d], 3)?;
        be.reshape(&x, &[b, 2 * l, c])
    }

    fn deinterleave(&self, be: &B, x: &B::Tensor) -> Result<(B::Tensor, B::Tensor)> {
        let (b, l2, c) = (x.shape()[0], x.shape()[1], x.shape()[2]);
        let f = self.feat;
        let x5 = be.reshape(x, &[b, f, f, 2, c])?;
        let v0 = be.reshape(&be.narrow(&x5, 3, 0, 1)?, &[b, l2 / 2, c])?;
        let v1 = be.reshape(&be.narrow(&x5, 3, 1, 1)?, &[b, l2 / 2, c])?;
        Ok((v0, v1))
    }

    /// `l2_0, l2_1 (B, C, f, f)` → fused image embeddings `E0, E1 (B, C, f, f)`.
    pub fn forward(
        &self,
        be: &B,
        l2_0: &B::Tensor,
        l2_1: &B::Tensor,
        rec: &mut Rec<'_, '_, B::Tensor>,
    ) -> Result<(B::Tensor, B::Tensor)> {
        let f = self.feat;
        let s = l2_0.shape().to_vec();
        if s.len() != 4 || s[2] != f || s[3] != f || l2_1.shape() != s.as_slice() {
            return Err(Error::shape(
                "fuser",
                format!(
                    "inputs {:?} / {:?} must both be (B, C, {f}, {f})",
                    s,
                    l2_1.shape()
                ),
            ));
        }
        let (b, c) = (s[0], s[1]);
        let tokens = |x: &B::Tensor| -> Result<B::Tensor> {
            let t = be.permute(x, &[0, 2, 3, 1])?;
            be.reshape(&t, &[b, f * f, c])
        };
        let mut x0 = tokens(l2_0)?;
        let mut x1 = tokens(l2_1)?;
        if rec.on() {
            rec.put("inter.fuser.in0", &x0);
            rec.put("inter.fuser.in1", &x1);
        }
        let off = if self.view_aware {
            consts::VIEW_OFFSET
        } else {
            0.0
        };
        let rope_double = rope(0.0, off);
        if !self.double.is_empty() {
            let input = self.interleave(be, &x0, &x1)?;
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
            (x0, x1) = self.deinterleave(be, &x)?;
        }
        for (i, stage) in self.single.iter().enumerate() {
            for (j, blk) in stage.iter().enumerate() {
                x0 = blk.forward(be, &x0, rope(0.0, 0.0))?;
                x1 = blk.forward(be, &x1, rope(off, off))?;
                if rec.on() {
                    rec.put(&format!("inter.fuser.single{i}.{j}.v0"), &x0);
                    rec.put(&format!("inter.fuser.single{i}.{j}.v1"), &x1);
                }
            }
        }
        if rec.on() {
            rec.put("inter.fuser.out0", &x0);
            rec.put("inter.fuser.out1", &x1);
        }
        let embed = |x: &B::Tensor| -> Result<B::Tensor> {
            let t = be.reshape(x, &[b, f, f, c])?;
            be.permute(&t, &[0, 3, 1, 2])
        };
        Ok((embed(&x0)?, embed(&x1)?))
    }
}
