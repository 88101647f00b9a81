//! The op set the model is written over, and the contract every backend implements.
//!
//! The SAMatcher forward pass (`crate::model`) is written once, generically over [`Backend`].
//! Two backends implement it:
//! * [`crate::cpu::Cpu`]: the plain, obviously correct reference (f32 storage; reductions
//!   accumulate in f64 where that is cheap; a GEMM crate under the matmuls),
//! * [`crate::gpu::Gpu`]: the hand-written WGSL kernels (`shaders/*.wgsl`) on wgpu.
//!
//! All tensors are dense, contiguous, row-major `f32`. `reshape` is free (a view of the same
//! storage); every other op returns a new tensor. Shapes are checked by every op and a mismatch
//! is an [`Error::Shape`](crate::Error::Shape), never a panic.
//!
//! Layout words used below: "NCHW" = `(B, C, H, W)`; "channels-last" / "NHWC" = `(B, H, W, C)`;
//! "tokens" = `(G, N, C)`; "rows" = all leading axes flattened, the last axis is the row.

use crate::error::Result;

/// How the model uses a parameter tensor (see [`Backend::upload_param`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ParamRole {
    /// The `w (N, K)` operand of [`Backend::linear`], nothing else.
    LinearWeight,
    /// The weight `(O, I, kh, kw)` of [`Backend::conv2d`], nothing else.
    ConvWeight,
    /// The weight `(I, O, 2, 2)` of [`Backend::conv_transpose2x2`], nothing else.
    ConvTransposeWeight,
    /// Any other parameter (biases, norms, embeddings, prompts): used by any op.
    Other,
}

/// Activation fused into [`Backend::linear`] (GEMM epilogue) and [`Backend::layer_norm2d`],
/// and the elementwise [`Backend::unary`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Act {
    None,
    /// Exact erf GELU: `0.5·x·(1+erf(x/√2))`.
    Gelu,
    Relu,
    /// `1/(1+e^(−x))` (the decoder's IoU and box heads end in it).
    Sigmoid,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BinOp {
    Add,
    Sub,
    Mul,
}

/// Interpolation modes with PyTorch `F.interpolate` semantics (no antialias).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Interp {
    /// `mode="bilinear"`. `align_corners=false`: `src = (dst+0.5)·in/out − 0.5`, clamped below at 0,
    /// taps `⌊src⌋` and `min(⌊src⌋+1, in−1)`. `align_corners=true`: `src = dst·(in−1)/(out−1)`.
    Bilinear { align_corners: bool },
    /// `mode="bicubic"`, A = −0.75, `align_corners=false`: `s = (o+0.5)·in/out − 0.5` (not clamped),
    /// `i = ⌊s⌋`, `t = s − i`, taps `i−1..i+2` clamped into `[0, in−1]`, separable.
    Bicubic,
    /// `mode="nearest"`: `src = ⌊dst·in/out⌋` (PyTorch's legacy nearest, = `⌊dst/2⌋` for ×2).
    Nearest,
}

/// What [`Backend::upsample_mask`] applies after resampling.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MaskPost {
    /// Logits.
    None,
    /// `sigmoid(logit)`.
    Sigmoid,
    /// `1.0` where `sigmoid(logit) > t`, else `0.0`.
    Threshold(f32),
}

/// The mask upsampling of [`Backend::upsample_mask`], as the dloc wrapper + evaluation.py do
/// it: logits `(N, h, w)` → bilinear (align_corners=false) to `(square, square)` → crop the top
/// left `crop = (ch, cw)` → bilinear to `out = (oh, ow)` → `post`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaskUpsample {
    /// The model's square input size.
    pub square: usize,
    /// The content's `(height, width)` on that square (`1..=square` each).
    pub crop: (usize, usize),
    /// The output `(height, width)`: the original image's.
    pub out: (usize, usize),
    pub post: MaskPost,
}

impl MaskUpsample {
    pub fn new(square: usize, crop: (usize, usize), out: (usize, usize), post: MaskPost) -> Self {
        MaskUpsample {
            square,
            crop,
            out,
            post,
        }
    }
}

/// A channels-last grid `(batch, h, w, ·)` cut into windows after a cyclic roll by `shift`
/// (the layout of [`Backend::window_partition`]'s tokens; [`Backend::window_unpartition`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Windows {
    pub batch: usize,
    pub grid: WinGrid,
    pub shift: usize,
}

impl Windows {
    /// `batch` grids `(h, w)` in windows of `ws`, rolled by `shift`.
    pub fn new(batch: usize, (h, w, ws): (usize, usize, usize), shift: usize) -> Self {
        Windows {
            batch,
            grid: WinGrid { h, w, ws },
            shift,
        }
    }
}

/// LayerNorm parameters: `(x−μ)/√(σ²+eps)·g+b` over the normalised axis.
#[derive(Debug)]
pub struct Ln<'a, T> {
    pub g: &'a T,
    pub b: &'a T,
    pub eps: f32,
}

impl<'a, T> Ln<'a, T> {
    pub fn new(g: &'a T, b: &'a T, eps: f32) -> Self {
        Ln { g, b, eps }
    }
}

// References only: copyable whatever `T` is (a derive would ask `T: Copy`).
impl<T> Clone for Ln<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Ln<'_, T> {}

/// A transformer block's MLP as [`Backend::mlp`] takes it: `fc2(act(fc1(norm(x))))`, the
/// pre-norm optional, each linear's weight `(N, K)` and optional bias as in
/// [`Backend::linear`].
#[derive(Debug)]
pub struct Mlp<'a, T> {
    pub ln: Option<Ln<'a, T>>,
    pub w1: &'a T,
    pub b1: Option<&'a T>,
    pub act: Act,
    pub w2: &'a T,
    pub b2: Option<&'a T>,
}

impl<T> Clone for Mlp<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Mlp<'_, T> {}

/// [`Backend::mlp`] as its reference composition: `layer_norm_linear` (or `linear`) with the
/// activation, then `linear` with the residual.
pub fn mlp_composed<B: Backend + ?Sized>(
    be: &B,
    x: &B::Tensor,
    m: &Mlp<'_, B::Tensor>,
    residual: Option<&B::Tensor>,
) -> Result<B::Tensor> {
    let h = match &m.ln {
        Some(ln) => be.layer_norm_linear(x, ln, m.w1, m.b1, m.act, None)?,
        None => be.linear(x, m.w1, m.b1, m.act, None)?,
    };
    be.linear(&h, m.w2, m.b2, Act::None, residual)
}

/// A convolution's weight `(O, I, kh, kw)`, optional bias `(O)` and geometry (zero padding
/// `pad` on every side, `stride` on both axes): [`Backend::conv2d`].
#[derive(Clone, Copy, Debug)]
pub struct ConvSpec<'a, T> {
    pub w: &'a T,
    pub b: Option<&'a T>,
    pub stride: usize,
    pub pad: usize,
}

impl<'a, T> ConvSpec<'a, T> {
    pub fn new(w: &'a T, b: Option<&'a T>, stride: usize, pad: usize) -> Self {
        ConvSpec { w, b, stride, pad }
    }
}

/// The parameters of [`Backend::select_masks`] (MODEL.md §8.5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SelectOpts {
    /// The threshold offset δ of the stability score (0.05).
    pub delta: f32,
    /// The stability a token-0 mask needs to be kept (0.98).
    pub thresh: f32,
    pub mode: MaskSelect,
}

impl SelectOpts {
    pub fn new(delta: f32, thresh: f32, mode: MaskSelect) -> Self {
        SelectOpts {
            delta,
            thresh,
            mode,
        }
    }
}

/// How attention logits are formed.
#[derive(Clone, Copy, Debug)]
pub enum AttnScale<'a, T> {
    /// `a_ij = (q_i·k_j) · scale` (softmax attention; `scale = 1/√d_h` in the model).
    Dot(f32),
    /// Cosine attention: `a_ij = ⟨q̂_i, k̂_j⟩ · exp(min(ls_h, ln 100))` with `x̂ = x / max(‖x‖₂, 1e-12)`;
    /// `logit_scale` holds one value per head (shape `(heads,)` or `(heads,1,1)`).
    Cosine { logit_scale: &'a T },
}

/// 1-D rotate-half RoPE over the token index `p` inside each group (window), applied to q and k
/// before the logits. Frequencies `f_i`, `i < d_h/2` (normally [`crate::rope::inv_freq`]; a checkpoint's
/// stored `inv_freq` buffer when it has one), angle `θ = (p + off)·f_i` in f32 where
/// `off = offset_even` for even `p` and `offset_odd` for odd `p`; for `x = [x₁ | x₂]`:
/// `x₁' = x₁cosθ − x₂sinθ`, `x₂' = x₁sinθ + x₂cosθ`.
/// (The official model: base 10000, offsets 0. The paper's view-aware variant: offset 0.1 on the
/// positions of view 1 — odd positions in interleaved windows, all positions for a view-1 window.)
#[derive(Clone, Debug, PartialEq)]
pub struct Rope {
    /// `d_h/2` frequencies.
    pub inv_freq: std::sync::Arc<[f32]>,
    pub offset_even: f32,
    pub offset_odd: f32,
}

/// A column range `[start, start+len)` of a tensor's last axis (e.g. q, k or v inside a packed
/// `qkv` tensor). The leading axes are read as `(G, N)`.
#[derive(Clone, Copy, Debug)]
pub struct Cols<'a, T> {
    pub t: &'a T,
    pub start: usize,
    pub len: usize,
}

impl<'a, T> Cols<'a, T> {
    pub fn new(t: &'a T, start: usize, len: usize) -> Self {
        Cols { t, start, len }
    }
}

/// The q, k and v operands of [`Backend::attention`] (column ranges, possibly of one packed
/// tensor).
#[derive(Clone, Copy, Debug)]
pub struct Qkv<'a, T> {
    pub q: Cols<'a, T>,
    pub k: Cols<'a, T>,
    pub v: Cols<'a, T>,
}

impl<'a, T> Qkv<'a, T> {
    pub fn new(q: Cols<'a, T>, k: Cols<'a, T>, v: Cols<'a, T>) -> Self {
        Qkv { q, k, v }
    }
    /// q, k and v side by side in one tensor, `width` columns each (`[q | k | v]`).
    pub fn packed(t: &'a T, width: usize) -> Self {
        Qkv {
            q: Cols::new(t, 0, width),
            k: Cols::new(t, width, width),
            v: Cols::new(t, 2 * width, width),
        }
    }
}

/// Attention problem description for [`Backend::attention`].
#[derive(Clone, Debug)]
pub struct AttnSpec<'a, T> {
    pub heads: usize,
    pub head_dim: usize,
    pub scale: AttnScale<'a, T>,
    pub rope: Option<Rope>,
    /// Additive mask `(nW, Nq, Nk)`: group `g` adds `mask[g mod nW]` to its logits (after scaling).
    pub mask: Option<&'a T>,
    /// The two products may take the backend's reduced-precision operands: on the CPU backend
    /// in bf16 precision, Q, K, V and the softmax numerators are rounded to bf16 and the
    /// products sum in f32 (the scale, mask, softmax and its normalisation stay f32), as
    /// PyTorch's bf16 autocast runs attention. Set by the trunk, whose linear layers are bf16
    /// too; the fuser and decoder keep f32 attention. The GPU backend ignores it.
    pub reduced: bool,
}

/// A channels-last token grid `(B, h, w, ·)` cut into `ws × ws` windows (see
/// [`WindowAttn`]); `ceil(h/ws) × ceil(w/ws)` windows per batch item.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WinGrid {
    pub h: usize,
    pub w: usize,
    pub ws: usize,
}

impl WinGrid {
    /// The grid of a 2×2 max-pool of this one, with half the window (Hiera's q-pool).
    pub fn pooled(self) -> WinGrid {
        WinGrid {
            h: self.h / 2,
            w: self.w / 2,
            ws: self.ws / 2,
        }
    }
}

/// Windowed attention read straight from un-partitioned grids ([`Backend::window_attention`]).
/// q (and the output) live on grid `q`, k and v on grid `kv`; both grids have the same window
/// count (`ceil(h/ws)`, `ceil(w/ws)`), so window `g` of q attends to window `g` of k/v (q may be
/// a pooled grid with half the window, as at Hiera's q-pool blocks).
#[derive(Clone, Copy, Debug)]
pub struct WindowAttn<'a, T> {
    /// Batch items `B`.
    pub batch: usize,
    pub q: WinGrid,
    pub kv: WinGrid,
    /// Cyclic roll of both grids (as in [`Backend::window_partition`]).
    pub shift: usize,
    /// q tokens are the 2×2 max-pool (stride 2, NaN propagating, as [`Backend::maxpool2x2`])
    /// of `q.t`, which then holds the rows of the `(B, 2·q.h, 2·q.w)` grid (Hiera's q-pool).
    pub q_pool: bool,
    /// What a padded token holds: `None` = zeros (what `window_partition` writes); `Some(row)` =
    /// this row (`numel` = the row width of the q, k and v tensors, read at the same columns).
    /// SAM2's Hiera pads *before* the qkv projection, so its padded q/k/v equal the qkv bias.
    pub pad: Option<&'a T>,
}

/// Result of [`Backend::select_masks`].
#[derive(Clone, Debug)]
pub struct MaskSelection<T> {
    /// `(N, HW)` the SAM mask chosen per sample.
    pub selected: T,
    /// `(N,)` stability score of token 0 (`#{m₀ > δ} / #{m₀ > −δ}`, 1 if the denominator is 0).
    pub stability: T,
    /// `(N,)` chosen SAM token index as f32 (0, or `1 + argmax(iou[1..4])`).
    pub index: T,
}

/// How the single SAM mask is chosen (MODEL.md §8.5).
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum MaskSelect {
    /// Dynamic multimask via stability (the official eval behaviour): token 0 if its stability
    /// ≥ 0.98, else token `1 + argmax(iou[1..4])` (first index on ties).
    #[default]
    Official,
    /// Always token 0 (what training saw).
    Token0,
}

/// A dense f32 tensor handle of a backend.
pub trait TensorLike: Clone {
    fn shape(&self) -> &[usize];
    fn numel(&self) -> usize {
        self.shape().iter().product()
    }
}

/// The op set. Every op validates shapes and returns a new contiguous tensor.
pub trait Backend: Send + Sync {
    type Tensor: TensorLike;

    /// Human-readable backend/adapter name.
    fn name(&self) -> String;
    /// `"gpu"` or `"cpu"`.
    fn kind(&self) -> &'static str;
    /// The model precision it runs, as `--precision` spells it.
    fn precision_name(&self) -> &'static str;

    // ---- data movement --------------------------------------------------------------------
    fn upload(&self, shape: &[usize], data: &[f32]) -> Result<Self::Tensor>;
    /// Uploads a model parameter once, at load. `role` promises how the model uses the tensor
    /// (a [`ParamRole::LinearWeight`] only ever as the `w` of [`Backend::linear`], a
    /// [`ParamRole::ConvWeight`] only as the weight of [`Backend::conv2d`], a
    /// [`ParamRole::ConvTransposeWeight`] only as that of [`Backend::conv_transpose2x2`]), so a
    /// backend may keep it in another precision or a pre-packed layout for that op. The default
    /// uploads it as any tensor.
    fn upload_param(&self, shape: &[usize], data: &[f32], role: ParamRole) -> Result<Self::Tensor> {
        let _ = role;
        self.upload(shape, data)
    }

    /// [`Backend::upload_param`] for a parameter the model keeps at full precision where a
    /// backend's reduced precision leaves the choice to it: the CPU's bf16 keeps the decoder
    /// f32 through this. By default (the GPU, whose f16 stores every linear and conv weight in
    /// f16) the same as `upload_param`.
    fn upload_param_full(
        &self,
        shape: &[usize],
        data: &[f32],
        role: ParamRole,
    ) -> Result<Self::Tensor> {
        self.upload_param(shape, data, role)
    }
    /// Reads a tensor back (flushes pending work). The model calls this only at the end of a
    /// forward, or for debugging intermediates.
    fn download(&self, t: &Self::Tensor) -> Result<Vec<f32>>;
    /// Same storage, new shape (same element count).
    fn reshape(&self, t: &Self::Tensor, shape: &[usize]) -> Result<Self::Tensor>;
    /// General axis permutation (rank ≤ [`crate::shape::MAX_RANK`]): `out.shape[i] = x.shape[perm[i]]`.
    fn permute(&self, x: &Self::Tensor, perm: &[usize]) -> Result<Self::Tensor>;
    /// `x[.., start..start+len, ..]` along `axis` (copy).
    fn narrow(
        &self,
        x: &Self::Tensor,
        axis: usize,
        start: usize,
        len: usize,
    ) -> Result<Self::Tensor>;
    /// Concatenation along `axis`; all other axes equal.
    fn concat(&self, xs: &[&Self::Tensor], axis: usize) -> Result<Self::Tensor>;

    // ---- dense algebra --------------------------------------------------------------------
    /// `y = act(x·Wᵀ + b) + residual`: `x (.., K)`, `w (N, K)`, `b (N)`, `residual` shaped like `y`
    /// `(.., N)`. f32 accumulation. Grouped: `w (G, N, K)` and `b (G, N)` give each slice `g`
    /// of `x (G, .., K)` its own weight and bias (one launch for `G` small linears).
    fn linear(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
        act: Act,
        residual: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor>;
    /// Batched `C[i] = alpha · A[i]·B[i]` (or `A[i]·B[i]ᵀ` with `trans_b`): `a (batch, M, K)`,
    /// `b (batch, K, N)` or `(batch, N, K)`; a `b` with batch 1 is shared by every batch.
    fn matmul(
        &self,
        a: &Self::Tensor,
        b: &Self::Tensor,
        trans_b: bool,
        alpha: f32,
    ) -> Result<Self::Tensor>;

    // ---- elementwise / normalisation -------------------------------------------------------
    /// The activation `op` of every element (`Act::None`: a copy).
    fn unary(&self, x: &Self::Tensor, op: Act) -> Result<Self::Tensor>;
    /// `out[i] = a[i] op b[i mod b.numel()]` (b.numel() must divide a.numel(): this covers
    /// same-shape and trailing-suffix broadcasting such as `(B,C,H,W) + (1,C,H,W)`).
    fn binary(&self, a: &Self::Tensor, b: &Self::Tensor, op: BinOp) -> Result<Self::Tensor>;
    /// `x·scale + bias`.
    fn affine(&self, x: &Self::Tensor, scale: f32, bias: f32) -> Result<Self::Tensor>;
    /// Softmax over the last axis.
    fn softmax(&self, x: &Self::Tensor) -> Result<Self::Tensor>;
    /// LayerNorm over the last axis, biased variance: `(x−μ)/√(σ²+eps)·γ+β`.
    fn layer_norm(&self, x: &Self::Tensor, ln: &Ln<'_, Self::Tensor>) -> Result<Self::Tensor>;
    /// `linear(layer_norm(x, ln), w, b, act, residual)`: the pre-norm of a transformer
    /// block's qkv and fc1. This default is the reference composition (the CPU backend keeps
    /// it); the GPU backend normalises the rows in the GEMM's prologue (one launch, no
    /// normalised tensor) where its cost rule says that pays, and composes elsewhere
    /// (`kernels::gemm::linear`).
    fn layer_norm_linear(
        &self,
        x: &Self::Tensor,
        ln: &Ln<'_, Self::Tensor>,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
        act: Act,
        residual: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor> {
        let u = self.layer_norm(x, ln)?;
        self.linear(&u, w, b, act, residual)
    }
    /// A transformer block's MLP, `fc2(act(fc1(norm(x)))) + residual` ([`Mlp`]; `residual`
    /// shaped like the output). This default is the reference composition
    /// ([`mlp_composed`], the GPU backend's path); the CPU backend runs it row block by row
    /// block with the block's hidden activations in cache, never in memory whole, with the
    /// same results bit for bit.
    fn mlp(
        &self,
        x: &Self::Tensor,
        m: &Mlp<'_, Self::Tensor>,
        residual: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor> {
        mlp_composed(self, x, m, residual)
    }
    /// LayerNorm over the channel axis of NCHW, then `act` (the decoder's `LayerNorm2d → GELU`
    /// in one pass).
    fn layer_norm2d(
        &self,
        x: &Self::Tensor,
        ln: &Ln<'_, Self::Tensor>,
        act: Act,
    ) -> Result<Self::Tensor>;

    // ---- convolution / resampling -----------------------------------------------------------
    /// Conv2d NCHW per [`ConvSpec`] (+ `residual`, shaped like the output).
    fn conv2d(
        &self,
        x: &Self::Tensor,
        c: &ConvSpec<'_, Self::Tensor>,
        residual: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor>;
    /// ConvTranspose2d kernel 2, stride 2, NCHW, weight `(I, O, 2, 2)`:
    /// `out[o, 2y+i, 2x+j] = b[o] + Σ_c in[c,y,x]·W[c,o,i,j] (+ residual[o, 2y+i, 2x+j])`.
    fn conv_transpose2x2(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
        residual: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor>;
    /// Resize NCHW (any leading axes: the last two are (H, W)) to `(oh, ow)`.
    fn resize(&self, x: &Self::Tensor, oh: usize, ow: usize, mode: Interp) -> Result<Self::Tensor>;
    /// Mask upsampling per [`MaskUpsample`]: logits `(N, h, w)` → `(N, oh, ow)`.
    fn upsample_mask(&self, x: &Self::Tensor, m: &MaskUpsample) -> Result<Self::Tensor>;
    /// 2×2 max-pool, stride 2, floor, on channels-last `(B, H, W, C)` → `(B, H/2, W/2, C)`.
    fn maxpool2x2(&self, x: &Self::Tensor) -> Result<Self::Tensor>;

    // ---- windows ----------------------------------------------------------------------------
    /// Channels-last `(B, H, W, C)` → tokens `(B·nWh·nWw, ws·ws, C)`: first a cyclic roll by
    /// `−shift` on both axes (`u'[y,x] = u[(y+shift) mod H, (x+shift) mod W]`), then zero padding at
    /// the bottom/right to multiples of `ws`, windows row-major (batch-major), tokens row-major.
    fn window_partition(&self, x: &Self::Tensor, ws: usize, shift: usize) -> Result<Self::Tensor>;
    /// Inverse: tokens `(B·nWh·nWw, ws·ws, C)` with `nWh = ⌈h/ws⌉`, `nWw = ⌈w/ws⌉` of
    /// `win.grid` → reassemble the padded grid, crop to `(h, w)`, roll by `+shift`. Output
    /// `(B, h, w, C)`.
    fn window_unpartition(&self, x: &Self::Tensor, win: Windows) -> Result<Self::Tensor>;

    // ---- attention ----------------------------------------------------------------------------
    /// Multi-head attention per group: `q (G, Nq, ·)`, `k`,`v` `(G, Nk, ·)` column ranges of width
    /// `heads·head_dim` (head-major channels). Output `(G, Nq, heads·head_dim)`:
    /// `o = softmax(logits)·v` with logits per [`AttnScale`], optional [`Rope`] and mask.
    fn attention(
        &self,
        qkv: Qkv<'_, Self::Tensor>,
        spec: &AttnSpec<'_, Self::Tensor>,
    ) -> Result<Self::Tensor>;

    /// Windowed multi-head attention without the copies: exactly
    /// `window_unpartition(attention(P(q'), P(k), P(v)), B, q.h, q.w, q.ws, shift)` where `P`
    /// partitions a tensor as `window_partition(x as (B, h, w, C), ws, shift)` on its grid, with
    /// padded tokens set to [`WindowAttn::pad`], and `q' = maxpool2x2(q)` with
    /// [`WindowAttn::q_pool`], else `q`. `q`, `k`, `v`: column ranges (as in
    /// [`Backend::attention`]) of tensors holding `B·h·w` rows of their grid, row-major
    /// (`(B, h, w, C)` or `(B, h·w, C)`); the mask, RoPE positions (token index inside a
    /// window) and scale as in [`Backend::attention`]. Output `(B, q.h, q.w, heads·head_dim)`.
    fn window_attention(
        &self,
        qkv: Qkv<'_, Self::Tensor>,
        spec: &AttnSpec<'_, Self::Tensor>,
        win: &WindowAttn<'_, Self::Tensor>,
    ) -> Result<Self::Tensor>;

    // ---- decoder helpers -------------------------------------------------------------------------
    /// Dynamic-stability mask selection (MODEL.md §8.5): `masks (N, 4, HW)` SAM logits of tokens
    /// 0..3, `iou (N, 4)`, the stability rule per [`SelectOpts`].
    fn select_masks(
        &self,
        masks: &Self::Tensor,
        iou: &Self::Tensor,
        opts: SelectOpts,
    ) -> Result<MaskSelection<Self::Tensor>>;

    // ---- scheduling ------------------------------------------------------------------------------
    /// Whether the model runs the two views of a pair as one batch of `2B` through the trunk
    /// and the neck (they share every weight): half the launches of those stages, at twice
    /// their activation peak. `false` runs them view by view (the same results) and stacks the
    /// outputs; fuser and decoder always take both views as one batch. Default `true`.
    fn batch_views(&self) -> bool {
        true
    }

    /// Prepares what the backend builds per kernel (GPU: the compute pipelines) for the ops
    /// `run` issues, without computing them; the model calls it once at load with one forward.
    /// The default (the CPU backend) does nothing and does not call `run`.
    fn precompile(&self, run: &mut dyn FnMut() -> Result<()>) -> Result<()> {
        let _ = run;
        Ok(())
    }

    // ---- profiling -------------------------------------------------------------------------------
    /// Marks the start of a named stage (trunk, neck, fuser, decoder …) for timing.
    fn mark(&self, _label: &str) {}
    /// Waits for all submitted work.
    fn sync(&self) -> Result<()> {
        Ok(())
    }
}
