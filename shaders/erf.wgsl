// The activations (`// @include erf`): GELU, sigmoid, and `activation` by code.

// @include nan

// erfc with relative error < 1.2e-7 everywhere (Chebyshev fit, Numerical Recipes `erfcc`).
fn erfc_approx(xv: f32) -> f32 {
    let z = abs(xv);
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t * exp(-z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 +
        t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 +
        t * (-0.82215223 + t * 0.17087277)))))))));
    return select(2.0 - r, r, xv >= 0.0);
}

// Exact-erf GELU: 0.5·x·(1+erf(x/√2)) = 0.5·x·erfc(−x/√2).
// NaN propagates, as in torch.nn.functional.gelu.
fn gelu(v: f32) -> f32 {
    return select(0.5 * v * erfc_approx(-v * 0.70710678118654752), v, is_nan_f(v));
}

// Logistic sigmoid (the elementwise kernel and the GEMM epilogue).
fn sigmoid(v: f32) -> f32 {
    return 1.0 / (1.0 + exp(-v));
}

// The activation codes: `act_code` of `Act` in src/kernels/mod.rs (tests/shaders_naga.rs
// checks that they agree). The GEMM epilogue (flags bits FLAG_ACT), LayerNorm2d and the
// elementwise `unary` take them.
const ACT_NONE: u32 = 0u;
const ACT_GELU: u32 = 1u;
const ACT_RELU: u32 = 2u;
const ACT_SIGMOID: u32 = 3u;

// Activation `code` (ACT_*) of v.
fn activation(v: f32, code: u32) -> f32 {
    if (code == ACT_GELU) { return gelu(v); }
    if (code == ACT_RELU) { return relu_nan(v); }
    if (code == ACT_SIGMOID) { return sigmoid(v); }
    return v;
}
