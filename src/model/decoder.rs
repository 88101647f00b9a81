//! Learnable prompts, dense PE, TwoWayTransformer and MaskDecoderHQ (MODEL.md §6–§8).

use super::config::{consts, Config};
use super::schema::PE_MATRIX;
use super::weights::{HostTensor, Taker};
use super::{up, up_host, Conv, Lin, Norm, Output, Rec};
use crate::backend::{
    Act, AttnScale, AttnSpec, Backend, BinOp, Cols, MaskSelect, ParamRole, Qkv, SelectOpts,
    TensorLike,
};
use crate::error::{Error, Result};

/// The dense positional encoding `(1, d, f, f)` from the gaussian matrix `G (2, d/2)`, with the
/// reference's f32 arithmetic for the coordinates and the projection (MODEL.md §6).
pub(crate) fn dense_pe(g: &HostTensor, f: usize) -> HostTensor {
    let half = g.shape[1];
    let two_pi = (2.0 * std::f64::consts::PI) as f32;
    let mut out = vec![0f32; 2 * half * f * f];
    for y in 0..f {
        for x in 0..f {
            let u = 2.0 * ((x as f32 + 0.5) / f as f32) - 1.0;
            let v = 2.0 * ((y as f32 + 0.5) / f as f32) - 1.0;
            for j in 0..half {
                let phi = (u * g.data[j] + v * g.data[half + j]) * two_pi;
                out[(j * f + y) * f + x] = (phi as f64).sin() as f32;
                out[((half + j) * f + y) * f + x] = (phi as f64).cos() as f32;
            }
        }
    }
    HostTensor::new(vec![1, 2 * half, f, f], out)
}

/// `Attention` of the TwoWayTransformer (q/k/v projections to `inner`, 8 heads, out_proj).
struct AttnMod<B: Backend> {
    q: Lin<B>,
    k: Lin<B>,
    v: Lin<B>,
    out: Lin<B>,
    inner: usize,
}

/// Multi-head attention of projected q/k/v column ranges, then `out_proj` (+ residual).
fn attend<B: Backend>(
    be: &B,
    q: Cols<'_, B::Tensor>,
    k: Cols<'_, B::Tensor>,
    v: Cols<'_, B::Tensor>,
    inner: usize,
    out: &Lin<B>,
    res: Option<&B::Tensor>,
) -> Result<B::Tensor> {
    let heads = consts::TWOWAY_HEADS;
    let hd = inner / heads;
    let spec = AttnSpec {
        reduced: false,
        heads,
        head_dim: hd,
        scale: AttnScale::Dot(1.0 / (hd as f32).sqrt()),
        rope: None,
        mask: None,
    };
    let o = be.attention(Qkv::new(q, k, v), &spec)?;
    out.fwd(be, &o, Act::None, res)
}

impl<B: Backend> AttnMod<B> {
    fn load(be: &B, tk: &Taker<'_>, p: &str, inner: usize) -> Result<Self> {
        Ok(AttnMod {
            q: Lin::load(be, tk, &format!("{p}.q_proj"))?,
            k: Lin::load(be, tk, &format!("{p}.k_proj"))?,
            v: Lin::load(be, tk, &format!("{p}.v_proj"))?,
            out: Lin::load(be, tk, &format!("{p}.out_proj"))?,
            inner,
        })
    }

    fn fwd(
        &self,
        be: &B,
        q: &B::Tensor,
        k: &B::Tensor,
        v: &B::Tensor,
        res: Option<&B::Tensor>,
    ) -> Result<B::Tensor> {
        let qp = self.q.fwd(be, q, Act::None, None)?;
        let kp = self.k.fwd(be, k, Act::None, None)?;
        let vp = self.v.fwd(be, v, Act::None, None)?;
        let n = self.inner;
        attend(
            be,
            Cols::new(&qp, 0, n),
            Cols::new(&kp, 0, n),
            Cols::new(&vp, 0, n),
            n,
            &self.out,
            res,
        )
    }
}

/// The TwoWayTransformer's token self-attention with the projections that read one input
/// fused at load into one linear over their stacked rows: `[q; k; v]` when q, k and v read the
/// same tensor (the first layer, without PE), else `[q; k]` (both read `tokens + PE`) and v.
/// The attention reads the column ranges of the fused output (same values, fewer launches).
struct SelfAttn<B: Backend> {
    /// `[q; k; v]` (no `v`) or `[q; k]`.
    fused: Lin<B>,
    v: Option<Lin<B>>,
    out: Lin<B>,
    inner: usize,
}

/// Output rows of each linear, their common input width K, the weights and the biases
/// concatenated in order.
type Gathered = (Vec<usize>, usize, Vec<f32>, Vec<f32>);

/// The weights and biases of the linears `names` (full key prefixes), which must share their
/// input width.
fn gather_lins(tk: &Taker<'_>, names: &[String]) -> Result<Gathered> {
    let (mut w, mut b, mut rows) = (Vec::new(), Vec::new(), Vec::new());
    let mut cols = None;
    for n in names {
        let wt = tk.get(&format!("{n}.weight"))?;
        let bt = tk.get(&format!("{n}.bias"))?;
        let k = wt.shape.get(1).copied();
        if wt.shape.len() != 2 || (cols.is_some() && cols != k) || bt.shape != [wt.shape[0]] {
            return Err(Error::Weights(format!(
                "{n}: weight {:?} / bias {:?} cannot be stacked with {names:?}",
                wt.shape, bt.shape
            )));
        }
        cols = k;
        rows.push(wt.shape[0]);
        w.extend(wt.data);
        b.extend(bt.data);
    }
    Ok((rows, cols.unwrap_or(0), w, b))
}

/// One linear from the rows of the linears `names` (full key prefixes) stacked in that order.
fn stacked_lin<B: Backend>(be: &B, tk: &Taker<'_>, names: &[String]) -> Result<Lin<B>> {
    let (rows, k, w, b) = gather_lins(tk, names)?;
    let rows: usize = rows.iter().sum();
    Ok(Lin {
        w: up_host(
            be,
            tk,
            &names.join(", "),
            HostTensor::new(vec![rows, k], w),
            ParamRole::LinearWeight,
        )?,
        b: Some(up(be, HostTensor::new(vec![rows], b))?),
    })
}

/// The linears `names` (equal shapes) as one grouped linear: weight `(G, N, K)`, bias `(G, N)`.
fn grouped_lin<B: Backend>(be: &B, tk: &Taker<'_>, names: &[String]) -> Result<Lin<B>> {
    let (rows, k, w, b) = gather_lins(tk, names)?;
    let n = rows[0];
    if rows.iter().any(|&r| r != n) {
        return Err(Error::Weights(format!(
            "{names:?}: output widths {rows:?} differ, so they cannot run as one grouped linear"
        )));
    }
    let g = rows.len();
    Ok(Lin {
        w: up_host(
            be,
            tk,
            &names.join(", "),
            HostTensor::new(vec![g, n, k], w),
            ParamRole::LinearWeight,
        )?,
        b: Some(up(be, HostTensor::new(vec![g, n], b))?),
    })
}

impl<B: Backend> SelfAttn<B> {
    fn load(be: &B, tk: &Taker<'_>, p: &str, inner: usize, v_apart: bool) -> Result<Self> {
        let (fused, v) = if v_apart {
            (
                stacked_lin(be, tk, &[format!("{p}.q_proj"), format!("{p}.k_proj")])?,
                Some(Lin::load(be, tk, &format!("{p}.v_proj"))?),
            )
        } else {
            (
                stacked_lin(
                    be,
                    tk,
                    &["q_proj", "k_proj", "v_proj"].map(|n| format!("{p}.{n}")),
                )?,
                None,
            )
        };
        Ok(SelfAttn {
            fused,
            v,
            out: Lin::load(be, tk, &format!("{p}.out_proj"))?,
            inner,
        })
    }

    /// q and k projected from `qk`; v from `v` (`None`: from `qk` too, the `[q; k; v]` form).
    fn fwd(
        &self,
        be: &B,
        qk: &B::Tensor,
        v: Option<&B::Tensor>,
        res: Option<&B::Tensor>,
    ) -> Result<B::Tensor> {
        let n = self.inner;
        let f = self.fused.fwd(be, qk, Act::None, None)?;
        match (&self.v, v) {
            (None, None) => attend(
                be,
                Cols::new(&f, 0, n),
                Cols::new(&f, n, n),
                Cols::new(&f, 2 * n, n),
                n,
                &self.out,
                res,
            ),
            (Some(lv), Some(v)) => {
                let vp = lv.fwd(be, v, Act::None, None)?;
                attend(
                    be,
                    Cols::new(&f, 0, n),
                    Cols::new(&f, n, n),
                    Cols::new(&vp, 0, n),
                    n,
                    &self.out,
                    res,
                )
            }
            _ => Err(Error::shape(
                "decoder",
                "self-attention called with another input split than it was loaded for",
            )),
        }
    }
}

/// A TwoWayTransformer block. Its two cross-attentions both project `keys + PE`
/// (token→image as keys, image→token as queries): those two projections run as one linear over
/// their stacked rows (`kk_proj = [t2i.k_proj; i2t.q_proj]`), each attention reading its
/// column range.
struct Layer<B: Backend> {
    self_attn: SelfAttn<B>,
    norm1: Norm<B>,
    kk_proj: Lin<B>,
    t2i_q: Lin<B>,
    t2i_v: Lin<B>,
    t2i_out: Lin<B>,
    norm2: Norm<B>,
    mlp0: Lin<B>,
    mlp1: Lin<B>,
    norm3: Norm<B>,
    norm4: Norm<B>,
    i2t_k: Lin<B>,
    i2t_v: Lin<B>,
    i2t_out: Lin<B>,
    /// The cross-attention width (`d / TWOWAY_DOWNSAMPLE`).
    ci: usize,
    skip_first_layer_pe: bool,
}

/// A 3-layer MLP with ReLU between layers.
struct Mlp3<B: Backend> {
    l: [Lin<B>; 3],
}

impl<B: Backend> Mlp3<B> {
    fn load(be: &B, tk: &Taker<'_>, p: &str) -> Result<Self> {
        Ok(Mlp3 {
            l: [
                Lin::load(be, tk, &format!("{p}.layers.0"))?,
                Lin::load(be, tk, &format!("{p}.layers.1"))?,
                Lin::load(be, tk, &format!("{p}.layers.2"))?,
            ],
        })
    }
    /// The 3-layer MLPs `prefixes` (equal shapes) as one grouped MLP: `(G, M, in) → (G, M, out)`,
    /// MLP `g` on slice `g` (three launches for all of them).
    fn load_grouped(be: &B, tk: &Taker<'_>, prefixes: &[String]) -> Result<Self> {
        let layer = |i: usize| {
            let names: Vec<String> = prefixes.iter().map(|p| format!("{p}.layers.{i}")).collect();
            grouped_lin(be, tk, &names)
        };
        Ok(Mlp3 {
            l: [layer(0)?, layer(1)?, layer(2)?],
        })
    }
    fn fwd(&self, be: &B, x: &B::Tensor) -> Result<B::Tensor> {
        self.fwd_then(be, x, Act::None)
    }
    /// [`Mlp3::fwd`] with `last` fused into the output layer (the heads' sigmoid).
    fn fwd_then(&self, be: &B, x: &B::Tensor, last: Act) -> Result<B::Tensor> {
        let h = self.l[0].fwd(be, x, Act::Relu, None)?;
        let h = self.l[1].fwd(be, &h, Act::Relu, None)?;
        self.l[2].fwd(be, &h, last, None)
    }
}

pub(crate) struct Decoder<B: Backend> {
    /// `[obj, iou, mask×4, hf, bbox, sparse_lemb]`, `(1, 9, d)`.
    tokens0: B::Tensor,
    dense_lemb: B::Tensor,
    /// Dense PE, NCHW `(1, d, f, f)` and as tokens `(1, f·f, d)`.
    dense_pe: B::Tensor,
    pe_tokens: B::Tensor,
    layers: Vec<Layer<B>>,
    final_attn: AttnMod<B>,
    norm_final: Norm<B>,
    up0: Conv<B>,
    up_ln: Norm<B>,
    up3: Conv<B>,
    mf0: Conv<B>,
    mf_ln: Norm<B>,
    mf3: Conv<B>,
    /// The four hypernetwork MLPs and `hf_mlp` (tokens 2..=6) as one grouped MLP.
    hyper_hf: Mlp3<B>,
    iou_head: Mlp3<B>,
    bbox_head: Mlp3<B>,
    /// Object-score head (its output is unused by the official wrapper; exposed as a score).
    obj_head: Option<Mlp3<B>>,
    /// `(1, 4, 1)` ones, to sum a one-hot selection (intermediates only).
    ones4: B::Tensor,
}

impl<B: Backend> Decoder<B> {
    pub fn load(be: &B, cfg: &Config, tk: &Taker<'_>) -> Result<Self> {
        let d = cfg.d_model;
        let f = cfg.feat_size();
        let md = "sam_mask_decoder";
        let mut tok = Vec::with_capacity(9 * d);
        for name in [
            "obj_score_token",
            "iou_token",
            "mask_tokens",
            "hf_token",
            "bbox_token",
        ] {
            tok.extend(tk.get(&format!("{md}.{name}.weight"))?.data);
        }
        tok.extend(tk.get("sparse_lemb.weight")?.data);
        let ntok = tok.len() / d;
        let tokens0 = be.upload(&[1, ntok, d], &tok)?;
        let pe = dense_pe(&tk.get(PE_MATRIX)?, f);
        let dense_pe_t = up(be, pe)?;
        let pe_tokens = be.reshape(&be.permute(&dense_pe_t, &[0, 2, 3, 1])?, &[1, f * f, d])?;
        let ci = d / consts::TWOWAY_DOWNSAMPLE;
        let mut layers = Vec::new();
        for l in 0..consts::TWOWAY_DEPTH {
            let p = format!("{md}.transformer.layers.{l}");
            let (t2i, i2t) = (
                format!("{p}.cross_attn_token_to_image"),
                format!("{p}.cross_attn_image_to_token"),
            );
            let lin = |m: &str, n: &str| Lin::load(be, tk, &format!("{m}.{n}"));
            layers.push(Layer {
                // The first layer has no PE on its queries: q, k, v all read the tokens.
                self_attn: SelfAttn::load(be, tk, &format!("{p}.self_attn"), d, l != 0)?,
                norm1: Norm::load(be, tk, &format!("{p}.norm1"))?,
                kk_proj: stacked_lin(be, tk, &[format!("{t2i}.k_proj"), format!("{i2t}.q_proj")])?,
                t2i_q: lin(&t2i, "q_proj")?,
                t2i_v: lin(&t2i, "v_proj")?,
                t2i_out: lin(&t2i, "out_proj")?,
                norm2: Norm::load(be, tk, &format!("{p}.norm2"))?,
                mlp0: Lin::load(be, tk, &format!("{p}.mlp.layers.0"))?,
                mlp1: Lin::load(be, tk, &format!("{p}.mlp.layers.1"))?,
                norm3: Norm::load(be, tk, &format!("{p}.norm3"))?,
                norm4: Norm::load(be, tk, &format!("{p}.norm4"))?,
                i2t_k: lin(&i2t, "k_proj")?,
                i2t_v: lin(&i2t, "v_proj")?,
                i2t_out: lin(&i2t, "out_proj")?,
                ci,
                skip_first_layer_pe: l == 0,
            });
        }
        let obj_p = format!("{md}.pred_obj_score_head");
        let obj_all = (0..3).all(|i| {
            tk.has(&format!("{obj_p}.layers.{i}.weight"))
                && tk.has(&format!("{obj_p}.layers.{i}.bias"))
        });
        Ok(Decoder {
            tokens0,
            dense_lemb: up(be, tk.get("dense_lemb")?)?,
            dense_pe: dense_pe_t,
            pe_tokens,
            layers,
            final_attn: AttnMod::load(
                be,
                tk,
                &format!("{md}.transformer.final_attn_token_to_image"),
                ci,
            )?,
            norm_final: Norm::load(be, tk, &format!("{md}.transformer.norm_final_attn"))?,
            up0: Conv::load_t(be, tk, &format!("{md}.output_upscaling.0"))?,
            up_ln: Norm::load(be, tk, &format!("{md}.output_upscaling.1"))?,
            up3: Conv::load_t(be, tk, &format!("{md}.output_upscaling.3"))?,
            mf0: Conv::load(be, tk, &format!("{md}.embedding_maskfeature.0"))?,
            mf_ln: Norm::load(be, tk, &format!("{md}.embedding_maskfeature.1"))?,
            mf3: Conv::load(be, tk, &format!("{md}.embedding_maskfeature.3"))?,
            hyper_hf: Mlp3::load_grouped(
                be,
                tk,
                &(0..consts::NUM_MASK_TOKENS)
                    .map(|i| format!("{md}.output_hypernetworks_mlps.{i}"))
                    .chain([format!("{md}.hf_mlp")])
                    .collect::<Vec<_>>(),
            )?,
            iou_head: Mlp3::load(be, tk, &format!("{md}.iou_prediction_head"))?,
            bbox_head: Mlp3::load(be, tk, &format!("{md}.bbox_prediction_head"))?,
            obj_head: if obj_all {
                Some(Mlp3::load(be, tk, &obj_p)?)
            } else {
                None
            },
            ones4: be.upload(&[1, 4, 1], &[1.0; 4])?,
        })
    }

    /// Token `i` of `hs (N, 9, d)` as `(N, 1, d)`.
    fn token(be: &B, hs: &B::Tensor, i: usize) -> Result<B::Tensor> {
        be.narrow(hs, 1, i, 1)
    }

    /// `one_hot(idx)[k] = relu(1 − (idx − k))·relu(1 + (idx − k))` for integer-valued `idx (N,)`
    /// → `(N, 4)`; used only to record the selected IoU.
    fn one_hot4(be: &B, idx: &B::Tensor) -> Result<B::Tensor> {
        let n = idx.shape()[0];
        let mut cols = Vec::with_capacity(4);
        for k in 0..4 {
            let a = be.unary(&be.affine(idx, -1.0, 1.0 + k as f32)?, Act::Relu)?;
            let b = be.unary(&be.affine(idx, 1.0, 1.0 - k as f32)?, Act::Relu)?;
            cols.push(be.reshape(&be.binary(&a, &b, BinOp::Mul)?, &[n, 1])?);
        }
        let refs: Vec<&B::Tensor> = cols.iter().collect();
        be.concat(&refs, 1)
    }

    /// Runs both views as one batch of `2B` samples `[view 0 …, view 1 …]`: the image
    /// embeddings `e (2B, d, f, f)` and the high-resolution features `feat_s0`, `feat_s1` in
    /// that batch order.
    pub fn forward(
        &self,
        be: &B,
        cfg: &Config,
        e: &B::Tensor,
        fs0: &B::Tensor,
        fs1: &B::Tensor,
        rec: &mut Rec<'_, '_, B::Tensor>,
    ) -> Result<Output<B>> {
        if e.shape().len() != 4 || e.shape()[0] % 2 != 0 {
            return Err(Error::shape(
                "decoder",
                format!(
                    "image embeddings {:?} must be (2B, d, f, f): both views stacked",
                    e.shape()
                ),
            ));
        }
        let (n, d, fh, fw) = (e.shape()[0], e.shape()[1], e.shape()[2], e.shape()[3]);
        let bsz = n / 2;
        let src = be.binary(e, &self.dense_lemb, BinOp::Add)?;
        let reps: Vec<&B::Tensor> = vec![&self.tokens0; n];
        let tokens = be.concat(&reps, 0)?;
        if rec.on() {
            rec.put("inter.dense_pe", &self.dense_pe);
            rec.put("inter.dec.transformer_in_src", &src);
            rec.put("inter.dec.transformer_in_tokens", &tokens);
        }
        // TwoWayTransformer.
        let keys0 = be.reshape(&be.permute(&src, &[0, 2, 3, 1])?, &[n, fh * fw, d])?;
        let (mut q, mut k) = (tokens.clone(), keys0);
        let kpe = &self.pe_tokens;
        let lin = |l: &Lin<B>, x: &B::Tensor| l.fwd(be, x, Act::None, None);
        // `queries + query_pe` of the last step: q is unchanged between a block's image→token
        // attention and the next self-attention (or the final attention), so it is added once.
        let mut q_pe: Option<B::Tensor> = None;
        for layer in &self.layers {
            let ci = layer.ci;
            q = if layer.skip_first_layer_pe {
                layer.self_attn.fwd(be, &q, None, None)?
            } else {
                let qq = match q_pe.take() {
                    Some(t) => t,
                    None => be.binary(&q, &tokens, BinOp::Add)?,
                };
                layer.self_attn.fwd(be, &qq, Some(&q), Some(&q))?
            };
            q = layer.norm1.ln(be, &q, consts::TWOWAY_LN_EPS)?;
            let qq = be.binary(&q, &tokens, BinOp::Add)?;
            let kk = be.binary(&k, kpe, BinOp::Add)?;
            // [t2i keys | i2t queries], both from keys + PE.
            let kkp = lin(&layer.kk_proj, &kk)?;
            drop(kk);
            let (tq, tv) = (lin(&layer.t2i_q, &qq)?, lin(&layer.t2i_v, &k)?);
            let t2i = attend(
                be,
                Cols::new(&tq, 0, ci),
                Cols::new(&kkp, 0, ci),
                Cols::new(&tv, 0, ci),
                ci,
                &layer.t2i_out,
                Some(&q),
            )?;
            q = layer.norm2.ln(be, &t2i, consts::TWOWAY_LN_EPS)?;
            let m = super::mlp(
                be,
                &q,
                None,
                (&layer.mlp0, Act::Relu, &layer.mlp1),
                Some(&q),
            )?;
            q = layer.norm3.ln(be, &m, consts::TWOWAY_LN_EPS)?;
            let qq = be.binary(&q, &tokens, BinOp::Add)?;
            let (ik, iv) = (lin(&layer.i2t_k, &qq)?, lin(&layer.i2t_v, &q)?);
            let i2t = attend(
                be,
                Cols::new(&kkp, ci, ci),
                Cols::new(&ik, 0, ci),
                Cols::new(&iv, 0, ci),
                ci,
                &layer.i2t_out,
                Some(&k),
            )?;
            k = layer.norm4.ln(be, &i2t, consts::TWOWAY_LN_EPS)?;
            q_pe = Some(qq);
        }
        let qq = match q_pe {
            Some(t) => t,
            None => be.binary(&q, &tokens, BinOp::Add)?,
        };
        let kk = be.binary(&k, kpe, BinOp::Add)?;
        let hs = self.norm_final.ln(
            be,
            &self.final_attn.fwd(be, &qq, &kk, &k, Some(&q))?,
            consts::TWOWAY_LN_EPS,
        )?;
        if rec.on() {
            rec.put("inter.dec.hs", &hs);
            rec.put("inter.dec.src", &k);
            rec.put(
                "inter.dec.mask_tokens_out",
                &be.narrow(&hs, 1, 2, consts::NUM_MASK_TOKENS + 1)?,
            );
        }
        // Mask features.
        let s = be.permute(&be.reshape(&k, &[n, fh, fw, d])?, &[0, 3, 1, 2])?;
        // upscale(x) + feat_s1 / feat_s0: the sums in the transposed convs' epilogue (their shape
        // rule checks that the features match the upscaled grid).
        let (u0, u3) = (&self.up0, &self.up3);
        let a = be.conv_transpose2x2(&s, &u0.w, Some(&u0.b), Some(fs1))?;
        let a = self.up_ln.ln2d(be, &a, consts::LN2D_EPS, Act::Gelu)?;
        let u = be.conv_transpose2x2(&a, &u3.w, Some(&u3.b), Some(fs0))?;
        let u = be.unary(&u, Act::Gelu)?;
        let uhq = be.conv2d(&u, &self.mf0.spec(1, 1), None)?;
        let uhq = self.mf_ln.ln2d(be, &uhq, consts::LN2D_EPS, Act::Gelu)?;
        let uhq = be.conv2d(&uhq, &self.mf3.spec(1, 1), None)?;
        if rec.on() {
            rec.put("inter.dec.upscaled", &u);
            rec.put("inter.dec.upscaled_hq", &uhq);
        }
        // Hypernetworks and mask products.
        let (cu, mh, mw) = (u.shape()[1], u.shape()[2], u.shape()[3]);
        let hw = mh * mw;
        // Tokens 2..=5 through hypernetwork MLP i, token 6 through hf_mlp (MODEL.md §8): one
        // grouped MLP over the token-major slice `(5, N, d)`.
        let nm = consts::NUM_MASK_TOKENS;
        let toks = be.permute(&be.narrow(&hs, 1, 2, nm + 1)?, &[1, 0, 2])?;
        let h = be.permute(&self.hyper_hf.fwd(be, &toks)?, &[1, 0, 2])?;
        let hyper = be.narrow(&h, 1, 0, nm)?;
        let h_hq = be.narrow(&h, 1, nm, 1)?;
        let masks_sam = be.matmul(&hyper, &be.reshape(&u, &[n, cu, hw])?, false, 1.0)?;
        let m_hq = be.matmul(&h_hq, &be.reshape(&uhq, &[n, cu, hw])?, false, 1.0)?;
        if rec.on() {
            let all = be.concat(&[&masks_sam, &m_hq], 1)?;
            rec.put(
                "inter.dec.masks_all",
                &be.reshape(&all, &[n, consts::NUM_MASK_TOKENS + 1, mh, mw])?,
            );
        }
        // Heads.
        let iou = self
            .iou_head
            .fwd_then(be, &Self::token(be, &hs, 1)?, Act::Sigmoid)?;
        let iou = be.reshape(&iou, &[n, consts::NUM_MASK_TOKENS])?;
        let bbox_tok = 3 + consts::NUM_MASK_TOKENS;
        let bbox = self
            .bbox_head
            .fwd_then(be, &Self::token(be, &hs, bbox_tok)?, Act::Sigmoid)?;
        let bbox = be.reshape(&bbox, &[n, 4])?;
        let opts = SelectOpts::new(
            consts::STABILITY_DELTA,
            consts::STABILITY_THRESH,
            cfg.mask_select,
        );
        let sel = be.select_masks(&masks_sam, &iou, opts)?;
        let m = be.binary(&be.reshape(&m_hq, &[n, hw])?, &sel.selected, BinOp::Add)?;
        // Object-score logits (the official wrapper discards them; exposed as a score).
        let obj = match &self.obj_head {
            Some(h) => Some(h.fwd(be, &Self::token(be, &hs, 0)?)?),
            None => None,
        };
        if rec.on() {
            rec.put("inter.dec.iou_pred", &iou);
            rec.put("inter.dec.bbox_sigmoid", &bbox);
            if let Some(o) = &obj {
                rec.put("inter.dec.obj_score_logits", &be.reshape(o, &[n, 1])?);
            }
            rec.put(
                "inter.dec.stability_token0",
                &be.reshape(&sel.stability, &[n, 1])?,
            );
            // is_stable = (stability ≥ thresh) = (official selection picks token 0).
            let official_idx = if cfg.mask_select == MaskSelect::Official {
                sel.index.clone()
            } else {
                let official = SelectOpts {
                    mode: MaskSelect::Official,
                    ..opts
                };
                be.select_masks(&masks_sam, &iou, official)?.index
            };
            let stable = be.unary(&be.affine(&official_idx, -1.0, 1.0)?, Act::Relu)?;
            rec.put("inter.dec.is_stable", &be.reshape(&stable, &[n, 1])?);
            // The fallback candidate 1 + argmax(iou[1..4]), whatever the stability.
            let never_stable = SelectOpts {
                thresh: f32::INFINITY,
                mode: MaskSelect::Official,
                ..opts
            };
            let fb = be.select_masks(&masks_sam, &iou, never_stable)?;
            rec.put("inter.dec.best_multimask_index", &fb.index);
            rec.put("inter.dec.selected_index", &sel.index);
            let oh = Self::one_hot4(be, &sel.index)?;
            let picked = be.reshape(&be.binary(&iou, &oh, BinOp::Mul)?, &[n, 1, 4])?;
            let iou_sel = be.matmul(&picked, &self.ones4, false, 1.0)?;
            rec.put("inter.dec.iou_selected", &be.reshape(&iou_sel, &[n, 1])?);
            rec.put(
                "inter.dec.masks_sam_selected",
                &be.reshape(&sel.selected, &[n, 1, mh, mw])?,
            );
            rec.put("inter.dec.masks_out", &be.reshape(&m, &[n, 1, mh, mw])?);
        }
        // Outputs: masks (B, 2, h, w) = [view 0, view 1]; boxes scaled by the input size.
        let masks = be.permute(&be.reshape(&m, &[2, bsz, mh, mw])?, &[1, 0, 2, 3])?;
        let size = cfg.image_size as f32;
        let boxes = be.affine(&bbox, size, 0.0)?;
        // Scores per (pair, view): `[view0 block, view1 block]` → `(B, 2, ..)`.
        let per_view = |t: &B::Tensor, k: usize| -> Result<B::Tensor> {
            let t = be.reshape(t, &[2, bsz, k])?;
            be.reshape(&be.permute(&t, &[1, 0, 2])?, &[bsz, 2, k])
        };
        let iou_pv = per_view(&iou, consts::NUM_MASK_TOKENS)?;
        let stability = be.reshape(&per_view(&sel.stability, 1)?, &[bsz, 2])?;
        let mask_index = be.reshape(&per_view(&sel.index, 1)?, &[bsz, 2])?;
        let obj_score = match &obj {
            Some(o) => Some(be.reshape(&per_view(o, 1)?, &[bsz, 2])?),
            None => None,
        };
        Ok(Output {
            masks,
            boxes0: be.narrow(&boxes, 0, 0, bsz)?,
            boxes1: be.narrow(&boxes, 0, bsz, bsz)?,
            iou: iou_pv,
            stability,
            mask_index,
            obj_score,
        })
    }
}
