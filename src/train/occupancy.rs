//! The occupancy bitfield: which cells of the box may hold matter, so ray marching skips the empty
//! sky at the cost of one bit test per sample (instant-ngp's 128³ bitfield, here at the field's own
//! resolution). It is rebuilt from the field every few steps, dilated by one cell so a surface moving
//! with the poses is not cut off, and kept all-occupied during warm-up. It never changes the value of
//! a render, only which samples are evaluated: a sample in an empty cell has α below the threshold.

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
        if n % 64 != 0 {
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
