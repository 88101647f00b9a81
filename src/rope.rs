//! The 1-D RoPE table, backend-independent: the CPU reference rotates with it and the GPU
//! launcher uploads it laid out for the attention kernel.

use crate::backend::Rope;

/// The RoPE frequencies `1 / base^(2i/d)`, `i < d/2`, computed in f32 (as the official code's
/// `inv_freq` buffer).
pub fn inv_freq(base: f32, d: usize) -> Vec<f32> {
    (0..d / 2)
        .map(|i| 1.0f32 / base.powf((2 * i) as f32 / d as f32))
        .collect()
}

/// RoPE tables: `cos[p·half + i]`, `sin[..]` in f32, exactly as documented on [`Rope`].
pub struct RopeTable {
    pub half: usize,
    pub cos: Vec<f32>,
    pub sin: Vec<f32>,
}

impl RopeTable {
    /// The table of `n` positions for head dim `d` (`r.inv_freq` holds `d/2` frequencies:
    /// [`crate::shape::attention`] checks it).
    pub fn new(r: &Rope, d: usize, n: usize) -> Self {
        let half = d / 2;
        let inv = &r.inv_freq;
        let mut cos = vec![0f32; n * half];
        let mut sin = vec![0f32; n * half];
        for p in 0..n {
            let off = if p % 2 == 0 {
                r.offset_even
            } else {
                r.offset_odd
            };
            let t = p as f32 + off;
            for i in 0..half {
                let th = t * inv[i];
                cos[p * half + i] = th.cos();
                sin[p * half + i] = th.sin();
            }
        }
        RopeTable { half, cos, sin }
    }
}
