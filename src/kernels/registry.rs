//! The WGSL sources (embedded from `shaders/`), and the `// @define NAME` substitution that
//! specialises array sizes per pipeline.

use crate::error::{Error, Result};

/// Every shader family: (name, source).
pub const SHADERS: &[(&str, &str)] = &[
    (
        "elementwise",
        include_str!("../../shaders/elementwise.wgsl"),
    ),
    ("binary", include_str!("../../shaders/binary.wgsl")),
    ("norm", include_str!("../../shaders/norm.wgsl")),
    ("gemm", include_str!("../../shaders/gemm.wgsl")),
    ("gemm_sg", include_str!("../../shaders/gemm_sg.wgsl")),
    ("conv", include_str!("../../shaders/conv.wgsl")),
    ("resize", include_str!("../../shaders/resize.wgsl")),
    ("layout", include_str!("../../shaders/layout.wgsl")),
    ("attention", include_str!("../../shaders/attention.wgsl")),
    ("select", include_str!("../../shaders/select.wgsl")),
];

/// Snippets a shader pulls in with a `// @include NAME` line (WGSL has no imports).
pub const INCLUDES: &[(&str, &str)] = &[
    ("nan", include_str!("../../shaders/nan.wgsl")),
    ("erf", include_str!("../../shaders/erf.wgsl")),
];

/// The source of `shader` with each `const NAME: u32 = …; // @define NAME` line set to the
/// given value.
pub fn source(shader: &str, defines: &[(&str, u32)]) -> Result<String> {
    let src = SHADERS
        .iter()
        .find(|(n, _)| *n == shader)
        .map(|(_, s)| *s)
        .ok_or_else(|| Error::Shader {
            shader: shader.into(),
            msg: "no such shader family".into(),
        })?;
    let mut out = String::with_capacity(src.len() + 64);
    let mut seen = vec![false; defines.len()];
    for line in src.lines() {
        if let Some(name) = line.trim().strip_prefix("// @include ") {
            let inc = INCLUDES
                .iter()
                .find(|(n, _)| *n == name.trim())
                .ok_or_else(|| Error::Shader {
                    shader: shader.into(),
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
            shader: shader.into(),
            msg: format!("define `{}` has no `// @define` line", defines[i].0),
        });
    }
    Ok(out)
}
