//! The fast field: a dense voxel grid over the box [-1, 1]³ holding per vertex a raw density, a
//! raw radiance and, for view-dependent radiance, real spherical-harmonic coefficients of degree 1
//! and 2; trilinearly interpolated, with activations after interpolation (DVGO's choice: sharp
//! surfaces from a coarse grid). σ = DENSITY_SCALE · softplus(raw_σ) and
//! c = sigmoid(raw_c + Σ_j k_j · Y_j(d)) for the unit view direction d (Plenoxels' form, with the
//! constant term folded into raw_c so that degree 0 is exactly the view-independent grid).
//!
//! Why view dependence: a solar panel is a rough conductor whose glint sweeps through the pass, so
//! the same voxel is 100× brighter in a few frames than in the rest, which one radiance value per
//! voxel cannot show. In the dim regime sigmoid(x) ≈ eˣ, so degree 1 is a spherical-Gaussian lobe
//! per voxel (e^{k·d} peaks where d points along k) and degree 2 lets the lobe's shape bend.
//!
//! Why a dense grid and not a hash grid + tiny MLP: on 2 CPU cores a sample of a 2×64 MLP costs
//! ~25k FLOP forward and backward, ~300× a trilinear lookup of 8 corners, and a 128³ two-channel
//! grid is only 16 MiB. Coarse-to-fine growth (32³ → 64³ → 128³, `resampled`) plays the role of
//! BARF's frequency schedule. The backward pass does not write into a shared gradient: it returns
//! compact records (`GridGradRecord`: one per sample) which the trainer merges in a fixed order, so
//! results do not depend on the number of threads. This module does not march rays or own
//! optimiser state.

/// σ per unit length (box half-width) at softplus(raw) = 1; makes raw values O(1) for opaque voxels.
pub const DENSITY_SCALE: f32 = 64.0;

/// Raw density a fresh grid starts at: α ≈ 1e-3 per sample, nearly empty but not yet saturated
/// against the softplus floor.
pub const INIT_RAW_DENSITY: f32 = -7.0;

/// Highest spherical-harmonic degree of the view-dependent radiance.
pub const MAX_SH_DEGREE: usize = 2;

/// View-dependent coefficients per vertex at `MAX_SH_DEGREE` (degrees 1 and 2: 3 + 5).
pub const MAX_SH_COEFFS: usize = 8;

/// Most channels a vertex holds: density, radiance and the view-dependent coefficients.
pub const MAX_CHANNELS: usize = 2 + MAX_SH_COEFFS;

/// View-dependent coefficients of degree `sh_degree` (1 → 3, 2 → 8).
pub const fn sh_coeffs(sh_degree: usize) -> usize {
    (sh_degree + 1) * (sh_degree + 1) - 1
}

/// A dense grid with `res` vertices per axis, vertex i at −1 + 2i/(res − 1). Each vertex holds
/// `channels` values, [raw density, raw radiance, k_1 … k_n], x fastest.
#[derive(Clone, Debug, PartialEq)]
pub struct DenseGrid {
    pub res: usize,
    /// Values per vertex: 2 + `sh_coeffs(sh_degree)`.
    pub channels: usize,
    pub values: Vec<f32>,
}

/// Where a point falls in the grid: the lowest corner's index and the fractional position.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridLoc {
    pub base: u32,
    pub frac: [f32; 3],
}

/// The real spherical-harmonic basis of degrees 1 and 2 at a unit direction, with each function's
/// gradient with respect to the direction, in the order [Y₁₋₁, Y₁₀, Y₁₁, Y₂₋₂, Y₂₋₁, Y₂₀, Y₂₁, Y₂₂]
/// and the constants of Plenoxels / instant-ngp. Entries past the grid's degree are unused.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ShBasis {
    pub y: [f32; MAX_SH_COEFFS],
    /// ∂Y_j/∂d, treating d's components as independent (the caller projects onto the sphere).
    pub dy: [[f32; 3]; MAX_SH_COEFFS],
}

const SH_C1: f32 = 0.488_602_5;
const SH_C2: [f32; 5] = [1.092_548_5, -1.092_548_5, 0.315_391_57, -1.092_548_5, 0.546_274_2];

impl ShBasis {
    /// The basis at direction `d` (normalised here; a zero vector gives an all-zero basis).
    pub fn at(d: [f32; 3]) -> ShBasis {
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if !(n > 0.0) {
            return ShBasis::default();
        }
        let (x, y, z) = (d[0] / n, d[1] / n, d[2] / n);
        let c = SH_C2;
        ShBasis {
            y: [
                -SH_C1 * y,
                SH_C1 * z,
                -SH_C1 * x,
                c[0] * x * y,
                c[1] * y * z,
                c[2] * (2.0 * z * z - x * x - y * y),
                c[3] * x * z,
                c[4] * (x * x - y * y),
            ],
            dy: [
                [0.0, -SH_C1, 0.0],
                [0.0, 0.0, SH_C1],
                [-SH_C1, 0.0, 0.0],
                [c[0] * y, c[0] * x, 0.0],
                [0.0, c[1] * z, c[1] * y],
                [-2.0 * c[2] * x, -2.0 * c[2] * y, 4.0 * c[2] * z],
                [c[3] * z, 0.0, c[3] * x],
                [2.0 * c[4] * x, -2.0 * c[4] * y, 0.0],
            ],
        }
    }
}

/// A field value with its spatial gradient, both for the activated quantities.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GridEval {
    pub sigma: f32,
    pub radiance: f32,
    /// ∂σ/∂x.
    pub d_sigma_dx: [f32; 3],
    /// ∂c/∂x (through every radiance channel).
    pub d_radiance_dx: [f32; 3],
    /// σ' = ∂σ/∂raw_σ and c' = ∂c/∂(raw_c + Σ k_j Y_j), for the backward pass.
    pub d_sigma_draw: f32,
    pub d_radiance_draw: f32,
    /// ∂(Σ k_j Y_j)/∂d at this point: how the radiance's argument turns with the view direction
    /// (zero without view dependence).
    pub d_pre_ddir: [f32; 3],
}

/// One sample's contribution to the raw-value gradient, expanded onto 8 corners at merge time:
/// ∂L/∂raw_σ and ∂L/∂(radiance argument); each view coefficient gets the latter times its basis
/// function at the ray's direction `dir`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridGradRecord {
    pub loc: GridLoc,
    pub d_raw: [f32; 2],
    pub dir: [f32; 3],
}

#[inline]
pub fn softplus(x: f32) -> f32 {
    if x > 20.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Trilinear interpolation of the 8 corner values (x fastest: c000, c100, c010, c110, c001, c101,
/// c011, c111) at fractional position f, with its gradient with respect to f. The shaders'
/// `lib/grid.wgsl` evaluates the same expressions in the same order.
#[inline]
fn trilinear(c: [f32; 8], f: [f32; 3]) -> (f32, [f32; 3]) {
    let [c000, c100, c010, c110, c001, c101, c011, c111] = c;
    let [fx, fy, fz] = f;
    let x00 = c000 + fx * (c100 - c000);
    let x10 = c010 + fx * (c110 - c010);
    let x01 = c001 + fx * (c101 - c001);
    let x11 = c011 + fx * (c111 - c011);
    let y0 = x00 + fy * (x10 - x00);
    let y1 = x01 + fy * (x11 - x01);
    let dx00 = c100 - c000;
    let dx10 = c110 - c010;
    let dx01 = c101 - c001;
    let dx11 = c111 - c011;
    let dy0 = dx00 + fy * (dx10 - dx00);
    let dy1 = dx01 + fy * (dx11 - dx01);
    let ey0 = x10 - x00;
    let ey1 = x11 - x01;
    (y0 + fz * (y1 - y0), [dy0 + fz * (dy1 - dy0), ey0 + fz * (ey1 - ey0), y1 - y0])
}

impl DenseGrid {
    /// A fresh grid of `res` vertices per axis with view-dependent radiance of degree `sh_degree`
    /// (0: one radiance per vertex).
    pub fn new(res: usize, sh_degree: usize) -> DenseGrid {
        let channels = 2 + sh_coeffs(sh_degree.min(MAX_SH_DEGREE));
        let mut values = vec![0.0; res * res * res * channels];
        for v in values.chunks_exact_mut(channels) {
            v[0] = INIT_RAW_DENSITY;
        }
        DenseGrid { res, channels, values }
    }

    /// A view-independent grid from per-vertex [raw density, raw radiance] pairs.
    pub fn from_pairs(res: usize, pairs: &[[f32; 2]]) -> DenseGrid {
        assert_eq!(pairs.len(), res * res * res, "one pair per vertex");
        DenseGrid { res, channels: 2, values: pairs.as_flattened().to_vec() }
    }

    /// The view-dependent coefficients per vertex.
    #[inline]
    pub fn n_view_coeffs(&self) -> usize {
        self.channels - 2
    }

    /// The spherical-harmonic degree of the radiance (0, 1 or 2).
    pub fn sh_degree(&self) -> usize {
        match self.n_view_coeffs() {
            0 => 0,
            3 => 1,
            _ => 2,
        }
    }

    #[inline]
    pub fn n_vertices(&self) -> usize {
        self.values.len() / self.channels
    }

    /// Vertex v's values.
    #[inline]
    pub fn vertex(&self, v: usize) -> &[f32] {
        &self.values[v * self.channels..(v + 1) * self.channels]
    }

    #[inline]
    pub fn vertex_mut(&mut self, v: usize) -> &mut [f32] {
        let c = self.channels;
        &mut self.values[v * c..(v + 1) * c]
    }

    /// Locate x (box coordinates); None outside the box.
    #[inline]
    pub fn locate(&self, x: [f32; 3]) -> Option<GridLoc> {
        let r = self.res;
        let scale = 0.5 * (r - 1) as f32;
        let mut idx = [0usize; 3];
        let mut frac = [0.0f32; 3];
        for a in 0..3 {
            let g = (x[a] + 1.0) * scale;
            if !(g >= 0.0 && g <= (r - 1) as f32) {
                return None;
            }
            let i = (g as usize).min(r - 2);
            idx[a] = i;
            frac[a] = g - i as f32;
        }
        Some(GridLoc { base: ((idx[2] * r + idx[1]) * r + idx[0]) as u32, frac })
    }

    /// Trilinear raw values of every channel and their gradient with respect to the fractional
    /// coordinates (entries past `channels` are 0).
    #[inline]
    pub fn raw_at(&self, loc: &GridLoc) -> ([f32; MAX_CHANNELS], [[f32; MAX_CHANNELS]; 3]) {
        let r = self.res;
        let nc = self.channels;
        let b = loc.base as usize;
        let at = |dx: usize, dy: usize, dz: usize| (b + dx + r * (dy + r * dz)) * nc;
        let (i000, i100, i010, i110) = (at(0, 0, 0), at(1, 0, 0), at(0, 1, 0), at(1, 1, 0));
        let (i001, i101, i011, i111) = (at(0, 0, 1), at(1, 0, 1), at(0, 1, 1), at(1, 1, 1));
        let v = &self.values;
        let mut val = [0.0f32; MAX_CHANNELS];
        let mut grad = [[0.0f32; MAX_CHANNELS]; 3];
        for ch in 0..nc {
            let c = [i000, i100, i010, i110, i001, i101, i011, i111].map(|i| v[i + ch]);
            let (value, d) = trilinear(c, loc.frac);
            val[ch] = value;
            for a in 0..3 {
                grad[a][ch] = d[a];
            }
        }
        (val, grad)
    }

    /// For a view-dependent grid: the trilinear raw density and radiance argument
    /// raw_c + Σ_j k_j Y_j (with their gradients with respect to the fractional coordinates) and
    /// ∂(Σ_j k_j Y_j)/∂d. The argument is linear in the vertex values, so it is formed at each
    /// corner first and interpolated once: two channels' worth of trilinear work instead of one
    /// per coefficient (the same sums as `raw_at` followed by the basis, up to rounding).
    #[inline]
    fn view_raw_at(&self, loc: &GridLoc, sh: &ShBasis) -> ([f32; 2], [[f32; 2]; 3], [f32; 3]) {
        let r = self.res;
        let nc = self.channels;
        let n_view = nc - 2;
        let b = loc.base as usize;
        let [fx, fy, fz] = loc.frac;
        let mut corner = [[0.0f32; 2]; 8];
        let mut k = [0.0f32; MAX_SH_COEFFS];
        for (c, slot) in corner.iter_mut().enumerate() {
            let (dx, dy, dz) = (c & 1, (c >> 1) & 1, c >> 2);
            let i = (b + dx + r * (dy + r * dz)) * nc;
            let v = &self.values[i..i + nc];
            let w = (if dx == 1 { fx } else { 1.0 - fx })
                * (if dy == 1 { fy } else { 1.0 - fy })
                * (if dz == 1 { fz } else { 1.0 - fz });
            let mut pre = v[1];
            for j in 0..n_view {
                pre += v[2 + j] * sh.y[j];
                k[j] += w * v[2 + j];
            }
            *slot = [v[0], pre];
        }
        let mut val = [0.0f32; 2];
        let mut grad = [[0.0f32; 2]; 3];
        for ch in 0..2 {
            let (value, d) = trilinear(corner.map(|c| c[ch]), loc.frac);
            val[ch] = value;
            for a in 0..3 {
                grad[a][ch] = d[a];
            }
        }
        let mut d_pre_ddir = [0.0f32; 3];
        for j in 0..n_view {
            for a in 0..3 {
                d_pre_ddir[a] += k[j] * sh.dy[j][a];
            }
        }
        (val, grad, d_pre_ddir)
    }

    /// Activated density and radiance at x, seen along the direction whose basis is `sh`, with
    /// spatial gradients; None outside the box. `sh` is ignored by a view-independent grid.
    #[inline]
    pub fn eval(&self, x: [f32; 3], sh: &ShBasis) -> Option<(GridLoc, GridEval)> {
        let loc = self.locate(x)?;
        Some((loc, self.eval_at(&loc, sh)))
    }

    /// `eval` at a located point.
    #[inline]
    pub fn eval_at(&self, loc: &GridLoc, sh: &ShBasis) -> GridEval {
        let n_view = self.n_view_coeffs();
        let (raw, graw, d_pre_ddir) = if n_view == 0 {
            let (raw, graw) = self.raw_at(loc);
            ([raw[0], raw[1]], [[graw[0][0], graw[0][1]], [graw[1][0], graw[1][1]], [graw[2][0], graw[2][1]]], [0.0; 3])
        } else {
            self.view_raw_at(loc, sh)
        };
        let scale = 0.5 * (self.res - 1) as f32;
        let pre = raw[1];
        let d_pre = [graw[0][1], graw[1][1], graw[2][1]];
        let sp = softplus(raw[0]);
        let sig = sigmoid(raw[0]);
        let c = sigmoid(pre);
        let ds = DENSITY_SCALE * sig;
        let dc = c * (1.0 - c);
        let mut e = GridEval {
            sigma: DENSITY_SCALE * sp,
            radiance: c,
            d_sigma_draw: ds,
            d_radiance_draw: dc,
            d_pre_ddir,
            ..Default::default()
        };
        for a in 0..3 {
            e.d_sigma_dx[a] = ds * graw[a][0] * scale;
            e.d_radiance_dx[a] = dc * d_pre[a] * scale;
        }
        e
    }

    /// Add a record's raw gradient to the 8 corners of a dense gradient buffer (`channels` floats
    /// per vertex), calling `touch` for each corner so the caller can run a sparse optimiser step.
    #[inline]
    pub fn scatter(&self, rec: &GridGradRecord, grad: &mut [f32], touch: impl FnMut(u32)) {
        self.scatter_into_part(rec, grad, 0, touch)
    }

    /// `scatter` into the part of a gradient buffer that starts at vertex `first_vertex` (the
    /// corners must lie in it); `touch` still gets whole-grid vertex indices.
    #[inline]
    pub fn scatter_into_part(
        &self,
        rec: &GridGradRecord,
        grad: &mut [f32],
        first_vertex: usize,
        mut touch: impl FnMut(u32),
    ) {
        let r = self.res;
        let nc = self.channels;
        let n_view = self.n_view_coeffs();
        let sh = if n_view > 0 { ShBasis::at(rec.dir) } else { ShBasis::default() };
        let mut d = [0.0f32; MAX_CHANNELS];
        d[0] = rec.d_raw[0];
        d[1] = rec.d_raw[1];
        for j in 0..n_view {
            d[2 + j] = rec.d_raw[1] * sh.y[j];
        }
        let b = rec.loc.base as usize;
        let [fx, fy, fz] = rec.loc.frac;
        for dz in 0..2 {
            let wz = if dz == 1 { fz } else { 1.0 - fz };
            for dy in 0..2 {
                let wy = if dy == 1 { fy } else { 1.0 - fy };
                for dx in 0..2 {
                    let wx = if dx == 1 { fx } else { 1.0 - fx };
                    let w = wx * wy * wz;
                    let v = b + dx + r * (dy + r * dz);
                    let local = &mut grad[nc * (v - first_vertex)..nc * (v - first_vertex + 1)];
                    for (g, d) in local.iter_mut().zip(&d) {
                        *g += w * d;
                    }
                    touch(v as u32);
                }
            }
        }
    }

    /// Total-variation gradient (squared differences to the 6 neighbours) added at the given vertices
    /// only: the regulariser follows the data term's sparsity instead of sweeping the whole grid.
    /// `w_radiance` applies to every radiance channel, the view coefficients included.
    pub fn add_tv_grad(&self, vertices: &[u32], grad: &mut [f32], w_density: f32, w_radiance: f32) {
        self.add_tv_grad_into_part(vertices, grad, 0, w_density, w_radiance)
    }

    /// `add_tv_grad` into the part of a gradient buffer that starts at vertex `first_vertex` (the
    /// vertices, whole-grid indices, must lie in it).
    pub fn add_tv_grad_into_part(
        &self,
        vertices: &[u32],
        grad: &mut [f32],
        first_vertex: usize,
        w_density: f32,
        w_radiance: f32,
    ) {
        let r = self.res;
        let nc = self.channels;
        // Only the weighted channels: with the radiance's weight at 0 (the default) the density
        // alone, a tenth of the work on a degree-2 grid.
        let used = match (w_density == 0.0, w_radiance == 0.0) {
            (true, true) => return,
            (false, true) => 1,
            _ => nc,
        };
        for &v in vertices {
            let v = v as usize;
            let (i, j, k) = (v % r, (v / r) % r, v / (r * r));
            let here = self.vertex(v);
            let mut acc = [0.0f32; MAX_CHANNELS];
            let mut push = |n: usize| {
                let there = &self.values[n * nc..n * nc + used];
                for ch in 0..used {
                    acc[ch] += here[ch] - there[ch];
                }
            };
            if i > 0 {
                push(v - 1);
            }
            if i + 1 < r {
                push(v + 1);
            }
            if j > 0 {
                push(v - r);
            }
            if j + 1 < r {
                push(v + r);
            }
            if k > 0 {
                push(v - r * r);
            }
            if k + 1 < r {
                push(v + r * r);
            }
            for ch in 0..used {
                let w = if ch == 0 { w_density } else { w_radiance };
                grad[nc * (v - first_vertex) + ch] += 2.0 * w * acc[ch];
            }
        }
    }

    /// The same field on a finer (or coarser) grid, by trilinear resampling of the raw values.
    pub fn resampled(&self, res: usize) -> DenseGrid {
        let nc = self.channels;
        let mut out = DenseGrid { res, channels: nc, values: vec![0.0; res * res * res * nc] };
        let step = 2.0 / (res - 1) as f32;
        for k in 0..res {
            for j in 0..res {
                for i in 0..res {
                    let x = [-1.0 + i as f32 * step, -1.0 + j as f32 * step, -1.0 + k as f32 * step];
                    let x = [x[0].clamp(-1.0, 1.0), x[1].clamp(-1.0, 1.0), x[2].clamp(-1.0, 1.0)];
                    let v = (k * res + j) * res + i;
                    let dst = &mut out.values[v * nc..(v + 1) * nc];
                    match self.locate(x) {
                        Some(loc) => dst.copy_from_slice(&self.raw_at(&loc).0[..nc]),
                        None => {
                            dst.fill(0.0);
                            dst[0] = INIT_RAW_DENSITY;
                        }
                    }
                }
            }
        }
        out
    }

    /// The same field with view dependence of at most degree `sh_degree`: each vertex keeps its
    /// density, radiance and the lower-degree coefficients (the real basis is orthogonal, so
    /// dropping the higher degrees is the least-squares truncation over directions).
    pub fn with_sh_degree(&self, sh_degree: usize) -> DenseGrid {
        let nc = 2 + sh_coeffs(sh_degree.min(self.sh_degree()));
        if nc == self.channels {
            return self.clone();
        }
        let values = self.values.chunks_exact(self.channels).flat_map(|v| v[..nc].iter().copied()).collect();
        DenseGrid { res: self.res, channels: nc, values }
    }

    /// Position of vertex v in box coordinates.
    pub fn vertex_position(&self, v: usize) -> [f32; 3] {
        let r = self.res;
        let step = 2.0 / (r - 1) as f32;
        [-1.0 + (v % r) as f32 * step, -1.0 + ((v / r) % r) as f32 * step, -1.0 + (v / (r * r)) as f32 * step]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The basis against the closed forms at the axes, and its gradient against central
    /// differences of the basis itself (on unnormalised directions near the sphere).
    /// Truncating the degree keeps density, radiance and the low coefficients of every vertex, so
    /// a grid whose high coefficients are zero renders the same.
    #[test]
    fn truncating_the_degree_keeps_the_low_coefficients() {
        let mut g = DenseGrid::new(3, 2);
        for (i, x) in g.values.iter_mut().enumerate() {
            *x = i as f32 * 0.01;
        }
        let t = g.with_sh_degree(1);
        assert_eq!((t.channels, t.sh_degree(), t.n_vertices()), (5, 1, 27));
        for v in 0..27 {
            assert_eq!(t.vertex(v), &g.vertex(v)[..5]);
        }
        assert_eq!(g.with_sh_degree(0).channels, 2);
        assert_eq!(g.with_sh_degree(2), g);
        assert_eq!(t.with_sh_degree(2), t, "truncation never adds coefficients");
    }

    #[test]
    fn sh_basis_values_and_gradients() {
        let z = ShBasis::at([0.0, 0.0, 2.0]);
        assert!((z.y[1] - SH_C1).abs() < 1e-6 && z.y[0] == 0.0 && z.y[2] == 0.0);
        assert!((z.y[5] - 2.0 * SH_C2[2]).abs() < 1e-6);
        let d = [0.3f32, -0.5, 0.81];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let u = [d[0] / n, d[1] / n, d[2] / n];
        let b = ShBasis::at(u);
        let h = 1e-3f32;
        for j in 0..MAX_SH_COEFFS {
            for a in 0..3 {
                // The polynomial form without normalisation, so the difference sees ∂Y/∂d_a alone.
                let poly = |p: [f32; 3]| {
                    let (x, y, z) = (p[0], p[1], p[2]);
                    let c = SH_C2;
                    [
                        -SH_C1 * y,
                        SH_C1 * z,
                        -SH_C1 * x,
                        c[0] * x * y,
                        c[1] * y * z,
                        c[2] * (2.0 * z * z - x * x - y * y),
                        c[3] * x * z,
                        c[4] * (x * x - y * y),
                    ][j]
                };
                let (mut p, mut m) = (u, u);
                p[a] += h;
                m[a] -= h;
                let fd = (poly(p) - poly(m)) / (2.0 * h);
                assert!((fd - b.dy[j][a]).abs() < 2e-3, "dY{j}/dd{a}: {fd} vs {}", b.dy[j][a]);
            }
        }
    }

    /// A degree-0 grid evaluates exactly like the two-channel grid it replaces, whatever direction.
    #[test]
    fn degree_zero_ignores_the_direction_and_degree_two_starts_view_independent() {
        let mut g = DenseGrid::new(5, 0);
        for (v, x) in g.values.chunks_exact_mut(2).enumerate() {
            x[0] = -1.0 + 0.1 * v as f32;
            x[1] = 0.3 - 0.02 * v as f32;
        }
        let p = [0.13, -0.4, 0.27];
        let a = g.eval(p, &ShBasis::at([0.0, 0.0, 1.0])).unwrap().1;
        let b = g.eval(p, &ShBasis::at([1.0, 0.5, -0.2])).unwrap().1;
        assert_eq!(a, b);
        let fresh = DenseGrid::new(5, 2);
        assert_eq!(fresh.channels, 10);
        let e = fresh.eval(p, &ShBasis::at([0.6, 0.0, 0.8])).unwrap().1;
        assert_eq!((e.radiance, e.d_pre_ddir), (0.5, [0.0; 3]));
    }
}
