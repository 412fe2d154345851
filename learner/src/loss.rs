//! PPO losses and update-step utilities.
//!
//! Each follows cleanrl's `ppo_continuous_action.py` (Huang et al. 2022, "The 37
//! implementation details of PPO"), which in turn follows Schulman et al. 2017, "Proximal
//! policy optimization algorithms"; the Huber value loss follows MAPPO (Yu et al. 2022,
//! `onpolicy/algorithms/r_mappo/r_mappo.py`).

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};

use crate::error::{LearnerError, Result};

/// Output of [`clipped_surrogate`].
#[derive(Debug, Clone)]
pub struct SurrogateOut {
    /// Scalar policy loss to *minimise*: `mean(max(−A·r, −A·clip(r, 1−ε, 1+ε)))`.
    pub loss: Tensor,
    /// cleanrl's `approx_kl`, the low-variance unbiased "k3" estimator of KL(old ‖ new):
    /// `mean((r − 1) − ln r)` (Schulman 2020, "Approximating KL divergence").
    pub approx_kl: f32,
    /// cleanrl's `old_approx_kl`, `mean(−ln r)` (the naive estimator, logged for comparison).
    pub old_approx_kl: f32,
    /// Fraction of samples whose ratio left the trust region: `mean(|r − 1| > ε)`.
    pub clipfrac: f32,
}

use crate::error::check_same_shape as check_same;

/// The PPO clipped surrogate objective (Schulman et al. 2017, eq. 7), negated for
/// minimisation, as cleanrl computes `pg_loss`.
///
/// `new_logp` `[M]` carries gradients; `old_logp` and `adv` `[M]` are rollout data (detached
/// here defensively). The two diagnostics are computed without gradient and fetched with a
/// single host sync.
///
/// With `weight = Some(w)` this is **decoupled PPO** (Hilton, Cobbe & Schulman 2022, "Batch
/// size-invariance for policy optimization", eq. 3): `old_logp` is then the *proximal*
/// policy's log-prob (the learner's policy at the start of the update, which the clip keeps
/// the new policy close to) and `w = min(π_prox / π_behaviour, ρ̄)` a truncated importance
/// weight (V-trace's ρ̄, Espeholt et al. 2018) that corrects for data collected by an older
/// policy: `loss = mean(w · max(−A·r, −A·clip(r)))`. `w = 1` everywhere is plain PPO.
pub fn clipped_surrogate(
    new_logp: &Tensor,
    old_logp: &Tensor,
    adv: &Tensor,
    clip_coef: f32,
    weight: Option<&Tensor>,
) -> Result<SurrogateOut> {
    check_same("surrogate old_logp", new_logp, old_logp)?;
    check_same("surrogate advantages", new_logp, adv)?;
    if let Some(w) = weight {
        check_same("surrogate importance weights", new_logp, w)?;
    }
    let eps = f64::from(clip_coef);
    let logratio = (new_logp - old_logp.detach())?;
    let ratio = logratio.exp()?;
    let neg_adv = adv.detach().neg()?;
    let pg1 = (&neg_adv * &ratio)?;
    let pg2 = (&neg_adv * ratio.clamp(1.0 - eps, 1.0 + eps)?)?;
    let per_sample = pg1.maximum(&pg2)?;
    let loss = match weight {
        Some(w) => (per_sample * w.detach())?.mean_all()?,
        None => per_sample.mean_all()?,
    };

    let (r, lr) = (ratio.detach(), logratio.detach());
    let approx_kl = ((&r - 1.0)? - &lr)?.mean_all()?;
    let old_approx_kl = lr.neg()?.mean_all()?;
    let clipfrac = (&r - 1.0)?
        .abs()?
        .gt(eps)?
        .to_dtype(r.dtype())?
        .mean_all()?;
    let stats = Tensor::stack(&[approx_kl, old_approx_kl, clipfrac], 0)?
        .to_dtype(DType::F32)?
        .to_vec1::<f32>()?;
    Ok(SurrogateOut {
        loss,
        approx_kl: stats[0],
        old_approx_kl: stats[1],
        clipfrac: stats[2],
    })
}

/// Elementwise Huber loss, `½e²` for `|e| ≤ δ` and `δ(|e| − ½δ)` beyond, composed as
/// `½q² + δ(|e| − q)` with `q = min(|e|, δ)` so it is differentiable with candle ops.
fn huber(err: &Tensor, delta: f64) -> Result<Tensor> {
    let a = err.abs()?;
    let q = a.clamp(0.0, delta)?;
    Ok(((q.sqr()? * 0.5)? + ((a - &q)? * delta)?)?)
}

/// Elementwise value error: `½e²`, or Huber with `huber_delta` (MAPPO's `huber_loss`).
fn value_err(err: &Tensor, huber_delta: Option<f32>) -> Result<Tensor> {
    match huber_delta {
        Some(d) => huber(err, f64::from(d)),
        None => Ok((err.sqr()? * 0.5)?),
    }
}

/// Critic loss (a scalar to minimise).
///
/// * `clip = None`: `mean(ℓ(V − R))`.
/// * `clip = Some(ε)`: cleanrl's clipped value loss
///   `mean(max(ℓ(V − R), ℓ(V_old + clip(V − V_old, −ε, ε) − R)))`
///   (`0.5·mean(max(unclipped², clipped²))` when ℓ is the square).
///
/// `ℓ(e) = ½e²`, or Huber with parameter `huber_delta` (MAPPO's default for its critic, more
/// robust to the outlier returns of sparse success rewards). All inputs `[M]`; `old_v` and
/// `returns` are detached.
pub fn value_loss(
    new_v: &Tensor,
    old_v: &Tensor,
    returns: &Tensor,
    clip: Option<f32>,
    huber_delta: Option<f32>,
) -> Result<Tensor> {
    check_same("value loss old values", new_v, old_v)?;
    check_same("value loss returns", new_v, returns)?;
    let returns = returns.detach();
    let unclipped = value_err(&(new_v - &returns)?, huber_delta)?;
    let per_sample = match clip {
        None => unclipped,
        Some(c) => {
            let c = f64::from(c);
            let old_v = old_v.detach();
            let v_clipped = (&old_v + (new_v - &old_v)?.clamp(-c, c)?)?;
            let clipped = value_err(&(v_clipped - &returns)?, huber_delta)?;
            unclipped.maximum(&clipped)?
        }
    };
    Ok(per_sample.mean_all()?)
}

/// Rescales the gradients of `vars` in place so that their global L2 norm is at most
/// `max_norm` (PyTorch's `clip_grad_norm_`, used by cleanrl with `max_grad_norm = 0.5`), and
/// returns the norm *before* clipping.
///
/// The norm is computed on device and fetched with one host sync (per-var squared sums are
/// stacked and summed first). Scale factor `max_norm / (norm + 1e-6)`, applied only when
/// `norm > max_norm`. Vars without a gradient are skipped; list each var once.
///
/// # Errors
/// a non-finite-value error ([`LearnerError::non_finite`]) if the norm is NaN or infinite — the caller should skip the
/// optimiser step rather than write NaNs into the parameters (the grads are left untouched).
pub fn clip_grad_norm(vars: &[Var], grads: &mut GradStore, max_norm: f32) -> Result<f32> {
    let mut sq = Vec::with_capacity(vars.len());
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq.push(g.to_dtype(DType::F32)?.sqr()?.sum_all()?);
        }
    }
    if sq.is_empty() {
        return Ok(0.0);
    }
    let norm = Tensor::stack(&sq, 0)?
        .sum_all()?
        .sqrt()?
        .to_scalar::<f32>()?;
    if !norm.is_finite() {
        return Err(LearnerError::non_finite(format!("gradient norm ({norm})")));
    }
    if norm > max_norm {
        let scale = f64::from(max_norm) / (f64::from(norm) + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// `1 − Var(target − pred) / Var(target)` (population variances), the critic diagnostic cleanrl
/// logs as `explained_variance`: 1 is perfect, 0 is no better than predicting the mean, and
/// NaN when the targets have zero variance (as cleanrl returns `np.nan`) or lengths differ
/// or are 0.
pub fn explained_variance(pred: &[f32], target: &[f32]) -> f32 {
    if pred.len() != target.len() || target.is_empty() {
        return f32::NAN;
    }
    let n = target.len() as f64;
    let var = |it: &mut dyn Iterator<Item = f64>| {
        let xs: Vec<f64> = it.collect();
        let m = xs.iter().sum::<f64>() / n;
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n
    };
    let var_y = var(&mut target.iter().map(|&y| f64::from(y)));
    if var_y == 0.0 {
        return f32::NAN;
    }
    let var_res = var(&mut pred
        .iter()
        .zip(target)
        .map(|(&p, &y)| f64::from(y) - f64::from(p)));
    (1.0 - var_res / var_y) as f32
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    /// ε = 0.2, ratios r = [0.5, 0.9, 1.0, 1.3, 1.1, 0.7], A = [1, −1, 2, 1, −2, −1]:
    ///   i  −A·r   −A·clip(r)  max    clipped?
    ///   0  −0.5   −0.8        −0.5   yes (|r−1| = .5)
    ///   1   0.9    0.9         0.9   no
    ///   2  −2.0   −2.0        −2.0   no
    ///   3  −1.3   −1.2        −1.2   yes
    ///   4   2.2    2.2         2.2   no
    ///   5   0.7    0.8         0.8   yes
    /// loss = (−0.5 + 0.9 − 2 − 1.2 + 2.2 + 0.8)/6 = 0.2/6 = 0.033333, clipfrac = 3/6.
    /// approx_kl = mean((r−1) − ln r) = 0.04958469931411469 and old_approx_kl = mean(−ln r) =
    /// 0.13291803264744798 (numpy). d loss/d new_logp = −A·r/6 where the unclipped branch is
    /// the max (0 where the clipped one wins, as PPO intends): [−0.5, 0.9, −2, 0, 2.2, 0]/6.
    #[test]
    fn clipped_surrogate_hand_computed() {
        let r = [0.5f32, 0.9, 1.0, 1.3, 1.1, 0.7];
        let old = [-1.0f32, -0.5, 0.3, -2.0, 0.0, -1.5];
        let new: Vec<f32> = old.iter().zip(&r).map(|(o, r)| o + r.ln()).collect();
        let new = Var::new(new.as_slice(), &Device::Cpu).unwrap();
        let adv = t(&[1.0, -1.0, 2.0, 1.0, -2.0, -1.0]);
        let out = clipped_surrogate(new.as_tensor(), &t(&old), &adv, 0.2, None).unwrap();
        let loss = out.loss.to_scalar::<f32>().unwrap();
        assert!((loss - 0.2 / 6.0).abs() < 1e-6, "{loss}");
        assert_eq!(out.clipfrac, 0.5);
        assert!(
            (out.approx_kl - 0.049_584_7).abs() < 1e-6,
            "{}",
            out.approx_kl
        );
        assert!(
            (out.old_approx_kl - 0.132_918).abs() < 1e-6,
            "{}",
            out.old_approx_kl
        );
        let g = out.loss.backward().unwrap();
        let g = g.get(new.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let want = [-0.5f32, 0.9, -2.0, 0.0, 2.2, 0.0].map(|x| x / 6.0);
        for (a, b) in g.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{g:?}");
        }
        assert!(clipped_surrogate(new.as_tensor(), &t(&old[..5]), &adv, 0.2, None).is_err());
        // Decoupled PPO: weights scale each sample's term. w = [1, 0.5, 1, 1, 0, 1] gives
        // (−0.5 + 0.45 − 2 − 1.2 + 0 + 0.8)/6 = −2.45/6, and scales the gradient likewise.
        let w = t(&[1.0, 0.5, 1.0, 1.0, 0.0, 1.0]);
        let out = clipped_surrogate(new.as_tensor(), &t(&old), &adv, 0.2, Some(&w)).unwrap();
        let loss = out.loss.to_scalar::<f32>().unwrap();
        assert!((loss + 2.45 / 6.0).abs() < 1e-6, "{loss}");
        let g = out.loss.backward().unwrap();
        let g = g.get(new.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let want = [-0.5f32, 0.45, -2.0, 0.0, 0.0, 0.0].map(|x| x / 6.0);
        for (a, b) in g.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{g:?}");
        }
    }

    /// new_v = [1, 2, 0], old_v = [0.5, 2.5, 0], R = [2, 1, 0.5]; errors e = [−1, 1, −0.5].
    /// clip 0.2: V_clip = [0.7, 2.3, 0], e_c = [−1.3, 1.3, −0.5].
    /// squared: no clip ½·mean(1, 1, .25) = 0.375; clip ½·mean(1.69, 1.69, .25) = 0.605.
    /// Huber δ = 0.5: h(±1) = .5·(1 − .25) = .375, h(.5) = .125 → mean 0.291667;
    /// with clip h(±1.3) = .5·(1.3 − .25) = .525 → mean(.525, .525, .125) = 0.391667.
    #[test]
    fn value_loss_variants_hand_computed() {
        let (nv, ov, r) = (
            t(&[1.0, 2.0, 0.0]),
            t(&[0.5, 2.5, 0.0]),
            t(&[2.0, 1.0, 0.5]),
        );
        let cases = [
            (None, None, 0.375),
            (Some(0.2), None, 0.605),
            (None, Some(0.5), 0.875 / 3.0),
            (Some(0.2), Some(0.5), 1.175 / 3.0),
        ];
        for (clip, huber, want) in cases {
            let got = value_loss(&nv, &ov, &r, clip, huber)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(
                (got - want).abs() < 1e-6,
                "{clip:?} {huber:?}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn clip_grad_norm_scales_and_reports_pre_clip_norm() {
        let dev = Device::Cpu;
        let a = Var::new(&[1.0f32, 2.0, 3.0], &dev).unwrap();
        let b = Var::new(&[0.5f32, -0.5], &dev).unwrap();
        let loss = |c1: &[f32], c2: &[f32]| {
            ((a.as_tensor() * t(c1)).unwrap().sum_all().unwrap()
                + (b.as_tensor() * t(c2)).unwrap().sum_all().unwrap())
            .unwrap()
        };
        let vars = [a.clone(), b.clone()];
        // grads [3, 0, 0] and [0, 4]: global norm 5.
        let mut g = loss(&[3.0, 0.0, 0.0], &[0.0, 4.0]).backward().unwrap();
        let norm = clip_grad_norm(&vars, &mut g, 1.0).unwrap();
        assert!((norm - 5.0).abs() < 1e-6);
        let ga = g.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let gb = g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert!(
            (ga[0] - 0.6).abs() < 1e-6 && (gb[1] - 0.8).abs() < 1e-6,
            "{ga:?} {gb:?}"
        );
        // Below the threshold: untouched.
        let mut g = loss(&[3.0, 0.0, 0.0], &[0.0, 4.0]).backward().unwrap();
        assert!((clip_grad_norm(&vars, &mut g, 10.0).unwrap() - 5.0).abs() < 1e-6);
        assert_eq!(
            g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap(),
            vec![0.0, 4.0]
        );
        // Non-finite: an error, grads untouched.
        let mut g = loss(&[f32::NAN, 0.0, 0.0], &[0.0, 4.0]).backward().unwrap();
        assert!(matches!(
            clip_grad_norm(&vars, &mut g, 1.0),
            Err(e) if e.non_finite_what().is_some()
        ));
    }

    #[test]
    fn explained_variance_cases() {
        // 1 − var([0, 0, 0, 1]) / var([1, 2, 3, 4]) = 1 − 0.1875/1.25 = 0.85
        let ev = explained_variance(&[1.0, 2.0, 3.0, 3.0], &[1.0, 2.0, 3.0, 4.0]);
        assert!((ev - 0.85).abs() < 1e-6);
        assert_eq!(explained_variance(&[1.0, 2.0], &[1.0, 2.0]), 1.0);
        assert!(explained_variance(&[1.0, 2.0], &[3.0, 3.0]).is_nan());
        assert!(explained_variance(&[1.0], &[1.0, 2.0]).is_nan());
    }
}
