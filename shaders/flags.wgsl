// The bits of the GEMM parameter block's `flags` word (gemm_common.wgsl), named once for the
// shaders; `GemmFlags` in src/kernels/gemm.rs names them for the launchers, and
// tests/shaders_naga.rs checks that the two agree. The convolutions' `flags`
// (conv_common.wgsl) use FLAG_BIAS and FLAG_RESIDUAL.

const FLAG_BIAS: u32 = 1u;            // add the bias
const FLAG_RESIDUAL: u32 = 2u;        // add R (after the activation)
const FLAG_TRANS_B: u32 = 4u;         // B is (N, K) (a Linear weight), else (K, N)
const FLAG_BIAS_PER_GROUP: u32 = 8u;  // the bias is row g0 + z of a (G, N) bias
const FLAG_ACT_SHIFT: u32 = 4u;
const FLAG_ACT: u32 = 3u << FLAG_ACT_SHIFT; // the activation's code (ACT_*, erf.wgsl)
const FLAG_BIAS_PER_ROW: u32 = 64u;   // bias[m] (a 1×1 convolution's output channel), not bias[n]
const FLAG_LN: u32 = 128u;            // the LN prologue is on (for the cost model: the kernels
                                      // follow the `LN` define)
