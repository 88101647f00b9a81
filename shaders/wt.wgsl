// The weight element type `WT` of the GEMMs' B and the convolutions' weights (`// @include
// wt`): f32, or f16 for f16 weights (launcher `// @define`, which then also adds
// `enable f16;`). The kernels read it into f32 registers (gemm_coop stages it into its f16
// tiles as it is); accumulation stays f32.
alias WT = f32; // @define WT
