//! Figures: metric-against-epoch curves (the mean over seeds with a ±1 std band, one line
//! per row) and the qualitative grid of predictions, drawn with plotters into an RGB
//! buffer and written as PNG with the header in an iTXt chunk.
//!
//! The one font is Ubuntu Light from the `epaint_default_fonts` crate, registered with
//! plotters at first use, so a figure is pixel-identical on any machine (no system fonts).

use std::sync::Once;

use advent_train::EpochLog;
use anyhow::{anyhow, Result};
use image::RgbImage;
use plotters::prelude::*;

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
    /// The series `name` of the value `get` picks from each epoch of each run's `logs`.
    pub fn over_seeds<'a>(
        name: &str,
        runs: impl Iterator<Item = &'a [EpochLog]>,
        get: fn(&EpochLog) -> Option<f64>,
    ) -> Series {
        let mut by_epoch: std::collections::BTreeMap<u64, Vec<f64>> = Default::default();
        for logs in runs {
            for l in logs {
                if let Some(v) = get(l).filter(|v| v.is_finite()) {
                    by_epoch.entry(l.epoch).or_default().push(v);
                }
            }
        }
        let seeds = by_epoch.values().map(Vec::len).max().unwrap_or(0);
        let points = by_epoch
            .into_iter()
            .map(|(e, v)| {
                let m = advent_metrics::MeanStd::of(&v).expect("at least one finite value");
                (e as f64, m.mean, m.std.unwrap_or(0.0))
            })
            .collect();
        Series { name: name.to_string(), points, seeds }
    }
}

/// Figure size in pixels.
const SIZE: (u32, u32) = (900, 520);

/// A figure of `series` against epoch, titled `title`, the y axis labelled `y_label`.
pub fn curves(title: &str, y_label: &str, series: &[Series]) -> Result<RgbImage> {
    register_font();
    let (w, h) = SIZE;
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let pts = series.iter().flat_map(|s| s.points.iter());
        let max_epoch = pts.clone().map(|p| p.0).fold(1.0, f64::max);
        let (lo, hi) =
            pts.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.1 - p.2), hi.max(p.1 + p.2)));
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        let pad = ((hi - lo) * 0.08).max(0.5);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 21))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(0.8..max_epoch + 0.2, (lo - pad).max(0.0)..hi + pad)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("epoch")
            .y_desc(y_label)
            .label_style((FONT, 15))
            .axis_desc_style((FONT, 17))
            .x_labels(max_epoch.min(20.0) as usize + 1)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.1}"))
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
            .position(SeriesLabelPosition::LowerRight)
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
        .ok_or_else(|| anyhow!("the prediction grid has no cells"))?;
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

fn draw_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing a figure: {e:?}")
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
