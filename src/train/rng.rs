//! A small counter-based random generator (SplitMix64) so every random choice in training is a pure
//! function of (seed, step, stream): runs are reproducible and a resumed run draws exactly what the
//! uninterrupted run would have drawn, with no generator state to checkpoint.

/// SplitMix64 (Steele, Lea, Flood 2014): fast, statistically sound for sampling pixels and jitter.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    /// A generator for one (seed, step, stream) triple.
    pub fn for_step(seed: u64, step: u64, stream: u64) -> Rng {
        Rng(mix(seed ^ mix(step.wrapping_add(0x9E37_79B9_7F4A_7C15) ^ mix(stream))))
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.0)
    }

    /// Uniform in [0, 1).
    #[inline]
    pub fn next_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// Uniform integer in [0, n) (n > 0), by multiply-shift (bias below 2⁻³² for our sizes).
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }
}

/// The SplitMix64 finaliser, also used as a stateless hash.
#[inline]
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
