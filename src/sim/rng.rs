//! The simulator's own random numbers: xoshiro256++ seeded through splitmix64, with uniform,
//! normal and Poisson samplers.
//!
//! Written here rather than taken from `rand` so a seed gives the same frames forever: a crate
//! upgrade that changes a stream or a sampler would silently change every benchmark's input.
//! Streams are derived from a seed and a path of ids (`Rng::stream(seed, &[tag, frame, row])`),
//! so frames and rows can be generated in any order, in parallel, with identical results. This
//! module knows nothing about images; it does not aim to be a general-purpose RNG library.

/// One step of splitmix64 (Steele, Lea & Flood 2014; Vigna's reference code), used for seeding.
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// xoshiro256++ 1.0 (Blackman & Vigna 2019) with cached Box–Muller normals.
#[derive(Clone, Debug)]
pub struct Rng {
    s: [u64; 4],
    spare_normal: Option<f64>,
}

/// Stream tags, so that no two uses of one seed ever share a stream.
pub mod tag {
    pub const SHOT_NOISE: u64 = 1;
    pub const COSMIC_RAYS: u64 = 2;
    pub const HOT_PIXELS: u64 = 3;
    pub const DRIFT: u64 = 4;
    pub const SEEING: u64 = 5;
}

impl Rng {
    /// A generator with the given raw state (must not be all zero); for reference vectors.
    pub fn from_state(s: [u64; 4]) -> Rng {
        debug_assert!(s.iter().any(|&w| w != 0), "xoshiro256++ state must not be all zero");
        Rng { s, spare_normal: None }
    }

    /// Seeds the 256-bit state with four splitmix64 outputs, as the xoshiro authors recommend.
    pub fn seed_from_u64(seed: u64) -> Rng {
        let mut sm = seed;
        let s = [splitmix64(&mut sm), splitmix64(&mut sm), splitmix64(&mut sm), splitmix64(&mut sm)];
        // splitmix64 is a bijection of its counter, so four consecutive outputs are never all zero.
        Rng { s, spare_normal: None }
    }

    /// An independent stream for `seed` and a path of ids: each id is folded into the seed through
    /// splitmix64, so `(seed, [a, b])` and `(seed, [b, a])` differ.
    pub fn stream(seed: u64, ids: &[u64]) -> Rng {
        let mut h = seed;
        let mut mixed = splitmix64(&mut h);
        for &id in ids {
            let mut st = mixed ^ id.wrapping_mul(0xD1B5_4A32_D192_ED03);
            mixed = splitmix64(&mut st);
        }
        Rng::seed_from_u64(mixed)
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform on the open interval (0, 1): the top 53 bits, offset by half a step, so `ln` of it
    /// is always finite.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform on (lo, hi).
    #[inline]
    pub fn uniform_in(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in `0..n` (n > 0), by Lemire's multiply-shift; the bias is below 2^-32 for
    /// the n used here (image sizes), which no statistic of the simulator can see.
    #[inline]
    pub fn below(&mut self, n: u64) -> u64 {
        ((self.next_u64() as u128 * n as u128) >> 64) as u64
    }

    /// Standard normal by Box–Muller; the second value of each pair is kept for the next call.
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let r = (-2.0 * self.uniform().ln()).sqrt();
        let theta = std::f64::consts::TAU * self.uniform();
        self.spare_normal = Some(r * theta.sin());
        r * theta.cos()
    }

    /// Poisson variate with mean `lambda` (non-positive or non-finite means give 0).
    ///
    /// Knuth's multiplication method below λ = 10 (exact; at most ~λ+1 uniforms), Hörmann's PTRS
    /// transformed rejection with squeeze (1993, the algorithm numpy uses) from λ = 10 up, which is
    /// exact too and needs ~1.2 uniform pairs per variate whatever λ is.
    pub fn poisson(&mut self, lambda: f64) -> u64 {
        if !(lambda.is_finite() && lambda > 0.0) {
            return 0;
        }
        if lambda < 10.0 {
            let limit = (-lambda).exp();
            let mut k = 0u64;
            let mut prod = self.uniform();
            while prod > limit {
                k += 1;
                prod *= self.uniform();
            }
            return k;
        }
        self.poisson_ptrs(lambda)
    }

    fn poisson_ptrs(&mut self, lam: f64) -> u64 {
        let slam = lam.sqrt();
        let loglam = lam.ln();
        let b = 0.931 + 2.53 * slam;
        let a = -0.059 + 0.02483 * b;
        let inv_alpha = 1.1239 + 1.1328 / (b - 3.4);
        let v_r = 0.9277 - 3.6224 / (b - 2.0);
        loop {
            let u = self.uniform() - 0.5;
            let v = self.uniform();
            let us = 0.5 - u.abs();
            let k = ((2.0 * a / us + b) * u + lam + 0.43).floor();
            if us >= 0.07 && v <= v_r {
                return k as u64;
            }
            if k < 0.0 || (us < 0.013 && v > us) {
                continue;
            }
            let lhs = v.ln() + inv_alpha.ln() - (a / (us * us) + b).ln();
            let rhs = -lam + k * loglam - ln_factorial(k as u64);
            if lhs <= rhs {
                return k as u64;
            }
        }
    }
}

/// ln(k!) : a table below 10, Stirling's series with four correction terms above (error < 1e-12).
pub fn ln_factorial(k: u64) -> f64 {
    const TABLE: [f64; 10] = [
        0.0,
        0.0,
        std::f64::consts::LN_2,
        1.791_759_469_228_055,
        3.178_053_830_347_146,
        4.787_491_742_782_046,
        6.579_251_212_010_101,
        8.525_161_361_065_415,
        10.604_602_902_745_25,
        12.801_827_480_081_469,
    ];
    if k < 10 {
        return TABLE[k as usize];
    }
    let n = k as f64 + 1.0; // ln Γ(n)
    let inv = 1.0 / n;
    let inv2 = inv * inv;
    (n - 0.5) * n.ln() - n
        + 0.5 * (std::f64::consts::TAU).ln()
        + inv * (1.0 / 12.0 - inv2 * (1.0 / 360.0 - inv2 * (1.0 / 1260.0 - inv2 / 1680.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix64_matches_reference_vectors() {
        // Vigna's reference splitmix64.c from state 0, and from 1234567.
        let mut s = 0u64;
        assert_eq!(splitmix64(&mut s), 0xE220_A839_7B1D_CDAF);
        assert_eq!(splitmix64(&mut s), 0x6E78_9E6A_A1B9_65F4);
        assert_eq!(splitmix64(&mut s), 0x06C4_5D18_8009_454F);
        let mut s = 1_234_567u64;
        assert_eq!(splitmix64(&mut s), 6_457_827_717_110_365_317);
        assert_eq!(splitmix64(&mut s), 3_203_168_211_198_807_973);
        assert_eq!(splitmix64(&mut s), 9_817_491_932_198_370_423);
    }

    #[test]
    fn xoshiro256pp_matches_reference_vectors() {
        // Reference xoshiro256plusplus.c from state {0, 0, 0, 1}.
        let mut r = Rng::from_state([0, 0, 0, 1]);
        let want: [u64; 10] = [
            0x0000_0000_0080_0000,
            0x0000_0000_0080_0011,
            0x0002_2000_0080_0011,
            0x0002_2000_4400_0020,
            0x0002_2000_4480_08A1,
            0x0110_2100_8022_08A0,
            0x0114_0022_8420_0880,
            0x0402_8966_44A6_4095,
            0x8A14_A0A2_44AC_C891,
            0x8C88_BA46_80B2_0495,
        ];
        for w in want {
            assert_eq!(r.next_u64(), w);
        }
    }

    #[test]
    fn streams_are_distinct_and_reproducible() {
        let a: Vec<u64> = (0..4).map(|_| Rng::stream(7, &[1, 2]).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        let b = Rng::stream(7, &[2, 1]).next_u64();
        let c = Rng::stream(8, &[1, 2]).next_u64();
        assert_ne!(a[0], b);
        assert_ne!(a[0], c);
    }

    fn mean_var(xs: &[f64]) -> (f64, f64) {
        let n = xs.len() as f64;
        let m = xs.iter().sum::<f64>() / n;
        let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
        (m, v)
    }

    #[test]
    fn uniform_and_normal_moments() {
        let mut r = Rng::seed_from_u64(42);
        let n = 400_000;
        let u: Vec<f64> = (0..n).map(|_| r.uniform()).collect();
        assert!(u.iter().all(|&x| x > 0.0 && x < 1.0));
        let (m, v) = mean_var(&u);
        // Standard errors: mean 4.6e-4, variance 1.1e-4.
        assert!((m - 0.5).abs() < 2.5e-3, "uniform mean {m}");
        assert!((v - 1.0 / 12.0).abs() < 6e-4, "uniform variance {v}");
        let z: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let (m, v) = mean_var(&z);
        let skew = z.iter().map(|x| (x - m).powi(3)).sum::<f64>() / n as f64;
        let kurt = z.iter().map(|x| (x - m).powi(4)).sum::<f64>() / n as f64;
        assert!(m.abs() < 8e-3, "normal mean {m}");
        assert!((v - 1.0).abs() < 1.2e-2, "normal variance {v}");
        assert!(skew.abs() < 2e-2, "normal skewness {skew}");
        assert!((kurt - 3.0).abs() < 6e-2, "normal kurtosis {kurt}");
    }

    #[test]
    fn poisson_moments_on_both_branches() {
        let mut r = Rng::seed_from_u64(2026);
        let n = 200_000;
        for &lam in &[0.3, 3.0, 9.9, 10.0, 31.0, 250.0, 20_000.0] {
            let xs: Vec<f64> = (0..n).map(|_| r.poisson(lam) as f64).collect();
            let (m, v) = mean_var(&xs);
            // Five standard errors of the mean (sqrt(λ/n)) and of the variance (≈ λ·sqrt(2/n)
            // plus the excess-kurtosis term 1/λ).
            let se_m = (lam / n as f64).sqrt();
            let se_v = lam * ((2.0 + 1.0 / lam) / n as f64).sqrt();
            assert!((m - lam).abs() < 5.0 * se_m, "λ={lam}: mean {m}");
            assert!((v - lam).abs() < 5.0 * se_v, "λ={lam}: variance {v}");
        }
        assert_eq!(r.poisson(0.0), 0);
        assert_eq!(r.poisson(f64::NAN), 0);
    }

    #[test]
    fn poisson_pmf_at_the_branch_switch() {
        // P(k) for λ = 12 against the closed form e^-λ λ^k / k!, summed over 300k draws.
        let mut r = Rng::seed_from_u64(5);
        let lam = 12.0f64;
        let n = 300_000;
        let mut hist = [0u32; 40];
        for _ in 0..n {
            let k = r.poisson(lam) as usize;
            if k < hist.len() {
                hist[k] += 1;
            }
        }
        for k in 4..24u64 {
            let p = (-lam + k as f64 * lam.ln() - ln_factorial(k)).exp();
            let got = hist[k as usize] as f64 / n as f64;
            let se = (p * (1.0 - p) / n as f64).sqrt();
            assert!((got - p).abs() < 5.0 * se, "k={k}: {got} vs {p}");
        }
    }

    #[test]
    fn ln_factorial_matches_products() {
        let mut acc = 0.0f64;
        for k in 1..=60u64 {
            acc += (k as f64).ln();
            assert!((ln_factorial(k) - acc).abs() < 1e-10 * acc.max(1.0), "k={k}");
        }
    }
}
