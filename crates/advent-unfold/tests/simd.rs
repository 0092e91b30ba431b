//! The unfolding's CPU kernels at every vector extension this machine has (the portable
//! path always, AVX2+FMA, AVX-512) and at AVX-512's 16 lanes emulated (so that its register
//! blocks and partial vectors run on any machine), forced through `advent_simd::pool`: the one fused op's
//! output and its gradients for the logits and every scalar against `forward_portable`
//! (candle ops, no kernel of this crate), in f32 and f64, both label modes. The logits have
//! 23 classes, as a weather-world model's do, so the attention's products with the
//! embeddings take the three-vector register blocks on AVX2 (17 to 24 columns) and the
//! two-vector ones elsewhere; about 190 anchors make two blocks of 128 rows, the second
//! partial; 30 × 40 pixels make two Bhattacharyya tiles, the second partial.

use advent_simd::{levels_to_test, pool, Level};
use advent_testkit::{assert_close, rand_tensor, to_vec};
use advent_unfold::{ContrastConfig, RegLabels, UnfoldConfig, Unfolding};
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

const IGN: u32 = 255;
const C: usize = 23;
const H: usize = 30;
const W: usize = 40;

/// Labels (1, H, W): vertical stripes of 20 classes, a few pixels ignored.
fn target() -> Result<Tensor> {
    let data: Vec<u32> = (0..H * W)
        .map(|p| {
            let (y, x) = (p / W, p % W);
            if (x + 3 * y) % 29 == 0 {
                IGN
            } else {
                ((x / 2) % 20) as u32
            }
        })
        .collect();
    Tensor::from_vec(data, (1, H, W), &Device::Cpu)
}

/// A named result and what the fused op and the portable path gave for it, flattened.
type Pair = (String, Vec<f64>, Vec<f64>);

/// The output and the gradients of `Σ out · R` (logits first, then each layer's α, γ, η),
/// flattened, of the fused op and of the portable path, in `dtype`, run on the calling
/// thread's pool.
fn both(dtype: DType) -> Result<Vec<Pair>> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let cfg = UnfoldConfig {
        layers: 2,
        contrast: ContrastConfig { anchors_per_class: 10, ignore_index: IGN, ..ContrastConfig::default() },
        ..UnfoldConfig::default()
    };
    let u = Unfolding::new(&cfg, VarBuilder::from_varmap(&vm, dtype, &dev).pp("unfold"))?;
    let x = Var::from_tensor(&(rand_tensor(&[1, C, H, W], 11, &dev)? * 3.0)?.to_dtype(dtype)?)?;
    let r = rand_tensor(&[1, C, H, W], 12, &dev)?.to_dtype(dtype)?;
    let t = target()?;
    let mut vars = vec![("logits".to_string(), x.as_tensor().clone())];
    {
        let data = vm.data().lock().expect("varmap lock");
        for k in 0..cfg.layers {
            for n in ["alpha", "gamma", "eta"] {
                let name = format!("unfold.{k}.{n}");
                vars.push((name.clone(), data[&name].as_tensor().clone()));
            }
        }
    }
    let mut out = Vec::new();
    for (what, labels) in [("truth", RegLabels::Truth(&t)), ("predicted", RegLabels::Predicted)] {
        let a = u.forward(x.as_tensor(), labels, 7)?;
        let b = u.forward_portable(x.as_tensor(), labels, 7)?;
        out.push((format!("{what} output"), to_vec(&a)?, to_vec(&b)?));
        let (ga, gb) = ((&a * &r)?.sum_all()?.backward()?, (&b * &r)?.sum_all()?.backward()?);
        for (name, v) in &vars {
            let (gv, pv) = (ga.get(v).expect("gradient"), gb.get(v).expect("portable gradient"));
            out.push((format!("{what} {name}"), to_vec(gv)?, to_vec(pv)?));
        }
    }
    Ok(out)
}

#[test]
fn every_level_matches_the_portable_composition() -> Result<()> {
    let levels = levels_to_test();
    assert_eq!(levels[0], Level::Portable);
    for dtype in [DType::F64, DType::F32] {
        let tol = if dtype == DType::F64 { 1e-10 } else { 2e-4 };
        for &level in &levels {
            let pairs = pool(level, 2).map_err(candle_core::Error::wrap)?.install(|| both(dtype))?;
            for (what, got, want) in pairs {
                assert_close(&got, &want, tol, &format!("{dtype:?} at {level:?}: {what}"));
            }
        }
    }
    Ok(())
}
