//! Special functions composed from differentiable candle ops.
//!
//! candle 0.11 has no `lgamma`/`digamma`/`softplus`/`log1p` kernels (STACK-NOTES §4), but the
//! Beta policy needs `ln B(α, β)` in its log-prob and `ψ` in its entropy and KL, *with
//! gradients*. Building them from `log`, `recip`, `sqr`, affine ops and additions means
//! autograd comes for free and works on every device: the derivative of [`lgamma`] is (to
//! rounding) [`digamma`], and the derivative of [`digamma`] is the trigamma function.
//!
//! Method (valid for `x > 0` only; no reflection formula): shift the argument by the
//! recurrence `Γ(x) = Γ(x+6) / (x (x+1) ... (x+5))` so that `y = x + 6 ≥ 6`, then use the
//! Stirling / asymptotic series at `y`, whose truncation error there is ~1e-11
//! (Abramowitz & Stegun 6.1.41 and 6.3.18; one term more than STACK-NOTES §4's version, whose
//! error at y = 6 is ~1e-10). Cost: about 30 elementwise ops per call.
//!
//! All functions work in the input's dtype (f32 in training, f64 in the gradient tests).
//!
//! On the CPU, [`lgamma`] and [`digamma`] run as single elementwise custom ops computing the
//! same series in f64 per element, with backward passes `ψ` and trigamma `ψ₁` (also custom
//! ops): the composed form's 30-odd tensor ops per call, each with its own backward, were
//! a large part of a Beta policy's update. The composed form ([`lgamma_composed`],
//! [`digamma_composed`]) stays for other devices and as the tests' reference.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

/// `ln(2π) / 2`.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// How far the argument is shifted up by the recurrence before the asymptotic series is used.
const SHIFT: usize = 6;

/// `ln Γ(x)` for one `x > 0` (the series of [`lgamma_composed`], in f64).
pub fn lgamma_f64(x: f64) -> f64 {
    // Σ ln(x + k) as the log of one product: one `ln` instead of six (the product of six
    // factors stays far inside f64's range for any x below 1e50).
    let mut prod = 1.0;
    for k in 0..SHIFT {
        prod *= x + k as f64;
    }
    let shift = prod.ln();
    let y = x + SHIFT as f64;
    let r = 1.0 / y;
    let r2 = r * r;
    let inner =
        1.0 / 12.0 - r2 * (1.0 / 360.0 - r2 * (1.0 / 1260.0 - r2 * (1.0 / 1680.0 - r2 / 1188.0)));
    (y - 0.5) * y.ln() - y + HALF_LN_2PI + r * inner - shift
}

/// `(α−1) ln x + (β−1) ln(1−x) − ln B(α, β)` for one element (the fused op's forward, and the
/// host-side action path's, so both give the same bits).
pub fn beta_log_density_f64(a: f64, b: f64, x: f64) -> f64 {
    (a - 1.0) * x.ln() + (b - 1.0) * (1.0 - x).ln() - lgamma_f64(a) - lgamma_f64(b)
        + lgamma_f64(a + b)
}

/// `1 + softplus(h)` for one element (the fused op's forward, and the host-side action path's).
pub fn one_plus_softplus_f64(h: f64) -> f64 {
    1.0 + h.max(0.0) + (-h.abs()).exp().ln_1p()
}

/// `ψ(x)` for one `x > 0`.
pub fn digamma_f64(x: f64) -> f64 {
    let mut acc = 0.0;
    for k in 0..SHIFT {
        acc += 1.0 / (x + k as f64);
    }
    let y = x + SHIFT as f64;
    let r = 1.0 / y;
    let r2 = r * r;
    let inner =
        1.0 / 12.0 - r2 * (1.0 / 120.0 - r2 * (1.0 / 252.0 - r2 * (1.0 / 240.0 - r2 / 132.0)));
    y.ln() - 0.5 * r - r2 * inner - acc
}

/// Trigamma `ψ₁(x) = ψ'(x)` for one `x > 0`: `Σ_{k=0}^{5} 1/(x+k)² + ψ₁(y)` with
/// `ψ₁(y) ≈ 1/y + 1/(2y²) + 1/(6y³) − 1/(30y⁵) + 1/(42y⁷) − 1/(30y⁹) + 5/(66y¹¹)`
/// (Abramowitz & Stegun 6.4.12).
pub fn trigamma_f64(x: f64) -> f64 {
    let mut acc = 0.0;
    for k in 0..SHIFT {
        let z = x + k as f64;
        acc += 1.0 / (z * z);
    }
    let y = x + SHIFT as f64;
    let r = 1.0 / y;
    let r2 = r * r;
    let series = r
        + 0.5 * r2
        + r * r2
            * (1.0 / 6.0
                - r2 * (1.0 / 30.0 - r2 * (1.0 / 42.0 - r2 * (1.0 / 30.0 - r2 * 5.0 / 66.0))));
    acc + series
}

/// Which special function an elementwise op computes.
#[derive(Clone, Copy)]
enum Special {
    Lgamma,
    Digamma,
    Trigamma,
}

impl CustomOp1 for Special {
    fn name(&self) -> &'static str {
        match self {
            Self::Lgamma => "lgamma",
            Self::Digamma => "digamma",
            Self::Trigamma => "trigamma",
        }
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        use candle_core::cpu_backend::unary_map;
        let f: fn(f64) -> f64 = match self {
            Self::Lgamma => lgamma_f64,
            Self::Digamma => digamma_f64,
            Self::Trigamma => trigamma_f64,
        };
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(unary_map(v, l, |x| f(f64::from(x)) as f32)),
            CpuStorage::F64(v) => CpuStorage::F64(unary_map(v, l, f)),
            other => candle_core::bail!("{}: unsupported dtype {:?}", self.name(), other.dtype()),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        match self {
            Self::Lgamma => Ok(Some(grad.mul(&arg.apply_op1(Self::Digamma)?)?)),
            Self::Digamma => Ok(Some(grad.mul(&arg.apply_op1_no_bwd(&Self::Trigamma)?)?)),
            Self::Trigamma => Ok(None),
        }
    }
}

/// `ln Γ(x)` elementwise, for `x > 0` (one custom op on the CPU, [`lgamma_composed`]
/// elsewhere); its gradient is [`digamma`].
pub fn lgamma(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() {
        x.apply_op1(Special::Lgamma)
    } else {
        lgamma_composed(x)
    }
}

/// `ψ(x)` elementwise, for `x > 0` (one custom op on the CPU, [`digamma_composed`]
/// elsewhere); its gradient is trigamma.
pub fn digamma(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() {
        x.apply_op1(Special::Digamma)
    } else {
        digamma_composed(x)
    }
}

/// `ln Γ(x)` elementwise, for `x > 0`, composed from differentiable candle ops.
///
/// `ln Γ(x) = ln Γ(x+6) − Σ_{k=0}^{5} ln(x+k)`, and with `y = x+6`
/// `ln Γ(y) ≈ (y−½) ln y − y + ½ ln 2π + 1/(12y) − 1/(360y³) + 1/(1260y⁵) − 1/(1680y⁷) + 1/(1188y⁹)`.
pub fn lgamma_composed(x: &Tensor) -> Result<Tensor> {
    let mut shift = x.log()?;
    for k in 1..SHIFT {
        shift = (shift + (x + k as f64)?.log()?)?;
    }
    let y = (x + SHIFT as f64)?;
    let r = y.recip()?;
    let r2 = r.sqr()?;
    let inner = (1.0 / 1680.0 - (&r2 * (1.0 / 1188.0))?)?;
    let inner = (1.0 / 1260.0 - (&r2 * inner)?)?;
    let inner = (1.0 / 360.0 - (&r2 * inner)?)?;
    let inner = (1.0 / 12.0 - (&r2 * inner)?)?;
    let stirling = (((&y - 0.5)? * y.log()?)? - &y)?;
    ((stirling + HALF_LN_2PI)? + (&r * inner)?)? - shift
}

/// `ψ(x) = d/dx ln Γ(x)` elementwise, for `x > 0`, composed from differentiable candle ops.
/// Its autograd derivative is trigamma.
///
/// `ψ(x) = ψ(x+6) − Σ_{k=0}^{5} 1/(x+k)`, and with `y = x+6`
/// `ψ(y) ≈ ln y − 1/(2y) − 1/(12y²) + 1/(120y⁴) − 1/(252y⁶) + 1/(240y⁸) − 1/(132y¹⁰)`.
pub fn digamma_composed(x: &Tensor) -> Result<Tensor> {
    let mut acc = x.recip()?;
    for k in 1..SHIFT {
        acc = (acc + (x + k as f64)?.recip()?)?;
    }
    let y = (x + SHIFT as f64)?;
    let r = y.recip()?;
    let r2 = r.sqr()?;
    let inner = (1.0 / 240.0 - (&r2 * (1.0 / 132.0))?)?;
    let inner = (1.0 / 252.0 - (&r2 * inner)?)?;
    let inner = (1.0 / 120.0 - (&r2 * inner)?)?;
    let inner = (1.0 / 12.0 - (&r2 * inner)?)?;
    ((y.log()? - (&r * 0.5)?)? - (&r2 * inner)?)? - acc
}

/// `ln B(a, b) = ln Γ(a) + ln Γ(b) − ln Γ(a+b)` elementwise, for `a, b > 0`.
pub fn lbeta(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let ab = (a + b)?;
    (lgamma(a)? + lgamma(b)?)? - lgamma(&ab)?
}

/// `softplus(x) = ln(1 + eˣ)` elementwise, computed as `relu(x) + ln(1 + e^{−|x|})` so that
/// `exp` never overflows for large `x` (candle has neither softplus nor log1p). Differentiable
/// everywhere, with the correct derivative ½ at 0 (candle's relu and abs both take the `≥ 0`
/// branch there, and the two branches' derivatives sum to ½).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// A contiguous CPU tensor's values as f64 (the fused ops compute in f64 whatever the dtype).
fn host_f64(s: &CpuStorage, l: &Layout, what: &str) -> Result<Vec<f64>> {
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("{what}: non-contiguous input");
    };
    Ok(match s {
        CpuStorage::F32(v) => v[a..b].iter().map(|x| f64::from(*x)).collect(),
        CpuStorage::F64(v) => v[a..b].to_vec(),
        other => candle_core::bail!("{what}: unsupported dtype {:?}", other.dtype()),
    })
}

/// f64 values back into storage of `like`'s dtype.
fn storage_like(like: &CpuStorage, v: Vec<f64>) -> CpuStorage {
    match like {
        CpuStorage::F64(_) => CpuStorage::F64(v),
        _ => CpuStorage::F32(v.into_iter().map(|x| x as f32).collect()),
    }
}

/// A tensor's values as f64 (used inside backward passes of the fused ops).
fn tensor_f64(t: &Tensor) -> Result<Vec<f64>> {
    t.flatten_all()?
        .to_dtype(candle_core::DType::F64)?
        .to_vec1::<f64>()
}

fn check_same(what: &str, ls: &[&Layout]) -> Result<()> {
    let first = ls[0].shape();
    if ls.iter().any(|l| l.shape() != first) {
        candle_core::bail!("{what}: operands differ in shape");
    }
    Ok(())
}

/// `(α−1) ln x + (β−1) ln(1−x) − ln B(α, β)` elementwise: the Beta log-density on the unit
/// interval, in one pass. Gradients: `∂/∂α = ln x − ψ(α) + ψ(α+β)`,
/// `∂/∂β = ln(1−x) − ψ(β) + ψ(α+β)`, `∂/∂x = (α−1)/x − (β−1)/(1−x)` (only when `x` needs one).
struct BetaLogDensity;

impl candle_core::CustomOp3 for BetaLogDensity {
    fn name(&self) -> &'static str {
        "beta-log-density"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        check_same(self.name(), &[l1, l2, l3])?;
        let (a, b, x) = (
            host_f64(s1, l1, self.name())?,
            host_f64(s2, l2, self.name())?,
            host_f64(s3, l3, self.name())?,
        );
        let out = a
            .iter()
            .zip(&b)
            .zip(&x)
            .map(|((a, b), x)| beta_log_density_f64(*a, *b, *x))
            .collect();
        Ok((storage_like(s1, out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        alpha: &Tensor,
        beta: &Tensor,
        x: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (a, b, xs, g) = (
            tensor_f64(alpha)?,
            tensor_f64(beta)?,
            tensor_f64(x)?,
            tensor_f64(grad)?,
        );
        let mut da = Vec::with_capacity(a.len());
        let mut db = Vec::with_capacity(a.len());
        for i in 0..a.len() {
            let psi_ab = digamma_f64(a[i] + b[i]);
            da.push(g[i] * (xs[i].ln() - digamma_f64(a[i]) + psi_ab));
            db.push(g[i] * ((1.0 - xs[i]).ln() - digamma_f64(b[i]) + psi_ab));
        }
        let dx = if x.track_op() {
            let v: Vec<f64> = (0..a.len())
                .map(|i| g[i] * ((a[i] - 1.0) / xs[i] - (b[i] - 1.0) / (1.0 - xs[i])))
                .collect();
            Some(back(v, x)?)
        } else {
            None
        };
        Ok((Some(back(da, alpha)?), Some(back(db, beta)?), dx))
    }
}

/// Per-dimension entropy of Beta(α, β) on the unit interval, in one pass:
/// `ln B(α,β) − (α−1)ψ(α) − (β−1)ψ(β) + (α+β−2)ψ(α+β)`. Gradients:
/// `∂/∂α = −(α−1)ψ₁(α) + (α+β−2)ψ₁(α+β)`, `∂/∂β = −(β−1)ψ₁(β) + (α+β−2)ψ₁(α+β)`.
struct BetaEntropy;

impl candle_core::CustomOp2 for BetaEntropy {
    fn name(&self) -> &'static str {
        "beta-entropy"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        check_same(self.name(), &[l1, l2])?;
        let (a, b) = (
            host_f64(s1, l1, self.name())?,
            host_f64(s2, l2, self.name())?,
        );
        let out = a
            .iter()
            .zip(&b)
            .map(|(a, b)| {
                let ab = a + b;
                lgamma_f64(*a) + lgamma_f64(*b)
                    - lgamma_f64(ab)
                    - (a - 1.0) * digamma_f64(*a)
                    - (b - 1.0) * digamma_f64(*b)
                    + (ab - 2.0) * digamma_f64(ab)
            })
            .collect();
        Ok((storage_like(s1, out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        alpha: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (a, b, g) = (tensor_f64(alpha)?, tensor_f64(beta)?, tensor_f64(grad)?);
        let mut da = Vec::with_capacity(a.len());
        let mut db = Vec::with_capacity(a.len());
        for i in 0..a.len() {
            let ab = a[i] + b[i];
            let t_ab = (ab - 2.0) * trigamma_f64(ab);
            da.push(g[i] * (t_ab - (a[i] - 1.0) * trigamma_f64(a[i])));
            db.push(g[i] * (t_ab - (b[i] - 1.0) * trigamma_f64(b[i])));
        }
        Ok((Some(back(da, alpha)?), Some(back(db, beta)?)))
    }
}

/// `1 + softplus(h)` elementwise (the Beta head's concentration map), in one pass; its
/// gradient is the logistic sigmoid of `h`.
struct OnePlusSoftplus;

impl CustomOp1 for OnePlusSoftplus {
    fn name(&self) -> &'static str {
        "one-plus-softplus"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let h = host_f64(s, l, self.name())?;
        let out = h.into_iter().map(one_plus_softplus_f64).collect();
        Ok((storage_like(s, out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (h, g) = (tensor_f64(arg)?, tensor_f64(grad)?);
        let d: Vec<f64> = h
            .iter()
            .zip(&g)
            .map(|(h, g)| g / (1.0 + (-h).exp()))
            .collect();
        Ok(Some(back(d, arg)?))
    }
}

/// A gradient vector shaped and typed like `like`.
fn back(v: Vec<f64>, like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, like.shape(), like.device())?.to_dtype(like.dtype())
}

fn fused_ok(t: &Tensor) -> bool {
    t.device().is_cpu() && matches!(t.dtype(), candle_core::DType::F32 | candle_core::DType::F64)
}

/// `(α−1) ln x + (β−1) ln(1−x) − ln B(α, β)` elementwise, for `α, β > 0`, `0 < x < 1` (one
/// fused op on the CPU, composed from differentiable ops elsewhere).
pub fn beta_log_density(alpha: &Tensor, beta: &Tensor, x: &Tensor) -> Result<Tensor> {
    if fused_ok(alpha) {
        alpha
            .contiguous()?
            .apply_op3(&beta.contiguous()?, &x.contiguous()?, BetaLogDensity)
    } else {
        let lp = (((alpha - 1.0)? * x.log()?)? + ((beta - 1.0)? * (1.0 - x)?.log()?)?)?;
        lp - lbeta(alpha, beta)?
    }
}

/// Per-dimension entropy of Beta(α, β) on the unit interval (one fused op on the CPU).
pub fn beta_entropy(alpha: &Tensor, beta: &Tensor) -> Result<Tensor> {
    if fused_ok(alpha) {
        alpha
            .contiguous()?
            .apply_op2(&beta.contiguous()?, BetaEntropy)
    } else {
        let ab = (alpha + beta)?;
        let h = (lbeta(alpha, beta)? - ((alpha - 1.0)? * digamma(alpha)?)?)?;
        let h = (h - ((beta - 1.0)? * digamma(beta)?)?)?;
        h + ((&ab - 2.0)? * digamma(&ab)?)?
    }
}

/// `1 + softplus(h)` elementwise (one fused op on the CPU).
pub fn one_plus_softplus(h: &Tensor) -> Result<Tensor> {
    if fused_ok(h) {
        h.contiguous()?.apply_op1(OnePlusSoftplus)
    } else {
        softplus(h)? + 1.0
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    const XS: [f64; 7] = [0.1, 0.5, 1.0, 1.5, 3.7, 10.0, 50.0];
    // python3 -c "
    // from scipy.special import gammaln, digamma, polygamma
    // xs = [0.1, 0.5, 1.0, 1.5, 3.7, 10.0, 50.0]
    // print([float(gammaln(x)) for x in xs]); print([float(digamma(x)) for x in xs])
    // print([float(polygamma(1, x)) for x in xs])"   # scipy 1.17.1
    const LGAMMA: [f64; 7] = [
        2.252712651734206,
        0.5723649429247,
        0.0,
        -0.12078223763524526,
        1.428072326665388,
        12.801827480081469,
        144.56574394634487,
    ];
    const DIGAMMA: [f64; 7] = [
        -10.423754940411076,
        -1.9635100260214235,
        -0.5772156649015329,
        0.03648997397857652,
        1.1671535393615113,
        2.251752589066721,
        3.9019896734278925,
    ];
    const TRIGAMMA: [f64; 7] = [
        101.43329915079275,
        4.93480220054468,
        1.6449340668482266,
        0.9348022005446793,
        0.31003785767003833,
        0.10516633568168576,
        0.020201333226697128,
    ];

    fn close(got: &[f64], want: &[f64], rtol: f64, atol: f64) {
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= atol + rtol * w.abs(),
                "index {i}: got {g}, want {w}"
            );
        }
    }

    fn lbeta_composed(a: &Tensor, b: &Tensor) -> Tensor {
        let ab = (a + b).unwrap();
        ((lgamma_composed(a).unwrap() + lgamma_composed(b).unwrap()).unwrap()
            - lgamma_composed(&ab).unwrap())
        .unwrap()
    }

    fn as_f64(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap()
    }

    #[test]
    fn lgamma_digamma_match_scipy_f64_and_f32() {
        let dev = Device::Cpu;
        let x64 = Tensor::new(&XS, &dev).unwrap();
        close(&as_f64(&lgamma(&x64).unwrap()), &LGAMMA, 1e-11, 1e-11);
        close(&as_f64(&digamma(&x64).unwrap()), &DIGAMMA, 1e-11, 1e-11);
        let x32 = x64.to_dtype(DType::F32).unwrap();
        close(&as_f64(&lgamma(&x32).unwrap()), &LGAMMA, 2e-6, 2e-6);
        close(&as_f64(&digamma(&x32).unwrap()), &DIGAMMA, 2e-6, 2e-6);
    }

    #[test]
    fn grad_of_lgamma_is_digamma_and_grad_of_digamma_is_trigamma() {
        let dev = Device::Cpu;
        let x = Var::new(&XS, &dev).unwrap();
        let g = lgamma(x.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        close(
            &as_f64(g.get(x.as_tensor()).unwrap()),
            &DIGAMMA,
            1e-11,
            1e-11,
        );
        let g = digamma(x.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        close(
            &as_f64(g.get(x.as_tensor()).unwrap()),
            &TRIGAMMA,
            1e-9,
            1e-10,
        );

        // f32, as used in training.
        let x = Var::new(&XS.map(|v| v as f32), &dev).unwrap();
        let g = lgamma(x.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        close(&as_f64(g.get(x.as_tensor()).unwrap()), &DIGAMMA, 1e-5, 1e-5);
    }

    #[test]
    fn composed_forms_match_the_custom_ops() {
        let dev = Device::Cpu;
        let x64 = Tensor::new(&XS, &dev).unwrap();
        close(
            &as_f64(&lgamma_composed(&x64).unwrap()),
            &LGAMMA,
            1e-11,
            1e-11,
        );
        close(
            &as_f64(&digamma_composed(&x64).unwrap()),
            &DIGAMMA,
            1e-11,
            1e-11,
        );
        let t: Vec<f64> = XS.iter().map(|&x| trigamma_f64(x)).collect();
        close(&t, &TRIGAMMA, 1e-10, 1e-10);
    }

    /// The fused Beta ops against the composed forms, values and gradients (f64), and
    /// against hand values: Beta(2, 3) has density 12 x (1−x)², so at x = 0.5 the log-density
    /// is ln 1.5; its entropy is ln B(2,3) − ψ(2) − 2ψ(3) + 3ψ(5) = −0.2349066497880.
    #[test]
    fn fused_beta_ops_match_composed_forms_with_gradients() {
        let dev = Device::Cpu;
        let a0 = [1.05f64, 2.0, 3.7, 40.0, 1.5];
        let b0 = [1.3f64, 3.0, 1.01, 25.0, 8.0];
        let x0 = [0.2f64, 0.5, 0.93, 0.61, 1e-6];
        let h0 = [-30.0f64, -1.2, 0.0, 0.8, 35.0];
        let composed_lp = |a: &Tensor, b: &Tensor, x: &Tensor| {
            let lp = (((a - 1.0).unwrap() * x.log().unwrap()).unwrap()
                + ((b - 1.0).unwrap() * (1.0 - x).unwrap().log().unwrap()).unwrap())
            .unwrap();
            (lp - lbeta_composed(a, b)).unwrap()
        };
        let composed_h = |a: &Tensor, b: &Tensor| {
            let ab = (a + b).unwrap();
            let h = (lbeta_composed(a, b)
                - ((a - 1.0).unwrap() * digamma_composed(a).unwrap()).unwrap())
            .unwrap();
            let h = (h - ((b - 1.0).unwrap() * digamma_composed(b).unwrap()).unwrap()).unwrap();
            (h + ((&ab - 2.0).unwrap() * digamma_composed(&ab).unwrap()).unwrap()).unwrap()
        };
        let vars = || {
            (
                Var::new(&a0, &dev).unwrap(),
                Var::new(&b0, &dev).unwrap(),
                Var::new(&x0, &dev).unwrap(),
                Var::new(&h0, &dev).unwrap(),
            )
        };
        let run = |fused: bool| -> Vec<Vec<f64>> {
            let (a, b, x, h) = vars();
            let (a_, b_, x_, h_) = (a.as_tensor(), b.as_tensor(), x.as_tensor(), h.as_tensor());
            let (lp, ent, sp) = if fused {
                (
                    beta_log_density(a_, b_, x_).unwrap(),
                    beta_entropy(a_, b_).unwrap(),
                    one_plus_softplus(h_).unwrap(),
                )
            } else {
                (
                    composed_lp(a_, b_, x_),
                    composed_h(a_, b_),
                    (softplus(h_).unwrap() + 1.0).unwrap(),
                )
            };
            // Distinct weights per output, so every gradient path is exercised.
            let loss = ((lp.sum_all().unwrap() + (ent.sum_all().unwrap() * 0.7).unwrap()).unwrap()
                + (sp.sum_all().unwrap() * 1.3).unwrap())
            .unwrap();
            let g = loss.backward().unwrap();
            let mut out = vec![as_f64(&lp), as_f64(&ent), as_f64(&sp)];
            for v in [&a, &b, &x, &h] {
                out.push(as_f64(g.get(v.as_tensor()).unwrap()));
            }
            out
        };
        let (f, c) = (run(true), run(false));
        for (k, (got, want)) in f.iter().zip(&c).enumerate() {
            // The composed x-gradient at x = 1e-6 is ~1e4; relative tolerance covers it.
            close(got, want, 1e-9, 1e-9 * (k as f64 + 1.0));
        }
        let one = |a: f64, b: f64| -> (Tensor, Tensor) {
            (
                Tensor::new(&[a], &dev).unwrap(),
                Tensor::new(&[b], &dev).unwrap(),
            )
        };
        let (a, b) = one(2.0, 3.0);
        let x = Tensor::new(&[0.5f64], &dev).unwrap();
        close(
            &as_f64(&beta_log_density(&a, &b, &x).unwrap()),
            &[1.5f64.ln()],
            1e-12,
            1e-12,
        );
        close(
            &as_f64(&beta_entropy(&a, &b).unwrap()),
            &[-0.234_906_649_788_0],
            1e-11,
            1e-11,
        );
        // f32 tensors give the same values to f32 precision.
        let a32 = Tensor::new(&[2.0f32], &dev).unwrap();
        let b32 = Tensor::new(&[3.0f32], &dev).unwrap();
        let e = beta_entropy(&a32, &b32).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!((f64::from(e) + 0.234_906_649_788_0).abs() < 1e-6);
    }

    #[test]
    fn lbeta_matches_lgamma_identity() {
        // B(2, 3) = 1/12, B(0.5, 0.5) = π.
        let dev = Device::Cpu;
        let a = Tensor::new(&[2.0f64, 0.5], &dev).unwrap();
        let b = Tensor::new(&[3.0f64, 0.5], &dev).unwrap();
        let got = as_f64(&lbeta(&a, &b).unwrap());
        close(
            &got,
            &[(1.0f64 / 12.0).ln(), std::f64::consts::PI.ln()],
            1e-11,
            1e-11,
        );
    }

    #[test]
    fn softplus_is_stable_and_has_right_gradient() {
        let dev = Device::Cpu;
        let xs = [-30.0f64, -2.0, -0.5, 0.0, 0.5, 2.0, 30.0];
        // python3 -c "import numpy as np; print([float(np.logaddexp(0, x)) for x in
        //   [-30.0, -2.0, -0.5, 0.0, 0.5, 2.0, 30.0]])"
        let want = [
            9.357622968839737e-14,
            0.1269280110429725,
            0.4740769841801067,
            std::f64::consts::LN_2, // 0.6931471805599453
            0.9740769841801067,
            2.1269280110429727,
            30.000000000000092,
        ];
        let x = Var::new(&xs, &dev).unwrap();
        let y = softplus(x.as_tensor()).unwrap();
        close(&as_f64(&y), &want, 1e-12, 1e-15);
        // d/dx softplus = sigmoid(x).
        let g = y.sum_all().unwrap().backward().unwrap();
        let sig: Vec<f64> = xs.iter().map(|v| 1.0 / (1.0 + (-v).exp())).collect();
        close(&as_f64(g.get(x.as_tensor()).unwrap()), &sig, 1e-12, 1e-15);
        // No overflow in f32 for huge inputs.
        let big = Tensor::new(&[1e30f32, -1e30], &dev).unwrap();
        let out = softplus(&big).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(out, vec![1e30, 0.0]);
    }
}
