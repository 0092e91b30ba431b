//! The random numbers behind the shuffle: the SplitMix64 stream of (seed, epoch) from
//! [`advent_rng`], its exactly uniform bounded draw, and Fisher–Yates. Everything here is a
//! pure function of its arguments, identical on every machine; it must not read a clock,
//! the environment or any global state.

use advent_rng::{mix64, SplitMix64, GOLDEN};

/// Separates this crate's streams from any other user of SplitMix64 with the same seed.
const DOMAIN: u64 = 0x6773_6d2d_7065_726d; // "gsm-perm"

/// The stream of epoch `epoch` under `seed`: its starting state is a hash of both.
pub(crate) fn for_epoch(seed: u64, epoch: u64) -> SplitMix64 {
    let h = mix64(seed ^ DOMAIN);
    SplitMix64::from_state(mix64(h ^ mix64(epoch.wrapping_add(GOLDEN))))
}
