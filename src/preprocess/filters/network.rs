//! The median (and rank) filters' sorting networks: built once per window size by odd–even
//! merges, pruned to the ranks a filter needs, and run over columns shared by neighbouring
//! windows. Apart from the filters because the network construction is a small compiler of its
//! own, which the filters only call.

use super::*;

/// One step of a min/max network: value `n_inputs + t` (for step t) is min or max of two earlier
/// values.
#[derive(Clone, Copy, Debug)]
pub(super) struct NetOp {
    a: u16,
    b: u16,
    max: bool,
}

/// A network of min/max steps over `n_inputs` values, keeping only the steps its `outputs` need.
#[derive(Debug)]
pub(super) struct Network {
    n_inputs: usize,
    /// Step t computes value `n_inputs + t`.
    ops: Vec<NetOp>,
    /// Runs of independent steps, in order.
    levels: Vec<Level>,
    outputs: Vec<u16>,
}

/// Steps `start..end` of a network read only values computed before `start`; the first `n_min`
/// of them are minima, the rest maxima.
#[derive(Clone, Copy, Debug)]
pub(super) struct Level {
    start: usize,
    n_min: usize,
    end: usize,
}

/// A value while building a network: a real one, or the +∞ that pads a list to a power of two
/// (comparisons with it are resolved while building and cost nothing).
#[derive(Clone, Copy, PartialEq)]
enum Wire {
    Value(u16),
    Infinity,
}

/// Builds networks from Batcher's odd-even merges of sorted lists.
pub(super) struct NetworkBuilder {
    n_inputs: usize,
    ops: Vec<NetOp>,
}

impl NetworkBuilder {
    fn compare_exchange(&mut self, a: Wire, b: Wire) -> (Wire, Wire) {
        let (Wire::Value(a), Wire::Value(b)) = (a, b) else {
            // One side is +∞: the other is the minimum, no step needed.
            return if a == Wire::Infinity { (b, a) } else { (a, b) };
        };
        let next = (self.n_inputs + self.ops.len()) as u16;
        self.ops.push(NetOp { a, b, max: false });
        self.ops.push(NetOp { a, b, max: true });
        (Wire::Value(next), Wire::Value(next + 1))
    }

    /// Merge two sorted lists (Batcher's odd-even merge, both padded to a power of two with +∞).
    fn merge(&mut self, a: &[Wire], b: &[Wire]) -> Vec<Wire> {
        let half = a.len().max(b.len()).next_power_of_two();
        let mut wires = Vec::with_capacity(2 * half);
        for list in [a, b] {
            wires.extend_from_slice(list);
            wires.resize(wires.len() + half - list.len(), Wire::Infinity);
        }
        let mut pairs = Vec::new();
        odd_even_merge_pairs(0, 2 * half - 1, 1, &mut pairs);
        for (i, j) in pairs {
            (wires[i], wires[j]) = self.compare_exchange(wires[i], wires[j]);
        }
        // The +∞ padding sorts to the end.
        wires.truncate(a.len() + b.len());
        wires
    }

    /// Sort the concatenation of sorted lists by merging halves recursively.
    fn merge_all(&mut self, lists: &[Vec<Wire>]) -> Vec<Wire> {
        match lists {
            [] => Vec::new(),
            [one] => one.clone(),
            _ => {
                let (left, right) = lists.split_at(lists.len().div_ceil(2));
                let (left, right) = (self.merge_all(left), self.merge_all(right));
                self.merge(&left, &right)
            }
        }
    }

    /// The network computing `outputs`, with the steps no output depends on removed.
    fn finish(self, outputs: &[Wire]) -> Network {
        let n = self.n_inputs;
        let mut needed = vec![false; self.ops.len()];
        let mut stack: Vec<u16> =
            outputs.iter().filter_map(|w| if let Wire::Value(v) = w { Some(*v) } else { None }).collect();
        while let Some(v) = stack.pop() {
            let Some(t) = (v as usize).checked_sub(n) else { continue };
            if !needed[t] {
                needed[t] = true;
                stack.extend([self.ops[t].a, self.ops[t].b]);
            }
        }
        // Order the kept steps by depth (a step is one deeper than its deepest operand), and within
        // a depth all minima before all maxima: steps of one depth are independent, so
        // `run_network` runs each depth as two branch-free loops.
        let mut depth = vec![0u16; n + self.ops.len()];
        for (t, op) in self.ops.iter().enumerate() {
            depth[n + t] = 1 + depth[op.a as usize].max(depth[op.b as usize]);
        }
        let mut order: Vec<usize> = (0..self.ops.len()).filter(|&t| needed[t]).collect();
        order.sort_by_key(|&t| (depth[n + t], self.ops[t].max));
        let mut new_id: Vec<u16> = (0..(n + self.ops.len()) as u16).collect();
        for (k, &t) in order.iter().enumerate() {
            new_id[n + t] = (n + k) as u16;
        }
        let ops: Vec<NetOp> = order
            .iter()
            .map(|&t| {
                let op = self.ops[t];
                NetOp { a: new_id[op.a as usize], b: new_id[op.b as usize], ..op }
            })
            .collect();
        let mut levels = Vec::new();
        let mut start = 0;
        while start < order.len() {
            let d = depth[n + order[start]];
            let end = start + order[start..].iter().take_while(|&&t| depth[n + t] == d).count();
            let n_min = order[start..end].iter().take_while(|&&t| !self.ops[t].max).count();
            levels.push(Level { start, n_min, end });
            start = end;
        }
        let outputs = outputs
            .iter()
            .map(|w| match w {
                Wire::Value(v) => new_id[*v as usize],
                Wire::Infinity => unreachable!("a network output is never the padding"),
            })
            .collect();
        Network { n_inputs: n, ops, levels, outputs }
    }
}

/// The comparator pairs of Batcher's odd-even merge of wires lo..=hi with stride r.
pub(super) fn odd_even_merge_pairs(lo: usize, hi: usize, r: usize, out: &mut Vec<(usize, usize)>) {
    let step = 2 * r;
    if step < hi - lo {
        odd_even_merge_pairs(lo, hi, step, out);
        odd_even_merge_pairs(lo + r, hi, step, out);
        out.extend((lo + r..hi - r).step_by(step).map(|i| (i, i + r)));
    } else {
        out.push((lo, lo + r));
    }
}

/// The two networks of the `size × size` median: one sorts a column of `size` values; the other
/// takes the `size` sorted columns of a window (input `j·size + k` = rank k of column j) and
/// returns the median.
pub(super) struct MedianNetwork {
    column_sort: Network,
    median: Network,
}

impl MedianNetwork {
    fn new(size: usize) -> Self {
        let singletons: Vec<Vec<Wire>> = (0..size as u16).map(|i| vec![Wire::Value(i)]).collect();
        let mut b = NetworkBuilder { n_inputs: size, ops: Vec::new() };
        let sorted = b.merge_all(&singletons);
        let column_sort = b.finish(&sorted);
        let columns: Vec<Vec<Wire>> =
            (0..size).map(|j| (0..size).map(|k| Wire::Value((j * size + k) as u16)).collect()).collect();
        let mut b = NetworkBuilder { n_inputs: size * size, ops: Vec::new() };
        let all = b.merge_all(&columns);
        let median = b.finish(&[all[size * size / 2]]);
        MedianNetwork { column_sort, median }
    }

    /// The medians of two horizontally adjacent `size × size` windows, which share `size − 1`
    /// columns: input `j·size + k` is rank k of column j (0..=size), the left window is columns
    /// 0..size and the right one 1..=size. The shared columns are merged once, so for 5×5 a pixel
    /// costs 80.5 steps instead of 124 (`median25::median25_pair` is this network written out).
    #[cfg(test)] // Only its written-out form runs; the tests keep the two in step.
    fn adjacent_pair(size: usize) -> Network {
        let columns: Vec<Vec<Wire>> =
            (0..=size).map(|j| (0..size).map(|k| Wire::Value((j * size + k) as u16)).collect()).collect();
        let mut b = NetworkBuilder { n_inputs: (size + 1) * size, ops: Vec::new() };
        let shared = b.merge_all(&columns[1..size]);
        let left = b.merge(&shared, &columns[0]);
        let right = b.merge(&shared, &columns[size]);
        let mid = size * size / 2;
        b.finish(&[left[mid], right[mid]])
    }
}

/// Run a network on one block of `LANES` pixels: value v of every pixel is `regs[v·LANES..]`;
/// `regs[..n_inputs·LANES]` hold the inputs and the steps fill the rest. One step is a min or max
/// over whole blocks, so each compiles to a few vector instructions.
#[inline(always)]
pub(super) fn run_network(net: &Network, regs: &mut [f32]) {
    for level in &net.levels {
        // The level's steps write values from n_inputs + start on and read only values before.
        let (done, rest) = regs.split_at_mut((net.n_inputs + level.start) * LANES);
        let steps = net.ops[level.start..level.end].iter().zip(rest.chunks_exact_mut(LANES));
        for (k, (op, out)) in steps.enumerate() {
            let (a, b) = (op.a as usize * LANES, op.b as usize * LANES);
            let pairs = out.iter_mut().zip(done[a..a + LANES].iter().zip(&done[b..b + LANES]));
            if k < level.n_min {
                pairs.for_each(|(o, (&x, &y))| *o = fmin(x, y));
            } else {
                pairs.for_each(|(o, (&x, &y))| *o = fmax(x, y));
            }
        }
    }
}

/// The `size × size` median (size odd, ≤ `MAX_NETWORK_SIZE`) by `MedianNetwork`.
pub(super) fn median_by_network(img: &[f32], width: usize, height: usize, size: usize) -> Vec<f32> {
    // Built once per size (building and pruning costs about as much as filtering a 512² image).
    static FIVE: OnceLock<MedianNetwork> = OnceLock::new();
    static SEVEN: OnceLock<MedianNetwork> = OnceLock::new();
    let net = if size == 5 {
        FIVE.get_or_init(|| MedianNetwork::new(5))
    } else {
        SEVEN.get_or_init(|| MedianNetwork::new(7))
    };
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(width * ROWS_PER_TASK)
        .enumerate()
        .for_each(|(chunk, rows)| median_network_band(img, width, height, net, chunk * ROWS_PER_TASK, rows));
    out
}

simd_dispatch! {
    /// Rows `y0..` of the network median (as many as `rows` holds).
    fn median_network_band(img: &[f32], width: usize, height: usize, net: &MedianNetwork, y0: usize, rows: &mut [f32]) {
        let size = net.column_sort.n_inputs;
        let r = size / 2;
        // Output blocks cover ⌈width / LANES⌉·LANES pixels; their windows reach size − 1 further,
        // and the column sort runs over whole blocks of that span. Positions past the replicated
        // edge hold the edge value too and only feed outputs that are discarded.
        let out_span = width.div_ceil(LANES) * LANES;
        let sort_span = (out_span + size - 1).div_ceil(LANES) * LANES;
        let mut padded: Vec<Vec<f32>> = vec![Vec::with_capacity(sort_span); size];
        let mut sorted: Vec<Vec<f32>> = vec![vec![0.0; sort_span]; size];
        let mut regs = vec![0.0f32; (net.median.n_inputs + net.median.ops.len()) * LANES];
        let mut col_regs = vec![0.0f32; (size + net.column_sort.ops.len()) * LANES];
        let (mut even, mut odd) = (vec![vec![0.0f32; sort_span / 2]; size], vec![vec![0.0f32; sort_span / 2]; size]);
        for (dy, row) in rows.chunks_mut(width).enumerate() {
            let y = (y0 + dy) as isize;
            // Each row after the first shares all but its last padded input row with the one before.
            let fresh = if dy == 0 { 0 } else { size - 1 };
            padded.rotate_left(if dy == 0 { 0 } else { 1 });
            for (i, p) in padded.iter_mut().enumerate().skip(fresh) {
                padded_row(img, width, clamp(y - r as isize + i as isize, height), r, p);
                let edge = p[p.len() - 1];
                p.resize(sort_span, edge);
            }
            for x in (0..sort_span).step_by(LANES) {
                for (reg, p) in col_regs.chunks_exact_mut(LANES).zip(&padded) {
                    reg.copy_from_slice(&p[x..x + LANES]);
                }
                run_network(&net.column_sort, &mut col_regs);
                for (s, &o) in sorted.iter_mut().zip(&net.column_sort.outputs) {
                    s[x..x + LANES].copy_from_slice(&col_regs[o as usize * LANES..][..LANES]);
                }
            }
            if size == 5 {
                // The written-out pair network, 16 pairs (2m, 2m + 1) at a time: pair m's window
                // columns are padded columns 2m..2m + 6, so with the sorted rows split into even
                // and odd columns every input is a contiguous load. Reads end within sort_span.
                for ((e, o), s) in even.iter_mut().zip(odd.iter_mut()).zip(&sorted) {
                    for ((e, o), two) in e.iter_mut().zip(o.iter_mut()).zip(s.chunks_exact(2)) {
                        (*e, *o) = (two[0], two[1]);
                    }
                }
                let mut c = [[0.0f32; 16]; 30];
                for m0 in (0..width.div_ceil(2)).step_by(16) {
                    for (j, column) in c.chunks_exact_mut(5).enumerate() {
                        let half = if j % 2 == 0 { &even } else { &odd };
                        for (v, s) in column.iter_mut().zip(half) {
                            v.copy_from_slice(&s[m0 + j / 2..m0 + j / 2 + 16]);
                        }
                    }
                    let (left, right) = median25::median25_pair(&c);
                    let pixels = row[2 * m0..].iter_mut().zip(left.iter().zip(&right).flat_map(|(a, b)| [*a, *b]));
                    pixels.for_each(|(o, v)| *o = v);
                }
                continue;
            }
            for x in (0..out_span).step_by(LANES) {
                let mut inputs = regs.chunks_exact_mut(LANES);
                for j in 0..size {
                    // `sorted` leads the zip, so its end does not take a block from `inputs`.
                    for (s, reg) in sorted.iter().zip(inputs.by_ref()) {
                        reg.copy_from_slice(&s[x + j..x + j + LANES]);
                    }
                }
                run_network(&net.median, &mut regs);
                let m = &regs[net.median.outputs[0] as usize * LANES..][..LANES];
                let n = LANES.min(width - x);
                row[x..x + n].copy_from_slice(&m[..n]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_networks_are_small() {
        // 18 + 124 steps for 5×5 (the column sort is shared by 5 windows); a full sort of 25 by
        // Batcher's network would take 2·191.
        let net = MedianNetwork::new(5);
        assert_eq!((net.column_sort.ops.len(), net.median.ops.len()), (18, 124));
        // Two adjacent windows share four columns: 161 steps for two medians.
        assert_eq!(MedianNetwork::adjacent_pair(5).ops.len(), 161);
    }
}
