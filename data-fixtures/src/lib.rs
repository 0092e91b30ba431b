//! Writes tiny data sets in the exact native on-disk layouts that `advent-data` reads
//! (CARLA 0.9.13/0.9.14+ recordings, ApolloScape scene parsing, Cityscapes
//! `leftImg8bit_sequence`), with deterministic content, and breaks them on purpose
//! ([`damage`]) for the bad-input tests.
//!
//! Images are [`WIDTH`]x[`HEIGHT`] pixels. Every label is a pattern of vertical stripes:
//! column `x` holds `ids[x % ids.len()]` on every row, so a test can write the expected
//! training ids of a row by hand. RGB frames are a gradient that depends on the frame
//! number ([`rgb_pattern`]).
//!
//! This crate knows nothing of `advent-data`'s types (it depends only on `image`) and
//! never reads a data set back, except to damage one of its files: the loaders are tested
//! against files written by independent code.

use std::fs;
use std::io;
use std::path::Path;

use image::{DynamicImage, GrayImage, ImageFormat, Rgb, RgbImage, Rgba, RgbaImage};

/// Width of every fixture image, in pixels.
pub const WIDTH: u32 = 16;
/// Height of every fixture image, in pixels.
pub const HEIGHT: u32 = 8;
/// The pixel `(x, y)` that [`Damage::Value`] overwrites.
pub const BAD_PIXEL: (u32, u32) = (5, 3);
/// Size `(width, height)` of an image after [`Damage::Resize`].
pub const RESIZED: (u32, u32) = (WIDTH - 4, HEIGHT - 2);

fn img_err(e: image::ImageError) -> io::Error {
    io::Error::other(e)
}

fn create_parent(path: &Path) -> io::Result<()> {
    match path.parent() {
        Some(p) => fs::create_dir_all(p),
        None => Ok(()),
    }
}

fn save(img: &DynamicImage, path: &Path) -> io::Result<()> {
    create_parent(path)?;
    let format = ImageFormat::from_path(path).map_err(img_err)?;
    img.save_with_format(path, format).map_err(img_err)
}

/// The RGB frame number `n`: pixel `(x, y)` is `(16x, 32y, 40n mod 256)`, clamped.
pub fn rgb_pattern(n: u64) -> RgbImage {
    let blue = ((n * 40) % 256) as u8;
    RgbImage::from_fn(WIDTH, HEIGHT, |x, y| Rgb([(x * 16).min(255) as u8, (y * 32).min(255) as u8, blue]))
}

/// A one-channel label: column `x` holds `ids[x % ids.len()]`.
pub fn stripes(ids: &[u8]) -> GrayImage {
    assert!(!ids.is_empty(), "a label needs at least one id");
    GrayImage::from_fn(WIDTH, HEIGHT, |x, _| image::Luma([ids[x as usize % ids.len()]]))
}

// ---------------------------------------------------------------------------------------
// CARLA
// ---------------------------------------------------------------------------------------

/// One sequence of a CARLA fixture.
#[derive(Debug, Clone, Copy)]
pub struct CarlaSeq<'a> {
    /// Folder under the root: `Town 01 run`, or `train/Town01` inside split folders.
    pub dir: &'a str,
    /// Simulator frame numbers to write (`rgb/%06d.png`, `semantic/%06d.png`).
    pub frames: &'a [u64],
    /// Tags of the semantic frames, as stripes (column `x` holds `tags[x % len]`).
    pub tags: &'a [u8],
}

/// One `[[sequence]]` entry of a CARLA `manifest.toml`.
#[derive(Debug, Clone, Copy)]
pub struct ManifestEntry<'a> {
    /// Folder name under the root.
    pub name: &'a str,
    /// `train`, `val` or `test`.
    pub split: &'a str,
    /// Weather or condition name.
    pub weather: Option<&'a str>,
    /// Why the sequence is in that split.
    pub reason: Option<&'a str>,
}

/// Writes one CARLA frame as the simulator's `save_to_disk` does: `rgb/%06d.png` as an
/// RGBA PNG, and `semantic/%06d.png` as an RGBA PNG whose red channel holds the tag
/// (green and blue 0, alpha 255).
pub fn write_carla_frame(seq_dir: &Path, frame: u64, tags: &[u8]) -> io::Result<()> {
    let name = format!("{frame:06}.png");
    let rgb = DynamicImage::ImageRgba8(DynamicImage::ImageRgb8(rgb_pattern(frame)).into_rgba8());
    save(&rgb, &seq_dir.join("rgb").join(&name))?;
    let label = stripes(tags);
    let sem = RgbaImage::from_fn(WIDTH, HEIGHT, |x, y| Rgba([label.get_pixel(x, y).0[0], 0, 0, 255]));
    save(&DynamicImage::ImageRgba8(sem), &seq_dir.join("semantic").join(&name))
}

/// Writes the frames of every sequence under `root`.
pub fn write_carla(root: &Path, seqs: &[CarlaSeq<'_>]) -> io::Result<()> {
    for seq in seqs {
        let dir = root.join(seq.dir);
        for &f in seq.frames {
            write_carla_frame(&dir, f, seq.tags)?;
        }
    }
    Ok(())
}

fn toml_str(s: &str) -> String {
    let escaped = s.replace('\\', "\\\\").replace('"', "\\\"");
    format!("\"{escaped}\"")
}

/// Writes `ROOT/manifest.toml` in the format of `advent_data::manifest`.
pub fn write_manifest(root: &Path, carla_version: &str, entries: &[ManifestEntry<'_>]) -> io::Result<()> {
    let mut text = format!("carla_version = {}\n", toml_str(carla_version));
    for e in entries {
        text.push_str("\n[[sequence]]\n");
        text.push_str(&format!("name = {}\nsplit = {}\n", toml_str(e.name), toml_str(e.split)));
        if let Some(w) = e.weather {
            text.push_str(&format!("weather = {}\n", toml_str(w)));
        }
        if let Some(r) = e.reason {
            text.push_str(&format!("reason = {}\n", toml_str(r)));
        }
    }
    fs::create_dir_all(root)?;
    fs::write(root.join("manifest.toml"), text)
}

/// Writes a `weather.toml` with `carla.WeatherParameters`-style fields into `seq_dir`.
pub fn write_weather_toml(seq_dir: &Path) -> io::Result<()> {
    fs::create_dir_all(seq_dir)?;
    let text = "preset = \"ClearNoon\"\ncloudiness = 5.0\nprecipitation = 0.0\nprecipitation_deposits = 0.0\n\
                wind_intensity = 10.0\nsun_altitude_angle = 75.0\nfog_density = 0.0\nfog_distance = 0.0\n\
                wetness = 0.0\n";
    fs::write(seq_dir.join("weather.toml"), text)
}

/// Raw tags of the sequence `Town 01 run` of [`carla_0913`] (CARLA 0.9.13 numbering:
/// road, vehicles, sky, ignore, unlabeled, terrain).
pub const CARLA_TAGS_TOWN01: [u8; 6] = [7, 10, 13, 255, 0, 22];
/// Raw tags of `Town02` of [`carla_0913`] (sidewalk, pedestrian).
pub const CARLA_TAGS_TOWN02: [u8; 2] = [8, 4];
/// Raw tags of `Town03` of [`carla_0913`] (building, vegetation, water).
pub const CARLA_TAGS_TOWN03: [u8; 3] = [1, 9, 21];
/// Raw tags of [`carla_0914`], in CARLA 0.9.14+ numbering: road, rider, car, road line,
/// guard rail, terrain, sky, unlabeled, bicycle, water.
pub const CARLA_TAGS_0914: [u8; 10] = [1, 13, 14, 24, 28, 10, 11, 0, 19, 23];

/// A CARLA 0.9.13 recording with a manifest:
/// - `Town 01 run` (train, `ClearNoon`): frames 100, 101, 102, 103, 105, 106 (a gap
///   after 103), tags [`CARLA_TAGS_TOWN01`], and a `weather.toml`;
/// - `Town02` (val, `WetNoon`): frames 0, 1, 2, tags [`CARLA_TAGS_TOWN02`];
/// - `Town03` (test, `HardRainNight+Fog`): frames 7, 8, 9, tags [`CARLA_TAGS_TOWN03`].
pub fn carla_0913(root: &Path) -> io::Result<()> {
    write_carla(
        root,
        &[
            CarlaSeq { dir: "Town 01 run", frames: &[100, 101, 102, 103, 105, 106], tags: &CARLA_TAGS_TOWN01 },
            CarlaSeq { dir: "Town02", frames: &[0, 1, 2], tags: &CARLA_TAGS_TOWN02 },
            CarlaSeq { dir: "Town03", frames: &[7, 8, 9], tags: &CARLA_TAGS_TOWN03 },
        ],
    )?;
    write_weather_toml(&root.join("Town 01 run"))?;
    write_manifest(
        root,
        "0.9.13",
        &[
            ManifestEntry {
                name: "Town 01 run",
                split: "train",
                weather: Some("ClearNoon"),
                reason: Some("seen condition"),
            },
            ManifestEntry { name: "Town02", split: "val", weather: Some("WetNoon"), reason: Some("seen condition") },
            ManifestEntry {
                name: "Town03",
                split: "test",
                weather: Some("HardRainNight+Fog"),
                reason: Some("held-out mixture"),
            },
        ],
    )
}

/// A CARLA 0.9.14 recording: manifest `carla_version = "0.9.14"`, one sequence
/// `Town10HD` (train) with frames 0 and 1 and tags [`CARLA_TAGS_0914`].
pub fn carla_0914(root: &Path) -> io::Result<()> {
    write_carla(root, &[CarlaSeq { dir: "Town10HD", frames: &[0, 1], tags: &CARLA_TAGS_0914 }])?;
    write_manifest(root, "0.9.14", &[ManifestEntry { name: "Town10HD", split: "train", weather: None, reason: None }])
}

/// A CARLA recording without a manifest, in split folders: `train/Town 01 run` (frames
/// 0, 1, 2), `val/Town02` (frames 0, 1), `test/Town03` (frames 4, 6, 8: a recording
/// saved every second tick, one sequence). Tags `[7]` (road) everywhere.
pub fn carla_split_folders(root: &Path) -> io::Result<()> {
    write_carla(
        root,
        &[
            CarlaSeq { dir: "train/Town 01 run", frames: &[0, 1, 2], tags: &[7] },
            CarlaSeq { dir: "val/Town02", frames: &[0, 1], tags: &[7] },
            CarlaSeq { dir: "test/Town03", frames: &[4, 6, 8], tags: &[7] },
        ],
    )
}

/// A CARLA recording without a manifest or split folders: `Town 01 run` (frames 10, 11,
/// 12) and `Town02` (frames 0, 1), tags `[7, 8]`.
pub fn carla_flat(root: &Path) -> io::Result<()> {
    write_carla(
        root,
        &[
            CarlaSeq { dir: "Town 01 run", frames: &[10, 11, 12], tags: &[7, 8] },
            CarlaSeq { dir: "Town02", frames: &[0, 1], tags: &[7, 8] },
        ],
    )
}

// ---------------------------------------------------------------------------------------
// ApolloScape
// ---------------------------------------------------------------------------------------

/// One camera folder of an ApolloScape fixture.
#[derive(Debug, Clone, Copy)]
pub struct ApolloSeq<'a> {
    /// Road folder (`road02_ins`, `road03_seg`).
    pub road: &'a str,
    /// Record folder (`Record001`).
    pub record: &'a str,
    /// Camera number: the folder is `Camera N`, the files `..._Camera_N.jpg`.
    pub camera: u32,
    /// `YYMMDD_HHMMSSmmm` timestamps of the frames.
    pub stamps: &'a [&'a str],
    /// Raw label ids, as stripes.
    pub ids: &'a [u8],
}

/// Writes the frames of one camera: `ROOT/<road>/ColorImage/<record>/Camera N/<ts>_Camera_N.jpg`,
/// `ROOT/<road>/Label/<record>/Camera N/<ts>_Camera_N_bin.png` (one channel of raw ids),
/// and beside it an `_instanceIds.png` that the loader must ignore.
pub fn write_apollo(root: &Path, seq: &ApolloSeq<'_>) -> io::Result<()> {
    let cam_dir = format!("Camera {}", seq.camera);
    let color = root.join(seq.road).join("ColorImage").join(seq.record).join(&cam_dir);
    let label = root.join(seq.road).join("Label").join(seq.record).join(&cam_dir);
    for (i, ts) in seq.stamps.iter().enumerate() {
        let stem = format!("{ts}_Camera_{}", seq.camera);
        save(&DynamicImage::ImageRgb8(rgb_pattern(i as u64)), &color.join(format!("{stem}.jpg")))?;
        save(&DynamicImage::ImageLuma8(stripes(seq.ids)), &label.join(format!("{stem}_bin.png")))?;
        let inst = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(WIDTH, HEIGHT, image::Luma([33000]));
        save(&DynamicImage::ImageLuma16(inst), &label.join(format!("{stem}_instanceIds.png")))?;
    }
    Ok(())
}

/// Raw ids of `road02_ins/Record001/Camera 5` of [`apollo`]: sky, car, car_groups,
/// person_group, road, others, unlabeled, bridge.
pub const APOLLO_IDS_CAM5: [u8; 8] = [17, 33, 161, 164, 49, 0, 255, 98];
/// Raw ids of the other cameras of [`apollo`]: sidewalk, vegetation, tricycle_group, tricycle.
pub const APOLLO_IDS_OTHER: [u8; 4] = [50, 113, 168, 40];

/// An ApolloScape scene-parsing tree:
/// - `road02_ins/Record001/Camera 5`: 170927_063812135, 170927_063759950,
///   170927_063811892 (written out of order; sorted: 063759950, 063811892, 063812135),
///   ids [`APOLLO_IDS_CAM5`];
/// - `road02_ins/Record001/Camera 6`: 170927_063811901, 170927_063812020, ids
///   [`APOLLO_IDS_OTHER`];
/// - `road03_seg/Record002/Camera 5`: 171012_101500100, 171012_101500900, ids
///   [`APOLLO_IDS_OTHER`].
pub fn apollo(root: &Path) -> io::Result<()> {
    write_apollo(
        root,
        &ApolloSeq {
            road: "road02_ins",
            record: "Record001",
            camera: 5,
            stamps: &["170927_063812135", "170927_063759950", "170927_063811892"],
            ids: &APOLLO_IDS_CAM5,
        },
    )?;
    write_apollo(
        root,
        &ApolloSeq {
            road: "road02_ins",
            record: "Record001",
            camera: 6,
            stamps: &["170927_063811901", "170927_063812020"],
            ids: &APOLLO_IDS_OTHER,
        },
    )?;
    write_apollo(
        root,
        &ApolloSeq {
            road: "road03_seg",
            record: "Record002",
            camera: 5,
            stamps: &["171012_101500100", "171012_101500900"],
            ids: &APOLLO_IDS_OTHER,
        },
    )
}

/// [`apollo`] plus a `splits.toml` that puts `road02_ins/Record001/Camera 6` in val and
/// all of `road03_seg` in test (the rest stays in train).
pub fn apollo_with_splits(root: &Path) -> io::Result<()> {
    apollo(root)?;
    fs::write(
        root.join("splits.toml"),
        "# which sequences are in which split; unlisted ones are train\n\
         val = [\"road02_ins/Record001/Camera 6\"]\ntest = [\"road03_seg\"]\n",
    )
}

// ---------------------------------------------------------------------------------------
// Cityscapes
// ---------------------------------------------------------------------------------------

/// One snippet of a Cityscapes fixture.
#[derive(Debug, Clone)]
pub struct CityscapesSeq<'a> {
    /// `train`, `val` or `test`.
    pub split: &'a str,
    /// City (`aachen`).
    pub city: &'a str,
    /// Snippet number.
    pub seq: u32,
    /// Frame numbers of the snippet.
    pub frames: std::ops::RangeInclusive<u32>,
    /// The annotated frame (must be in `frames`).
    pub annotated: u32,
    /// Raw labelIds, as stripes.
    pub ids: &'a [u8],
}

/// Writes one snippet: `leftImg8bit_sequence/{split}/{city}/{city}_{seq:06}_{frame:06}_leftImg8bit.png`
/// for every frame, and for the annotated one `gtFine/{split}/{city}/{city}_{seq:06}_{frame:06}_gtFine_labelIds.png`
/// (one channel), with the `_gtFine_color.png` and `_gtFine_polygons.json` that the loader
/// must ignore.
pub fn write_cityscapes(root: &Path, s: &CityscapesSeq<'_>) -> io::Result<()> {
    let img_dir = root.join("leftImg8bit_sequence").join(s.split).join(s.city);
    let gt_dir = root.join("gtFine").join(s.split).join(s.city);
    for f in s.frames.clone() {
        let stem = format!("{}_{:06}_{:06}", s.city, s.seq, f);
        save(&DynamicImage::ImageRgb8(rgb_pattern(f as u64)), &img_dir.join(format!("{stem}_leftImg8bit.png")))?;
        if f == s.annotated {
            save(&DynamicImage::ImageLuma8(stripes(s.ids)), &gt_dir.join(format!("{stem}_gtFine_labelIds.png")))?;
            save(&DynamicImage::ImageRgb8(rgb_pattern(0)), &gt_dir.join(format!("{stem}_gtFine_color.png")))?;
            fs::write(gt_dir.join(format!("{stem}_gtFine_polygons.json")), "{\"objects\": []}\n")?;
        }
    }
    Ok(())
}

/// Raw labelIds of the train snippets of [`cityscapes`]: road, sidewalk, car, unlabeled,
/// bicycle, sky, ego vehicle, person.
pub const CITYSCAPES_IDS_TRAIN: [u8; 8] = [7, 8, 26, 0, 33, 23, 1, 24];
/// Raw labelIds of the val and test snippets of [`cityscapes`]: vegetation, building, 255,
/// pole.
pub const CITYSCAPES_IDS_OTHER: [u8; 4] = [21, 11, 255, 17];

/// A Cityscapes `leftImg8bit_sequence` tree:
/// - train/aachen, snippet 0: the full 30 frames 0..=29, annotated frame 19 (the 20th);
/// - train/aachen, snippet 1: frames 15..=19, annotated 19;
/// - val/frankfurt, snippet 0: frames 290..=294, annotated 294;
/// - test/berlin, snippet 0: frames 15..=19, annotated 19.
///
/// Train labels are stripes of [`CITYSCAPES_IDS_TRAIN`], the others of [`CITYSCAPES_IDS_OTHER`].
pub fn cityscapes(root: &Path) -> io::Result<()> {
    let snippet = |split, city, seq, frames, annotated, ids| CityscapesSeq { split, city, seq, frames, annotated, ids };
    let snippets = [
        snippet("train", "aachen", 0, 0..=29, 19, &CITYSCAPES_IDS_TRAIN[..]),
        snippet("train", "aachen", 1, 15..=19, 19, &CITYSCAPES_IDS_TRAIN),
        snippet("val", "frankfurt", 0, 290..=294, 294, &CITYSCAPES_IDS_OTHER),
        snippet("test", "berlin", 0, 15..=19, 19, &CITYSCAPES_IDS_OTHER),
    ];
    for s in &snippets {
        write_cityscapes(root, s)?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Breaking things
// ---------------------------------------------------------------------------------------

/// How [`damage`] breaks a file or folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Damage {
    /// Replace the file with bytes that are no image.
    Corrupt,
    /// Cut the file to a third of its length.
    Truncate,
    /// Rewrite the image cropped to [`RESIZED`] (values unchanged), so that it no longer
    /// matches its frame or label.
    Resize,
    /// Set the first channel (red, or the only one) of [`BAD_PIXEL`] to this value.
    Value(u8),
    /// Delete the file.
    Remove,
    /// Delete every file in the folder (`path` is a folder), leaving it empty.
    Empty,
}

/// Breaks the file (or folder) at `path` in the way `how` says.
pub fn damage(path: &Path, how: Damage) -> io::Result<()> {
    match how {
        Damage::Corrupt => fs::write(path, b"this is not an image, whatever its name says\n"),
        Damage::Truncate => {
            let bytes = fs::read(path)?;
            fs::write(path, &bytes[..bytes.len() / 3])
        }
        Damage::Resize => {
            let img = image::open(path).map_err(img_err)?;
            save(&img.crop_imm(0, 0, RESIZED.0, RESIZED.1), path)
        }
        Damage::Value(v) => {
            let mut img = image::open(path).map_err(img_err)?;
            let (x, y) = BAD_PIXEL;
            match &mut img {
                DynamicImage::ImageLuma8(g) => g.get_pixel_mut(x, y).0[0] = v,
                DynamicImage::ImageRgb8(c) => c.get_pixel_mut(x, y).0[0] = v,
                DynamicImage::ImageRgba8(c) => c.get_pixel_mut(x, y).0[0] = v,
                other => {
                    return Err(io::Error::other(format!(
                        "{}: cannot set a value in a {:?} image",
                        path.display(),
                        other.color()
                    )))
                }
            }
            save(&img, path)
        }
        Damage::Remove => fs::remove_file(path),
        Damage::Empty => {
            for entry in fs::read_dir(path)? {
                let p = entry?.path();
                if p.is_dir() {
                    fs::remove_dir_all(&p)?;
                } else {
                    fs::remove_file(&p)?;
                }
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("advent-fixtures-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        dir
    }

    fn bytes_of_tree(root: &Path) -> Vec<(String, Vec<u8>)> {
        let mut out = Vec::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                    out.push((rel, fs::read(&p).unwrap()));
                }
            }
        }
        out.sort();
        out
    }

    fn check_deterministic(name: &str, write: fn(&Path) -> io::Result<()>, files: usize) {
        let (a, b) = (tmp(&format!("{name}-a")), tmp(&format!("{name}-b")));
        write(&a).unwrap();
        write(&b).unwrap();
        let (ta, tb) = (bytes_of_tree(&a), bytes_of_tree(&b));
        assert_eq!(ta.len(), files, "{name}: file count");
        assert!(ta == tb, "{name}: two writes differ");
        fs::remove_dir_all(&a).unwrap();
        fs::remove_dir_all(&b).unwrap();
    }

    #[test]
    fn fixtures_are_deterministic() {
        // CARLA: 2 files a frame, plus manifest (and weather.toml).
        check_deterministic("carla0913", carla_0913, 2 * 12 + 2);
        check_deterministic("carla0914", carla_0914, 2 * 2 + 1);
        check_deterministic("carlasplit", carla_split_folders, 2 * 8);
        check_deterministic("carlaflat", carla_flat, 2 * 5);
        // ApolloScape: jpg, _bin.png, _instanceIds.png a frame; 7 frames.
        check_deterministic("apollo", apollo, 3 * 7);
        check_deterministic("apollosplits", apollo_with_splits, 3 * 7 + 1);
        // Cityscapes: 45 frames, 4 annotated frames with 3 gtFine files each.
        check_deterministic("cityscapes", cityscapes, 45 + 4 * 3);
    }

    #[test]
    fn carla_semantic_has_the_tag_in_red() {
        let root = tmp("carla-red");
        write_carla_frame(&root, 3, &[7, 10]).unwrap();
        let img = image::open(root.join("semantic/000003.png")).unwrap().into_rgba8();
        assert_eq!(img.get_pixel(0, 0).0, [7, 0, 0, 255]);
        assert_eq!(img.get_pixel(1, 5).0, [10, 0, 0, 255]);
        assert_eq!(img.get_pixel(2, 0).0, [7, 0, 0, 255]);
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn damage_value_and_resize() {
        let root = tmp("damage");
        let p = root.join("l.png");
        save(&DynamicImage::ImageLuma8(stripes(&[1, 2])), &p).unwrap();
        damage(&p, Damage::Value(99)).unwrap();
        let img = image::open(&p).unwrap().into_luma8();
        assert_eq!(img.get_pixel(BAD_PIXEL.0, BAD_PIXEL.1).0[0], 99);
        assert_eq!(img.get_pixel(4, 3).0[0], 1);
        damage(&p, Damage::Resize).unwrap();
        assert_eq!(image::image_dimensions(&p).unwrap(), RESIZED);
        damage(&p, Damage::Truncate).unwrap();
        assert!(image::open(&p).is_err());
        fs::remove_dir_all(&root).unwrap();
    }
}
