//! Kernel validation: every GPU op against the CPU reference on seeded random inputs.
//!
//! One table of cases serves `samatcher validate` (fixed shapes, including the full model's real
//! shapes), the randomized kernel tests (fresh seeds, odd sizes) and `samatcher bench --kernels`.
//! Output buffers are poisoned with NaN before each GPU run; a non-finite GPU value where the
//! reference is finite fails the case.

use crate::gpu::device::{AttnChoice, GemmChoice};

mod bench;
mod op;
mod random;
mod runner;
mod table;
mod variants;

pub use bench::*;
pub use op::*;
pub use random::*;
pub use runner::*;
pub use table::{attn_case, long_stream_cases, WinCase};
pub use variants::*;

/// How to draw an input.
#[derive(Clone, Debug)]
pub enum Dist {
    /// Uniform in `[lo, hi)`.
    Uniform(f32, f32),
    /// A Swin-style mask: 0 or −100.
    Mask,
    /// Values near the stability thresholds (±0.05) and far from them.
    Logits,
}

#[derive(Clone, Debug)]
pub struct Input {
    pub shape: Vec<usize>,
    pub dist: Dist,
}

/// Inputs of `shapes`, each uniform in `[-1, 1)`.
pub fn uniform(shapes: &[&[usize]]) -> Vec<Input> {
    shapes.iter().map(|s| inp(s)).collect()
}

/// An input of `shape`, uniform in `[-1, 1)`.
pub fn inp(shape: &[usize]) -> Input {
    inp_d(shape, Dist::Uniform(-1.0, 1.0))
}

/// An input of `shape` drawn from `dist`.
pub fn inp_d(shape: &[usize], dist: Dist) -> Input {
    Input {
        shape: shape.to_vec(),
        dist,
    }
}

/// One validation case.
#[derive(Clone, Debug)]
pub struct Case {
    /// The op, its parameters and the input shapes (see [`Op::label`]), prefixed by each
    /// variant forced on it (`[coop] …`), plus an optional note.
    pub label: String,
    pub op: Op,
    pub inputs: Vec<Input>,
    /// Bound on ‖gpu − cpu‖₂ / ‖cpu‖₂ ([`crate::numerics::rel_err`] in [`Norm::L2`]).
    pub tol: f64,
    /// A GEMM variant forced for this case (`None`: the adapter's automatic choice). A forced
    /// variant the adapter (or the shape) cannot run is reported `not supported here`.
    pub gemm: Option<GemmChoice>,
    /// An attention variant forced for this case (`None`: the adapter's automatic choice); one
    /// the adapter (or the head dim) cannot run is reported `not supported here`.
    pub attn: Option<AttnChoice>,
    /// For kernels that round their operands to f16 (the coop GEMM): a second bound, against
    /// the CPU reference run on the f16-rounded operands (inputs 0 and 1) with f32 arithmetic.
    pub f16_emulated_tol: Option<f64>,
    /// The weight (input 1 of a linear or conv) is uploaded as f16, as in f16 precision: the
    /// f16-weight build of the kernel runs, and `f16_emulated_tol` bounds the error against the
    /// reference on the f16-rounded weight. Needs `SHADER_F16` (else `not supported here`).
    pub f16_weight: bool,
    /// A conv2d weight (input 1) with a spatial kernel is uploaded dense, as a caller's own
    /// `upload` gives it, so conv2d packs it on the device (`conv_pack`) before the product;
    /// otherwise it is packed on the host as the model's `upload_param` does.
    pub dense_weight: bool,
    /// The copy kernel forced for this case (`Some(true)`: tiled transpose, `Some(false)`:
    /// rows; `None`: the adapter's choice, see `Gpu::tiled_copy`).
    pub tiled_copy: Option<bool>,
    /// Run in the adapter's automatic GEMM variant only, never once per forced variant (the
    /// table's largest GEMMs, 65536 rows or columns: each forced run costs seconds on CPU
    /// adapters).
    pub automatic_only: bool,
}

/// A case of `op` on `inputs` at the f32 kernels' tolerance (1e-5), nothing forced: the kernel
/// family comes from the op ([`Op::family`]), the label from the op and the shapes
/// ([`Op::label`]).
pub fn case(op: Op, inputs: Vec<Input>) -> Case {
    Case {
        label: op.label(&inputs),
        op,
        inputs,
        tol: 1e-5,
        gemm: None,
        attn: None,
        f16_emulated_tol: None,
        f16_weight: false,
        dense_weight: false,
        tiled_copy: None,
        automatic_only: false,
    }
}

impl Case {
    /// The kernel family of the op under test.
    pub fn family(&self) -> Family {
        self.op.family()
    }

    /// [`Family::name`] of the op under test.
    pub fn kernel(&self) -> &'static str {
        self.family().name()
    }

    /// This case with bound `tol` on the normwise relative error.
    pub fn tol(mut self, tol: f64) -> Case {
        self.tol = tol;
        self
    }

    /// This case with `note` (what the shape is, why it is in the table) after its label.
    pub fn note(mut self, note: &str) -> Case {
        self.label = format!("{} ({note})", self.label);
        self
    }

    /// This case run in the automatic GEMM variant only (see [`Case::automatic_only`]).
    pub fn automatic_only(mut self) -> Case {
        self.automatic_only = true;
        self
    }
}

/// The validation table. `full` adds the official model's largest real shapes (memory heavy).
pub fn cases(full: bool) -> Vec<Case> {
    let mut v = table::base_cases(full);
    // Each GEMM variant on the GEMM rows (odd sizes and the model's real shapes), plus a
    // (K×N) matmul with N % 4 == 0 for the SIMT kernel's vec4 B loads.
    let mut g: Vec<Case> = v
        .iter()
        .filter(|c| c.family() == Family::Gemm && !c.automatic_only)
        .cloned()
        .collect();
    g.push(case(
        Op::matmul(false, 1.0),
        uniform(&[&[3, 17, 36], &[3, 36, 20]]),
    ));
    v.extend(gemm_variants(&g));
    with_variants(v)
}

/// `v` plus the rows derived from it, in order: the forced attention variants, the f16-weight
/// cases, the dense-weight cases and the copy variants (each also over the rows added before
/// it), as the fixed and the random tables both grow.
pub(super) fn with_variants(mut v: Vec<Case>) -> Vec<Case> {
    for derive in [
        attn_variants,
        f16_weight_cases,
        dense_weight_cases,
        copy_variants,
    ] {
        let d = derive(&v);
        v.extend(d);
    }
    v
}

/// A LayerNorm-prologue linear on x (`rows` × k, off-centre so the mean matters), its weight
/// (n × k) at a trained layer's scale (variance 1/k: pre-activations O(1) on the normalised
/// rows), the optional bias and residual, γ and β.
#[allow(clippy::too_many_arguments)]
pub(crate) fn ln_linear(
    rows: &[usize],
    k: usize,
    n: usize,
    eps: f32,
    act: crate::backend::Act,
    bias: bool,
    residual: bool,
) -> Case {
    let mut xs = rows.to_vec();
    xs.push(k);
    let a = (3.0 / k as f32).sqrt();
    let mut v = vec![
        inp_d(&xs, Dist::Uniform(-1.0, 3.0)),
        inp_d(&[n, k], Dist::Uniform(-a, a)),
    ];
    if bias {
        v.push(inp(&[n]));
    }
    if residual {
        let mut ys = rows.to_vec();
        ys.push(n);
        v.push(inp(&ys));
    }
    v.push(inp_d(&[k], Dist::Uniform(0.5, 1.5)));
    v.push(inp(&[k]));
    case(Op::ln_linear(eps, act, bias, residual), v)
}

/// The quick table: of each kernel variant and op in [`cases`] (the variant tags and the op's
/// name in the label), the case with the fewest input elements. Every shader family and
/// variant is compiled and checked once, for slow adapters (the browser page's default table;
/// `samatcher validate` runs the whole one).
pub fn quick_cases() -> Vec<Case> {
    let key = |c: &Case| -> String {
        let mut rest = c.label.as_str();
        let mut k = c.kernel().to_string();
        while let Some(r) = rest.strip_prefix('[') {
            let Some(end) = r.find(']') else { break };
            k.push_str(&format!(" [{}]", &r[..end]));
            rest = r[end + 1..].trim_start();
        }
        k.push(' ');
        k.push_str(rest.split_whitespace().next().unwrap_or(""));
        k
    };
    let size = |c: &Case| -> usize {
        c.inputs
            .iter()
            .map(|i| i.shape.iter().product::<usize>())
            .sum()
    };
    let mut best: Vec<(String, Case)> = Vec::new();
    for c in cases(false) {
        let k = key(&c);
        match best.iter_mut().find(|(bk, _)| *bk == k) {
            Some((_, b)) if size(&c) < size(b) => *b = c,
            Some(_) => {}
            None => best.push((k, c)),
        }
    }
    best.into_iter().map(|(_, c)| c).collect()
}

#[cfg(test)]
mod quick_tests {
    use super::*;

    #[test]
    fn the_quick_table_has_every_kernel_variant_of_the_whole_one() {
        let all = cases(false);
        let quick = quick_cases();
        assert!(
            quick.len() < all.len() / 3,
            "{} of {}",
            quick.len(),
            all.len()
        );
        let kinds = |v: &[Case]| {
            let mut k: Vec<(
                String,
                Option<GemmChoice>,
                Option<AttnChoice>,
                bool,
                Option<bool>,
            )> = v
                .iter()
                .map(|c| {
                    (
                        c.kernel().to_string(),
                        c.gemm,
                        c.attn,
                        c.f16_weight,
                        c.tiled_copy,
                    )
                })
                .collect();
            k.sort_by_key(|x| format!("{x:?}"));
            k.dedup();
            k
        };
        assert_eq!(kinds(&quick), kinds(&all));
    }
}
