//! Every WGSL shader parses and validates with naga (no adapter needed), including each
//! specialisation the launchers build.

use samatcher::gpu::shaders::{source, Shader};

fn validate(name: &str, src: &str) {
    let module = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{name}: parse error:\n{}", e.emit_to_string(src)));
    let mut v = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    );
    v.validate(&module)
        .unwrap_or_else(|e| panic!("{name}: validation error: {e:?}"));
}

#[test]
fn every_shader_validates() {
    for shader in Shader::ALL {
        let src = source(shader, &[]).unwrap();
        validate(shader.name(), &src);
    }
}

#[test]
fn attention_specialisations_validate() {
    for dh in [2u32, 4, 6, 8, 16, 24, 32, 48, 64, 72, 96, 128, 256] {
        let tk = samatcher::kernels::attention::keys_per_tile(dh as usize) as u32;
        let src = source(Shader::Attention, &[("DH4", dh.div_ceil(4)), ("TK", tk)]).unwrap();
        assert!(src.contains(&format!("const DH4: u32 = {}u;", dh.div_ceil(4))));
        validate(&format!("attention DH={dh}"), &src);
    }
}

#[test]
fn unknown_define_is_an_error() {
    assert!(source(Shader::Attention, &[("NOPE", 1)]).is_err());
}
