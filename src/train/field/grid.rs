//! The fast field: a dense voxel grid of raw density and raw radiance over the box [-1, 1]³,
//! trilinearly interpolated, with activations after interpolation (DVGO's choice: sharp surfaces
//! from a coarse grid). σ = DENSITY_SCALE · softplus(raw_σ), c = sigmoid(raw_c).
//!
//! Why a dense grid and not a hash grid + tiny MLP: on 2 CPU cores a sample of a 2×64 MLP costs
//! ~25k FLOP forward and backward, ~300× a trilinear lookup of 8 corners, and a 128³ two-channel grid
//! is only 16 MiB. Coarse-to-fine growth (32³ → 64³ → 128³, `upsample`) plays the role of BARF's
//! frequency schedule. The backward pass does not write into a shared gradient: it returns compact
//! records (`GridGradRecord`: one per sample) which the trainer merges in a fixed order, so results do
//! not depend on the number of threads. This module does not march rays or own optimiser state.

/// σ per unit length (box half-width) at softplus(raw) = 1; makes raw values O(1) for opaque voxels.
pub const DENSITY_SCALE: f32 = 64.0;

/// Raw density a fresh grid starts at: α ≈ 1e-3 per sample, nearly empty but not yet saturated
/// against the softplus floor.
pub const INIT_RAW_DENSITY: f32 = -7.0;

/// A dense grid with `res` vertices per axis, vertex i at −1 + 2i/(res − 1). Each vertex holds
/// [raw density, raw radiance], x fastest.
#[derive(Clone, Debug, PartialEq)]
pub struct DenseGrid {
    pub res: usize,
    pub values: Vec<[f32; 2]>,
}

/// Where a point falls in the grid: the lowest corner's index and the fractional position.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridLoc {
    pub base: u32,
    pub frac: [f32; 3],
}

/// A field value with its spatial gradient, both for the activated quantities.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GridEval {
    pub sigma: f32,
    pub radiance: f32,
    /// ∂σ/∂x.
    pub d_sigma_dx: [f32; 3],
    /// ∂c/∂x.
    pub d_radiance_dx: [f32; 3],
    /// σ' = ∂σ/∂raw_σ and c' = ∂c/∂raw_c, for the backward pass.
    pub d_sigma_draw: f32,
    pub d_radiance_draw: f32,
}

/// One sample's contribution to the raw-value gradient, expanded onto 8 corners at merge time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridGradRecord {
    pub loc: GridLoc,
    pub d_raw: [f32; 2],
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

impl DenseGrid {
    pub fn new(res: usize) -> DenseGrid {
        DenseGrid { res, values: vec![[INIT_RAW_DENSITY, 0.0]; res * res * res] }
    }

    #[inline]
    pub fn n_vertices(&self) -> usize {
        self.values.len()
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

    /// Trilinear raw values and their gradient with respect to the fractional coordinates.
    #[inline]
    pub fn raw_at(&self, loc: &GridLoc) -> ([f32; 2], [[f32; 2]; 3]) {
        let r = self.res;
        let b = loc.base as usize;
        let [fx, fy, fz] = loc.frac;
        let c = |dx: usize, dy: usize, dz: usize| self.values[b + dx + r * (dy + r * dz)];
        let (c000, c100, c010, c110) = (c(0, 0, 0), c(1, 0, 0), c(0, 1, 0), c(1, 1, 0));
        let (c001, c101, c011, c111) = (c(0, 0, 1), c(1, 0, 1), c(0, 1, 1), c(1, 1, 1));
        let mut val = [0.0f32; 2];
        let mut grad = [[0.0f32; 2]; 3];
        for ch in 0..2 {
            let x00 = c000[ch] + fx * (c100[ch] - c000[ch]);
            let x10 = c010[ch] + fx * (c110[ch] - c010[ch]);
            let x01 = c001[ch] + fx * (c101[ch] - c001[ch]);
            let x11 = c011[ch] + fx * (c111[ch] - c011[ch]);
            let y0 = x00 + fy * (x10 - x00);
            let y1 = x01 + fy * (x11 - x01);
            val[ch] = y0 + fz * (y1 - y0);
            let dx00 = c100[ch] - c000[ch];
            let dx10 = c110[ch] - c010[ch];
            let dx01 = c101[ch] - c001[ch];
            let dx11 = c111[ch] - c011[ch];
            let dy0 = dx00 + fy * (dx10 - dx00);
            let dy1 = dx01 + fy * (dx11 - dx01);
            grad[0][ch] = dy0 + fz * (dy1 - dy0);
            let ey0 = x10 - x00;
            let ey1 = x11 - x01;
            grad[1][ch] = ey0 + fz * (ey1 - ey0);
            grad[2][ch] = y1 - y0;
        }
        (val, grad)
    }

    /// Activated density and radiance at x with spatial gradients; None outside the box.
    #[inline]
    pub fn eval(&self, x: [f32; 3]) -> Option<(GridLoc, GridEval)> {
        let loc = self.locate(x)?;
        let (raw, graw) = self.raw_at(&loc);
        let scale = 0.5 * (self.res - 1) as f32;
        let sp = softplus(raw[0]);
        let sig = sigmoid(raw[0]);
        let c = sigmoid(raw[1]);
        let ds = DENSITY_SCALE * sig;
        let dc = c * (1.0 - c);
        let mut e = GridEval {
            sigma: DENSITY_SCALE * sp,
            radiance: c,
            d_sigma_draw: ds,
            d_radiance_draw: dc,
            ..Default::default()
        };
        for a in 0..3 {
            e.d_sigma_dx[a] = ds * graw[a][0] * scale;
            e.d_radiance_dx[a] = dc * graw[a][1] * scale;
        }
        Some((loc, e))
    }

    /// Add a record's raw gradient to the 8 corners of a dense gradient buffer (2 floats per
    /// vertex), calling `touch` for each corner so the caller can run a sparse optimiser step.
    #[inline]
    pub fn scatter(&self, rec: &GridGradRecord, grad: &mut [f32], mut touch: impl FnMut(u32)) {
        let r = self.res;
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
                    grad[2 * v] += w * rec.d_raw[0];
                    grad[2 * v + 1] += w * rec.d_raw[1];
                    touch(v as u32);
                }
            }
        }
    }

    /// Total-variation gradient (squared differences to the 6 neighbours) added at the given vertices
    /// only: the regulariser follows the data term's sparsity instead of sweeping the whole grid.
    pub fn add_tv_grad(&self, vertices: &[u32], grad: &mut [f32], w_density: f32, w_radiance: f32) {
        let r = self.res;
        let weights = [w_density, w_radiance];
        for &v in vertices {
            let v = v as usize;
            let (i, j, k) = (v % r, (v / r) % r, v / (r * r));
            let here = self.values[v];
            let mut acc = [0.0f32; 2];
            let mut push = |n: usize| {
                let there = self.values[n];
                acc[0] += here[0] - there[0];
                acc[1] += here[1] - there[1];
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
            for ch in 0..2 {
                grad[2 * v + ch] += 2.0 * weights[ch] * acc[ch];
            }
        }
    }

    /// The same field on a finer (or coarser) grid, by trilinear resampling of the raw values.
    pub fn resampled(&self, res: usize) -> DenseGrid {
        let mut out = DenseGrid { res, values: vec![[0.0; 2]; res * res * res] };
        let step = 2.0 / (res - 1) as f32;
        for k in 0..res {
            for j in 0..res {
                for i in 0..res {
                    let x = [-1.0 + i as f32 * step, -1.0 + j as f32 * step, -1.0 + k as f32 * step];
                    let x = [x[0].clamp(-1.0, 1.0), x[1].clamp(-1.0, 1.0), x[2].clamp(-1.0, 1.0)];
                    let v = match self.locate(x) {
                        Some(loc) => self.raw_at(&loc).0,
                        None => [INIT_RAW_DENSITY, 0.0],
                    };
                    out.values[(k * res + j) * res + i] = v;
                }
            }
        }
        out
    }

    /// Position of vertex v in box coordinates.
    pub fn vertex_position(&self, v: usize) -> [f32; 3] {
        let r = self.res;
        let step = 2.0 / (r - 1) as f32;
        [-1.0 + (v % r) as f32 * step, -1.0 + ((v / r) % r) as f32 * step, -1.0 + (v / (r * r)) as f32 * step]
    }
}
