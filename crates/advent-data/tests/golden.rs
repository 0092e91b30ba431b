//! The golden weather world: the proof of "byte-identical on any machine".
//!
//! README.md promises that the same seed and arguments give byte-identical files on any
//! machine, and ARCHITECTURE.md that every random draw is a pure function of (seed, what,
//! where). `tests/synth.rs` checks this within one process (thread counts, seeds); this test
//! pins the bytes themselves: it generates a small world and compares the SHA-256 of every
//! file with `tests/golden.sha256`, committed once. Another machine, C library, compiler,
//! thread count or a refactoring of the renderer must give the same list. A change that
//! alters the output on purpose bumps `synth::GENERATOR_VERSION` and rewrites the list (the
//! failure message prints the new one).
//!
//! The list is in `sha256sum` format, so it can be checked without this code: generate the
//! same world with `advent-cli data synth --out ww --sequences 12 --frames 3 --size 32x64
//! --seed 0`, then run `sha256sum -c PATH/TO/crates/advent-data/tests/golden.sha256` inside
//! `ww`. That is how the committed list was cross-checked when it was written.

use std::collections::BTreeMap;
use std::path::Path;

use advent_data::synth::{synthesize, SynthConfig};
use advent_data::Split;
use sha2::{Digest, Sha256};

/// The expected list, `<sha256>  <path>` a line, paths relative to the root with `/`.
const GOLDEN: &str = include_str!("golden.sha256");

/// 12 sequences of 3 frames at 32×64, seed 0, the default weather plan: 7 train, 2 val and
/// 3 test sequences, with a drifting train sequence (k = 3), a held-out preset, a held-out
/// mixture and a drifting held-out mixture (test k = 2).
fn golden_config() -> SynthConfig {
    SynthConfig { sequences: 12, frames: 3, height: 32, width: 64, seed: 0, ..SynthConfig::default() }
}

/// Every file under `root`, keyed by its path relative to `root` joined with `/` (the same
/// key on every platform).
fn files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).unwrap();
                let key: Vec<String> = rel.components().map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
                out.insert(key.join("/"), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[test]
fn the_plan_covers_drift_and_mixtures() {
    // The golden world is only worth its hashes if it exercises every weather path.
    let plan = golden_config().plan().unwrap();
    let drift = |split| plan.iter().any(|p| p.split == split && p.drift.is_some());
    assert!(drift(Split::Train), "a drifting train sequence");
    assert!(drift(Split::Test), "a drifting test sequence");
    assert!(plan.iter().any(|p| p.split == Split::Test && p.condition.is_mixture()), "a mixture");
    assert!(plan.iter().any(|p| p.split == Split::Test && !p.condition.is_mixture()), "a held-out preset");
    assert!(plan.iter().any(|p| p.split == Split::Val), "a val sequence");
}

#[test]
fn the_golden_world_has_the_committed_sha256_of_every_file() {
    let dir = tempfile::tempdir().unwrap();
    synthesize(dir.path(), &golden_config(), &|_, _| {}).unwrap();
    let actual: Vec<String> =
        files(dir.path()).iter().map(|(path, bytes)| format!("{}  {path}", hex(&Sha256::digest(bytes)))).collect();
    // `lines` drops a trailing `\r` too, so a checkout with CRLF line ends compares equal.
    let expected: Vec<&str> = GOLDEN.lines().filter(|l| !l.trim().is_empty()).collect();
    // Paths of the files whose line (hash or name) is not in the golden list.
    let differing: Vec<&str> = actual.iter().filter(|l| !expected.contains(&l.as_str())).map(|l| &l[66..]).collect();
    assert!(
        actual.iter().map(String::as_str).eq(expected.iter().copied()),
        "the weather world's bytes changed ({} files, {} expected; new or changed: {differing:?}).\n\
         If the change is deliberate, bump synth::GENERATOR_VERSION and replace tests/golden.sha256 with:\n{}",
        actual.len(),
        expected.len(),
        actual.join("\n")
    );
}
