//! Every WGSL shader parses and validates with naga (no adapter needed), including each
//! specialisation the launchers build.

use samatcher::gpu::shaders::{source, source_via, Def, ParamsVia, Shader};
use samatcher::gpu::DType;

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

/// The f16-weight build (`WT` = f16) of every GEMM variant and of the convolutions, with the
/// capabilities each needs; the f16 build fails without `SHADER_FLOAT16` (the source builder
/// adds `enable f16;` only there), the default build validates without it.
#[test]
fn f16_weight_specialisations_validate() {
    use naga::valid::Capabilities as C;
    use samatcher::kernels::gemm::coop_defines;
    let wt = ("WT", Def::Elem(DType::F16));
    let base = C::SUBGROUP | C::IMMEDIATES;
    let mut builds: Vec<(String, Shader, Vec<(&str, Def)>, C)> = vec![
        ("gemm".into(), Shader::Gemm, vec![wt], base),
        ("gemm_sg".into(), Shader::GemmSg, vec![wt], base),
        ("gemm_direct".into(), Shader::GemmDirect, vec![wt], base),
        ("conv_gemm".into(), Shader::Conv, vec![wt], base),
        ("conv_gemm_sg".into(), Shader::ConvSg, vec![wt], base),
    ];
    for tn in [128u32, 64] {
        builds.push((
            format!("gemm_simt TN={tn}"),
            Shader::GemmSimt,
            vec![("TN", tn.into()), wt],
            base,
        ));
    }
    for (cm, sg) in [(8u32, 8u32), (8, 32), (16, 32), (16, 64)] {
        let mut d = coop_defines(cm, sg);
        d.push(wt);
        builds.push((
            format!("gemm_coop CM={cm} SG={sg}"),
            Shader::GemmCoop,
            d,
            base | C::COOPERATIVE_MATRIX,
        ));
    }
    for (what, shader, defs, caps) in builds {
        let src = source(shader, &defs).unwrap();
        assert!(src.contains("alias WT = f16;"), "{what}");
        assert_eq!(
            src.lines().filter(|l| l.trim() == "enable f16;").count(),
            1,
            "{what}: one `enable f16;`"
        );
        let module = naga::front::wgsl::parse_str(&src)
            .unwrap_or_else(|e| panic!("{what} WT=f16: parse error:\n{}", e.emit_to_string(&src)));
        let validator = |caps| {
            let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps);
            v.subgroup_stages(naga::valid::ShaderStages::COMPUTE)
                .subgroup_operations(naga::valid::SubgroupOperationSet::all());
            v
        };
        validator(caps | C::SHADER_FLOAT16)
            .validate(&module)
            .unwrap_or_else(|e| panic!("{what} WT=f16: validation error: {e:?}"));
        assert!(
            validator(caps - C::SHADER_FLOAT16)
                .validate(&module)
                .is_err(),
            "{what} WT=f16 validates without SHADER_FLOAT16"
        );
    }
    // The default (f32) builds need no f16 (the coop kernel always does).
    for shader in [
        Shader::Gemm,
        Shader::GemmSg,
        Shader::GemmSimt,
        Shader::GemmDirect,
        Shader::Conv,
        Shader::ConvSg,
    ] {
        let src = source(shader, &[]).unwrap();
        assert!(
            !src.lines().any(|l| l.trim() == "enable f16;"),
            "{}",
            shader.name()
        );
        let module = naga::front::wgsl::parse_str(&src).unwrap();
        let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), base);
        v.subgroup_stages(naga::valid::ShaderStages::COMPUTE)
            .subgroup_operations(naga::valid::SubgroupOperationSet::all());
        v.validate(&module)
            .unwrap_or_else(|e| panic!("{} f32 build without f16: {e:?}", shader.name()));
    }
}

#[test]
fn define_of_the_wrong_kind_is_an_error() {
    // A type for a `const` line and a number for an `alias` line.
    assert!(source(Shader::GemmSimt, &[("TN", Def::Elem(DType::F16))]).is_err());
    assert!(source(Shader::GemmCoop, &[("CoopA", Def::U32(8))]).is_err());
}

/// The tile attention kernels at every head dim the launcher builds (1..=256 in the shapes it
/// picks for lavapipe's 32 KiB and a GPU's 48 KiB of workgroup memory): the subgroup kernel
/// (CPU adapters) where its tiles fit, the SIMT kernel with
/// the base capabilities, the coop kernel at both matrix sizes and real subgroup sizes with the
/// cooperative-matrix and f16 capabilities (and failing without cooperative matrices).
#[test]
fn attention_tile_specialisations_validate() {
    use naga::valid::Capabilities as C;
    use samatcher::kernels::attention::{
        coop_config, defines, sg_bytes, simt_config, Variant, SG_RPL,
    };
    let validator = |caps| {
        let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps);
        v.subgroup_stages(naga::valid::ShaderStages::COMPUTE)
            .subgroup_operations(naga::valid::SubgroupOperationSet::all());
        v
    };
    let base = C::SUBGROUP | C::IMMEDIATES;
    let parse_and_validate = |what: &str, src: &str| {
        let m = naga::front::wgsl::parse_str(src)
            .unwrap_or_else(|e| panic!("{what}: parse error:\n{}", e.emit_to_string(src)));
        validator(base)
            .validate(&m)
            .unwrap_or_else(|e| panic!("{what}: validation error: {e:?}"));
    };
    let mut n = 0;
    for dh in [
        2usize, 4, 6, 16, 24, 32, 48, 64, 72, 80, 96, 112, 128, 200, 256,
    ] {
        for limit in [32 * 1024usize, 48 * 1024] {
            if sg_bytes(dh, SG_RPL) <= limit {
                let v = Variant::Subgroup { rpl: SG_RPL };
                let src = source(Shader::AttentionSg, &defines(v, dh)).unwrap();
                assert!(src.contains(&format!("const RPL: u32 = {SG_RPL}u;")));
                parse_and_validate(&format!("attention_sg8 dh={dh} {v:?}"), &src);
                n += 1;
            }
            if let Some((bq, tk)) = simt_config(dh, limit) {
                let v = Variant::Simt { bq, tk };
                let src = source(Shader::AttentionSimt, &defines(v, dh)).unwrap();
                parse_and_validate(&format!("attention_simt dh={dh} {v:?}"), &src);
                n += 1;
            }
            for (cm, sg) in [(8u32, 8u32), (8, 32), (16, 32), (16, 64)] {
                let Some((nsg, tk)) = coop_config(dh, cm, sg, limit, 1024) else {
                    continue;
                };
                let v = Variant::Coop { cm, sg, nsg, tk };
                let src = source(Shader::AttentionCoop, &defines(v, dh)).unwrap();
                assert!(src.contains(&format!("alias CoopA = coop_mat{cm}x{cm}<f16, A>;")));
                let what = format!("attention_coop dh={dh} {v:?}");
                let m = naga::front::wgsl::parse_str(&src)
                    .unwrap_or_else(|e| panic!("{what}: parse error:\n{}", e.emit_to_string(&src)));
                let caps = base | C::COOPERATIVE_MATRIX | C::SHADER_FLOAT16;
                validator(caps)
                    .validate(&m)
                    .unwrap_or_else(|e| panic!("{what}: validation error: {e:?}"));
                assert!(
                    validator(caps - C::COOPERATIVE_MATRIX)
                        .validate(&m)
                        .is_err(),
                    "{what}: validates without the cooperative-matrix capability"
                );
                n += 1;
            }
        }
    }
    // The model's head dims fit a tile on lavapipe (32 KiB) in both variants.
    for dh in [16usize, 24, 32, 64, 72, 128] {
        assert!(simt_config(dh, 32 * 1024).is_some(), "simt dh {dh}");
        assert!(
            dh > 96 || sg_bytes(dh, SG_RPL) <= 32 * 1024,
            "subgroup dh {dh}"
        );
        assert!(
            coop_config(dh, 8, 8, 32 * 1024, 256).is_some(),
            "coop dh {dh}"
        );
    }
    println!("{n} tile attention specialisations validated");
}

/// The LayerNorm-prologue build (`LN` = 1) of every GEMM variant, f32 and f16 weights, with the
/// capabilities each needs.
#[test]
fn layer_norm_prologue_builds_validate() {
    use naga::valid::Capabilities as C;
    use samatcher::kernels::gemm::coop_defines;
    let ln = ("LN", Def::U32(1));
    let wt = ("WT", Def::Elem(DType::F16));
    let base = C::SUBGROUP | C::IMMEDIATES | C::SHADER_FLOAT16;
    let mut builds: Vec<(String, Shader, Vec<(&str, Def)>, C)> = Vec::new();
    for w in [None, Some(wt)] {
        let with = |mut d: Vec<(&'static str, Def)>| {
            d.push(ln);
            d.extend(w);
            d
        };
        builds.push(("gemm".into(), Shader::Gemm, with(vec![]), base));
        builds.push(("gemm_sg".into(), Shader::GemmSg, with(vec![]), base));
        builds.push(("gemm_direct".into(), Shader::GemmDirect, with(vec![]), base));
        for tn in [128u32, 64] {
            builds.push((
                format!("gemm_simt TN={tn}"),
                Shader::GemmSimt,
                with(vec![("TN", tn.into())]),
                base,
            ));
        }
        for (cm, sg) in [(8u32, 8u32), (16, 32)] {
            builds.push((
                format!("gemm_coop CM={cm} SG={sg}"),
                Shader::GemmCoop,
                with(coop_defines(cm, sg)),
                base | C::COOPERATIVE_MATRIX,
            ));
        }
    }
    for (what, shader, defs, caps) in builds {
        let src = source(shader, &defs).unwrap();
        assert!(src.contains("const LN: u32 = 1u;"), "{what}");
        let module = naga::front::wgsl::parse_str(&src)
            .unwrap_or_else(|e| panic!("{what} LN=1: parse error:\n{}", e.emit_to_string(&src)));
        let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps);
        v.subgroup_stages(naga::valid::ShaderStages::COMPUTE)
            .subgroup_operations(naga::valid::SubgroupOperationSet::all());
        v.validate(&module)
            .unwrap_or_else(|e| panic!("{what} LN=1: validation error: {e:?}"));
    }
}

/// The parameter block through a uniform buffer (adapters without immediates: the browser's
/// WebGPU): every shader validates with the uniform declaration and without the immediates
/// capability, and the immediate build needs it.
#[test]
fn every_shader_validates_with_uniform_parameters() {
    use naga::valid::Capabilities as C;
    for shader in Shader::ALL {
        let src = source_via(shader, &[], ParamsVia::Uniform).unwrap();
        assert!(
            !src.contains("var<immediate>") && src.contains(ParamsVia::Uniform.declaration()),
            "{}",
            shader.name()
        );
        let module = naga::front::wgsl::parse_str(&src).unwrap_or_else(|e| {
            panic!(
                "{}: parse error:\n{}",
                shader.name(),
                e.emit_to_string(&src)
            )
        });
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            C::all() - C::IMMEDIATES,
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{} (uniform parameters): {e:?}", shader.name()));
        let imm = naga::front::wgsl::parse_str(&source(shader, &[]).unwrap()).unwrap();
        assert!(
            naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                C::all() - C::IMMEDIATES
            )
            .validate(&imm)
            .is_err(),
            "{}: the immediate build validates without immediates",
            shader.name()
        );
    }
}

/// WGSL compilers other than naga (the browser's) reject a subgroup built-in anywhere in a
/// module compiled without subgroups, so only the subgroup and cooperative-matrix shaders may
/// call them: every other shader validates without the subgroup capability.
#[test]
fn only_the_subgroup_shaders_call_subgroup_built_ins() {
    use naga::valid::Capabilities as C;
    let subgroup = [
        Shader::GemmSg,
        Shader::ConvSg,
        Shader::AttentionSg,
        Shader::GemmCoop,
        Shader::AttentionCoop,
    ];
    for shader in Shader::ALL {
        let src = source(shader, &[]).unwrap();
        let module = naga::front::wgsl::parse_str(&src).unwrap();
        let ok = naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            C::all() - C::SUBGROUP - C::COOPERATIVE_MATRIX,
        )
        .validate(&module)
        .is_ok();
        assert_eq!(
            ok,
            !subgroup.contains(&shader),
            "{}: {}",
            shader.name(),
            if ok {
                "listed as a subgroup shader but needs no subgroups"
            } else {
                "calls subgroup built-ins: move those entry points to a subgroup shader of their own"
            }
        );
    }
}

/// Float literals every WGSL compiler accepts: `3.4028235e38` (f32::MAX as Rust prints it)
/// or `3.40282347e38` is above f32's largest value in exact decimal, which naga rounds and
/// the browser's compiler rejects ("cannot be represented as 'f32'"). The shaders write
/// f32::MAX exactly, as the hex float `0x1.fffffep+127f`.
#[test]
fn float_literals_are_representable_in_f32() {
    for shader in Shader::ALL {
        let src = source(shader, &[]).unwrap();
        for (i, line) in src.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            assert!(
                !code.contains("e38"),
                "{} line {}: a decimal literal near f32::MAX (write 0x1.fffffep+127f)",
                shader.name(),
                i + 1
            );
        }
    }
}

/// The module-scope `u32` constants of a shader, by name (naga keeps the unused ones).
fn u32_constants(shader: Shader) -> std::collections::BTreeMap<String, u32> {
    let src = source(shader, &[]).unwrap();
    let m = naga::front::wgsl::parse_str(&src).unwrap();
    m.constants
        .iter()
        .filter_map(|(_, c)| {
            let name = c.name.clone()?;
            match m.global_expressions[c.init] {
                naga::Expression::Literal(naga::Literal::U32(v)) => Some((name, v)),
                _ => None,
            }
        })
        .collect()
}

/// The codes the launchers write into parameter blocks are the shaders' named constants, as
/// the `Params` layouts are (tests/params_layout.rs): every `GemmFlags` bit is a `FLAG_*` of
/// shaders/flags.wgsl and back (the ACT field with its shift), and every `Act` code
/// (`kernels::act_code`) an `ACT_*` of shaders/erf.wgsl and back, in every shader that
/// includes them.
#[test]
fn flags_and_activation_codes_match_the_wgsl() {
    use samatcher::backend::Act;
    use samatcher::kernels::{act_code, gemm::GemmFlags};
    let shift = GemmFlags::ACT.bits().trailing_zeros();
    let mut flags: std::collections::BTreeMap<String, u32> = GemmFlags::all()
        .iter_names()
        .map(|(name, f)| (format!("FLAG_{name}"), f.bits()))
        .collect();
    assert_eq!(flags.len(), 7, "{flags:?}");
    flags.insert("FLAG_ACT_SHIFT".into(), shift);
    let mut acts = std::collections::BTreeMap::new();
    for a in [Act::None, Act::Gelu, Act::Relu, Act::Sigmoid] {
        // A new activation fails to compile here until it is listed (and named in erf.wgsl).
        let name = match a {
            Act::None => "ACT_NONE",
            Act::Gelu => "ACT_GELU",
            Act::Relu => "ACT_RELU",
            Act::Sigmoid => "ACT_SIGMOID",
        };
        acts.insert(name.to_string(), act_code(a));
        // The ACT field holds every code.
        let f = GemmFlags::activation(a);
        assert!(GemmFlags::ACT.contains(f), "{a:?}");
        assert_eq!(f.bits() >> shift, act_code(a), "{a:?}");
    }
    let subset = |c: &std::collections::BTreeMap<String, u32>, prefix: &str| {
        c.iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(n, v)| (n.clone(), *v))
            .collect::<std::collections::BTreeMap<_, _>>()
    };
    let mut checked = (0, 0);
    for shader in Shader::ALL {
        let c = u32_constants(shader);
        let (f, a) = (subset(&c, "FLAG_"), subset(&c, "ACT_"));
        if !f.is_empty() {
            assert_eq!(f, flags, "{}: FLAG_* (WGSL) vs GemmFlags", shader.name());
            checked.0 += 1;
        }
        if !a.is_empty() {
            assert_eq!(a, acts, "{}: ACT_* (WGSL) vs act_code", shader.name());
            checked.1 += 1;
        }
    }
    // The five GEMMs and the two convolutions take the flags; the GEMMs, the elementwise
    // and the norm shaders the activations.
    assert_eq!(checked, (7, 7));
}

/// An include named again (by the shader or by another include) is pulled in once.
#[test]
fn includes_are_expanded_once() {
    for shader in Shader::ALL {
        let src = source(shader, &[]).unwrap();
        assert!(
            !src.lines().any(|l| l.trim().starts_with("// @include")),
            "{}",
            shader.name()
        );
        for f in ["fn is_nan_f(", "fn activation(", "const FLAG_BIAS:"] {
            assert!(src.matches(f).count() <= 1, "{}: {f}", shader.name());
        }
    }
    assert_eq!(
        source(Shader::Gemm, &[])
            .unwrap()
            .matches("fn is_nan_f(")
            .count(),
        1
    );
}
