//! Every bad-input case of DATA.md for every layout where it applies: a corrupt image, a
//! truncated image, an RGB frame and label of different sizes, a label value outside the
//! class map, a missing label, an empty folder; plus file names that do not parse. Each
//! one is checked twice: under `OnBadInput::Error` as the right `DataError` variant whose
//! message names the file, and under `OnBadInput::Skip` as one counted warning for that
//! file with the sequence split around the dropped frame. The expected sequences after a
//! skip are written by hand from the fixtures' documented content.

use std::fs;
use std::path::Path;

use advent_data::{DataError, Dataset, LoadOptions, OnBadInput};
use advent_fixtures::{self as fx, Damage};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fixture {
    Carla,
    Apollo,
    Cityscapes,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Corrupt,
    Size,
    Value,
    Missing,
    Empty,
    Layout,
}

/// A sequence after a skip: (name, first frame, last frame); its frames are consecutive.
type Part = (&'static str, u64, u64);

struct Case {
    fixture: Fixture,
    /// The file or folder to break, relative to the root.
    target: &'static str,
    damage: Damage,
    kind: Kind,
    /// The file the error names (relative to the root; `target` when empty).
    names: &'static str,
    /// The sequences under `OnBadInput::Skip`.
    after_skip: &'static [Part],
}

const CARLA_ALL: &[Part] =
    &[("Town 01 run@000100", 100, 103), ("Town 01 run@000105", 105, 106), ("Town02", 0, 2), ("Town03", 7, 9)];
const CAM5: &str = "road02_ins/Record001/Camera 5";
const CAM6: &str = "road02_ins/Record001/Camera 6";
const ROAD3: &str = "road03_seg/Record002/Camera 5";
const APOLLO_ALL: &[Part] = &[(CAM5, 0, 2), (CAM6, 0, 1), (ROAD3, 0, 1)];
const CITY_ALL: &[Part] =
    &[("aachen_000000", 0, 29), ("aachen_000001", 15, 19), ("berlin_000000", 15, 19), ("frankfurt_000000", 290, 294)];

fn write(fixture: Fixture, root: &Path) {
    let written = match fixture {
        Fixture::Carla => fx::carla_0913(root),
        Fixture::Apollo => fx::apollo(root),
        Fixture::Cityscapes => fx::cityscapes(root),
    };
    written.expect("fixture written");
}

fn opts(on_bad_input: OnBadInput, verify: bool) -> LoadOptions {
    LoadOptions { on_bad_input, verify }
}

fn kind_of(e: &DataError) -> Option<Kind> {
    Some(match e {
        DataError::CorruptImage { .. } => Kind::Corrupt,
        DataError::SizeMismatch { .. } => Kind::Size,
        DataError::LabelOutOfRange { .. } => Kind::Value,
        DataError::MissingLabel { .. } => Kind::Missing,
        DataError::EmptyFolder { .. } => Kind::Empty,
        DataError::Layout { .. } => Kind::Layout,
        _ => return None,
    })
}

fn parts(ds: &Dataset) -> Vec<(String, u64, u64)> {
    ds.sequences
        .iter()
        .map(|s| {
            for w in s.frames.windows(2) {
                assert!(w[1].index > w[0].index, "{}: frames out of order", s.name);
            }
            let (first, last) = (s.frames[0].index, s.frames[s.frames.len() - 1].index);
            assert_eq!(s.frames.len() as u64, last - first + 1, "{}: frames not consecutive", s.name);
            (s.name.clone(), first, last)
        })
        .collect()
}

/// The error names the file, and has the expected variant.
fn check_error(case: &Case, root: &Path, err: &DataError) {
    let named = root.join(if case.names.is_empty() { case.target } else { case.names });
    assert_eq!(kind_of(err), Some(case.kind), "{}: {err}", case.target);
    let msg = err.to_string();
    assert!(msg.contains(&named.display().to_string()), "{}: message `{msg}` does not name the file", case.target);
}

/// Under skip: one warning, about the file, and the sequences split around it.
fn check_skip(case: &Case, root: &Path, ds: &Dataset) {
    let named = root.join(if case.names.is_empty() { case.target } else { case.names });
    assert_eq!(ds.warnings.len(), 1, "{}: {:?}", case.target, ds.warnings);
    assert_eq!(ds.warnings[0].path, named, "{}", case.target);
    let want: Vec<(String, u64, u64)> = case.after_skip.iter().map(|(n, a, b)| (n.to_string(), *a, *b)).collect();
    assert_eq!(parts(ds), want, "{}", case.target);
}

fn run(case: &Case) {
    let dir = tempfile::tempdir().expect("temp dir");
    let root = dir.path();
    write(case.fixture, root);
    fx::damage(&root.join(case.target), case.damage).expect("damage");
    // Listing problems are found without decoding; decoding problems need `verify`.
    let listing = matches!(case.kind, Kind::Missing | Kind::Empty | Kind::Layout);
    for verify in if listing { vec![false, true] } else { vec![true] } {
        match Dataset::open(root, &opts(OnBadInput::Error, verify)) {
            Err(e) => check_error(case, root, &e),
            Ok(_) => panic!("{}: {:?} opened without an error (verify {verify})", case.target, case.damage),
        }
        match Dataset::open(root, &opts(OnBadInput::Skip, verify)) {
            Ok(ds) => check_skip(case, root, &ds),
            Err(e) => panic!("{}: skip failed: {e}", case.target),
        }
    }
    if !listing {
        check_found_on_read(case, root);
    }
}

/// Without `verify` the data set opens, and reading the frame reports the same problem.
fn check_found_on_read(case: &Case, root: &Path) {
    let ds = Dataset::open(root, &opts(OnBadInput::Error, false)).expect("opens without verify");
    assert!(ds.warnings.is_empty());
    let target = root.join(case.target);
    let (s, t) = ds
        .sequences
        .iter()
        .enumerate()
        .find_map(|(s, seq)| {
            seq.frames.iter().position(|f| f.image == target || f.label.as_ref() == Some(&target)).map(|t| (s, t))
        })
        .expect("the damaged frame is listed");
    let read = ds.read_rgb(s, t).and_then(|rgb| {
        let label = ds.read_label(s, t)?;
        ds.check_sizes(s, t, &rgb, &label)
    });
    match read {
        Err(e) => check_error(case, root, &e),
        Ok(()) => panic!("{}: read without an error", case.target),
    }
}

/// ApolloScape after skipping Camera 5's middle frame (rank 1): its sequence falls into two
/// parts around the hole; the other sequences are whole.
const CAM5_MIDDLE_DROPPED: &[Part] = &[
    ("road02_ins/Record001/Camera 5@000000", 0, 0),
    ("road02_ins/Record001/Camera 5@000002", 2, 2),
    (CAM6, 0, 1),
    (ROAD3, 0, 1),
];

const CASES: &[Case] = &[
    // --- CARLA -----------------------------------------------------------------------
    Case {
        fixture: Fixture::Carla,
        target: "Town 01 run/rgb/000101.png",
        damage: Damage::Corrupt,
        kind: Kind::Corrupt,
        names: "",
        after_skip: &[
            ("Town 01 run@000100", 100, 100),
            ("Town 01 run@000102", 102, 103),
            ("Town 01 run@000105", 105, 106),
            ("Town02", 0, 2),
            ("Town03", 7, 9),
        ],
    },
    Case {
        fixture: Fixture::Carla,
        target: "Town02/semantic/000001.png",
        damage: Damage::Corrupt,
        kind: Kind::Corrupt,
        names: "",
        after_skip: &[
            ("Town 01 run@000100", 100, 103),
            ("Town 01 run@000105", 105, 106),
            ("Town02@000000", 0, 0),
            ("Town02@000002", 2, 2),
            ("Town03", 7, 9),
        ],
    },
    Case {
        fixture: Fixture::Carla,
        target: "Town02/rgb/000001.png",
        damage: Damage::Truncate,
        kind: Kind::Corrupt,
        names: "",
        after_skip: &[
            ("Town 01 run@000100", 100, 103),
            ("Town 01 run@000105", 105, 106),
            ("Town02@000000", 0, 0),
            ("Town02@000002", 2, 2),
            ("Town03", 7, 9),
        ],
    },
    Case {
        fixture: Fixture::Carla,
        target: "Town 01 run/semantic/000105.png",
        damage: Damage::Truncate,
        kind: Kind::Corrupt,
        names: "",
        after_skip: &[
            ("Town 01 run@000100", 100, 103),
            ("Town 01 run@000106", 106, 106),
            ("Town02", 0, 2),
            ("Town03", 7, 9),
        ],
    },
    Case {
        fixture: Fixture::Carla,
        target: "Town02/semantic/000001.png",
        damage: Damage::Resize,
        kind: Kind::Size,
        names: "",
        after_skip: &[
            ("Town 01 run@000100", 100, 103),
            ("Town 01 run@000105", 105, 106),
            ("Town02@000000", 0, 0),
            ("Town02@000002", 2, 2),
            ("Town03", 7, 9),
        ],
    },
    Case {
        fixture: Fixture::Carla,
        target: "Town 01 run/rgb/000102.png",
        damage: Damage::Resize,
        kind: Kind::Size,
        names: "Town 01 run/semantic/000102.png",
        after_skip: &[
            ("Town 01 run@000100", 100, 101),
            ("Town 01 run@000103", 103, 103),
            ("Town 01 run@000105", 105, 106),
            ("Town02", 0, 2),
            ("Town03", 7, 9),
        ],
    },
    // 23 is one past the last CARLA 0.9.13 tag.
    Case {
        fixture: Fixture::Carla,
        target: "Town 01 run/semantic/000102.png",
        damage: Damage::Value(23),
        kind: Kind::Value,
        names: "",
        after_skip: &[
            ("Town 01 run@000100", 100, 101),
            ("Town 01 run@000103", 103, 103),
            ("Town 01 run@000105", 105, 106),
            ("Town02", 0, 2),
            ("Town03", 7, 9),
        ],
    },
    // A bad first frame: the rest stays one sequence, under its own name.
    Case {
        fixture: Fixture::Carla,
        target: "Town03/semantic/000007.png",
        damage: Damage::Value(200),
        kind: Kind::Value,
        names: "",
        after_skip: &[
            ("Town 01 run@000100", 100, 103),
            ("Town 01 run@000105", 105, 106),
            ("Town02", 0, 2),
            ("Town03", 8, 9),
        ],
    },
    Case {
        fixture: Fixture::Carla,
        target: "Town 01 run/semantic/000101.png",
        damage: Damage::Remove,
        kind: Kind::Missing,
        names: "Town 01 run/rgb/000101.png",
        after_skip: &[
            ("Town 01 run@000100", 100, 100),
            ("Town 01 run@000102", 102, 103),
            ("Town 01 run@000105", 105, 106),
            ("Town02", 0, 2),
            ("Town03", 7, 9),
        ],
    },
    Case {
        fixture: Fixture::Carla,
        target: "Town02/rgb",
        damage: Damage::Empty,
        kind: Kind::Empty,
        names: "",
        after_skip: &[("Town 01 run@000100", 100, 103), ("Town 01 run@000105", 105, 106), ("Town03", 7, 9)],
    },
    // --- ApolloScape (Camera 5 frames by rank: 063759950, 063811892, 063812135) --------
    Case {
        fixture: Fixture::Apollo,
        target: "road02_ins/ColorImage/Record001/Camera 5/170927_063811892_Camera_5.jpg",
        damage: Damage::Corrupt,
        kind: Kind::Corrupt,
        names: "",
        after_skip: CAM5_MIDDLE_DROPPED,
    },
    Case {
        fixture: Fixture::Apollo,
        target: "road02_ins/ColorImage/Record001/Camera 5/170927_063811892_Camera_5.jpg",
        damage: Damage::Truncate,
        kind: Kind::Corrupt,
        names: "",
        after_skip: CAM5_MIDDLE_DROPPED,
    },
    Case {
        fixture: Fixture::Apollo,
        target: "road02_ins/Label/Record001/Camera 6/170927_063811901_Camera_6_bin.png",
        damage: Damage::Truncate,
        kind: Kind::Corrupt,
        names: "",
        after_skip: &[(CAM5, 0, 2), (CAM6, 1, 1), (ROAD3, 0, 1)],
    },
    Case {
        fixture: Fixture::Apollo,
        target: "road02_ins/Label/Record001/Camera 5/170927_063811892_Camera_5_bin.png",
        damage: Damage::Resize,
        kind: Kind::Size,
        names: "",
        after_skip: CAM5_MIDDLE_DROPPED,
    },
    // 7 is no id of labels_apollo.py.
    Case {
        fixture: Fixture::Apollo,
        target: "road02_ins/Label/Record001/Camera 5/170927_063811892_Camera_5_bin.png",
        damage: Damage::Value(7),
        kind: Kind::Value,
        names: "",
        after_skip: CAM5_MIDDLE_DROPPED,
    },
    Case {
        fixture: Fixture::Apollo,
        target: "road02_ins/Label/Record001/Camera 5/170927_063811892_Camera_5_bin.png",
        damage: Damage::Remove,
        kind: Kind::Missing,
        names: "road02_ins/ColorImage/Record001/Camera 5/170927_063811892_Camera_5.jpg",
        after_skip: CAM5_MIDDLE_DROPPED,
    },
    Case {
        fixture: Fixture::Apollo,
        target: "road03_seg/ColorImage/Record002/Camera 5",
        damage: Damage::Empty,
        kind: Kind::Empty,
        names: "",
        after_skip: &[(CAM5, 0, 2), (CAM6, 0, 1)],
    },
    // --- Cityscapes --------------------------------------------------------------------
    Case {
        fixture: Fixture::Cityscapes,
        target: "leftImg8bit_sequence/train/aachen/aachen_000001_000017_leftImg8bit.png",
        damage: Damage::Corrupt,
        kind: Kind::Corrupt,
        names: "",
        after_skip: &[
            ("aachen_000000", 0, 29),
            ("aachen_000001@000015", 15, 16),
            ("aachen_000001@000018", 18, 19),
            ("berlin_000000", 15, 19),
            ("frankfurt_000000", 290, 294),
        ],
    },
    Case {
        fixture: Fixture::Cityscapes,
        target: "leftImg8bit_sequence/val/frankfurt/frankfurt_000000_000292_leftImg8bit.png",
        damage: Damage::Truncate,
        kind: Kind::Corrupt,
        names: "",
        after_skip: &[
            ("aachen_000000", 0, 29),
            ("aachen_000001", 15, 19),
            ("berlin_000000", 15, 19),
            ("frankfurt_000000@000290", 290, 291),
            ("frankfurt_000000@000293", 293, 294),
        ],
    },
    Case {
        fixture: Fixture::Cityscapes,
        target: "gtFine/test/berlin/berlin_000000_000019_gtFine_labelIds.png",
        damage: Damage::Truncate,
        kind: Kind::Corrupt,
        names: "",
        after_skip: &[
            ("aachen_000000", 0, 29),
            ("aachen_000001", 15, 19),
            ("berlin_000000", 15, 18),
            ("frankfurt_000000", 290, 294),
        ],
    },
    Case {
        fixture: Fixture::Cityscapes,
        target: "gtFine/train/aachen/aachen_000000_000019_gtFine_labelIds.png",
        damage: Damage::Resize,
        kind: Kind::Size,
        names: "",
        after_skip: &[
            ("aachen_000000@000000", 0, 18),
            ("aachen_000000@000020", 20, 29),
            ("aachen_000001", 15, 19),
            ("berlin_000000", 15, 19),
            ("frankfurt_000000", 290, 294),
        ],
    },
    // 34 is one past the last labelId.
    Case {
        fixture: Fixture::Cityscapes,
        target: "gtFine/val/frankfurt/frankfurt_000000_000294_gtFine_labelIds.png",
        damage: Damage::Value(34),
        kind: Kind::Value,
        names: "",
        after_skip: &[
            ("aachen_000000", 0, 29),
            ("aachen_000001", 15, 19),
            ("berlin_000000", 15, 19),
            ("frankfurt_000000", 290, 293),
        ],
    },
    // A full snippet without its label names its 20th frame ...
    Case {
        fixture: Fixture::Cityscapes,
        target: "gtFine/train/aachen/aachen_000000_000019_gtFine_labelIds.png",
        damage: Damage::Remove,
        kind: Kind::Missing,
        names: "leftImg8bit_sequence/train/aachen/aachen_000000_000019_leftImg8bit.png",
        after_skip: &[("aachen_000001", 15, 19), ("berlin_000000", 15, 19), ("frankfurt_000000", 290, 294)],
    },
    // ... a shorter one its last frame.
    Case {
        fixture: Fixture::Cityscapes,
        target: "gtFine/train/aachen/aachen_000001_000019_gtFine_labelIds.png",
        damage: Damage::Remove,
        kind: Kind::Missing,
        names: "leftImg8bit_sequence/train/aachen/aachen_000001_000019_leftImg8bit.png",
        after_skip: &[("aachen_000000", 0, 29), ("berlin_000000", 15, 19), ("frankfurt_000000", 290, 294)],
    },
    Case {
        fixture: Fixture::Cityscapes,
        target: "leftImg8bit_sequence/test/berlin",
        damage: Damage::Empty,
        kind: Kind::Empty,
        names: "",
        after_skip: &[("aachen_000000", 0, 29), ("aachen_000001", 15, 19), ("frankfurt_000000", 290, 294)],
    },
];

#[test]
fn carla_bad_input() {
    CASES.iter().filter(|c| c.fixture == Fixture::Carla).for_each(run);
}

#[test]
fn apollo_bad_input() {
    CASES.iter().filter(|c| c.fixture == Fixture::Apollo).for_each(run);
}

#[test]
fn cityscapes_bad_input() {
    CASES.iter().filter(|c| c.fixture == Fixture::Cityscapes).for_each(run);
}

#[test]
fn every_case_is_covered_for_every_layout() {
    // Corrupt, truncated (a `Truncate` damage), size, value, missing label and empty
    // folder, for each of the three layouts.
    for fixture in [Fixture::Carla, Fixture::Apollo, Fixture::Cityscapes] {
        let of = |k: Kind| CASES.iter().filter(|c| c.fixture == fixture && c.kind == k).count();
        let truncated = CASES.iter().filter(|c| c.fixture == fixture && c.damage == Damage::Truncate).count();
        let counts = [
            of(Kind::Corrupt) - truncated,
            truncated,
            of(Kind::Size),
            of(Kind::Value),
            of(Kind::Missing),
            of(Kind::Empty),
        ];
        assert!(counts.iter().all(|&n| n >= 1), "{fixture:?}: {counts:?}");
    }
}

/// The label value, and where it is, are in the message.
#[test]
fn out_of_range_names_value_and_pixel() {
    let dir = tempfile::tempdir().expect("temp dir");
    write(Fixture::Carla, dir.path());
    let label = dir.path().join("Town02/semantic/000002.png");
    fx::damage(&label, Damage::Value(42)).expect("damage");
    match Dataset::open(dir.path(), &opts(OnBadInput::Error, true)) {
        Err(DataError::LabelOutOfRange { path, value, x, y, classes }) => {
            assert_eq!((path, value, x, y, classes), (label, 42, fx::BAD_PIXEL.0, fx::BAD_PIXEL.1, 23));
        }
        other => panic!("expected LabelOutOfRange, got {other:?}"),
    }
}

/// An empty root is an empty folder, whatever the loader and the skip setting.
#[test]
fn empty_root() {
    type Loader = fn(&Path, &LoadOptions) -> advent_data::Result<Dataset>;
    let loaders: [(&str, Loader); 4] = [
        ("auto", Dataset::open),
        ("carla", advent_data::carla::open),
        ("apollo", advent_data::apollo::open),
        ("cityscapes", advent_data::cityscapes::open),
    ];
    let dir = tempfile::tempdir().expect("temp dir");
    for (name, open) in loaders {
        for skip in [OnBadInput::Error, OnBadInput::Skip] {
            match open(dir.path(), &opts(skip, true)) {
                Err(e @ DataError::EmptyFolder { .. }) => assert_eq!(e.path(), Some(dir.path()), "{name}"),
                other => panic!("{name}: expected an error, got {other:?}"),
            }
        }
    }
}

/// Files in the layout whose names do not parse: a layout error naming the file, or,
/// under skip, a warning and the file left out.
struct NameCase {
    fixture: Fixture,
    file: &'static str,
}

const BAD_NAMES: &[NameCase] = &[
    NameCase { fixture: Fixture::Carla, file: "Town02/rgb/frame1.png" },
    NameCase { fixture: Fixture::Carla, file: "Town02/semantic/00001.png" },
    NameCase { fixture: Fixture::Apollo, file: "road02_ins/ColorImage/Record001/Camera 5/170927_0638_Camera_5.jpg" },
    NameCase {
        fixture: Fixture::Apollo,
        file: "road02_ins/ColorImage/Record001/Camera 5/171327_063811892_Camera_5.jpg",
    },
    NameCase {
        fixture: Fixture::Apollo,
        file: "road02_ins/ColorImage/Record001/Camera 5/170927_063811892_Camera_6.jpg",
    },
    NameCase {
        fixture: Fixture::Cityscapes,
        file: "leftImg8bit_sequence/train/aachen/aachen_0000_000001_leftImg8bit.png",
    },
    NameCase {
        fixture: Fixture::Cityscapes,
        file: "leftImg8bit_sequence/train/aachen/bochum_000000_000001_leftImg8bit.png",
    },
];

fn check_bad_name(case: &NameCase) {
    let dir = tempfile::tempdir().expect("temp dir");
    let root = dir.path();
    write(case.fixture, root);
    let file = root.join(case.file);
    fs::write(&file, b"whatever").expect("write");
    match Dataset::open(root, &opts(OnBadInput::Error, false)) {
        Err(e @ DataError::Layout { .. }) => {
            assert_eq!(e.path(), Some(file.as_path()), "{e}");
            assert!(e.to_string().contains(&file.display().to_string()), "{e}");
        }
        other => panic!("{}: expected a layout error, got {other:?}", case.file),
    }
    let ds = Dataset::open(root, &opts(OnBadInput::Skip, true)).expect("opens under skip");
    assert_eq!(ds.warnings.len(), 1, "{:?}", ds.warnings);
    assert_eq!(ds.warnings[0].path, file);
    let all = match case.fixture {
        Fixture::Carla => CARLA_ALL,
        Fixture::Apollo => APOLLO_ALL,
        Fixture::Cityscapes => CITY_ALL,
    };
    let want: Vec<(String, u64, u64)> = all.iter().map(|(n, a, b)| (n.to_string(), *a, *b)).collect();
    assert_eq!(parts(&ds), want, "{}", case.file);
}

#[test]
fn bad_names() {
    BAD_NAMES.iter().for_each(check_bad_name);
}
