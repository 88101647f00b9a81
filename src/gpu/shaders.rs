//! The WGSL sources (embedded from `shaders/`), the `// @include NAME` expansion (shared
//! snippets, [`INCLUDES`]; an include may include others, each is pulled in once) and the
//! `// @define NAME` substitution that specialises a shader per pipeline: a tagged
//! `const NAME: u32 = …;` line takes a [`Def::U32`] (array sizes, tile shapes), a tagged
//! `alias NAME = …;` line a [`Def::Elem`] or [`Def::Coop`] (element and cooperative-matrix types), whether the
//! line is the shader's own or an include's (`WT` and `LN` of the GEMMs live in
//! `gemm_common.wgsl`). One mechanism for both: the launchers build the list, the pipeline key
//! carries it, naga validates every specialisation in `tests/shaders_naga.rs`. A define of
//! `f16` (e.g. `WT` = `f16`, the f16-weight build of the GEMM and conv kernels) makes
//! the source start with `enable f16;` (unless the shader has that line already), so the f32
//! build needs no f16 support.

use super::DType;
use crate::error::{Error, Result};

/// Declares [`Shader`] from one list, a line per family (`Variant => "file_stem"`, the file
/// `shaders/<file_stem>.wgsl`): the enum, [`Shader::ALL`], [`Shader::name`] and
/// [`Shader::text`] all come from it.
macro_rules! shaders {
    ($($variant:ident => $stem:literal,)*) => {
        /// One shader family (`shaders/<name>.wgsl`).
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub enum Shader {
            $($variant,)*
        }

        impl Shader {
            /// Every shader family.
            pub const ALL: [Shader; [$($stem),*].len()] = [$(Shader::$variant),*];

            /// The file stem under `shaders/`.
            pub fn name(self) -> &'static str {
                match self {
                    $(Shader::$variant => $stem,)*
                }
            }

            /// The embedded WGSL text (before `@include` / `@define` processing).
            pub fn text(self) -> &'static str {
                match self {
                    $(Shader::$variant => wgsl!($stem),)*
                }
            }
        }
    };
}

/// The text of `shaders/<stem>.wgsl`.
macro_rules! wgsl {
    ($stem:literal) => {
        include_str!(concat!("../../shaders/", $stem, ".wgsl"))
    };
}

shaders! {
    Elementwise => "elementwise",
    Binary => "binary",
    Norm => "norm",
    Gemm => "gemm",
    GemmSg => "gemm_sg",
    GemmCoop => "gemm_coop",
    GemmSimt => "gemm_simt",
    GemmDirect => "gemm_direct",
    Conv => "conv_gemm",
    ConvSg => "conv_gemm_sg",
    ConvPack => "conv_pack",
    Resize => "resize",
    Layout => "layout",
    Attention => "attention",
    AttentionSimt => "attention_simt",
    AttentionCoop => "attention_coop",
    AttentionSg => "attention_sg8",
    Select => "select",
}

/// One specialisation value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Def {
    /// For a `const NAME: u32 = …; // @define NAME` line.
    U32(u32),
    /// For an `alias NAME = …; // @define NAME` line: an element type (the tensor's own
    /// [`DType`], written as its WGSL name).
    Elem(DType),
    /// For an `alias NAME = …; // @define NAME` line: a `n×n` cooperative matrix of `elem` in
    /// the role `role` (`coop_mat8x8<f16, A>`).
    Coop { n: u32, elem: DType, role: CoopRole },
}

/// The operand role of a cooperative matrix.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CoopRole {
    A,
    B,
    C,
}

impl Def {
    /// The WGSL type of an `alias` define (`None` for a `u32` one).
    fn wgsl_type(self) -> Option<String> {
        match self {
            Def::U32(_) => None,
            Def::Elem(d) => Some(d.wgsl().to_string()),
            Def::Coop { n, elem, role } => {
                Some(format!("coop_mat{n}x{n}<{}, {role:?}>", elem.wgsl()))
            }
        }
    }
    /// Whether the shader then needs `enable f16;`.
    fn uses_f16(self) -> bool {
        matches!(
            self,
            Def::Elem(DType::F16)
                | Def::Coop {
                    elem: DType::F16,
                    ..
                }
        )
    }
}

impl From<u32> for Def {
    fn from(v: u32) -> Def {
        Def::U32(v)
    }
}

/// Declares [`INCLUDES`], a file stem per snippet.
macro_rules! includes {
    ($($stem:literal,)*) => {
        /// Snippets a shader pulls in with a `// @include NAME` line (WGSL has no imports):
        /// `shaders/<NAME>.wgsl`. An include may include others; each is pulled in once per
        /// shader, where it is first named.
        pub const INCLUDES: &[(&str, &str)] = &[$(($stem, wgsl!($stem))),*];
    };
}

includes! {
    "nan",
    "erf",
    "flags",
    "wt",
    "gemm_common",
    "attn_common",
    "attn_tile",
    "conv_common",
}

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

/// The source of `shader`, its `// @include`s expanded, with each
/// `const NAME: u32 = …; // @define NAME` or `alias NAME = …; // @define NAME` line (of the
/// shader or of an include it pulls in) set to the given value (a value of the wrong kind for
/// its line, or one without a line, is an error).
pub fn source(shader: Shader, defines: &[(&str, Def)]) -> Result<String> {
    let src = shader.text();
    let mut b = Expand {
        shader,
        defines,
        seen: vec![false; defines.len()],
        included: Vec::new(),
        out: String::with_capacity(src.len() + 64),
    };
    let wants_f16 = defines.iter().any(|(_, d)| d.uses_f16());
    if wants_f16 && !src.lines().any(|l| l.trim() == "enable f16;") {
        b.out.push_str("enable f16;\n");
    }
    b.text(src)?;
    if let Some(i) = b.seen.iter().position(|s| !s) {
        return Err(b.error(format!(
            "define `{}` has no `// @define` line",
            defines[i].0
        )));
    }
    Ok(b.out)
}

/// The state of one [`source`] expansion.
struct Expand<'a> {
    shader: Shader,
    defines: &'a [(&'a str, Def)],
    /// Per define: whether its line was found.
    seen: Vec<bool>,
    /// The includes pulled in so far (each once).
    included: Vec<&'static str>,
    out: String,
}

impl Expand<'_> {
    fn error(&self, msg: String) -> Error {
        Error::Shader {
            shader: self.shader.name().into(),
            msg,
        }
    }

    /// Appends `text`, expanding its includes and setting its define lines.
    fn text(&mut self, text: &'static str) -> Result<()> {
        for line in text.lines() {
            if let Some(name) = line.trim().strip_prefix("// @include ") {
                let name = name.trim();
                let &(name, inc) = INCLUDES
                    .iter()
                    .find(|(n, _)| *n == name)
                    .ok_or_else(|| self.error(format!("unknown include `{name}`")))?;
                if !self.included.contains(&name) {
                    self.included.push(name);
                    self.text(inc)?;
                }
                continue;
            }
            if let Some(text) = self.define(line)? {
                self.out.push_str(&text);
            } else {
                self.out.push_str(line);
            }
            self.out.push('\n');
        }
        Ok(())
    }

    /// The replacement of `line` if it is the `// @define` line of a given define.
    fn define(&mut self, line: &str) -> Result<Option<String>> {
        let Some(pos) = line.find("// @define ") else {
            return Ok(None);
        };
        let name = line[pos + 11..].split_whitespace().next().unwrap_or("");
        let Some(i) = self.defines.iter().position(|(n, _)| *n == name) else {
            return Ok(None);
        };
        let is_alias = line.trim_start().starts_with("alias ");
        let text = match (self.defines[i].1, is_alias) {
            (Def::U32(v), false) => format!("const {name}: u32 = {v}u;"),
            (d, true) if d.wgsl_type().is_some() => {
                format!("alias {name} = {};", d.wgsl_type().unwrap_or_default())
            }
            (d, _) => {
                return Err(self.error(format!(
                    "define `{name}` = {d:?} does not fit its line `{}`",
                    line.trim()
                )))
            }
        };
        self.seen[i] = true;
        Ok(Some(format!("{text} // @define {name}")))
    }
}
