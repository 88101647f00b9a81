//! Hiera trunk (`image_encoder.trunk`, MODEL.md §3).

use super::config::{consts, Config, HieraBlockSpec};
use super::weights::{HostTensor, Taker};
use super::{up, up_w, Lin, Norm, Rec, Views};
use crate::backend::{
    Act, AttnScale, AttnSpec, Backend, BinOp, Cols, ConvSpec, Interp, ParamRole, Qkv, TensorLike,
    WinGrid, WindowAttn, Windows,
};
use crate::error::{Error, Result};

struct Block<B: Backend> {
    spec: HieraBlockSpec,
    norm1: Norm<B>,
    qkv: Lin<B>,
    proj: Lin<B>,
    norm2: Norm<B>,
    fc1: Lin<B>,
    fc2: Lin<B>,
    /// Shortcut projection where the width changes.
    sc_proj: Option<Lin<B>>,
}

pub(crate) struct Trunk<B: Backend> {
    patch_w: B::Tensor,
    patch_b: B::Tensor,
    /// Background (bicubic) + tiled window position embedding, channels-last `(1, g, g, E)`.
    pos: B::Tensor,
    blocks: Vec<Block<B>>,
    stage_ends: Vec<usize>,
}

/// Tiles the window position embedding `(1, E, w, w)` periodically over a `(g, g)` grid.
fn tile_window(win: &HostTensor, g: usize) -> HostTensor {
    let (e, w) = (win.shape[1], win.shape[2]);
    let mut out = vec![0f32; e * g * g];
    for c in 0..e {
        for y in 0..g {
            for x in 0..g {
                out[(c * g + y) * g + x] = win.data[(c * w + y % w) * w + x % w];
            }
        }
    }
    HostTensor::new(vec![1, e, g, g], out)
}

impl<B: Backend> Trunk<B> {
    pub fn load(be: &B, cfg: &Config, tk: &Taker<'_>) -> Result<Self> {
        let p = "image_encoder.trunk";
        let g = cfg.patch_grid();
        // pos = bicubic(pos_embed → g×g) + tile(pos_embed_window), then channels-last.
        let bkg = up(be, tk.get(&format!("{p}.pos_embed"))?)?;
        let bkg = be.resize(&bkg, g, g, Interp::Bicubic)?;
        let win = up(
            be,
            tile_window(&tk.get(&format!("{p}.pos_embed_window"))?, g),
        )?;
        let pos = be.binary(&bkg, &win, BinOp::Add)?;
        let pos = be.permute(&pos, &[0, 2, 3, 1])?;
        let mut blocks = Vec::new();
        for (i, spec) in cfg.hiera_blocks().into_iter().enumerate() {
            let bp = format!("{p}.blocks.{i}");
            blocks.push(Block {
                spec,
                norm1: Norm::load(be, tk, &format!("{bp}.norm1"))?,
                qkv: Lin::load(be, tk, &format!("{bp}.attn.qkv"))?,
                proj: Lin::load(be, tk, &format!("{bp}.attn.proj"))?,
                norm2: Norm::load(be, tk, &format!("{bp}.norm2"))?,
                fc1: Lin::load(be, tk, &format!("{bp}.mlp.layers.0"))?,
                fc2: Lin::load(be, tk, &format!("{bp}.mlp.layers.1"))?,
                sc_proj: if spec.dim != spec.dim_out {
                    Some(Lin::load(be, tk, &format!("{bp}.proj"))?)
                } else {
                    None
                },
            });
        }
        Ok(Trunk {
            patch_w: up_w(
                be,
                tk,
                &format!("{p}.patch_embed.proj.weight"),
                ParamRole::ConvWeight,
            )?,
            patch_b: up(be, tk.get(&format!("{p}.patch_embed.proj.bias"))?)?,
            pos,
            blocks,
            stage_ends: cfg.stage_ends(),
        })
    }

    /// `imgs (V·B, 3, S, S)`, the views `views` stacked along the batch: returns the four stage
    /// outputs, NCHW, in the same batch order.
    pub fn forward(
        &self,
        be: &B,
        imgs: &B::Tensor,
        views: Views,
        rec: &mut Rec<'_, '_, B::Tensor>,
    ) -> Result<Vec<B::Tensor>> {
        let mut outs = self.forward_each(be, vec![(imgs.clone(), views)], rec)?;
        Ok(outs.pop().unwrap_or_default())
    }

    /// [`Trunk::forward`] of several batches, each `(imgs, views)` on its own, stepped block
    /// by block: block `i` runs on every batch before block `i + 1` runs on any. The results
    /// are each batch's own; what the interleaving buys is that consecutive ops share their
    /// shapes and weights, so the backend's freed buffers and caches serve the next batch
    /// (the CPU runs the two views of a pair one after the other this way). Each batch's
    /// images are dropped once embedded.
    pub fn forward_each(
        &self,
        be: &B,
        batches: Vec<(B::Tensor, Views)>,
        rec: &mut Rec<'_, '_, B::Tensor>,
    ) -> Result<Vec<Vec<B::Tensor>>> {
        let patch = ConvSpec::new(&self.patch_w, Some(&self.patch_b), 4, 3);
        let all_views: Vec<Views> = batches.iter().map(|(_, v)| *v).collect();
        let mut xs = Vec::with_capacity(batches.len());
        for (imgs, views) in batches {
            let x = be.conv2d(&imgs, &patch, None)?;
            drop(imgs);
            let x = be.permute(&x, &[0, 2, 3, 1])?;
            views.put(be, rec, |v| format!("inter.trunk{v}.patch_embed"), &x)?;
            if views.first == 0 {
                rec.put("inter.trunk.pos_embed_full", &self.pos);
            }
            if x.shape()[1..] != self.pos.shape()[1..] {
                return Err(Error::shape(
                    "hiera",
                    format!(
                        "patch grid {:?} does not match the position embedding {:?}",
                        x.shape(),
                        self.pos.shape()
                    ),
                ));
            }
            xs.push(be.binary(&x, &self.pos, BinOp::Add)?);
        }
        let mut outs: Vec<Vec<B::Tensor>> =
            all_views.iter().map(|_| Vec::with_capacity(4)).collect();
        for (i, blk) in self.blocks.iter().enumerate() {
            for ((x, views), out) in xs.iter_mut().zip(&all_views).zip(&mut outs) {
                *x = blk.forward(be, x)?;
                views.put(be, rec, |v| format!("inter.trunk{v}.block{i}"), x)?;
                if self.stage_ends.contains(&i) {
                    let s = be.permute(x, &[0, 3, 1, 2])?;
                    let k = out.len();
                    views.put(be, rec, |v| format!("inter.trunk{v}.stage{k}"), &s)?;
                    out.push(s);
                }
            }
        }
        Ok(outs)
    }
}

impl<B: Backend> Block<B> {
    /// `x (B, H, W, dim)` channels-last → `(B, H', W', dim_out)`.
    fn forward(&self, be: &B, x: &B::Tensor) -> Result<B::Tensor> {
        let sp = self.spec;
        let (b, h, w) = (x.shape()[0], x.shape()[1], x.shape()[2]);
        let ws = sp.window;
        let padded = ws > 0 && (h % ws != 0 || w % ws != 0);
        let on_grid = ws > 0 && !(sp.q_pool && (padded || !ws.is_multiple_of(2)));
        // norm1(x) is materialised where it has two readers (the shortcut projection and qkv)
        // or is window-partitioned (SAM2 pads with zeros after norm1); elsewhere qkv takes
        // norm1 as `layer_norm_linear` (the GEMM's LN prologue where the backend fuses it).
        let u = if self.sc_proj.is_some() || (ws > 0 && !on_grid) {
            Some(self.norm1.ln(be, x, consts::HIERA_LN_EPS)?)
        } else {
            None
        };
        // Shortcut: projection of the normalised input, max-pooled (width changes only at q-pool).
        let sc = match (&self.sc_proj, &u) {
            (Some(p), Some(u)) => {
                let s = p.fwd(be, u, Act::None, None)?;
                if sp.q_pool {
                    be.maxpool2x2(&s)?
                } else {
                    s
                }
            }
            _ => x.clone(),
        };
        let d_out = sp.dim_out;
        let hd = d_out / sp.heads;
        let spec = AttnSpec {
            reduced: true,
            heads: sp.heads,
            head_dim: hd,
            scale: AttnScale::Dot(1.0 / (hd as f32).sqrt()),
            rope: None,
            mask: None,
        };
        let (h2, w2) = (sc.shape()[1], sc.shape()[2]);
        let o = if on_grid {
            // Windowed attention straight on the grid: qkv is per token, so it commutes with
            // the partition; a padded token (zero after the norm, SAM2 pads after norm1) has
            // q/k/v = the qkv bias, which the kernel reads for it. At q-pool blocks the windows
            // tile the grid exactly (even window, no padding), so pooling inside each window is
            // the 2×2 pool of the grid, which the kernel does in its q loads: q sits on the
            // pooled grid with half the window.
            let qkv = self.qkv_of(be, x, u.as_ref())?;
            let kv = WinGrid { h, w, ws };
            let q = if sp.q_pool { kv.pooled() } else { kv };
            let win = WindowAttn {
                batch: b,
                q,
                kv,
                shift: 0,
                q_pool: sp.q_pool,
                pad: if padded { self.qkv.b.as_ref() } else { None },
            };
            be.window_attention(Qkv::packed(&qkv, d_out), &spec, &win)?
        } else {
            // Global attention, or a q-pool block whose windows are padded (pooling then mixes
            // padded tokens): the explicit partition → attention → reassembly.
            let (qkv, wh, ww) = if ws > 0 {
                let u = u.as_ref().ok_or_else(|| {
                    Error::shape("hiera block", "norm1 not materialised for the partition")
                })?;
                let t = be.window_partition(u, ws, 0)?;
                (self.qkv.fwd(be, &t, Act::None, None)?, ws, ws)
            } else {
                // Global attention: the tokens in raster order (a view of the grid).
                let t = be.reshape(x, &[b, h * w, sp.dim])?;
                let tu = u
                    .as_ref()
                    .map(|u| be.reshape(u, &[b, h * w, sp.dim]))
                    .transpose()?;
                (self.qkv_of(be, &t, tu.as_ref())?, h, w)
            };
            let g = qkv.shape()[0];
            let pooled;
            let q = if sp.q_pool {
                let q = be.narrow(&qkv, 2, 0, d_out)?;
                let q = be.reshape(&q, &[g, wh, ww, d_out])?;
                let q = be.maxpool2x2(&q)?;
                pooled = be.reshape(&q, &[g, (wh / 2) * (ww / 2), d_out])?;
                Cols::new(&pooled, 0, d_out)
            } else {
                Cols::new(&qkv, 0, d_out)
            };
            let o = be.attention(
                Qkv::new(
                    q,
                    Cols::new(&qkv, d_out, d_out),
                    Cols::new(&qkv, 2 * d_out, d_out),
                ),
                &spec,
            )?;
            if ws > 0 {
                let ws = if sp.q_pool { ws / 2 } else { ws };
                let grid = WinGrid { h: h2, w: w2, ws };
                let win = Windows {
                    batch: b,
                    grid,
                    shift: 0,
                };
                be.window_unpartition(&o, win)?
            } else {
                be.reshape(&o, &[b, h2, w2, d_out])?
            }
        };
        // proj is per token, so it commutes with the window reassembly; fuse the residual.
        let x = self.proj.fwd(be, &o, Act::None, Some(&sc))?;
        super::mlp(
            be,
            &x,
            Some((&self.norm2, consts::HIERA_LN_EPS)),
            (&self.fc1, Act::Gelu, &self.fc2),
            Some(&x),
        )
    }

    /// qkv of the tokens `x`: on `u` = norm1(x) where it is materialised, else as
    /// `layer_norm_linear` with norm1.
    fn qkv_of(&self, be: &B, x: &B::Tensor, u: Option<&B::Tensor>) -> Result<B::Tensor> {
        match u {
            Some(u) => self.qkv.fwd(be, u, Act::None, None),
            None => self
                .qkv
                .fwd_ln(be, x, &self.norm1, consts::HIERA_LN_EPS, Act::None, None),
        }
    }
}
