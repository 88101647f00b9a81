//! The WGSL sources (embedded from `shaders/`), and the `// @define NAME` substitution that
//! specialises array sizes per pipeline.

use crate::error::{Error, Result};

/// One shader family (`shaders/<name>.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Shader {
    Elementwise,
    Binary,
    Norm,
    Gemm,
    GemmSg,
    Conv,
    Resize,
    Layout,
    Attention,
    Select,
}

impl Shader {
    /// Every shader family.
    pub const ALL: [Shader; 10] = [
        Shader::Elementwise,
        Shader::Binary,
        Shader::Norm,
        Shader::Gemm,
        Shader::GemmSg,
        Shader::Conv,
        Shader::Resize,
        Shader::Layout,
        Shader::Attention,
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
            Shader::Resize => "resize",
            Shader::Layout => "layout",
            Shader::Attention => "attention",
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
            Shader::Resize => include_str!("../../shaders/resize.wgsl"),
            Shader::Layout => include_str!("../../shaders/layout.wgsl"),
            Shader::Attention => include_str!("../../shaders/attention.wgsl"),
            Shader::Select => include_str!("../../shaders/select.wgsl"),
        }
    }
}

/// Snippets a shader pulls in with a `// @include NAME` line (WGSL has no imports).
pub const INCLUDES: &[(&str, &str)] = &[
    ("nan", include_str!("../../shaders/nan.wgsl")),
    ("erf", include_str!("../../shaders/erf.wgsl")),
];

/// The source of `shader` with each `const NAME: u32 = …; // @define NAME` line set to the
/// given value.
pub fn source(shader: Shader, defines: &[(&str, u32)]) -> Result<String> {
    let src = shader.text();
    let mut out = String::with_capacity(src.len() + 64);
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
                out.push_str(&format!(
                    "const {}: u32 = {}u; // @define {}\n",
                    name, defines[i].1, name
                ));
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
