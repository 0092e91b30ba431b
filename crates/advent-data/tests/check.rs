//! `check::summarize` against counts worked out by hand from the fixture's definition
//! (16×8 frames whose column x holds `tags[x % len]`).

use advent_data::check::summarize;
use advent_data::{Dataset, LoadOptions, Split};

#[test]
fn counts_per_split_weather_and_class_match_a_hand_count() {
    let dir = tempfile::tempdir().unwrap();
    advent_fixtures::carla_0913(dir.path()).unwrap();
    let ds = Dataset::open(dir.path(), &LoadOptions { verify: true, ..LoadOptions::default() }).unwrap();
    let s = summarize(&ds).unwrap();
    // Train: "Town 01 run", frames 100–103 and 105–106 (the gap splits it in two), tags
    // [7, 10, 13, 255, 0, 22]: columns 3, 9, 15 are ignored, 3 × 8 = 24 of 128 pixels.
    let train = &s.splits[&Split::Train];
    assert_eq!((train.sequences, train.frames, train.labelled_frames), (2, 6, 6));
    assert_eq!((train.labelled_pixels, train.ignored_pixels), (6 * 104, 6 * 24));
    // Val: Town02, 3 frames of [8, 4]; test: Town03, 3 frames of [1, 9, 21]; nothing ignored.
    for split in [Split::Val, Split::Test] {
        let c = &s.splits[&split];
        assert_eq!((c.sequences, c.frames, c.labelled_pixels, c.ignored_pixels), (1, 3, 3 * 128, 0), "{split}");
    }
    assert_eq!(s.weathers[&(Split::Test, "HardRainNight+Fog".to_string())].frames, 3);
    // Road (7) holds columns 0, 6, 12 of the 6 train frames; Pedestrian (4) every other
    // column of the 3 val frames; Water (21) columns 2, 5, 8, 11, 14 of the 3 test frames.
    assert_eq!(s.class_pixels[7], 6 * 3 * 8);
    assert_eq!(s.class_pixels[4], 3 * 8 * 8);
    assert_eq!(s.class_pixels[21], 3 * 5 * 8);
    assert_eq!(s.class_pixels.iter().sum::<u64>(), 6 * 104 + 2 * 3 * 128);
    let text = s.to_string();
    assert!(text.contains("HardRainNight+Fog") && text.contains("Pedestrian"), "{text}");
}
