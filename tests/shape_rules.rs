//! The shape rules live once (`samatcher::shape`): both backends refuse the same bad shapes with
//! the same error, and accept the edge cases they used to disagree on (an empty `binary`
//! operand, `conv2d` with a zero-sized kernel, `permute` up to rank 8).

mod support;

use samatcher::backend::{
    Act, AttnScale, AttnSpec, BinOp, Cols, ConvSpec, Interp, Ln, MaskPost, MaskSelect,
    MaskUpsample, Qkv, Rope, SelectOpts, WinGrid, WindowAttn, Windows,
};
use samatcher::cpu::Cpu;
use samatcher::{Backend, Error, TensorLike};

/// One op call on any backend, from uploaded tensors of the given shapes.
type Call<B> = Box<dyn Fn(&B, &[<B as Backend>::Tensor]) -> samatcher::Result<Vec<usize>>>;

fn up<B: Backend>(be: &B, shapes: &[&[usize]]) -> Vec<B::Tensor> {
    shapes
        .iter()
        .map(|s| {
            let n: usize = s.iter().product();
            be.upload(s, &vec![0.5; n]).unwrap()
        })
        .collect()
}

/// Attention over q, k, v = `t[0..3]` with `width = heads·dh` columns from `start`; `t[extra]`
/// is the cosine logit scale (`extra == 3` with `mask_at == None`) or the mask (`mask_at`).
fn attn<B: Backend>(
    be: &B,
    t: &[B::Tensor],
    heads: usize,
    dh: usize,
    start: usize,
    mask_at: Option<usize>,
    rope: bool,
) -> samatcher::Result<B::Tensor> {
    let w = heads * dh;
    let mask = mask_at.filter(|&i| t[i].shape().len() == 3).map(|i| &t[i]);
    let scale = match mask_at {
        Some(i) if mask.is_none() => AttnScale::Cosine { logit_scale: &t[i] },
        _ => AttnScale::Dot(0.5),
    };
    let spec = AttnSpec {
        reduced: false,
        heads,
        head_dim: dh,
        scale,
        rope: rope.then(|| Rope {
            inv_freq: samatcher::rope::inv_freq(10000.0, dh).into(),
            offset_even: 0.0,
            offset_odd: 0.0,
        }),
        mask,
    };
    be.attention(
        Qkv::new(
            Cols::new(&t[0], start, w),
            Cols::new(&t[1], start, w),
            Cols::new(&t[2], start, w),
        ),
        &spec,
    )
}

/// Windowed attention of 1 head of 4 over packed qkv `t[0]` (12 wide) on a `(1, 4, 4)` k/v grid
/// with window 2; `q` the q grid, `pad` = `t[1]` when given.
fn win_attn<B: Backend>(
    be: &B,
    t: &[B::Tensor],
    q: WinGrid,
    kv: WinGrid,
    q_pool: bool,
) -> samatcher::Result<B::Tensor> {
    let spec = AttnSpec {
        reduced: false,
        heads: 1,
        head_dim: 4,
        scale: AttnScale::Dot(0.5),
        rope: None,
        mask: None,
    };
    let win = WindowAttn {
        batch: 1,
        q,
        kv,
        shift: 1,
        q_pool,
        pad: t.get(1),
    };
    be.window_attention(
        Qkv::new(
            Cols::new(&t[0], 0, 4),
            Cols::new(&t[0], 4, 4),
            Cols::new(&t[0], 8, 4),
        ),
        &spec,
        &win,
    )
}

const G4: WinGrid = WinGrid { h: 4, w: 4, ws: 2 };
const G2: WinGrid = WinGrid { h: 2, w: 2, ws: 1 };
const G4W3: WinGrid = WinGrid { h: 4, w: 4, ws: 3 };
const G4W0: WinGrid = WinGrid { h: 4, w: 4, ws: 0 };

/// `(op, input shapes, call)`; the call is generic so the same case runs on both backends.
macro_rules! cases {
    ($B:ty; $($name:literal, [$($s:expr),*], |$be:ident, $t:ident| $body:expr;)*) => {
        vec![$((
            $name,
            {
                let v: Vec<&[usize]> = vec![$({ let s: &[usize] = &$s; s }),*];
                v
            },
            Box::new(|$be: &$B, $t: &[<$B as Backend>::Tensor]| -> samatcher::Result<Vec<usize>> {
                Ok($body?.shape().to_vec())
            }) as Call<$B>,
        )),*]
    };
}

macro_rules! all_cases {
    ($B:ty) => {
        cases![$B;
            "reshape", [[2, 3]], |be, t| be.reshape(&t[0], &[7]);
            "permute", [[2, 3]], |be, t| be.permute(&t[0], &[0, 0]);
            "permute", [[2, 3]], |be, t| be.permute(&t[0], &[1]);
            "permute", [[1, 1, 1, 1, 1, 1, 1, 1, 2]], |be, t| be.permute(&t[0], &[8, 0, 1, 2, 3, 4, 5, 6, 7]);
            "permute", [[1, 2, 1, 3, 1, 1, 2]], |be, t| be.permute(&t[0], &[6, 5, 4, 3, 2, 1, 0]);
            "narrow", [[2, 3]], |be, t| be.narrow(&t[0], 2, 0, 1);
            "narrow", [[2, 3]], |be, t| be.narrow(&t[0], 1, 2, 2);
            "narrow", [[2, 3]], |be, t| be.narrow(&t[0], 1, usize::MAX, 2);
            "concat", [[2, 3], [2, 4]], |be, t| be.concat(&[&t[0], &t[1]], 0);
            "concat", [[2, 3]], |be, t| be.concat(&[&t[0]], 2);
            "concat", [[2, 3]], |be, _t| be.concat(&[], 0);
            "linear", [[2, 3], [4, 5]], |be, t| be.linear(&t[0], &t[1], None, Act::None, None);
            "linear", [[2, 3], [4, 3], [5]], |be, t| be.linear(&t[0], &t[1], Some(&t[2]), Act::None, None);
            "linear", [[2, 3], [4, 3], [2, 3]], |be, t| be.linear(&t[0], &t[1], None, Act::Gelu, Some(&t[2]));
            "linear", [[2, 3], [4, 3, 1]], |be, t| be.linear(&t[0], &t[1], None, Act::None, None);
            "linear", [[3, 2, 5], [2, 4, 5]], |be, t| be.linear(&t[0], &t[1], None, Act::None, None);
            "linear", [[5], [1, 4, 5]], |be, t| be.linear(&t[0], &t[1], None, Act::None, None);
            "linear", [[2, 3, 5], [2, 4, 5], [4]], |be, t| be.linear(&t[0], &t[1], Some(&t[2]), Act::None, None);
            "linear", [[2, 3, 5], [2, 4, 5, 1]], |be, t| be.linear(&t[0], &t[1], None, Act::None, None);
            "matmul", [[2, 3, 4], [2, 5, 6]], |be, t| be.matmul(&t[0], &t[1], false, 1.0);
            "matmul", [[2, 3, 4], [3, 4, 6]], |be, t| be.matmul(&t[0], &t[1], false, 1.0);
            "matmul", [[2, 3, 4], [4, 6]], |be, t| be.matmul(&t[0], &t[1], true, 1.0);
            "unary", [[0]], |be, t| be.unary(&t[0], Act::Gelu);
            "binary", [[2, 3], [4]], |be, t| be.binary(&t[0], &t[1], BinOp::Add);
            "binary", [[2, 3], [0]], |be, t| be.binary(&t[0], &t[1], BinOp::Mul);
            "binary", [[0], [0]], |be, t| be.binary(&t[0], &t[1], BinOp::Sub);
            "softmax", [[]], |be, t| be.softmax(&t[0]);
            "layer_norm", [[2, 3], [3], [4]], |be, t| be.layer_norm(&t[0], &Ln::new(&t[1], &t[2], 1e-5));
            "layer_norm", [[2, 0], [0], [0]], |be, t| be.layer_norm(&t[0], &Ln::new(&t[1], &t[2], 1e-5));
            "layer_norm2d", [[2, 3, 4], [3], [3]], |be, t| be.layer_norm2d(&t[0], &Ln::new(&t[1], &t[2], 1e-6), Act::None);
            "layer_norm2d", [[1, 3, 2, 2], [2], [3]], |be, t| be.layer_norm2d(&t[0], &Ln::new(&t[1], &t[2], 1e-6), Act::None);
            "conv2d", [[1, 3, 5, 5], [4, 3, 0, 3]], |be, t| be.conv2d(&t[0], &ConvSpec::new(&t[1], None, 1, 0), None);
            "conv2d", [[1, 3, 5, 5], [4, 2, 3, 3]], |be, t| be.conv2d(&t[0], &ConvSpec::new(&t[1], None, 1, 1), None);
            "conv2d", [[1, 3, 5, 5], [4, 3, 3, 3]], |be, t| be.conv2d(&t[0], &ConvSpec::new(&t[1], None, 0, 1), None);
            "conv2d", [[1, 3, 2, 2], [4, 3, 5, 5]], |be, t| be.conv2d(&t[0], &ConvSpec::new(&t[1], None, 1, 1), None);
            "conv2d", [[1, 3, 5, 5], [4, 3, 3, 3], [3]], |be, t| be.conv2d(&t[0], &ConvSpec::new(&t[1], Some(&t[2]), 1, 1), None);
            "conv2d", [[3, 5, 5], [4, 3, 3, 3]], |be, t| be.conv2d(&t[0], &ConvSpec::new(&t[1], None, 1, 1), None);
            "conv_transpose2x2", [[1, 3, 2, 2], [3, 4, 3, 3]], |be, t| be.conv_transpose2x2(&t[0], &t[1], None, None);
            "conv_transpose2x2", [[1, 3, 2, 2], [2, 4, 2, 2]], |be, t| be.conv_transpose2x2(&t[0], &t[1], None, None);
            "conv_transpose2x2", [[1, 3, 2, 2], [3, 4, 2, 2], [3]], |be, t| be.conv_transpose2x2(&t[0], &t[1], Some(&t[2]), None);
            "conv2d", [[1, 3, 5, 5], [4, 3, 3, 3], [1, 4, 5, 4]], |be, t| be.conv2d(&t[0], &ConvSpec::new(&t[1], None, 1, 1), Some(&t[2]));
            "conv_transpose2x2", [[1, 3, 2, 2], [3, 4, 2, 2], [1, 4, 4, 2]], |be, t| be.conv_transpose2x2(&t[0], &t[1], None, Some(&t[2]));
            "maxpool2x2", [[1, 1, 4, 3]], |be, t| be.maxpool2x2(&t[0]);
            "maxpool2x2", [[4, 4, 3]], |be, t| be.maxpool2x2(&t[0]);
            "window_partition", [[1, 4, 4, 3]], |be, t| be.window_partition(&t[0], 0, 0);
            "window_partition", [[1, 0, 4, 3]], |be, t| be.window_partition(&t[0], 2, 0);
            "window_partition", [[4, 4, 3]], |be, t| be.window_partition(&t[0], 2, 0);
            "window_unpartition", [[4, 4, 3]], |be, t| be.window_unpartition(&t[0], Windows::new(1, (4, 4, 3), 0));
            "window_unpartition", [[4, 4, 3]], |be, t| be.window_unpartition(&t[0], Windows::new(1, (4, 4, 0), 0));
            "window_unpartition", [[4, 3]], |be, t| be.window_unpartition(&t[0], Windows::new(1, (4, 4, 2), 0));
            "resize", [[4]], |be, t| be.resize(&t[0], 2, 2, Interp::Nearest);
            "resize", [[1, 0, 4]], |be, t| be.resize(&t[0], 2, 2, Interp::Nearest);
            "resize", [[1, 3, 4]], |be, t| be.resize(&t[0], 0, 2, Interp::Nearest);
            "upsample_mask", [[3, 4]], |be, t| be.upsample_mask(&t[0], &MaskUpsample::new(8, (8, 8), (5, 5), MaskPost::None));
            "upsample_mask", [[1, 3, 4]], |be, t| be.upsample_mask(&t[0], &MaskUpsample::new(8, (9, 8), (5, 5), MaskPost::None));
            "upsample_mask", [[1, 3, 4]], |be, t| be.upsample_mask(&t[0], &MaskUpsample::new(8, (8, 8), (0, 5), MaskPost::Sigmoid));
            "select_masks", [[2, 3, 5], [2, 4]], |be, t| be.select_masks(&t[0], &t[1], SelectOpts::new(0.05, 0.98, MaskSelect::Official)).map(|s| s.selected);
            "select_masks", [[2, 4, 5], [3, 4]], |be, t| be.select_masks(&t[0], &t[1], SelectOpts::new(0.05, 0.98, MaskSelect::Official)).map(|s| s.selected);
            "attention", [[2, 3, 8], [2, 5, 8], [2, 5, 8]], |be, t| attn(be, t, 2, 4, 0, None, false);
            "attention", [[2, 3, 8], [2, 5, 8], [2, 4, 8]], |be, t| attn(be, t, 2, 4, 0, None, false);
            "attention", [[2, 3, 8], [1, 5, 8], [2, 5, 8]], |be, t| attn(be, t, 2, 4, 0, None, false);
            "attention", [[2, 3, 8], [2, 5, 8], [2, 5, 8]], |be, t| attn(be, t, 2, 4, 2, None, false);
            "attention", [[2, 3, 8], [2, 5, 8], [2, 5, 8]], |be, t| attn(be, t, 0, 4, 0, None, false);
            "attention", [[2, 3, 6], [2, 5, 6], [2, 5, 6]], |be, t| attn(be, t, 2, 3, 0, None, true);
            "attention", [[2, 3, 8], [2, 0, 8], [2, 0, 8]], |be, t| attn(be, t, 2, 4, 0, None, false);
            "attention", [[2, 3, 8], [2, 5, 8], [2, 5, 8], [3]], |be, t| attn(be, t, 2, 4, 0, Some(3), false);
            "attention", [[2, 3, 8], [2, 5, 8], [2, 5, 8], [1, 3, 4]], |be, t| attn(be, t, 2, 4, 0, Some(3), false);
            "attention", [[3, 8], [2, 5, 8], [2, 5, 8]], |be, t| attn(be, t, 2, 4, 0, None, false);
            "window_attention", [[1, 4, 4, 12]], |be, t| win_attn(be, t, G4, G4, false);
            "window_attention", [[1, 16, 12], [12]], |be, t| win_attn(be, t, G4, G4, false);
            "window_attention", [[1, 4, 4, 12]], |be, t| win_attn(be, t, G2, G4, true);
            "window_attention", [[1, 4, 4, 12]], |be, t| win_attn(be, t, G2, G4, false);
            "window_attention", [[1, 4, 3, 12]], |be, t| win_attn(be, t, G4, G4, false);
            "window_attention", [[1, 4, 4, 12], [8]], |be, t| win_attn(be, t, G4, G4, false);
            "window_attention", [[1, 4, 4, 12]], |be, t| win_attn(be, t, G4W3, G4, false);
            "window_attention", [[1, 4, 4, 12]], |be, t| win_attn(be, t, G4W0, G4, false);
            "window_attention", [[1, 4, 4, 8]], |be, t| win_attn(be, t, G4, G4, false);
        ]
    };
}

fn outcomes<B: Backend>(be: &B) -> Vec<(String, Result<Vec<usize>, String>)> {
    let cases: Vec<(&str, Vec<&[usize]>, Call<B>)> = all_cases!(B);
    cases
        .into_iter()
        .map(|(name, shapes, call)| {
            let t = up(be, &shapes);
            let r = call(be, &t).map_err(|e| {
                assert!(matches!(e, Error::Shape { .. }), "{name} {shapes:?}: {e}");
                e.to_string()
            });
            (format!("{name} {shapes:?}"), r)
        })
        .collect()
}

/// Every case gives the same outcome on both backends: the same output shape or the same
/// shape error (the refusals are the point: most cases are bad).
#[test]
fn both_backends_apply_the_same_shape_rules() {
    let cpu = outcomes(&Cpu::new());
    let refused = cpu.iter().filter(|(_, r)| r.is_err()).count();
    assert!(
        refused >= 35,
        "only {refused} cases refused on the CPU: {cpu:#?}"
    );
    // The former CPU/GPU disagreements, now decided once.
    let get = |cases: &[(String, Result<Vec<usize>, String>)], n: &str| {
        cases.iter().find(|(k, _)| k == n).unwrap().1.clone()
    };
    assert!(get(&cpu, "conv2d [[1, 3, 5, 5], [4, 3, 0, 3]]").is_err());
    assert!(get(&cpu, "binary [[0], [0]]").is_err());
    assert_eq!(
        get(&cpu, "permute [[1, 2, 1, 3, 1, 1, 2]]"),
        Ok(vec![2, 1, 1, 3, 1, 2, 1])
    );
    let Some(gpu) = support::gpu_or_skip() else {
        return;
    };
    let gpu = outcomes(&gpu);
    for ((name, c), (_, g)) in cpu.iter().zip(&gpu) {
        assert_eq!(c, g, "{name}: CPU vs GPU");
    }
}
