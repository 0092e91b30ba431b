//! Class boundary maps of label maps, the ground truth of BASeg's boundary branch: a pixel
//! is on a boundary when a pixel of another class (or the zero padding around the map, or
//! an ignore pixel) lies within a given Euclidean radius, exactly as the reference's
//! `onehot_to_binary_edges(mask_to_onehot(label, num_classes), radius, num_classes)` (scipy's
//! `distance_transform_edt` per class) computes it.
//!
//! [`squared_distance_transform`] is the exact Euclidean distance transform it rests on;
//! [`binary_boundaries`] is one map, [`boundary_targets`] a batch of label tensors. This
//! module draws targets and nothing else: the loss that uses them lives with the model.

use candle_core::{DType, Device, Tensor};
use rayon::prelude::*;

/// An infinite squared distance in the integer transform.
const INF: i64 = i64::MAX;

/// For every `true` pixel of a row-major `height × width` mask the squared Euclidean
/// distance to the nearest `false` pixel, 0 for `false` pixels: the squares of scipy's
/// `distance_transform_edt(mask)`, computed exactly in integers (an `f64` holds every one).
///
/// Where the mask has no `false` pixel at all every value is `f64::INFINITY`. scipy
/// returns something else there (the distance to a point just above the top-left corner,
/// an artefact of its algorithm); [`binary_boundaries`] reproduces that artefact where the
/// reference depends on it, this function does not.
///
/// Distances along the columns first, then the Felzenszwalb–Huttenlocher lower envelope
/// of parabolas along the rows: O(height · width).
///
/// # Panics
/// If `mask.len() != width * height`, or a side is 2^20 pixels or more.
pub fn squared_distance_transform(mask: &[bool], width: usize, height: usize) -> Vec<f64> {
    squared_edt(mask, width, height).into_iter().map(|d| if d == INF { f64::INFINITY } else { d as f64 }).collect()
}

/// [`squared_distance_transform`] in integers, [`INF`] for no `false` pixel.
fn squared_edt(mask: &[bool], width: usize, height: usize) -> Vec<i64> {
    assert_eq!(mask.len(), width * height, "distance transform: {width}x{height} mask needs {} values", width * height);
    assert!(width < 1 << 20 && height < 1 << 20, "distance transform: {width}x{height} is too large");
    let (w, h) = (width, height);
    // Along the columns: distance to the nearest `false` pixel of the same column, swept
    // down and then up a row at a time so that memory is read in order.
    let mut dist = vec![u32::MAX; w * h];
    let mut last = vec![u32::MAX; w];
    let step = |last: &mut [u32], mask_row: &[bool], dist_row: &mut [u32]| {
        for ((l, &m), d) in last.iter_mut().zip(mask_row).zip(dist_row) {
            *l = if m { l.saturating_add(1) } else { 0 };
            *d = (*d).min(*l);
        }
    };
    for (mask_row, dist_row) in mask.chunks(w.max(1)).zip(dist.chunks_mut(w.max(1))) {
        step(&mut last, mask_row, dist_row);
    }
    last.fill(u32::MAX);
    for (mask_row, dist_row) in mask.chunks(w.max(1)).zip(dist.chunks_mut(w.max(1))).rev() {
        step(&mut last, mask_row, dist_row);
    }
    // `u32::MAX` (or anything near it) only where a column has no `false` pixel at all.
    let limit = u32::try_from(h).unwrap_or(u32::MAX);
    let mut g: Vec<i64> = dist.iter().map(|&d| if d >= limit { INF } else { i64::from(d) * i64::from(d) }).collect();
    // Along the rows: the lower envelope of the parabolas (x - q)² + g(q).
    let mut res = vec![0i64; w];
    let mut env = Envelope::with_capacity(w);
    for row in g.chunks_mut(w.max(1)) {
        env.transform(row, &mut res);
        row.copy_from_slice(&res);
    }
    g
}

/// Scratch space of the one-dimensional transform `d(p) = min_q (p - q)² + f(q)`.
struct Envelope {
    /// Sample positions of the parabolas of the envelope, left to right.
    v: Vec<usize>,
    /// `z[k]` (for `k >= 1`) is where parabola `k` starts to be the lowest, as the fraction
    /// `num / den` with `den > 0`; parabola 0 starts at -∞ and `z[0]` is unused. Exact
    /// fractions, so that no rounding can pick a wrong parabola.
    z: Vec<(i64, i64)>,
}

impl Envelope {
    fn with_capacity(n: usize) -> Self {
        Envelope { v: Vec::with_capacity(n), z: Vec::with_capacity(n) }
    }

    /// `out[p] = min_q (p - q)² + f[q]` over the finite `f[q]`; [`INF`] where none is.
    ///
    /// The crossing of the parabolas rooted at `p < q` is `((f[q] + q²) - (f[p] + p²)) /
    /// (2 (q - p))`; with `f` at most `n²` (a squared distance along one axis of an image
    /// below 2^20 pixels a side) the cross products stay far inside `i64`.
    fn transform(&mut self, f: &[i64], out: &mut [i64]) {
        self.v.clear();
        self.z.clear();
        for q in (0..f.len()).filter(|&q| f[q] != INF) {
            let fq = f[q] + (q * q) as i64;
            loop {
                let Some(&top) = self.v.last() else {
                    self.v.push(q);
                    self.z.push((0, 1));
                    break;
                };
                let s = (fq - (f[top] + (top * top) as i64), 2 * (q - top) as i64);
                // Drop the top parabola while the new one is lower from where it starts.
                let (zn, zd) = self.z[self.z.len() - 1];
                if self.v.len() > 1 && s.0 * zd <= zn * s.1 {
                    self.v.pop();
                    self.z.pop();
                } else {
                    self.v.push(q);
                    self.z.push(s);
                    break;
                }
            }
        }
        if self.v.is_empty() {
            out.fill(INF);
            return;
        }
        let mut k = 0;
        for (p, o) in out.iter_mut().enumerate() {
            // Move on while the next parabola starts at or before p.
            while k + 1 < self.v.len() && self.z[k + 1].0 <= p as i64 * self.z[k + 1].1 {
                k += 1;
            }
            let q = self.v[k];
            let d = p.abs_diff(q) as i64;
            *o = d * d + f[q];
        }
    }
}

/// BASeg's boundary map of a row-major `height × width` label map: 1 on a boundary, 0
/// elsewhere, exactly the reference's
/// ```text
/// onehot_to_binary_edges(mask_to_onehot(label, num_classes), radius, num_classes)
/// ```
/// which pads each class mask with a ring of zeros, adds scipy's `distance_transform_edt`
/// of the mask and of its complement, and marks the pixels where that sum lies in
/// `(0, radius]` for some class. Labels `>= num_classes` (the ignore id 255) belong to no
/// class. A NaN radius marks nothing.
///
/// That is: pixel `p` is on a boundary iff some pixel `q` of the padded map whose class
/// differs from `p`'s (the padding and labels `>= num_classes` counting as one "no class")
/// lies at distance `<= radius`. So the frame of the image within `radius` of its border
/// is a boundary, and so is a pixel within `radius` of ignore pixels.
///
/// One exception, kept for fidelity: scipy's transform of an all-ones array is not
/// infinite but the distance to the point one row above the top-left corner, so each class
/// in `0..num_classes` absent from the map adds the pixels `(y, x)` with
/// `(y + 2)² + (x + 1)² <= radius²` (in padded coordinates that point is `(-1, 0)`). Those
/// distances are at least √5 ≈ 2.24, so for BASeg's radius 2 absent classes add nothing.
/// At a larger radius they reach a few pixels of the top-left corner; a labelled pixel
/// there is within radius of the padding and on the boundary anyway, so the artefact shows
/// only on ignore pixels with no class pixel within radius, which are marked as the
/// reference marks them.
///
/// # Panics
/// If `labels.len() != width * height`.
pub fn binary_boundaries(labels: &[u8], width: usize, height: usize, num_classes: usize, radius: f64) -> Vec<u8> {
    boundaries(labels, width, height, num_classes, radius)
}

/// [`binary_boundaries`] over any integer label type.
fn boundaries<T: Copy + Into<u64>>(
    labels: &[T],
    width: usize,
    height: usize,
    num_classes: usize,
    radius: f64,
) -> Vec<u8> {
    assert_eq!(labels.len(), width * height, "boundaries: {width}x{height} label map needs {} labels", width * height);
    let (w, h) = (width, height);
    let mut out = vec![0u8; w * h];
    if out.is_empty() {
        return out;
    }
    // Regions of the padded (h + 2) × (w + 2) grid: the class, or `none` for padding and
    // labels outside 0..num_classes.
    let none = num_classes;
    let region = |l: T| usize::try_from(l.into()).ok().filter(|&c| c < num_classes).unwrap_or(none);
    let (pw, ph) = (w + 2, h + 2);
    let mut padded = vec![none; pw * ph];
    // Each region's bounding box in padded coordinates, `[top, bottom, left, right]`
    // inclusive; `None` for a class with no pixel. The padding makes `none` span the grid.
    let mut bbox: Vec<Option<[usize; 4]>> = vec![None; num_classes + 1];
    bbox[none] = Some([0, ph - 1, 0, pw - 1]);
    for y in 0..h {
        for x in 0..w {
            let r = region(labels[y * w + x]);
            let (py, px) = (y + 1, x + 1);
            padded[py * pw + px] = r;
            bbox[r] = Some(match bbox[r] {
                None => [py, py, px, px],
                Some([t, b, l, rt]) => [t.min(py), b.max(py), l.min(px), rt.max(px)],
            });
        }
    }

    // Why one transform per region suffices. The reference marks p when, for some class c,
    // p ∈ c and the nearest non-c pixel is within `radius`, or p ∉ c and the nearest c
    // pixel is. If p has class l, the first case with c = l says "some q of another region
    // is within radius", and the second case (c ≠ l) implies the same; if p has no class,
    // only the second case applies: "some q of any class is within radius". Either way:
    // some q of a region other than p's within radius, which the transform of p's own
    // region's mask gives. (Absent classes: see the artefact below.)
    //
    // And the transform may be cut to the region's box grown by ⌈radius⌉: for p in the box,
    // a q within radius lies in the grown box, so the distance in the cut grid is at most
    // radius exactly when the true one is (farther ones may come out larger, which does not
    // matter). Two distinct pixels are at least 1 apart, so below 1 nothing is marked.
    let mut mask = Vec::new();
    if radius >= 1.0 {
        // `as` saturates: an infinite radius grows the box to the whole grid.
        let grow = radius.ceil() as usize;
        for (r, b) in bbox.iter().enumerate() {
            let Some([t, bt, l, rt]) = *b else { continue };
            let (y0, y1) = (t.saturating_sub(grow), bt.saturating_add(grow).min(ph - 1));
            let (x0, x1) = (l.saturating_sub(grow), rt.saturating_add(grow).min(pw - 1));
            let (cw, ch) = (x1 - x0 + 1, y1 - y0 + 1);
            mask.clear();
            mask.extend((y0..=y1).flat_map(|y| padded[y * pw + x0..=y * pw + x1].iter().map(|&p| p == r)));
            let d2 = squared_edt(&mask, cw, ch);
            // The image pixels of the cut grid (padded rows 1..=h, columns 1..=w).
            for py in y0.max(1)..=y1.min(h) {
                for px in x0.max(1)..=x1.min(w) {
                    let d = d2[(py - y0) * cw + px - x0];
                    // The reference compares scipy's float distance `sqrt(d²)` with radius.
                    if padded[py * pw + px] == r && d != INF && (d as f64).sqrt() <= radius {
                        out[(py - 1) * w + px - 1] = 1;
                    }
                }
            }
        }
    }

    // scipy's artefact for a class with no pixel (its complement is all ones): the
    // distance to the padded point (-1, 0), that is (y + 2, x + 1) from crop pixel (y, x).
    // A distance at most `radius` needs (y + 2)² <= radius², hence the bounds.
    if bbox[..num_classes].iter().any(Option::is_none) && radius * radius >= 5.0 {
        for y in 0..h {
            let dy = (y + 2) as f64;
            if dy > radius {
                break;
            }
            for x in 0..w {
                let dx = (x + 1) as f64;
                if (dy * dy + dx * dx).sqrt() <= radius {
                    out[y * w + x] = 1;
                } else {
                    break;
                }
            }
        }
    }
    out
}

/// [`binary_boundaries`] of every map of a `(B, H, W)` label tensor (any integer dtype,
/// typically the `u32` labels of [`crate::batch`]): a `(B, 1, H, W)` f32 tensor of 0.0 and
/// 1.0 on the labels' device. Labels `>= num_classes` belong to no class. The labels are
/// copied to the host and the maps computed there, in parallel over the batch.
pub fn boundary_targets(labels: &Tensor, num_classes: usize, radius: f64) -> candle_core::Result<Tensor> {
    let (b, h, w) = labels.dims3()?;
    if labels.dtype().is_float() {
        candle_core::bail!("boundary_targets: labels must be integers, got {:?}", labels.dtype());
    }
    let host = labels.to_device(&Device::Cpu)?.to_dtype(DType::U32)?.flatten_all()?.to_vec1::<u32>()?;
    let plane = h * w;
    let mut out = vec![0f32; b * plane];
    if plane > 0 {
        out.par_chunks_mut(plane).zip(host.par_chunks(plane)).for_each(|(dst, lab)| {
            for (d, e) in dst.iter_mut().zip(boundaries(lab, w, h, num_classes, radius)) {
                *d = f32::from(e);
            }
        });
    }
    Tensor::from_vec(out, (b, 1, h, w), labels.device())
}
