//! Fuzzing on the stable toolchain: a seeded mutation harness ([`fuzz`]) over a corpus of
//! real files made by the project's own writers, and one [`Target`] for every parser that
//! takes outside input ([`targets::ALL`]: PNG/JPEG frames, label images, `manifest.toml`,
//! `weather.toml`, config files with `--set` arguments, checkpoint files).
//!
//! The harness is what `cargo-fuzz` would be without coverage feedback (cargo-fuzz needs a
//! nightly compiler): each input is a corpus entry with one to four stacked mutations (bit
//! flips, interesting integers, deleted, duplicated and spliced ranges, dictionary tokens
//! for text, PNG chunk CRCs recomputed so that mutations get past the checksum). In place of
//! coverage it keeps an input whose outcome (the error message with its numbers removed) is
//! new, so the pool grows towards inputs that reach other parts of a parser. A panic, a
//! broken invariant of a successful parse, or an input slower than [`SLOW`] is a
//! [`Finding`]; everything is a pure function of the seed, so a finding is reproduced by its
//! seed and iteration, and its input is written out to become a regression test
//! (`regressions/<target>/`, replayed by `tests/fuzz.rs`).

pub mod mutate;
pub mod targets;

use std::cell::Cell;
use std::collections::HashSet;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Once;
use std::time::{Duration, Instant};

use advent_data::rng::SplitMix64;

/// An input slower than this to process is a finding (a parser that nearly hangs).
pub const SLOW: Duration = Duration::from_secs(2);

/// The most inputs the pool keeps beside the seed corpus.
const POOL: usize = 512;

/// One parser under test.
pub struct Target {
    /// Its name on the command line.
    pub name: &'static str,
    /// What it feeds the input to.
    pub about: &'static str,
    /// The seed corpus (real files, made by the project's writers).
    pub corpus: fn() -> Vec<Vec<u8>>,
    /// Feeds one input to the parser: `Ok` when it parsed, `Err` with the parser's message
    /// when it refused the input. A panic, or a broken invariant of a successful parse
    /// (which the function turns into a panic), is a finding.
    pub run: fn(&[u8]) -> Result<(), String>,
    /// Tokens worth inserting (text formats), empty for binary ones.
    pub dictionary: &'static [&'static str],
    /// Applied to every mutated input before it runs (the PNG CRC fix-up).
    pub repair: Option<fn(&mut [u8])>,
}

/// How long a run lasts.
#[derive(Debug, Clone, Copy)]
pub enum Budget {
    /// This many inputs.
    Iterations(u64),
    /// Until this much time has passed.
    Time(Duration),
}

/// An input that broke the target.
#[derive(Debug, Clone)]
pub struct Finding {
    /// The iteration that made it.
    pub iteration: u64,
    /// The panic message, or how slow it was.
    pub message: String,
    /// The input.
    pub input: Vec<u8>,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct Report {
    /// The target.
    pub target: &'static str,
    /// Inputs run.
    pub iterations: u64,
    /// Of them, inputs the parser accepted.
    pub accepted: u64,
    /// Distinct outcomes seen (error messages with their numbers removed, and "ok").
    pub outcomes: usize,
    /// Wall time.
    pub elapsed: Duration,
    /// The slowest input's time.
    pub slowest: Duration,
    /// Panics, broken invariants and slow inputs.
    pub findings: Vec<Finding>,
}

thread_local! {
    /// Set while this thread fuzzes: its panics are findings, not messages for stderr.
    static FUZZING: Cell<bool> = const { Cell::new(false) };
}

/// Installs, once, a panic hook that stays silent on a thread that is fuzzing and hands
/// every other panic to the hook that was there before (a failing test keeps its message).
fn silence_fuzzing_threads() {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !FUZZING.with(Cell::get) {
                previous(info)
            }
        }));
    });
}

/// Runs `input` through `target`, catching a panic: `Ok(outcome)` or `Err(panic message)`.
pub fn run_one(target: &Target, input: &[u8]) -> Result<Result<(), String>, String> {
    catch_unwind(AssertUnwindSafe(|| (target.run)(input))).map_err(|payload| {
        payload
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "a panic without a message".to_string())
    })
}

/// The outcome's class: the message with its digits dropped, at most 80 characters.
fn signature(outcome: &Result<(), String>) -> String {
    match outcome {
        Ok(()) => "ok".to_string(),
        Err(m) => m.chars().filter(|c| !c.is_ascii_digit()).take(80).collect(),
    }
}

/// Fuzzes `target` for `budget`, every choice drawn from `seed`. Panics are caught (their
/// message to stderr is silenced on this thread for the run), recorded with their input,
/// and the run goes on.
pub fn fuzz(target: &Target, budget: Budget, seed: u64, mut progress: impl FnMut(&Report)) -> Report {
    let corpus = (target.corpus)();
    assert!(!corpus.is_empty(), "target {} has an empty corpus", target.name);
    let mut pool: Vec<Vec<u8>> = Vec::new();
    let mut seen: HashSet<String> = HashSet::new();
    let mut rng = SplitMix64::new(&[seed, 0xf022]);
    let start = Instant::now();
    let mut report = Report {
        target: target.name,
        iterations: 0,
        accepted: 0,
        outcomes: 0,
        elapsed: Duration::ZERO,
        slowest: Duration::ZERO,
        findings: Vec::new(),
    };
    silence_fuzzing_threads();
    FUZZING.with(|f| f.set(true));
    let mut last_progress = Instant::now();
    loop {
        let done = match budget {
            Budget::Iterations(n) => report.iterations >= n,
            Budget::Time(d) => start.elapsed() >= d,
        };
        if done {
            break;
        }
        // The seeds themselves first, then mutations of the seeds and the pool.
        let i = report.iterations as usize;
        let input = if i < corpus.len() {
            corpus[i].clone()
        } else {
            let k = rng.below(corpus.len() + pool.len());
            let base = if k < corpus.len() { &corpus[k] } else { &pool[k - corpus.len()] };
            let other = if rng.chance(0.5) || pool.is_empty() {
                &corpus[rng.below(corpus.len())]
            } else {
                &pool[rng.below(pool.len())]
            };
            let mut m = mutate::mutate(base, other, target.dictionary, &mut rng);
            if let Some(repair) = target.repair {
                repair(&mut m);
            }
            m
        };
        let t0 = Instant::now();
        let result = run_one(target, &input);
        let took = t0.elapsed();
        report.slowest = report.slowest.max(took);
        match result {
            Err(panic) => report.findings.push(Finding {
                iteration: report.iterations,
                message: format!("panic: {panic}"),
                input: input.clone(),
            }),
            Ok(outcome) => {
                if outcome.is_ok() {
                    report.accepted += 1;
                }
                if took > SLOW {
                    report.findings.push(Finding {
                        iteration: report.iterations,
                        message: format!("slow: {:.1} s for one input", took.as_secs_f64()),
                        input: input.clone(),
                    });
                }
                if seen.insert(signature(&outcome)) && input.len() <= 1 << 20 {
                    if pool.len() >= POOL {
                        let r = rng.below(pool.len());
                        pool[r] = input;
                    } else {
                        pool.push(input);
                    }
                }
            }
        }
        report.iterations += 1;
        if last_progress.elapsed() >= Duration::from_secs(10) {
            report.outcomes = seen.len();
            report.elapsed = start.elapsed();
            progress(&report);
            last_progress = Instant::now();
        }
    }
    FUZZING.with(|f| f.set(false));
    report.outcomes = seen.len();
    report.elapsed = start.elapsed();
    report
}
