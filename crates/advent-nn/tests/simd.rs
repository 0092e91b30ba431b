//! The run-time SIMD dispatch (`advent_nn::simd`): every kernel routed through it gives the
//! same bits at every vector extension this machine has (AVX2+FMA, AVX-512) as the portable
//! path, in f32 and f64, for BatchNorm (+ReLU) forward and backward in training and
//! evaluation, the pixel cross-entropy and its gradient, and the dense and depthwise convs
//! (im2col, col2im, Winograd's transforms and the plane kernels), and Adam's update. A machine without an extension
//! tests the ones it has (the portable path always).

use advent_nn::conv::{conv2d, depthwise_conv2d, ConvParams};
use advent_nn::loss::{cross_entropy2d, IGNORE_INDEX};
use advent_nn::norm::BatchNorm2d;
use advent_nn::optim::{Adam, AdamConfig, ParamGroup};
use advent_nn::simd::{available, pool, Level};
use advent_testkit::rand_tensor;
use candle_core::{DType, Device, Result, Tensor, Var};

/// Every output and gradient of the kernels above, flattened, for one dtype.
fn outputs(dtype: DType) -> Result<Vec<Vec<f64>>> {
    let dev = Device::Cpu;
    let flat = |t: &Tensor| t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>();
    let mut out = Vec::new();
    // An odd plane (5×7) so that every loop has a remainder after its vectors.
    let x = Var::from_tensor(&(rand_tensor(&[3, 4, 5, 7], 1, &dev)? * 2.0)?.to_dtype(dtype)?)?;
    let r = rand_tensor(&[3, 4, 5, 7], 2, &dev)?.to_dtype(dtype)?;
    for (train, relu) in [(true, true), (true, false), (false, true)] {
        let c = 4;
        let w = Var::from_tensor(&rand_tensor(&[c], 3, &dev)?.to_dtype(dtype)?)?;
        let b = Var::from_tensor(&rand_tensor(&[c], 4, &dev)?.to_dtype(dtype)?)?;
        let stats = (Tensor::zeros(c, dtype, &dev)?, (Tensor::ones(c, dtype, &dev)? * 1.3)?);
        let bn = BatchNorm2d::new(w.as_tensor().clone(), b.as_tensor().clone(), stats.0, stats.1)?;
        let y = if relu { bn.forward_relu_t(x.as_tensor(), train)? } else { bn.forward_t(x.as_tensor(), train)? };
        let g = (&y * &r)?.sum_all()?.backward()?;
        out.push(flat(&y)?);
        for v in [x.as_tensor(), w.as_tensor(), b.as_tensor()] {
            out.push(flat(g.get(v).expect("a gradient"))?);
        }
        out.push(flat(bn.running_mean())?);
        out.push(flat(bn.running_var())?);
    }
    // Cross-entropy over 5 classes with ignored pixels.
    let logits = Var::from_tensor(&(rand_tensor(&[2, 5, 3, 7], 5, &dev)? * 3.0)?.to_dtype(dtype)?)?;
    let t: Vec<u32> = (0..42u32).map(|i| if i % 9 == 4 { IGNORE_INDEX } else { i * 7 % 5 }).collect();
    let t = Tensor::from_vec(t, (2, 3, 7), &dev)?;
    let loss = cross_entropy2d(logits.as_tensor(), &t, IGNORE_INDEX, None)?;
    out.push(flat(&loss)?);
    out.push(flat(loss.backward()?.get(logits.as_tensor()).expect("a gradient"))?);
    // The dense conv (its own loops and gemm's kernels).
    let k = Var::from_tensor(&rand_tensor(&[3, 4, 3, 3], 6, &dev)?.to_dtype(dtype)?)?;
    let p = ConvParams { stride: 1, padding: 1, dilation: 1 };
    let y = conv2d(x.as_tensor(), k.as_tensor(), p)?;
    let g = (&y * &rand_tensor(&[3, 3, 5, 7], 7, &dev)?.to_dtype(dtype)?)?.sum_all()?.backward()?;
    out.push(flat(&y)?);
    out.push(flat(g.get(x.as_tensor()).expect("dx"))?);
    out.push(flat(g.get(k.as_tensor()).expect("dw"))?);
    // The Winograd path of the dense conv (16 channels, a batch of 128 tiles) and a stem
    // whose columns are built block by block.
    let xw = Var::from_tensor(&rand_tensor(&[2, 16, 16, 15], 11, &dev)?.to_dtype(dtype)?)?;
    let kw = Var::from_tensor(&(rand_tensor(&[16, 16, 3, 3], 12, &dev)? * 0.3)?.to_dtype(dtype)?)?;
    let y = conv2d(xw.as_tensor(), kw.as_tensor(), ConvParams { stride: 1, padding: 2, dilation: 2 })?;
    let g = (&y * &rand_tensor(y.dims(), 13, &dev)?.to_dtype(dtype)?)?.sum_all()?.backward()?;
    out.push(flat(&y)?);
    out.push(flat(g.get(xw.as_tensor()).expect("dx"))?);
    out.push(flat(g.get(kw.as_tensor()).expect("dw"))?);
    let stem = rand_tensor(&[1, 3, 130, 130], 14, &dev)?.to_dtype(dtype)?;
    let ks = Var::from_tensor(&rand_tensor(&[8, 3, 7, 7], 15, &dev)?.to_dtype(dtype)?)?;
    let y = conv2d(&stem, ks.as_tensor(), ConvParams { stride: 2, padding: 3, dilation: 1 })?;
    let g = (&y * &rand_tensor(y.dims(), 16, &dev)?.to_dtype(dtype)?)?.sum_all()?.backward()?;
    out.push(flat(&y)?);
    out.push(flat(g.get(ks.as_tensor()).expect("dw"))?);
    // The depthwise conv, dilated (its own plane kernels).
    let kd = Var::from_tensor(&rand_tensor(&[4, 1, 3, 3], 8, &dev)?.to_dtype(dtype)?)?;
    let p = ConvParams { stride: 1, padding: 2, dilation: 2 };
    let y = depthwise_conv2d(x.as_tensor(), kd.as_tensor(), p)?;
    let g = (&y * &r)?.sum_all()?.backward()?;
    out.push(flat(&y)?);
    out.push(flat(g.get(x.as_tensor()).expect("dx"))?);
    out.push(flat(g.get(kd.as_tensor()).expect("dw"))?);
    // Two Adam steps with weight decay (its in-place moment and update kernels), on a
    // variable of 70 001 values (more than one of its parallel chunks, and a remainder).
    let theta = Var::from_tensor(&rand_tensor(&[70_001], 9, &dev)?.to_dtype(dtype)?)?;
    let target = rand_tensor(&[70_001], 10, &dev)?.to_dtype(dtype)?;
    let group = ParamGroup::new(vec![("theta".into(), theta.clone())], 1e-2);
    let mut adam = Adam::new(vec![group], AdamConfig::adam(1e-2))?;
    for _ in 0..2 {
        adam.backward_step(&(theta.as_tensor() - &target)?.sqr()?.sum_all()?)?;
    }
    out.push(flat(theta.as_tensor())?);
    Ok(out)
}

#[test]
fn every_level_gives_the_portable_bits() -> Result<()> {
    let levels = available();
    assert_eq!(levels[0], Level::Portable);
    for dtype in [DType::F32, DType::F64] {
        let at = |level| pool(level, 2).map_err(candle_core::Error::wrap)?.install(|| outputs(dtype));
        let portable = at(Level::Portable)?;
        for &level in &levels[1..] {
            let got = at(level)?;
            for (n, (a, b)) in got.iter().zip(&portable).enumerate() {
                assert_eq!(a, b, "{dtype:?}, output {n}: {level:?} against the portable path");
            }
        }
    }
    Ok(())
}
