//! The CPU's field step on a voxel grid: the per-sample gradient records of a step's ray chunks
//! scattered onto the vertices they interpolate, the total-variation prior, the gradient's norm and
//! the sparse Adam update, run in parallel over slabs of the vertex lattice along z.
//!
//! Done on one thread this was about a third of a training step's CPU time on two cores (the rays
//! themselves are parallel), so it set the step's wall time as much as the rays did. A record
//! writes the 8 corners of its cell, which span two z-planes; slabs of at least two planes taken in
//! two phases (the even slabs, then the odd) never write the same vertex at once, so no locks or
//! atomics are needed. The slab count depends only on the grid's resolution, every slab reads the
//! chunks' records in chunk order and the norm sums slab by slab in order, so the model is the same
//! on any number of threads.

use rayon::prelude::*;

use super::grid::{DenseGrid, GridGradRecord};
use crate::train::adam::{AdamParams, AdamState};

/// Most slabs per grid: enough for rayon to balance an object that fills only the middle slabs.
const MAX_SLABS: usize = 32;

/// The slabs of a grid with `res` vertices per axis: slab s owns the z-planes
/// `bounds[s]..bounds[s + 1]` and writes those and the first plane of the next slab.
#[derive(Clone, Debug, PartialEq)]
struct Slabs {
    res: usize,
    bounds: Vec<usize>,
    /// The slab of each z-plane.
    slab_of_plane: Vec<u16>,
}

impl Slabs {
    fn new(res: usize) -> Slabs {
        // At least two planes per slab, so that slabs s and s + 2 never write the same plane.
        let n = (res / 2).clamp(1, MAX_SLABS);
        let bounds: Vec<usize> = (0..=n).map(|s| s * res / n).collect();
        let mut slab_of_plane = vec![0u16; res];
        for s in 0..n {
            slab_of_plane[bounds[s]..bounds[s + 1]].fill(s as u16);
        }
        Slabs { res, bounds, slab_of_plane }
    }

    fn len(&self) -> usize {
        self.bounds.len() - 1
    }

    /// The vertices slab s writes: its own planes and the next slab's first.
    fn written_vertices(&self, s: usize) -> std::ops::Range<usize> {
        let plane = self.res * self.res;
        self.bounds[s] * plane..(self.bounds[s + 1] + 1).min(self.res) * plane
    }

    /// The slabs that work at once in `phase` (0: the even ones, 1: the odd ones), with the
    /// vertices each writes.
    fn phase(&self, phase: usize) -> Vec<(usize, std::ops::Range<usize>)> {
        (phase..self.len()).step_by(2).map(|s| (s, self.written_vertices(s))).collect()
    }

    fn of_record(&self, rec: &GridGradRecord) -> usize {
        self.slab_of_plane[rec.loc.base as usize / (self.res * self.res)] as usize
    }
}

/// The indices of one chunk's records, grouped by slab (a counting sort that keeps their order).
struct ChunkBuckets {
    order: Vec<u32>,
    start: Vec<u32>,
}

impl ChunkBuckets {
    fn new(records: &[GridGradRecord], slabs: &Slabs) -> ChunkBuckets {
        let slab: Vec<u16> = records.iter().map(|r| slabs.of_record(r) as u16).collect();
        let mut start = vec![0u32; slabs.len() + 1];
        for &s in &slab {
            start[s as usize + 1] += 1;
        }
        for s in 0..slabs.len() {
            start[s + 1] += start[s];
        }
        let mut next = start.clone();
        let mut order = vec![0u32; records.len()];
        for (i, &s) in slab.iter().enumerate() {
            order[next[s as usize] as usize] = i as u32;
            next[s as usize] += 1;
        }
        ChunkBuckets { order, start }
    }

    fn of_slab(&self, s: usize) -> &[u32] {
        &self.order[self.start[s] as usize..self.start[s + 1] as usize]
    }
}

/// Splits `data` into the disjoint, ascending `ranges` (scaled by `per_item` elements).
fn split_ranges_mut<T>(
    mut data: &mut [T],
    ranges: impl Iterator<Item = std::ops::Range<usize>>,
    per_item: usize,
) -> Vec<&mut [T]> {
    let mut parts = Vec::new();
    let mut consumed = 0;
    for r in ranges {
        let (lo, hi) = (r.start * per_item, r.end * per_item);
        let rest = std::mem::take(&mut data);
        let (_, rest) = rest.split_at_mut(lo - consumed);
        let (part, rest) = rest.split_at_mut(hi - lo);
        parts.push(part);
        data = rest;
        consumed = hi;
    }
    parts
}

/// The dense gradient buffer of a grid field, with the vertices one step touched, per slab.
#[derive(Clone, Debug)]
pub struct GridGrad {
    grad: Vec<f32>,
    channels: usize,
    /// The last step that touched each vertex (a touched list without a clearing sweep).
    stamp: Vec<u64>,
    /// Per slab, the vertices touched this step (each listed once, in the slab that touched it first).
    touched: Vec<Vec<u32>>,
    slabs: Slabs,
}

impl GridGrad {
    pub fn for_grid(grid: &DenseGrid) -> GridGrad {
        let slabs = Slabs::new(grid.res);
        GridGrad {
            grad: vec![0.0; grid.values.len()],
            channels: grid.channels,
            stamp: vec![u64::MAX; grid.n_vertices()],
            touched: vec![Vec::new(); slabs.len()],
            slabs,
        }
    }

    /// Adds the records of every chunk (in chunk order) and the TV prior at the vertices they
    /// touch; `step` marks the touched vertices. Runs on the calling rayon pool.
    pub fn accumulate(&mut self, grid: &DenseGrid, chunks: &[&[GridGradRecord]], step: u64, tv: [f32; 2]) {
        let GridGrad { grad, channels, stamp, touched, slabs } = self;
        let buckets: Vec<ChunkBuckets> = chunks.par_iter().map(|c| ChunkBuckets::new(c, slabs)).collect();
        for phase in 0..2 {
            let slabs_now = slabs.phase(phase);
            let ranges = || slabs_now.iter().map(|(_, r)| r.clone());
            let grads = split_ranges_mut(grad, ranges(), *channels);
            let stamps = split_ranges_mut(stamp, ranges(), 1);
            let lists: Vec<&mut Vec<u32>> = touched.iter_mut().skip(phase).step_by(2).collect();
            slabs_now.par_iter().zip(grads).zip(stamps).zip(lists).for_each(|((((s, written), grad), stamp), list)| {
                let (s, first) = (*s, written.start);
                for (records, b) in chunks.iter().zip(&buckets) {
                    for &i in b.of_slab(s) {
                        grid.scatter_into_part(&records[i as usize], grad, first, |v| {
                            let slot = &mut stamp[v as usize - first];
                            if *slot != step {
                                *slot = step;
                                list.push(v);
                            }
                        });
                    }
                }
                // TV reads only the values: a vertex's term can go in before the odd phase's
                // records add to the same vertex.
                grid.add_tv_grad_into_part(list, grad, first, tv[0], tv[1]);
            });
        }
    }

    /// L2 norm of the accumulated gradient (over the touched vertices, the only non-zero ones).
    pub fn norm(&self) -> f64 {
        let nc = self.channels;
        let per_slab: Vec<f64> = self
            .touched
            .par_iter()
            .map(|list| {
                list.iter()
                    .flat_map(|&v| &self.grad[v as usize * nc..(v as usize + 1) * nc])
                    .map(|&g| (g as f64).powi(2))
                    .sum()
            })
            .collect();
        per_slab.iter().sum::<f64>().sqrt()
    }

    /// Makes the gradient non-finite (the trainer's NaN-injection test hook).
    pub fn poison(&mut self) {
        if let Some(g) = self.grad.first_mut() {
            *g = f32::NAN;
        }
    }

    /// Sparse Adam on the touched vertices with the gradient times `scale` (the clipping factor),
    /// then a cleared buffer for the next step. Runs on the calling rayon pool.
    pub fn apply_adam(
        &mut self,
        values: &mut [f32],
        adam: &mut AdamState<f32>,
        hp: &AdamParams,
        channel_lr: &[f64],
        scale: f32,
    ) {
        let nc = self.channels;
        assert_eq!(channel_lr.len(), nc, "one learning rate per grid channel");
        let sizes = adam.next_sparse_step(hp, channel_lr);
        let GridGrad { grad, touched, slabs, .. } = self;
        for phase in 0..2 {
            let slabs_now = slabs.phase(phase);
            let ranges = || slabs_now.iter().map(|(_, r)| r.clone());
            let grads = split_ranges_mut(grad, ranges(), nc);
            let params = split_ranges_mut(values, ranges(), nc);
            let ms = split_ranges_mut(&mut adam.m, ranges(), nc);
            let vs = split_ranges_mut(&mut adam.v, ranges(), nc);
            let lists: Vec<&mut Vec<u32>> = touched.iter_mut().skip(phase).step_by(2).collect();
            let parts = grads.into_iter().zip(params).zip(ms).zip(vs).zip(lists).zip(&slabs_now);
            parts.collect::<Vec<_>>().into_par_iter().for_each(|(((((grad, params), m), v), list), (_, written))| {
                for &vertex in list.iter() {
                    let base = (vertex as usize - written.start) * nc;
                    for ch in 0..nc {
                        let i = base + ch;
                        sizes.update(&mut params[i], &mut m[i], &mut v[i], grad[i] * scale, ch);
                        grad[i] = 0.0;
                    }
                }
                list.clear();
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::rng::Rng;

    fn grid(res: usize, channels: usize) -> DenseGrid {
        let n = res * res * res * channels;
        DenseGrid { res, channels, values: (0..n).map(|i| ((i * 7919) % 101) as f32 / 101.0 - 0.5).collect() }
    }

    /// Records at random points of the box, in chunks of 37.
    fn records(g: &DenseGrid, n: usize) -> Vec<Vec<GridGradRecord>> {
        let mut rng = Rng::for_step(11, 0, 0);
        let all: Vec<GridGradRecord> = (0..n)
            .map(|_| {
                let x = [0; 3].map(|_| rng.next_f32() * 1.98 - 0.99);
                let loc = g.locate(x).expect("inside the box");
                let d_raw = [rng.next_f32() - 0.5, rng.next_f32() - 0.5];
                GridGradRecord { loc, d_raw, dir: [0.6, 0.0, 0.8] }
            })
            .collect();
        all.chunks(37).map(|c| c.to_vec()).collect()
    }

    const TV: [f32; 2] = [1e-3, 1e-4];
    const MAX_NORM: f64 = 0.05;

    /// The serial reference: every record scattered in order, TV at the touched vertices, then the
    /// clipped sparse Adam step over the touched parameters. Returns the gradient before clipping
    /// and its norm.
    fn serial(
        g: &mut DenseGrid,
        chunks: &[Vec<GridGradRecord>],
        adam: &mut AdamState<f32>,
        lrs: &[f64],
    ) -> (Vec<f32>, f64) {
        let nc = g.channels;
        let mut grad = vec![0.0f32; g.values.len()];
        let mut seen = vec![false; g.n_vertices()];
        let mut touched = Vec::new();
        for rec in chunks.iter().flatten() {
            g.scatter(rec, &mut grad, |v| {
                if !std::mem::replace(&mut seen[v as usize], true) {
                    touched.push(v);
                }
            });
        }
        g.add_tv_grad(&touched, &mut grad, TV[0], TV[1]);
        let unclipped = grad.clone();
        let params: Vec<u32> = touched.iter().flat_map(|&v| v * nc as u32..(v + 1) * nc as u32).collect();
        let norm = crate::train::adam::clip_norm_f32(&mut grad, Some(&params), MAX_NORM);
        adam.step_sparse_channels(&AdamParams::default(), lrs, &mut g.values, &grad, &params);
        (unclipped, norm)
    }

    #[test]
    fn the_slab_update_matches_the_serial_one_and_is_the_same_on_any_thread_count() {
        for (res, nc) in [(3, 2), (17, 10), (64, 5)] {
            let lrs: Vec<f64> = (0..nc).map(|c| 0.01 * (c + 1) as f64).collect();
            let mut want = grid(res, nc);
            let chunks = records(&want, 3000);
            let mut adam_want = AdamState::new(want.values.len());
            let (grad_want, norm_want) = serial(&mut want, &chunks, &mut adam_want, &lrs);
            let grad_max = grad_want.iter().fold(0.0f32, |m, g| m.max(g.abs()));
            let views: Vec<&[GridGradRecord]> = chunks.iter().map(|c| c.as_slice()).collect();
            let mut results = Vec::new();
            for threads in [1, 2, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
                let start = grid(res, nc);
                let mut values = start.values.clone();
                let mut adam = AdamState::new(values.len());
                let mut gg = GridGrad::for_grid(&start);
                let norm = pool.install(|| {
                    gg.accumulate(&start, &views, 0, TV);
                    let worst = gg.grad.iter().zip(&grad_want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                    assert!(worst <= 1e-6 * grad_max, "res {res}: max |Δ gradient| {worst} of {grad_max}");
                    let norm = gg.norm();
                    let scale = if norm > MAX_NORM { (MAX_NORM / norm) as f32 } else { 1.0 };
                    gg.apply_adam(&mut values, &mut adam, &AdamParams::default(), &lrs, scale);
                    norm
                });
                assert!((norm - norm_want).abs() <= 1e-6 * norm_want, "res {res}: norm {norm} against {norm_want}");
                // Adam's first step is ±lr whatever the gradient's size, so a gradient within
                // rounding of zero may take either sign: compare where it is not.
                for (i, (a, b)) in values.iter().zip(&want.values).enumerate() {
                    if grad_want[i].abs() > 1e-3 * grad_max {
                        assert!((a - b).abs() < 1e-6, "res {res}, {threads} threads, parameter {i}: {a} against {b}");
                    }
                }
                assert_eq!(adam.t, adam_want.t);
                assert!(gg.grad.iter().all(|&g| g == 0.0), "the buffer is cleared for the next step");
                assert!(gg.touched.iter().all(|t| t.is_empty()));
                results.push(values);
            }
            assert!(results.windows(2).all(|w| w[0] == w[1]), "res {res}: bit-identical on 1, 2 and 3 threads");
        }
    }

    #[test]
    fn slabs_cover_every_plane_and_the_writers_of_one_phase_never_overlap() {
        for res in [2, 3, 4, 9, 32, 33, 64, 128, 129] {
            let s = Slabs::new(res);
            assert_eq!((s.bounds[0], s.bounds[s.len()]), (0, res));
            assert!(res < 4 || s.bounds.windows(2).all(|w| w[1] - w[0] >= 2), "res {res}: {:?}", s.bounds);
            for phase in 0..2 {
                let ranges: Vec<_> = (phase..s.len()).step_by(2).map(|i| s.written_vertices(i)).collect();
                assert!(ranges.windows(2).all(|w| w[0].end <= w[1].start), "res {res}: {ranges:?}");
            }
        }
    }
}
