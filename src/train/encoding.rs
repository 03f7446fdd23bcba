//! NeRF's positional encoding with BARF's coarse-to-fine mask, and its backward pass.
//!
//! γ(x) = [x, w_k sin(2^k π x), w_k cos(2^k π x) for k < L], with the window w_k(α) = (1 − cos(π
//! clamp(α − k, 0, 1)))/2 and α = L · (progress − start)/(end − start) (BARF, Lin et al. 2021): high
//! frequencies open gradually so early pose gradients come from a smooth field. This module only
//! encodes; the network that consumes the encoding lives in `field::mlp`.

use std::f32::consts::PI;

/// Encoded width of a 3-vector with `n_freqs` frequencies.
pub const fn encoded_dim(n_freqs: usize) -> usize {
    3 + 6 * n_freqs
}

/// BARF's per-frequency window weights at training progress `progress` ∈ [0, 1]. Before `start`
/// only the identity term passes; after `end` every frequency is fully open.
pub fn c2f_weights(n_freqs: usize, progress: f64, start: f64, end: f64) -> Vec<f32> {
    let alpha = if end <= start {
        n_freqs as f64
    } else {
        n_freqs as f64 * ((progress - start) / (end - start)).clamp(0.0, 1.0)
    };
    (0..n_freqs)
        .map(|k| {
            let t = (alpha - k as f64).clamp(0.0, 1.0);
            ((1.0 - (std::f64::consts::PI * t).cos()) * 0.5) as f32
        })
        .collect()
}

/// Write γ(x) into `out` (length `encoded_dim(weights.len())`), layout [x, per axis a: per k: sin, cos].
pub fn encode(x: [f32; 3], weights: &[f32], out: &mut [f32]) {
    out[..3].copy_from_slice(&x);
    let l = weights.len();
    for a in 0..3 {
        for (k, &w) in weights.iter().enumerate() {
            let f = PI * (1u32 << k) as f32;
            let (s, c) = (f * x[a]).sin_cos();
            let base = 3 + (a * l + k) * 2;
            out[base] = w * s;
            out[base + 1] = w * c;
        }
    }
}

/// ∂L/∂x from ∂L/∂γ(x).
pub fn encode_backward(x: [f32; 3], weights: &[f32], d_out: &[f32]) -> [f32; 3] {
    let mut dx = [d_out[0], d_out[1], d_out[2]];
    let l = weights.len();
    for a in 0..3 {
        for (k, &w) in weights.iter().enumerate() {
            if w == 0.0 {
                continue;
            }
            let f = PI * (1u32 << k) as f32;
            let (s, c) = (f * x[a]).sin_cos();
            let base = 3 + (a * l + k) * 2;
            dx[a] += w * f * (c * d_out[base] - s * d_out[base + 1]);
        }
    }
    dx
}
