//! Tests of the LSM units: the batch form against hand computations for D = 1..4 and both
//! derivative forms, the channel order of CE's concatenation, the streaming form against the
//! batch form of the padded window at every frame (and after a reset), and the errors.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_lsm::{units, Derivative, Stream, Units};
use candle_core::{DType, Device, Result, Tensor};
use common::{assert_close, rand_tensor, to_vec};

/// Frames `v_k · P` for a fixed pattern P (2, 3, 2, 2): every unit is a scalar times P, and the
/// scalars are computed by hand.
fn scaled_frames(values: &[f64], dev: &Device) -> Result<(Vec<Tensor>, Tensor)> {
    let p = rand_tensor(&[2, 3, 2, 2], 1, dev)?;
    let frames = values.iter().map(|&v| p.affine(v, 0.0)).collect::<Result<_>>()?;
    Ok((frames, p))
}

fn scaled(p: &Tensor, s: f64) -> Result<Vec<f64>> {
    to_vec(&p.affine(s, 0.0)?)
}

/// The window of frames `values` (oldest first) gives `I_t = last · P`, `Ī = integral · P`
/// and `Δ = derivative · P`.
fn check(values: &[f64], form: Derivative, integral: f64, derivative: f64, dev: &Device) -> Result<()> {
    let (frames, p) = scaled_frames(values, dev)?;
    let u = units(&frames, form)?;
    let what = format!("window {values:?}, {form:?}");
    assert_eq!(u.instant.dims(), &[2, 3, 2, 2]);
    assert_close(&to_vec(&u.instant)?, &scaled(&p, values[values.len() - 1])?, 1e-15, &format!("{what}: InsU"));
    assert_close(&to_vec(&u.integral)?, &scaled(&p, integral)?, 1e-15, &format!("{what}: IntU"));
    assert_close(&to_vec(&u.derivative)?, &scaled(&p, derivative)?, 1e-15, &format!("{what}: DU"));
    Ok(())
}

fn units_by_hand(dev: &Device) -> Result<()> {
    use Derivative::{BackwardDifference as Bd, VsIntegral as Vs};
    // D = 1: Ī = I_{t-1}, and both derivative forms are I_t − I_{t-1}.
    check(&[1.0, 2.0], Vs, 1.0, 1.0, dev)?;
    check(&[1.0, 2.0], Bd, 1.0, 1.0, dev)?;
    check(&[3.0, -1.0], Vs, 3.0, -4.0, dev)?;
    check(&[3.0, -1.0], Bd, 3.0, -4.0, dev)?;
    // D = 2: Ī = (1 + 2)/2 = 1.5; Δ = 4 − 1.5 = 2.5 or 4 − 2 = 2.
    check(&[1.0, 2.0, 4.0], Vs, 1.5, 2.5, dev)?;
    check(&[1.0, 2.0, 4.0], Bd, 1.5, 2.0, dev)?;
    // D = 3: Ī = (1 + 2 + 4)/3 = 7/3; Δ = 8 − 7/3 = 17/3 or 8 − 4 = 4.
    check(&[1.0, 2.0, 4.0, 8.0], Vs, 7.0 / 3.0, 17.0 / 3.0, dev)?;
    check(&[1.0, 2.0, 4.0, 8.0], Bd, 7.0 / 3.0, 4.0, dev)?;
    // D = 4: Ī = 15/4 = 3.75; Δ = 16 − 3.75 = 12.25 or 16 − 8 = 8.
    check(&[1.0, 2.0, 4.0, 8.0, 16.0], Vs, 3.75, 12.25, dev)?;
    check(&[1.0, 2.0, 4.0, 8.0, 16.0], Bd, 3.75, 8.0, dev)?;
    // A constant scene: no change, whatever D.
    check(&[5.0, 5.0, 5.0, 5.0], Vs, 5.0, 0.0, dev)?;
    check(&[5.0, 5.0, 5.0, 5.0], Bd, 5.0, 0.0, dev)
}

/// CE's input: channels 0..3 are InsU, 3..6 IntU, 6..9 DU.
fn concat_order(dev: &Device) -> Result<()> {
    let (frames, p) = scaled_frames(&[1.0, 2.0, 4.0], dev)?;
    let x = units(&frames, Derivative::VsIntegral)?.concat()?;
    assert_eq!(x.dims(), &[2, 9, 2, 2]);
    for (i, s) in [4.0, 1.5, 2.5].into_iter().enumerate() {
        assert_close(&to_vec(&x.narrow(1, 3 * i, 3)?)?, &scaled(&p, s)?, 1e-15, &format!("channels {}..", 3 * i));
    }
    Ok(())
}

fn assert_units_close(got: &Units, want: &Units, tol: f64, what: &str) -> Result<()> {
    assert_close(&to_vec(&got.instant)?, &to_vec(&want.instant)?, tol, &format!("{what}: InsU"));
    assert_close(&to_vec(&got.integral)?, &to_vec(&want.integral)?, tol, &format!("{what}: IntU"));
    assert_close(&to_vec(&got.derivative)?, &to_vec(&want.derivative)?, tol, &format!("{what}: DU"));
    Ok(())
}

/// Frame t of a stream against `units` of `I_{t-D} .. I_t` with indices below 0 replaced by 0
/// (the first frame repeated), for every t.
fn check_stream(stream: &mut Stream, frames: &[Tensor], d: usize, form: Derivative, tol: f64) -> Result<()> {
    for t in 0..frames.len() {
        let window: Vec<Tensor> = (0..=d).map(|j| frames[(t + j).saturating_sub(d)].clone()).collect();
        let got = stream.push(&frames[t])?;
        assert_units_close(&got, &units(&window, form)?, tol, &format!("D={d} {form:?} t={t}"))?;
    }
    Ok(())
}

fn stream_equals_units(dev: &Device) -> Result<()> {
    let frames: Vec<Tensor> = (0..12).map(|s| rand_tensor(&[2, 3, 4, 5], 100 + s, dev)).collect::<Result<_>>()?;
    let frames32: Vec<Tensor> = frames.iter().map(|f| f.to_dtype(DType::F32)).collect::<Result<_>>()?;
    for d in 1..=4 {
        for form in [Derivative::VsIntegral, Derivative::BackwardDifference] {
            let mut stream = Stream::new(d, form);
            assert_eq!(stream.depth(), d);
            check_stream(&mut stream, &frames, d, form, 1e-14)?;
            // f32 frames: the f64 running sum rounds once, `units` rounds per addition.
            check_stream(&mut Stream::new(d, form), &frames32, d, form, 1e-6)?;
        }
    }
    Ok(())
}

/// The first pushed frame alone: Ī = I_0 and Δ = 0 (to the rounding of D·I_0 times 1/D).
fn stream_first_frame_padded(dev: &Device) -> Result<()> {
    let f = rand_tensor(&[1, 3, 2, 3], 5, dev)?;
    for form in [Derivative::VsIntegral, Derivative::BackwardDifference] {
        let u = Stream::new(3, form).push(&f)?;
        assert_close(&to_vec(&u.integral)?, &to_vec(&f)?, 1e-15, "IntU of the first frame");
        assert_close(&to_vec(&u.derivative)?, &[0.0; 18], 1e-15, "DU of the first frame");
    }
    Ok(())
}

/// After a reset the stream starts again, padded by the new first frame, and may change shape.
fn stream_reset(dev: &Device) -> Result<()> {
    let a: Vec<Tensor> = (0..5).map(|s| rand_tensor(&[1, 3, 4, 4], 200 + s, dev)).collect::<Result<_>>()?;
    let b: Vec<Tensor> = (0..6).map(|s| rand_tensor(&[2, 3, 2, 6], 300 + s, dev)).collect::<Result<_>>()?;
    for form in [Derivative::VsIntegral, Derivative::BackwardDifference] {
        let mut stream = Stream::new(3, form);
        check_stream(&mut stream, &a, 3, form, 1e-14)?;
        stream.reset();
        check_stream(&mut stream, &b, 3, form, 1e-14)?;
        stream.reset();
        check_stream(&mut stream, &a, 3, form, 1e-14)?;
    }
    Ok(())
}

fn errors(dev: &Device) -> Result<()> {
    let f = rand_tensor(&[1, 3, 4, 4], 1, dev)?;
    let g = rand_tensor(&[1, 3, 4, 8], 2, dev)?;
    let msg = |r: Result<Units>| r.err().map(|e| e.to_string()).unwrap_or_default();
    let m = msg(units(std::slice::from_ref(&f), Derivative::VsIntegral));
    assert!(m.contains("at least 2 frames"), "{m}");
    let m = msg(units(&[f.clone(), g.clone()], Derivative::VsIntegral));
    assert!(m.contains("frame 1"), "{m}");
    let m = msg(Stream::new(0, Derivative::VsIntegral).push(&f));
    assert!(m.contains("depth"), "{m}");
    let mut stream = Stream::new(2, Derivative::VsIntegral);
    stream.push(&f)?;
    let m = msg(stream.push(&g));
    assert!(m.contains("reset"), "{m}");
    let m = msg(stream.push(&f.to_dtype(DType::F32)?));
    assert!(m.contains("F32"), "{m}");
    Ok(())
}

device_tests!(units_by_hand, concat_order, stream_equals_units, stream_first_frame_padded, stream_reset, errors);
