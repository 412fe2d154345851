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
    let mut shift = 0.0;
    for k in 0..SHIFT {
        shift += (x + k as f64).ln();
    }
    let y = x + SHIFT as f64;
    let r = 1.0 / y;
    let r2 = r * r;
    let inner =
        1.0 / 12.0 - r2 * (1.0 / 360.0 - r2 * (1.0 / 1260.0 - r2 * (1.0 / 1680.0 - r2 / 1188.0)));
    (y - 0.5) * y.ln() - y + HALF_LN_2PI + r * inner - shift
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
