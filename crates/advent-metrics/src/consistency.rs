//! Temporal consistency: the video consistency mVC_k of VSPW (Miao et al., "VSPW: A
//! Large-scale Dataset for Video Scene Parsing in the Wild", CVPR 2021). Over every window
//! of `k` consecutive frames of a clip, among the pixels whose ground-truth class is the same
//! in all `k` frames, the share whose predicted class is also the same in all `k`; the mean
//! over a clip's windows, then over clips, in percent. Per-frame mIoU cannot see a model that
//! flickers; this can.
//!
//! Two choices where VSPW's script (`VC_eval.py`) differs from its paper's words, both for the
//! words: every full window counts (the script's `range(len - k)` leaves the last one out),
//! and pixels whose ground truth is the ignore index are not "the same class" (the script
//! treats 255 as one). A window without any stable labelled pixel has no value and is not
//! counted; a clip shorter than `k` frames has no window.
//!
//! ```
//! use advent_metrics::Consistency;
//! let mut vc = Consistency::new(2, 255).unwrap();
//! // Two frames of two pixels; both keep their class; the prediction flips at pixel 1.
//! vc.push(0, 0, &[1u8, 0], &[1u8, 0]).unwrap();
//! vc.push(0, 1, &[1u8, 1], &[1u8, 0]).unwrap();
//! assert_eq!(vc.value(), Some(50.0));
//! ```

use std::collections::VecDeque;

use crate::confusion::Label;
use crate::error::MetricsError;

/// mVC_k accumulated frame by frame over clips. Frames of a clip arrive in order; a new clip
/// id, or a frame index that does not follow the previous one, ends the clip (a gap breaks
/// the run of consecutive frames).
#[derive(Debug, Clone)]
pub struct Consistency {
    k: usize,
    ignore: u32,
    /// The last `k - 1` frames of the current run: (prediction, ground truth).
    ring: VecDeque<(Vec<u16>, Vec<u16>)>,
    /// (clip, frame index) of the last frame pushed.
    last: Option<(u64, u64)>,
    /// Sum and count of the current clip's window values (a clip is a clip id: its runs
    /// split by gaps are pooled).
    clip: (f64, usize),
    /// (clip, mean) of every finished clip that had a window.
    clips: Vec<(u64, f64)>,
    windows: usize,
}

impl Consistency {
    /// An empty accumulator of windows of `k ≥ 2` frames; ground truth `ignore` is never
    /// stable.
    pub fn new(k: usize, ignore: u32) -> Result<Self, MetricsError> {
        if k < 2 {
            return Err(MetricsError::BadWindow(k));
        }
        Ok(Consistency { k, ignore, ring: VecDeque::new(), last: None, clip: (0.0, 0), clips: Vec::new(), windows: 0 })
    }

    /// The window length.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Adds frame `t` of clip `clip`: its predicted and ground-truth label maps, of one
    /// length (the clip's frames all the same size).
    pub fn push<P: Label, G: Label>(&mut self, clip: u64, t: u64, pred: &[P], gt: &[G]) -> Result<(), MetricsError> {
        if pred.len() != gt.len() {
            return Err(MetricsError::LengthMismatch { pred: pred.len(), gt: gt.len() });
        }
        match self.last {
            Some((c, _)) if c != clip => {
                self.finish_clip();
                self.ring.clear();
            }
            Some((_, prev)) if prev.checked_add(1) != Some(t) => self.ring.clear(),
            _ => {}
        }
        if self.ring.front().is_some_and(|(p, _)| p.len() != pred.len()) {
            return Err(MetricsError::LengthMismatch { pred: pred.len(), gt: self.ring[0].0.len() });
        }
        self.last = Some((clip, t));
        let frame = (narrow(pred)?, narrow(gt)?);
        self.ring.push_back(frame);
        if self.ring.len() == self.k {
            if let Some(v) = self.window() {
                self.clip.0 += v;
                self.clip.1 += 1;
                self.windows += 1;
            }
            self.ring.pop_front();
        }
        Ok(())
    }

    /// The value of the window in the ring (`k` frames), `None` without a stable pixel.
    fn window(&self) -> Option<f64> {
        let (p0, g0) = &self.ring[0];
        let (mut stable, mut kept) = (0u64, 0u64);
        for i in 0..g0.len() {
            if u32::from(g0[i]) == self.ignore || self.ring.iter().skip(1).any(|(_, g)| g[i] != g0[i]) {
                continue;
            }
            stable += 1;
            if self.ring.iter().skip(1).all(|(p, _)| p[i] == p0[i]) {
                kept += 1;
            }
        }
        (stable > 0).then(|| 100.0 * kept as f64 / stable as f64)
    }

    fn finish_clip(&mut self) {
        if let (Some((id, _)), true) = (self.last, self.clip.1 > 0) {
            self.clips.push((id, self.clip.0 / self.clip.1 as f64));
        }
        self.clip = (0.0, 0);
    }

    /// (clip, its mean over windows, in percent) of every clip so far with a window, in the
    /// order they came: for a mean over a subset of clips (one weather condition, say).
    pub fn clip_values(&self) -> Vec<(u64, f64)> {
        let mut clips = self.clips.clone();
        if let (Some((id, _)), true) = (self.last, self.clip.1 > 0) {
            clips.push((id, self.clip.0 / self.clip.1 as f64));
        }
        clips
    }

    /// Windows counted so far.
    pub fn windows(&self) -> usize {
        self.windows
    }

    /// mVC_k in percent: the mean over clips of each clip's mean over its windows; `None`
    /// when no clip had `k` consecutive frames with a stable labelled pixel.
    pub fn value(&self) -> Option<f64> {
        let clips = self.clip_values();
        (!clips.is_empty()).then(|| clips.iter().map(|c| c.1).sum::<f64>() / clips.len() as f64)
    }
}

/// Labels as `u16` (what the ring keeps: half the memory of `u32` for the 15 frames of an
/// mVC_16 window); a larger value is an error.
fn narrow<L: Label>(labels: &[L]) -> Result<Vec<u16>, MetricsError> {
    labels
        .iter()
        .enumerate()
        .map(|(index, v)| {
            u16::try_from(v.to_u32()).map_err(|_| MetricsError::LabelTooLarge { value: v.to_u32(), index })
        })
        .collect()
}
