//! Variants of a case: each GEMM, attention and copy kernel forced, f16 weights, conv weights
//! uploaded dense; with the f16 kernels' error bounds.

use super::runner::weight_dtype;
use super::{attn_head_dim, gemm_dims, Case, Family, Op, WinAttnOp};
use crate::backend::Act;
use crate::gpu::device::{AttnChoice, GemmChoice};

/// The coop GEMM's bound against the f32 reference. Rounding A and B to f16 (unit roundoff
/// u = 2⁻¹¹) perturbs each product a·b by a relative ≤ 2u, RMS √(2/3)·u for independent
/// round-offs; over a K-term sum of random-signed products the perturbation and the result
/// both grow as √K, so the normwise relative error stays ≈ √(2/3)·u ≈ 4.0e-4 at any K (bias
/// and residual only shrink it; GELU's slope is ≤ 1.13). The bound is 4u = 2⁻⁹ ≈ 1.95e-3.
pub const COOP_F32_TOL: f64 = 1.0 / 512.0;

/// The f16-weight kernels' bound against the f32 reference. Only the weight is rounded to f16
/// (unit roundoff u = 2⁻¹¹; the activations and the f32 accumulation are exact as in the f32
/// kernels): each product a·b becomes a·b·(1+δ), |δ| ≤ u, RMS u/√3 for uniform round-off,
/// so by the argument of [`COOP_F32_TOL`] the normwise relative error is ≈ u/√3 ≈ 2.8e-4 at
/// any K. The bound is 2u = 2⁻¹⁰ ≈ 9.8e-4. Against the reference computed on the f16-rounded
/// weight, the f32 kernels' own tolerance applies unchanged (1e-5: the weight is converted
/// exactly, f16 → f32).
pub const F16W_F32_TOL: f64 = 1.0 / 1024.0;

/// The coop attention's bound against the f32 reference for `op` (an attention op). The kernel
/// rounds the scaled q, the (normalised) k, the weights p = exp(s − m) and v to f16 (unit
/// roundoff u = 2⁻¹¹, RMS u/√3 per uniform round-off); the softmax state and both products
/// accumulate in f32. A logit s = Σᵢ qᵢkᵢ moves by δs = Σᵢ qᵢkᵢ(εqᵢ + εkᵢ), RMS u·√(2/3)·S with
/// S = ‖q∘k‖₂; each weight then moves by a relative δs + εp and each value by εv, and the output
/// o = Σⱼ wⱼvⱼ by a relative ≈ √(RMS(δs)² + 2u²/3) (the weights' errors average like the
/// values). For the validation inputs (q, k, v uniform in [−1, 1)): dot attention with scale
/// 1/√dh has S ≈ 1/3; cosine attention S ≈ λ/√dh with λ = exp(min(ls, ln 100)) ≤ 100. The
/// bound is 4× that estimate: 4u·√((2/3)·S² + 2/3) (dot: 1.7e-3; cosine dh 32: 2.8e-2).
pub fn attn_coop_tol(op: &Op) -> f64 {
    let u = 1.0 / 2048.0;
    let (cosine, dh) = match op {
        Op::Attention { cosine, dh, .. } | Op::WindowAttention(WinAttnOp { cosine, dh, .. }) => {
            (*cosine, *dh)
        }
        Op::CrossAttention { dh, .. } => (false, *dh),
        _ => return 0.0,
    };
    let s = if cosine {
        100.0 / (dh as f64).sqrt()
    } else {
        1.0 / 3.0
    };
    4.0 * u * ((2.0 / 3.0) * s * s + 2.0 / 3.0).sqrt()
}

/// Both copy kernels for every permute of `base` (labels prefixed `[copy tiled]` /
/// `[copy rows]`): the adapter runs one of them by default, so each is validated on every
/// adapter.
pub fn copy_variants(base: &[Case]) -> Vec<Case> {
    let mut v = Vec::new();
    for c in base.iter().filter(|c| matches!(c.op, Op::Permute(_))) {
        for tiled in [true, false] {
            let mut f = c.clone();
            f.label = format!(
                "[copy {}] {}",
                if tiled { "tiled" } else { "rows" },
                c.label
            );
            f.tiled_copy = Some(tiled);
            v.push(f);
        }
    }
    v
}

/// `c` with GEMM variant `g` forced (label prefixed with the variant); the coop variant gets
/// the f16 tolerance against the f32 reference and keeps `c.tol` against the f16-rounded one.
pub fn forced(c: &Case, g: GemmChoice) -> Case {
    let mut f = c.clone();
    f.label = format!("[{}] {}", g.name(), c.label);
    f.gemm = Some(g);
    if g == GemmChoice::Coop {
        f.f16_emulated_tol = Some(c.tol);
        f.tol = COOP_F32_TOL;
    }
    f
}

/// `c` (an attention case) with attention variant `a` forced (label prefixed `[attn NAME]`);
/// the coop variant gets the f16 bound [`attn_coop_tol`] (or `c.tol`, if larger).
pub fn attn_forced(c: &Case, a: AttnChoice) -> Case {
    let mut f = c.clone();
    f.label = format!("[attn {}] {}", a.name(), c.label);
    f.attn = Some(a);
    if a == AttnChoice::Coop {
        f.tol = c.tol.max(attn_coop_tol(&c.op));
    }
    f
}

/// Every attention case of `base` once per forced attention variant.
pub fn attn_variants(base: &[Case]) -> Vec<Case> {
    let mut v = Vec::new();
    for (_, a) in AttnChoice::ALL {
        for c in base
            .iter()
            .filter(|c| c.attn.is_none() && attn_head_dim(&c.op).is_some())
        {
            v.push(attn_forced(c, a));
        }
    }
    v
}

/// `c` with its weight (input 1) stored as f16 (label prefixed `[f16w]`): bounded by
/// [`F16W_F32_TOL`] (or the coop bound, if larger) against the f32 reference and by `c.tol`
/// against the reference on the f16-rounded operands.
///
/// A sigmoid output without a residual gets 4× the bound: σ'(y)/σ(y) = 1 − σ(y) ≤ 1, so the
/// output's relative error is the pre-activation's *absolute* error |Δy| (not its relative
/// one), ≈ u/√3 · ‖x ⊙ w‖ per output; the table's sigmoid head (weights at a trained head's
/// scale, ‖x ⊙ w‖ ≈ 1.3) has |Δy| ≈ 3.8e-4 RMS, so with few outputs 2u is only ≈ 2.6σ and
/// 8u ≈ 10σ.
pub fn f16_weight(c: &Case) -> Case {
    let mut f = c.clone();
    f.label = format!("[f16w] {}", c.label);
    f.f16_weight = true;
    if f.f16_emulated_tol.is_none() {
        f.f16_emulated_tol = Some(c.tol);
    }
    let sigmoid_out = matches!(
        c.op,
        Op::Linear {
            act: Act::Sigmoid,
            residual: false,
            ..
        } | Op::LayerNormLinear {
            act: Act::Sigmoid,
            residual: false,
            ..
        }
    );
    f.tol = c
        .tol
        .max(F16W_F32_TOL * if sigmoid_out { 4.0 } else { 1.0 });
    f
}

/// The f16-weight rows of a table: every linear GEMM case (automatic and each forced variant
/// already in `all`) and every convolution (automatic, and forced `tiled` / `subgroup`, the
/// two conv kernels).
pub fn f16_weight_cases(all: &[Case]) -> Vec<Case> {
    let mut v = Vec::new();
    for c in all {
        match c.op {
            Op::Linear { .. } | Op::LayerNormLinear { .. } => v.push(f16_weight(c)),
            Op::Conv2d { .. } | Op::ConvT2x2 { .. } if c.gemm.is_none() => {
                v.push(f16_weight(c));
                for g in [GemmChoice::Tiled, GemmChoice::Subgroup] {
                    v.push(f16_weight(&forced(c, g)));
                }
            }
            _ => {}
        }
    }
    v
}

/// The dense-weight rows of a table: every conv2d whose weight the model stores packed
/// ([`crate::kernels::conv::stores_packed`]: a spatial kernel, or f16; automatic, forced and
/// f16-weight rows alike) once more with its weight uploaded dense, so conv2d runs the on-device
/// pack (`conv_pack`, f32 and f16) before the product.
pub fn dense_weight_cases(all: &[Case]) -> Vec<Case> {
    all.iter()
        .filter(|c| {
            matches!(c.op, Op::Conv2d { .. })
                && c.inputs
                    .get(1)
                    .is_some_and(|w| crate::kernels::conv::stores_packed(&w.shape, weight_dtype(c)))
        })
        .map(|c| {
            let mut d = c.clone();
            d.label = format!("[dense w] {}", c.label);
            d.dense_weight = true;
            d
        })
        .collect()
}

/// Whether variant `g` can serve `c`'s shape at all (on an adapter that has it): the subgroup,
/// SIMT and direct kernels need K % 4 == 0 and, for B (K, N), N % 4 == 0; tiled and coop take any
/// shape.
fn variant_fits(c: &Case, g: GemmChoice) -> bool {
    let Some((_, n, k, tb)) = gemm_dims(&c.op, &c.inputs) else {
        return false;
    };
    match g {
        GemmChoice::Tiled | GemmChoice::Coop => true,
        GemmChoice::Subgroup => k % 4 == 0 && (tb || n % 4 == 0),
        GemmChoice::Simt | GemmChoice::Direct => k % 4 == 0 && (tb || n % 4 == 0),
    }
}

/// Every GEMM case of `base` once per forced variant that fits its shape.
pub fn gemm_variants(base: &[Case]) -> Vec<Case> {
    let mut v = Vec::new();
    for (_, g) in GemmChoice::ALL {
        for c in base.iter().filter(|c| c.family() == Family::Gemm) {
            if variant_fits(c, g) {
                v.push(forced(c, g));
            }
        }
    }
    v
}
