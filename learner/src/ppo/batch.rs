//! Batch assembly: the chunks of one update flattened into row-major tensors (a row is one env
//! step, its columns the robots), with advantages, value targets and, for lagged data,
//! decoupled PPO's proximal log-probs and importance weights.

use candle_core::{DType, Device, Tensor};

use boxpush_policy::obs_norm::Moments;
use boxpush_sim::Trajectory;

use super::Learner;
use crate::advantage::{ChunkRewards, ChunkValues, RMS_EPS};
use crate::error::{LearnerError, Result};
use crate::loss::explained_variance;

/// A batch ready for minibatching: rows are env steps, columns robots.
pub(super) struct Prepared {
    pub obs: Tensor,
    pub state: Tensor,
    pub actions: Tensor,
    /// Log-probs the update clips against: the proximal policy's with decoupled PPO, the
    /// behaviour policy's otherwise.
    pub logp: Tensor,
    /// Truncated importance weights π_prox / π_behaviour (decoupled PPO only).
    pub weight: Option<Tensor>,
    pub adv: Tensor,
    pub targets: Tensor,
    pub old_v: Tensor,
    /// The valid rows, in batch order.
    pub idx: Vec<u32>,
    pub ev: f32,
    pub lag_mean: f32,
    pub lag_max: u64,
    /// Per chunk, the observation moments of its valid rows (empty without normalisation).
    pub moments: Vec<Moments>,
    pub is_clipfrac: f32,
}

impl Learner {
    /// Flattens chunks into row-major tensors and computes advantages and returns. With
    /// `update_stats`, the reward scale and value normalisation take in this batch first
    /// (a probe of one chunk leaves them alone).
    pub(super) fn prepare(&mut self, batch: &[Trajectory], update_stats: bool) -> Result<Prepared> {
        if update_stats {
            self.update_return_scale(batch)?;
        }
        let s = self.spec.clone();
        let (n, od, sd, ad) = (s.agents, s.obs_dim, s.state_dim, s.action_dim);
        let rows: usize = batch.iter().map(|t| t.steps * t.envs).sum();
        let mut obs = Vec::with_capacity(rows * n * od);
        let mut state = Vec::with_capacity(rows * sd);
        let mut actions = Vec::with_capacity(rows * n * ad);
        let mut logp = Vec::with_capacity(rows * n);
        let mut adv = Vec::with_capacity(rows * n);
        let mut values = Vec::with_capacity(rows * n);
        let mut valid = Vec::with_capacity(rows);
        // Chunks' advantages are independent (each evaluates the critic on its own rows):
        // they are computed on the pool, in chunk order. The chunk's observation moments
        // ride along (merged after the update).
        let per_chunk = self.pool.map(batch, |t| {
            let (a, v) = self.advantages(t)?;
            Ok((a, v, update_stats.then(|| self.chunk_moments(t)).flatten()))
        })?;
        let mut moments = Vec::new();
        for (t, (a, v, m)) in batch.iter().zip(per_chunk) {
            moments.extend(m);
            obs.extend_from_slice(&t.obs);
            state.extend_from_slice(&t.state);
            actions.extend_from_slice(&t.actions);
            logp.extend_from_slice(&t.logp);
            valid.extend_from_slice(&t.valid);
            adv.extend(a);
            values.extend(v);
        }
        let returns: Vec<f32> = adv.iter().zip(&values).map(|(a, v)| a + v).collect();
        let mut targets = returns.clone();
        let mut old_v = values.clone();
        if let Some(rms) = &mut self.value_rms {
            // MAPPO's ValueNorm: the critic regresses normalised returns.
            let valid_ret: Vec<f32> = returns
                .chunks(n)
                .zip(&valid)
                .filter(|(_, v)| **v)
                .flat_map(|(r, _)| r.iter().copied())
                .collect();
            if update_stats {
                rms.update(&valid_ret)?;
            }
            rms.normalize(&mut targets)?;
            rms.normalize(&mut old_v)?;
        }
        let dev = Device::Cpu;
        let idx: Vec<u32> = valid
            .iter()
            .enumerate()
            .filter(|(_, v)| **v)
            .map(|(i, _)| i as u32)
            .collect();
        let obs = Tensor::from_vec(obs, (rows, n * od), &dev)?;
        let actions = Tensor::from_vec(actions, (rows, n * ad), &dev)?;
        let behaviour = Tensor::from_vec(logp, (rows, n), &dev)?;
        let mut is_clipfrac = 0.0;
        // Decoupled PPO's proximal policy is the learner's current one. When every chunk was
        // collected by exactly these weights (lockstep, inline), it is the behaviour policy:
        // the recomputation would give the same log-probs (to rounding) and weights of 1, so
        // it is skipped. A peer that claims the current version with false log-probs gains
        // nothing it could not do with false rewards: both are bounded by admission, and a
        // non-finite update is refused and traced to its chunk.
        let current = batch.iter().all(|t| t.policy_version == self.version);
        let (logp, weight) = if self.cfg.ppo.decoupled && !current {
            let prox = self.proximal_logp(&obs, &actions)?;
            let log_w = (&prox - &behaviour)?;
            // Truncated where π_prox / π_behaviour exceeds ρ̄ by more than rounding noise.
            let over = log_w
                .gt(f64::from(self.cfg.ppo.is_clip).ln() + 1e-3)?
                .to_dtype(DType::F32)?;
            let valid_rows = Tensor::from_vec(
                valid
                    .iter()
                    .map(|v| f32::from(u8::from(*v)))
                    .collect::<Vec<_>>(),
                (rows, 1),
                &dev,
            )?;
            let n_valid = (valid_rows.sum_all()?.to_scalar::<f32>()? * n as f32).max(1.0);
            is_clipfrac = over
                .broadcast_mul(&valid_rows)?
                .sum_all()?
                .to_scalar::<f32>()?
                / n_valid;
            let w = log_w.exp()?.clamp(0.0, f64::from(self.cfg.ppo.is_clip))?;
            (prox, Some(w))
        } else {
            (behaviour, None)
        };
        let steps: usize = batch.iter().map(Trajectory::env_steps).sum();
        let lagged: f64 = batch
            .iter()
            .map(|t| self.version.saturating_sub(t.policy_version) as f64 * t.env_steps() as f64)
            .sum();
        Ok(Prepared {
            obs,
            state: Tensor::from_vec(state, (rows, sd), &dev)?,
            actions,
            logp,
            weight,
            adv: Tensor::from_vec(adv, (rows, n), &dev)?,
            targets: Tensor::from_vec(targets, (rows, n), &dev)?,
            old_v: Tensor::from_vec(old_v, (rows, n), &dev)?,
            idx,
            ev: explained_variance(&values, &returns),
            lag_mean: (lagged / steps.max(1) as f64) as f32,
            moments,
            lag_max: batch
                .iter()
                .map(|t| self.version.saturating_sub(t.policy_version))
                .max()
                .unwrap_or(0),
            is_clipfrac,
        })
    }

    /// Log-probs `[rows, N]` of `actions` under the current policy (decoupled PPO's proximal
    /// policy), without gradients, in slices so memory stays bounded.
    fn proximal_logp(&self, obs: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let (rows, _) = obs.dims2()?;
        let (n, od, ad) = (self.spec.agents, self.spec.obs_dim, self.spec.action_dim);
        let mut parts = Vec::new();
        let step = 4096;
        let mut at = 0;
        while at < rows {
            let m = step.min(rows - at);
            let o = obs.narrow(0, at, m)?.reshape(m * n * od)?;
            let a = actions.narrow(0, at, m)?.reshape((m * n, ad))?;
            let d = self.model.actor.dist(&self.model.actor.inputs(&o)?)?;
            parts.push(d.log_prob(&a)?.detach().reshape((m, n))?);
            at += m;
        }
        Ok(Tensor::cat(&parts, 0)?)
    }

    /// Advantages and (denormalised) values `[T·E·N]` of one chunk: the critic's values when
    /// the estimator uses them, zeros otherwise.
    fn advantages(&self, t: &Trajectory) -> Result<(Vec<f32>, Vec<f32>)> {
        let (steps, e, n) = (t.steps, t.envs, t.agents);
        let rewards = self.column_rewards(t);
        let c = ChunkRewards {
            steps,
            envs: e,
            agents: n,
            group_size: t.group_size,
            rewards: &rewards,
            terminated: &t.terminated,
            truncated: &t.truncated,
            valid: &t.valid,
        };
        if !self.estimator.uses_critic() {
            return Ok((self.estimator.estimate(&c, None)?, vec![0.0; steps * e * n]));
        }
        let (values, next) = self.critic_values(t)?;
        let adv = self.estimator.estimate(
            &c,
            Some(ChunkValues {
                values: &values,
                next_values: &next,
            }),
        )?;
        Ok((adv, values))
    }

    /// The critic's `V(s_t)` and `V(s_{t+1})` of a chunk, denormalised: the next step's
    /// values, the chunk's end bootstrapped from its last observation, and a truncated step
    /// from its bootstrap observation (the real final state before the auto-reset).
    fn critic_values(&self, t: &Trajectory) -> Result<(Vec<f32>, Vec<f32>)> {
        let (steps, e, n) = (t.steps, t.envs, t.agents);
        let critic = self.model.critic.as_ref().ok_or_else(|| {
            LearnerError::shape("critic", "a critic for GAE", "a critic-less algorithm")
        })?;
        let dev = Device::Cpu;
        let v = |obs: &[f32], state: &[f32], rows: usize| -> Result<Vec<f32>> {
            let o = Tensor::from_slice(obs, rows * n * t.obs_dim, &dev)?;
            let s = Tensor::from_slice(state, rows * t.state_dim, &dev)?;
            let mut out = critic.values(&o, &s)?.flatten_all()?.to_vec1::<f32>()?;
            if let Some(rms) = &self.value_rms {
                rms.denormalize(&mut out)?;
            }
            Ok(out)
        };
        let values = v(&t.obs, &t.state, steps * e)?;
        let last = v(&t.last_obs, &t.last_state, e)?;
        let mut next = vec![0.0; steps * e * n];
        next[..(steps - 1) * e * n].copy_from_slice(&values[e * n..]);
        next[(steps - 1) * e * n..].copy_from_slice(&last);
        if !t.bootstrap.is_empty() {
            let bo: Vec<f32> = t
                .bootstrap
                .iter()
                .flat_map(|b| b.obs.iter().copied())
                .collect();
            let bs: Vec<f32> = t
                .bootstrap
                .iter()
                .flat_map(|b| b.state.iter().copied())
                .collect();
            let bv = v(&bo, &bs, t.bootstrap.len())?;
            for (k, b) in t.bootstrap.iter().enumerate() {
                let at = (b.t as usize * e + b.env as usize) * n;
                next[at..at + n].copy_from_slice(&bv[k * n..(k + 1) * n]);
            }
        }
        Ok((values, next))
    }

    /// `[T·E·N]` rewards of each robot's column: its own reward when the chunk carries one
    /// (see `Credit`), the team reward otherwise, divided by the return scale when reward
    /// scaling is on.
    fn column_rewards(&self, t: &Trajectory) -> Vec<f32> {
        let n = t.agents;
        let mut r: Vec<f32> = if t.agent_rewards.len() == t.steps * t.envs * n {
            t.agent_rewards.clone()
        } else {
            t.rewards
                .iter()
                .flat_map(|r| std::iter::repeat_n(*r, n))
                .collect()
        };
        if let Some(rms) = &self.ret_rms {
            let scale = (rms.var()[0] + RMS_EPS).sqrt() as f32;
            for x in r.iter_mut() {
                *x /= scale;
            }
        }
        r
    }

    /// Merges the discounted returns of `batch` into the reward-scale statistics (cleanrl's
    /// `NormalizeReward`: `G_t = γ G_{t−1} (1 − done_{t−1}) + r_t`, per robot column, from the
    /// start of each chunk).
    fn update_return_scale(&mut self, batch: &[Trajectory]) -> Result<()> {
        let Some(rms) = self.ret_rms.as_mut() else {
            return Ok(());
        };
        let gamma = self.cfg.ppo.gamma;
        let mut all = Vec::new();
        for t in batch {
            let (e, n) = (t.envs, t.agents);
            let own = t.agent_rewards.len() == t.steps * e * n;
            let mut g = vec![0f32; e * n];
            for s in 0..t.steps {
                for env in 0..e {
                    let i = s * e + env;
                    if !t.valid[i] {
                        continue;
                    }
                    for a in 0..n {
                        let r = if own {
                            t.agent_rewards[i * n + a]
                        } else {
                            t.rewards[i]
                        };
                        let c = env * n + a;
                        g[c] = gamma * g[c] + r;
                        all.push(g[c]);
                    }
                    if t.terminated[i] || t.truncated[i] {
                        g[env * n..(env + 1) * n].fill(0.0);
                    }
                }
            }
        }
        rms.update(&all)
    }

    /// The observation moments of a chunk's valid rows (computed in [`Learner::prepare`], one
    /// chunk per thread, and merged after the update).
    fn chunk_moments(&self, t: &Trajectory) -> Option<Moments> {
        let layout = self.norm_layout.as_ref()?;
        let (n, od) = (self.spec.agents, self.spec.obs_dim);
        Some(Moments::of(
            layout,
            t.obs
                .chunks(n * od)
                .zip(&t.valid)
                .filter(|(_, v)| **v)
                .flat_map(|(o, _)| o.chunks(od)),
        ))
    }
}
