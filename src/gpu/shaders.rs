//! The WGSL sources (embedded from `shaders/`), and the `// @define NAME` substitution that
//! specialises a shader per pipeline: a tagged `const NAME: u32 = …;` line takes a
//! [`Def::U32`] (array sizes, tile shapes), a tagged `alias NAME = …;` line a [`Def::Type`]
//! (element and cooperative-matrix types). One mechanism for both: the launchers build the
//! list, the pipeline key carries it, naga validates every specialisation in
//! `tests/shaders_naga.rs`. A [`Def::Type`] naming `f16` (e.g. `WT` = `f16`, the f16-weight
//! build of the GEMM and conv kernels) makes the source start with `enable f16;` (unless the
//! shader has that line already), so the f32 build needs no f16 support.

use crate::error::{Error, Result};

/// One shader family (`shaders/<name>.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Shader {
    Elementwise,
    Binary,
    Norm,
    Gemm,
    GemmSg,
    GemmCoop,
    GemmSimt,
    Conv,
    ConvSg,
    ConvPack,
    Resize,
    Layout,
    Attention,
    AttentionSimt,
    AttentionCoop,
    AttentionSg,
    Select,
}

impl Shader {
    /// Every shader family.
    pub const ALL: [Shader; 17] = [
        Shader::Elementwise,
        Shader::Binary,
        Shader::Norm,
        Shader::Gemm,
        Shader::GemmSg,
        Shader::GemmCoop,
        Shader::GemmSimt,
        Shader::Conv,
        Shader::ConvSg,
        Shader::ConvPack,
        Shader::Resize,
        Shader::Layout,
        Shader::Attention,
        Shader::AttentionSimt,
        Shader::AttentionCoop,
        Shader::AttentionSg,
        Shader::Select,
    ];

    /// The file stem under `shaders/`.
    pub fn name(self) -> &'static str {
        match self {
            Shader::Elementwise => "elementwise",
            Shader::Binary => "binary",
            Shader::Norm => "norm",
            Shader::Gemm => "gemm",
            Shader::GemmSg => "gemm_sg",
            Shader::Conv => "conv_gemm",
            Shader::ConvSg => "conv_gemm_sg",
            Shader::ConvPack => "conv_pack",
            Shader::GemmCoop => "gemm_coop",
            Shader::GemmSimt => "gemm_simt",
            Shader::Resize => "resize",
            Shader::Layout => "layout",
            Shader::Attention => "attention",
            Shader::AttentionSimt => "attention_simt",
            Shader::AttentionCoop => "attention_coop",
            Shader::AttentionSg => "attention_sg8",
            Shader::Select => "select",
        }
    }

    /// The embedded WGSL text (before `@include` / `@define` processing).
    pub fn text(self) -> &'static str {
        match self {
            Shader::Elementwise => include_str!("../../shaders/elementwise.wgsl"),
            Shader::Binary => include_str!("../../shaders/binary.wgsl"),
            Shader::Norm => include_str!("../../shaders/norm.wgsl"),
            Shader::Gemm => include_str!("../../shaders/gemm.wgsl"),
            Shader::GemmSg => include_str!("../../shaders/gemm_sg.wgsl"),
            Shader::Conv => include_str!("../../shaders/conv_gemm.wgsl"),
            Shader::ConvSg => include_str!("../../shaders/conv_gemm_sg.wgsl"),
            Shader::ConvPack => include_str!("../../shaders/conv_pack.wgsl"),
            Shader::GemmCoop => include_str!("../../shaders/gemm_coop.wgsl"),
            Shader::GemmSimt => include_str!("../../shaders/gemm_simt.wgsl"),
            Shader::Resize => include_str!("../../shaders/resize.wgsl"),
            Shader::Layout => include_str!("../../shaders/layout.wgsl"),
            Shader::Attention => include_str!("../../shaders/attention.wgsl"),
            Shader::AttentionSimt => include_str!("../../shaders/attention_simt.wgsl"),
            Shader::AttentionCoop => include_str!("../../shaders/attention_coop.wgsl"),
            Shader::AttentionSg => include_str!("../../shaders/attention_sg8.wgsl"),
            Shader::Select => include_str!("../../shaders/select.wgsl"),
        }
    }
}

/// One specialisation value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Def {
    /// For a `const NAME: u32 = …; // @define NAME` line.
    U32(u32),
    /// For an `alias NAME = …; // @define NAME` line: a WGSL type such as `f16` or
    /// `coop_mat8x8<f16, A>`.
    Type(&'static str),
}

impl From<u32> for Def {
    fn from(v: u32) -> Def {
        Def::U32(v)
    }
}

/// Snippets a shader pulls in with a `// @include NAME` line (WGSL has no imports).
pub const INCLUDES: &[(&str, &str)] = &[
    ("nan", include_str!("../../shaders/nan.wgsl")),
    ("erf", include_str!("../../shaders/erf.wgsl")),
    (
        "gemm_common",
        include_str!("../../shaders/gemm_common.wgsl"),
    ),
    (
        "attn_common",
        include_str!("../../shaders/attn_common.wgsl"),
    ),
    ("attn_tile", include_str!("../../shaders/attn_tile.wgsl")),
    (
        "conv_common",
        include_str!("../../shaders/conv_common.wgsl"),
    ),
];

/// How a kernel receives its `Params` block.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum ParamsVia {
    /// Immediate data (push constants): `var<immediate> p: Params;`, the shaders' own text.
    Immediate,
    /// A uniform buffer at group 1, binding 0, bound with a dynamic offset per dispatch: for
    /// adapters without immediates (the browser's WebGPU), or when `SAMATCHER_PARAMS=uniform`.
    Uniform,
}

impl ParamsVia {
    /// The parameter block's declaration in the shader text.
    pub fn declaration(self) -> &'static str {
        match self {
            ParamsVia::Immediate => "var<immediate> p: Params;",
            ParamsVia::Uniform => "@group(1) @binding(0) var<uniform> p: Params;",
        }
    }

    /// `immediate` or `uniform`.
    pub fn name(self) -> &'static str {
        match self {
            ParamsVia::Immediate => "immediate",
            ParamsVia::Uniform => "uniform",
        }
    }

    /// Parses `immediate` / `uniform` (`SAMATCHER_PARAMS`).
    pub fn parse(s: &str) -> Result<ParamsVia> {
        match s.trim().to_ascii_lowercase().as_str() {
            "immediate" | "immediates" | "push" => Ok(ParamsVia::Immediate),
            "uniform" => Ok(ParamsVia::Uniform),
            other => Err(Error::Config(format!(
                "SAMATCHER_PARAMS: unknown value `{other}` (expected immediate or uniform)"
            ))),
        }
    }
}

/// [`source`] for a device that passes parameters `via` immediates or a uniform buffer: the
/// one `var<immediate> p: Params;` line (every shader has exactly one, after includes) becomes
/// the uniform binding.
pub fn source_via(shader: Shader, defines: &[(&str, Def)], via: ParamsVia) -> Result<String> {
    let src = source(shader, defines)?;
    if via == ParamsVia::Immediate {
        return Ok(src);
    }
    let decl = ParamsVia::Immediate.declaration();
    let n = src.lines().filter(|l| l.trim() == decl).count();
    if n != 1 {
        return Err(Error::Shader {
            shader: shader.name().into(),
            msg: format!("expected one `{decl}` line, found {n}"),
        });
    }
    Ok(src
        .lines()
        .map(|l| {
            if l.trim() == decl {
                ParamsVia::Uniform.declaration()
            } else {
                l
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
        + "\n")
}

/// The source of `shader` with each `const NAME: u32 = …; // @define NAME` or
/// `alias NAME = …; // @define NAME` line set to the given value (a value of the wrong kind
/// for its line, or one without a line, is an error).
pub fn source(shader: Shader, defines: &[(&str, Def)]) -> Result<String> {
    let src = shader.text();
    let mut out = String::with_capacity(src.len() + 64);
    let wants_f16 = defines
        .iter()
        .any(|(_, d)| matches!(d, Def::Type(t) if t.contains("f16")));
    if wants_f16 && !src.lines().any(|l| l.trim() == "enable f16;") {
        out.push_str("enable f16;\n");
    }
    let mut seen = vec![false; defines.len()];
    for line in src.lines() {
        if let Some(name) = line.trim().strip_prefix("// @include ") {
            let inc = INCLUDES
                .iter()
                .find(|(n, _)| *n == name.trim())
                .ok_or_else(|| Error::Shader {
                    shader: shader.name().into(),
                    msg: format!("unknown include `{}`", name.trim()),
                })?;
            out.push_str(inc.1);
            continue;
        }
        let mut replaced = false;
        if let Some(pos) = line.find("// @define ") {
            let name = line[pos + 11..].split_whitespace().next().unwrap_or("");
            if let Some(i) = defines.iter().position(|(n, _)| *n == name) {
                let is_alias = line.trim_start().starts_with("alias ");
                let text = match (defines[i].1, is_alias) {
                    (Def::U32(v), false) => format!("const {name}: u32 = {v}u;"),
                    (Def::Type(t), true) => format!("alias {name} = {t};"),
                    (d, _) => {
                        return Err(Error::Shader {
                            shader: shader.name().into(),
                            msg: format!(
                                "define `{name}` = {d:?} does not fit its line `{}`",
                                line.trim()
                            ),
                        })
                    }
                };
                out.push_str(&format!("{text} // @define {name}\n"));
                seen[i] = true;
                replaced = true;
            }
        }
        if !replaced {
            out.push_str(line);
            out.push('\n');
        }
    }
    if let Some(i) = seen.iter().position(|s| !s) {
        return Err(Error::Shader {
            shader: shader.name().into(),
            msg: format!("define `{}` has no `// @define` line", defines[i].0),
        });
    }
    Ok(out)
}
