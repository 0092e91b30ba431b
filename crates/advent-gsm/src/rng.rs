//! The random numbers behind the shuffle: a SplitMix64 stream whose starting state is a hash
//! of (seed, epoch), an exactly uniform integer in `0..n`, and Fisher–Yates. Everything here
//! is a pure function of its arguments, identical on every machine; it must not read a clock,
//! the environment or any global state.
//!
//! SplitMix64 is Steele, Lea and Flood's generator (OOPSLA 2014) with its published
//! constants; the bounded draw is Lemire's multiply-and-reject method (ACM TOMACS 2019),
//! which is exactly uniform (no modulo bias).

/// The SplitMix64 increment (the golden ratio in 64 bits).
const GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

/// Separates this crate's streams from any other user of SplitMix64 with the same seed.
const DOMAIN: u64 = 0x6773_6d2d_7065_726d; // "gsm-perm"

/// The SplitMix64 output function: a bijective mix of one 64-bit word.
#[inline]
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A sequential SplitMix64 generator.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// The generator with raw starting state `state`.
    pub(crate) fn from_state(state: u64) -> Self {
        SplitMix64 { state }
    }

    /// The stream of epoch `epoch` under `seed`: its starting state is a hash of both.
    pub(crate) fn for_epoch(seed: u64, epoch: u64) -> Self {
        let h = mix64(seed ^ DOMAIN);
        Self::from_state(mix64(h ^ mix64(epoch.wrapping_add(GAMMA))))
    }

    /// The next 64 random bits.
    #[inline]
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GAMMA);
        mix64(self.state)
    }

    /// An exactly uniform integer in `0..n`, `n ≥ 1`.
    #[inline]
    pub(crate) fn below(&mut self, n: u64) -> u64 {
        below_with(n, || self.next_u64())
    }
}

/// Lemire's bounded draw from a source of 64-bit words: the high word of `x · n`, rejecting
/// the `2^64 mod n` low values that would make some results one draw more likely.
#[inline]
pub(crate) fn below_with(n: u64, mut next: impl FnMut() -> u64) -> u64 {
    debug_assert!(n > 0);
    let mut m = next() as u128 * n as u128;
    if (m as u64) < n {
        let threshold = n.wrapping_neg() % n; // 2^64 mod n
        while (m as u64) < threshold {
            m = next() as u128 * n as u128;
        }
    }
    (m >> 64) as u64
}

/// Fisher–Yates: for `i` from the last position down to 1, swap `v[i]` with `v[j]`,
/// `j = draw(i + 1)` uniform in `0..=i`.
pub(crate) fn shuffle<T>(v: &mut [T], mut draw: impl FnMut(u64) -> u64) {
    for i in (1..v.len()).rev() {
        let j = draw(i as u64 + 1) as usize;
        v.swap(i, j);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix64_matches_the_reference_sequence() {
        // Vigna's splitmix64.c seeded with 0 (also the seeding of the xoshiro test vectors).
        let mut g = SplitMix64::from_state(0);
        let got: Vec<u64> = (0..3).map(|_| g.next_u64()).collect();
        assert_eq!(got, [0xe220_a839_7b1d_cdaf, 0x6e78_9e6a_a1b9_65f4, 0x06c4_5d18_8009_454f]);
    }

    fn check_below(n: u64, words: &[u64], expected: u64) {
        let mut it = words.iter().copied();
        assert_eq!(below_with(n, || it.next().unwrap()), expected, "n {n}, words {words:x?}");
        assert_eq!(it.next(), None, "n {n}: not every word was used");
    }

    #[test]
    fn bounded_draw_takes_the_high_word_and_rejects_the_biased_low_values() {
        // Hand computations of floor(x·n / 2^64) and of the low word x·n mod 2^64.
        check_below(1, &[u64::MAX], 0);
        check_below(2, &[1 << 63], 1); // 2^63·2 = 2^64: high 1, low 0 ≥ threshold 0
        check_below(3, &[1 << 63], 1); // 3·2^63 = 2^64 + 2^63: high 1
        check_below(3, &[u64::MAX], 2); // 3·(2^64−1) = 2·2^64 + (2^64−3): high 2
                                        // n = 3: threshold = 2^64 mod 3 = 1. x = 0 gives low word 0 < 1: rejected; the
                                        // next word 2^62 gives 3·2^62 < 2^64: high 0.
        check_below(3, &[0, 1 << 62], 0);
        // x = 0x5555_5555_5555_5556 (= (2^64+2)/3): 3x = 2^64 + 2, low 2 ≥ 1, high 1.
        check_below(3, &[0x5555_5555_5555_5556], 1);
    }

    fn check_shuffle(n: usize, draws: &[u64], expected: &[usize]) {
        let mut v: Vec<usize> = (0..n).collect();
        let mut it = draws.iter().copied();
        let mut bounds = Vec::new();
        shuffle(&mut v, |bound| {
            bounds.push(bound);
            it.next().unwrap()
        });
        assert_eq!(v, expected, "draws {draws:?}");
        let want_bounds: Vec<u64> = (2..=n as u64).rev().collect();
        assert_eq!(bounds, want_bounds);
    }

    #[test]
    fn fisher_yates_swaps_from_the_end() {
        // By hand: [0,1,2,3]; i=3,j=0 → [3,1,2,0]; i=2,j=2 → same; i=1,j=0 → [1,3,2,0].
        check_shuffle(4, &[0, 2, 0], &[1, 3, 2, 0]);
        // [0,1,2,3]; i=3,j=3; i=2,j=1 → [0,2,1,3]; i=1,j=1.
        check_shuffle(4, &[3, 1, 1], &[0, 2, 1, 3]);
        // [0,1,2]; i=2,j=1 → [0,2,1]; i=1,j=0 → [2,0,1].
        check_shuffle(3, &[1, 0], &[2, 0, 1]);
        check_shuffle(1, &[], &[0]);
        check_shuffle(0, &[], &[]);
    }
}
