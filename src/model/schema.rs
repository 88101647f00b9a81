//! The weight schema of the model, written once: every state_dict key of the modules the
//! forward touches, its shape as a function of the [`Config`], whether it is a parameter or a
//! deterministic buffer, and whether the forward's result depends on it.
//!
//! The engine's key plan ([`super::weights`]), the random weights ([`super::random`]) and the
//! converter's selection (`convert::merge`) are all derived from [`keys`]; the config rules
//! they rely on live in [`Config::validate`] only.

use super::config::{consts, Config, FuserBlockSpec};

/// Top-level module prefixes of the model. A key under one of them that the schema does not
/// list means the weights and the config disagree.
pub const MODULES: [&str; 4] = [
    "image_encoder.trunk.",
    "image_encoder.neck.convs.",
    FUSER_PREFIX,
    "sam_mask_decoder.",
];
/// The prefix of the cross-view fuser's keys (SAMatcher only: SAM 2.1-HQ has none).
pub const FUSER_PREFIX: &str = "fuser.";
/// The learnable sparse prompt, shared by both views.
pub const SPARSE_PROMPT: &str = "sparse_lemb.weight";
/// The learnable dense prompt, shared by both views.
pub const DENSE_PROMPT: &str = "dense_lemb";
/// The dense-PE matrix: random per training run, only the SAMatcher checkpoint holds it.
pub const PE_MATRIX: &str = "sam_prompt_encoder.pe_layer.positional_encoding_gaussian_matrix";
/// The per-view prompt names of an earlier code version (ignored by the official code).
pub const PER_VIEW_PROMPTS: [&str; 4] = [
    "sparse_lemb0.weight",
    "sparse_lemb1.weight",
    "dense_lemb0",
    "dense_lemb1",
];
/// The suffix whose presence marks a cosine-attention fuser block.
pub const LOGIT_SCALE: &str = "attn.logit_scale";
/// Prefix of the fuser single blocks (`{SINGLE_PREFIX}{stage}.{block}`).
pub const SINGLE_PREFIX: &str = "fuser.single_layers.";

/// Which variant a fuser single block uses (decided by the presence of its `logit_scale`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SingleAttn {
    /// `fuser.single_layers.*.attn.logit_scale` present: cosine attention (no flash-attn).
    Cosine,
    /// Absent: plain scaled dot product (flash-attn semantics, how the release was trained).
    Dot,
}

/// What a key holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A trained parameter.
    Param,
    /// A registered buffer that must be loaded (the dense-PE matrix: random per training run).
    Buffer,
    /// A deterministic buffer (`attn.rope.inv_freq`, `attn_mask`): optional, verified when
    /// present, recomputed otherwise.
    Derived,
}

/// Whether the outputs depend on a key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Read by the forward.
    Used,
    /// Computed by the official forward without effect on the outputs (the double-stage-0
    /// blocks before the last, the object-score head): optional, only for intermediates.
    Dead,
}

/// One key of the schema.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct KeySpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub kind: Kind,
    pub role: Role,
}

impl KeySpec {
    /// Must be present (used and not recomputable); everything else is optional (but
    /// shape-checked).
    pub fn required(&self) -> bool {
        self.kind != Kind::Derived && self.role == Role::Used
    }
}

/// The attention variant of every single block when all use `single`.
pub fn uniform_single(cfg: &Config, single: SingleAttn) -> Vec<Vec<SingleAttn>> {
    cfg.fuser
        .single_depths
        .iter()
        .map(|&n| vec![single; n])
        .collect()
}

/// The name prefix of fuser single block `j` of stage `i`.
pub fn single_block(i: usize, j: usize) -> String {
    format!("{SINGLE_PREFIX}{i}.{j}")
}

/// Whether double block `j` of stage `i` is dead compute (the official stage-0 quirk: each
/// block reads the original input, only the last one's output counts).
pub fn double_block_dead(cfg: &Config, i: usize, j: usize) -> bool {
    let n = cfg.fuser.double_depths.get(i).copied().unwrap_or(0);
    i == 0 && !cfg.paper_variant.double_stage0_sequential && j + 1 < n
}

struct Keys {
    keys: Vec<KeySpec>,
    role: Role,
}

impl Keys {
    fn push(&mut self, name: String, shape: &[usize], kind: Kind) {
        self.keys.push(KeySpec {
            name,
            shape: shape.to_vec(),
            kind,
            role: self.role,
        });
    }
    fn param(&mut self, name: String, shape: &[usize]) {
        self.push(name, shape, Kind::Param);
    }
    fn linear(&mut self, p: &str, out: usize, inp: usize) {
        self.param(format!("{p}.weight"), &[out, inp]);
        self.param(format!("{p}.bias"), &[out]);
    }
    fn norm(&mut self, p: &str, c: usize) {
        self.param(format!("{p}.weight"), &[c]);
        self.param(format!("{p}.bias"), &[c]);
    }
    /// A convolution `out × inp × k × k` (or a transposed one with `out`/`inp` swapped by the
    /// caller) with bias of width `bias`.
    fn conv(&mut self, p: &str, shape: [usize; 4], bias: usize) {
        self.param(format!("{p}.weight"), &shape);
        self.param(format!("{p}.bias"), &[bias]);
    }
    /// The 3-layer MLP head of the mask decoder.
    fn mlp3(&mut self, p: &str, inp: usize, hidden: usize, out: usize) {
        self.linear(&format!("{p}.layers.0"), hidden, inp);
        self.linear(&format!("{p}.layers.1"), hidden, hidden);
        self.linear(&format!("{p}.layers.2"), out, hidden);
    }
}

/// The parameter keys of one fuser block (buffers excluded).
pub fn fuser_block_params(p: &str, d: usize, heads: usize, cosine: bool) -> Vec<KeySpec> {
    let mut k = Keys {
        keys: Vec::new(),
        role: Role::Used,
    };
    fuser_block(&mut k, p, d, heads, cosine);
    k.keys
}

fn fuser_block(k: &mut Keys, p: &str, d: usize, heads: usize, cosine: bool) {
    k.norm(&format!("{p}.norm1"), d);
    k.linear(&format!("{p}.attn.qkv"), 3 * d, d);
    k.linear(&format!("{p}.attn.proj"), d, d);
    if cosine {
        k.param(format!("{p}.{LOGIT_SCALE}"), &[heads, 1, 1]);
    }
    k.norm(&format!("{p}.norm2"), d);
    k.linear(&format!("{p}.mlp.fc1"), consts::FUSER_MLP_RATIO * d, d);
    k.linear(&format!("{p}.mlp.fc2"), d, consts::FUSER_MLP_RATIO * d);
}

/// The key of fuser block `p`'s RoPE frequency buffer.
pub fn rope_inv_freq_key(p: &str) -> String {
    format!("{p}.attn.rope.inv_freq")
}

/// The key of fuser block `p`'s Swin shift-mask buffer (only blocks with a shift have one).
pub fn attn_mask_key(p: &str) -> String {
    format!("{p}.attn_mask")
}

fn fuser_buffers(k: &mut Keys, p: &str, b: &FuserBlockSpec) {
    k.push(rope_inv_freq_key(p), &[b.head_dim / 2], Kind::Derived);
    // The official block registers `attn_mask = None` (no state_dict entry) without a shift.
    if b.shift > 0 {
        let nw = (b.grid.0 / b.window) * (b.grid.1 / b.window);
        let n = b.window * b.window;
        k.push(attn_mask_key(p), &[nw, n, n], Kind::Derived);
    }
}

/// Every key of the model's modules for a validated `cfg`, when single block `[i][j]` uses
/// attention `single[i][j]` (missing entries: [`SingleAttn::Dot`]).
pub fn keys(cfg: &Config, single: &[Vec<SingleAttn>]) -> Vec<KeySpec> {
    let mut k = Keys {
        keys: Vec::new(),
        role: Role::Used,
    };
    let t = &cfg.trunk;
    let e = t.embed_dim;
    let d = cfg.d_model;
    // Trunk.
    let tr = "image_encoder.trunk";
    k.conv(&format!("{tr}.patch_embed.proj"), [e, 3, 7, 7], e);
    let bs = &t.window_pos_embed_bkg_spatial_size;
    k.param(format!("{tr}.pos_embed"), &[1, e, bs[0], bs[1]]);
    let w0 = t.window_spec[0];
    k.param(format!("{tr}.pos_embed_window"), &[1, e, w0, w0]);
    for (i, b) in cfg.hiera_blocks().iter().enumerate() {
        let p = format!("{tr}.blocks.{i}");
        let mlp = consts::HIERA_MLP_RATIO * b.dim_out;
        k.norm(&format!("{p}.norm1"), b.dim);
        k.linear(&format!("{p}.attn.qkv"), 3 * b.dim_out, b.dim);
        k.linear(&format!("{p}.attn.proj"), b.dim_out, b.dim_out);
        k.norm(&format!("{p}.norm2"), b.dim_out);
        k.linear(&format!("{p}.mlp.layers.0"), mlp, b.dim_out);
        k.linear(&format!("{p}.mlp.layers.1"), b.dim_out, mlp);
        if b.dim != b.dim_out {
            k.linear(&format!("{p}.proj"), b.dim_out, b.dim);
        }
    }
    // Neck: convs.k maps backbone level 3-k.
    let dims = cfg.stage_dims();
    for (n, &c) in dims.iter().rev().enumerate() {
        k.conv(
            &format!("image_encoder.neck.convs.{n}.conv"),
            [d, c, 1, 1],
            d,
        );
    }
    let md = "sam_mask_decoder";
    let [c0, c1] = high_res_channels(d);
    k.conv(&format!("{md}.conv_s0"), [c0, d, 1, 1], c0);
    k.conv(&format!("{md}.conv_s1"), [c1, d, 1, 1], c1);
    // Fuser.
    for (i, st) in cfg.double_blocks().iter().enumerate() {
        for (j, b) in st.iter().enumerate() {
            k.role = if double_block_dead(cfg, i, j) {
                Role::Dead
            } else {
                Role::Used
            };
            let p = format!("fuser.double_layers.{i}.{j}");
            fuser_block(&mut k, &p, d, b.heads, true);
            fuser_buffers(&mut k, &p, b);
        }
    }
    k.role = Role::Used;
    for (i, st) in cfg.single_blocks().iter().enumerate() {
        for (j, b) in st.iter().enumerate() {
            let p = single_block(i, j);
            let cos = single.get(i).and_then(|s| s.get(j)) == Some(&SingleAttn::Cosine);
            fuser_block(&mut k, &p, d, b.heads, cos);
            fuser_buffers(&mut k, &p, b);
        }
    }
    // Prompts and the dense PE.
    let f = cfg.feat_size();
    k.param(SPARSE_PROMPT.into(), &[1, d]);
    k.param(DENSE_PROMPT.into(), &[1, d, f, f]);
    k.push(PE_MATRIX.into(), &[2, d / 2], Kind::Buffer);
    // Mask decoder.
    for tok in ["obj_score_token", "iou_token", "hf_token", "bbox_token"] {
        k.param(format!("{md}.{tok}.weight"), &[1, d]);
    }
    k.param(
        format!("{md}.mask_tokens.weight"),
        &[consts::NUM_MASK_TOKENS, d],
    );
    let ci = d / consts::TWOWAY_DOWNSAMPLE;
    let attn = |k: &mut Keys, p: &str, inner: usize| {
        for n in ["q_proj", "k_proj", "v_proj"] {
            k.linear(&format!("{p}.{n}"), inner, d);
        }
        k.linear(&format!("{p}.out_proj"), d, inner);
    };
    for l in 0..consts::TWOWAY_DEPTH {
        let p = format!("{md}.transformer.layers.{l}");
        attn(&mut k, &format!("{p}.self_attn"), d);
        attn(&mut k, &format!("{p}.cross_attn_token_to_image"), ci);
        attn(&mut k, &format!("{p}.cross_attn_image_to_token"), ci);
        k.linear(&format!("{p}.mlp.layers.0"), consts::TWOWAY_MLP, d);
        k.linear(&format!("{p}.mlp.layers.1"), d, consts::TWOWAY_MLP);
        for n in 1..=4 {
            k.norm(&format!("{p}.norm{n}"), d);
        }
    }
    attn(
        &mut k,
        &format!("{md}.transformer.final_attn_token_to_image"),
        ci,
    );
    k.norm(&format!("{md}.transformer.norm_final_attn"), d);
    // Transposed convolutions: weight `(in, out, 2, 2)`.
    k.conv(&format!("{md}.output_upscaling.0"), [d, d / 4, 2, 2], d / 4);
    k.norm(&format!("{md}.output_upscaling.1"), d / 4);
    k.conv(
        &format!("{md}.output_upscaling.3"),
        [d / 4, d / 8, 2, 2],
        d / 8,
    );
    k.conv(
        &format!("{md}.embedding_maskfeature.0"),
        [d / 4, d / 8, 3, 3],
        d / 4,
    );
    k.norm(&format!("{md}.embedding_maskfeature.1"), d / 4);
    k.conv(
        &format!("{md}.embedding_maskfeature.3"),
        [d / 8, d / 4, 3, 3],
        d / 8,
    );
    for i in 0..consts::NUM_MASK_TOKENS {
        k.mlp3(&format!("{md}.output_hypernetworks_mlps.{i}"), d, d, d / 8);
    }
    k.mlp3(&format!("{md}.hf_mlp"), d, d, d / 8);
    let (hh, nm) = (consts::HEAD_HIDDEN, consts::NUM_MASK_TOKENS);
    k.mlp3(&format!("{md}.iou_prediction_head"), d, hh, nm);
    k.mlp3(&format!("{md}.bbox_prediction_head"), d, hh, 4);
    k.role = Role::Dead;
    k.mlp3(&format!("{md}.pred_obj_score_head"), d, d, 1);
    k.keys
}

/// Whether `name` lies in one of the model's modules (see [`MODULES`]) or is a prompt key.
pub fn in_model(name: &str) -> bool {
    MODULES.iter().any(|m| name.starts_with(m))
        || [SPARSE_PROMPT, DENSE_PROMPT, PE_MATRIX].contains(&name)
}

/// Output channels of the mask decoder's high-resolution projections `conv_s0`, `conv_s1` (the
/// neck's `feat_s0`, `feat_s1`) at model width `d`.
pub fn high_res_channels(d: usize) -> [usize; 2] {
    [d / 8, d / 4]
}
