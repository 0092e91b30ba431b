//! The figures against hand computations: the seed statistics of a series, where tiles and
//! legend swatches land, which colours a curve figure uses, and the PNG's pixels and header
//! read back by an independent decoder.

use advent_plot::{curves, encode_png, image_grid, legend, tile, Axis, PlotError, Series};
use image::{Rgb, RgbImage};

/// matplotlib's tab10 blue, orange and green: the first three line colours.
const BLUE: [u8; 3] = [31, 119, 180];
const ORANGE: [u8; 3] = [255, 127, 14];
const GREEN: [u8; 3] = [44, 160, 44];

fn count(img: &RgbImage, c: [u8; 3]) -> usize {
    img.pixels().filter(|p| p.0 == c).count()
}

#[test]
fn over_seeds_is_the_mean_and_sample_std_per_epoch() {
    let s = Series::over_seeds("a", [vec![(1, 10.0), (2, 20.0)], vec![(1, 12.0), (2, f64::NAN)], vec![(1, 14.0)]]);
    assert_eq!(s.seeds, 3);
    // Epoch 1: 10, 12, 14 → mean 12, sample std 2. Epoch 2: the NaN is left out, one value.
    assert_eq!(s.points, vec![(1.0, 12.0, 2.0), (2.0, 20.0, 0.0)]);
}

#[test]
fn curves_draw_one_colour_a_series_and_the_same_pixels_twice() {
    let a = Series::over_seeds("a", [(1..=5).map(|e| (e, 10.0 * e as f64))]);
    let b = Series::over_seeds("b", [(1..=5).map(|e| (e, 50.0 - 5.0 * e as f64))]);
    let img = curves("t", "y", &[a.clone(), b.clone()], Axis::Percent).unwrap();
    assert_eq!(img.dimensions(), (900, 520));
    assert!(count(&img, BLUE) > 100 && count(&img, ORANGE) > 100, "both lines drawn");
    assert_eq!(count(&img, GREEN), 0, "no third series");
    assert_eq!(img, curves("t", "y", &[a, b], Axis::Percent).unwrap());
}

/// A learned step that shrinks from 1e-3 by 1e-5 an epoch, and a negative one: the auto axis
/// spans them (the percent axis would flatten the first to a line at 0).
#[test]
fn auto_axis_follows_small_and_negative_values() {
    let small = Series::over_seeds("eta", [(1..=6).map(|e| (e, 1e-3 - 1e-5 * e as f64))]);
    let img = curves("t", "η", std::slice::from_ref(&small), Axis::Auto).unwrap();
    // The line covers a good part of the plot's height: its pixels span many rows.
    let rows: std::collections::BTreeSet<u32> =
        img.enumerate_pixels().filter(|(_, _, p)| p.0 == BLUE).map(|(_, y, _)| y).collect();
    let span = rows.last().unwrap() - rows.first().unwrap();
    assert!(span > 200, "the line spans {span} rows of 520");
    let flat = curves("t", "η", &[small], Axis::Percent).unwrap();
    let flat_rows: std::collections::BTreeSet<u32> =
        flat.enumerate_pixels().filter(|(_, _, p)| p.0 == BLUE).map(|(_, y, _)| y).collect();
    assert!(flat_rows.last().unwrap() - flat_rows.first().unwrap() < 30);
    let neg = Series::over_seeds("alpha", [(1..=4).map(|e| (e, -2.0 + 0.1 * e as f64))]);
    assert!(count(&curves("t", "α", &[neg], Axis::Auto).unwrap(), BLUE) > 100);
}

#[test]
fn tile_places_images_row_by_row() {
    let a = RgbImage::from_pixel(4, 3, Rgb([1, 0, 0]));
    let b = RgbImage::from_pixel(2, 2, Rgb([2, 0, 0]));
    let c = RgbImage::from_pixel(4, 3, Rgb([3, 0, 0]));
    let t = tile(&[a, b, c], 2).unwrap();
    // Cells of 4×3, two a row, two rows.
    assert_eq!(t.dimensions(), (8, 6));
    assert_eq!(t.get_pixel(0, 0).0, [1, 0, 0]);
    assert_eq!(t.get_pixel(4, 0).0, [2, 0, 0]);
    assert_eq!(t.get_pixel(7, 2).0, [255, 255, 255], "b is smaller than its cell");
    assert_eq!(t.get_pixel(0, 3).0, [3, 0, 0]);
    assert_eq!(t.get_pixel(4, 3).0, [255, 255, 255], "the empty cell");
    assert!(matches!(tile(&[], 3), Err(PlotError::NoCells(_))));
}

#[test]
fn legend_has_a_swatch_of_each_colour_and_wraps() {
    let entries: Vec<(String, [u8; 3])> =
        [("Road", [128, 64, 128]), ("Sky", [70, 130, 180]), ("Car", [0, 0, 142])].map(|(n, c)| (n.into(), c)).into();
    let img = legend(&entries, 340).unwrap();
    // Two 170-pixel cells a row: two rows of 26 pixels and a margin of 8.
    assert_eq!(img.dimensions(), (340, 60));
    // Swatch interiors: 18×18 at (6 + 170·col, 4 + 26·row), one pixel of border.
    assert_eq!(img.get_pixel(6 + 9, 4 + 9).0, [128, 64, 128]);
    assert_eq!(img.get_pixel(176 + 9, 4 + 9).0, [70, 130, 180]);
    assert_eq!(img.get_pixel(6 + 9, 30 + 9).0, [0, 0, 142]);
    // The names are drawn: dark pixels right of the first swatch.
    let dark = (30..160).flat_map(|x| (4..22).map(move |y| (x, y))).filter(|&(x, y)| img.get_pixel(x, y).0[0] < 100);
    assert!(dark.count() > 20);
}

#[test]
fn image_grid_needs_cells() {
    assert!(matches!(image_grid("g", &[], &[]), Err(PlotError::NoCells(_))));
    let cell = RgbImage::from_pixel(8, 8, Rgb([9, 9, 9]));
    let g = image_grid("g", &["c".into()], &[("r".into(), vec![cell])]).unwrap();
    // 190 pixels of row titles, 64 of column titles, a gap of 4 after each cell.
    assert_eq!(g.dimensions(), (190 + 12, 64 + 12));
    assert_eq!(g.get_pixel(190 + 3, 64 + 3).0, [9, 9, 9]);
}

#[test]
fn png_keeps_pixels_and_header() {
    let mut img = RgbImage::new(3, 2);
    img.put_pixel(2, 1, Rgb([10, 20, 30]));
    let bytes = encode_png(&img, "made by a test").unwrap();
    let back = image::load_from_memory(&bytes).unwrap().into_rgb8();
    assert_eq!(back, img);
    let decoder = png::Decoder::new(std::io::Cursor::new(&bytes));
    let reader = decoder.read_info().unwrap();
    let text = &reader.info().utf8_text;
    assert_eq!(text.len(), 1);
    assert_eq!(text[0].keyword, "Description");
    assert_eq!(text[0].get_text().unwrap(), "made by a test");
}
