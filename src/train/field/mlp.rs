//! The paper's field (NeRF / NeRF--): an 8×256 ReLU MLP on the positional encoding of the point, the
//! encoding concatenated again at the input of layer 5, a ReLU density head, a 256-wide feature that
//! is joined with the encoded view direction into a 128-wide ReLU layer and a sigmoid radiance
//! (one channel: our frames are grayscale). Forward and backward are hand-written over batches of
//! samples with a row-blocked f32 matmul; this is correct and deliberately simple, not fast: it is
//! kept for reproducing the paper and for comparison with the grid.
//!
//! Units: σ = DENSITY_SCALE · ReLU(raw), the same length unit as the grid (box half-width), so a
//! sample spacing means the same in both fields. Parameters live in one flat vector (one Adam, one
//! safetensors tensor per layer).

use super::grid::DENSITY_SCALE;
use crate::train::encoding::{encode, encode_backward, encoded_dim};
use crate::train::rng::Rng;

/// Shape of the network.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MlpSpec {
    pub width: usize,
    pub depth: usize,
    /// Index of the trunk layer whose input is [h, γ(x)] (NeRF's skip; 5 in the paper).
    pub skip: usize,
    pub pos_freqs: usize,
    pub dir_freqs: usize,
    pub head_width: usize,
}

impl Default for MlpSpec {
    fn default() -> Self {
        MlpSpec { width: 256, depth: 8, skip: 5, pos_freqs: 10, dir_freqs: 4, head_width: 128 }
    }
}

/// One dense layer inside the flat parameter vector: weights in×out (input-major), then bias.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layer {
    pub n_in: usize,
    pub n_out: usize,
    pub w: usize,
    pub b: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub spec: MlpSpec,
    pub layers: Vec<Layer>,
    pub params: Vec<f32>,
}

/// Activations of one batch kept for the backward pass.
#[derive(Clone, Debug, Default)]
pub struct MlpCache {
    pub n: usize,
    pub pos: Vec<[f32; 3]>,
    pub dirs: Vec<[f32; 3]>,
    pub enc: Vec<f32>,
    pub dir_enc: Vec<f32>,
    /// Post-ReLU outputs of the trunk layers.
    pub h: Vec<Vec<f32>>,
    pub sigma_raw: Vec<f32>,
    pub feat: Vec<f32>,
    pub head: Vec<f32>,
    pub radiance: Vec<f32>,
}

impl Mlp {
    /// PyTorch's default initialisation (uniform ±1/√fan_in for weights and biases), seeded.
    pub fn new(spec: MlpSpec, seed: u64) -> Mlp {
        let pe = encoded_dim(spec.pos_freqs);
        let de = encoded_dim(spec.dir_freqs);
        let mut shapes = Vec::new();
        for l in 0..spec.depth {
            let n_in = if l == 0 {
                pe
            } else if l == spec.skip {
                spec.width + pe
            } else {
                spec.width
            };
            shapes.push((n_in, spec.width));
        }
        shapes.push((spec.width, 1)); // density head
        shapes.push((spec.width, spec.width)); // feature
        shapes.push((spec.width + de, spec.head_width)); // view-dependent layer
        shapes.push((spec.head_width, 1)); // radiance head
        let mut layers = Vec::new();
        let mut off = 0;
        for (n_in, n_out) in shapes {
            layers.push(Layer { n_in, n_out, w: off, b: off + n_in * n_out });
            off += n_in * n_out + n_out;
        }
        let mut params = vec![0.0f32; off];
        let mut rng = Rng::for_step(seed, u64::MAX, 0x4D4C_50);
        for layer in &layers {
            let bound = 1.0 / (layer.n_in as f32).sqrt();
            for p in &mut params[layer.w..layer.b + layer.n_out] {
                *p = (rng.next_f32() * 2.0 - 1.0) * bound;
            }
        }
        Mlp { spec, layers, params }
    }

    pub fn n_params(&self) -> usize {
        self.params.len()
    }

    /// Density and radiance for a batch of points and unit view directions. `c2f` are the BARF
    /// window weights of the position encoding (length `pos_freqs`).
    pub fn forward(
        &self,
        pos: &[[f32; 3]],
        dirs: &[[f32; 3]],
        c2f: &[f32],
        cache: &mut MlpCache,
    ) -> (Vec<f32>, Vec<f32>) {
        let s = &self.spec;
        let n = pos.len();
        let pe = encoded_dim(s.pos_freqs);
        let de = encoded_dim(s.dir_freqs);
        let dir_w = vec![1.0f32; s.dir_freqs];
        cache.n = n;
        cache.pos = pos.to_vec();
        cache.dirs = dirs.to_vec();
        cache.enc = vec![0.0; n * pe];
        cache.dir_enc = vec![0.0; n * de];
        for i in 0..n {
            encode(pos[i], c2f, &mut cache.enc[i * pe..(i + 1) * pe]);
            encode(dirs[i], &dir_w, &mut cache.dir_enc[i * de..(i + 1) * de]);
        }
        cache.h.clear();
        for l in 0..s.depth {
            let layer = self.layers[l];
            let mut out = bias_rows(&self.params[layer.b..layer.b + layer.n_out], n);
            if l == 0 {
                mm_acc(&mut out, &cache.enc, &self.params[layer.w..], n, pe, s.width, pe, 0);
            } else {
                let prev = &cache.h[l - 1];
                mm_acc(&mut out, prev, &self.params[layer.w..], n, s.width, s.width, s.width, 0);
                if l == s.skip {
                    let w_enc = &self.params[layer.w + s.width * s.width..];
                    mm_acc(&mut out, &cache.enc, w_enc, n, pe, s.width, pe, 0);
                }
            }
            out.iter_mut().for_each(|v| *v = v.max(0.0));
            cache.h.push(out);
        }
        let last = &cache.h[s.depth - 1];
        let ls = self.layers[s.depth];
        let mut sigma_raw = bias_rows(&self.params[ls.b..ls.b + 1], n);
        mm_acc(&mut sigma_raw, last, &self.params[ls.w..], n, s.width, 1, s.width, 0);
        let lf = self.layers[s.depth + 1];
        let mut feat = bias_rows(&self.params[lf.b..lf.b + s.width], n);
        mm_acc(&mut feat, last, &self.params[lf.w..], n, s.width, s.width, s.width, 0);
        let lh = self.layers[s.depth + 2];
        let mut head = bias_rows(&self.params[lh.b..lh.b + s.head_width], n);
        mm_acc(&mut head, &feat, &self.params[lh.w..], n, s.width, s.head_width, s.width, 0);
        mm_acc(&mut head, &cache.dir_enc, &self.params[lh.w + s.width * s.head_width..], n, de, s.head_width, de, 0);
        head.iter_mut().for_each(|v| *v = v.max(0.0));
        let lr = self.layers[s.depth + 3];
        let mut rad_raw = bias_rows(&self.params[lr.b..lr.b + 1], n);
        mm_acc(&mut rad_raw, &head, &self.params[lr.w..], n, s.head_width, 1, s.head_width, 0);
        let sigma: Vec<f32> = sigma_raw.iter().map(|&r| DENSITY_SCALE * r.max(0.0)).collect();
        let radiance: Vec<f32> = rad_raw.iter().map(|&r| 1.0 / (1.0 + (-r).exp())).collect();
        cache.sigma_raw = sigma_raw;
        cache.feat = feat;
        cache.head = head;
        cache.radiance = radiance.clone();
        (sigma, radiance)
    }

    /// Accumulate parameter gradients into `grad` (same layout as `params`) and return ∂L/∂x and
    /// ∂L/∂dir per sample, from ∂L/∂σ and ∂L/∂c.
    pub fn backward(
        &self,
        cache: &MlpCache,
        c2f: &[f32],
        d_sigma: &[f32],
        d_radiance: &[f32],
        grad: &mut [f32],
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let s = &self.spec;
        let n = cache.n;
        let pe = encoded_dim(s.pos_freqs);
        let de = encoded_dim(s.dir_freqs);
        let (w, hw) = (s.width, s.head_width);
        // Radiance head.
        let d_rad_raw: Vec<f32> =
            (0..n).map(|i| d_radiance[i] * cache.radiance[i] * (1.0 - cache.radiance[i])).collect();
        let lr = self.layers[s.depth + 3];
        let mut d_head = vec![0.0f32; n * hw];
        mm_back(&mut d_head, &mut grad[lr.w..lr.b + 1], &cache.head, &d_rad_raw, &self.params[lr.w..], n, hw, 1, hw, 0);
        relu_mask(&mut d_head, &cache.head);
        // View-dependent layer: input [feat, γ(dir)].
        let lh = self.layers[s.depth + 2];
        let mut d_feat = vec![0.0f32; n * w];
        let mut d_dir_enc = vec![0.0f32; n * de];
        {
            let (gw, gb) = split_grad(grad, lh);
            mm_back_x(&mut d_feat, &d_head, &self.params[lh.w..], n, w, hw, w, 0);
            mm_back_w(&mut gw[..w * hw], &cache.feat, &d_head, n, w, hw, w, 0);
            mm_back_x(&mut d_dir_enc, &d_head, &self.params[lh.w + w * hw..], n, de, hw, de, 0);
            mm_back_w(&mut gw[w * hw..], &cache.dir_enc, &d_head, n, de, hw, de, 0);
            add_bias_grad(gb, &d_head, n, hw);
        }
        // Feature and density heads both read the last trunk layer.
        let last = &cache.h[s.depth - 1];
        let mut d_h = vec![0.0f32; n * w];
        let lf = self.layers[s.depth + 1];
        mm_back(&mut d_h, &mut grad[lf.w..lf.b + w], last, &d_feat, &self.params[lf.w..], n, w, w, w, 0);
        let d_sigma_raw: Vec<f32> =
            (0..n).map(|i| if cache.sigma_raw[i] > 0.0 { d_sigma[i] * DENSITY_SCALE } else { 0.0 }).collect();
        let ls = self.layers[s.depth];
        mm_back(&mut d_h, &mut grad[ls.w..ls.b + 1], last, &d_sigma_raw, &self.params[ls.w..], n, w, 1, w, 0);
        // Trunk, back to front.
        let mut d_enc = vec![0.0f32; n * pe];
        for l in (0..s.depth).rev() {
            relu_mask(&mut d_h, &cache.h[l]);
            let layer = self.layers[l];
            let (gw, gb) = split_grad(grad, layer);
            add_bias_grad(gb, &d_h, n, w);
            if l == 0 {
                mm_back_x(&mut d_enc, &d_h, &self.params[layer.w..], n, pe, w, pe, 0);
                mm_back_w(gw, &cache.enc, &d_h, n, pe, w, pe, 0);
            } else {
                let mut d_prev = vec![0.0f32; n * w];
                mm_back_x(&mut d_prev, &d_h, &self.params[layer.w..], n, w, w, w, 0);
                mm_back_w(&mut gw[..w * w], &cache.h[l - 1], &d_h, n, w, w, w, 0);
                if l == s.skip {
                    mm_back_x(&mut d_enc, &d_h, &self.params[layer.w + w * w..], n, pe, w, pe, 0);
                    mm_back_w(&mut gw[w * w..], &cache.enc, &d_h, n, pe, w, pe, 0);
                }
                d_h = d_prev;
            }
        }
        let dir_w = vec![1.0f32; s.dir_freqs];
        let dx = (0..n).map(|i| encode_backward(cache.pos[i], c2f, &d_enc[i * pe..(i + 1) * pe])).collect();
        let dd = (0..n).map(|i| encode_backward(cache.dirs[i], &dir_w, &d_dir_enc[i * de..(i + 1) * de])).collect();
        (dx, dd)
    }
}

fn split_grad(grad: &mut [f32], layer: Layer) -> (&mut [f32], &mut [f32]) {
    let (a, b) = grad[layer.w..layer.b + layer.n_out].split_at_mut(layer.n_in * layer.n_out);
    (a, b)
}

fn bias_rows(bias: &[f32], n: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * bias.len());
    for _ in 0..n {
        out.extend_from_slice(bias);
    }
    out
}

fn relu_mask(d: &mut [f32], out: &[f32]) {
    for (g, &o) in d.iter_mut().zip(out) {
        if o <= 0.0 {
            *g = 0.0;
        }
    }
}

fn add_bias_grad(gb: &mut [f32], dy: &[f32], n: usize, n_out: usize) {
    for b in 0..n {
        for (g, &d) in gb.iter_mut().zip(&dy[b * n_out..(b + 1) * n_out]) {
            *g += d;
        }
    }
}

/// y[b, o] += Σ_i x[b, x_off + i] · w[i, o] for b < n, i < n_in (x rows of stride `x_stride`).
/// Four rows of x share each weight row load (the blocking that makes this memory-bound loop
/// compute-bound enough to vectorise well).
#[allow(clippy::too_many_arguments)]
pub fn mm_acc(y: &mut [f32], x: &[f32], w: &[f32], n: usize, n_in: usize, n_out: usize, x_stride: usize, x_off: usize) {
    let mut b = 0;
    while b + 4 <= n {
        let (y0, rest) = y[b * n_out..(b + 4) * n_out].split_at_mut(n_out);
        let (y1, rest) = rest.split_at_mut(n_out);
        let (y2, y3) = rest.split_at_mut(n_out);
        for i in 0..n_in {
            let wr = &w[i * n_out..(i + 1) * n_out];
            let x0 = x[b * x_stride + x_off + i];
            let x1 = x[(b + 1) * x_stride + x_off + i];
            let x2 = x[(b + 2) * x_stride + x_off + i];
            let x3 = x[(b + 3) * x_stride + x_off + i];
            for o in 0..n_out {
                let wv = wr[o];
                y0[o] += x0 * wv;
                y1[o] += x1 * wv;
                y2[o] += x2 * wv;
                y3[o] += x3 * wv;
            }
        }
        b += 4;
    }
    while b < n {
        let yr = &mut y[b * n_out..(b + 1) * n_out];
        for i in 0..n_in {
            let xv = x[b * x_stride + x_off + i];
            for (yo, &wv) in yr.iter_mut().zip(&w[i * n_out..(i + 1) * n_out]) {
                *yo += xv * wv;
            }
        }
        b += 1;
    }
}

/// dx[b, i] += Σ_o dy[b, o] · w[i, o].
#[allow(clippy::too_many_arguments)]
pub fn mm_back_x(
    dx: &mut [f32],
    dy: &[f32],
    w: &[f32],
    n: usize,
    n_in: usize,
    n_out: usize,
    dx_stride: usize,
    dx_off: usize,
) {
    for b in 0..n {
        let dyr = &dy[b * n_out..(b + 1) * n_out];
        for i in 0..n_in {
            dx[b * dx_stride + dx_off + i] += dot8(dyr, &w[i * n_out..(i + 1) * n_out]);
        }
    }
}

/// dw[i, o] += Σ_b x[b, i] · dy[b, o].
#[allow(clippy::too_many_arguments)]
pub fn mm_back_w(
    dw: &mut [f32],
    x: &[f32],
    dy: &[f32],
    n: usize,
    n_in: usize,
    n_out: usize,
    x_stride: usize,
    x_off: usize,
) {
    for b in 0..n {
        let dyr = &dy[b * n_out..(b + 1) * n_out];
        for i in 0..n_in {
            let xv = x[b * x_stride + x_off + i];
            if xv == 0.0 {
                continue; // ReLU outputs are often exactly zero.
            }
            for (g, &d) in dw[i * n_out..(i + 1) * n_out].iter_mut().zip(dyr) {
                *g += xv * d;
            }
        }
    }
}

/// Both backward products of a layer whose weights and bias are contiguous in `g` (weights then bias).
#[allow(clippy::too_many_arguments)]
fn mm_back(
    dx: &mut [f32],
    g: &mut [f32],
    x: &[f32],
    dy: &[f32],
    w: &[f32],
    n: usize,
    n_in: usize,
    n_out: usize,
    x_stride: usize,
    x_off: usize,
) {
    mm_back_x(dx, dy, w, n, n_in, n_out, x_stride, x_off);
    let (gw, gb) = g.split_at_mut(n_in * n_out);
    mm_back_w(gw, x, dy, n, n_in, n_out, x_stride, x_off);
    add_bias_grad(gb, dy, n, n_out);
}

/// A dot product with eight independent accumulators, so the compiler may vectorise it without
/// reassociating a single sum (which it must not do for floats).
#[inline]
fn dot8(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s = acc.iter().sum::<f32>();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}
