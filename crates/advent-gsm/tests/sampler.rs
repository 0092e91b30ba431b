//! Tests of the samplers against their contract (SPEC.md §2): permutations are
//! permutations, a pure function of (seed, epoch), uniform; the sequential order never
//! straddles sequences; resuming gives exactly the suffix. Expected values are written by
//! hand or checked against properties, never taken from the sampler itself.

use std::collections::{BTreeMap, HashSet};

use advent_gsm::{GsmError, Order, Sampler, ShortBatch};

/// `n` segments of one sequence.
fn flat(n: usize) -> Vec<(usize, usize)> {
    (0..n).map(|t| (0, t)).collect()
}

/// Segments of sequences with the given lengths, sequence after sequence.
fn seqs(lengths: &[usize]) -> Vec<(usize, usize)> {
    lengths.iter().enumerate().flat_map(|(s, &n)| (0..n).map(move |t| (s, t))).collect()
}

fn shuffled(n: usize, b: usize, seed: u64) -> Sampler {
    Sampler::shuffled(flat(n), b, seed, ShortBatch::Keep).unwrap()
}

fn batches(s: &Sampler, epoch: u64) -> Vec<Vec<usize>> {
    s.epoch(epoch).iter().map(<[usize]>::to_vec).collect()
}

// ---------------------------------------------------------------- shuffled: structure

fn check_is_permutation(n: usize, b: usize, seed: u64, epoch: u64) {
    let s = shuffled(n, b, seed);
    let e = s.epoch(epoch);
    let mut seen = vec![0usize; n];
    for batch in &e {
        assert!(!batch.is_empty() && batch.len() <= b);
        for &i in batch {
            seen[i] += 1;
        }
    }
    assert!(seen.iter().all(|&c| c == 1), "n {n} b {b} seed {seed} epoch {epoch}: {seen:?}");
    assert_eq!(e.len(), n.div_ceil(b));
}

#[test]
fn every_segment_appears_exactly_once_per_epoch() {
    check_is_permutation(1, 1, 0, 0);
    check_is_permutation(1, 4, 0, 0);
    check_is_permutation(10, 3, 1, 0);
    check_is_permutation(10, 10, 1, 5);
    check_is_permutation(10, 11, 1, 5);
    check_is_permutation(97, 8, 42, 3);
    check_is_permutation(1000, 16, u64::MAX, u64::MAX);
}

fn check_batch_sizes(n: usize, b: usize, short: ShortBatch, expected: &[usize]) {
    let s = Sampler::shuffled(flat(n), b, 7, short).unwrap();
    let sizes: Vec<usize> = s.epoch(0).iter().map(<[usize]>::len).collect();
    assert_eq!(sizes, expected, "n {n} b {b} {short:?}");
    assert_eq!(s.batches_in_epoch(), expected.len());
    assert_eq!(s.segments_in_epoch(), expected.iter().sum::<usize>());
}

#[test]
fn shuffled_batches_are_full_but_the_last() {
    check_batch_sizes(10, 3, ShortBatch::Keep, &[3, 3, 3, 1]);
    check_batch_sizes(10, 3, ShortBatch::Drop, &[3, 3, 3]);
    check_batch_sizes(9, 3, ShortBatch::Keep, &[3, 3, 3]);
    check_batch_sizes(9, 3, ShortBatch::Drop, &[3, 3, 3]);
    check_batch_sizes(2, 5, ShortBatch::Keep, &[2]);
    check_batch_sizes(5, 1, ShortBatch::Drop, &[1, 1, 1, 1, 1]);
}

#[test]
fn same_seed_and_epoch_give_the_same_order() {
    for (seed, epoch) in [(0, 0), (1, 7), (123_456_789, 3), (u64::MAX, 0)] {
        let a = shuffled(200, 8, seed);
        let b = shuffled(200, 8, seed);
        // Out of order, repeated, and from a second sampler: always the same.
        let later = batches(&a, epoch + 1);
        assert_eq!(batches(&a, epoch), batches(&b, epoch));
        assert_eq!(batches(&a, epoch), batches(&a, epoch));
        assert_eq!(later, batches(&b, epoch + 1));
    }
}

#[test]
fn different_epochs_and_seeds_give_different_orders() {
    // 20! ≈ 2.4e18 orders: a repeat among 50 draws has probability ~5e-16.
    let s = shuffled(20, 4, 9);
    let by_epoch: HashSet<Vec<usize>> = (0..50).map(|e| s.epoch(e).order().to_vec()).collect();
    assert_eq!(by_epoch.len(), 50);
    let by_seed: HashSet<Vec<usize>> = (0..50).map(|seed| shuffled(20, 4, seed).epoch(3).order().to_vec()).collect();
    assert_eq!(by_seed.len(), 50);
    // Neither is the identity (probability 1/20! each).
    assert!(!by_epoch.contains(&(0..20).collect::<Vec<_>>()));
}

#[test]
fn shuffled_batches_mix_sequences() {
    // 4 sequences of 25 segments, batches of 10: with a sequential order every batch has one
    // sequence; shuffled, a batch of one sequence has probability < 4·(25/100)^10 ≈ 4e-6.
    let s = Sampler::shuffled(seqs(&[25; 4]), 10, 5, ShortBatch::Keep).unwrap();
    let pairs = seqs(&[25; 4]);
    for e in 0..5 {
        for batch in &s.epoch(e) {
            let kinds: HashSet<usize> = batch.iter().map(|&i| pairs[i].0).collect();
            assert!(kinds.len() > 1, "epoch {e}: {batch:?}");
        }
    }
}

// ---------------------------------------------------------------- shuffled: uniformity

/// Over `epochs` epochs, how often segment `i` lands at position `p` is Binomial(epochs,
/// 1/n): every count must lie within 5 binomial standard deviations of epochs/n, and
/// Pearson's statistic over the n×n table (≈ χ² with (n−1)² degrees of freedom) within 5
/// of its standard deviations √(2(n−1)²) of its mean (n−1)².
fn check_positions_uniform(n: usize, epochs: u64, seed: u64) {
    let s = shuffled(n, 3, seed);
    let mut counts = vec![vec![0u64; n]; n];
    for e in 0..epochs {
        for (pos, &i) in s.epoch(e).order().iter().enumerate() {
            counts[i][pos] += 1;
        }
    }
    let p = 1.0 / n as f64;
    let mean = epochs as f64 * p;
    let sd = (epochs as f64 * p * (1.0 - p)).sqrt();
    let mut chi2 = 0.0;
    for (i, row) in counts.iter().enumerate() {
        for (pos, &c) in row.iter().enumerate() {
            assert!((c as f64 - mean).abs() < 5.0 * sd, "segment {i} at {pos}: {c} vs {mean} ± {sd}");
            chi2 += (c as f64 - mean).powi(2) / mean;
        }
    }
    let df = ((n - 1) * (n - 1)) as f64;
    assert!((chi2 - df).abs() < 5.0 * (2.0 * df).sqrt(), "n {n}: chi2 {chi2} vs df {df}");
}

#[test]
fn every_segment_lands_in_every_position_equally_often() {
    check_positions_uniform(2, 4000, 1);
    check_positions_uniform(3, 6000, 2);
    check_positions_uniform(8, 16_000, 3);
    check_positions_uniform(17, 17_000, 4);
}

/// All n! orders equally likely: Pearson's statistic over the n! cells against χ² with
/// n!−1 degrees of freedom (mean n!−1, sd √(2(n!−1))), each cell within 5 binomial sd.
fn check_orders_uniform(n: usize, epochs: u64, seed: u64) {
    let s = shuffled(n, 1, seed);
    let mut counts: BTreeMap<Vec<usize>, u64> = BTreeMap::new();
    for e in 0..epochs {
        *counts.entry(s.epoch(e).order().to_vec()).or_default() += 1;
    }
    let cells: usize = (1..=n).product();
    assert_eq!(counts.len(), cells, "n {n}: not every order occurred");
    let p = 1.0 / cells as f64;
    let mean = epochs as f64 * p;
    let sd = (epochs as f64 * p * (1.0 - p)).sqrt();
    let mut chi2 = 0.0;
    for (order, &c) in &counts {
        assert!((c as f64 - mean).abs() < 5.0 * sd, "{order:?}: {c} vs {mean} ± {sd}");
        chi2 += (c as f64 - mean).powi(2) / mean;
    }
    let df = (cells - 1) as f64;
    assert!((chi2 - df).abs() < 5.0 * (2.0 * df).sqrt(), "n {n}: chi2 {chi2} vs df {df}");
}

#[test]
fn every_order_is_equally_likely() {
    check_orders_uniform(3, 6000, 11);
    check_orders_uniform(4, 24_000, 12);
    check_orders_uniform(5, 60_000, 13);
}

// ---------------------------------------------------------------- sequential

fn check_sequential(segments: &[(usize, usize)], b: usize, short: ShortBatch, expected: &[&[usize]]) {
    let s = Sampler::sequential(segments.iter().copied(), b, short).unwrap();
    let got = batches(&s, 0);
    assert_eq!(got, expected, "b {b} {short:?}");
    assert_eq!(s.batches_in_epoch(), expected.len());
    // The same in every epoch.
    assert_eq!(batches(&s, 17), got);
}

#[test]
fn sequential_batches_follow_time_and_never_straddle_sequences() {
    // Lengths 5, 3, 7 (indices 0–4, 5–7, 8–14), B = 2: tails of 1, 1, 1.
    let s = seqs(&[5, 3, 7]);
    check_sequential(
        &s,
        2,
        ShortBatch::Keep,
        &[&[0, 1], &[2, 3], &[4], &[5, 6], &[7], &[8, 9], &[10, 11], &[12, 13], &[14]],
    );
    check_sequential(&s, 2, ShortBatch::Drop, &[&[0, 1], &[2, 3], &[5, 6], &[8, 9], &[10, 11], &[12, 13]]);
    check_sequential(&s, 3, ShortBatch::Keep, &[&[0, 1, 2], &[3, 4], &[5, 6, 7], &[8, 9, 10], &[11, 12, 13], &[14]]);
    check_sequential(&s, 3, ShortBatch::Drop, &[&[0, 1, 2], &[5, 6, 7], &[8, 9, 10], &[11, 12, 13]]);
    check_sequential(&s, 8, ShortBatch::Keep, &[&[0, 1, 2, 3, 4], &[5, 6, 7], &[8, 9, 10, 11, 12, 13, 14]]);
    check_sequential(
        &s,
        1,
        ShortBatch::Keep,
        &[&[0], &[1], &[2], &[3], &[4], &[5], &[6], &[7], &[8], &[9], &[10], &[11], &[12], &[13], &[14]],
    );
}

#[test]
fn sequential_order_ignores_the_input_order() {
    // Input: index 0 (2,5), 1 (0,7), 2 (2,1), 3 (0,3), 4 (1,4), 5 (0,5), 6 (2,3).
    // By (sequence, t): seq 0: t 3,5,7 = indices 3,5,1; seq 1: t 4 = 4; seq 2: t 1,3,5 = 2,6,0.
    let s = [(2, 5), (0, 7), (2, 1), (0, 3), (1, 4), (0, 5), (2, 3)];
    check_sequential(&s, 2, ShortBatch::Keep, &[&[3, 5], &[1], &[4], &[2, 6], &[0]]);
    check_sequential(&s, 2, ShortBatch::Drop, &[&[3, 5], &[2, 6]]);
    // Sequence indices need not be contiguous, nor t start at 0.
    let gaps = [(9, 100), (4, 2), (9, 101), (4, 1)];
    check_sequential(&gaps, 4, ShortBatch::Keep, &[&[3, 1], &[0, 2]]);
}

/// Properties on a larger, irregular set: each batch is one sequence, in increasing t,
/// consecutive within it; all segments once; short batches only at the end of a sequence.
fn check_sequential_properties(lengths: &[usize], b: usize) {
    let pairs = seqs(lengths);
    let s = Sampler::sequential(pairs.iter().copied(), b, ShortBatch::Keep).unwrap();
    let all = batches(&s, 0);
    let flat: Vec<usize> = all.iter().flatten().copied().collect();
    assert_eq!(flat, (0..pairs.len()).collect::<Vec<_>>(), "lengths {lengths:?} b {b}");
    for batch in &all {
        let seq = pairs[batch[0]].0;
        assert!(batch.iter().all(|&i| pairs[i].0 == seq), "{batch:?} straddles");
        let last_t = pairs[*batch.last().unwrap()].1;
        assert!(batch.len() == b || last_t + 1 == lengths[seq], "short batch {batch:?} not at a sequence's end");
    }
    let expected: usize = lengths.iter().map(|n| n.div_ceil(b)).sum();
    assert_eq!(s.batches_in_epoch(), expected);
}

#[test]
fn sequential_properties_hold_on_irregular_sets() {
    check_sequential_properties(&[1], 1);
    check_sequential_properties(&[1, 1, 1], 4);
    check_sequential_properties(&[13, 1, 8, 24, 2, 9], 4);
    check_sequential_properties(&[100, 37, 64], 8);
}

// ---------------------------------------------------------------- resume

fn check_resume(s: &Sampler, epoch: u64) {
    let full = batches(s, epoch);
    assert_eq!(full.len(), s.batches_in_epoch());
    for j in 0..=full.len() {
        assert_eq!(s.remaining(epoch, j).unwrap(), full[j..].to_vec(), "epoch {epoch} from {j}");
        let e = s.epoch(epoch);
        let it: Vec<Vec<usize>> = e.iter_from(j).unwrap().map(<[usize]>::to_vec).collect();
        assert_eq!(it, full[j..].to_vec());
        assert_eq!(e.batch(j).map(<[usize]>::to_vec), full.get(j).cloned());
    }
    let n = full.len();
    assert_eq!(s.remaining(epoch, n + 1), Err(GsmError::BatchOutOfRange { batch: n + 1, batches: n }));
}

#[test]
fn resuming_at_batch_j_gives_exactly_the_rest_of_the_epoch() {
    check_resume(&shuffled(23, 4, 1), 0);
    check_resume(&shuffled(23, 4, 1), 9);
    check_resume(&Sampler::shuffled(flat(23), 4, 1, ShortBatch::Drop).unwrap(), 2);
    check_resume(&Sampler::sequential(seqs(&[5, 3, 7]), 2, ShortBatch::Keep).unwrap(), 4);
    check_resume(&Sampler::sequential(seqs(&[5, 3, 7]), 2, ShortBatch::Drop).unwrap(), 0);
}

#[test]
fn a_resumed_run_sees_what_an_uninterrupted_run_sees() {
    // Uninterrupted: epochs 0..3 in full. Interrupted after batch 2 of epoch 1 by a fresh
    // process: a new sampler, epoch 1 from batch 2, then epoch 2.
    let run = |s: &Sampler| -> Vec<Vec<usize>> { (0..3).flat_map(|e| batches(s, e)).collect() };
    let whole = run(&shuffled(30, 4, 77));
    let first = shuffled(30, 4, 77);
    let mut seen: Vec<Vec<usize>> = batches(&first, 0);
    seen.extend(batches(&first, 1).into_iter().take(2));
    let second = shuffled(30, 4, 77);
    seen.extend(second.remaining(1, 2).unwrap());
    seen.extend(batches(&second, 2));
    assert_eq!(seen, whole);
}

// ---------------------------------------------------------------- errors

fn check_error(segments: &[(usize, usize)], b: usize, order: Order, short: ShortBatch, expected: GsmError, text: &str) {
    let err = Sampler::new(segments.iter().copied(), b, order, short).unwrap_err();
    assert_eq!(err, expected);
    assert_eq!(err.to_string(), text);
}

#[test]
fn bad_inputs_are_named_errors() {
    let on = Order::Shuffled { seed: 0 };
    let keep = ShortBatch::Keep;
    check_error(&[(0, 0)], 0, on, keep, GsmError::ZeroBatchSize, "the batch size must be at least 1, got 0");
    check_error(&[], 2, Order::Sequential, keep, GsmError::NoSegments, "the training set has no segments");
    check_error(
        &[(0, 1), (3, 4), (0, 2), (3, 4)],
        2,
        on,
        keep,
        GsmError::DuplicateSegment { seq: 3, t: 4, first: 1, second: 3 },
        "segment (sequence 3, t 4) appears twice: at indices 1 and 3",
    );
    check_error(
        &[(0, 0), (0, 1), (0, 2)],
        4,
        on,
        ShortBatch::Drop,
        GsmError::NoFullBatch { segments: 3, batch_size: 4 },
        "no full batch of 4 can be formed from 3 segments when short batches are dropped",
    );
    check_error(
        &[(0, 0), (1, 0), (1, 1)],
        3,
        Order::Sequential,
        ShortBatch::Drop,
        GsmError::NoFullBatch { segments: 3, batch_size: 3 },
        "no full batch of 3 can be formed from 3 segments when short batches are dropped",
    );
}
