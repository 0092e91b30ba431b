//! The CARLA, ApolloScape and Cityscapes loaders and layout detection on good fixtures
//! written by `advent-fixtures`: sequence names, splits, weathers and frame order, label
//! ids after mapping, ignore handling, spaces in paths, CARLA's version table, manifests
//! and split files. Every expected value below is worked out by hand from the fixture's
//! documented content, never taken from the loader.

use std::fs;
use std::path::Path;

use advent_data::{apollo, carla, cityscapes, DataError, Dataset, LabelFormat, Layout, LoadOptions, OnBadInput, Split};
use advent_fixtures as fx;

fn opts(verify: bool, skip: bool) -> LoadOptions {
    LoadOptions { on_bad_input: if skip { OnBadInput::Skip } else { OnBadInput::Error }, verify }
}

fn written(write: fn(&Path) -> std::io::Result<()>) -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("temp dir");
    write(dir.path()).expect("fixture written");
    dir
}

fn open(root: &Path, verify: bool) -> Dataset {
    match Dataset::open(root, &opts(verify, false)) {
        Ok(ds) => ds,
        Err(e) => panic!("opening {}: {e}", root.display()),
    }
}

/// (name, split, weather, frame indices) of every sequence, in order.
type SeqSummary<'a> = (&'a str, Split, Option<&'a str>, &'a [u64]);

fn check_sequences(ds: &Dataset, expected: &[SeqSummary<'_>]) {
    let got: Vec<(String, Split, Option<String>, Vec<u64>)> = ds
        .sequences
        .iter()
        .map(|s| (s.name.clone(), s.split, s.weather.clone(), s.frames.iter().map(|f| f.index).collect()))
        .collect();
    let want: Vec<(String, Split, Option<String>, Vec<u64>)> =
        expected.iter().map(|(n, s, w, f)| (n.to_string(), *s, w.map(str::to_string), f.to_vec())).collect();
    assert_eq!(got, want);
    assert!(ds.warnings.is_empty(), "unexpected warnings: {:?}", ds.warnings);
}

/// Row `y` of the label of frame `t` of the sequence named `seq`, after mapping.
fn check_label_row(ds: &Dataset, seq: &str, t: usize, y: u32, expected: &[u8]) {
    let i = ds.sequences.iter().position(|s| s.name == seq).unwrap_or_else(|| panic!("no sequence {seq}"));
    let label = ds.read_label(i, t).unwrap_or_else(|e| panic!("{seq}[{t}]: {e}"));
    assert_eq!((label.width, label.height), (fx::WIDTH, fx::HEIGHT));
    let row = &label.data[(y * label.width) as usize..((y + 1) * label.width) as usize];
    assert_eq!(row, expected, "{seq}[{t}] row {y}");
}

fn check_paths(ds: &Dataset, seq: usize, t: usize, image: &Path, label: Option<&Path>) {
    let f = &ds.sequences[seq].frames[t];
    assert_eq!(f.image, image);
    assert_eq!(f.label.as_deref(), label);
}

// --- CARLA ----------------------------------------------------------------------------

#[test]
fn carla_0913_with_manifest() {
    let dir = written(fx::carla_0913);
    let root = dir.path();
    for verify in [false, true] {
        let ds = open(root, verify);
        assert_eq!(ds.layout, Layout::Carla);
        assert_eq!(ds.classes.name, "carla-0.9.13");
        assert_eq!(ds.label_format, LabelFormat::Direct { classes: 23 });
        // The gap after frame 103 splits "Town 01 run" in two, named by first frame.
        check_sequences(
            &ds,
            &[
                ("Town 01 run@000100", Split::Train, Some("ClearNoon"), &[100, 101, 102, 103]),
                ("Town 01 run@000105", Split::Train, Some("ClearNoon"), &[105, 106]),
                ("Town02", Split::Val, Some("WetNoon"), &[0, 1, 2]),
                ("Town03", Split::Test, Some("HardRainNight+Fog"), &[7, 8, 9]),
            ],
        );
        // Direct tags: 255 stays the ignore index; stripes repeat every 6 columns.
        let town01 = [7, 10, 13, 255, 0, 22, 7, 10, 13, 255, 0, 22, 7, 10, 13, 255];
        check_label_row(&ds, "Town 01 run@000100", 0, 0, &town01);
        check_label_row(&ds, "Town 01 run@000105", 1, 7, &town01);
        check_label_row(&ds, "Town02", 2, 4, &[8, 4, 8, 4, 8, 4, 8, 4, 8, 4, 8, 4, 8, 4, 8, 4]);
        check_label_row(&ds, "Town03", 0, 0, &[1, 9, 21, 1, 9, 21, 1, 9, 21, 1, 9, 21, 1, 9, 21, 1]);
        // The space in the folder name survives into the paths.
        check_paths(
            &ds,
            1,
            0,
            &root.join("Town 01 run").join("rgb").join("000105.png"),
            Some(&root.join("Town 01 run").join("semantic").join("000105.png")),
        );
        assert_eq!(ds.sequences[0].dir, root.join("Town 01 run"));
    }
}

#[test]
fn carla_rgb_is_read_from_the_rgba_png() {
    let dir = written(fx::carla_0913);
    let ds = open(dir.path(), false);
    // Frame 101, pixel (x=2, y=1): (16*2, 32*1, 40*101 mod 256 = 200).
    let rgb = ds.read_rgb(0, 1).expect("rgb");
    assert_eq!((rgb.width, rgb.height), (16, 8));
    let at = ((16 + 2) * 3) as usize;
    assert_eq!(&rgb.data[at..at + 3], &[32, 32, 200]);
}

#[test]
fn carla_0914_tags_are_mapped() {
    let dir = written(fx::carla_0914);
    let ds = open(dir.path(), true);
    check_sequences(&ds, &[("Town10HD", Split::Train, None, &[0, 1])]);
    // 1 road→7, 13 rider→4 Pedestrian, 14 car→10 Vehicles, 24 road line→6, 28 guard
    // rail→17, 10 terrain→22, 11 sky→13, 0→0, 19 bicycle→10 Vehicles, 23 water→21.
    let row = [7, 4, 10, 6, 17, 22, 13, 0, 10, 21, 7, 4, 10, 6, 17, 22];
    check_label_row(&ds, "Town10HD", 0, 0, &row);
    check_label_row(&ds, "Town10HD", 1, 5, &row);
}

fn check_version(version: &str, expected: Option<&str>) {
    match (carla::label_format(version), expected) {
        (Ok(LabelFormat::Direct { classes }), Some("direct")) => assert_eq!(classes, 23, "{version}"),
        (Ok(LabelFormat::Lut(_)), Some("lut")) => {}
        (Err(DataError::Invalid { key, message }), None) => {
            assert_eq!(key, "carla_version");
            assert!(message.contains(version), "{message}");
        }
        (got, want) => panic!("{version}: got {got:?}, want {want:?}"),
    }
}

#[test]
fn carla_versions() {
    check_version("0.9.13", Some("direct"));
    check_version("0.9.14", Some("lut"));
    check_version("0.9.15", Some("lut"));
    check_version("0.9.16", Some("lut"));
    check_version("0.10.0", Some("lut"));
    check_version("0.9.12", None);
    check_version("0.8.4", None);
    check_version("1.0.0", None);
    check_version("0.9", None);
    check_version("latest", None);
    check_version("", None);
}

fn check_0914_tag(raw: u8, expected: Option<u8>) {
    let format = carla::label_format("0.9.14").expect("0.9.14 is known");
    assert_eq!(format.map(raw), expected, "0.9.14 tag {raw}");
}

#[test]
fn carla_0914_table() {
    // Hand-written from CARLA's ref_sensors.md (0.9.14 tags) and SPEC.md §6 (0.9.13 ids).
    let table: [(u8, Option<u8>); 32] = [
        (0, Some(0)),   // unlabeled
        (1, Some(7)),   // road
        (2, Some(8)),   // sidewalk
        (3, Some(1)),   // building
        (4, Some(11)),  // wall
        (5, Some(2)),   // fence
        (6, Some(5)),   // pole
        (7, Some(18)),  // traffic light
        (8, Some(12)),  // traffic sign
        (9, Some(9)),   // vegetation
        (10, Some(22)), // terrain
        (11, Some(13)), // sky
        (12, Some(4)),  // pedestrian
        (13, Some(4)),  // rider
        (14, Some(10)), // car
        (15, Some(10)), // truck
        (16, Some(10)), // bus
        (17, Some(10)), // train
        (18, Some(10)), // motorcycle
        (19, Some(10)), // bicycle
        (20, Some(19)), // static
        (21, Some(20)), // dynamic
        (22, Some(3)),  // other
        (23, Some(21)), // water
        (24, Some(6)),  // road line
        (25, Some(14)), // ground
        (26, Some(15)), // bridge
        (27, Some(16)), // rail track
        (28, Some(17)), // guard rail
        (29, None),
        (200, None),
        (255, Some(255)),
    ];
    for (raw, want) in table {
        check_0914_tag(raw, want);
    }
    assert_eq!(carla::label_format("0.9.14").expect("known").num_classes(), 23);
}

#[test]
fn carla_unknown_version_in_manifest_names_it() {
    let dir = written(fx::carla_flat);
    fx::write_manifest(
        dir.path(),
        "0.8.4",
        &[fx::ManifestEntry { name: "Town02", split: "train", weather: None, reason: None }],
    )
    .expect("manifest");
    match carla::open(dir.path(), &opts(false, false)) {
        Err(e @ DataError::Layout { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("manifest.toml") && msg.contains("0.8.4"), "{msg}");
        }
        other => panic!("expected a layout error, got {other:?}"),
    }
}

#[test]
fn carla_split_folders_without_manifest() {
    let dir = written(fx::carla_split_folders);
    let ds = open(dir.path(), true);
    // Town03 was saved every second tick: stride 2, one sequence.
    check_sequences(
        &ds,
        &[
            ("test/Town03", Split::Test, None, &[4, 6, 8]),
            ("train/Town 01 run", Split::Train, None, &[0, 1, 2]),
            ("val/Town02", Split::Val, None, &[0, 1]),
        ],
    );
    check_label_row(&ds, "val/Town02", 1, 0, &[7; 16]);
    assert_eq!(ds.sequences[1].frames[2].image, dir.path().join("train/Town 01 run/rgb/000002.png"));
}

#[test]
fn carla_flat_without_manifest_is_all_train() {
    let dir = written(fx::carla_flat);
    let ds = open(dir.path(), true);
    check_sequences(
        &ds,
        &[("Town 01 run", Split::Train, None, &[10, 11, 12]), ("Town02", Split::Train, None, &[0, 1])],
    );
    check_label_row(&ds, "Town 01 run", 2, 3, &[7, 8, 7, 8, 7, 8, 7, 8, 7, 8, 7, 8, 7, 8, 7, 8]);
}

fn check_manifest_mismatch(make: fn(&Path), culprit: &str, remaining: &[&str]) {
    let dir = written(fx::carla_0913);
    make(dir.path());
    let culprit = dir.path().join(culprit);
    match carla::open(dir.path(), &opts(false, false)) {
        Err(e @ DataError::Layout { .. }) => {
            assert_eq!(e.path(), Some(culprit.as_path()));
            assert!(e.to_string().contains(&culprit.display().to_string()), "{e}");
        }
        other => panic!("expected a layout error, got {other:?}"),
    }
    let ds = carla::open(dir.path(), &opts(false, true)).expect("opens under skip");
    assert_eq!(ds.warnings.len(), 1, "{:?}", ds.warnings);
    assert_eq!(ds.warnings[0].path, culprit);
    let names: Vec<&str> = ds.sequences.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, remaining);
}

#[test]
fn carla_manifest_must_match_the_folders() {
    // A folder the manifest does not list.
    check_manifest_mismatch(
        |root| fx::write_carla(root, &[fx::CarlaSeq { dir: "Town 04", frames: &[0], tags: &[7] }]).expect("write"),
        "Town 04",
        &["Town 01 run@000100", "Town 01 run@000105", "Town02", "Town03"],
    );
    // A listed folder that does not exist.
    check_manifest_mismatch(
        |root| fs::remove_dir_all(root.join("Town03")).expect("remove"),
        "Town03",
        &["Town 01 run@000100", "Town 01 run@000105", "Town02"],
    );
}

// --- ApolloScape ----------------------------------------------------------------------

const CAM5: &str = "road02_ins/Record001/Camera 5";
const CAM6: &str = "road02_ins/Record001/Camera 6";
const ROAD3: &str = "road03_seg/Record002/Camera 5";

#[test]
fn apollo_tree() {
    let dir = written(fx::apollo);
    let root = dir.path();
    for verify in [false, true] {
        let ds = open(root, verify);
        assert_eq!(ds.layout, Layout::Apollo);
        assert_eq!(ds.classes.name, "apolloscape");
        assert_eq!(ds.classes.len(), 22);
        check_sequences(
            &ds,
            &[
                (CAM5, Split::Train, None, &[0, 1, 2]),
                (CAM6, Split::Train, None, &[0, 1]),
                (ROAD3, Split::Train, None, &[0, 1]),
            ],
        );
        // Sorted by timestamp: 06:37:59.950 before 06:38:11.892 before 06:38:12.135.
        let color = root.join("road02_ins/ColorImage/Record001/Camera 5");
        let label = root.join("road02_ins/Label/Record001/Camera 5");
        for (t, stamp) in ["170927_063759950", "170927_063811892", "170927_063812135"].iter().enumerate() {
            check_paths(
                &ds,
                0,
                t,
                &color.join(format!("{stamp}_Camera_5.jpg")),
                Some(&label.join(format!("{stamp}_Camera_5_bin.png"))),
            );
        }
        // sky 17→0, car 33→1, car_groups 161→1, person_group 164→4, road 49→9, others
        // 0→255, unlabeled 255→255, bridge 98→255.
        let cam5 = [0, 1, 1, 4, 9, 255, 255, 255, 0, 1, 1, 4, 9, 255, 255, 255];
        check_label_row(&ds, CAM5, 1, 0, &cam5);
        check_label_row(&ds, CAM5, 2, 6, &cam5);
        // sidewalk 50→10, vegetation 113→21, tricycle_group 168→8, tricycle 40→8.
        let other = [10, 21, 8, 8, 10, 21, 8, 8, 10, 21, 8, 8, 10, 21, 8, 8];
        check_label_row(&ds, CAM6, 0, 0, &other);
        check_label_row(&ds, ROAD3, 1, 2, &other);
    }
}

fn check_apollo_id(raw: u8, expected: Option<u8>) {
    assert_eq!(apollo::label_format().map(raw), expected, "ApolloScape id {raw}");
}

#[test]
fn apollo_id_table() {
    // From DATA.md and labels_apollo.py: groups like their base class; listed ids with
    // train id 255 ignored; unlisted ids outside the class map.
    let table: [(u8, Option<u8>); 20] = [
        (17, Some(0)),
        (33, Some(1)),
        (161, Some(1)),
        (34, Some(2)),
        (162, Some(2)),
        (35, Some(3)),
        (163, Some(3)),
        (36, Some(4)),
        (165, Some(5)),
        (166, Some(6)),
        (167, Some(7)),
        (86, Some(19)),
        (97, Some(20)),
        (113, Some(21)),
        (1, Some(255)),
        (99, Some(255)),
        (100, Some(255)),
        (2, None),
        (114, None),
        (169, None),
    ];
    for (raw, want) in table {
        check_apollo_id(raw, want);
    }
    assert_eq!(apollo::label_format().num_classes(), 22);
}

#[test]
fn apollo_splits_file() {
    let dir = written(fx::apollo_with_splits);
    let ds = open(dir.path(), true);
    check_sequences(
        &ds,
        &[
            (CAM5, Split::Train, None, &[0, 1, 2]),
            (CAM6, Split::Val, None, &[0, 1]),
            (ROAD3, Split::Test, None, &[0, 1]),
        ],
    );
}

fn check_split_of(splits: &apollo::Splits, name: &str, expected: Split) {
    assert_eq!(splits.split_of(name), expected, "{name}");
}

#[test]
fn apollo_split_matching() {
    let splits = apollo::Splits {
        train: vec![],
        val: vec!["road02_ins".into()],
        test: vec!["road02_ins/Record001/".into(), "road02_ins/Record002/Camera 6".into()],
    };
    check_split_of(&splits, "road02_ins/Record001/Camera 5", Split::Test);
    check_split_of(&splits, "road02_ins/Record002/Camera 5", Split::Val);
    check_split_of(&splits, "road02_ins/Record002/Camera 6", Split::Test);
    check_split_of(&splits, "road02_ins/Record0011/Camera 5", Split::Val);
    check_split_of(&splits, "road02_insx/Record001/Camera 5", Split::Train);
    check_split_of(&splits, "road03_seg/Record001/Camera 5", Split::Train);
}

fn check_bad_splits(text: &str, expect_toml: bool, needle: &str) {
    let dir = written(fx::apollo);
    let path = dir.path().join("splits.toml");
    fs::write(&path, text).expect("write splits.toml");
    match apollo::open(dir.path(), &opts(false, true)) {
        Err(e @ (DataError::Toml { .. } | DataError::Layout { .. })) => {
            assert_eq!(matches!(e, DataError::Toml { .. }), expect_toml, "{e}");
            assert_eq!(e.path(), Some(path.as_path()));
            assert!(e.to_string().contains(needle), "{e}");
        }
        other => panic!("{text}: expected an error, got {other:?}"),
    }
}

#[test]
fn apollo_bad_splits_files() {
    check_bad_splits("val = [\"road09_ins\"]\n", false, "road09_ins");
    check_bad_splits("val = [\"road02_ins\"]\ntest = [\"road02_ins/\"]\n", false, "twice");
    check_bad_splits("validation = [\"road02_ins\"]\n", true, "validation");
}

fn check_timestamp(stamp: &str, expected: Option<u64>) {
    assert_eq!(apollo::parse_timestamp(stamp), expected, "{stamp}");
}

#[test]
fn apollo_timestamps() {
    check_timestamp("170927_063811892", Some(170_927_063_811_892));
    check_timestamp("000101_000000000", Some(101_000_000_000));
    check_timestamp("991231_235959999", Some(991_231_235_959_999));
    check_timestamp("171327_063811892", None); // month 13
    check_timestamp("170900_063811892", None); // day 0
    check_timestamp("170927_243811892", None); // hour 24
    check_timestamp("170927_066011892", None); // minute 60
    check_timestamp("170927_063860892", None); // second 60
    check_timestamp("170927-063811892", None);
    check_timestamp("170927_06381189", None);
    check_timestamp("170927_0638118920", None);
    check_timestamp("17o927_063811892", None);
}

// --- Cityscapes -----------------------------------------------------------------------

#[test]
fn cityscapes_tree() {
    let dir = written(fx::cityscapes);
    let root = dir.path();
    let all: Vec<u64> = (0..30).collect();
    for verify in [false, true] {
        let ds = open(root, verify);
        assert_eq!(ds.layout, Layout::Cityscapes);
        assert_eq!(ds.classes.name, "cityscapes");
        assert_eq!(ds.classes.len(), 19);
        check_sequences(
            &ds,
            &[
                ("aachen_000000", Split::Train, None, &all),
                ("aachen_000001", Split::Train, None, &[15, 16, 17, 18, 19]),
                ("berlin_000000", Split::Test, None, &[15, 16, 17, 18, 19]),
                ("frankfurt_000000", Split::Val, None, &[290, 291, 292, 293, 294]),
            ],
        );
        // Only the 20th frame of the full snippet is annotated.
        let labelled: Vec<usize> =
            ds.sequences[0].frames.iter().enumerate().filter(|(_, f)| f.label.is_some()).map(|(i, _)| i).collect();
        assert_eq!(labelled, [19]);
        let city = root.join("leftImg8bit_sequence/train/aachen");
        let gt = root.join("gtFine/train/aachen");
        check_paths(
            &ds,
            0,
            19,
            &city.join("aachen_000000_000019_leftImg8bit.png"),
            Some(&gt.join("aachen_000000_000019_gtFine_labelIds.png")),
        );
        check_paths(&ds, 0, 18, &city.join("aachen_000000_000018_leftImg8bit.png"), None);
        // road 7→0, sidewalk 8→1, car 26→13, unlabeled 0→255, bicycle 33→18, sky 23→10,
        // ego vehicle 1→255, person 24→11.
        let train = [0, 1, 13, 255, 18, 10, 255, 11, 0, 1, 13, 255, 18, 10, 255, 11];
        check_label_row(&ds, "aachen_000000", 19, 0, &train);
        check_label_row(&ds, "aachen_000001", 4, 7, &train);
        // vegetation 21→8, building 11→2, 255→255, pole 17→5.
        let other = [8, 2, 255, 5, 8, 2, 255, 5, 8, 2, 255, 5, 8, 2, 255, 5];
        check_label_row(&ds, "frankfurt_000000", 4, 3, &other);
        check_label_row(&ds, "berlin_000000", 4, 0, &other);
        // A frame without a label says so.
        assert!(matches!(ds.read_label(0, 3), Err(DataError::MissingLabel { .. })));
    }
}

fn check_cityscapes_id(raw: u8, expected: Option<u8>) {
    assert_eq!(cityscapes::label_format().map(raw), expected, "Cityscapes labelId {raw}");
}

#[test]
fn cityscapes_id_table() {
    let table: [(u8, Option<u8>); 14] = [
        (7, Some(0)),
        (12, Some(3)),
        (13, Some(4)),
        (19, Some(6)),
        (20, Some(7)),
        (22, Some(9)),
        (25, Some(12)),
        (27, Some(14)),
        (28, Some(15)),
        (31, Some(16)),
        (32, Some(17)),
        (29, Some(255)), // caravan
        (6, Some(255)),  // ground
        (34, None),
    ];
    for (raw, want) in table {
        check_cityscapes_id(raw, want);
    }
    assert_eq!(cityscapes::label_format().num_classes(), 19);
}

fn check_name(file: &str, expected: Option<(u32, u32)>) {
    assert_eq!(cityscapes::parse_name(file, "aachen", cityscapes::IMAGE_SUFFIX), expected, "{file}");
}

#[test]
fn cityscapes_names() {
    check_name("aachen_000012_000019_leftImg8bit.png", Some((12, 19)));
    check_name("aachen_000012_000019_gtFine_labelIds.png", None);
    check_name("bochum_000012_000019_leftImg8bit.png", None);
    check_name("aachen_00012_000019_leftImg8bit.png", None);
    check_name("aachen_000012_0000x9_leftImg8bit.png", None);
    check_name("aachen_000012_leftImg8bit.png", None);
}

// --- Layout detection ------------------------------------------------------------------

fn check_detect(write: fn(&Path) -> std::io::Result<()>, layout: Layout, sequences: usize) {
    let dir = written(write);
    assert_eq!(Dataset::detect_layout(dir.path()).expect("detected"), layout);
    let ds = open(dir.path(), false);
    assert_eq!((ds.layout, ds.sequences.len()), (layout, sequences));
}

#[test]
fn layouts_are_detected() {
    check_detect(fx::carla_0913, Layout::Carla, 4);
    check_detect(fx::carla_0914, Layout::Carla, 1);
    check_detect(fx::carla_split_folders, Layout::Carla, 3);
    check_detect(fx::carla_flat, Layout::Carla, 2);
    check_detect(fx::apollo, Layout::Apollo, 3);
    check_detect(fx::apollo_with_splits, Layout::Apollo, 3);
    check_detect(fx::cityscapes, Layout::Cityscapes, 4);
}

#[test]
fn unknown_layouts_are_named() {
    // Something that is no data set.
    let dir = tempfile::tempdir().expect("temp dir");
    fs::create_dir_all(dir.path().join("misc/images")).expect("mkdir");
    fs::write(dir.path().join("notes.txt"), "hello").expect("write");
    match Dataset::open(dir.path(), &opts(false, true)) {
        Err(e @ DataError::Layout { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains(&dir.path().display().to_string()), "{msg}");
            for looked_for in ["manifest.toml", "rgb/", "ColorImage/", "leftImg8bit_sequence/"] {
                assert!(msg.contains(looked_for), "{msg} lacks {looked_for}");
            }
        }
        other => panic!("expected a layout error, got {other:?}"),
    }
    // A root that does not exist.
    let missing = dir.path().join("nowhere");
    match Dataset::open(&missing, &opts(false, false)) {
        Err(e @ DataError::Io { .. }) => assert_eq!(e.path(), Some(missing.as_path())),
        other => panic!("expected an I/O error, got {other:?}"),
    }
}
