//! The paper's field (NeRF / NeRF--): an 8×256 ReLU MLP on the positional encoding of the point, the
//! encoding concatenated again at the input of layer 5, a ReLU density head, a 256-wide feature that
//! is joined with the encoded view direction into a 128-wide ReLU layer and a sigmoid radiance
//! (one channel: our frames are grayscale). Forward and backward are hand-written over batches of
//! samples; every layer's three products go through one strided sgemm (`matrixmultiply`, blocked,
//! AVX/FMA picked at run time). The network is kept for reproducing the paper and for comparison
//! with the grid; it is far slower per step (README "Benchmarks").
//!
//! Units: σ = ReLU(raw) per box half-width, the grid's length unit, so a sample spacing means the
//! same in both fields. Unlike the grid (σ = 64·softplus) the network's density has no gain: as in
//! NeRF--, whose σ = ReLU(raw) is per unit of its [0, 1] NDC depth, Adam's per-parameter steps then
//! move σ slowly enough for the trunk to tell the object from the sky (see `Mlp::new`). Parameters
//! live in one flat vector (one Adam, one safetensors tensor per layer).

use crate::train::encoding::{encode, encode_backward, encoded_dim};
use crate::train::rng::Rng;

/// Initial pre-activation (and σ) of the density head: 0.01 per box unit, an optical depth of 0.02
/// through the box, so the first renders are nearly black and the sky's error is small.
const INITIAL_DENSITY_RAW: f32 = 0.01;

/// Factor on PyTorch's initial weights of the density head: σ starts within about ±0.005 of
/// `INITIAL_DENSITY_RAW` everywhere, every density ReLU on.
const DENSITY_HEAD_WEIGHT_SCALE: f32 = 1.0 / 64.0;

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
        let mut rng = Rng::for_step(seed, u64::MAX, 0x004D_4C50);
        for layer in &layers {
            let bound = 1.0 / (layer.n_in as f32).sqrt();
            for p in &mut params[layer.w..layer.b + layer.n_out] {
                *p = (rng.next_f32() * 2.0 - 1.0) * bound;
            }
        }
        // The density head starts transparent and alive. Measured on the tiny scene and the
        // reference pass from known poses (README "Benchmarks"):
        // - PyTorch's scale with σ = 64·ReLU(raw): the box starts opaque, a saturated ray's
        //   composite does not depend on its densities (∂C/∂τ = c·T_final ≈ 0), and the sky's
        //   gradients switch every density ReLU off; validation stays at the empty render.
        // - σ = 64·ReLU(0.01 + small): translucent (0.64 per unit) and fine on the tiny scene, but
        //   on the reference pass (90 % sky) the sky's error dominates, Adam moves the head's bias
        //   and its weights on non-negative features down in lockstep, and every density ReLU was
        //   off within ~20 steps: an empty render at 1500 steps.
        // - σ = ReLU(0.01 + small), no gain: the first renders are nearly black, so the sky's
        //   error is small and the object's rays dominate the density gradient; the trunk learns
        //   where the object is before the head could die (reference pass, known poses: see README).
        let density_head = layers[spec.depth];
        for w in &mut params[density_head.w..density_head.b] {
            *w *= DENSITY_HEAD_WEIGHT_SCALE;
        }
        params[density_head.b] = INITIAL_DENSITY_RAW;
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
                mm_acc(&mut out, &cache.enc, &self.params[layer.w..], (n, pe, s.width));
            } else {
                let prev = &cache.h[l - 1];
                mm_acc(&mut out, prev, &self.params[layer.w..], (n, s.width, s.width));
                if l == s.skip {
                    let w_enc = &self.params[layer.w + s.width * s.width..];
                    mm_acc(&mut out, &cache.enc, w_enc, (n, pe, s.width));
                }
            }
            out.iter_mut().for_each(|v| *v = v.max(0.0));
            cache.h.push(out);
        }
        let last = &cache.h[s.depth - 1];
        let ls = self.layers[s.depth];
        let mut sigma_raw = bias_rows(&self.params[ls.b..ls.b + 1], n);
        mm_acc(&mut sigma_raw, last, &self.params[ls.w..], (n, s.width, 1));
        let lf = self.layers[s.depth + 1];
        let mut feat = bias_rows(&self.params[lf.b..lf.b + s.width], n);
        mm_acc(&mut feat, last, &self.params[lf.w..], (n, s.width, s.width));
        let lh = self.layers[s.depth + 2];
        let mut head = bias_rows(&self.params[lh.b..lh.b + s.head_width], n);
        mm_acc(&mut head, &feat, &self.params[lh.w..], (n, s.width, s.head_width));
        mm_acc(&mut head, &cache.dir_enc, &self.params[lh.w + s.width * s.head_width..], (n, de, s.head_width));
        head.iter_mut().for_each(|v| *v = v.max(0.0));
        let lr = self.layers[s.depth + 3];
        let mut rad_raw = bias_rows(&self.params[lr.b..lr.b + 1], n);
        mm_acc(&mut rad_raw, &head, &self.params[lr.w..], (n, s.head_width, 1));
        let sigma: Vec<f32> = sigma_raw.iter().map(|&r| r.max(0.0)).collect();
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
        self.backward_impl(cache, c2f, d_sigma, d_radiance, Some(grad))
    }

    /// ∂L/∂x and ∂L/∂dir only, for fits that keep the network frozen (held-out poses): the weight
    /// products, a third of the backward pass, are skipped.
    pub fn backward_inputs(
        &self,
        cache: &MlpCache,
        c2f: &[f32],
        d_sigma: &[f32],
        d_radiance: &[f32],
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        self.backward_impl(cache, c2f, d_sigma, d_radiance, None)
    }

    fn backward_impl(
        &self,
        cache: &MlpCache,
        c2f: &[f32],
        d_sigma: &[f32],
        d_radiance: &[f32],
        mut grad: Option<&mut [f32]>,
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
        let g_rad = grad.as_deref_mut().map(|g| &mut g[lr.w..lr.b + 1]);
        mm_back(&mut d_head, g_rad, &cache.head, &d_rad_raw, &self.params[lr.w..], (n, hw, 1));
        relu_mask(&mut d_head, &cache.head);
        // View-dependent layer: input [feat, γ(dir)].
        let lh = self.layers[s.depth + 2];
        let mut d_feat = vec![0.0f32; n * w];
        let mut d_dir_enc = vec![0.0f32; n * de];
        mm_back_x(&mut d_feat, &d_head, &self.params[lh.w..], (n, w, hw));
        mm_back_x(&mut d_dir_enc, &d_head, &self.params[lh.w + w * hw..], (n, de, hw));
        if let Some(grad) = grad.as_deref_mut() {
            let (gw, gb) = split_grad(grad, lh);
            mm_back_w(&mut gw[..w * hw], &cache.feat, &d_head, (n, w, hw));
            mm_back_w(&mut gw[w * hw..], &cache.dir_enc, &d_head, (n, de, hw));
            add_bias_grad(gb, &d_head, n, hw);
        }
        // Feature and density heads both read the last trunk layer.
        let last = &cache.h[s.depth - 1];
        let mut d_h = vec![0.0f32; n * w];
        let lf = self.layers[s.depth + 1];
        let g_feat = grad.as_deref_mut().map(|g| &mut g[lf.w..lf.b + w]);
        mm_back(&mut d_h, g_feat, last, &d_feat, &self.params[lf.w..], (n, w, w));
        let d_sigma_raw: Vec<f32> = (0..n).map(|i| if cache.sigma_raw[i] > 0.0 { d_sigma[i] } else { 0.0 }).collect();
        let ls = self.layers[s.depth];
        let g_sigma = grad.as_deref_mut().map(|g| &mut g[ls.w..ls.b + 1]);
        mm_back(&mut d_h, g_sigma, last, &d_sigma_raw, &self.params[ls.w..], (n, w, 1));
        // Trunk, back to front.
        let mut d_enc = vec![0.0f32; n * pe];
        for l in (0..s.depth).rev() {
            relu_mask(&mut d_h, &cache.h[l]);
            let layer = self.layers[l];
            // Layer 0 reads γ(x); the others read the previous layer, and the skip layer γ(x) too,
            // through the weight rows after the first w·w.
            let (x_in, n_in) = if l == 0 { (&cache.enc, pe) } else { (&cache.h[l - 1], w) };
            let skip = l > 0 && l == s.skip;
            if let Some(grad) = grad.as_deref_mut() {
                let (gw, gb) = split_grad(grad, layer);
                add_bias_grad(gb, &d_h, n, w);
                mm_back_w(&mut gw[..n_in * w], x_in, &d_h, (n, n_in, w));
                if skip {
                    mm_back_w(&mut gw[w * w..], &cache.enc, &d_h, (n, pe, w));
                }
            }
            if skip {
                mm_back_x(&mut d_enc, &d_h, &self.params[layer.w + w * w..], (n, pe, w));
            }
            if l == 0 {
                mm_back_x(&mut d_enc, &d_h, &self.params[layer.w..], (n, pe, w));
            } else {
                let mut d_prev = vec![0.0f32; n * w];
                mm_back_x(&mut d_prev, &d_h, &self.params[layer.w..], (n, w, w));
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

/// C (m×n, row-major with row stride `rsc`) += A · B, where element (i, k) of A is
/// `a[i·rsa + k·csa]` and element (k, j) of B is `b[k·rsb + j·csb]`; the strides let one routine
/// serve all three products of a layer (y = x·W, dx = dy·Wᵀ, dW = xᵀ·dy) without copying a
/// transpose. Bounds are checked here, so the unsafe call below only ever reads and writes inside
/// the three slices.
fn gemm_acc(
    (m, k, n): (usize, usize, usize),
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    (rsb, csb): (usize, usize),
    c: &mut [f32],
    rsc: usize,
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    let last = |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs;
    assert!(last(m, k, rsa, csa) < a.len(), "gemm: A out of bounds");
    assert!(last(k, n, rsb, csb) < b.len(), "gemm: B out of bounds");
    assert!(last(m, n, rsc, 1) < c.len(), "gemm: C out of bounds");
    // SAFETY: every index sgemm touches is (i·rs + j·cs) with i, j below the stated extents, which
    // the asserts above bound by each slice's length; C does not alias A or B (&mut vs &).
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa as isize,
            csa as isize,
            b.as_ptr(),
            rsb as isize,
            csb as isize,
            1.0,
            c.as_mut_ptr(),
            rsc as isize,
            1,
        );
    }
}

/// The shape of one layer's product over a batch: (rows n, inputs n_in, outputs n_out). Inputs
/// are rows of n_in values, weights are n_in × n_out row-major.
type Dims = (usize, usize, usize);

/// y[b, o] += Σ_i x[b, i] · w[i, o] for b < n, i < n_in.
pub fn mm_acc(y: &mut [f32], x: &[f32], w: &[f32], (n, n_in, n_out): Dims) {
    gemm_acc((n, n_in, n_out), x, (n_in, 1), w, (n_out, 1), y, n_out);
}

/// dx[b, i] += Σ_o dy[b, o] · w[i, o].
pub fn mm_back_x(dx: &mut [f32], dy: &[f32], w: &[f32], (n, n_in, n_out): Dims) {
    gemm_acc((n, n_out, n_in), dy, (n_out, 1), w, (1, n_out), dx, n_in);
}

/// dw[i, o] += Σ_b x[b, i] · dy[b, o].
pub fn mm_back_w(dw: &mut [f32], x: &[f32], dy: &[f32], (n, n_in, n_out): Dims) {
    gemm_acc((n_in, n, n_out), x, (1, n_in), dy, (n_out, 1), dw, n_out);
}

/// Both backward products of a layer whose weights and bias are contiguous in `g` (weights then
/// bias); only ∂L/∂x without `g`.
fn mm_back(dx: &mut [f32], g: Option<&mut [f32]>, x: &[f32], dy: &[f32], w: &[f32], dims: Dims) {
    mm_back_x(dx, dy, w, dims);
    if let Some(g) = g {
        let (n, n_in, n_out) = dims;
        let (gw, gb) = g.split_at_mut(n_in * n_out);
        mm_back_w(gw, x, dy, dims);
        add_bias_grad(gb, dy, n, n_out);
    }
}
