//! The Bhattacharyya regularizer of SPEC §3.1 on the logits: the loss and the closed-form
//! per-pixel gradient `G_BD`, both compositions of differentiable tensor ops, and the
//! dispatch of `G_BD` to the fused CPU kernel of `crate::cpu::bd` where it applies. No
//! sampling; ignored pixels (`target == ignore_index`) take no part.

use candle_core::{Result, Tensor};

use crate::{check_inputs, softmax_dim1, BC_FLOOR, PX_FLOOR};

/// The quantities of §3.1 shared by the loss and the gradient, all of dtype of the logits.
struct BdParts {
    /// `s`, (B, C, P).
    s: Tensor,
    /// `m_p`, (B, 1, P).
    mask: Tensor,
    /// `sqrt(max(P_X, PX_FLOOR))`, (B, C).
    sqrt_px: Tensor,
    /// `sqrt(P_Y)`, (B, C).
    sqrt_py: Tensor,
    /// `BC`, (B,).
    bc: Tensor,
    /// `[N_b > 0]`, (B,).
    valid: Tensor,
}

fn bd_parts(logits: &Tensor, target: &Tensor, ignore_index: u32, what: &str) -> Result<BdParts> {
    let (b, c, h, w) = check_inputs(logits, target, what)?;
    let dt = logits.dtype();
    let dev = logits.device();
    let p = h * w;
    let x = logits.reshape((b, c, p))?; // (B, C, P)
    let s = softmax_dim1(&x)?;
    // The labels (B, 1, P), m_p (B, 1, P), then [y_p = c] (B, C, P); labels ≥ C that are not
    // ignored count in N_b but in no class.
    let t = target.reshape((b, 1, p))?;
    let mask = t.ne(ignore_index)?.to_dtype(dt)?;
    let classes = Tensor::arange(0u32, c as u32, dev)?.reshape((1, c, 1))?;
    let onehot = t.broadcast_eq(&classes)?.to_dtype(dt)?;
    let n = mask.sum(2)?; // (B, 1)
    let valid = n.gt(0.0)?.to_dtype(dt)?.squeeze(1)?; // (B,)
    let n_safe = n.maximum(1.0)?;
    let px = s.broadcast_mul(&mask)?.sum(2)?.broadcast_div(&n_safe)?; // (B, C)
    let py = onehot.broadcast_mul(&mask)?.sum(2)?.broadcast_div(&n_safe)?; // (B, C)
    let sqrt_px = px.maximum(PX_FLOOR)?.sqrt()?;
    let sqrt_py = py.sqrt()?; // P_Y is data, no gradient flows into it
    let bc = (&sqrt_px * &sqrt_py)?.sum(1)?; // (B,)
    Ok(BdParts { s, mask, sqrt_px, sqrt_py, bc, valid })
}

/// The Bhattacharyya loss of SPEC §3.1, a scalar: `mean_b −ln(max(BC^b, 1e-12))` over the
/// images with at least one valid pixel (`target != ignore_index`); 0 when there is none.
///
/// `logits` (B, C, H, W) f32 or f64, `target` (B, H, W) u32 with labels in `0..C` or
/// `ignore_index`. Differentiable with respect to `logits`.
pub fn bd_loss(logits: &Tensor, target: &Tensor, ignore_index: u32) -> Result<Tensor> {
    let parts = bd_parts(logits, target, ignore_index, "bd_loss")?;
    let per_image = parts.bc.maximum(BC_FLOOR)?.log()?.neg()?; // (B,)
    let count = parts.valid.sum_all()?.maximum(1.0)?;
    (per_image * &parts.valid)?.sum_all()?.div(&count)
}

/// The per-pixel Bhattacharyya gradient `G_BD` of SPEC §3.1, of the shape of `logits`:
/// `G_BD[b,c,p] = m_p · s_{p,c} · (g_c − Σ_{c'} s_{p,c'} g_{c'})` with
/// `g_c = −sqrt(P_Y(c)) / (2 · BC · sqrt(P_X(c)))`.
///
/// It equals `B′ · N_b · ∂bd_loss/∂x` on every image with `N_b > 0` (`B′` the number of such
/// images) and is 0 on ignored pixels and on images with no valid pixel. `BC` is floored at
/// 1e-12 and `P_X(c)` at 1e-30 (reached only when `exp` underflows). Differentiable with
/// respect to `logits`: CPU tensors in f32 or f64 take the fused kernel
/// [`bd_grad_fused`](crate::bd_grad_fused) with its analytic backward, every other device or
/// dtype the composition of candle ops [`bd_grad_portable`].
pub fn bd_grad(logits: &Tensor, target: &Tensor, ignore_index: u32) -> Result<Tensor> {
    if crate::cpu::fast(logits) {
        crate::cpu::bd::bd_grad_fused(logits, target, ignore_index)
    } else {
        bd_grad_portable(logits, target, ignore_index)
    }
}

/// [`bd_grad`] as a composition of candle's differentiable ops, what non-CPU devices run:
/// the same formula, floors and zeros, on any device, f32 or f64.
pub fn bd_grad_portable(logits: &Tensor, target: &Tensor, ignore_index: u32) -> Result<Tensor> {
    let parts = bd_parts(logits, target, ignore_index, "bd_grad")?;
    // BC (B, 1). Then sqrt(P_Y) / sqrt(P_X) first, / (2 BC) second: the backward of a
    // division squares its divisor, and (sqrt(P_X) · BC)² at the floors (1e-54) underflows
    // in f32, turning 0 / 0 into NaN on an image without valid pixels.
    let bc = parts.bc.maximum(BC_FLOOR)?.unsqueeze(1)?;
    let g = ((&parts.sqrt_py / &parts.sqrt_px)?.broadcast_div(&(bc * 2.0)?)?).neg()?; // (B, C)
    let g = g.unsqueeze(2)?; // (B, C, 1)
    let sg = parts.s.broadcast_mul(&g)?.sum_keepdim(1)?; // (B, 1, P)
    let inner = g.broadcast_sub(&sg)?; // (B, C, P)
    let out = (&parts.s * inner)?.broadcast_mul(&parts.mask)?;
    out.reshape(logits.shape())
}
