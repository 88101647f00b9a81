// PyTorch's NaN semantics (`// @include nan`).
// NaN is tested on the bits, so that no fast-math assumption of a driver can fold it away.

fn is_nan_f(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7fffffffu) > 0x7f800000u;
}

// torch.relu: NaN stays NaN (`max(v, 0)` would return 0).
fn relu_nan(v: f32) -> f32 {
    return select(max(v, 0.0), v, is_nan_f(v));
}

// The max of max-pool: NaN if either operand is NaN.
fn max_nan(a: f32, b: f32) -> f32 {
    return select(max(a, b), a + b, is_nan_f(a) || is_nan_f(b));
}
