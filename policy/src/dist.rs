//! Action distributions for continuous control.
//!
//! Every robot emits a vector action of dimension `A`; a batch of `M` (robot, env, step)
//! samples is an `[M, A]` tensor. The action dimensions are independent given the state, so
//! every *per-sample* quantity (log-prob, entropy, KL) is **summed over `A`** and has shape
//! `[M]`, exactly as cleanrl's `ppo_continuous_action.py` does with `.sum(1)`.
//!
//! Two families:
//!
//! * [`DiagNormal`], the PPO default (Schulman et al. 2017; cleanrl). **Bounds policy:** actions
//!   are sampled *unbounded*; the environment clips them to `[low, high]`; and the log-prob is
//!   evaluated at the *unclipped* sample (cleanrl convention — the stored action is the raw
//!   sample, so the PPO ratio is between densities of the same point and stays unbiased; only
//!   the executed action is clipped).
//! * [`Beta`] on `[low, high]` (Chou, Maturana & Scherer 2017, "Improving stochastic policy
//!   gradients in continuous control with deep RL using the Beta distribution"): bounded
//!   support, so no clipping bias and no probability mass wasted outside the action box.
//!   α, β are built as `1 + softplus(h)` so both exceed 1 and the density is unimodal
//!   (no U-shaped or J-shaped densities with infinite density at the bounds).
//!
//! Sampling is done on the host from a caller-supplied `rand::Rng`, so rollouts are
//! deterministic by seed (candle's `randn` uses its own global RNG). Samples are detached.

use std::fmt;
use std::str::FromStr;

use candle_core::{D, DType, Tensor};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};
use crate::special::{
    beta_entropy, beta_log_density, beta_log_density_f64, digamma, lbeta, one_plus_softplus,
    one_plus_softplus_f64,
};

/// `ln(2π) / 2`.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// Actions mapped to the unit interval are clamped to `[X_EPS, 1 − X_EPS]` before `ln x` and
/// `ln(1 − x)`: a sample that lands exactly on a bound (possible after f32 rounding) would
/// otherwise give an infinite log-prob and a NaN gradient.
pub const BETA_X_EPS: f64 = 1e-6;

/// Which action distribution a policy head parameterises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum DistKind {
    /// Diagonal Gaussian, sampled unbounded and clipped by the environment.
    Normal,
    /// Beta scaled to `[low, high]`.
    Beta,
}

impl DistKind {
    /// Every kind, in a stable order (for error messages and CLI help).
    pub const ALL: [DistKind; 2] = [DistKind::Normal, DistKind::Beta];

    /// The lowercase name used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            DistKind::Normal => "normal",
            DistKind::Beta => "beta",
        }
    }

    /// Width of the policy head's output for an action of dimension `action_dim`.
    ///
    /// * Normal, state-independent std (cleanrl's `actor_logstd` parameter): `A` (the mean).
    /// * Normal, state-dependent std: `2A` (`[mean | log_std]`).
    /// * Beta: `2A` (`[h_α | h_β]`); `state_dependent_std` is ignored.
    pub fn head_dim(self, action_dim: usize, state_dependent_std: bool) -> usize {
        match self {
            DistKind::Normal if !state_dependent_std => action_dim,
            DistKind::Normal | DistKind::Beta => 2 * action_dim,
        }
    }
}

impl fmt::Display for DistKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for DistKind {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self> {
        let wanted = s.trim().to_ascii_lowercase();
        DistKind::ALL
            .into_iter()
            .find(|k| k.name() == wanted)
            .ok_or_else(|| {
                let valid: Vec<&str> = DistKind::ALL.iter().map(|k| k.name()).collect();
                PolicyError::UnknownChoice {
                    what: "action distribution",
                    name: s.to_string(),
                    valid: valid.join(", "),
                }
            })
    }
}

use crate::error::check_same_shape;

fn check_rank2(what: &str, t: &Tensor) -> Result<(usize, usize)> {
    t.dims2()
        .map_err(|_| PolicyError::shape(what, "[M, A] (rank 2)", format!("{:?}", t.dims())))
}

/// Fills an `[M, A]` tensor (dtype and device of `like`) with values drawn on the host.
fn host_tensor(values: Vec<f64>, like: &Tensor) -> Result<Tensor> {
    let t = Tensor::from_vec(values, like.shape(), like.device())?;
    Ok(t.to_dtype(like.dtype())?)
}

fn to_host_f64(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.detach()
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()?)
}

/// Action dimensions up to which [`ActionDist::act`] evaluates on the host: candle sums the
/// first 32 floats of a row one by one from zero, as the host path does; beyond that it
/// sums in SIMD lanes, in another order.
const HOST_MAX_ACTION_DIM: usize = 32;

/// Whether a distribution with parameters like `t` `[M, A]` is evaluated on the host.
fn host_ok(t: &Tensor) -> bool {
    t.device().is_cpu()
        && t.dtype() == DType::F32
        && t.dim(1).is_ok_and(|a| a > 0 && a < HOST_MAX_ACTION_DIM)
}

fn to_host_f32(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.detach().flatten_all()?.to_vec1::<f32>()?)
}

/// `0 + x₀ + x₁ + …` in f32, in order: candle's sum over a short last dimension.
fn sum_f32(xs: impl Iterator<Item = f32>) -> f32 {
    xs.fold(0.0, |acc, x| acc + x)
}

/// Diagonal Gaussian `N(mean, diag(exp(log_std)²))` over `[M, A]`.
///
/// `log_std` may be a state-independent parameter of shape `[A]` (cleanrl's `actor_logstd`,
/// broadcast over the batch; its gradient is summed back to `[A]` by autograd) or a
/// state-dependent `[M, A]` head output. It is stored already broadcast to `[M, A]`.
#[derive(Debug, Clone)]
pub struct DiagNormal {
    mean: Tensor,
    log_std: Tensor,
}

impl DiagNormal {
    /// Builds the distribution; `log_std` must broadcast to `mean`'s shape `[M, A]`.
    pub fn new(mean: Tensor, log_std: &Tensor) -> Result<Self> {
        check_rank2("normal mean", &mean)?;
        let log_std = log_std.broadcast_as(mean.shape()).map_err(|_| {
            PolicyError::shape(
                "normal log_std",
                format!("broadcastable to {:?}", mean.dims()),
                format!("{:?}", log_std.dims()),
            )
        })?;
        Ok(Self { mean, log_std })
    }

    /// The mean, `[M, A]`.
    pub fn mean(&self) -> &Tensor {
        &self.mean
    }

    /// The log standard deviation, broadcast to `[M, A]`.
    pub fn log_std(&self) -> &Tensor {
        &self.log_std
    }

    /// Sum over `A` of the Gaussian log-density at the (unclipped) action `a` `[M, A]` → `[M]`.
    pub fn log_prob(&self, a: &Tensor) -> Result<Tensor> {
        check_same_shape("normal action", &self.mean, a)?;
        let z = ((a - &self.mean)? * self.log_std.neg()?.exp()?)?;
        let lp = ((z.sqr()? * -0.5)? - &self.log_std)?;
        Ok((lp - HALF_LN_2PI)?.sum(D::Minus1)?)
    }

    /// Differential entropy `Σ_A (½ + ½ ln 2π + log σ)` → `[M]`.
    pub fn entropy(&self) -> Result<Tensor> {
        Ok((&self.log_std + (0.5 + HALF_LN_2PI))?.sum(D::Minus1)?)
    }

    /// The deterministic action (evaluation): the mean.
    pub fn mode(&self) -> Result<Tensor> {
        Ok(self.mean.clone())
    }

    /// `KL(self ‖ other) = Σ_A [ln σ_q − ln σ_p + (σ_p² + (μ_p − μ_q)²) / (2σ_q²) − ½]` → `[M]`.
    pub fn kl(&self, other: &DiagNormal) -> Result<Tensor> {
        check_same_shape("normal kl other mean", &self.mean, &other.mean)?;
        let var_ratio = ((&self.log_std - &other.log_std)? * 2.0)?.exp()?;
        let dm = ((&self.mean - &other.mean)? * other.log_std.neg()?.exp()?)?;
        let t = (((var_ratio + dm.sqr()?)? * 0.5)? - 0.5)?;
        Ok(((&other.log_std - &self.log_std)? + t)?.sum(D::Minus1)?)
    }

    /// Draws `mean + std · ε`, `ε ~ N(0, I)` drawn on the host from `rng` → `[M, A]`, detached.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<Tensor> {
        let n = self.mean.elem_count();
        let noise: Vec<f64> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
        let noise = host_tensor(noise, &self.mean)?;
        let std = self.log_std.detach().exp()?;
        Ok((self.mean.detach() + (std * noise)?)?)
    }
}

/// Acting with a Normal on the host: [`DiagNormal::mode`] or [`DiagNormal::sample`], then
/// [`DiagNormal::log_prob`], each written with the tensor path's f32 operations in its order
/// (`x * m + a` is candle's affine op, which `tensor * f64` and `tensor - f64` run). `mean` and
/// `log_std` are `[M, A]` row-major.
fn normal_act_host<R: Rng + ?Sized>(
    mean: &[f32],
    log_std: &[f32],
    a_dim: usize,
    rng: &mut R,
    deterministic: bool,
) -> (Vec<f32>, Vec<f32>) {
    let actions: Vec<f32> = if deterministic {
        mean.to_vec()
    } else {
        // Every draw first, row-major, as `sample` takes them.
        let noise: Vec<f64> = (0..mean.len())
            .map(|_| StandardNormal.sample(rng))
            .collect();
        mean.iter()
            .zip(log_std)
            .zip(&noise)
            .map(|((&mu, &ls), &e)| mu + ls.exp() * e as f32)
            .collect()
    };
    let shift = (-HALF_LN_2PI) as f32;
    let logp = actions
        .chunks(a_dim)
        .zip(mean.chunks(a_dim).zip(log_std.chunks(a_dim)))
        .map(|(a, (mu, ls))| {
            sum_f32((0..a_dim).map(|j| {
                let z = (a[j] - mu[j]) * (-ls[j]).exp();
                ((z * z * -0.5 + 0.0) - ls[j]) * 1.0 + shift
            }))
        })
        .collect();
    (actions, logp)
}

/// Beta(α, β) on the unit interval, affinely mapped to `[low, high]` per action dimension.
///
/// `alpha`, `beta`: `[M, A]`, each > 0 (> 1 when built with [`Beta::from_raw`]);
/// `low`, `high`: `[A]`, `high > low`.
#[derive(Debug, Clone)]
pub struct Beta {
    alpha: Tensor,
    beta: Tensor,
    low: Tensor,
    high: Tensor,
}

impl Beta {
    /// Builds the distribution from concentrations directly (no positivity check: that would
    /// need a host sync; [`Beta::from_raw`] guarantees it by construction).
    pub fn new(alpha: Tensor, beta: Tensor, low: Tensor, high: Tensor) -> Result<Self> {
        let (_, a_dim) = check_rank2("beta alpha", &alpha)?;
        check_same_shape("beta beta", &alpha, &beta)?;
        for (what, t) in [("beta low", &low), ("beta high", &high)] {
            if t.dims() != [a_dim] {
                return Err(PolicyError::shape(
                    what,
                    format!("[{a_dim}]"),
                    format!("{:?}", t.dims()),
                ));
            }
        }
        Ok(Self {
            alpha,
            beta,
            low,
            high,
        })
    }

    /// Builds the distribution from raw head outputs: `α = 1 + softplus(h_α)`,
    /// `β = 1 + softplus(h_β)` (Chou et al. 2017 use softplus + 1 so that α, β ≥ 1).
    pub fn from_raw(h_alpha: &Tensor, h_beta: &Tensor, low: Tensor, high: Tensor) -> Result<Self> {
        let alpha = one_plus_softplus(h_alpha)?;
        let beta = one_plus_softplus(h_beta)?;
        Self::new(alpha, beta, low, high)
    }

    /// α, `[M, A]`.
    pub fn alpha(&self) -> &Tensor {
        &self.alpha
    }

    /// β, `[M, A]`.
    pub fn beta(&self) -> &Tensor {
        &self.beta
    }

    /// Lower bounds, `[A]`.
    pub fn low(&self) -> &Tensor {
        &self.low
    }

    /// Upper bounds, `[A]`.
    pub fn high(&self) -> &Tensor {
        &self.high
    }

    fn scale(&self) -> Result<Tensor> {
        Ok((&self.high - &self.low)?)
    }

    /// `Σ_A ln(high − low)`, a scalar: the log-Jacobian of the map from `[0, 1]`.
    fn log_scale_sum(&self) -> Result<Tensor> {
        Ok(self.scale()?.log()?.sum_all()?)
    }

    /// Maps unit-interval values `[M, A]` to `[low, high]`.
    fn to_range(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_mul(&self.scale()?)?.broadcast_add(&self.low)?)
    }

    /// Sum over `A` of the log-density at `a` `[M, A]` → `[M]`:
    /// with `x = clamp((a − low)/(high − low), 1e-6, 1 − 1e-6)`,
    /// `log p = (α−1) ln x + (β−1) ln(1−x) − ln B(α, β) − ln(high − low)`.
    pub fn log_prob(&self, a: &Tensor) -> Result<Tensor> {
        check_same_shape("beta action", &self.alpha, a)?;
        let x = a
            .broadcast_sub(&self.low)?
            .broadcast_div(&self.scale()?)?
            .clamp(BETA_X_EPS, 1.0 - BETA_X_EPS)?;
        let lp = beta_log_density(&self.alpha, &self.beta, &x)?.sum(D::Minus1)?;
        Ok(lp.broadcast_sub(&self.log_scale_sum()?)?)
    }

    /// Entropy of the scaled distribution → `[M]`:
    /// `Σ_A [ln B(α,β) − (α−1)ψ(α) − (β−1)ψ(β) + (α+β−2)ψ(α+β) + ln(high − low)]`.
    pub fn entropy(&self) -> Result<Tensor> {
        let h = beta_entropy(&self.alpha, &self.beta)?.sum(D::Minus1)?;
        Ok(h.broadcast_add(&self.log_scale_sum()?)?)
    }

    /// The mean `low + (high − low) · α/(α+β)` → `[M, A]`.
    pub fn mean(&self) -> Result<Tensor> {
        let x = (&self.alpha / (&self.alpha + &self.beta)?)?;
        self.to_range(&x)
    }

    /// The mode `low + (high − low) · (α−1)/(α+β−2)` → `[M, A]`, defined for α, β > 1 (always
    /// the case with [`Beta::from_raw`]). Where `α + β − 2 < 1e-6` (the density is nearly
    /// flat, the mode ill-conditioned) the mean is returned instead.
    pub fn mode(&self) -> Result<Tensor> {
        let a = self.alpha.detach();
        let b = self.beta.detach();
        let denom = ((&a + &b)? - 2.0)?;
        let ok = denom.ge(1e-6)?;
        let safe = ok.where_cond(&denom, &denom.ones_like()?)?;
        let mode_x = ((&a - 1.0)? / safe)?;
        let mean_x = (&a / (&a + &b)?)?;
        self.to_range(&ok.where_cond(&mode_x, &mean_x)?)
    }

    /// `KL(self ‖ other)` in closed form → `[M]` (both on the same `[low, high]`, which the
    /// shared affine map leaves invariant; not checked, to avoid a host sync):
    /// `ln B(α₂,β₂) − ln B(α₁,β₁) + (α₁−α₂)ψ(α₁) + (β₁−β₂)ψ(β₁) + (α₂−α₁+β₂−β₁)ψ(α₁+β₁)`.
    pub fn kl(&self, other: &Beta) -> Result<Tensor> {
        check_same_shape("beta kl other alpha", &self.alpha, &other.alpha)?;
        let (a1, b1, a2, b2) = (&self.alpha, &self.beta, &other.alpha, &other.beta);
        let ab1 = (a1 + b1)?;
        let k = (lbeta(a2, b2)? - lbeta(a1, b1)?)?;
        let k = (k + ((a1 - a2)? * digamma(a1)?)?)?;
        let k = (k + ((b1 - b2)? * digamma(b1)?)?)?;
        let k = (k + (((a2 - a1)? + (b2 - b1)?)? * digamma(&ab1)?)?)?;
        Ok(k.sum(D::Minus1)?)
    }

    /// Draws on the host with `rand_distr::Beta` from `rng`, then maps to `[low, high]`
    /// → `[M, A]`, detached.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<Tensor> {
        let a = to_host_f64(&self.alpha)?;
        let b = to_host_f64(&self.beta)?;
        let mut x = Vec::with_capacity(a.len());
        for (&ai, &bi) in a.iter().zip(&b) {
            let d = rand_distr::Beta::new(ai, bi).map_err(|e| {
                PolicyError::non_finite(format!("beta parameters ({ai}, {bi}): {e}"))
            })?;
            x.push(d.sample(rng));
        }
        let x = host_tensor(x, &self.alpha)?;
        self.to_range(&x.detach())
    }
}

/// Acting with a Beta on the host: [`Beta::mode`] or [`Beta::sample`], then
/// [`Beta::log_prob`], each written with the tensor path's f32 operations in its order (the
/// density itself is the fused op's own f64 function). `alpha`, `beta` are `[M, A]`
/// row-major, `low`, `high` `[A]`.
fn beta_act_host<R: Rng + ?Sized>(
    alpha: &[f32],
    beta: &[f32],
    low: &[f32],
    high: &[f32],
    a_dim: usize,
    rng: &mut R,
    deterministic: bool,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let scale: Vec<f32> = high.iter().zip(low).map(|(h, l)| h - l).collect();
    let mut actions = Vec::with_capacity(alpha.len());
    for (k, (&a, &b)) in alpha.iter().zip(beta).enumerate() {
        let x = if deterministic {
            let denom = (a + b) * 1.0 + -2.0;
            if denom >= 1e-6_f64 as f32 {
                (a * 1.0 + -1.0) / denom
            } else {
                a / (a + b)
            }
        } else {
            let (a, b) = (f64::from(a), f64::from(b));
            let d = rand_distr::Beta::new(a, b)
                .map_err(|e| PolicyError::non_finite(format!("beta parameters ({a}, {b}): {e}")))?;
            d.sample(rng) as f32
        };
        let j = k % a_dim;
        actions.push(x * scale[j] + low[j]);
    }
    // candle's clamp is `maximum` then `minimum`, with the bounds rounded to f32.
    let (lo, hi) = (BETA_X_EPS as f32, (1.0 - BETA_X_EPS) as f32);
    let log_scale = sum_f32(scale.iter().map(|s| s.ln()));
    let logp = (0..alpha.len() / a_dim)
        .map(|r| {
            let lp = sum_f32((0..a_dim).map(|j| {
                let k = r * a_dim + j;
                let x = (actions[k] - low[j]) / scale[j];
                let x = if x < lo { lo } else { x };
                let x = if x > hi { hi } else { x };
                let (a, b) = (f64::from(alpha[k]), f64::from(beta[k]));
                beta_log_density_f64(a, b, f64::from(x)) as f32
            }));
            lp - log_scale
        })
        .collect();
    Ok((actions, logp))
}

/// Logit given to choices that are not allowed: `exp` of it underflows to exactly 0.
pub const MASKED_LOGIT: f64 = -1e9;

/// A categorical distribution over `C` choices per sample, `[M, C]` logits (for discrete
/// decisions such as the learned hierarchy's choice of box). An action is the chosen index,
/// stored as an `f32` in an `[M, 1]` tensor like a one-dimensional continuous action, so the
/// PPO core and trajectories treat it the same way. Choices masked with [`MASKED_LOGIT`] get
/// probability 0 (and contribute 0 to entropy and KL).
#[derive(Debug, Clone)]
pub struct Categorical {
    logp: Tensor,
}

impl Categorical {
    /// From raw logits `[M, C]`; `mask` `[M, C]` (1 = allowed), if given, removes choices.
    pub fn new(logits: &Tensor, mask: Option<&Tensor>) -> Result<Self> {
        check_rank2("categorical logits", logits)?;
        let logits = match mask {
            Some(m) => {
                check_same_shape("categorical mask", logits, m)?;
                let m = m.detach();
                ((logits * &m)? + ((1.0 - &m)? * MASKED_LOGIT)?)?
            }
            None => logits.clone(),
        };
        Ok(Self {
            logp: candle_nn::ops::log_softmax(&logits, D::Minus1)?,
        })
    }

    /// Log-probabilities of every choice, `[M, C]`.
    pub fn log_probs(&self) -> &Tensor {
        &self.logp
    }

    fn one_hot(&self, a: &Tensor) -> Result<Tensor> {
        let (m, c) = self.logp.dims2()?;
        if a.dims() != [m, 1] {
            return Err(PolicyError::shape(
                "categorical action",
                format!("[{m}, 1]"),
                format!("{:?}", a.dims()),
            ));
        }
        let idx = Tensor::arange(0u32, c as u32, a.device())?
            .to_dtype(a.dtype())?
            .unsqueeze(0)?;
        Ok(a.detach().broadcast_eq(&idx)?.to_dtype(self.logp.dtype())?)
    }

    /// Log-probability of the chosen index `a` `[M, 1]` → `[M]`.
    pub fn log_prob(&self, a: &Tensor) -> Result<Tensor> {
        Ok((&self.logp * self.one_hot(a)?)?.sum(D::Minus1)?)
    }

    /// `−Σ_c p_c ln p_c` → `[M]`.
    pub fn entropy(&self) -> Result<Tensor> {
        let p = self.logp.exp()?;
        // Masked choices have p = 0 exactly; 0·ln p must not become NaN, so ln p is clamped.
        Ok((p * self.logp.clamp(-1e4, 0.0)?)?.sum(D::Minus1)?.neg()?)
    }

    /// The most likely choice → `[M, 1]`.
    pub fn mode(&self) -> Result<Tensor> {
        Ok(self
            .logp
            .argmax_keepdim(D::Minus1)?
            .to_dtype(self.logp.dtype())?)
    }

    /// `KL(self ‖ other) = Σ_c p_c (ln p_c − ln q_c)` → `[M]`.
    pub fn kl(&self, other: &Categorical) -> Result<Tensor> {
        check_same_shape("categorical kl other", &self.logp, &other.logp)?;
        let p = self.logp.exp()?;
        let d = (self.logp.clamp(-1e4, 0.0)? - other.logp.clamp(-1e4, 0.0)?)?;
        Ok((p * d)?.sum(D::Minus1)?)
    }

    /// Draws an index per row on the host from `rng` → `[M, 1]`, detached.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<Tensor> {
        let (m, c) = self.logp.dims2()?;
        let p = to_host_f64(&self.logp.exp()?)?;
        let mut out = Vec::with_capacity(m);
        for row in p.chunks(c) {
            let u: f64 = rng.random_range(0.0..1.0);
            let mut acc = 0.0;
            let mut pick = row.iter().rposition(|&x| x > 0.0).unwrap_or(0);
            for (k, &x) in row.iter().enumerate() {
                acc += x;
                if u < acc {
                    pick = k;
                    break;
                }
            }
            out.push(pick as f64);
        }
        Ok(Tensor::from_vec(out, (m, 1), self.logp.device())?.to_dtype(self.logp.dtype())?)
    }
}

/// Checks a policy head's width for `kind` and returns the action dim.
fn check_head(
    kind: DistKind,
    head: &Tensor,
    log_std: Option<&Tensor>,
    low: &Tensor,
) -> Result<usize> {
    let (_, width) = check_rank2("policy head", head)?;
    let a_dim = low.dim(0)?;
    let want = kind.head_dim(a_dim, log_std.is_none());
    if width != want {
        return Err(PolicyError::shape(
            format!("{kind} policy head"),
            format!("[M, {want}] for action dim {a_dim}"),
            format!("{:?}", head.dims()),
        ));
    }
    Ok(a_dim)
}

/// A policy's action distribution, any family, with the same method set.
#[derive(Debug, Clone)]
pub enum ActionDist {
    Normal(DiagNormal),
    Beta(Beta),
    Categorical(Categorical),
}

impl ActionDist {
    /// Builds a distribution from a policy head's raw output.
    ///
    /// Head layouts (`A` = action dim, `M` = batch):
    /// * `Normal` with `log_std = Some(p)`: `head` is the mean `[M, A]`, `p` is `[A]` or `[M, A]`.
    /// * `Normal` with `log_std = None`: `head` is `[M, 2A]` = `[mean | log_std]`.
    /// * `Beta`: `head` is `[M, 2A]` = `[h_α | h_β]`; `log_std` must be `None`.
    ///
    /// `low`, `high` `[A]` are the action bounds; the Normal ignores them (the env clips).
    pub fn from_head(
        kind: DistKind,
        head: &Tensor,
        log_std: Option<&Tensor>,
        low: &Tensor,
        high: &Tensor,
    ) -> Result<Self> {
        let a_dim = check_head(kind, head, log_std, low)?;
        match (kind, log_std) {
            (DistKind::Normal, Some(ls)) => Ok(Self::Normal(DiagNormal::new(head.clone(), ls)?)),
            (DistKind::Normal, None) => {
                let mean = head.narrow(1, 0, a_dim)?;
                let ls = head.narrow(1, a_dim, a_dim)?;
                Ok(Self::Normal(DiagNormal::new(mean, &ls)?))
            }
            (DistKind::Beta, None) => {
                let ha = head.narrow(1, 0, a_dim)?;
                let hb = head.narrow(1, a_dim, a_dim)?;
                Ok(Self::Beta(Beta::from_raw(
                    &ha,
                    &hb,
                    low.clone(),
                    high.clone(),
                )?))
            }
            (DistKind::Beta, Some(_)) => Err(PolicyError::FamilyMismatch {
                op: "a log_std parameter",
                left: "beta".into(),
                right: "normal".into(),
            }),
        }
    }

    /// [`ActionDist::from_head`] then [`ActionDist::act`] in one, for acting. On the host
    /// (as `act`), the head's values are read once and the distribution's parameters computed
    /// from them there, with the same bits as `from_head`'s ops (`1 + softplus` is the fused
    /// op's own f64 function); this skips the head's split, copies and the softplus ops too.
    pub fn act_from_head<R: Rng + ?Sized>(
        kind: DistKind,
        head: &Tensor,
        log_std: Option<&Tensor>,
        low: &Tensor,
        high: &Tensor,
        rng: &mut R,
        deterministic: bool,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let a_dim = check_head(kind, head, log_std, low)?;
        let f32s = [low, high]
            .into_iter()
            .chain(log_std)
            .all(|t| t.dtype() == DType::F32);
        // `host_ok` bounds the head's width, so the action dim too (it is A or 2A wide).
        if !host_ok(head) || !f32s {
            return Self::from_head(kind, head, log_std, low, high)?
                .act_tensors(rng, deterministic);
        }
        let h = to_host_f32(head)?;
        // The head's two halves, `[M, A]` each, row-major.
        let halves = || -> (Vec<f32>, Vec<f32>) {
            let (mut first, mut second) = (
                Vec::with_capacity(h.len() / 2),
                Vec::with_capacity(h.len() / 2),
            );
            for row in h.chunks(2 * a_dim) {
                first.extend_from_slice(&row[..a_dim]);
                second.extend_from_slice(&row[a_dim..]);
            }
            (first, second)
        };
        match (kind, log_std) {
            (DistKind::Normal, Some(ls)) if ls.dims() == [a_dim] || ls.dims() == head.dims() => {
                let ls = to_host_f32(ls)?;
                // A parameter `[A]` is broadcast over the rows, as `DiagNormal::new` does.
                let ls = if ls.len() == h.len() {
                    ls
                } else {
                    ls.repeat(h.len() / a_dim)
                };
                Ok(normal_act_host(&h, &ls, a_dim, rng, deterministic))
            }
            // Any other log-std: `DiagNormal::new` says what is wrong with it.
            (DistKind::Normal, Some(_)) => {
                Self::from_head(kind, head, log_std, low, high)?.act_tensors(rng, deterministic)
            }
            (DistKind::Normal, None) => {
                let (mean, ls) = halves();
                Ok(normal_act_host(&mean, &ls, a_dim, rng, deterministic))
            }
            (DistKind::Beta, None) => {
                let (ha, hb) = halves();
                let conc = |v: Vec<f32>| -> Vec<f32> {
                    v.into_iter()
                        .map(|x| one_plus_softplus_f64(f64::from(x)) as f32)
                        .collect()
                };
                let (low, high) = (to_host_f32(low)?, to_host_f32(high)?);
                beta_act_host(&conc(ha), &conc(hb), &low, &high, a_dim, rng, deterministic)
            }
            (DistKind::Beta, Some(_)) => Err(PolicyError::FamilyMismatch {
                op: "a log_std parameter",
                left: "beta".into(),
                right: "normal".into(),
            }),
        }
    }

    /// Which continuous family this is (`None` for a categorical).
    pub fn kind(&self) -> Option<DistKind> {
        match self {
            Self::Normal(_) => Some(DistKind::Normal),
            Self::Beta(_) => Some(DistKind::Beta),
            Self::Categorical(_) => None,
        }
    }

    fn family(&self) -> &'static str {
        match self {
            Self::Normal(_) => "normal",
            Self::Beta(_) => "beta",
            Self::Categorical(_) => "categorical",
        }
    }

    /// Per-sample log-prob summed over `A` → `[M]`.
    pub fn log_prob(&self, a: &Tensor) -> Result<Tensor> {
        match self {
            Self::Normal(d) => d.log_prob(a),
            Self::Beta(d) => d.log_prob(a),
            Self::Categorical(d) => d.log_prob(a),
        }
    }

    /// Per-sample entropy summed over `A` → `[M]`.
    pub fn entropy(&self) -> Result<Tensor> {
        match self {
            Self::Normal(d) => d.entropy(),
            Self::Beta(d) => d.entropy(),
            Self::Categorical(d) => d.entropy(),
        }
    }

    /// Deterministic action for evaluation → `[M, A]`.
    pub fn mode(&self) -> Result<Tensor> {
        match self {
            Self::Normal(d) => d.mode(),
            Self::Beta(d) => d.mode(),
            Self::Categorical(d) => d.mode(),
        }
    }

    /// The distribution mean → `[M, A]` (a categorical's most likely choice).
    pub fn mean(&self) -> Result<Tensor> {
        match self {
            Self::Normal(d) => Ok(d.mean().clone()),
            Self::Beta(d) => d.mean(),
            Self::Categorical(d) => d.mode(),
        }
    }

    /// `KL(self ‖ other)` → `[M]`; both must be the same family.
    pub fn kl(&self, other: &ActionDist) -> Result<Tensor> {
        match (self, other) {
            (Self::Normal(p), Self::Normal(q)) => p.kl(q),
            (Self::Beta(p), Self::Beta(q)) => p.kl(q),
            (Self::Categorical(p), Self::Categorical(q)) => p.kl(q),
            _ => Err(PolicyError::FamilyMismatch {
                op: "KL",
                left: self.family().to_string(),
                right: other.family().to_string(),
            }),
        }
    }

    /// A seeded host-side sample → `[M, A]`, detached.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<Tensor> {
        match self {
            Self::Normal(d) => d.sample(rng),
            Self::Beta(d) => d.sample(rng),
            Self::Categorical(d) => d.sample(rng),
        }
    }

    /// Acting (rollouts, `Act`): the mode when `deterministic`, else a sample drawn from `rng`,
    /// with its log-prob → actions `[M·A]`, log-probs `[M]`.
    ///
    /// A Normal or a Beta over f32 on the CPU (action dim below 32) is evaluated on the host,
    /// in a few scalar loops over the parameters instead of some twenty candle ops on a handful
    /// of numbers: the same f32 operations in the same order and the same draws from `rng` as
    /// [`ActionDist::act_tensors`], so the same bits (tested). Anything else runs the tensors.
    pub fn act<R: Rng + ?Sized>(
        &self,
        rng: &mut R,
        deterministic: bool,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        match self {
            Self::Normal(d) if host_ok(&d.mean) => {
                let (mean, log_std) = (to_host_f32(&d.mean)?, to_host_f32(&d.log_std)?);
                let a_dim = d.mean.dim(1)?;
                Ok(normal_act_host(&mean, &log_std, a_dim, rng, deterministic))
            }
            Self::Beta(d) if host_ok(&d.alpha) => {
                let (alpha, beta) = (to_host_f32(&d.alpha)?, to_host_f32(&d.beta)?);
                let (low, high) = (to_host_f32(&d.low)?, to_host_f32(&d.high)?);
                let a_dim = d.alpha.dim(1)?;
                beta_act_host(&alpha, &beta, &low, &high, a_dim, rng, deterministic)
            }
            _ => self.act_tensors(rng, deterministic),
        }
    }

    /// [`ActionDist::act`] with tensor ops: [`ActionDist::mode`] or [`ActionDist::sample`],
    /// then [`ActionDist::log_prob`].
    pub fn act_tensors<R: Rng + ?Sized>(
        &self,
        rng: &mut R,
        deterministic: bool,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let a = if deterministic {
            self.mode()?
        } else {
            self.sample(rng)?
        };
        let logp = self.log_prob(&a)?;
        let host = |t: Tensor| -> Result<Vec<f32>> {
            Ok(t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?)
        };
        Ok((host(a)?, host(logp)?))
    }
}

#[cfg(test)]
mod tests;
