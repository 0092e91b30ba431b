//! The project's figures, one drawing code for `cargo xtask ablate`, `advent-cli plot` and
//! the `curves.png` a training run keeps: curves against epoch (a mean with a ±1 std band
//! over seeds, one line per series, a legend), grids of images with titles, class legends
//! (a swatch and a name per class), tiles of figures, and PNG encoding with a text header.
//! Drawn with plotters into an RGB buffer.
//!
//! The one font is Ubuntu Light from the `epaint_default_fonts` crate, registered with
//! plotters at first use, so a figure is pixel-identical on any machine (no system fonts).

use std::sync::Once;

use image::RgbImage;
use plotters::prelude::*;

/// What can fail drawing or encoding a figure.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// plotters failed drawing.
    #[error("drawing a figure: {0}")]
    Draw(String),
    /// An image grid without cells.
    #[error("{0} has no cells")]
    NoCells(String),
    /// PNG encoding failed.
    #[error("encoding a PNG: {0}")]
    Png(#[from] png::EncodingError),
}

/// A result with a [`PlotError`].
pub type Result<T> = std::result::Result<T, PlotError>;

const FONT: &str = "sans-serif";

/// Line colours (matplotlib's tab10), distinct on white and in print.
const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT)
            .unwrap_or_else(|_| panic!("the bundled font parses"));
    });
}

/// One line of a figure: per epoch (1-based, in order), the mean and sample std over the
/// seeds that logged a value for it.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// The legend entry.
    pub name: String,
    /// `(epoch, mean, std)`; std 0 for a single seed.
    pub points: Vec<(f64, f64, f64)>,
    /// The most seeds behind a point.
    pub seeds: usize,
}

impl Series {
    /// The series `name` over several runs (seeds), each given as its `(epoch, value)`
    /// points; non-finite values are left out.
    pub fn over_seeds<R: IntoIterator<Item = (u64, f64)>>(name: &str, runs: impl IntoIterator<Item = R>) -> Series {
        let mut by_epoch: std::collections::BTreeMap<u64, Vec<f64>> = Default::default();
        for run in runs {
            for (epoch, v) in run {
                if v.is_finite() {
                    by_epoch.entry(epoch).or_default().push(v);
                }
            }
        }
        let seeds = by_epoch.values().map(Vec::len).max().unwrap_or(0);
        let points = by_epoch
            .into_iter()
            .map(|(e, v)| {
                let m = advent_metrics::MeanStd::of(&v).expect("at least one finite value an epoch");
                (e as f64, m.mean, m.std.unwrap_or(0.0))
            })
            .collect();
        Series { name: name.to_string(), points, seeds }
    }
}

/// Figure size in pixels.
const SIZE: (u32, u32) = (900, 520);

/// How the y axis of [`curves`] is scaled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    /// Percentages: from 0 at the lowest, padded by at least half a point, one decimal;
    /// the legend in the lower right against epoch (metrics rise), away from where the
    /// lines end against any other x.
    Percent,
    /// Any values (losses, learned scalars): the data's range padded by 8%, as many
    /// decimals as its span needs; the legend in the right-hand corner away from where the
    /// lines end.
    Auto,
}

/// A figure of `series` against epoch, titled `title`, the y axis labelled `y_label`.
pub fn curves(title: &str, y_label: &str, series: &[Series], axis: Axis) -> Result<RgbImage> {
    chart(title, None, y_label, series, axis)
}

/// A figure of `series` against any x (a severity level, say), labelled `x_label`: the x
/// axis spans the points' x values with two decimals (where [`curves`] counts epochs).
pub fn lines(title: &str, x_label: &str, y_label: &str, series: &[Series], axis: Axis) -> Result<RgbImage> {
    chart(title, Some(x_label), y_label, series, axis)
}

/// [`curves`] (`x_label` `None`: epochs from 1) or [`lines`].
fn chart(title: &str, x_label: Option<&str>, y_label: &str, series: &[Series], axis: Axis) -> Result<RgbImage> {
    register_font();
    let (w, h) = SIZE;
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let pts = series.iter().flat_map(|s| s.points.iter());
        let max_epoch = pts.clone().map(|p| p.0).fold(1.0, f64::max);
        let (x_lo, x_hi) = pts.clone().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let x_pad = if x_hi > x_lo { 0.04 * (x_hi - x_lo) } else { 0.5 };
        let (x_range, x_desc, x_ticks, x_decimals) = match x_label {
            None => (0.8..max_epoch + 0.2, "epoch", max_epoch.min(20.0) as usize + 1, 0),
            Some(l) if x_lo.is_finite() => (x_lo - x_pad..x_hi + x_pad, l, 11, 2),
            Some(l) => (0.0..1.0, l, 11, 2),
        };
        let (lo, hi) =
            pts.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.1 - p.2), hi.max(p.1 + p.2)));
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        // The legend in the right-hand corner the lines end farther from.
        let ends: Vec<f64> = series.iter().filter_map(|s| s.points.last().map(|p| p.1)).collect();
        let high = ends.iter().sum::<f64>() / ends.len().max(1) as f64 > (lo + hi) / 2.0;
        let away = if high { SeriesLabelPosition::LowerRight } else { SeriesLabelPosition::UpperRight };
        let (y_range, decimals, legend) = match axis {
            Axis::Percent => {
                let pad = ((hi - lo) * 0.08).max(0.5);
                // Curves against epoch keep the lower right (metrics rise as training goes on).
                let corner = if x_label.is_none() { SeriesLabelPosition::LowerRight } else { away };
                ((lo - pad).max(0.0)..hi + pad, 1, corner)
            }
            Axis::Auto => {
                let pad = ((hi - lo) * 0.08).max(lo.abs().max(hi.abs()) * 0.02).max(1e-9);
                let span = hi - lo + 2.0 * pad;
                let decimals = (2.0 - span.log10().floor()).clamp(0.0, 6.0) as usize;
                (lo - pad..hi + pad, decimals, away)
            }
        };
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 21))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(x_range, y_range)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_label)
            .label_style((FONT, 15))
            .axis_desc_style((FONT, 17))
            .x_labels(x_ticks)
            .x_label_formatter(&|x| format!("{x:.x_decimals$}"))
            .y_label_formatter(&|y| format!("{y:.decimals$}"))
            .draw()
            .map_err(draw_err)?;
        for (i, s) in series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()].to_rgba();
            if s.points.iter().any(|p| p.2 > 0.0) {
                let mut band: Vec<(f64, f64)> = s.points.iter().map(|p| (p.0, p.1 + p.2)).collect();
                band.extend(s.points.iter().rev().map(|p| (p.0, p.1 - p.2)));
                chart.draw_series(std::iter::once(Polygon::new(band, color.mix(0.18).filled()))).map_err(draw_err)?;
            }
            chart
                .draw_series(LineSeries::new(s.points.iter().map(|p| (p.0, p.1)), color.stroke_width(2)))
                .map_err(draw_err)?
                .label(s.name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(3)));
            chart.draw_series(s.points.iter().map(|p| Circle::new((p.0, p.1), 3, color.filled()))).map_err(draw_err)?;
        }
        chart
            .configure_series_labels()
            .position(legend)
            .label_font((FONT, 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    Ok(RgbImage::from_raw(w, h, buf).expect("the buffer is w × h × 3"))
}

/// A grid of images with column titles and row titles: `cells[r][c]`, all of one size.
pub fn image_grid(title: &str, columns: &[String], rows: &[(String, Vec<RgbImage>)]) -> Result<RgbImage> {
    register_font();
    let (cw, ch) = rows
        .first()
        .and_then(|r| r.1.first())
        .map(|i| (i.width(), i.height()))
        .ok_or_else(|| PlotError::NoCells(format!("the grid `{title}`")))?;
    let (left, top, gap) = (190u32, 64u32, 4u32);
    let w = left + columns.len() as u32 * (cw + gap);
    let h = top + rows.len() as u32 * (ch + gap);
    let mut img = RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    for (r, (_, cells)) in rows.iter().enumerate() {
        for (c, cell) in cells.iter().enumerate() {
            let resized;
            let cell = if (cell.width(), cell.height()) == (cw, ch) {
                cell
            } else {
                resized = image::imageops::resize(cell, cw, ch, image::imageops::FilterType::Nearest);
                &resized
            };
            image::imageops::replace(
                &mut img,
                cell,
                (left + c as u32 * (cw + gap)) as i64,
                (top + r as u32 * (ch + gap)) as i64,
            );
        }
    }
    let mut buf = img.into_raw();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let style = TextStyle::from((FONT, 17)).color(&BLACK);
        root.draw(&Text::new(title.to_string(), (8, 6), (FONT, 20))).map_err(draw_err)?;
        for (c, name) in columns.iter().enumerate() {
            root.draw(&Text::new(
                name.clone(),
                ((left + c as u32 * (cw + gap) + 4) as i32, (top - 24) as i32),
                style.clone(),
            ))
            .map_err(draw_err)?;
        }
        for (r, (name, _)) in rows.iter().enumerate() {
            let y = (top + r as u32 * (ch + gap) + ch / 2) as i32 - 18;
            // Long condition names (mixtures) on two lines, split at the `+`.
            for (k, part) in name.split_inclusive('+').enumerate() {
                root.draw(&Text::new(part.to_string(), (6, y + 20 * k as i32), style.clone())).map_err(draw_err)?;
            }
        }
        root.present().map_err(draw_err)?;
    }
    Ok(RgbImage::from_raw(w, h, buf).expect("the buffer is w × h × 3"))
}

/// `images` laid out left to right, top to bottom, `columns` a row, on white; each cell as
/// large as the largest image.
pub fn tile(images: &[RgbImage], columns: usize) -> Result<RgbImage> {
    let cw = images.iter().map(RgbImage::width).max().ok_or_else(|| PlotError::NoCells("the tiling".into()))?;
    let ch = images.iter().map(RgbImage::height).max().unwrap_or(0);
    let columns = columns.clamp(1, images.len());
    let rows = images.len().div_ceil(columns);
    let mut out = RgbImage::from_pixel(cw * columns as u32, ch * rows as u32, image::Rgb([255, 255, 255]));
    for (i, img) in images.iter().enumerate() {
        let (x, y) = ((i % columns) as u32 * cw, (i / columns) as u32 * ch);
        image::imageops::replace(&mut out, img, x as i64, y as i64);
    }
    Ok(out)
}

/// A legend of classes: a swatch of each colour and its name, in rows `width` pixels wide.
pub fn legend(entries: &[(String, [u8; 3])], width: u32) -> Result<RgbImage> {
    register_font();
    let (cell_w, cell_h, swatch) = (170u32, 26u32, 18u32);
    let per_row = (width / cell_w).max(1) as usize;
    let rows = entries.len().div_ceil(per_row).max(1) as u32;
    let (w, h) = (width.max(cell_w), rows * cell_h + 8);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let style = TextStyle::from((FONT, 15)).color(&BLACK);
        for (i, (name, [r, g, b])) in entries.iter().enumerate() {
            let x = 6 + (i % per_row) as i32 * cell_w as i32;
            let y = 4 + (i / per_row) as i32 * cell_h as i32;
            let corner = (x + swatch as i32, y + swatch as i32);
            root.draw(&Rectangle::new([(x, y), corner], RGBColor(*r, *g, *b).filled())).map_err(draw_err)?;
            root.draw(&Rectangle::new([(x, y), corner], BLACK.stroke_width(1))).map_err(draw_err)?;
            root.draw(&Text::new(name.clone(), (x + swatch as i32 + 6, y + 1), style.clone())).map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
    }
    Ok(RgbImage::from_raw(w, h, buf).expect("the buffer is w × h × 3"))
}

fn draw_err<E: std::fmt::Debug>(e: E) -> PlotError {
    PlotError::Draw(format!("{e:?}"))
}

/// `img` as PNG bytes, with `header` in an iTXt chunk keyed `Description`.
pub fn encode_png(img: &RgbImage, header: &str) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, img.width(), img.height());
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.add_itxt_chunk("Description".to_string(), header.to_string())?;
        let mut writer = enc.write_header()?;
        writer.write_image_data(img.as_raw())?;
        writer.finish()?;
    }
    Ok(bytes)
}
