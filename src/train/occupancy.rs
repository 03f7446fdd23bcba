//! The occupancy bitfield: which cells of the box may hold matter, so ray marching skips the empty
//! sky (instant-ngp's 128³ bitfield, here at the field's own resolution). A sample in an empty
//! cell whose whole 8³-cell block is empty sends the march to the block's far side, so the sky
//! costs one test per block rather than one per sample. It is rebuilt from the field every few
//! steps, dilated by one cell so a surface moving with the poses is not cut off, and kept
//! all-occupied during warm-up. It never changes the value of
//! a render, only which samples are evaluated: a sample in an empty cell has α below the threshold.
//! `refresh_occupancy` is the CPU twin of `shaders/refresh_occupancy.wgsl`.

use super::camera::Ray;
use super::field::grid::{softplus, DENSITY_SCALE};
use super::field::mlp::MlpCache;
use super::field::Field;
use super::rng::Rng;

/// Occupancy resolution (cells per axis) for the MLP field, whose refresh costs one network
/// evaluation per cell: 16³ keeps a refresh near half a second on 2 cores.
pub const MLP_OCCUPANCY_RES: usize = 16;

/// Jittered probes per MLP occupancy cell: a thin panel between cell centres is found by some.
const MLP_OCCUPANCY_PROBES: usize = 4;

/// Cells per axis of one block of the coarse summary a march skips empty space with.
const BLOCK: usize = 8;

/// How far inside a block (box units) a point must be for the march to skip to the block's far
/// side: far above the f32 rounding of a sample's position (about 5·10⁻⁷), so a skipped sample
/// is always one the cell test would have found in the same empty block.
const BLOCK_MARGIN: f64 = 1e-5;

/// A cubic bitfield of `res`³ cells over [-1, 1]³, with a summary of `BLOCK`³-cell blocks (a
/// block is marked when any of its cells is) that lets a march cross empty space a block at a
/// time instead of testing every sample.
#[derive(Clone, Debug, PartialEq)]
pub struct Occupancy {
    pub res: usize,
    pub bits: Vec<u64>,
    blocks: Vec<bool>,
}

/// Whether any of bits `lo..hi` is set.
fn any_bit(bits: &[u64], lo: usize, hi: usize) -> bool {
    (lo..hi).any(|c| bits[c >> 6] >> (c & 63) & 1 == 1)
}

impl Occupancy {
    /// The occupancy of the given bitfield (`res`³ bits, x fastest).
    pub fn from_bits(res: usize, bits: Vec<u64>) -> Occupancy {
        let nb = res.div_ceil(BLOCK);
        let mut occ = Occupancy { res, bits, blocks: vec![false; nb * nb * nb] };
        for k in 0..res {
            for j in 0..res {
                let row = (k * res + j) * res;
                for bi in 0..nb {
                    let (lo, hi) = (row + bi * BLOCK, row + ((bi + 1) * BLOCK).min(res));
                    if any_bit(&occ.bits, lo, hi) {
                        let b = occ.block_of([bi * BLOCK, j, k]);
                        occ.blocks[b] = true;
                    }
                }
            }
        }
        occ
    }

    /// Index of the block holding a cell.
    #[inline]
    fn block_of(&self, cell: [usize; 3]) -> usize {
        let nb = self.res.div_ceil(BLOCK);
        let b = cell.map(|c| c / BLOCK);
        (b[2] * nb + b[1]) * nb + b[0]
    }

    /// Index of a cell in the bitfield.
    #[inline]
    fn index_of(&self, cell: [usize; 3]) -> usize {
        (cell[2] * self.res + cell[1]) * self.res + cell[0]
    }

    /// For the march, which tests the sample at lattice index `k` (position `x` on `ray`, z =
    /// z_near + (k + jitter) · step): None when its cell may hold matter (evaluate it), else the
    /// next index worth testing, past every later sample inside the same block when the whole
    /// block is empty, k + 1 otherwise. It only skips samples whose cells are empty, so a march
    /// that uses it evaluates exactly the samples of one that tests every sample.
    #[inline]
    pub fn next_if_empty(&self, ray: &Ray, x: [f32; 3], k: i64, step: f32, jitter: f32) -> Option<i64> {
        let Some(cell) = self.cell_coords(x) else { return Some(k + 1) };
        let i = self.index_of(cell);
        if self.bits[i >> 6] >> (i & 63) & 1 == 1 {
            return None;
        }
        if self.blocks[self.block_of(cell)] {
            return Some(k + 1);
        }
        let r = self.res as f64;
        let (step, jitter) = (step as f64, jitter as f64);
        let z = ray.z_near + (k as f64 + jitter) * step;
        let mut t_exit = f64::INFINITY;
        for a in 0..3 {
            let b = cell[a] / BLOCK;
            let lo = 2.0 * (b * BLOCK) as f64 / r - 1.0 + BLOCK_MARGIN;
            let hi = 2.0 * ((b + 1) * BLOCK).min(self.res) as f64 / r - 1.0 - BLOCK_MARGIN;
            let p = ray.o[a] + z * ray.d[a];
            if !(p >= lo && p <= hi) {
                return Some(k + 1);
            }
            if ray.d[a] > 0.0 {
                t_exit = t_exit.min((hi - ray.o[a]) / ray.d[a]);
            } else if ray.d[a] < 0.0 {
                t_exit = t_exit.min((lo - ray.o[a]) / ray.d[a]);
            }
        }
        // Samples k + 1 ..= last lie between this point and the shrunken block's far side.
        let last = ((t_exit - ray.z_near) / step - jitter).floor();
        Some(if last.is_finite() { (last as i64 + 1).max(k + 1) } else { k + 1 })
    }

    /// Every cell occupied (the state before the first refresh).
    pub fn full(res: usize) -> Occupancy {
        let n = res * res * res;
        let mut bits = vec![u64::MAX; n.div_ceil(64)];
        if !n.is_multiple_of(64) {
            if let Some(last) = bits.last_mut() {
                *last = (1u64 << (n % 64)) - 1;
            }
        }
        Occupancy::from_bits(res, bits)
    }

    pub fn empty(res: usize) -> Occupancy {
        Occupancy::from_bits(res, vec![0; (res * res * res).div_ceil(64)])
    }

    /// The cell holding x, per axis (None outside the box).
    #[inline]
    fn cell_coords(&self, x: [f32; 3]) -> Option<[usize; 3]> {
        let r = self.res as f32;
        let mut c = [0usize; 3];
        for a in 0..3 {
            let g = (x[a] + 1.0) * 0.5 * r;
            if !(g >= 0.0 && g <= r) {
                return None;
            }
            c[a] = (g as usize).min(self.res - 1);
        }
        Some(c)
    }

    #[inline]
    fn cell_of(&self, x: [f32; 3]) -> Option<usize> {
        self.cell_coords(x).map(|c| self.index_of(c))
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
        if let Some(c) = self.cell_coords(x) {
            let (i, b) = (self.index_of(c), self.block_of(c));
            self.bits[i >> 6] |= 1 << (i & 63);
            self.blocks[b] = true;
        }
    }

    fn get(&self, i: usize, j: usize, k: usize) -> bool {
        let c = (k * self.res + j) * self.res + i;
        self.bits[c >> 6] >> (c & 63) & 1 == 1
    }

    /// Grow occupied cells by one cell in every direction (26-neighbourhood).
    pub fn dilated(&self) -> Occupancy {
        let r = self.res;
        let mut bits = vec![0u64; self.bits.len()];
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
                                bits[c >> 6] |= 1 << (c & 63);
                            }
                        }
                    }
                }
            }
        }
        Occupancy::from_bits(r, bits)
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
        Some(Occupancy::from_bits(res, bits))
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
            let mut bits = vec![0u64; (cells * cells * cells).div_ceil(64)];
            for k in 0..cells {
                for j in 0..cells {
                    for i in 0..cells {
                        let any = (0..8).any(|c| hot[(i + (c & 1)) + r * ((j + (c >> 1 & 1)) + r * (k + (c >> 2)))]);
                        if any {
                            let cell = (k * cells + j) * cells + i;
                            bits[cell >> 6] |= 1 << (cell & 63);
                        }
                    }
                }
            }
            Occupancy::from_bits(cells, bits)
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

    /// Lattice indices of the samples on `ray` that fall in occupied cells, testing every sample
    /// (`skip` false) or jumping over empty blocks as the march does. Positions as the march
    /// computes them: z in f64, the point rounded to f32.
    fn occupied_samples(occ: &Occupancy, ray: &Ray, step: f32, jitter: f32, skip: bool) -> (Vec<i64>, usize) {
        let Some((t0, t1)) = crate::train::cpu::box_interval(ray) else { return (Vec::new(), 0) };
        let (s, j) = (step as f64, jitter as f64);
        let (k0, k1) =
            (((t0 - ray.z_near) / s - j).ceil().max(0.0) as i64, ((t1 - ray.z_near) / s - j).floor() as i64 + 1);
        let (mut found, mut tests) = (Vec::new(), 0);
        let mut k = k0;
        while k < k1 {
            tests += 1;
            let z = ray.z_near + (k as f64 + j) * s;
            let x = [0, 1, 2].map(|a| (ray.o[a] + z * ray.d[a]) as f32);
            if occ.occupied(x) {
                found.push(k);
                k += 1;
            } else {
                k = if skip { occ.next_if_empty(ray, x, k, step, jitter).expect("an empty cell") } else { k + 1 };
            }
        }
        (found, tests)
    }

    #[test]
    fn skipping_empty_blocks_keeps_exactly_the_samples_that_testing_every_sample_finds() {
        let mut rng = Rng::for_step(5, 0, 0);
        // 37 cells (blocks do not divide it): a ball, a few single cells and a thin slab, the
        // shapes where a skip could overshoot an occupied cell at a block's edge.
        let res = 37;
        let mut occ = Occupancy::empty(res);
        let centre = |a: usize| -1.0 + (a as f32 + 0.5) * 2.0 / res as f32;
        for k in 0..res {
            for j in 0..res {
                for i in 0..res {
                    let x = [centre(i), centre(j), centre(k)];
                    let ball = (x[0] - 0.2).powi(2) + x[1].powi(2) + (x[2] + 0.1).powi(2) < 0.12;
                    if ball || i == 30 && j > 5 || rng.next_f32() < 0.0003 {
                        occ.mark(x);
                    }
                }
            }
        }
        assert_eq!(occ, Occupancy::from_bits(res, occ.bits.clone()), "mark keeps the block summary");
        let (mut tests_all, mut tests_fast) = (0, 0);
        for n in 0..2000 {
            let mut d = [0; 3].map(|_| rng.next_f32() as f64 * 2.0 - 1.0);
            // Every tenth ray runs along a cell face's direction: d has an exact zero.
            if n % 10 == 0 {
                d[n % 3] = 0.0;
            }
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-9);
            let d = d.map(|c| c / len);
            let o = [0; 3].map(|_| rng.next_f32() as f64 * 0.4 - 0.2);
            let o = [o[0] - 3.0 * d[0], o[1] - 3.0 * d[1], o[2] - 3.0 * d[2]];
            let ray = Ray { o, d, z_near: 0.0, z_far: 6.0 };
            let (step, jitter) = (0.004 + 0.03 * rng.next_f32(), rng.next_f32());
            let (all, n_all) = occupied_samples(&occ, &ray, step, jitter, false);
            let (fast, n_fast) = occupied_samples(&occ, &ray, step, jitter, true);
            assert_eq!(all, fast, "ray {n}: {ray:?}, step {step}, jitter {jitter}");
            (tests_all, tests_fast) = (tests_all + n_all, tests_fast + n_fast);
        }
        assert!(tests_fast * 3 < tests_all * 2, "{tests_fast} cell tests with skipping, {tests_all} without");
    }
}
