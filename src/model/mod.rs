//! The SAMatcher forward pass, written once over [`Backend`] (MODEL.md).
//!
//! [`SamMatcher`] holds the weights uploaded once and serves many forwards:
//! `img0, img1 (B, 3, S, S)` → mask logits `(B, 2, S/4, S/4)` and boxes `(B, 4)` per view.
//! An optional hook receives every intermediate under the golden files' names (`inter.*`).

pub mod config;
mod decoder;
mod fuser;
mod hiera;
mod neck;
pub mod random;
pub mod schema;
pub mod weights;

use std::path::Path;

use crate::backend::{Act, Backend, ConvSpec, Ln, Mlp, ParamRole, TensorLike};
use crate::error::{Error, Result};

pub use config::{Config, FuserConfig, PaperVariant, TrunkConfig};
pub use neck::NeckOut as Features;
pub use weights::{HostTensor, SingleAttn, WeightFile};

/// Callback receiving `(name, tensor)` for every intermediate.
pub type Hook<'a, T> = &'a mut dyn FnMut(&str, &T);

type DynHook<'a, 'b, T> = &'a mut (dyn FnMut(&str, &T) + 'b);

/// Forwards intermediates to an optional hook.
pub(crate) struct Rec<'a, 'b, T> {
    hook: Option<DynHook<'a, 'b, T>>,
}

impl<'a, 'b, T> Rec<'a, 'b, T> {
    pub fn on(&self) -> bool {
        self.hook.is_some()
    }
    pub fn put(&mut self, name: &str, t: &T) {
        if let Some(h) = self.hook.as_mut() {
            h(name, t);
        }
    }
}

/// A linear layer (`y = x·Wᵀ + b`).
pub(crate) struct Lin<B: Backend> {
    pub w: B::Tensor,
    pub b: Option<B::Tensor>,
}

impl<B: Backend> Lin<B> {
    pub fn load(be: &B, tk: &weights::Taker<'_>, p: &str) -> Result<Self> {
        Ok(Lin {
            w: up_w(be, tk, &format!("{p}.weight"), ParamRole::LinearWeight)?,
            b: Some(up(be, tk.get(&format!("{p}.bias"))?)?),
        })
    }
    pub fn fwd(
        &self,
        be: &B,
        x: &B::Tensor,
        act: Act,
        residual: Option<&B::Tensor>,
    ) -> Result<B::Tensor> {
        be.linear(x, &self.w, self.b.as_ref(), act, residual)
    }
    /// The layer on `norm(x)` (LayerNorm with `eps`), as [`Backend::layer_norm_linear`]: on
    /// the GPU one launch where the LN prologue pays.
    pub fn fwd_ln(
        &self,
        be: &B,
        x: &B::Tensor,
        norm: &Norm<B>,
        eps: f32,
        act: Act,
        residual: Option<&B::Tensor>,
    ) -> Result<B::Tensor> {
        be.layer_norm_linear(x, &norm.spec(eps), &self.w, self.b.as_ref(), act, residual)
    }
}

/// A block's MLP, `fc2(act(fc1(norm(x)))) + residual` (`norm` with its eps, optional), as
/// [`Backend::mlp`].
pub(crate) fn mlp<B: Backend>(
    be: &B,
    x: &B::Tensor,
    norm: Option<(&Norm<B>, f32)>,
    (fc1, act, fc2): (&Lin<B>, Act, &Lin<B>),
    residual: Option<&B::Tensor>,
) -> Result<B::Tensor> {
    let m = Mlp {
        ln: norm.map(|(n, eps)| n.spec(eps)),
        w1: &fc1.w,
        b1: fc1.b.as_ref(),
        act,
        w2: &fc2.w,
        b2: fc2.b.as_ref(),
    };
    be.mlp(x, &m, residual)
}

/// LayerNorm parameters.
pub(crate) struct Norm<B: Backend> {
    pub g: B::Tensor,
    pub b: B::Tensor,
}

impl<B: Backend> Norm<B> {
    pub fn load(be: &B, tk: &weights::Taker<'_>, p: &str) -> Result<Self> {
        Ok(Norm {
            g: up(be, tk.get(&format!("{p}.weight"))?)?,
            b: up(be, tk.get(&format!("{p}.bias"))?)?,
        })
    }
    /// These parameters with `eps`, as the backend's LayerNorm ops take them.
    pub fn spec(&self, eps: f32) -> Ln<'_, B::Tensor> {
        Ln {
            g: &self.g,
            b: &self.b,
            eps,
        }
    }
    pub fn ln(&self, be: &B, x: &B::Tensor, eps: f32) -> Result<B::Tensor> {
        be.layer_norm(x, &self.spec(eps))
    }
    /// LayerNorm2d, then `act`.
    pub fn ln2d(&self, be: &B, x: &B::Tensor, eps: f32, act: Act) -> Result<B::Tensor> {
        be.layer_norm2d(x, &self.spec(eps), act)
    }
}

/// A conv (weight + bias).
pub(crate) struct Conv<B: Backend> {
    pub w: B::Tensor,
    pub b: B::Tensor,
}

impl<B: Backend> Conv<B> {
    /// A [`Backend::conv2d`]'s weight and bias.
    pub fn load(be: &B, tk: &weights::Taker<'_>, p: &str) -> Result<Self> {
        Self::load_as(be, tk, p, ParamRole::ConvWeight)
    }
    /// A [`Backend::conv_transpose2x2`]'s weight and bias.
    pub fn load_t(be: &B, tk: &weights::Taker<'_>, p: &str) -> Result<Self> {
        Self::load_as(be, tk, p, ParamRole::ConvTransposeWeight)
    }
    fn load_as(be: &B, tk: &weights::Taker<'_>, p: &str, role: ParamRole) -> Result<Self> {
        Ok(Conv {
            w: up_w(be, tk, &format!("{p}.weight"), role)?,
            b: up(be, tk.get(&format!("{p}.bias"))?)?,
        })
    }
    /// This conv at `stride` with zero padding `pad` ([`Backend::conv2d`]).
    pub fn spec(&self, stride: usize, pad: usize) -> ConvSpec<'_, B::Tensor> {
        ConvSpec::new(&self.w, Some(&self.b), stride, pad)
    }
}

/// Weight `name` of the file, uploaded for `role` ([`up_host`]).
pub(crate) fn up_w<B: Backend>(
    be: &B,
    tk: &weights::Taker<'_>,
    name: &str,
    role: ParamRole,
) -> Result<B::Tensor> {
    up_host(be, tk, name, tk.get(name)?, role)
}

/// A weight (`name`: its key, or the keys it was gathered from, for messages) uploaded for
/// `role`: at the backend's precision, or at full precision while the taker says so (the
/// decoder under the CPU's bf16).
pub(crate) fn up_host<B: Backend>(
    be: &B,
    tk: &weights::Taker<'_>,
    name: &str,
    h: HostTensor,
    role: ParamRole,
) -> Result<B::Tensor> {
    let r = if tk.full_precision() {
        be.upload_param_full(&h.shape, &h.data, role)
    } else {
        be.upload_param(&h.shape, &h.data, role)
    };
    r.map_err(|e| match e {
        Error::Weights(m) => Error::Weights(format!("`{name}`: {m}")),
        e => e,
    })
}

pub(crate) fn up<B: Backend>(be: &B, h: HostTensor) -> Result<B::Tensor> {
    up_as(be, h, ParamRole::Other)
}

/// Uploads a parameter for the use `role` promises (see [`Backend::upload_param`]).
pub(crate) fn up_as<B: Backend>(be: &B, h: HostTensor, role: ParamRole) -> Result<B::Tensor> {
    be.upload_param(&h.shape, &h.data, role)
}

/// The tail of a load error whose weights do not fit the config in force (`source` says which
/// and where it came from; `n` problems): a shipped config the shapes fit, if one does, and,
/// when it looks like a config mismatch (many problems, or a shipped config fits), how to pass
/// the right one in each front end.
fn config_hint(file: &WeightFile, source: &str, n: usize) -> String {
    let mut s = format!("Config in force: {source}");
    let fits = weights::shipped_fits(file);
    let known = weights::recognise(&fits);
    if let Some((name, _)) = &known {
        s.push_str(&format!(
            "; the weights' shapes match the shipped `{name}` config (configs/{name}.json)"
        ));
    }
    if known.is_some() || n > weights::SHOWN_PROBLEMS {
        s.push_str(
            ". Fix: pass the config the weights were made with: `--config FILE` (CLI; \
             `--model-config FILE` for eval/match), `samatcher.Model(path, config=FILE)` \
             (Python), `samatcher_open(path, \"FILE\", …)` (C); or convert with \
             `samatcher convert --config FILE` so the file carries it in its metadata",
        );
    }
    s
}

/// Model outputs for a batch of `B` pairs.
pub struct Output<B: Backend> {
    /// `(B, 2, S/4, S/4)` mask logits: channel 0 = img0, channel 1 = img1.
    pub masks: B::Tensor,
    /// `(B, 4)` box of view 0 as `(x1, y1, x2, y2)` in input pixels.
    pub boxes0: B::Tensor,
    /// `(B, 4)` box of view 1.
    pub boxes1: B::Tensor,
    /// `(B, 2, 4)` predicted IoU (sigmoid) of the four SAM mask tokens, per view.
    pub iou: B::Tensor,
    /// `(B, 2)` stability score of SAM token 0 (MODEL.md §8.5), per view.
    pub stability: B::Tensor,
    /// `(B, 2)` SAM token the mask selection picked (0..3, as f32), per view.
    pub mask_index: B::Tensor,
    /// `(B, 2)` object-score logits (`pred_obj_score_head`), per view; `None` when the weight
    /// file has no object-score head.
    pub obj_score: Option<B::Tensor>,
}

impl<B: Backend> Output<B> {
    /// Pair `i` of the batch as an output of one pair (`(1, …)` slices of every output).
    pub fn pair(&self, be: &B, i: usize) -> Result<Output<B>> {
        let n = self.masks.shape()[0];
        if i >= n {
            return Err(Error::Input(format!(
                "pair {i} of a batch of {n} pairs asked for"
            )));
        }
        let one = |t: &B::Tensor| be.narrow(t, 0, i, 1);
        Ok(Output {
            masks: one(&self.masks)?,
            boxes0: one(&self.boxes0)?,
            boxes1: one(&self.boxes1)?,
            iou: one(&self.iou)?,
            stability: one(&self.stability)?,
            mask_index: one(&self.mask_index)?,
            obj_score: self.obj_score.as_ref().map(one).transpose()?,
        })
    }
}

/// The SAMatcher model with its weights resident on a backend.
pub struct SamMatcher<B: Backend> {
    cfg: Config,
    single_attn: Vec<Vec<SingleAttn>>,
    trunk: hiera::Trunk<B>,
    neck: neck::Neck<B>,
    fuser: fuser::Fuser<B>,
    decoder: decoder::Decoder<B>,
}

impl<B: Backend> SamMatcher<B> {
    /// Loads a safetensors file. The config is `config` if given, else the file's metadata
    /// (`samatcher.config`, or the golden files' `config` → `preset_values`), else the official one.
    pub fn from_file(be: &B, path: impl AsRef<Path>, config: Option<Config>) -> Result<Self> {
        let file = WeightFile::open(path)?;
        SamMatcher::load(be, &file, config)
    }

    /// Builds the model from an opened weight file (see [`SamMatcher::from_file`]). Without a
    /// config given or stored in the metadata, the file is matched against the configs shipped
    /// in `configs/` by its shapes: the one it fits exactly is used (logged), else the official
    /// one is assumed. Weights that do not fit the config in force are ONE short error: the
    /// config and where it came from, the first problems, and how to pass the right config.
    pub fn load(be: &B, file: &WeightFile, config: Option<Config>) -> Result<Self> {
        let (cfg, source) = match config {
            Some(c) => (
                c,
                "the config given (--config / config= / config_json)".to_string(),
            ),
            None => match file.config()? {
                Some(c) => {
                    log::info!(
                        "{}: using the config stored in the file's metadata",
                        file.label()
                    );
                    (c, "the config in the file's metadata".to_string())
                }
                None => match weights::recognise(&weights::shipped_fits(file)) {
                    Some((name, c)) => {
                        log::info!(
                            "{}: no config in the metadata; the weights' shapes match the shipped \
                             `{name}` config (configs/{name}.json): using it",
                            file.label()
                        );
                        (
                            c,
                            format!("the shipped `{name}` config, recognised by the shapes"),
                        )
                    }
                    None => {
                        log::info!(
                            "{}: no config in the metadata and no shipped config fits the \
                             shapes; assuming the official config",
                            file.label()
                        );
                        (
                            Config::official(),
                            "the official config, assumed: the file's metadata holds no config"
                                .to_string(),
                        )
                    }
                },
            },
        };
        cfg.validate()?;
        let single_attn = weights::single_variants(&cfg, file);
        let keys = schema::keys(&cfg, &single_attn);
        let problems = weights::problems(file, &keys);
        if !problems.list.is_empty() {
            return Err(Error::Weights(weights::report(
                file,
                &problems,
                &config_hint(file, &source, problems.list.len()),
            )));
        }
        let ok = problems.ok;
        let tk = weights::Taker::new(file, ok);
        let flat: Vec<SingleAttn> = single_attn.iter().flatten().copied().collect();
        let summary = if flat.iter().all(|&a| a == SingleAttn::Dot) {
            "dot product (no `logit_scale` in the single blocks: flash-attn semantics)".to_string()
        } else if flat.iter().all(|&a| a == SingleAttn::Cosine) {
            "cosine (`logit_scale` present in the single blocks: the no-flash-attn fallback)"
                .to_string()
        } else {
            format!("mixed per block: {single_attn:?}")
        };
        log::info!("{}: fuser single-block attention: {summary}", file.label());
        let trunk = hiera::Trunk::load(be, &cfg, &tk)?;
        let neck = neck::Neck::load(be, &tk)?;
        // Under the CPU's bf16 only the per-image stage (trunk + neck, ≈ 95 % of a pair's
        // work) runs on bf16 operands: the pair step (fuser + decoder; the masks come straight
        // out of it) stays f32 (measured on the tiny golden files: the f32 fuser brings the
        // mask error from 2.5e-2 to 2.1e-2 for 1.6 % of the bf16 forward's time).
        tk.set_full_precision(true);
        let fuser = fuser::Fuser::load(be, &cfg, &tk, &single_attn)?;
        let decoder = decoder::Decoder::load(be, &cfg, &tk)?;
        tk.set_full_precision(false);
        let m = SamMatcher {
            cfg,
            single_attn,
            trunk,
            neck,
            fuser,
            decoder,
        };
        // The kernels of one forward prepared now (GPU: pipelines created in parallel), so the
        // first forward runs at the warm speed. `SAMATCHER_PRECOMPILE=0` leaves it to first use.
        if crate::env::precompile()? {
            let s = m.cfg.image_size;
            let zeros = vec![0.0f32; 3 * s * s];
            be.precompile(&mut || {
                let x = be.upload(&[1, 3, s, s], &zeros)?;
                m.forward(be, &x, &x).map(drop)
            })?;
        }
        Ok(m)
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The attention variant of every fuser single block (`[stage][block]`).
    pub fn single_attention(&self) -> &[Vec<SingleAttn>] {
        &self.single_attn
    }

    /// Runs a batch of pairs `img0, img1 (B, 3, S, S)` (RGB in [0, 1], S = `image_size`).
    pub fn forward(&self, be: &B, img0: &B::Tensor, img1: &B::Tensor) -> Result<Output<B>> {
        self.forward_with(be, img0, img1, None)
    }

    /// [`SamMatcher::forward`] with an optional hook receiving every intermediate under the
    /// golden names (`inter.trunk0.block3`, `inter.fuser.double1.0`, `inter.dec.hs`, …). With a
    /// hook, the dead computations whose results the goldens record (the double-stage-0 blocks
    /// before the last, the object-score head) are also evaluated, only for the record.
    ///
    /// The two views run as one batch (one copy stacks them; [`SamMatcher::forward_stacked`]
    /// takes them already stacked and saves that copy).
    pub fn forward_with(
        &self,
        be: &B,
        img0: &B::Tensor,
        img1: &B::Tensor,
        hook: Option<Hook<'_, B::Tensor>>,
    ) -> Result<Output<B>> {
        for (n, t) in [("img0", img0), ("img1", img1)] {
            self.check_image_shape(n, t.shape())?;
        }
        if img0.shape() != img1.shape() {
            return Err(Error::Input(format!(
                "img0 {:?} and img1 {:?} must have the same shape",
                img0.shape(),
                img1.shape()
            )));
        }
        be.mark("trunk");
        let imgs = be.concat(&[img0, img1], 0)?;
        self.run(be, &imgs, hook)
    }

    /// [`SamMatcher::forward_with`] on both views stacked along the batch axis:
    /// `imgs (2B, 3, S, S)` = `[img0 (B, …); img1 (B, …)]` (view 0's B images first).
    pub fn forward_stacked(
        &self,
        be: &B,
        imgs: &B::Tensor,
        hook: Option<Hook<'_, B::Tensor>>,
    ) -> Result<Output<B>> {
        let sh = imgs.shape();
        self.check_image_shape("the stacked views", sh)?;
        if sh[0] % 2 != 0 {
            return Err(Error::Input(format!(
                "the stacked views have shape {sh:?}: the batch must be even (B pairs, view 0 \
                 first, then view 1)"
            )));
        }
        be.mark("trunk");
        self.run(be, imgs, hook)
    }

    /// Checks that `sh` is a batch of images `(B, 3, S, S)` for this model (`n` names it).
    pub fn check_image_shape(&self, n: &str, sh: &[usize]) -> Result<()> {
        let s = self.cfg.image_size;
        if sh.len() != 4 || sh[1] != 3 || sh[2] != s || sh[3] != s || sh[0] == 0 {
            return Err(Error::Input(format!(
                "{n} has shape {sh:?}; expected (B, 3, {s}, {s}) for image_size {s}"
            )));
        }
        Ok(())
    }

    /// Both views as one batch `[view 0 …, view 1 …]` end to end (the model shares every
    /// weight between the views; MODEL.md §2): the embedding of both views
    /// ([`SamMatcher::embed`]), then the pair step ([`SamMatcher::pair`]).
    fn run(
        &self,
        be: &B,
        imgs: &B::Tensor,
        hook: Option<Hook<'_, B::Tensor>>,
    ) -> Result<Output<B>> {
        let mut rec = Rec { hook };
        let nk = self.embed_views(be, imgs, Views::both(), &mut rec)?;
        self.pair_step(be, &nk, &mut rec)
    }

    /// Trunk + neck of a batch of images `(N, 3, S, S)`: each image's pair-independent
    /// features `(N, …)` in the same order (MODEL.md §1: nothing before the fuser mixes the
    /// views). The hook names image `i`'s intermediates as view `i`'s.
    pub fn embed(
        &self,
        be: &B,
        imgs: &B::Tensor,
        hook: Option<Hook<'_, B::Tensor>>,
    ) -> Result<Features<B::Tensor>> {
        self.check_image_shape("the images", imgs.shape())?;
        let mut rec = Rec { hook };
        be.mark("trunk");
        let n = imgs.shape()[0];
        self.embed_views(be, imgs, Views { first: 0, count: n }, &mut rec)
    }

    /// The pair step on features of both views stacked along the batch,
    /// `[view 0 (B, …); view 1 (B, …)]` (as [`SamMatcher::embed`] gives them, concatenated):
    /// the fuser and the mask decoder.
    pub fn pair(
        &self,
        be: &B,
        both: &Features<B::Tensor>,
        hook: Option<Hook<'_, B::Tensor>>,
    ) -> Result<Output<B>> {
        let want = self.feature_shapes();
        for (name, t, w) in [
            ("feat_s0", &both.feat_s0, &want.feat_s0),
            ("feat_s1", &both.feat_s1, &want.feat_s1),
            ("level2", &both.level2, &want.level2),
        ] {
            let sh = t.shape();
            if sh.len() != 4 || sh[1..] != w[1..] || sh[0] % 2 != 0 || sh[0] == 0 {
                return Err(Error::Input(format!(
                    "the pair step's {name} has shape {sh:?}; expected (2B, {}, {}, {}): both \
                     views' features stacked",
                    w[1], w[2], w[3]
                )));
            }
        }
        let mut rec = Rec { hook };
        self.pair_step(be, both, &mut rec)
    }

    /// The shapes of one image's features, `(1, …)` (the neck's output channels at S/4, S/8
    /// and S/16).
    pub fn feature_shapes(&self) -> Features<Vec<usize>> {
        let (s, d) = (self.cfg.image_size, self.cfg.d_model);
        let [c0, c1] = schema::high_res_channels(d);
        Features {
            feat_s0: vec![1, c0, s / 4, s / 4],
            feat_s1: vec![1, c1, s / 8, s / 8],
            level2: vec![1, d, s / 16, s / 16],
        }
    }

    /// Trunk and neck of the views `views` stacked along the batch. Where
    /// [`Backend::batch_views`] says no (the CPU reference: memory), they run view by view and
    /// their outputs are stacked.
    fn embed_views(
        &self,
        be: &B,
        imgs: &B::Tensor,
        views: Views,
        rec: &mut Rec<'_, '_, B::Tensor>,
    ) -> Result<Features<B::Tensor>> {
        let n = imgs.shape()[0];
        if be.batch_views() || views.count == 1 {
            let st = self.trunk.forward(be, imgs, views, rec)?;
            be.mark("neck");
            return self.neck.forward(be, &st, views, rec);
        }
        // View by view (half the activation memory of one batch of both), the trunk's blocks
        // interleaved across two views at a time (`Trunk::forward_each`: the second view's ops
        // reuse the buffers the first's just freed), then each view's neck. Two at a time, so
        // the live activations are two views' whatever the count.
        let per = n / views.count;
        let mut outs = Vec::with_capacity(views.count);
        for v0 in (0..views.count).step_by(PAIRED_VIEWS) {
            if v0 > 0 {
                // The first group's trunk mark is the caller's (it also covers the stacking).
                be.mark("trunk");
            }
            let batches = (v0..(v0 + PAIRED_VIEWS).min(views.count))
                .map(|v| {
                    Ok((
                        be.narrow(imgs, 0, v * per, per)?,
                        Views::one(views.first + v),
                    ))
                })
                .collect::<Result<Vec<_>>>()?;
            let sts = self.trunk.forward_each(be, batches, rec)?;
            for (v, st) in (v0..).zip(sts) {
                be.mark("neck");
                outs.push(
                    self.neck
                        .forward(be, &st, Views::one(views.first + v), rec)?,
                );
            }
        }
        let cat = |f: fn(&Features<B::Tensor>) -> &B::Tensor| {
            let parts: Vec<&B::Tensor> = outs.iter().map(f).collect();
            be.concat(&parts, 0)
        };
        Ok(Features {
            feat_s0: cat(|o| &o.feat_s0)?,
            feat_s1: cat(|o| &o.feat_s1)?,
            level2: cat(|o| &o.level2)?,
        })
    }

    /// Fuser + decoder on both views' stacked features.
    fn pair_step(
        &self,
        be: &B,
        nk: &Features<B::Tensor>,
        rec: &mut Rec<'_, '_, B::Tensor>,
    ) -> Result<Output<B>> {
        be.mark("fuser");
        let e = self.fuser.forward(be, &nk.level2, rec)?;
        be.mark("decoder");
        self.decoder
            .forward(be, &self.cfg, &e, &nk.feat_s0, &nk.feat_s1, rec)
    }
}

/// Views the trunk steps through its blocks together where the backend runs them one by one
/// (`Backend::batch_views` false): a pair's two.
const PAIRED_VIEWS: usize = 2;

/// Which views a batch holds: `count` equal batch slices, view `first + i` in slice `i`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Views {
    pub first: usize,
    pub count: usize,
}

impl Views {
    pub fn both() -> Self {
        Views { first: 0, count: 2 }
    }
    pub fn one(v: usize) -> Self {
        Views { first: v, count: 1 }
    }
    /// Records `t` per view under `name(view)`: the batch slice of each view (a copy, made only
    /// when a hook is on).
    pub fn put<B: Backend>(
        &self,
        be: &B,
        rec: &mut Rec<'_, '_, B::Tensor>,
        name: impl Fn(usize) -> String,
        t: &B::Tensor,
    ) -> Result<()> {
        if !rec.on() {
            return Ok(());
        }
        if self.count == 1 {
            rec.put(&name(self.first), t);
            return Ok(());
        }
        let per = t.shape()[0] / self.count;
        for i in 0..self.count {
            let s = be.narrow(t, 0, i * per, per)?;
            rec.put(&name(self.first + i), &s);
        }
        Ok(())
    }
}
