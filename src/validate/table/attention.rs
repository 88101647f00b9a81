use super::*;
use crate::backend::*;
use crate::gpu::device::AttnChoice;

pub(super) fn cases(full: bool) -> Vec<Case> {
    let mut v = vec![
        // attention
        attn_case(5, 64, 2, 24, false, false, None, 1e-5),
        attn_case(3, 37, 3, 8, false, false, None, 1e-5),
        attn_case(8, 64, 2, 32, true, true, Some(4), 1e-5),
        attn_case(4, 64, 4, 16, true, true, None, 1e-5),
        attn_case(4, 64, 16, 4, false, true, Some(2), 1e-5),
        attn_case(2, 36, 1, 24, false, false, None, 1e-5),
        attn_case(1, 256, 2, 24, false, false, None, 1e-5),
        attn_case(1, 1031, 1, 48, false, false, None, 1e-4),
        attn_case(1, 2048, 1, 72, true, true, None, 1e-4),
    ];
    // Long key streams at the model's head dim 72 and at 128 (llvmpipe's loop limit for the
    // tile kernels' element loops).
    for (h, d) in [(2usize, 72usize), (1, 128)] {
        v.push(
            case(
                Op::cross(h, d, false),
                uniform(&[&[1, 40, h * d], &[1, 4096, 2 * h * d]]),
            )
            .tol(1e-4),
        );
    }
    v.push(
        case(
            Op::cross(8, 16, false),
            uniform(&[&[2, 9, 128], &[2, 4096, 256]]),
        )
        .tol(1e-4)
        .note("token→image"),
    );
    v.push(
        case(
            Op::cross(8, 16, false),
            uniform(&[&[2, 4096, 128], &[2, 9, 256]]),
        )
        .note("image→token"),
    );
    // Windowed attention on un-partitioned grids: the small config's real shapes (Hiera
    // stages at 512², the fuser's double grid with its shift), then padding and odd grids.
    v.push(WinCase::new(1, (128, 128, 8), 1, 24).case());
    v.push(WinCase::new(1, (128, 128, 8), 2, 24).q_pool(true).case());
    v.push(WinCase::new(1, (32, 32, 6), 4, 24).pad(true).case());
    v.push(
        WinCase::new(1, (32, 64, 8), 8, 32)
            .shift(4)
            .fuser(true)
            .mask(true)
            .case(),
    );
    v.push(
        WinCase::new(2, (32, 32, 8), 16, 16)
            .shift(4)
            .fuser(true)
            .mask(true)
            .case(),
    );
    v.push(
        WinCase::new(2, (13, 10, 4), 3, 8)
            .shift(1)
            .mask(true)
            .pad(true)
            .case(),
    );
    v.push(WinCase::new(3, (11, 9, 5), 2, 12).fuser(true).case());
    v.push(
        WinCase::new(1, (12, 20, 4), 1, 20)
            .shift(2)
            .q_pool(true)
            .case(),
    );
    if full {
        // The official model's real shapes (1024² input, B = 1).
        v.push(attn_case(64, 64, 2, 72, false, false, None, 1e-5));
        v.push(attn_case(16, 256, 8, 72, false, false, None, 1e-5));
        v.push(attn_case(1, 4096, 8, 72, false, false, None, 1e-4));
        v.push(attn_case(128, 64, 8, 32, true, true, Some(128), 1e-5));
        v.push(attn_case(64, 64, 64, 4, false, true, Some(64), 1e-5));
        // Hiera-L at 1024²: stage 0 (256², window 8, 2 heads of 72), the stage-1 q-pool block,
        // stage 2 (64², window 16); the fuser's double grid (64×128, shift 4, mask).
        v.push(WinCase::new(1, (256, 256, 8), 2, 72).case());
        v.push(WinCase::new(1, (256, 256, 8), 4, 72).q_pool(true).case());
        v.push(WinCase::new(1, (64, 64, 16), 8, 72).case());
        v.push(
            WinCase::new(1, (64, 128, 8), 8, 32)
                .shift(4)
                .fuser(true)
                .mask(true)
                .case(),
        );
    }
    v
}

/// An attention case on `g` groups of `n` tokens (packed qkv), dot or cosine attention, with
/// 1-D RoPE and a mask over `mask` windows if asked.
#[allow(clippy::too_many_arguments)]
pub fn attn_case(
    g: usize,
    n: usize,
    heads: usize,
    dh: usize,
    cosine: bool,
    rope: bool,
    mask: Option<usize>,
    tol: f64,
) -> Case {
    let mut inputs = vec![inp(&[g, n, 3 * heads * dh])];
    if cosine {
        inputs.push(inp_d(&[heads], Dist::Uniform(1.0, 5.5)));
    }
    if let Some(nw) = mask {
        inputs.push(inp_d(&[nw, n, n], Dist::Mask));
    }
    let op = Op::Attention {
        heads,
        dh,
        cosine,
        rope: rope.then(|| test_rope(dh)),
        mask: mask.is_some(),
        scale: 1.0 / (dh as f32).sqrt(),
    };
    case(op, inputs).tol(tol)
}

/// A windowed-attention case on a `(B, h, w)` grid with window `ws`: Hiera-style (dot, no
/// RoPE) by default or fuser-style (cosine + RoPE); `mask` adds a mask over every window,
/// `pad` reads the padded tokens from a pad row, `q_pool` max-pools q onto the 2×-pooled grid
/// with half the window. Tolerance 1e-5 unless set.
#[derive(Clone, Debug)]
pub struct WinCase {
    batch: usize,
    grid: (usize, usize, usize),
    heads: usize,
    dh: usize,
    shift: usize,
    fuser: bool,
    mask: bool,
    pad: bool,
    q_pool: bool,
    tol: f64,
}

impl WinCase {
    /// `batch` grids `(h, w, ws)` with `heads` heads of `dh`.
    pub fn new(batch: usize, grid: (usize, usize, usize), heads: usize, dh: usize) -> Self {
        WinCase {
            batch,
            grid,
            heads,
            dh,
            shift: 0,
            fuser: false,
            mask: false,
            pad: false,
            q_pool: false,
            tol: 1e-5,
        }
    }
    pub fn shift(self, shift: usize) -> Self {
        WinCase { shift, ..self }
    }
    pub fn fuser(self, fuser: bool) -> Self {
        WinCase { fuser, ..self }
    }
    pub fn mask(self, mask: bool) -> Self {
        WinCase { mask, ..self }
    }
    pub fn pad(self, pad: bool) -> Self {
        WinCase { pad, ..self }
    }
    pub fn q_pool(self, q_pool: bool) -> Self {
        WinCase { q_pool, ..self }
    }
    pub fn tol(self, tol: f64) -> Self {
        WinCase { tol, ..self }
    }
    pub fn case(self) -> Case {
        let WinCase {
            batch,
            grid: (h, w, ws),
            heads,
            dh,
            fuser,
            ..
        } = self;
        let kv = WinGrid { h, w, ws };
        let q = if self.q_pool { kv.pooled() } else { kv };
        let nw = h.div_ceil(ws) * w.div_ceil(ws);
        let mut inputs = vec![inp(&[batch, h, w, 3 * heads * dh])];
        if fuser {
            inputs.push(inp_d(&[heads], Dist::Uniform(1.0, 5.5)));
        }
        if self.mask {
            inputs.push(inp_d(&[nw, q.ws * q.ws, ws * ws], Dist::Mask));
        }
        if self.pad {
            inputs.push(inp(&[3 * heads * dh]));
        }
        let rope = fuser.then(|| Rope {
            inv_freq: crate::rope::inv_freq(10000.0, dh).into(),
            offset_even: 0.0,
            offset_odd: 0.1,
        });
        let op = Op::WindowAttention(WinAttnOp {
            heads,
            dh,
            cosine: fuser,
            rope,
            mask: self.mask,
            batch,
            q,
            kv,
            shift: self.shift,
            pad: self.pad,
            q_pool: self.q_pool,
        });
        case(op, inputs).tol(self.tol)
    }
}

/// Key streams at an attention kernel's loop-limit bound on CPU adapters at head dim `dh`:
/// for the subgroup kernel ([`crate::kernels::attention::sg_max_keys`]) keys read straight from
/// K and keys prepared (RoPE), for the scalar kernel
/// ([`crate::kernels::attention::scalar_max_keys`]) dot attention; per stream the longest it
/// takes (a loop budget that undercounts would stop it early and fail) and one tile more
/// (refused).
pub fn long_stream_cases(a: AttnChoice, dh: usize) -> Vec<Case> {
    use crate::kernels::attention::{keys_per_tile, scalar_max_keys, sg_max_keys};
    let streams = match a {
        AttnChoice::Subgroup => vec![
            (sg_max_keys(dh, false), 32, false),
            (sg_max_keys(dh, true), 32, true),
        ],
        AttnChoice::Scalar => vec![(scalar_max_keys(dh), keys_per_tile(dh), false)],
        _ => vec![],
    };
    let mut v = Vec::new();
    for (max, tile, rope) in streams {
        for nk in [max, max + tile] {
            v.push(
                case(
                    Op::cross(1, dh, rope),
                    uniform(&[&[1, 8, dh], &[1, nk, 2 * dh]]),
                )
                .tol(1e-4),
            );
        }
    }
    v
}
