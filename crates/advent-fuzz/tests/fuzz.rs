//! The CI-sized fuzz run: every target for a fixed number of seeded inputs, and every kept
//! regression input (`regressions/<target>/*`, inputs that once broke a parser) replayed.
//! The long runs are `advent-fuzz --seconds 600` (docs/RELIABILITY.md).

use advent_fuzz::{fuzz, run_one, targets, Budget};

#[test]
fn every_target_survives_a_short_seeded_run() {
    for t in targets::ALL {
        let r = fuzz(t, Budget::Iterations(1500), 7, |_| {});
        assert_eq!(r.iterations, 1500);
        let corpus = (t.corpus)();
        assert!(r.accepted >= 1, "{}: not even the seed corpus parses", t.name);
        assert!(
            r.outcomes >= 3,
            "{}: the mutations never reach past the first check ({} outcomes)",
            t.name,
            r.outcomes
        );
        for (i, seed) in corpus.iter().enumerate() {
            assert_eq!(run_one(t, seed), Ok(Ok(())), "{}: corpus entry {i} is refused", t.name);
        }
        let msgs: Vec<_> = r.findings.iter().map(|f| format!("iteration {}: {}", f.iteration, f.message)).collect();
        assert!(r.findings.is_empty(), "{}: {msgs:?}", t.name);
    }
}

#[test]
fn kept_regressions_do_not_break_their_targets() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("regressions");
    for t in targets::ALL {
        let dir = root.join(t.name);
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for e in entries {
            let p = e.unwrap().path();
            let input = std::fs::read(&p).unwrap();
            assert!(run_one(t, &input).is_ok(), "{}: {} panics again", t.name, p.display());
        }
    }
}

#[test]
fn a_panicking_parser_is_a_finding_with_its_input() {
    let t = advent_fuzz::Target {
        name: "toy",
        about: "panics on a zero byte",
        corpus: || vec![b"abc".to_vec()],
        run: |b| if b.contains(&0) { panic!("zero byte") } else { Ok(()) },
        dictionary: &[],
        repair: None,
    };
    let r = fuzz(&t, Budget::Iterations(2000), 3, |_| {});
    assert!(!r.findings.is_empty(), "2000 mutations of `abc` never wrote a zero byte");
    assert!(r.findings.iter().all(|f| f.input.contains(&0) && f.message.contains("zero byte")));
}
