//! The ops under test: their static parameters, how each runs on a backend, its kernel family
//! and its label (from the parameters and the input shapes).

use super::Input;
use crate::backend::*;
use crate::error::Result;

/// An op with its static parameters; inputs come separately.
#[derive(Clone, Debug)]
pub enum Op {
    Linear {
        act: Act,
        bias: bool,
        residual: bool,
    },
    Matmul {
        trans_b: bool,
        alpha: f32,
    },
    /// `linear(layer_norm(x, γ, β, eps), w, …)` (`Backend::layer_norm_linear`). Inputs: x,
    /// weight [, bias] [, residual], γ, β (the weight stays input 1, as in `Linear`).
    LayerNormLinear {
        eps: f32,
        act: Act,
        bias: bool,
        residual: bool,
    },
    Unary(Act),
    Binary(BinOp),
    Affine(f32, f32),
    Softmax,
    LayerNorm(f32),
    LayerNorm2d(f32, Act),
    /// Inputs: x, weight [, bias] [, residual].
    Conv2d {
        stride: usize,
        pad: usize,
        bias: bool,
        residual: bool,
    },
    /// Inputs: x, weight [, bias] [, residual].
    ConvT2x2 {
        bias: bool,
        residual: bool,
    },
    Resize {
        oh: usize,
        ow: usize,
        mode: Interp,
    },
    UpsampleMask(MaskUpsample),
    MaxPool2x2,
    WindowPartition {
        ws: usize,
        shift: usize,
    },
    WindowUnpartition(Windows),
    Permute(Vec<usize>),
    Narrow {
        axis: usize,
        start: usize,
        len: usize,
    },
    Concat {
        axis: usize,
    },
    /// `times` copies of the one input concatenated along axis 0 (a broadcast copy on the GPU).
    Repeat {
        times: usize,
    },
    /// Inputs: qkv packed `(G, N, 3·h·d)` [, logit_scale (h)] [, mask (nW, N, N)].
    Attention {
        heads: usize,
        dh: usize,
        cosine: bool,
        rope: Option<Rope>,
        mask: bool,
        scale: f32,
    },
    WindowAttention(WinAttnOp),
    /// Inputs: q `(G, Nq, h·d)`, kv packed `(G, Nk, 2·h·d)`; `rope`: 1-D RoPE (base 10000) at
    /// the query and key indices.
    CrossAttention {
        heads: usize,
        dh: usize,
        rope: bool,
    },
    Select(MaskSelect),
}

/// Windowed attention on un-partitioned grids (`Backend::window_attention`). Inputs: qkv
/// packed `(B, kv.h, kv.w, 3·h·d)` (with `q_pool`, q is its 2×2 max-pool on the grid `q`)
/// [, logit_scale (h)] [, mask (nW, Nq, Nk)] [, pad row (3·h·d)].
#[derive(Clone, Debug)]
pub struct WinAttnOp {
    pub heads: usize,
    pub dh: usize,
    pub cosine: bool,
    pub rope: Option<Rope>,
    pub mask: bool,
    pub batch: usize,
    pub q: WinGrid,
    pub kv: WinGrid,
    pub shift: usize,
    pub pad: bool,
    pub q_pool: bool,
}

/// LayerNorm parameters from inputs `i` (γ) and `i + 1` (β).
fn ln<T>(x: &[T], i: usize, eps: f32) -> Ln<'_, T> {
    Ln {
        g: &x[i],
        b: &x[i + 1],
        eps,
    }
}

impl Op {
    /// The optional bias and residual inputs of a linear or conv op (they follow inputs 0 and
    /// 1); none for the other ops.
    fn bias_residual<'t, T>(&self, x: &'t [T]) -> (Option<&'t T>, Option<&'t T>) {
        let (bias, residual) = match *self {
            Op::Linear { bias, residual, .. }
            | Op::LayerNormLinear { bias, residual, .. }
            | Op::Conv2d { bias, residual, .. }
            | Op::ConvT2x2 { bias, residual } => (bias, residual),
            _ => (false, false),
        };
        let b = bias.then(|| &x[2]);
        let r = residual.then(|| &x[2 + bias as usize]);
        (b, r)
    }

    /// The kernel family this op belongs to.
    pub fn family(&self) -> Family {
        match self {
            Op::Linear { .. } | Op::Matmul { .. } | Op::LayerNormLinear { .. } => Family::Gemm,
            Op::Unary(_) | Op::Affine(..) | Op::Softmax => Family::Elementwise,
            Op::Binary(_) => Family::Binary,
            Op::LayerNorm(_) | Op::LayerNorm2d(..) => Family::Norm,
            Op::Conv2d { .. } | Op::ConvT2x2 { .. } => Family::Conv,
            Op::Resize { .. } | Op::UpsampleMask { .. } => Family::Resize,
            Op::MaxPool2x2
            | Op::WindowPartition { .. }
            | Op::WindowUnpartition { .. }
            | Op::Permute(_)
            | Op::Narrow { .. }
            | Op::Concat { .. }
            | Op::Repeat { .. } => Family::Layout,
            Op::Attention { .. } | Op::WindowAttention { .. } | Op::CrossAttention { .. } => {
                Family::Attention
            }
            Op::Select(_) => Family::Select,
        }
    }

    /// The case label of this op on `inputs`: the op, its parameters and the input shapes.
    pub fn label(&self, inputs: &[Input]) -> String {
        let sh = |j: usize| dims(&inputs[j].shape);
        let last = |j: usize| inputs[j].shape.last().copied().unwrap_or(1);
        let extras = |bias: bool, residual: bool| {
            format!(
                "{}{}",
                if bias { " +b" } else { "" },
                if residual { " +res" } else { "" }
            )
        };
        match self {
            Op::Linear {
                act,
                bias,
                residual,
            }
            | Op::LayerNormLinear {
                act,
                bias,
                residual,
                ..
            } => {
                let w = &inputs[1].shape;
                format!(
                    "{}{}linear {}·{}{}{}",
                    if matches!(self, Op::LayerNormLinear { .. }) {
                        "ln+"
                    } else {
                        ""
                    },
                    if w.len() == 3 { "grouped " } else { "" },
                    sh(0),
                    w[w.len() - 2],
                    act_name(*act),
                    extras(*bias, *residual)
                )
            }
            Op::Matmul { trans_b, alpha } => format!(
                "matmul {}·{}{}{}",
                sh(0),
                sh(1),
                if *trans_b { "ᵀ" } else { "" },
                if *alpha != 1.0 {
                    format!(" α{alpha}")
                } else {
                    String::new()
                }
            ),
            Op::Unary(u) => format!("{} {}", format!("{u:?}").to_lowercase(), sh(0)),
            Op::Binary(o) => {
                let sym = match o {
                    BinOp::Add => "+",
                    BinOp::Sub => "-",
                    BinOp::Mul => "·",
                };
                let name = format!("{o:?}").to_lowercase();
                format!("{name} {} {sym} {}", sh(0), sh(1))
            }
            Op::Affine(s, b) => format!("affine {} ·{s} {b:+}", sh(0)),
            Op::Softmax => format!("softmax {}", sh(0)),
            Op::LayerNorm(eps) => format!("layer_norm {} eps{eps:e}", sh(0)),
            Op::LayerNorm2d(eps, act) => {
                format!("layer_norm2d {}{} eps{eps:e}", sh(0), act_name(*act))
            }
            Op::Conv2d {
                stride,
                pad,
                bias,
                residual,
            } => {
                let w = &inputs[1].shape;
                format!(
                    "conv2d {}x{} s{stride} p{pad} {}→{}{}",
                    w[2],
                    w[3],
                    sh(0),
                    w[0],
                    extras(*bias, *residual)
                )
            }
            Op::ConvT2x2 { bias, residual } => format!(
                "convT2x2 {}→{}{}",
                sh(0),
                inputs[1].shape[1],
                extras(*bias, *residual)
            ),
            Op::Resize { oh, ow, mode } => {
                let m = match mode {
                    Interp::Bilinear {
                        align_corners: false,
                    } => "bilinear",
                    Interp::Bilinear {
                        align_corners: true,
                    } => "bilinear ac",
                    Interp::Bicubic => "bicubic",
                    Interp::Nearest => "nearest",
                };
                format!("{m} {}→{oh}x{ow}", sh(0))
            }
            Op::UpsampleMask(MaskUpsample {
                square: s,
                crop: (ch, cw),
                out: (oh, ow),
                post,
            }) => format!(
                "upsample_mask {} →{s} crop {ch}x{cw} →{oh}x{ow} {}",
                sh(0),
                match post {
                    MaskPost::None => "logits".to_string(),
                    MaskPost::Sigmoid => "sigmoid".to_string(),
                    MaskPost::Threshold(t) => format!("> {t}"),
                }
            ),
            Op::MaxPool2x2 => format!("maxpool {}", sh(0)),
            Op::WindowPartition { ws, shift } => {
                format!("window_partition {} ws{ws}{}", sh(0), shift_name(*shift))
            }
            Op::WindowUnpartition(Windows {
                grid: WinGrid { h, w, ws },
                shift,
                ..
            }) => format!(
                "window_unpartition {} → {h}x{w} ws{ws}{}",
                sh(0),
                shift_name(*shift)
            ),
            Op::Permute(p) => format!("permute {} {p:?}", sh(0)),
            Op::Narrow { axis, start, len } => {
                format!("narrow {} axis{axis} {start}..{}", sh(0), start + len)
            }
            Op::Concat { axis } => {
                let parts: Vec<String> = (0..inputs.len()).map(sh).collect();
                format!("concat {} axis{axis}", parts.join(" + "))
            }
            Op::Repeat { times } => format!("concat {times} copies of {} axis0", sh(0)),
            Op::Attention {
                heads,
                dh,
                cosine,
                rope,
                mask,
                ..
            } => {
                let s = &inputs[0].shape;
                format!(
                    "G{} N{} h{heads} d{dh}{}{}{}",
                    s[0],
                    s[1],
                    if *cosine { " cos" } else { " dot" },
                    if rope.is_some() { " rope" } else { "" },
                    if *mask { " mask" } else { "" }
                )
            }
            Op::WindowAttention(a) => format!(
                "windows B{} {}x{} ws{}{}{} h{} d{}{}{}{}{}",
                a.batch,
                a.kv.h,
                a.kv.w,
                a.kv.ws,
                shift_name(a.shift),
                if a.q_pool { " q-pool" } else { "" },
                a.heads,
                a.dh,
                if a.cosine { " cos" } else { " dot" },
                if a.rope.is_some() { " rope" } else { "" },
                if a.mask { " mask" } else { "" },
                if a.pad { " pad-row" } else { "" },
            ),
            Op::CrossAttention { heads, dh, rope } => {
                let (q, kv) = (&inputs[0].shape, &inputs[1].shape);
                format!(
                    "cross {}x{} vs {} h{heads} d{dh}{}",
                    q[0],
                    q[1],
                    kv[1],
                    if *rope { " rope" } else { "" }
                )
            }
            Op::Select(mode) => format!(
                "select {} {} samples x{}",
                format!("{mode:?}").to_lowercase(),
                inputs[0].shape[0],
                last(0)
            ),
        }
    }
    /// Runs the op on any backend. Multi-output ops return every output.
    pub fn apply<B: Backend>(&self, be: &B, x: &[B::Tensor]) -> Result<Vec<B::Tensor>> {
        let (b, r) = self.bias_residual(x);
        Ok(match self {
            Op::Linear { act, .. } => vec![be.linear(&x[0], &x[1], b, *act, r)?],
            Op::Matmul { trans_b, alpha } => vec![be.matmul(&x[0], &x[1], *trans_b, *alpha)?],
            Op::LayerNormLinear { eps, act, .. } => {
                let ln = ln(x, x.len() - 2, *eps);
                vec![be.layer_norm_linear(&x[0], &ln, &x[1], b, *act, r)?]
            }
            Op::Unary(u) => vec![be.unary(&x[0], *u)?],
            Op::Binary(o) => vec![be.binary(&x[0], &x[1], *o)?],
            Op::Affine(s, b) => vec![be.affine(&x[0], *s, *b)?],
            Op::Softmax => vec![be.softmax(&x[0])?],
            Op::LayerNorm(eps) => vec![be.layer_norm(&x[0], &ln(x, 1, *eps))?],
            Op::LayerNorm2d(eps, act) => vec![be.layer_norm2d(&x[0], &ln(x, 1, *eps), *act)?],
            Op::Conv2d { stride, pad, .. } => {
                vec![be.conv2d(&x[0], &ConvSpec::new(&x[1], b, *stride, *pad), r)?]
            }
            Op::ConvT2x2 { .. } => vec![be.conv_transpose2x2(&x[0], &x[1], b, r)?],
            Op::Resize { oh, ow, mode } => vec![be.resize(&x[0], *oh, *ow, *mode)?],
            Op::UpsampleMask(m) => vec![be.upsample_mask(&x[0], m)?],
            Op::MaxPool2x2 => vec![be.maxpool2x2(&x[0])?],
            Op::WindowPartition { ws, shift } => vec![be.window_partition(&x[0], *ws, *shift)?],
            Op::WindowUnpartition(win) => vec![be.window_unpartition(&x[0], *win)?],
            Op::Permute(p) => vec![be.permute(&x[0], p)?],
            Op::Narrow { axis, start, len } => vec![be.narrow(&x[0], *axis, *start, *len)?],
            Op::Concat { axis } => {
                let r: Vec<&B::Tensor> = x.iter().collect();
                vec![be.concat(&r, *axis)?]
            }
            Op::Repeat { times } => vec![be.concat(&vec![&x[0]; *times], 0)?],
            Op::Attention {
                heads,
                dh,
                cosine,
                rope,
                mask,
                scale,
            } => {
                let w = heads * dh;
                let ls_idx = 1;
                let mask_idx = if *cosine { 2 } else { 1 };
                let spec = AttnSpec {
                    reduced: false,
                    heads: *heads,
                    head_dim: *dh,
                    scale: if *cosine {
                        AttnScale::Cosine {
                            logit_scale: &x[ls_idx],
                        }
                    } else {
                        AttnScale::Dot(*scale)
                    },
                    rope: rope.clone(),
                    mask: if *mask { Some(&x[mask_idx]) } else { None },
                };
                vec![be.attention(Qkv::packed(&x[0], w), &spec)?]
            }
            Op::WindowAttention(a) => {
                let WinAttnOp {
                    heads,
                    dh,
                    cosine,
                    mask,
                    pad,
                    ..
                } = a;
                let w = heads * dh;
                let mut i = 1;
                let mut next = |on: bool| {
                    let r = on.then_some(i);
                    i += on as usize;
                    r
                };
                let (ls_idx, mask_idx, pad_idx) = (next(*cosine), next(*mask), next(*pad));
                let spec = AttnSpec {
                    reduced: false,
                    heads: *heads,
                    head_dim: *dh,
                    scale: match ls_idx {
                        Some(l) => AttnScale::Cosine { logit_scale: &x[l] },
                        None => AttnScale::Dot(1.0 / (*dh as f32).sqrt()),
                    },
                    rope: a.rope.clone(),
                    mask: mask_idx.map(|m| &x[m]),
                };
                let win = WindowAttn {
                    batch: a.batch,
                    q: a.q,
                    kv: a.kv,
                    shift: a.shift,
                    q_pool: a.q_pool,
                    pad: pad_idx.map(|p| &x[p]),
                };
                vec![be.window_attention(Qkv::packed(&x[0], w), &spec, &win)?]
            }
            Op::CrossAttention { heads, dh, rope } => {
                let w = heads * dh;
                let spec = AttnSpec {
                    reduced: false,
                    heads: *heads,
                    head_dim: *dh,
                    scale: AttnScale::Dot(1.0 / (*dh as f32).sqrt()),
                    rope: rope.then(|| test_rope(*dh)),
                    mask: None,
                };
                vec![be.attention(
                    Qkv::new(
                        Cols::new(&x[0], 0, w),
                        Cols::new(&x[1], 0, w),
                        Cols::new(&x[1], w, w),
                    ),
                    &spec,
                )?]
            }
            Op::Select(mode) => {
                let opts = SelectOpts::new(0.05, 0.98, *mode);
                let s = be.select_masks(&x[0], &x[1], opts)?;
                vec![s.selected, s.stability, s.index]
            }
        })
    }
}

/// One-line constructors for the table (fields in declaration order).
#[allow(clippy::too_many_arguments)]
impl Op {
    pub fn linear(act: Act, bias: bool, residual: bool) -> Op {
        Op::Linear {
            act,
            bias,
            residual,
        }
    }
    pub fn ln_linear(eps: f32, act: Act, bias: bool, residual: bool) -> Op {
        Op::LayerNormLinear {
            eps,
            act,
            bias,
            residual,
        }
    }
    pub fn matmul(trans_b: bool, alpha: f32) -> Op {
        Op::Matmul { trans_b, alpha }
    }
    pub fn conv(stride: usize, pad: usize, bias: bool, residual: bool) -> Op {
        Op::Conv2d {
            stride,
            pad,
            bias,
            residual,
        }
    }
    pub fn convt(bias: bool, residual: bool) -> Op {
        Op::ConvT2x2 { bias, residual }
    }
    pub fn resize(oh: usize, ow: usize, mode: Interp) -> Op {
        Op::Resize { oh, ow, mode }
    }
    /// [`MaskUpsample::new`] as an op.
    pub fn upsample_mask(
        square: usize,
        crop: (usize, usize),
        out: (usize, usize),
        post: MaskPost,
    ) -> Op {
        Op::UpsampleMask(MaskUpsample::new(square, crop, out, post))
    }
    /// [`Windows::new`] as an op.
    pub fn window_unpartition(batch: usize, grid: (usize, usize, usize), shift: usize) -> Op {
        Op::WindowUnpartition(Windows::new(batch, grid, shift))
    }
    pub fn narrow(axis: usize, start: usize, len: usize) -> Op {
        Op::Narrow { axis, start, len }
    }
    pub fn cross(heads: usize, dh: usize, rope: bool) -> Op {
        Op::CrossAttention { heads, dh, rope }
    }
}

/// The kernel family of an op (the validation table's first column).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Family {
    Gemm,
    Elementwise,
    Binary,
    Norm,
    Conv,
    Resize,
    Layout,
    Attention,
    Select,
}

impl Family {
    pub fn name(self) -> &'static str {
        match self {
            Family::Gemm => "gemm",
            Family::Elementwise => "elementwise",
            Family::Binary => "binary",
            Family::Norm => "norm",
            Family::Conv => "conv",
            Family::Resize => "resize",
            Family::Layout => "layout",
            Family::Attention => "attention",
            Family::Select => "select",
        }
    }
}

/// (m, n, k, trans_b) of a GEMM op, `None` for other ops.
pub(super) fn gemm_dims(op: &Op, inputs: &[Input]) -> Option<(usize, usize, usize, bool)> {
    match op {
        Op::Linear { .. } | Op::LayerNormLinear { .. } => {
            let (_, m, n, k) = crate::shape::linear_dims(&inputs[0].shape, &inputs[1].shape);
            Some((m, n, k, true))
        }
        Op::Matmul { trans_b, .. } => {
            let a = &inputs[0].shape;
            let b = &inputs[1].shape;
            Some((a[1], if *trans_b { b[1] } else { b[2] }, a[2], *trans_b))
        }
        _ => None,
    }
}

/// The head dim of an attention op, `None` for other ops.
pub fn attn_head_dim(op: &Op) -> Option<usize> {
    match op {
        Op::Attention { dh, .. }
        | Op::WindowAttention(WinAttnOp { dh, .. })
        | Op::CrossAttention { dh, .. } => Some(*dh),
        _ => None,
    }
}

/// The tables' 1-D RoPE for head dim `dh` (base 10000, no offsets).
pub(super) fn test_rope(dh: usize) -> Rope {
    Rope {
        inv_freq: crate::rope::inv_freq(10000.0, dh).into(),
        offset_even: 0.0,
        offset_odd: 0.0,
    }
}

/// `a x b x c` of a shape.
fn dims(s: &[usize]) -> String {
    s.iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join("x")
}

/// ` gelu` etc. (nothing for no activation).
fn act_name(a: Act) -> String {
    match a {
        Act::None => String::new(),
        a => format!(" {}", format!("{a:?}").to_lowercase()),
    }
}

/// ` shiftN` (nothing for no shift).
fn shift_name(shift: usize) -> String {
    if shift > 0 {
        format!(" shift{shift}")
    } else {
        String::new()
    }
}
