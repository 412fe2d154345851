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
//! * [`group_relative`], [`group_to_go`], [`step_to_go`], [`fuse`], [`tgrpo`]: critic-free
//!   group-relative advantages — GRPO (Shao et al. 2024, "DeepSeekMath", outcome
//!   supervision) and TGRPO's step-level + trajectory-level fusion ("Trajectory-wise Group
//!   Relative Policy Optimization").
//! * [`semi_mdp_gae`]: GAE over the options of the learned high level.
//! * [`AdvantageEstimator`]: the one interface the update loop calls, with [`Gae`],
//!   [`GroupRelative`] and [`TrajectoryStep`] behind it ([`estimator`] picks the
//!   algorithm's).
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
/// Unlike a z-score of the reward of step `t` across episodes (noise once the episodes'
/// states have drifted apart, and credit for an action's own step only), an action here is
/// credited with everything that followed it.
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

/// TGRPO advantages for one group: `A_{i,t} = α₁·S_{i,t} + α₂·T_i`, the step-level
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
        return Err(LearnerError::shape(
            "semi-MDP decisions",
            "increasing steps within the chunk",
            format!("{decisions:?} in {t_len} steps"),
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

/// One chunk's learning signal as the estimators read it: every robot is a column, and
/// element `(t, e, robot)` of a `[T, E, N]` array is at `(t · E + e) · N + robot`.
#[derive(Clone, Copy, Debug)]
pub struct ChunkRewards<'a> {
    /// Steps `T`.
    pub steps: usize,
    /// Envs `E`.
    pub envs: usize,
    /// Robots `N`.
    pub agents: usize,
    /// Envs per group (GRPO/TGRPO): group `g` is envs `g·G .. (g+1)·G`.
    pub group_size: usize,
    /// `[T, E, N]`: each robot column's reward (already divided by the return scale when
    /// reward scaling is on).
    pub rewards: &'a [f32],
    /// `[T, E]`: the episode ended because the task was done.
    pub terminated: &'a [bool],
    /// `[T, E]`: the episode ended at its step limit.
    pub truncated: &'a [bool],
    /// `[T, E]`: the step carries data (false where a grouped env waited for its group).
    pub valid: &'a [bool],
}

/// The critic's values of a chunk: `V(s_t)` and `V(s_{t+1})` (the real final observation
/// before an auto-reset at a truncation), both `[T, E, N]`.
#[derive(Clone, Copy, Debug)]
pub struct ChunkValues<'a> {
    /// `V(s_t)`.
    pub values: &'a [f32],
    /// `V(s_{t+1})`.
    pub next_values: &'a [f32],
}

/// How the update loop gets advantages: one interface, so the loop does not know which
/// algorithm it trains.
pub trait AdvantageEstimator: Send + Sync + std::fmt::Debug {
    /// Whether [`AdvantageEstimator::estimate`] needs the critic's values.
    fn uses_critic(&self) -> bool;

    /// Advantages `[T, E, N]` of one chunk (0 on invalid steps).
    fn estimate(&self, c: &ChunkRewards<'_>, v: Option<ChunkValues<'_>>) -> Result<Vec<f32>>;
}

/// GAE(γ, λ) on the critic, one column per robot ([`gae`]).
#[derive(Clone, Copy, Debug)]
pub struct Gae {
    /// Discount.
    pub gamma: f32,
    /// λ.
    pub lambda: f32,
}

impl AdvantageEstimator for Gae {
    fn uses_critic(&self) -> bool {
        true
    }

    fn estimate(&self, c: &ChunkRewards<'_>, v: Option<ChunkValues<'_>>) -> Result<Vec<f32>> {
        let v =
            v.ok_or_else(|| LearnerError::shape("GAE values", "the critic's values", "none"))?;
        let n = c.agents;
        let per_robot = |x: &[bool]| -> Vec<bool> {
            x.iter().flat_map(|r| std::iter::repeat_n(*r, n)).collect()
        };
        let (adv, _returns) = gae(
            c.rewards,
            v.values,
            v.next_values,
            &per_robot(c.terminated),
            &per_robot(c.truncated),
            self.gamma,
            self.lambda,
            c.steps,
            c.envs * n,
        )?;
        Ok(adv)
    }
}

/// GRPO: each robot's episode compared with the same robot in the group's other episodes,
/// by its whole return ([`group_relative`]) or step by step on the return to go
/// ([`group_to_go`], `to_go`).
#[derive(Clone, Copy, Debug)]
pub struct GroupRelative {
    /// Discount of the return to go.
    pub gamma: f32,
    /// Per-step baseline instead of the episode's.
    pub to_go: bool,
}

impl AdvantageEstimator for GroupRelative {
    fn uses_critic(&self) -> bool {
        false
    }

    fn estimate(&self, c: &ChunkRewards<'_>, _: Option<ChunkValues<'_>>) -> Result<Vec<f32>> {
        Ok(per_group(c, |eps| {
            if self.to_go {
                group_to_go(eps, self.gamma)
            } else {
                let returns: Vec<f32> = eps.iter().map(|r| r.iter().sum()).collect();
                let a = group_relative(&returns);
                eps.iter().zip(a).map(|(r, a)| vec![a; r.len()]).collect()
            }
        }))
    }
}

/// TGRPO: step-level and trajectory-level group advantages fused ([`tgrpo`]).
#[derive(Clone, Copy, Debug)]
pub struct TrajectoryStep {
    /// α1, the step-level weight.
    pub alpha1: f32,
    /// α2, the trajectory-level weight.
    pub alpha2: f32,
    /// Discount of the step-level term.
    pub gamma: f32,
    /// The step-level term.
    pub step: TgrpoStep,
}

impl AdvantageEstimator for TrajectoryStep {
    fn uses_critic(&self) -> bool {
        false
    }

    fn estimate(&self, c: &ChunkRewards<'_>, _: Option<ChunkValues<'_>>) -> Result<Vec<f32>> {
        Ok(per_group(c, |eps| {
            tgrpo(eps, self.alpha1, self.alpha2, self.gamma, self.step)
        }))
    }
}

/// Runs a group estimator over every (group, robot): each env's episode is its valid steps
/// (contiguous from t = 0), and the per-step advantages go back to those steps.
fn per_group(c: &ChunkRewards<'_>, f: impl Fn(&[Vec<f32>]) -> Vec<Vec<f32>>) -> Vec<f32> {
    let (steps, e, n) = (c.steps, c.envs, c.agents);
    let g = c.group_size.max(1);
    let episode = |env: usize, robot: usize| -> Vec<f32> {
        (0..steps)
            .filter(|&s| c.valid[s * e + env])
            .map(|s| c.rewards[(s * e + env) * n + robot])
            .collect()
    };
    let mut adv = vec![0.0; steps * e * n];
    for group in 0..e / g {
        for robot in 0..n {
            let eps: Vec<Vec<f32>> = (group * g..(group + 1) * g)
                .map(|env| episode(env, robot))
                .collect();
            let per_step = f(&eps);
            for (k, env) in (group * g..(group + 1) * g).enumerate() {
                let mut j = 0;
                for s in 0..steps {
                    if c.valid[s * e + env] {
                        adv[(s * e + env) * n + robot] = per_step[k].get(j).copied().unwrap_or(0.0);
                        j += 1;
                    }
                }
            }
        }
    }
    adv
}

/// The estimator of an algorithm's advantage kind.
pub fn estimator(
    kind: crate::algo::AdvantageKind,
    p: &crate::config::PpoParams,
) -> Box<dyn AdvantageEstimator> {
    use crate::algo::AdvantageKind as K;
    match kind {
        K::Gae => Box::new(Gae {
            gamma: p.gamma,
            lambda: p.gae_lambda,
        }),
        K::GroupRelative => Box::new(GroupRelative {
            gamma: p.gamma,
            to_go: p.grpo_to_go,
        }),
        K::TrajectoryStep => Box::new(TrajectoryStep {
            alpha1: p.tgrpo_alpha1,
            alpha2: p.tgrpo_alpha2,
            gamma: p.gamma,
            step: p.tgrpo_step,
        }),
    }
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
mod tests;
