//! Median-frequency class weights (Eigen and Fergus, ICCV 2015), the weighting of SegNet's
//! cross-entropy: for class `c`, `freq(c)` is its pixel count over the pixel count of the
//! training images that contain it, and its weight is `median(freq) / freq(c)`, the median
//! over the classes that occur. A class that never occurs in the training split gets weight
//! 0 (it is never a target there). Ignored pixels count nowhere.

use serde::{Deserialize, Serialize};

use advent_data::{Dataset, Split};

use crate::error::Result;

/// The weights and what they were computed from, as `class-weights.json` holds them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassWeights {
    /// Class names, in class-id order.
    pub classes: Vec<String>,
    /// Labelled pixels of each class.
    pub pixels: Vec<u64>,
    /// `freq(c)` (`None` for a class that never occurs).
    pub frequency: Vec<Option<f64>>,
    /// `median(freq) / freq(c)`, 0 for a class that never occurs.
    pub weight: Vec<f64>,
}

/// The weights of `num` classes from label maps (class ids; `ignore` and anything `≥ num`
/// not counted).
pub fn median_frequency<'a>(
    labels: impl IntoIterator<Item = &'a [u8]>,
    num: usize,
    ignore: u8,
) -> (Vec<u64>, Vec<Option<f64>>, Vec<f64>) {
    let (mut pixels, mut image_pixels) = (vec![0u64; num], vec![0u64; num]);
    for map in labels {
        let mut here = vec![0u64; num];
        for &v in map {
            if v != ignore && (v as usize) < num {
                here[v as usize] += 1;
            }
        }
        let total: u64 = here.iter().sum();
        for c in 0..num {
            pixels[c] += here[c];
            if here[c] > 0 {
                image_pixels[c] += total;
            }
        }
    }
    let frequency: Vec<Option<f64>> =
        (0..num).map(|c| (pixels[c] > 0).then(|| pixels[c] as f64 / image_pixels[c] as f64)).collect();
    let mut present: Vec<f64> = frequency.iter().flatten().copied().collect();
    present.sort_by(f64::total_cmp);
    let median = match present.len() {
        0 => 0.0,
        n if n % 2 == 1 => present[n / 2],
        n => (present[n / 2 - 1] + present[n / 2]) / 2.0,
    };
    let weight = frequency.iter().map(|f| f.map_or(0.0, |f| median / f)).collect();
    (pixels, frequency, weight)
}

/// [`median_frequency`] over every labelled frame of `ds`'s training split.
pub fn of_training_split(ds: &Dataset) -> Result<ClassWeights> {
    let num = ds.classes.len();
    let mut maps = Vec::new();
    for (seq, s) in ds.split(Split::Train) {
        for (t, f) in s.frames.iter().enumerate() {
            if f.label.is_some() {
                maps.push(ds.read_label(seq, t)?.data);
            }
        }
    }
    let (pixels, frequency, weight) = median_frequency(maps.iter().map(Vec::as_slice), num, advent_data::IGNORE);
    let classes = ds.classes.classes.iter().map(|c| c.name.to_string()).collect();
    Ok(ClassWeights { classes, pixels, frequency, weight })
}

#[cfg(test)]
mod tests {
    use super::median_frequency;

    /// Two images: [0, 0, 1, 1] and [0, 2, 2, 2, ignored]. Class 0: 3 pixels over the 8 of
    /// both images; class 1: 2 over 4; class 2: 3 over 4; class 3 never. The median of
    /// (3/8, 1/2, 3/4) is 1/2: weights 4/3, 1, 2/3 and 0.
    #[test]
    fn weights_by_hand() {
        let (pixels, freq, w) = median_frequency([&[0u8, 0, 1, 1][..], &[0, 2, 2, 2, 255]], 4, 255);
        assert_eq!(pixels, [3, 2, 3, 0]);
        assert_eq!(freq, [Some(0.375), Some(0.5), Some(0.75), None]);
        assert_eq!(w, [0.5 / 0.375, 1.0, 0.5 / 0.75, 0.0]);
        // An even count of classes: the median is the mean of the middle two.
        let (_, _, w) = median_frequency([&[0u8, 1][..], &[0, 0, 0, 1]], 2, 255);
        // freq 0: 4/6, freq 1: 2/6; median 1/2.
        assert_eq!(w, [0.5 / (4.0 / 6.0), 0.5 / (2.0 / 6.0)]);
    }
}
