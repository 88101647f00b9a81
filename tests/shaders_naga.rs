//! Every WGSL shader parses and validates with naga (no adapter needed), including each
//! specialisation the launchers build.

use samatcher::gpu::shaders::{source, Def, Shader};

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
        let src = source(
            Shader::Attention,
            &[("DH4", dh.div_ceil(4).into()), ("TK", tk.into())],
        )
        .unwrap();
        assert!(src.contains(&format!("const DH4: u32 = {}u;", dh.div_ceil(4))));
        validate(&format!("attention DH={dh}"), &src);
    }
}

#[test]
fn unknown_define_is_an_error() {
    assert!(source(Shader::Attention, &[("NOPE", 1.into())]).is_err());
}

/// The GEMM variants' specialisations: the cooperative-matrix kernel at both matrix sizes the
/// launcher may pick (8×8 on mesa-coop lavapipe, 16×16 on GPUs) and the subgroup sizes of
/// real adapters, validated with the cooperative-matrix and f16 capabilities the device
/// grants; the SIMT kernel at both block widths. Also checks that the coop kernel fails
/// validation without the cooperative-matrix capability (the capability is really needed).
#[test]
fn gemm_specialisations_validate() {
    use samatcher::kernels::gemm::coop_defines;
    for (cm, sg) in [(8u32, 8u32), (8, 32), (16, 32), (16, 64)] {
        let src = source(Shader::GemmCoop, &coop_defines(cm, sg)).unwrap();
        assert!(src.contains(&format!("alias CoopA = coop_mat{cm}x{cm}<f16, A>;")));
        let what = format!("gemm_coop CM={cm} SG={sg}");
        let module = naga::front::wgsl::parse_str(&src)
            .unwrap_or_else(|e| panic!("{what}: parse error:\n{}", e.emit_to_string(&src)));
        let caps = naga::valid::Capabilities::COOPERATIVE_MATRIX
            | naga::valid::Capabilities::SHADER_FLOAT16
            | naga::valid::Capabilities::SUBGROUP
            | naga::valid::Capabilities::IMMEDIATES;
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
            .subgroup_stages(naga::valid::ShaderStages::COMPUTE)
            .subgroup_operations(naga::valid::SubgroupOperationSet::all())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{what}: validation error: {e:?}"));
        let without = caps - naga::valid::Capabilities::COOPERATIVE_MATRIX;
        assert!(
            naga::valid::Validator::new(naga::valid::ValidationFlags::all(), without)
                .validate(&module)
                .is_err(),
            "{what}: validates without the cooperative-matrix capability"
        );
    }
    for tn in [128u32, 64] {
        let src = source(Shader::GemmSimt, &[("TN", tn.into())]).unwrap();
        assert!(src.contains(&format!("const TN: u32 = {tn}u;")));
        validate(&format!("gemm_simt TN={tn}"), &src);
    }
}

#[test]
fn define_of_the_wrong_kind_is_an_error() {
    // A type for a `const` line and a number for an `alias` line.
    assert!(source(Shader::GemmSimt, &[("TN", Def::Type("f16"))]).is_err());
    assert!(source(Shader::GemmCoop, &[("CoopA", Def::U32(8))]).is_err());
}
