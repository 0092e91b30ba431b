//! Deterministic random numbers for the weather world and augmentation: SplitMix64 as a
//! sequential generator and as a counter-based hash, so that every draw is a pure function
//! of (seed, what, where) and output is byte-identical on any machine and thread count.
//!
//! Why not the `rand` crate: its value stability across versions and platforms is not a
//! promise we can build byte-identical data sets on, and a counter-based hash is what
//! parallel per-pixel noise needs anyway. SplitMix64 is Steele, Lea and Flood's generator
//! (OOPSLA 2014); its constants are the published ones.

/// Mixes one 64-bit word (the SplitMix64 finaliser).
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The golden-ratio increment of SplitMix64's state.
pub const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// The output of a SplitMix64 generator whose state is `x`: the finaliser applied to
/// `x + GOLDEN`. `splitmix64(0)` is `0xE220A8397B1DCDAF`, the reference generator's first
/// output for seed 0.
#[inline]
pub fn splitmix64(x: u64) -> u64 {
    mix64(x.wrapping_add(GOLDEN))
}

/// Hashes a few words into one: a counter-based random value for (seed, a, b, ...).
#[inline]
pub fn hash(words: &[u64]) -> u64 {
    let mut h = 0x9e37_79b9_7f4a_7c15u64;
    for &w in words {
        h = mix64(h ^ w.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(0x632b_e59b_d9b4_e019));
    }
    h
}

/// A uniform float in [0, 1) from a hash value (53 bits).
#[inline]
pub fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A sequential SplitMix64 generator.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator for a stream identified by `words` (seed, purpose, index, ...).
    pub fn new(words: &[u64]) -> Self {
        SplitMix64 { state: hash(words) }
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let out = splitmix64(self.state);
        self.state = self.state.wrapping_add(GOLDEN);
        out
    }

    /// Uniform in [0, 1).
    #[inline]
    pub fn f64(&mut self) -> f64 {
        unit(self.next_u64())
    }

    /// Uniform in [lo, hi).
    #[inline]
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }

    /// Uniform integer in 0..n (n > 0).
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }

    /// True with probability p.
    #[inline]
    pub fn chance(&mut self, p: f64) -> bool {
        self.f64() < p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix64_matches_the_reference_sequence() {
        // Reference values of SplitMix64 seeded with 0 (Vigna's splitmix64.c; also the
        // first outputs listed for seed 0 in the xoshiro test vectors).
        let mut g = SplitMix64 { state: 0 };
        assert_eq!(g.next_u64(), 0xe220_a839_7b1d_cdaf);
        assert_eq!(g.next_u64(), 0x6e78_9e6a_a1b9_65f4);
        assert_eq!(g.next_u64(), 0x06c4_5d18_8009_454f);
    }

    #[test]
    fn draws_are_in_range_and_roughly_uniform() {
        let mut g = SplitMix64::new(&[7]);
        let n = 20_000;
        let mut counts = [0usize; 4];
        for _ in 0..n {
            let x = g.f64();
            assert!((0.0..1.0).contains(&x));
            counts[g.below(4)] += 1;
        }
        for c in counts {
            assert!((c as f64 - n as f64 / 4.0).abs() < 0.05 * n as f64, "{counts:?}");
        }
    }
}
