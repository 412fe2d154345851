//! Advantage estimation on the host.
//!
//! Rollout buffers are small (`T × E` floats) and the recursions are sequential in time, so
//! these run on plain `f32` slices (accumulating in f64) rather than as tensor ops. Layout is
//! **time-major**: element `(t, e)` of a `[T, E]` buffer is at index `t * E + e`.
//!
//! * [`gae`]: Generalized Advantage Estimation (Schulman et al. 2016, "High-dimensional
//!   continuous control using generalized advantage estimation", eq. 16), with cleanrl's
//!   separation of *termination* (no bootstrap) from *truncation* (bootstrap from the real
//!   final observation) — see Pardo et al. 2018, "Time limits in reinforcement learning".
//! * [`normalize`]: per-minibatch advantage normalisation (cleanrl `norm_adv`).
//! * [`group_relative`], [`step_relative`], [`fuse`], [`tgrpo`]: critic-free group-relative
//!   advantages — GRPO (Shao et al. 2024, "DeepSeekMath", outcome supervision) and TGRPO's
//!   step-level + trajectory-level fusion.
//! * [`RunningMeanStd`]: running statistics for value-target normalisation (OpenAI baselines'
//!   `RunningMeanStd`, as used by MAPPO's value normaliser, Yu et al. 2022).

use serde::{Deserialize, Serialize};

use crate::error::{LearnerError, Result};

/// Threshold below which a group's standard deviation counts as zero (all members equal):
/// the group-relative advantage is then 0 rather than a division by ~0 that would amplify
/// rounding noise into huge advantages.
pub const ZERO_STD: f64 = 1e-6;

fn check_len(what: &str, got: usize, want: usize) -> Result<()> {
    if got != want {
        return Err(LearnerError::shape(
            what,
            format!("length {want}"),
            format!("length {got}"),
        ));
    }
    Ok(())
}

/// Generalized Advantage Estimation over a time-major `[T, E]` rollout.
///
/// For each env `e`, backwards in `t`:
/// * `δ_t = r_t + γ · V(s_{t+1}) · (1 − term_t) − V(s_t)`
/// * `A_t = δ_t + γλ · (1 − done_t) · A_{t+1}`, with `done_t = term_t ∨ trunc_t` and
///   `A_T = 0` (the rollout's end is bootstrapped through `next_values` of the last step).
///
/// `next_values[t]` is `V(s_{t+1})`; for a truncated step `s_{t+1}` must be the real final
/// observation *before* the auto-reset, so truncation bootstraps while termination does not
/// (cleanrl `ppo_continuous_action.py` computes `nextvalues`/`nextnonterminal` the same way,
/// except that it cannot tell truncation apart and treats it as termination).
///
/// Returns `(advantages, returns)`, both `[T, E]` time-major, with `returns = A + V` (the
/// TD(λ) targets for the critic).
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    terminated: &[bool],
    truncated: &[bool],
    gamma: f32,
    gae_lambda: f32,
    t_len: usize,
    n_envs: usize,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let n = t_len * n_envs;
    check_len("gae rewards", rewards.len(), n)?;
    check_len("gae values", values.len(), n)?;
    check_len("gae next_values", next_values.len(), n)?;
    check_len("gae terminated", terminated.len(), n)?;
    check_len("gae truncated", truncated.len(), n)?;
    let (gamma, gl) = (f64::from(gamma), f64::from(gamma) * f64::from(gae_lambda));
    let mut adv = vec![0f32; n];
    let mut ret = vec![0f32; n];
    for e in 0..n_envs {
        let mut next_adv = 0f64;
        for t in (0..t_len).rev() {
            let i = t * n_envs + e;
            let not_term = if terminated[i] { 0.0 } else { 1.0 };
            let not_done = if terminated[i] || truncated[i] {
                0.0
            } else {
                1.0
            };
            let delta = f64::from(rewards[i]) + gamma * f64::from(next_values[i]) * not_term
                - f64::from(values[i]);
            next_adv = delta + gl * not_done * next_adv;
            adv[i] = next_adv as f32;
            ret[i] = (next_adv + f64::from(values[i])) as f32;
        }
    }
    Ok((adv, ret))
}

/// Normalises `x` in place to mean 0 and (sample) std 1: `(x − mean) / (std + 1e-8)`.
///
/// Uses the unbiased (n − 1) std, as cleanrl does with `torch.Tensor.std()` for its per-minibatch
/// `norm_adv`. A slice shorter than 2 has no spread and is left unchanged.
pub fn normalize(x: &mut [f32]) {
    if x.len() < 2 {
        return;
    }
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let var = x
        .iter()
        .map(|&v| (f64::from(v) - mean).powi(2))
        .sum::<f64>()
        / (n - 1.0);
    let denom = var.sqrt() + 1e-8;
    for v in x.iter_mut() {
        *v = ((f64::from(*v) - mean) / denom) as f32;
    }
}

/// Mean and population std of an iterator of values.
fn mean_pop_std(vals: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = vals.clone().count() as f64;
    let mean = vals.clone().sum::<f64>() / n;
    let var = vals.map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// GRPO outcome advantage: `(R_i − mean(R)) / std(R)` over one group of `G` episodes that
/// share a start state (Shao et al. 2024), with the *population* std. If the std is below
/// [`ZERO_STD`] (including `G ≤ 1`) every advantage is 0: a group whose members all scored
/// the same carries no relative signal.
pub fn group_relative(returns: &[f32]) -> Vec<f32> {
    if returns.is_empty() {
        return Vec::new();
    }
    let (mean, std) = mean_pop_std(returns.iter().map(|&v| f64::from(v)));
    if std < ZERO_STD {
        return vec![0.0; returns.len()];
    }
    returns
        .iter()
        .map(|&r| ((f64::from(r) - mean) / std) as f32)
        .collect()
}

/// GRPO with a per-step group baseline: `G_{i,t} = Σ_{j≥t} γ^{j−t} r_{i,j}` is compared with
/// the same step of the group's other episodes still running at `t`,
/// `A_{i,t} = (G_{i,t} − mean_j G_{j,t}) / std_j G_{j,t}` (population std; 0 where fewer than
/// two episodes run or the std is below [`ZERO_STD`]). Still critic-less: the group is the
/// baseline, but an action is no longer credited with rewards that came before it.
pub fn group_to_go(rewards: &[Vec<f32>], gamma: f32) -> Vec<Vec<f32>> {
    let to_go: Vec<Vec<f64>> = rewards
        .iter()
        .map(|ep| discounted_to_go(ep, f64::from(gamma), f64::from))
        .collect();
    per_step_z(&to_go)
}

/// `Σ_{j≥t} γ^{j−t} f(r_j)` for every step `t` of one episode.
fn discounted_to_go(ep: &[f32], gamma: f64, f: impl Fn(f32) -> f64) -> Vec<f64> {
    let mut acc = 0.0;
    let mut out = vec![0.0; ep.len()];
    for (t, &r) in ep.iter().enumerate().rev() {
        acc = f(r) + gamma * acc;
        out[t] = acc;
    }
    out
}

/// For every step `t`, the z-score (population std) of each episode's value at `t` across the
/// episodes still running at `t`; 0 where fewer than two run or the std is below [`ZERO_STD`].
fn per_step_z(values: &[Vec<f64>]) -> Vec<Vec<f32>> {
    let mut out: Vec<Vec<f32>> = values.iter().map(|ep| vec![0.0; ep.len()]).collect();
    let max_len = values.iter().map(Vec::len).max().unwrap_or(0);
    for t in 0..max_len {
        let alive = values.iter().filter_map(|ep| ep.get(t).copied());
        if alive.clone().count() < 2 {
            continue;
        }
        let (mean, std) = mean_pop_std(alive);
        if std < ZERO_STD {
            continue;
        }
        for (ep, o) in values.iter().zip(out.iter_mut()) {
            if let Some(&x) = ep.get(t) {
                o[t] = ((x - mean) / std) as f32;
            }
        }
    }
    out
}

/// TGRPO step-level advantage `S_{i,t}`: for `G` episodes of possibly different lengths,
/// normalise `r_{i,t}` across the episodes still alive at step `t` (population std, same
/// zero-variance guard as [`group_relative`]; a step where only one episode is alive gets 0).
pub fn step_relative(rewards: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let values: Vec<Vec<f64>> = rewards
        .iter()
        .map(|ep| ep.iter().map(|&r| f64::from(r)).collect())
        .collect();
    per_step_z(&values)
}

/// TGRPO's fused advantage `A_{i,t} = α₁ · S_{i,t} + α₂ · T_i`.
#[inline]
pub fn fuse(step: f32, traj: f32, alpha1: f32, alpha2: f32) -> f32 {
    alpha1 * step + alpha2 * traj
}

/// TGRPO's step-level term with credit over time, `S_{i,t}`, computed the way
/// process-supervised GRPO scores steps (Shao et al. 2024, §4.1.3): every step reward of the
/// group is normalised with the mean and (population) std of *all* the group's step rewards,
/// `r̃_{i,j} = (r_{i,j} − mean) / std`, and a step's score is the discounted reward-to-go of
/// the normalised rewards, `Σ_{j ≥ t} γ^{j−t} r̃_{i,j}`. The to-go values are finally divided
/// by their pooled std, so `S` has unit scale like `T_i` whatever the episode length and α₁,
/// α₂ keep their meaning. A constant-reward group gives all zeros.
///
/// Unlike [`step_relative`] (the z-score of the reward of step `t` across episodes, which is
/// noise once the episodes' states have drifted apart, and credits an action only with the
/// reward of its own step), an action here is credited with everything that followed it.
pub fn step_to_go(rewards: &[Vec<f32>], gamma: f32) -> Vec<Vec<f32>> {
    let all = rewards.iter().flatten().map(|&r| f64::from(r));
    if all.clone().count() == 0 {
        return rewards.iter().map(|e| vec![0.0; e.len()]).collect();
    }
    let (mean, std) = mean_pop_std(all);
    if std < ZERO_STD {
        return rewards.iter().map(|e| vec![0.0; e.len()]).collect();
    }
    let to_go: Vec<Vec<f64>> = rewards
        .iter()
        .map(|ep| discounted_to_go(ep, f64::from(gamma), |r| (f64::from(r) - mean) / std))
        .collect();
    let (_, scale) = mean_pop_std(to_go.iter().flatten().copied());
    let scale = if scale < ZERO_STD { 1.0 } else { scale };
    to_go
        .into_iter()
        .map(|ep| ep.into_iter().map(|x| (x / scale) as f32).collect())
        .collect()
}

/// Which step-level term TGRPO fuses with its trajectory-level one.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TgrpoStep {
    /// [`step_to_go`]: normalised step rewards summed to go (what runs saved before the choice
    /// existed used, hence the serde default; new configs default to `Group`).
    #[default]
    ToGo,
    /// [`group_to_go`]: each step's return-to-go z-scored against the same step of the group.
    Group,
}

/// TGRPO advantages for one group (seed 002): `A_{i,t} = α₁·S_{i,t} + α₂·T_i`, the step-level
/// [`step_to_go`] (or [`group_to_go`], `step`) fused with the trajectory-level
/// [`group_relative`] of each episode's undiscounted return `Σ_t r_{i,t}`. Output has the same
/// ragged shape as `rewards`.
pub fn tgrpo(
    rewards: &[Vec<f32>],
    alpha1: f32,
    alpha2: f32,
    gamma: f32,
    step: TgrpoStep,
) -> Vec<Vec<f32>> {
    let returns: Vec<f32> = rewards
        .iter()
        .map(|ep| ep.iter().map(|&r| f64::from(r)).sum::<f64>() as f32)
        .collect();
    let traj = group_relative(&returns);
    let s = match step {
        TgrpoStep::ToGo => step_to_go(rewards, gamma),
        TgrpoStep::Group => group_to_go(rewards, gamma),
    };
    s.into_iter()
        .zip(traj)
        .map(|(steps, ti)| {
            steps
                .into_iter()
                .map(|s| fuse(s, ti, alpha1, alpha2))
                .collect()
        })
        .collect()
}

/// Generalized advantage estimation over the *options* of a semi-MDP: a high-level decision
/// at step `d_k` holds until the next decision `d_{k+1}` (Sutton, Precup & Singh 1999).
///
/// For one env (one robot column): `rewards[t]` and `done[t]` (terminated or truncated at
/// step `t`) over the chunk's `T` steps, the decision steps `decisions` (increasing), the
/// value `values[k]` at each decision and `last_value` at the chunk's end. Option `k` earns
/// `G_k = Σ_{t=d_k}^{e_k−1} γ^{t−d_k} r_t` up to `e_k`, the next decision, the step after an
/// episode end, or `T`; then
/// `δ_k = G_k + γ^{τ_k} V_{next} (1 − done) − V_k` with `τ_k = e_k − d_k`, where `V_next` is
/// `values[k+1]` (or `last_value` for the last option) and `done` says the option ended with
/// its episode (truncation too: the high level's episodes are treated as ending there), and
/// `A_k = δ_k + (γλ)^{τ_k} (1 − done) A_{k+1}`. Returns `(advantages, returns)` per decision.
/// Rewards before the first decision belong to an option of the previous chunk and are not
/// counted.
pub fn semi_mdp_gae(
    rewards: &[f32],
    done: &[bool],
    decisions: &[usize],
    values: &[f32],
    last_value: f32,
    gamma: f32,
    gae_lambda: f32,
) -> Result<(Vec<f32>, Vec<f32>)> {
    check_len("semi-MDP dones", done.len(), rewards.len())?;
    check_len("semi-MDP values", values.len(), decisions.len())?;
    let t_len = rewards.len();
    if decisions.windows(2).any(|w| w[0] >= w[1]) || decisions.last().is_some_and(|&d| d >= t_len) {
        return Err(LearnerError::config(
            "semi-MDP decisions must increase and lie within the chunk",
        ));
    }
    let (g, gl) = (f64::from(gamma), f64::from(gamma) * f64::from(gae_lambda));
    let k = decisions.len();
    let mut adv = vec![0f32; k];
    let mut ret = vec![0f32; k];
    let mut next_adv = 0f64;
    for j in (0..k).rev() {
        let start = decisions[j];
        let limit = if j + 1 < k { decisions[j + 1] } else { t_len };
        let (mut acc, mut disc, mut ended) = (0f64, 1f64, false);
        let mut tau = 0usize;
        for t in start..limit {
            acc += disc * f64::from(rewards[t]);
            disc *= g;
            tau += 1;
            if done[t] {
                ended = true;
                break;
            }
        }
        let next_v = if j + 1 < k {
            f64::from(values[j + 1])
        } else {
            f64::from(last_value)
        };
        // A decision right after an episode end starts the next episode: not chained either.
        let chained = !ended;
        let delta = acc + if chained { disc * next_v } else { 0.0 } - f64::from(values[j]);
        let a = delta
            + if chained {
                gl.powi(tau as i32) * next_adv
            } else {
                0.0
            };
        adv[j] = a as f32;
        ret[j] = (a + f64::from(values[j])) as f32;
        next_adv = a;
    }
    Ok((adv, ret))
}

/// Running per-feature mean and variance, merged batch by batch with the parallel
/// (Chan et al.) update, counts and moments in f64 — OpenAI baselines' `RunningMeanStd`, the
/// statistics behind MAPPO's value normalisation (returns are normalised for the critic loss
/// and predictions de-normalised for GAE).
///
/// Starts, as in baselines, from mean 0, variance 1 and a pseudo-count of `1e-4` so that the
/// first `normalize` before any update is the identity and the prior washes out immediately.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    mean: Vec<f64>,
    var: Vec<f64>,
    count: f64,
}

/// Added to the variance before the square root in [`RunningMeanStd::normalize`].
pub const RMS_EPS: f64 = 1e-8;

impl RunningMeanStd {
    /// Fresh statistics for `dim` features.
    pub fn new(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
        }
    }

    /// Number of features.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Per-feature running mean.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// Per-feature running (population) variance.
    pub fn var(&self) -> &[f64] {
        &self.var
    }

    /// Samples seen (plus the 1e-4 prior).
    pub fn count(&self) -> f64 {
        self.count
    }

    fn rows(&self, what: &str, len: usize) -> Result<usize> {
        let d = self.dim();
        if d == 0 || !len.is_multiple_of(d) {
            return Err(LearnerError::shape(
                what,
                format!("a multiple of dim {d}"),
                format!("length {len}"),
            ));
        }
        Ok(len / d)
    }

    /// Merges a batch `x` of shape `[n, dim]` (row-major, flattened). An empty batch is a no-op.
    pub fn update(&mut self, x: &[f32]) -> Result<()> {
        let n = self.rows("running mean/std batch", x.len())?;
        if n == 0 {
            return Ok(());
        }
        let d = self.dim();
        let nf = n as f64;
        let tot = self.count + nf;
        let (mut mean, mut var) = (self.mean.clone(), self.var.clone());
        for k in 0..d {
            let col = x.iter().skip(k).step_by(d).map(|&v| f64::from(v));
            let b_mean = col.clone().sum::<f64>() / nf;
            let b_var = col.map(|v| (v - b_mean).powi(2)).sum::<f64>() / nf;
            let delta = b_mean - mean[k];
            let m2 = var[k] * self.count + b_var * nf + delta * delta * self.count * nf / tot;
            mean[k] += delta * nf / tot;
            var[k] = m2 / tot;
        }
        // A batch that would make the statistics non-finite (overflowing values) is left out
        // rather than poisoning every later normalisation.
        if mean.iter().chain(&var).any(|v| !v.is_finite()) {
            tracing::warn!("running statistics: a batch overflowed and was left out");
            return Ok(());
        }
        self.mean = mean;
        self.var = var;
        self.count = tot;
        Ok(())
    }

    /// In place: `x ← (x − mean) / sqrt(var + 1e-8)`, `x` is `[n, dim]` flattened.
    pub fn normalize(&self, x: &mut [f32]) -> Result<()> {
        self.rows("running mean/std normalize", x.len())?;
        let d = self.dim();
        for (i, v) in x.iter_mut().enumerate() {
            let k = i % d;
            *v = ((f64::from(*v) - self.mean[k]) / (self.var[k] + RMS_EPS).sqrt()) as f32;
        }
        Ok(())
    }

    /// In place, the inverse of [`normalize`](Self::normalize): `x ← x · sqrt(var + 1e-8) + mean`.
    pub fn denormalize(&self, x: &mut [f32]) -> Result<()> {
        self.rows("running mean/std denormalize", x.len())?;
        let d = self.dim();
        for (i, v) in x.iter_mut().enumerate() {
            let k = i % d;
            *v = (f64::from(*v) * (self.var[k] + RMS_EPS).sqrt() + self.mean[k]) as f32;
        }
        Ok(())
    }

    /// Serialises to f32s for a safetensors checkpoint: the f64 values `[count, mean.., var..]`
    /// each as a `(hi, lo)` pair with `hi = x as f32`, `lo = (x − hi) as f32`, so about 48
    /// significant bits survive (counts are exact below 2⁴⁸). Length `2 + 4·dim`.
    pub fn to_vec(&self) -> Vec<f32> {
        std::iter::once(self.count)
            .chain(self.mean.iter().copied())
            .chain(self.var.iter().copied())
            .flat_map(|x| {
                let hi = x as f32;
                [hi, (x - f64::from(hi)) as f32]
            })
            .collect()
    }

    /// Inverse of [`to_vec`](Self::to_vec).
    pub fn from_vec(v: &[f32]) -> Result<Self> {
        if v.len() < 2 || !(v.len() - 2).is_multiple_of(4) {
            return Err(LearnerError::shape(
                "running mean/std state",
                "length 2 + 4·dim",
                format!("length {}", v.len()),
            ));
        }
        let vals: Vec<f64> = v
            .chunks_exact(2)
            .map(|p| f64::from(p[0]) + f64::from(p[1]))
            .collect();
        let d = (vals.len() - 1) / 2;
        let out = Self {
            count: vals[0],
            mean: vals[1..1 + d].to_vec(),
            var: vals[1 + d..].to_vec(),
        };
        if !vals.iter().all(|x| x.is_finite()) || out.count <= 0.0 {
            return Err(LearnerError::non_finite("running mean/std state"));
        }
        Ok(out)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn close(got: &[f32], want: &[f64], tol: f64) {
        assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (f64::from(*g) - w).abs() <= tol,
                "index {i}: got {g}, want {w}"
            );
        }
    }

    /// T = 4, E = 2, γ = 0.9, λ = 0.8 (γλ = 0.72). Env 0 is truncated at t = 2 (bootstraps from
    /// V(final obs) = 0.9, but the A recursion is cut); env 1 terminates at t = 1 (no bootstrap:
    /// its next value 0.7 must be ignored).
    ///
    /// env 0 (v = .5 .4 .3 .2, next_v = .4 .3 .9 .6, r = 1 0 2 1):
    ///   δ3 = 1 + .9·.6 − .2 = 1.34              A3 = 1.34
    ///   δ2 = 2 + .9·.9 − .3 = 2.51 (trunc)      A2 = 2.51
    ///   δ1 = 0 + .9·.3 − .4 = −0.13             A1 = −0.13 + .72·2.51 = 1.6772
    ///   δ0 = 1 + .9·.4 − .5 = 0.86              A0 = 0.86 + .72·1.6772 = 2.067584
    /// env 1 (v = 1 .8 .6 .5, next_v = .8 .7 .5 .1, r = 0 1 0 3):
    ///   δ3 = 3 + .9·.1 − .5 = 2.59              A3 = 2.59
    ///   δ2 = 0 + .9·.5 − .6 = −0.15             A2 = −0.15 + .72·2.59 = 1.7148
    ///   δ1 = 1 + 0 − .8 = 0.2 (term)            A1 = 0.2
    ///   δ0 = 0 + .9·.8 − 1 = −0.28              A0 = −0.28 + .72·0.2 = −0.136
    /// returns = A + V.
    #[test]
    fn gae_hand_computed_with_termination_and_truncation() {
        let rewards = [1.0, 0.0, 0.0, 1.0, 2.0, 0.0, 1.0, 3.0];
        let values = [0.5, 1.0, 0.4, 0.8, 0.3, 0.6, 0.2, 0.5];
        let next_values = [0.4, 0.8, 0.3, 0.7, 0.9, 0.5, 0.6, 0.1];
        let term = [false, false, false, true, false, false, false, false];
        let trunc = [false, false, false, false, true, false, false, false];
        let (adv, ret) = gae(
            &rewards,
            &values,
            &next_values,
            &term,
            &trunc,
            0.9,
            0.8,
            4,
            2,
        )
        .unwrap();
        close(
            &adv,
            &[2.067584, -0.136, 1.6772, 0.2, 2.51, 1.7148, 1.34, 2.59],
            1e-6,
        );
        close(
            &ret,
            &[2.567584, 0.864, 2.0772, 1.0, 2.81, 2.3148, 1.54, 3.09],
            1e-6,
        );
        assert!(
            gae(
                &rewards,
                &values,
                &next_values,
                &term,
                &trunc[..7],
                0.9,
                0.8,
                4,
                2
            )
            .is_err()
        );
    }

    #[test]
    fn normalize_matches_cleanrl() {
        // python3 -c "import numpy as np; x = np.array([1, 2, 3, 4.]);
        //   print((x - x.mean()) / (x.std(ddof=1) + 1e-8))"
        let mut x = [1.0, 2.0, 3.0, 4.0];
        normalize(&mut x);
        close(
            &x,
            &[
                -1.1618949948622252,
                -0.38729833162074173,
                0.38729833162074173,
                1.1618949948622252,
            ],
            1e-6,
        );
        let mut one = [5.0];
        normalize(&mut one);
        assert_eq!(one, [5.0]);
    }

    #[test]
    fn grpo_to_go_by_hand() {
        // γ = 1: returns-to-go [3, 2] and [1, 0] and [2]; at t = 0 the group is {3, 1, 2}
        // (mean 2, population std sqrt(2/3)); at t = 1 it is {2, 0} (mean 1, std 1); the third
        // episode has ended.
        let a = group_to_go(&[vec![1.0, 2.0], vec![1.0, 0.0], vec![2.0]], 1.0);
        let s = (2.0f64 / 3.0).sqrt();
        assert!((f64::from(a[0][0]) - 1.0 / s).abs() < 1e-6, "{a:?}");
        assert!((f64::from(a[1][0]) + 1.0 / s).abs() < 1e-6, "{a:?}");
        assert!(a[2][0].abs() < 1e-6, "{a:?}");
        assert_eq!((a[0][1], a[1][1]), (1.0, -1.0));
        // γ = 0.5 discounts: to-go of [0, 2] is [1, 2]; of [0, 0] is [0, 0].
        let b = group_to_go(&[vec![0.0, 2.0], vec![0.0, 0.0]], 0.5);
        assert_eq!(b, vec![vec![1.0, 1.0], vec![-1.0, -1.0]]);
        // A group whose members all scored the same carries no signal.
        assert_eq!(
            group_to_go(&[vec![1.0], vec![1.0]], 1.0),
            vec![vec![0.0], vec![0.0]]
        );
    }

    #[test]
    fn grpo_group_relative_with_zero_variance_guard() {
        // mean 2.5, population std sqrt(1.25) = 1.118034
        close(
            &group_relative(&[1.0, 2.0, 3.0, 4.0]),
            &[
                -1.3416407864998738,
                -0.4472135954999579,
                0.4472135954999579,
                1.3416407864998738,
            ],
            1e-6,
        );
        assert_eq!(group_relative(&[2.0, 2.0, 2.0]), vec![0.0; 3]);
        assert_eq!(group_relative(&[7.0]), vec![0.0]);
        assert!(group_relative(&[]).is_empty());
    }

    /// Group of three ragged episodes: [1 2 3], [3 2], [2 2 0 5].
    /// t0: {1, 3, 2} mean 2, std sqrt(2/3) → −1.224745, 1.224745, 0
    /// t1: {2, 2, 2} zero variance → 0, 0, 0
    /// t2: {3, 0} (episode 1 ended) mean 1.5, std 1.5 → 1, −1
    /// t3: {5} alone → 0
    /// Returns 6, 5, 9: mean 20/3, std 1.699673 → T = −0.392232, −0.980581, 1.372813.
    ///
    /// Step-to-go (γ = 1): all nine rewards have mean 20/9 and std 1.314684; normalised, they
    /// are summed from the end of each episode and divided by the pooled std of those sums.
    /// Fused with α₁ = 0.5, α₂ = 1: A = 0.5·S + T (numpy reproduces all numbers below).
    #[test]
    fn tgrpo_step_and_trajectory_advantages() {
        let eps = vec![
            vec![1.0, 2.0, 3.0],
            vec![3.0, 2.0],
            vec![2.0, 2.0, 0.0, 5.0],
        ];
        let s = step_relative(&eps);
        close(&s[0], &[-1.224744871391589, 0.0, 1.0], 1e-6);
        close(&s[1], &[1.224744871391589, 0.0], 1e-6);
        close(&s[2], &[0.0, 0.0, -1.0, 0.0], 1e-6);
        let s = step_to_go(&eps, 1.0);
        close(
            &s[0],
            &[-0.7388254006660927, 0.6156878338884103, 0.8619629674437745],
            1e-6,
        );
        close(&s[1], &[0.6156878338884103, -0.2462751335553643], 1e-6);
        close(
            &s[2],
            &[
                0.12313756677768184,
                0.36941270033304613,
                0.6156878338884103,
                3.0784391694420523,
            ],
            1e-6,
        );
        let d = step_to_go(&eps, 0.9);
        close(
            &d[2],
            &[
                -0.20723032327583776,
                0.029187369475469953,
                0.29187369475470076,
                2.9187369475470084,
            ],
            1e-6,
        );
        assert!(
            step_to_go(&[vec![1.0, 1.0], vec![1.0]], 0.9)
                .iter()
                .flatten()
                .all(|x| *x == 0.0)
        );
        let a = tgrpo(&eps, 0.5, 1.0, 1.0, TgrpoStep::ToGo);
        close(
            &a[0],
            &[
                -0.7616449706094146,
                -0.0843883533321631,
                0.038749213445519015,
            ],
            1e-6,
        );
        close(&a[1], &[-0.6727367587467152, -1.1037182424686025], 1e-6);
        close(
            &a[2],
            &[
                1.434381729356129,
                1.5575192961338111,
                1.680656862911493,
                2.912032530688314,
            ],
            1e-6,
        );
        assert_eq!(fuse(2.0, 3.0, 0.5, 2.0), 7.0);
        assert!(step_relative(&[]).is_empty());
        // `group` step term, by hand (γ = 1): returns-to-go [3, 2] and [1, 0] z-score to
        // [1, 1] and [−1, −1] step by step; returns 3 and 1 to T = [1, −1]; with α₁ = 0.5,
        // α₂ = 2: [2.5, 2.5] and [−2.5, −2.5]. A third, shorter episode [4] (to-go 4) joins
        // step 0 only: to-go {3, 1, 4} → mean 8/3, pop std √(14/9); returns {3, 1, 4} too.
        let g = tgrpo(
            &[vec![1.0, 2.0], vec![1.0, 0.0]],
            0.5,
            2.0,
            1.0,
            TgrpoStep::Group,
        );
        close(&g[0], &[2.5, 2.5], 1e-6);
        close(&g[1], &[-2.5, -2.5], 1e-6);
        let g = tgrpo(
            &[vec![1.0, 2.0], vec![1.0, 0.0], vec![4.0]],
            0.5,
            2.0,
            1.0,
            TgrpoStep::Group,
        );
        let (m, sd) = (8.0 / 3.0, (14.0f64 / 9.0).sqrt());
        let z = |x: f64| (x - m) / sd;
        close(&g[0], &[2.5 * z(3.0), 0.5 + 2.0 * z(3.0)], 1e-6);
        close(&g[1], &[2.5 * z(1.0), -0.5 + 2.0 * z(1.0)], 1e-6);
        close(&g[2], &[2.5 * z(4.0)], 1e-6);
    }

    /// T = 6, decisions at 0, 2 and 5, an episode ending at step 3, γ = 0.9, λ = 0.5:
    /// rewards [1, 2, 3, 4, 5, 6], values at the decisions [0.5, 1.0, 2.0], last value 10.
    /// Option 2 (step 5, to T): G = 6, δ = 6 + 0.9·10 − 2 = 13, A = 13.
    /// Option 1 (steps 2–3, ends with its episode at 3): G = 3 + 0.9·4 = 6.6, δ = 6.6 − 1 =
    /// 5.6, not chained: A = 5.6.
    /// Option 0 (steps 0–1, then decision 1): G = 1 + 0.9·2 = 2.8, τ = 2,
    /// δ = 2.8 + 0.81·1 − 0.5 = 3.11, A = 3.11 + 0.45²·5.6 = 4.244.
    #[test]
    fn semi_mdp_gae_hand_computed() {
        let r = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let done = [false, false, false, true, false, false];
        let (a, ret) =
            semi_mdp_gae(&r, &done, &[0, 2, 5], &[0.5, 1.0, 2.0], 10.0, 0.9, 0.5).unwrap();
        close(&a, &[4.244, 5.6, 13.0], 1e-5);
        close(&ret, &[4.744, 6.6, 15.0], 1e-5);
        // With λ = 1 and one decision per step and no episode end this is GAE(γ, 1).
        let (a1, _) = semi_mdp_gae(
            &[1.0, 1.0],
            &[false, false],
            &[0, 1],
            &[0.0, 0.0],
            0.0,
            0.5,
            1.0,
        )
        .unwrap();
        close(&a1, &[1.5, 1.0], 1e-6);
        assert!(semi_mdp_gae(&r, &done, &[2, 1], &[0.0, 0.0], 0.0, 0.9, 0.5).is_err());
        assert!(semi_mdp_gae(&r, &done, &[6], &[0.0], 0.0, 0.9, 0.5).is_err());
    }

    #[test]
    fn running_mean_std_parallel_update_and_round_trip() {
        let a: Vec<f32> = (0..10).map(|i| (i as f32) * 0.7 - 2.0).collect(); // 5 rows × 2
        let b: Vec<f32> = (0..6).map(|i| (i as f32).sin() * 3.0 + 1.0).collect(); // 3 rows × 2
        let mut split = RunningMeanStd::new(2);
        split.update(&a).unwrap();
        split.update(&b).unwrap();
        let mut joint = RunningMeanStd::new(2);
        joint.update(&[a.clone(), b.clone()].concat()).unwrap();
        for k in 0..2 {
            assert!((split.mean()[k] - joint.mean()[k]).abs() < 1e-12);
            assert!((split.var()[k] - joint.var()[k]).abs() < 1e-12);
            // Against the plain statistics of the 8 rows (the 1e-4 prior is negligible).
            let col: Vec<f64> = [a.clone(), b.clone()]
                .concat()
                .iter()
                .skip(k)
                .step_by(2)
                .map(|&v| f64::from(v))
                .collect();
            let m = col.iter().sum::<f64>() / 8.0;
            let var = col.iter().map(|v| (v - m).powi(2)).sum::<f64>() / 8.0;
            assert!(
                (joint.mean()[k] - m).abs() < 1e-4,
                "{} vs {m}",
                joint.mean()[k]
            );
            assert!(
                (joint.var()[k] - var).abs() < 1e-3,
                "{} vs {var}",
                joint.var()[k]
            );
        }
        let mut x = b.clone();
        joint.normalize(&mut x).unwrap();
        joint.denormalize(&mut x).unwrap();
        close(
            &x,
            &b.iter().map(|&v| f64::from(v)).collect::<Vec<_>>(),
            1e-5,
        );
        assert!(joint.update(&[1.0, 2.0, 3.0]).is_err());

        let v = joint.to_vec();
        assert_eq!(v.len(), 2 + 4 * 2);
        let back = RunningMeanStd::from_vec(&v).unwrap();
        assert!((back.count() - joint.count()).abs() <= 1e-13 * joint.count());
        for k in 0..2 {
            assert!((back.mean()[k] - joint.mean()[k]).abs() <= 1e-13 * joint.mean()[k].abs());
            assert!((back.var()[k] - joint.var()[k]).abs() <= 1e-13 * joint.var()[k]);
        }
        assert!(RunningMeanStd::from_vec(&v[..5]).is_err());
        let json = serde_json::to_string(&joint).unwrap();
        let back: RunningMeanStd = serde_json::from_str(&json).unwrap();
        assert!((back.mean()[1] - joint.mean()[1]).abs() < 1e-12);
    }
}
