//! The occupancy bitfield: which cells of the box may hold matter, so ray marching skips the empty
//! sky at the cost of one bit test per sample (instant-ngp's 128³ bitfield, here at the field's own
//! resolution). It is rebuilt from the field every few steps, dilated by one cell so a surface moving
//! with the poses is not cut off, and kept all-occupied during warm-up. It never changes the value of
//! a render, only which samples are evaluated: a sample in an empty cell has α below the threshold.
//! `refresh_occupancy` is the CPU twin of `shaders/refresh_occupancy.wgsl`.

use super::field::grid::{softplus, DENSITY_SCALE};
use super::field::mlp::MlpCache;
use super::field::Field;
use super::rng::Rng;

/// Occupancy resolution (cells per axis) for the MLP field, whose refresh costs one network
/// evaluation per cell: 16³ keeps a refresh near half a second on 2 cores.
pub const MLP_OCCUPANCY_RES: usize = 16;

/// Jittered probes per MLP occupancy cell: a thin panel between cell centres is found by some.
const MLP_OCCUPANCY_PROBES: usize = 4;

/// A cubic bitfield of `res`³ cells over [-1, 1]³.
#[derive(Clone, Debug, PartialEq)]
pub struct Occupancy {
    pub res: usize,
    pub bits: Vec<u64>,
}

impl Occupancy {
    /// Every cell occupied (the state before the first refresh).
    pub fn full(res: usize) -> Occupancy {
        let n = res * res * res;
        let mut bits = vec![u64::MAX; n.div_ceil(64)];
        if !n.is_multiple_of(64) {
            if let Some(last) = bits.last_mut() {
                *last = (1u64 << (n % 64)) - 1;
            }
        }
        Occupancy { res, bits }
    }

    pub fn empty(res: usize) -> Occupancy {
        Occupancy { res, bits: vec![0; (res * res * res).div_ceil(64)] }
    }

    #[inline]
    fn cell_of(&self, x: [f32; 3]) -> Option<usize> {
        let r = self.res as f32;
        let mut c = [0usize; 3];
        for a in 0..3 {
            let g = (x[a] + 1.0) * 0.5 * r;
            if !(g >= 0.0 && g <= r) {
                return None;
            }
            c[a] = (g as usize).min(self.res - 1);
        }
        Some((c[2] * self.res + c[1]) * self.res + c[0])
    }

    /// Whether the cell holding x may hold matter (false outside the box).
    #[inline]
    pub fn occupied(&self, x: [f32; 3]) -> bool {
        match self.cell_of(x) {
            Some(i) => self.bits[i >> 6] >> (i & 63) & 1 == 1,
            None => false,
        }
    }

    /// Mark the cell holding x.
    pub fn mark(&mut self, x: [f32; 3]) {
        if let Some(i) = self.cell_of(x) {
            self.bits[i >> 6] |= 1 << (i & 63);
        }
    }

    fn get(&self, i: usize, j: usize, k: usize) -> bool {
        let c = (k * self.res + j) * self.res + i;
        self.bits[c >> 6] >> (c & 63) & 1 == 1
    }

    /// Grow occupied cells by one cell in every direction (26-neighbourhood).
    pub fn dilated(&self) -> Occupancy {
        let r = self.res;
        let mut out = Occupancy::empty(r);
        for k in 0..r {
            for j in 0..r {
                for i in 0..r {
                    if !self.get(i, j, k) {
                        continue;
                    }
                    for dk in k.saturating_sub(1)..(k + 2).min(r) {
                        for dj in j.saturating_sub(1)..(j + 2).min(r) {
                            for di in i.saturating_sub(1)..(i + 2).min(r) {
                                let c = (dk * r + dj) * r + di;
                                out.bits[c >> 6] |= 1 << (c & 63);
                            }
                        }
                    }
                }
            }
        }
        out
    }

    /// Fraction of cells marked occupied.
    pub fn fraction(&self) -> f64 {
        let n: u32 = self.bits.iter().map(|b| b.count_ones()).sum();
        n as f64 / (self.res * self.res * self.res) as f64
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        self.bits.iter().flat_map(|b| b.to_le_bytes()).collect()
    }

    pub fn from_bytes(res: usize, bytes: &[u8]) -> Option<Occupancy> {
        let n = (res * res * res).div_ceil(64);
        if bytes.len() != n * 8 {
            return None;
        }
        let bits = bytes.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect();
        Some(Occupancy { res, bits })
    }
}

/// Cells per axis of the occupancy of `field`: one per grid voxel, `MLP_OCCUPANCY_RES` for the MLP.
pub fn occupancy_res(field: &Field) -> usize {
    match field {
        Field::Grid(g) => g.res - 1,
        Field::Mlp(_) => MLP_OCCUPANCY_RES,
    }
}

/// Rebuild the occupancy bitfield from the field. For the grid the test is exact: trilinear
/// interpolation cannot exceed the largest corner, and softplus is monotone, so a voxel whose
/// corners all have α below the threshold has no sample above it. The MLP has no such bound, so each
/// of its cells is probed at `MLP_OCCUPANCY_PROBES` jittered points (drawn from `probe_seed`),
/// through the encoding window `c2f` that training uses now: the fully open encoding of a network
/// still trained on low frequencies is not the field being rendered. The result is dilated by one
/// cell. A field with no cell above the threshold keeps every cell: an empty bitfield evaluates no
/// sample, so no gradient could ever bring matter back (the paper MLP on the reference pass was
/// culled to nothing this way 150 steps in, and its loss rose from then on).
pub fn refresh_occupancy(field: &Field, threshold: f32, sample_step: f32, c2f: &[f32], probe_seed: u64) -> Occupancy {
    let sigma_min = -(1.0 - threshold).ln() / sample_step;
    let occ = match field {
        Field::Grid(g) => {
            let r = g.res;
            let hot: Vec<bool> =
                g.values.chunks_exact(g.channels).map(|v| softplus(v[0]) * DENSITY_SCALE > sigma_min).collect();
            let cells = r - 1;
            let mut occ = Occupancy::empty(cells);
            for k in 0..cells {
                for j in 0..cells {
                    for i in 0..cells {
                        let any = (0..8).any(|c| hot[(i + (c & 1)) + r * ((j + (c >> 1 & 1)) + r * (k + (c >> 2)))]);
                        if any {
                            let cell = (k * cells + j) * cells + i;
                            occ.bits[cell >> 6] |= 1 << (cell & 63);
                        }
                    }
                }
            }
            occ
        }
        Field::Mlp(m) => {
            let r = MLP_OCCUPANCY_RES;
            let cell = 2.0 / r as f32;
            let mut rng = Rng::for_step(probe_seed, 0, 0x004F_4343);
            let mut pts = Vec::with_capacity(r * r * r * MLP_OCCUPANCY_PROBES);
            for k in 0..r {
                for j in 0..r {
                    for i in 0..r {
                        for _ in 0..MLP_OCCUPANCY_PROBES {
                            let mut c = |a: usize| -1.0 + (a as f32 + rng.next_f32()) * cell;
                            pts.push([c(i), c(j), c(k)]);
                        }
                    }
                }
            }
            let dirs = vec![[0.0f32, 0.0, 1.0]; pts.len()];
            let c2f = if c2f.len() == m.spec.pos_freqs { c2f.to_vec() } else { vec![1.0f32; m.spec.pos_freqs] };
            let mut cache = MlpCache::default();
            let (sigma, _) = m.forward(&pts, &dirs, &c2f, &mut cache);
            let mut occ = Occupancy::empty(r);
            for (x, s) in pts.iter().zip(&sigma) {
                if *s > sigma_min {
                    occ.mark(*x);
                }
            }
            occ
        }
    };
    if occ.fraction() == 0.0 {
        Occupancy::full(occ.res)
    } else {
        occ.dilated()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::field::grid::DenseGrid;
    use crate::train::field::mlp::{Mlp, MlpSpec};

    #[test]
    fn an_occupancy_refresh_that_finds_nothing_keeps_every_cell() {
        // A field with no density anywhere: culling every cell would stop training for good.
        let mut grid = DenseGrid::new(9, 0);
        grid.values.chunks_exact_mut(2).for_each(|v| v.copy_from_slice(&[-20.0, 0.0]));
        let occ = refresh_occupancy(&Field::Grid(grid.clone()), 0.01, 0.05, &[], 0);
        assert_eq!(occ, Occupancy::full(8));
        // One hot vertex: its eight cells, dilated by one (a 4³ block at the corner of the box).
        grid.values[0] = 5.0;
        let occ = refresh_occupancy(&Field::Grid(grid), 0.01, 0.05, &[], 0);
        assert!((occ.fraction() - 8.0 / 512.0).abs() < 1e-9, "{}", occ.fraction());
        // The fresh network is transparent (σ = 0.01 per unit, under the threshold): all kept.
        let mlp = Mlp::new(MlpSpec { width: 16, depth: 3, skip: 1, pos_freqs: 2, dir_freqs: 1, head_width: 8 }, 3);
        let occ = refresh_occupancy(&Field::Mlp(mlp), 0.01, 0.05, &[0.0, 0.0], 9);
        assert_eq!(occ, Occupancy::full(MLP_OCCUPANCY_RES));
    }
}
