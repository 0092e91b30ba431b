//! The training curves of one run or several, from their `metrics.jsonl`: the training loss,
//! validation mIoU and mF1 against epoch, one line a run, and for URs runs the learned α, γ
//! and η of every unfolding layer, one line a (run, layer). Drawn by advent-plot, the code
//! that draws `cargo xtask ablate`'s figures. `train` keeps `curves.png` of its own run up
//! to date after every epoch; `advent-cli plot` draws any runs together.

use advent_plot::{Axis, Series};
use image::RgbImage;

use crate::observer::EpochLog;

/// Panels a row of the figure.
const COLUMNS: usize = 3;

/// The figure of `runs` (a legend name and the epoch logs of each): three panels (loss,
/// mIoU, mF1; one without any value is left out), and three more (α, γ, η) when a run has
/// unfolding layers.
pub fn figure(runs: &[(String, Vec<EpochLog>)]) -> advent_plot::Result<RgbImage> {
    let one = |get: fn(&EpochLog) -> Option<f64>| -> Vec<Series> {
        runs.iter()
            .map(|(name, logs)| Series::over_seeds(name, [logs.iter().filter_map(|l| Some((l.epoch, get(l)?)))]))
            .filter(|s| !s.points.is_empty())
            .collect()
    };
    let oracle = runs.iter().flat_map(|r| &r.1).any(|l| l.val_labels.as_deref() == Some("oracle"));
    let val = if oracle { "validation, oracle labels" } else { "validation" };
    let mut panels = vec![
        ("Training loss".to_string(), "mean loss of the epoch".to_string(), one(|l| Some(l.train_loss)), Axis::Auto),
        (format!("mIoU ({val})"), "mIoU (%)".into(), one(|l| l.val_miou.flatten()), Axis::Percent),
        (format!("mF1 ({val})"), "mF1 (%)".into(), one(|l| l.val_mf1.flatten()), Axis::Percent),
    ];
    for (k, symbol) in ["α (BD weight)", "γ (InfoNCE weight)", "η (step)"].into_iter().enumerate() {
        let mut series = Vec::new();
        for (name, logs) in runs {
            let layers = logs.iter().map(|l| l.reg.len()).max().unwrap_or(0);
            for layer in 0..layers {
                let label = if runs.len() == 1 {
                    format!("layer {}", layer + 1)
                } else {
                    format!("{name}, layer {}", layer + 1)
                };
                let points = logs.iter().filter_map(|l| Some((l.epoch, l.reg.get(layer)?[k])));
                series.push(Series::over_seeds(&label, [points]));
            }
        }
        panels.push((
            format!("URs {symbol} per layer"),
            symbol.split(' ').next().unwrap_or(symbol).into(),
            series,
            Axis::Auto,
        ));
    }
    let images = panels
        .into_iter()
        .filter(|p| p.2.iter().any(|s| !s.points.is_empty()))
        .map(|(title, y, series, axis)| advent_plot::curves(&title, &y, &series, axis))
        .collect::<advent_plot::Result<Vec<_>>>()?;
    advent_plot::tile(&images, COLUMNS)
}

/// [`figure`] as PNG bytes, with `header` in its text chunk.
pub fn png(runs: &[(String, Vec<EpochLog>)], header: &str) -> advent_plot::Result<Vec<u8>> {
    advent_plot::encode_png(&figure(runs)?, header)
}
