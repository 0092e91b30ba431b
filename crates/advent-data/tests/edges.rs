//! Tests of the BASeg data functions (`advent_data::edges`, `advent_data::boundary`): Canny
//! and boundary maps of hand-made images worked out on paper from the Sobel values and the
//! distances; the distance transform and the boundary map against brute-force searches
//! written here on seeded random masks; and exact equality with OpenCV's `cv2.Canny` and
//! the reference's scipy-based `onehot_to_binary_edges` on the fixtures that
//! `data-fixtures/make_edges_fixture.py` writes into `data-fixtures/edges/`.

use std::path::PathBuf;

use advent_data::batch::{normalise, Planes, IMAGENET_MEAN, IMAGENET_STD};
use advent_data::boundary::{binary_boundaries, boundary_targets, squared_distance_transform};
use advent_data::edges::{canny, canny_normalised};
use advent_data::rng::SplitMix64;
use candle_core::{Device, Tensor};

/// The devices to run tensor cases on: the CPU, and the first GPU where there is one.
fn devices() -> Vec<Device> {
    #[cfg(feature = "cuda")]
    if let Ok(d) = Device::new_cuda(0) {
        return vec![Device::Cpu, d];
    }
    vec![Device::Cpu]
}

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data-fixtures/edges").join(name)
}

/// An RGB fixture as (interleaved bytes, width, height).
fn read_rgb(name: &str) -> (Vec<u8>, usize, usize) {
    let img = image::open(fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}")).into_rgb8();
    let (w, h) = img.dimensions();
    (img.into_raw(), w as usize, h as usize)
}

/// A grey fixture as (bytes, width, height).
fn read_luma(name: &str) -> (Vec<u8>, usize, usize) {
    let img = image::open(fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}")).into_luma8();
    let (w, h) = img.dimensions();
    (img.into_raw(), w as usize, h as usize)
}

/// A `height × width` grey map (one value per pixel) as RGB with every channel equal.
fn grey_rgb(v: &[u8]) -> Vec<u8> {
    v.iter().flat_map(|&g| [g, g, g]).collect()
}

/// Asserts two maps are equal, showing both as character grids where they are not.
fn assert_map(got: &[u8], want: &[u8], width: usize, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    if got != want {
        let grid = |m: &[u8]| {
            m.chunks(width)
                .map(|r| r.iter().map(|&v| if v != 0 { '#' } else { '.' }).collect::<String>())
                .collect::<Vec<_>>()
                .join("\n")
        };
        let bad = got.iter().zip(want).filter(|(g, w)| g != w).count();
        panic!("{what}: {bad} pixels differ\n got:\n{}\nwant:\n{}", grid(got), grid(want));
    }
}

/// A `height × width` map with 1 where `f(y, x)` holds.
fn map(width: usize, height: usize, on: u8, f: impl Fn(usize, usize) -> bool) -> Vec<u8> {
    (0..height).flat_map(|y| (0..width).map(move |x| (y, x))).map(|(y, x)| if f(y, x) { on } else { 0 }).collect()
}

// ---------------------------------------------------------------------------------------
// Canny by hand.

/// Canny of a grey `width × height` image `f(y, x)` (all channels equal) with `low`, `high`
/// against the map where `edge(y, x)` holds.
fn check_canny(
    width: usize,
    height: usize,
    f: impl Fn(usize, usize) -> u8,
    (low, high): (f64, f64),
    edge: impl Fn(usize, usize) -> bool,
) {
    let grey: Vec<u8> = (0..height).flat_map(|y| (0..width).map(move |x| (y, x))).map(|(y, x)| f(y, x)).collect();
    let got = canny(&grey_rgb(&grey), width, height, low, high);
    assert_map(&got, &map(width, height, 255, edge), width, &format!("canny {width}x{height} ({low}, {high})"));
}

#[test]
fn canny_flat_image_has_no_edges() {
    for v in [0, 1, 128, 255] {
        check_canny(8, 6, |_, _| v, (10.0, 100.0), |_, _| false);
        check_canny(8, 6, |_, _| v, (0.0, 0.0), |_, _| false);
    }
    assert!(canny(&[], 0, 0, 10.0, 100.0).is_empty());
    assert!(canny(&[], 0, 5, 10.0, 100.0).is_empty());
}

// A vertical step 0 | 100 between columns 3 and 4. Sobel dx = (I(x+1) − I(x−1)) · (1 + 2 + 1)
// is 400 in columns 3 and 4, 0 elsewhere, dy = 0 (the replicated border keeps it 0 in the
// first and last rows too). The gradient is horizontal, so a pixel survives when its
// magnitude is > its left neighbour's and >= its right neighbour's: column 3 (400 > 0,
// 400 >= 400) does, column 4 (400 > 400 fails) does not. 400 > 100: a strong edge.
#[test]
fn canny_vertical_step_marks_the_column_before_it() {
    check_canny(8, 6, |_, x| if x >= 4 { 100 } else { 0 }, (10.0, 100.0), |_, x| x == 3);
    // The step down gives the same column: only |dx| enters.
    check_canny(8, 6, |_, x| if x >= 4 { 0 } else { 100 }, (10.0, 100.0), |_, x| x == 3);
}

// The same rule in the other direction: dy is 400 in rows 2 and 3, the gradient vertical,
// row 2 survives (400 > 0 above, 400 >= 400 below).
#[test]
fn canny_horizontal_step_marks_the_row_before_it() {
    check_canny(7, 7, |y, _| if y >= 3 { 200 } else { 20 }, (10.0, 100.0), |y, _| y == 2);
}

// A step between columns 0 and 1: dx of column 0 is (I(1) − I(0), replicated) · 4 = 400,
// of column 1 also 400. Column 0 survives against the zero magnitude outside the image.
#[test]
fn canny_step_at_the_border() {
    check_canny(5, 4, |_, x| if x >= 1 { 100 } else { 0 }, (10.0, 100.0), |_, x| x == 0);
}

// A step 0 | 20 has magnitude 80. Thresholds are floored and compared strictly: 80 > 79
// (79.9 floored) is strong; 80 > 80 is not, and with no strong pixel nothing is an edge;
// 80 > 80 fails as a low threshold too. Thresholds given the wrong way round are swapped.
#[test]
fn canny_thresholds_are_floored_strict_and_swapped() {
    let step = |_: usize, x: usize| if x >= 4 { 20 } else { 0 };
    check_canny(8, 6, step, (10.0, 100.0), |_, _| false);
    check_canny(8, 6, step, (10.0, 79.9), |_, x| x == 3);
    check_canny(8, 6, step, (79.9, 10.0), |_, x| x == 3);
    check_canny(8, 6, step, (10.0, 80.0), |_, _| false);
    check_canny(8, 6, step, (80.0, 80.0), |_, _| false);
    check_canny(8, 6, step, (79.0, 79.0), |_, x| x == 3);
}

// The magnitude is taken from the strongest channel: a step in green alone is found as
// the same step in every channel is, and a weaker step in red beside a strong one in blue
// is decided by blue.
#[test]
fn canny_takes_the_strongest_channel() {
    let (w, h) = (8, 6);
    let img = |r: u8, g: u8, b: u8| -> Vec<u8> {
        (0..h * w).flat_map(|i| if i % w >= 4 { [r, g, b] } else { [0, 0, 0] }).collect()
    };
    let col3 = map(w, h, 255, |_, x| x == 3);
    assert_map(&canny(&img(0, 100, 0), w, h, 10.0, 100.0), &col3, w, "green step");
    assert_map(&canny(&img(20, 0, 100), w, h, 10.0, 100.0), &col3, w, "weak red, strong blue");
    assert_map(&canny(&img(20, 20, 20), w, h, 10.0, 100.0), &[0; 48], w, "weak everywhere");
}

// ---------------------------------------------------------------------------------------
// Canny against OpenCV.

#[test]
fn canny_matches_opencv_fixtures() {
    for i in 0..3 {
        let (rgb, w, h) = read_rgb(&format!("img{i}.png"));
        let (want, ww, wh) = read_luma(&format!("canny{i}.png"));
        assert_eq!((w, h), (ww, wh));
        assert_map(&canny(&rgb, w, h, 10.0, 100.0), &want, w, &format!("cv2.Canny(img{i}, 10, 100)"));
        assert!(want.iter().filter(|&&v| v == 255).count() > 50, "img{i}: too few edges to test anything");
    }
    let (rgb, w, h) = read_rgb("img0.png");
    let (want, _, _) = read_luma("canny0_swapped.png");
    assert_map(&canny(&rgb, w, h, 120.9, 30.5), &want, w, "cv2.Canny(img0, 120.9, 30.5)");
}

// ---------------------------------------------------------------------------------------
// canny_normalised.

/// A seeded RGB image with smooth areas and steps.
fn random_rgb(w: usize, h: usize, seed: u64) -> Vec<u8> {
    let mut rng = SplitMix64::new(&[seed]);
    let base: [f64; 3] = [rng.range(0.0, 255.0), rng.range(0.0, 255.0), rng.range(0.0, 255.0)];
    let (cx, cy, r) = (rng.range(0.0, w as f64), rng.range(0.0, h as f64), rng.range(2.0, w as f64 / 2.0));
    let mut out = Vec::with_capacity(3 * w * h);
    for y in 0..h {
        for x in 0..w {
            let inside = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2) < r * r;
            for (c, b) in base.iter().enumerate() {
                let v = b + if inside { 60.0 } else { 0.0 } + (x * (c + 1)) as f64 * 0.7 + rng.range(-3.0, 3.0);
                out.push(v.clamp(0.0, 255.0) as u8);
            }
        }
    }
    out
}

/// Planar `(3, h, w)` f32 of an interleaved RGB image, normalised as the batcher does.
fn normalised_planes(rgb: &[u8], w: usize, h: usize) -> Vec<f32> {
    let mut data = vec![0f32; 3 * h * w];
    for (p, px) in rgb.chunks(3).enumerate() {
        for c in 0..3 {
            data[c * h * w + p] = f32::from(px[c]);
        }
    }
    let mut planes = Planes { height: h, width: w, data };
    normalise(&mut planes, IMAGENET_MEAN, IMAGENET_STD);
    planes.data
}

#[test]
fn canny_normalised_matches_canny_of_the_bytes() -> candle_core::Result<()> {
    let (w, h) = (23, 17);
    let mut images: Vec<Vec<u8>> = (0..3).map(|s| random_rgb(w, h, 100 + s)).collect();
    // Every byte value, so that de-normalisation must round each of them back exactly.
    images.push((0..3 * w * h).map(|i| (i * 7 % 256) as u8).collect());
    // And the OpenCV fixture (cropped to the same size), whose edges are known to be right.
    let (fx, fw, _) = read_rgb("img0.png");
    images.push((0..h).flat_map(|y| fx[3 * y * fw..3 * (y * fw + w)].to_vec()).collect());
    let planes: Vec<f32> = images.iter().flat_map(|img| normalised_planes(img, w, h)).collect();
    for dev in devices() {
        let x = Tensor::from_vec(planes.clone(), (images.len(), 3, h, w), &dev)?;
        let e = canny_normalised(&x, IMAGENET_MEAN, IMAGENET_STD, 10.0, 100.0)?;
        assert_eq!(e.dims(), &[images.len(), 1, h, w]);
        assert!(e.device().same_device(&dev));
        let got = e.flatten_all()?.to_vec1::<f32>()?;
        for (i, img) in images.iter().enumerate() {
            let want: Vec<f32> = canny(img, w, h, 10.0, 100.0).into_iter().map(f32::from).collect();
            assert_eq!(&got[i * h * w..(i + 1) * h * w], &want[..], "image {i} on {dev:?}");
            assert!(want.iter().all(|&v| v == 0.0 || v == 255.0));
        }
        assert!(got.contains(&255.0), "no edges at all: the test checks nothing");
        // A batch that is not (B, 3, H, W) is an error, not a panic.
        assert!(canny_normalised(&x.narrow(1, 0, 2)?, IMAGENET_MEAN, IMAGENET_STD, 10.0, 100.0).is_err());
        // The map comes back in the batch's dtype.
        let e64 = canny_normalised(&x.to_dtype(candle_core::DType::F64)?, IMAGENET_MEAN, IMAGENET_STD, 10.0, 100.0)?;
        assert_eq!(e64.dtype(), candle_core::DType::F64);
        assert_eq!(e64.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?, got);
    }
    Ok(())
}

// Values outside the 0..=255 scale are clamped, not wrapped.
#[test]
fn canny_normalised_clamps() -> candle_core::Result<()> {
    let (w, h) = (8, 6);
    // Left half far below 0, right half far above 255 once de-normalised: a 0 | 255 step.
    let planes: Vec<f32> = (0..3 * w * h).map(|i| if i % w >= 4 { 50.0 } else { -50.0 }).collect();
    let x = Tensor::from_vec(planes, (1, 3, h, w), &Device::Cpu)?;
    let got = canny_normalised(&x, IMAGENET_MEAN, IMAGENET_STD, 10.0, 100.0)?.flatten_all()?.to_vec1::<f32>()?;
    let step: Vec<u8> = (0..w * h).map(|i| if i % w >= 4 { 255 } else { 0 }).collect();
    let want: Vec<f32> = canny(&grey_rgb(&step), w, h, 10.0, 100.0).into_iter().map(f32::from).collect();
    assert_eq!(got, want);
    assert_eq!(got.iter().filter(|&&v| v == 255.0).count(), h);
    Ok(())
}

// ---------------------------------------------------------------------------------------
// The distance transform.

/// For each `true` pixel the squared distance to the nearest `false` one, by trying all.
fn brute_sq_distance(mask: &[bool], w: usize, h: usize) -> Vec<f64> {
    (0..h * w)
        .map(|p| {
            if !mask[p] {
                return 0.0;
            }
            let (py, px) = (p / w, p % w);
            (0..h * w)
                .filter(|&q| !mask[q])
                .map(|q| {
                    let (dy, dx) = ((q / w) as f64 - py as f64, (q % w) as f64 - px as f64);
                    dy * dy + dx * dx
                })
                .fold(f64::INFINITY, f64::min)
        })
        .collect()
}

#[test]
fn distance_transform_by_hand() {
    // One background pixel in the middle of a 5×3 mask.
    let mut m = vec![true; 15];
    m[7] = false;
    #[rustfmt::skip]
    let want = [5.0, 2.0, 1.0, 2.0, 5.0,
                4.0, 1.0, 0.0, 1.0, 4.0,
                5.0, 2.0, 1.0, 2.0, 5.0];
    assert_eq!(squared_distance_transform(&m, 5, 3), want);
    // No background pixel: infinite everywhere (scipy would answer otherwise).
    assert!(squared_distance_transform(&[true; 6], 3, 2).iter().all(|d| d.is_infinite()));
    assert_eq!(squared_distance_transform(&[false; 6], 2, 3), [0.0; 6]);
    assert!(squared_distance_transform(&[], 0, 4).is_empty());
}

#[test]
fn distance_transform_matches_brute_force() {
    let mut rng = SplitMix64::new(&[7]);
    for case in 0..200 {
        let (w, h) = (1 + rng.below(24), 1 + rng.below(24));
        // From nearly all background to nearly none, and sometimes none at all.
        let p = [0.3, 0.8, 0.97, 0.995, 1.0][case % 5];
        let mask: Vec<bool> = (0..w * h).map(|_| rng.f64() < p).collect();
        let got = squared_distance_transform(&mask, w, h);
        assert_eq!(got, brute_sq_distance(&mask, w, h), "case {case}: {w}x{h}");
    }
}

// ---------------------------------------------------------------------------------------
// Boundaries by hand.

fn check_boundaries(labels: &[u8], w: usize, classes: usize, radius: f64, want: impl Fn(usize, usize) -> bool) {
    let h = labels.len() / w;
    let got = binary_boundaries(labels, w, h, classes, radius);
    assert_map(&got, &map(w, h, 1, want), w, &format!("{w}x{h}, {classes} classes, radius {radius}"));
}

// A 9×9 map of class 0 with a one-pixel stripe of class 1 in column 4. Radius 1: the stripe
// and its two neighbour columns, and the outer ring, 1 from the zero padding. Radius 2:
// columns 2..=6 and a ring two wide. Radius 1.5 reaches no further than 1 along an axis.
#[test]
fn boundary_of_a_one_pixel_stripe() {
    let labels = map(9, 9, 1, |_, x| x == 4);
    let frame = |y: usize, x: usize, r: usize| y < r || x < r || y >= 9 - r || x >= 9 - r;
    check_boundaries(&labels, 9, 2, 1.0, |y, x| x.abs_diff(4) <= 1 || frame(y, x, 1));
    check_boundaries(&labels, 9, 2, 1.5, |y, x| x.abs_diff(4) <= 1 || frame(y, x, 1));
    check_boundaries(&labels, 9, 2, 2.0, |y, x| x.abs_diff(4) <= 2 || frame(y, x, 2));
    // Below 1 no two pixels are close enough.
    check_boundaries(&labels, 9, 2, 0.9, |_, _| false);
}

// A single class everywhere: only the frame within radius of the padding. √2 ≈ 1.41 also
// reaches the padding diagonally, which is still the outer ring.
#[test]
fn boundary_of_one_class_is_the_frame() {
    let labels = vec![2u8; 7 * 6];
    check_boundaries(&labels, 7, 3, 1.0, |y, x| y == 0 || x == 0 || y == 5 || x == 6);
    check_boundaries(&labels, 7, 3, 2.0_f64.sqrt(), |y, x| y == 0 || x == 0 || y == 5 || x == 6);
    check_boundaries(&labels, 7, 3, 2.0, |y, x| y <= 1 || x <= 1 || y >= 4 || x >= 5);
}

// An ignore block (rows and columns 3..=7) in an 11×11 map of class 0, radius 1: the frame,
// the block's own outer ring (ignore pixels next to class 0) and the class-0 pixels next to
// it; the inside of the block is ignore next to ignore. Any label >= num_classes is the
// same as 255.
#[test]
fn boundary_around_ignore_pixels() {
    let block = |y: usize, x: usize| (3..=7).contains(&y) && (3..=7).contains(&x);
    let want = |y: usize, x: usize| {
        if block(y, x) {
            y == 3 || y == 7 || x == 3 || x == 7
        } else {
            let beside = ((3..=7).contains(&y) && (x == 2 || x == 8)) || ((3..=7).contains(&x) && (y == 2 || y == 8));
            beside || y == 0 || x == 0 || y == 10 || x == 10
        }
    };
    for ignore in [255, 200, 1] {
        let labels = map(11, 11, ignore, block);
        check_boundaries(&labels, 11, 1, 1.0, want);
    }
    // All ignore: nothing at radius 2 (ignore and padding are both "no class").
    check_boundaries(&[255; 30], 6, 4, 2.0, |_, _| false);
}

// scipy's transform of an all-ones array (the complement of a class with no pixel) is the
// distance to the padded point (-1, 0), i.e. √((y + 2)² + (x + 1)²) from crop pixel (y, x):
// at radius 3 that reaches (0, 0) (√5) and (0, 1) (√8) but not (1, 0) (√10) or (0, 2)
// (√13). Only ignore pixels far from any class show it; radius 2 < √5 shows nothing.
#[test]
fn boundary_keeps_scipys_absent_class_artefact() {
    check_boundaries(&[255; 30], 6, 1, 3.0, |y, x| y == 0 && x <= 1);
    check_boundaries(&[255; 30], 6, 1, 2.0, |_, _| false);
    // radius √13: also (0, 2) and (1, 1) (√13), not (1, 2) (√18) or (2, 0) (√17).
    check_boundaries(&[255; 30], 6, 1, 13f64.sqrt(), |y, x| (y == 0 && x <= 2) || (y == 1 && x <= 1));
    // No class absent: no artefact.
    let mut labels = vec![255u8; 8 * 8];
    labels[63] = 0;
    check_boundaries(&labels, 8, 1, 3.0, |y, x| (y as f64 - 7.0).hypot(x as f64 - 7.0) <= 3.0);
    check_boundaries(&labels, 8, 2, 3.0, |y, x| (y == 0 && x <= 1) || (y as f64 - 7.0).hypot(x as f64 - 7.0) <= 3.0);
}

// ---------------------------------------------------------------------------------------
// Boundaries against a brute-force search.

/// Seeded label map with blobs of `0..classes + 1` (the last one outside the class range),
/// stripes and ignore patches.
fn random_labels(w: usize, h: usize, classes: usize, rng: &mut SplitMix64) -> Vec<u8> {
    let mut lab = vec![rng.below(classes) as u8; w * h];
    for _ in 0..rng.below(8) {
        let (cy, cx) = (rng.range(0.0, h as f64), rng.range(0.0, w as f64));
        let (ry, rx) = (rng.range(0.5, h as f64 / 2.0), rng.range(0.5, w as f64 / 2.0));
        let v = match rng.below(6) {
            0 => 255,
            1 => classes as u8 + 1,
            _ => rng.below(classes) as u8,
        };
        for y in 0..h {
            for x in 0..w {
                if ((y as f64 - cy) / ry).powi(2) + ((x as f64 - cx) / rx).powi(2) <= 1.0 {
                    lab[y * w + x] = v;
                }
            }
        }
    }
    if rng.chance(0.5) {
        let x = rng.below(w);
        let v = rng.below(classes) as u8;
        (0..h).for_each(|y| lab[y * w + x] = v);
    }
    lab
}

/// The boundary rule, by trying every pixel of the padded grid: p is on a boundary iff a
/// pixel q of another class (padding and labels >= classes being "no class") lies within
/// `radius`; and, scipy's artefact, where some class is absent, pixels within `radius` of
/// the padded point (-1, 0).
fn brute_boundaries(labels: &[u8], w: usize, h: usize, classes: usize, radius: f64) -> Vec<u8> {
    let class = |y: i64, x: i64| -> Option<u8> {
        if y < 0 || x < 0 || y >= h as i64 || x >= w as i64 {
            return None;
        }
        Some(labels[y as usize * w + x as usize]).filter(|&l| usize::from(l) < classes)
    };
    let absent = (0..classes).any(|c| !labels.iter().any(|&l| usize::from(l) == c));
    let mut out = vec![0u8; w * h];
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let mine = class(y, x);
            let near = (-1..=h as i64).any(|qy| {
                (-1..=w as i64).any(|qx| {
                    let d = ((qy - y).pow(2) as f64 + (qx - x).pow(2) as f64).sqrt();
                    d <= radius && class(qy, qx) != mine
                })
            });
            let artefact = absent && (((y + 2).pow(2) + (x + 1).pow(2)) as f64).sqrt() <= radius;
            out[y as usize * w + x as usize] = u8::from(near || artefact);
        }
    }
    out
}

#[test]
fn boundaries_match_brute_force() {
    let mut rng = SplitMix64::new(&[11]);
    for case in 0..120 {
        let (w, h) = (1 + rng.below(20), 1 + rng.below(20));
        let classes = 1 + rng.below(5);
        let radius = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.2][case % 7];
        let labels = random_labels(w, h, classes, &mut rng);
        let got = binary_boundaries(&labels, w, h, classes, radius);
        let want = brute_boundaries(&labels, w, h, classes, radius);
        assert_map(&got, &want, w, &format!("case {case}: {w}x{h}, {classes} classes, radius {radius}"));
    }
}

// ---------------------------------------------------------------------------------------
// Boundaries against the reference (scipy).

#[test]
fn boundaries_match_reference_fixtures() -> candle_core::Result<()> {
    for i in 0..3 {
        let (labels, w, h) = read_luma(&format!("label{i}.png"));
        for (classes, radius, name) in [(6, 2.0, "r2"), (19, 3.0, "r3")] {
            let (want, ww, wh) = read_luma(&format!("bound{i}_{name}.png"));
            assert_eq!((w, h), (ww, wh));
            let what = format!("onehot_to_binary_edges(label{i}, {radius}, {classes})");
            assert_map(&binary_boundaries(&labels, w, h, classes, radius), &want, w, &what);
            // The batched form, on every device, from u32 labels.
            for dev in devices() {
                let lab: Vec<u32> = labels.iter().map(|&l| u32::from(l)).collect();
                let t = Tensor::from_vec([lab.clone(), lab].concat(), (2, h, w), &dev)?;
                let b = boundary_targets(&t, classes, radius)?;
                assert_eq!(b.dims(), &[2, 1, h, w]);
                assert!(b.device().same_device(&dev));
                let got = b.flatten_all()?.to_vec1::<f32>()?;
                let want_f: Vec<f32> = want.iter().map(|&v| f32::from(v)).collect();
                assert_eq!(&got[..h * w], &want_f[..], "{what}, batched on {dev:?}");
                assert_eq!(&got[h * w..], &want_f[..], "{what}, batched on {dev:?}, second map");
            }
        }
    }
    Ok(())
}

#[test]
fn boundary_targets_rejects_float_labels() -> candle_core::Result<()> {
    let t = Tensor::zeros((1, 3, 3), candle_core::DType::F32, &Device::Cpu)?;
    assert!(boundary_targets(&t, 2, 2.0).is_err());
    assert!(boundary_targets(&t.squeeze(0)?.to_dtype(candle_core::DType::U32)?, 2, 2.0).is_err());
    Ok(())
}
