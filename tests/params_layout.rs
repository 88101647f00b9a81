//! Every kernel's Rust-side declaration (`kernels::all_kernels`: shader, entry point, binding
//! access, `Params` layout from `size_of`/`offset_of!`) matches its WGSL, reflected with naga:
//! struct size, member offsets, names and scalar types of the immediate block, binding indices
//! and access modes. No adapter needed.

use std::collections::BTreeSet;

use naga::{AddressSpace, ScalarKind, StorageAccess, TypeInner};
use samatcher::gpu::shaders::{source, Shader, INCLUDES};
use samatcher::kernels::{all_kernels, Scalar};

fn module(shader: Shader) -> naga::Module {
    let src = source(shader, &[]).unwrap();
    naga::front::wgsl::parse_str(&src)
        .unwrap_or_else(|e| panic!("{}: {}", shader.name(), e.emit_to_string(&src)))
}

fn scalar(s: naga::Scalar, what: &str) -> Scalar {
    match (s.kind, s.width) {
        (ScalarKind::Uint, 4) => Scalar::U32,
        (ScalarKind::Float, 4) => Scalar::F32,
        other => panic!("{what}: unsupported parameter scalar {other:?}"),
    }
}

/// The immediate block as 4-byte words `(offset, scalar)`, its scalar members `(name,
/// offset)` and its size.
type Block = (Vec<(usize, Scalar)>, Vec<(String, usize)>, usize);

fn immediate_block(m: &naga::Module, what: &str) -> Block {
    let imm: Vec<_> = m
        .global_variables
        .iter()
        .filter(|(_, g)| g.space == AddressSpace::Immediate)
        .collect();
    assert_eq!(imm.len(), 1, "{what}: one immediate block");
    let TypeInner::Struct { members, span } = &m.types[imm[0].1.ty].inner else {
        panic!("{what}: the immediate block is not a struct");
    };
    let (mut words, mut names) = (Vec::new(), Vec::new());
    for mem in members {
        let name = mem.name.clone().unwrap_or_default();
        let off = mem.offset as usize;
        match m.types[mem.ty].inner {
            TypeInner::Scalar(s) => {
                words.push((off, scalar(s, what)));
                names.push((name, off));
            }
            TypeInner::Vector { size, scalar: s } => {
                for i in 0..size as usize {
                    words.push((off + 4 * i, scalar(s, what)));
                }
            }
            ref t => panic!("{what}: member `{name}` has unsupported type {t:?}"),
        }
    }
    (words, names, *span as usize)
}

#[test]
fn params_and_bindings_match_the_wgsl() {
    let kernels = all_kernels();
    let mut seen = BTreeSet::new();
    for k in &kernels {
        let what = format!("{}::{}", k.shader.name(), k.entry);
        assert!(seen.insert((k.shader, k.entry)), "{what} declared twice");
        let m = module(k.shader);
        assert!(
            m.entry_points
                .iter()
                .any(|e| e.name == k.entry && e.stage == naga::ShaderStage::Compute),
            "{what}: no such compute entry point"
        );
        // Parameter block.
        let (words, names, span) = immediate_block(&m, &what);
        let p = &k.params;
        assert_eq!(p.size, span, "{what}: Params size (Rust vs WGSL)");
        let ours: Vec<(usize, Scalar)> = p
            .fields
            .iter()
            .flat_map(|f| (0..f.count).map(move |i| (f.offset + 4 * i, f.scalar)))
            .collect();
        assert_eq!(
            ours, words,
            "{what}: Params words (offset, type), Rust vs WGSL"
        );
        for (name, off) in &names {
            let f = p.fields.iter().find(|f| f.offset == *off).unwrap();
            assert_eq!(
                (f.name, f.count),
                (name.as_str(), 1),
                "{what}: member at offset {off}"
            );
        }
        // Bindings: group 0, indices 0..n, each with the declared name, and `read` exactly
        // where the launcher binds read-only.
        let mut binds: Vec<(u32, u32, String, bool)> = m
            .global_variables
            .iter()
            .filter_map(|(_, g)| match g.space {
                AddressSpace::Storage { access } => {
                    let b = g.binding.as_ref().expect("storage binding");
                    let name = g.name.clone().unwrap_or_default();
                    Some((
                        b.group,
                        b.binding,
                        name,
                        !access.contains(StorageAccess::STORE),
                    ))
                }
                _ => None,
            })
            .collect();
        binds.sort();
        let want: Vec<(u32, u32, String, bool)> = k
            .bindings
            .iter()
            .enumerate()
            .map(|(i, b)| (0, i as u32, b.name.to_string(), b.read_only))
            .collect();
        assert_eq!(
            binds, want,
            "{what}: (group, binding, name, read-only), WGSL vs Rust"
        );
    }
    // Every compute entry point of every shader has its declaration.
    for shader in Shader::ALL {
        for e in &module(shader).entry_points {
            assert!(
                seen.contains(&(shader, e.name.as_str())),
                "{}::{} has no kernel declaration",
                shader.name(),
                e.name
            );
        }
    }
    // Every file under shaders/ is a shader family or an include.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    for f in std::fs::read_dir(dir).unwrap() {
        let name = f.unwrap().file_name().to_string_lossy().into_owned();
        let stem = name.strip_suffix(".wgsl").unwrap_or(&name).to_string();
        assert!(
            Shader::ALL.iter().any(|s| s.name() == stem)
                || INCLUDES.iter().any(|(n, _)| *n == stem),
            "shaders/{name} is not embedded"
        );
    }
}

/// The element scalar of a storage binding's type (`array<T>`, `array<vecN<T>>`).
fn element_scalar(m: &naga::Module, ty: naga::Handle<naga::Type>) -> naga::Scalar {
    match &m.types[ty].inner {
        TypeInner::Array { base, .. } => element_scalar(m, *base),
        TypeInner::Vector { scalar, .. } | TypeInner::Scalar(scalar) => *scalar,
        t => panic!("unexpected binding type {t:?}"),
    }
}

/// Every binding's element type matches the kernel's declaration (`Binding::dtype`, what each
/// dispatch checks its operands against): in the default build every binding is
/// f32; in the f16-weight build (`WT` = f16) exactly the `Dt::Wt` / `Dt::WtPacked` bindings are
/// f16.
#[test]
fn binding_dtypes_match_the_wgsl() {
    use samatcher::gpu::{shaders::Def, DType};
    use samatcher::kernels::Dt;
    let mut f16_kernels = 0;
    for k in all_kernels() {
        let what = format!("{}::{}", k.shader.name(), k.entry);
        let wt = |i: usize| {
            matches!(
                k.bindings.get(i).map(|b| b.dtype),
                Some(Dt::Wt | Dt::WtPacked)
            )
        };
        let has_wt = (0..k.bindings.len()).any(wt);
        let builds: Vec<(bool, Vec<(&str, Def)>)> = if has_wt {
            vec![(false, vec![]), (true, vec![("WT", Def::Elem(DType::F16))])]
        } else {
            vec![(false, vec![])]
        };
        for (f16, defs) in builds {
            let src = source(k.shader, &defs).unwrap();
            let m = naga::front::wgsl::parse_str(&src)
                .unwrap_or_else(|e| panic!("{what}: {}", e.emit_to_string(&src)));
            for (_, g) in m.global_variables.iter() {
                let AddressSpace::Storage { .. } = g.space else {
                    continue;
                };
                let i = g.binding.as_ref().unwrap().binding as usize;
                let s = element_scalar(&m, g.ty);
                let want_f16 = f16 && wt(i);
                let want = if want_f16 { 2 } else { 4 };
                assert_eq!(
                    (s.kind, s.width),
                    (ScalarKind::Float, want),
                    "{what} (WT f16: {f16}): binding {i}"
                );
                f16_kernels += want_f16 as usize;
            }
        }
    }
    // The five GEMM variants and the six conv entry points read f16 weights; the conv weight
    // pack reads and writes them.
    assert_eq!(f16_kernels, 13);
}
