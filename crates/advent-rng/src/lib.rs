//! The workspace's one seeded generator: SplitMix64 (Steele, Lea and Flood, OOPSLA 2014,
//! with the constants of `java.util.SplittableRandom` and Vigna's `splitmix64.c`), as a
//! sequential stream ([`SplitMix64`]) and as a counter-based hash ([`hash`],
//! [`splitmix64`]), so that every draw of the weather world, the augmentation, the
//! initial weights, dropout, the GSM shuffle and the InfoNCE anchors is a pure function of
//! (seed, what, where), the same on every machine and thread count.
//!
//! No dependencies, so the crates that must stay light (advent-gsm, advent-unfold) can use
//! it. Why not `rand`: its value stability across versions and platforms is not a promise
//! byte-identical data sets can be built on, and a counter-based hash is what parallel
//! per-pixel noise needs anyway.

/// The golden-ratio increment of SplitMix64's state (`0x9E3779B97F4A7C15`).
pub const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// SplitMix64's output function (its finaliser): a bijective mix of one 64-bit word.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The output of a SplitMix64 generator whose state is `x`: the finaliser applied to
/// `x + GOLDEN` (the counter-based form: the `i`-th output of a stream started at `s` is
/// `splitmix64(s + i·GOLDEN)`). `splitmix64(0)` is `0xE220A8397B1DCDAF`.
#[inline]
pub fn splitmix64(x: u64) -> u64 {
    mix64(x.wrapping_add(GOLDEN))
}

/// Hashes a few words into one: a counter-based random value for (seed, a, b, ...).
#[inline]
pub fn hash(words: &[u64]) -> u64 {
    let mut h = GOLDEN;
    for &w in words {
        h = mix64(h ^ w.wrapping_mul(GOLDEN).wrapping_add(0x632b_e59b_d9b4_e019));
    }
    h
}

/// A uniform float in [0, 1) from 64 random bits (their top 53).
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
    /// A generator for the stream identified by `words` (seed, purpose, index, ...): its
    /// starting state is [`hash`]`(words)`.
    pub fn new(words: &[u64]) -> Self {
        SplitMix64 { state: hash(words) }
    }

    /// The generator with the raw starting state `state` (the reference generator seeded
    /// with `state`).
    pub fn from_state(state: u64) -> Self {
        SplitMix64 { state }
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        mix64(self.state)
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

    /// A fast integer in `0..n` (`n > 0`) from one draw: the high 32 bits scaled to `n`,
    /// uniform up to a bias below `n / 2³²` (the weather world's scene choices). Use
    /// [`SplitMix64::below_exact`] where the bias matters.
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }

    /// An exactly uniform integer in `0..n` (`n ≥ 1`): Lemire's multiply-and-reject method
    /// ([`bounded`]).
    #[inline]
    pub fn below_exact(&mut self, n: u64) -> u64 {
        bounded(n, || self.next_u64())
    }

    /// True with probability `p`.
    #[inline]
    pub fn chance(&mut self, p: f64) -> bool {
        self.f64() < p
    }
}

/// Lemire's bounded draw (ACM TOMACS 2019) from a source of 64-bit words: the high word of
/// `x · n`, rejecting the `2⁶⁴ mod n` low values that would make some results one draw more
/// likely, so the result is exactly uniform in `0..n` (`n ≥ 1`).
#[inline]
pub fn bounded(n: u64, mut next: impl FnMut() -> u64) -> u64 {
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
pub fn shuffle<T>(v: &mut [T], mut draw: impl FnMut(u64) -> u64) {
    for i in (1..v.len()).rev() {
        let j = draw(i as u64 + 1) as usize;
        v.swap(i, j);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stream_matches_published_splitmix64_outputs() {
        // Seed 0: Vigna's splitmix64.c (also the seeding of the xoshiro test vectors).
        let mut g = SplitMix64::from_state(0);
        let got: Vec<u64> = (0..3).map(|_| g.next_u64()).collect();
        assert_eq!(got, [0xe220_a839_7b1d_cdaf, 0x6e78_9e6a_a1b9_65f4, 0x06c4_5d18_8009_454f]);
        // Seed 1234567: the five outputs Rosetta Code's "Pseudo-random numbers/Splitmix64"
        // task lists (also checked against a Python transcription of the reference).
        let mut g = SplitMix64::from_state(1_234_567);
        let got: Vec<u64> = (0..5).map(|_| g.next_u64()).collect();
        assert_eq!(
            got,
            [6457827717110365317, 3203168211198807973, 9817491932198370423, 4593380528125082431, 16408922859458223821]
        );
    }

    #[test]
    fn the_counter_form_is_the_stream() {
        let mut g = SplitMix64::from_state(42);
        for i in 0..10u64 {
            assert_eq!(g.next_u64(), splitmix64(42u64.wrapping_add(i.wrapping_mul(GOLDEN))));
        }
        assert_eq!(splitmix64(0), 0xe220_a839_7b1d_cdaf);
    }

    #[test]
    fn draws_are_in_range_and_roughly_uniform() {
        let mut g = SplitMix64::new(&[7]);
        let n = 20_000;
        let (mut fast, mut exact) = ([0usize; 4], [0usize; 3]);
        for _ in 0..n {
            let x = g.f64();
            assert!((0.0..1.0).contains(&x));
            fast[g.below(4)] += 1;
            exact[g.below_exact(3) as usize] += 1;
        }
        for c in fast {
            assert!((c as f64 - n as f64 / 4.0).abs() < 0.05 * n as f64, "{fast:?}");
        }
        for c in exact {
            assert!((c as f64 - n as f64 / 3.0).abs() < 0.05 * n as f64, "{exact:?}");
        }
    }

    fn check_bounded(n: u64, words: &[u64], expected: u64) {
        let mut it = words.iter().copied();
        assert_eq!(bounded(n, || it.next().unwrap()), expected, "n {n}, words {words:x?}");
        assert_eq!(it.next(), None, "n {n}: not every word was used");
    }

    #[test]
    fn bounded_draw_takes_the_high_word_and_rejects_the_biased_low_values() {
        // Hand computations of floor(x·n / 2^64) and of the low word x·n mod 2^64.
        check_bounded(1, &[u64::MAX], 0);
        check_bounded(2, &[1 << 63], 1); // 2^63·2 = 2^64: high 1, low 0 ≥ threshold 0
        check_bounded(3, &[1 << 63], 1); // 3·2^63 = 2^64 + 2^63: high 1
        check_bounded(3, &[u64::MAX], 2); // 3·(2^64−1) = 2·2^64 + (2^64−3): high 2
                                          // n = 3: threshold = 2^64 mod 3 = 1. x = 0 gives low word 0 < 1: rejected; the next
                                          // word 2^62 gives 3·2^62 < 2^64: high 0.
        check_bounded(3, &[0, 1 << 62], 0);
        // x = 0x5555_5555_5555_5556 (= (2^64+2)/3): 3x = 2^64 + 2, low 2 ≥ 1, high 1.
        check_bounded(3, &[0x5555_5555_5555_5556], 1);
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
