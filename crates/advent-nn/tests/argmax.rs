//! `argmax::argmax_channels` against candle's own `argmax(1)`, which it stands in for: f32 and
//! f64 logits of 23 classes with many ties, a strided (non-contiguous) view, logits of rank 3
//! and 5, a dtype the CPU kernel does not take (f16, candle's path), and the error below rank 2.

use advent_nn::argmax::argmax_channels;
use advent_testkit::rand_tensor;
use candle_core::{DType, Device, Result, Tensor};

fn same(x: &Tensor, what: &str) -> Result<()> {
    let got = argmax_channels(x)?;
    let want = x.argmax(1)?;
    assert_eq!(got.dims(), want.dims(), "{what}: shape");
    assert_eq!(got.dtype(), DType::U32, "{what}: dtype");
    let (g, w) = (got.flatten_all()?.to_vec1::<u32>()?, want.flatten_all()?.to_vec1::<u32>()?);
    assert_eq!(g, w, "{what}");
    Ok(())
}

#[test]
fn equals_candles_argmax() -> Result<()> {
    let dev = Device::Cpu;
    // Values on a coarse grid: many positions have tied maxima.
    let x = (rand_tensor(&[2, 23, 17, 33], 1, &dev)? * 3.0)?.round()?;
    for dt in [DType::F32, DType::F64, DType::F16] {
        same(&x.to_dtype(dt)?, &format!("{dt:?}"))?;
    }
    let wide = rand_tensor(&[2, 23, 17, 66], 2, &dev)?;
    same(&wide.narrow(3, 5, 33)?, "a strided view")?;
    same(&wide.permute((0, 1, 3, 2))?, "a transposed view")?;
    same(&rand_tensor(&[3, 5, 4100], 3, &dev)?, "rank 3, blocks of positions")?;
    same(&rand_tensor(&[1, 4, 2, 3, 5], 4, &dev)?, "rank 5")?;
    same(&rand_tensor(&[4, 1, 9], 5, &dev)?, "one channel")?;
    let m = argmax_channels(&rand_tensor(&[7], 6, &dev)?).unwrap_err().to_string();
    assert!(m.contains("rank 2"), "{m}");
    Ok(())
}
