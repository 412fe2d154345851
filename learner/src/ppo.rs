//! The one PPO update loop. Every algorithm runs through [`Learner::update`]; what differs is the
//! critic (if any), the advantage estimator and the optional KL to a reference policy, all chosen
//! by [`crate::algo::Parts`].
//!
//! Implementation details follow cleanrl's `ppo_continuous_action.py` (named in comments), with
//! MAPPO's value normalisation (Yu et al. 2022) and GRPO/TGRPO's group-relative advantages
//! (Shao et al. 2024; seeds 002 and 003).

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use boxpush_sim::Trajectory;

use crate::advantage::{RunningMeanStd, gae, group_relative, group_to_go, tgrpo};
use crate::algo::{AdvantageKind, CriticKind};
use crate::config::TrainConfig;
use crate::error::{LearnerError, Result};
use crate::loss::{clip_grad_norm, clipped_surrogate, explained_variance, value_loss};
use crate::model::{Actor, Arch, Model, NetSpec, restore, snapshot};
use crate::optim::{Adam, AdamConfig};
use boxpush_policy::hierarchy::{HierarchyKind, HighReward};
use boxpush_policy::model::{OBS_NORM_INV_STD, OBS_NORM_MEAN};
use boxpush_policy::obs_norm::{Moments, NormLayout, ObsStats};

/// Losses and diagnostics of one update, in cleanrl's names where cleanrl has them.
#[derive(Clone, Debug, Default, Serialize)]
pub struct UpdateStats {
    /// `losses/policy_loss`.
    pub policy_loss: f32,
    /// `losses/value_loss`.
    pub value_loss: f32,
    /// `losses/entropy`.
    pub entropy: f32,
    /// `losses/approx_kl` (k3 estimator).
    pub approx_kl: f32,
    /// `losses/old_approx_kl`.
    pub old_approx_kl: f32,
    /// `losses/clipfrac`.
    pub clipfrac: f32,
    /// `losses/explained_variance`.
    pub explained_variance: f32,
    /// KL(π‖π_ref), GRPO/TGRPO.
    pub kl_ref: f32,
    /// Pre-clip global gradient norm (mean over minibatches).
    pub grad_norm: f32,
    /// Mean policy lag of the batch (learner version − the version that collected it),
    /// weighted by env steps.
    pub policy_lag_mean: f32,
    /// Largest policy lag in the batch.
    pub policy_lag_max: u64,
    /// Mean decoupled-PPO importance weight min(π_prox / π_behaviour, ρ̄) (1 without lag).
    pub is_weight_mean: f32,
    /// Fraction of samples whose importance weight was truncated at ρ̄.
    pub is_clipfrac: f32,
    /// Learning rate used.
    pub learning_rate: f64,
    /// Epochs actually run (target_kl may stop early).
    pub epochs: usize,
    /// Samples (env steps) in the batch.
    pub samples: usize,
    /// Set when the update was refused (non-finite loss or gradient); weights were kept.
    pub refused: Option<String>,
    /// The learned high level's update, if it has one.
    pub high: Option<crate::high::HighStats>,
}

/// Seed 003's update sub-phases, milliseconds.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PhaseTimes {
    /// Policy and critic forward passes.
    pub forward: f64,
    /// Backward passes.
    pub backward: f64,
    /// Optimizer steps (including gradient clipping).
    pub optimizer_step: f64,
    /// Reference-policy forward passes (KL term).
    pub ref_forward: f64,
    /// Advantage estimation (critic evaluation on the whole batch included).
    pub advantages: f64,
}

/// Training state: model, optimiser, reference policy and counters.
pub struct Learner {
    /// Effective config.
    pub cfg: TrainConfig,
    /// Network spec.
    pub spec: NetSpec,
    /// Architecture.
    pub arch: Arch,
    /// Actor and critic.
    pub model: Model,
    vars: Vec<(String, Var)>,
    /// Optimiser.
    pub opt: Adam,
    reference: Option<Actor>,
    /// Running return statistics (value normalisation).
    pub value_rms: Option<RunningMeanStd>,
    /// Running std of the discounted return (reward scaling).
    pub ret_rms: Option<RunningMeanStd>,
    /// Observation statistics (shipped to actors inside the weights).
    pub obs_stats: Option<ObsStats>,
    norm_layout: Option<NormLayout>,
    /// Updates applied.
    pub updates: u64,
    /// Version of the current weights (bumped by every applied update).
    pub version: u64,
    /// Env steps consumed.
    pub env_steps: u64,
    /// Consecutive refused updates.
    pub bad_updates: u32,
    /// Curriculum stage being trained (`cfg.curriculum.len()`: the run's own scenario).
    pub stage: usize,
    /// The learned high level (`hierarchy = learned`).
    pub high: Option<crate::high::HighLearner>,
    /// Whether more than `max_bad_updates` refused updates in a row end the run (an error).
    /// Inline training stops a diverging run; the learner process never stops because of
    /// data a peer sent (it drops the culprits instead).
    pub stop_on_bad_updates: bool,
    /// Threads that compute minibatch shards and chunks' advantages (built on first use).
    pool: std::sync::OnceLock<rayon::ThreadPool>,
}

impl Learner {
    /// A freshly initialised learner.
    pub fn new(cfg: TrainConfig, spec: NetSpec) -> Result<Self> {
        let arch = cfg.arch();
        let model = Model::new(&arch, cfg.algo.parts().critic, &spec)?;
        let vars = model.named_vars();
        let opt = Adam::new(
            vars.clone(),
            AdamConfig {
                lr: cfg.learning_rate,
                ..AdamConfig::default()
            },
        )?;
        let value_rms = (cfg.value_norm && cfg.algo.parts().critic != CriticKind::None)
            .then(|| RunningMeanStd::new(1));
        let ret_rms = (cfg.reward_scale && cfg.algo.parts().advantage == AdvantageKind::Gae)
            .then(|| RunningMeanStd::new(1));
        let norm_layout = if cfg.obs_norm {
            Some(NormLayout::new(&spec.structure, spec.obs_dim)?)
        } else {
            None
        };
        let obs_stats = norm_layout.as_ref().map(|l| ObsStats::new(l.slots));
        let high = {
            let (scenario, _) = cfg.rollout().scenario()?;
            crate::high::HighLearner::new(&cfg, scenario.spec())?
        };
        let mut l = Self {
            cfg,
            spec,
            arch,
            model,
            vars,
            opt,
            reference: None,
            value_rms,
            ret_rms,
            obs_stats,
            norm_layout,
            updates: 0,
            version: 0,
            env_steps: 0,
            bad_updates: 0,
            stop_on_bad_updates: true,
            pool: std::sync::OnceLock::new(),
            stage: 0,
            high,
        };
        l.refresh_reference()?;
        Ok(l)
    }

    /// Safetensors bytes of what rollout workers load: the actor's tensors (observation
    /// statistics included) and, with a learned hierarchy, the high level's policy.
    pub fn actor_weights(&self) -> Result<Vec<u8>> {
        let mut tensors: Vec<(String, Tensor)> =
            crate::model::named_vars(&self.model.varmap, "actor.")
                .into_iter()
                .map(|(k, v)| (k, v.as_tensor().clone()))
                .collect();
        if let Some(h) = &self.high {
            tensors.extend(
                crate::model::named_vars(&h.varmap, "hl.actor.")
                    .into_iter()
                    .map(|(k, v)| (k, v.as_tensor().clone())),
            );
        }
        Ok(safetensors::tensor::serialize(tensors, None)?)
    }

    /// The Normal policy's per-dimension std (`exp` of its state-independent `actor.log_std`),
    /// or `None` for a Beta policy. Ingest bounds a chunk's actions by the std of the version
    /// that produced them.
    pub fn action_std(&self) -> Result<Option<Vec<f32>>> {
        match self.log_std_var() {
            Some(v) => Ok(Some(
                boxpush_policy::model::capped_log_std(v.as_tensor(), self.cfg.max_log_std)?
                    .exp()?
                    .to_dtype(DType::F32)?
                    .to_vec1()?,
            )),
            None => Ok(None),
        }
    }

    /// The Normal policy's state-independent log-std parameter (`None` for a Beta policy).
    fn log_std_var(&self) -> Option<Var> {
        let data = self.model.varmap.data().lock();
        let data = data.unwrap_or_else(|p| p.into_inner());
        data.get("actor.log_std").cloned()
    }

    /// Projects the Normal's log-std parameter back under `max_log_std` after a step: the
    /// forward pass caps it too, but a parameter left above the cap would get no gradient and
    /// hold the std at the cap for good. A no-op at the default cap (20), which never binds.
    fn project_log_std(&self) -> Result<()> {
        let max = self.cfg.max_log_std;
        if max >= boxpush_policy::model::default_max_log_std() {
            return Ok(());
        }
        if let Some(v) = self.log_std_var() {
            v.set(&boxpush_policy::model::capped_log_std(v.as_tensor(), max)?)?;
        }
        Ok(())
    }

    /// Rebuilds the frozen reference policy from the current actor (KL term of GRPO/TGRPO).
    /// It is built on plain tensors, so no gradient is tracked through it.
    pub fn refresh_reference(&mut self) -> Result<()> {
        if self.cfg.kl_coef <= 0.0 {
            self.reference = None;
            return Ok(());
        }
        // Every actor tensor, observation statistics included (they are not in `vars`).
        let mut ts: HashMap<String, Tensor> = HashMap::new();
        for (k, v) in crate::model::named_vars(&self.model.varmap, "actor.") {
            ts.insert(k, v.as_tensor().copy()?.detach());
        }
        let vb = VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu);
        self.reference = Some(Actor::new(vb.pp("actor"), &self.arch, &self.spec)?);
        Ok(())
    }

    /// Checks a chunk against the scenario this learner trains on. Returns the reason if it
    /// must be rejected; accepted chunks are safe to feed to [`Learner::update`].
    pub fn check(&self, t: &Trajectory) -> std::result::Result<(), String> {
        check_chunk(&self.spec, &self.cfg, t)
    }

    /// One update on `batch` (chunks already checked). On a non-finite loss or gradient the
    /// whole update is rolled back (weights and optimiser state) and `refused` says why.
    pub fn update(&mut self, batch: &[Trajectory]) -> Result<(UpdateStats, PhaseTimes)> {
        let mut times = PhaseTimes::default();
        let t0 = Instant::now();
        let data = self.prepare(batch, true)?;
        times.advantages = ms(t0);
        let weights_before = snapshot(&self.vars)?;
        let opt_before = self.opt.state()?;
        let step_before = self.opt.step_count();
        let result = self.optimise(&data, &mut times, false);
        let stats = match result {
            Ok(mut s) if s.refused.is_none() => {
                self.bad_updates = 0;
                self.updates += 1;
                self.version += 1;
                self.env_steps += data.rows_valid as u64;
                // The statistics move after the update, so the update itself saw observations
                // normalised exactly as the behaviour policy did.
                self.merge_obs_stats(&data.moments)?;
                if let Some(h) = self.high.as_mut() {
                    let seed = crate::nets::derive_seed(self.cfg.seed ^ 0x4819, self.updates);
                    let teacher = self
                        .cfg
                        .hierarchy
                        .teacher_coef_at(self.env_steps, self.cfg.total_timesteps);
                    s.high = Some(h.update(batch, &self.cfg, seed, teacher)?);
                }
                if self.reference.is_some()
                    && self
                        .updates
                        .is_multiple_of(self.cfg.ref_update_interval.max(1))
                {
                    self.refresh_reference()?;
                }
                s
            }
            Ok(mut s) => {
                self.rollback(&weights_before, &opt_before, step_before)?;
                self.bad_updates += 1;
                tracing::warn!(
                    reason = s.refused.as_deref().unwrap_or(""),
                    "update refused; previous weights kept"
                );
                s.refused.get_or_insert_with(String::new);
                s
            }
            Err(e) => {
                self.rollback(&weights_before, &opt_before, step_before)?;
                self.bad_updates += 1;
                tracing::warn!(error = %e, "update failed; previous weights kept");
                UpdateStats {
                    refused: Some(e.to_string()),
                    ..UpdateStats::default()
                }
            }
        };
        if self.stop_on_bad_updates && self.bad_updates > self.cfg.max_bad_updates {
            return Err(LearnerError::non_finite(format!(
                "{} consecutive updates were refused (last: {}); stopping",
                self.bad_updates,
                stats.refused.as_deref().unwrap_or("?")
            )));
        }
        Ok((stats, times))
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

    /// Merges the batch's observation moments, chunk by chunk in batch order, into the
    /// statistics and writes the new normalisation into the actor's `obs_norm` tensors.
    fn merge_obs_stats(&mut self, moments: &[Moments]) -> Result<()> {
        let Some(stats) = self.obs_stats.as_mut() else {
            return Ok(());
        };
        let mut next = stats.clone();
        for m in moments {
            next.merge(m)?;
        }
        if !next.is_finite() {
            tracing::warn!("observation statistics went non-finite; keeping the previous ones");
            return Ok(());
        }
        *stats = next;
        self.write_obs_norm()
    }

    /// Writes the current observation statistics into the actor's `obs_norm` tensors.
    pub fn write_obs_norm(&self) -> Result<()> {
        let (Some(stats), Some(layout)) = (self.obs_stats.as_ref(), self.norm_layout.as_ref())
        else {
            return Ok(());
        };
        let (mean, inv) = stats.affine(layout, f64::from(self.cfg.obs_norm_min_std));
        let data = self
            .model
            .varmap
            .data()
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        for (name, values) in [(OBS_NORM_MEAN, mean), (OBS_NORM_INV_STD, inv)] {
            let key = format!("actor.{name}");
            let var = data
                .get(&key)
                .ok_or_else(|| LearnerError::config(format!("model has no `{key}`")))?;
            var.set(&Tensor::from_vec(values, self.spec.obs_dim, &Device::Cpu)?)?;
        }
        Ok(())
    }

    fn rollback(&mut self, w: &[Tensor], opt: &[(String, Tensor)], _step: u64) -> Result<()> {
        restore(&self.vars, w)?;
        self.opt.load_state(opt.iter().map(|(k, v)| (k, v)))?;
        Ok(())
    }

    /// Flattens chunks into row-major tensors and computes advantages and returns.
    fn prepare(&mut self, batch: &[Trajectory], update_stats: bool) -> Result<Prepared> {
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
        // they are computed on up to `update_shards` threads, in chunk order.
        // The chunk's observation moments ride along (merged after the update).
        let per_chunk = self.parallel_map(batch, |t| {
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
        // nothing it could not do with false rewards: both are bounded by validation, and a
        // non-finite update is refused and traced to its chunk.
        let current = batch.iter().all(|t| t.policy_version == self.version);
        let (logp, weight) = if self.cfg.decoupled && !current {
            let prox = self.proximal_logp(&obs, &actions)?;
            let log_w = (&prox - &behaviour)?;
            // Truncated where π_prox / π_behaviour exceeds ρ̄ by more than rounding noise.
            let over = log_w
                .gt(f64::from(self.cfg.is_clip).ln() + 1e-3)?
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
            let w = log_w.exp()?.clamp(0.0, f64::from(self.cfg.is_clip))?;
            (prox, Some(w))
        } else {
            (behaviour, None)
        };
        Ok(Prepared {
            obs,
            state: Tensor::from_vec(state, (rows, sd), &dev)?,
            actions,
            logp,
            weight,
            adv: Tensor::from_vec(adv.clone(), (rows, n), &dev)?,
            targets: Tensor::from_vec(targets, (rows, n), &dev)?,
            old_v: Tensor::from_vec(old_v, (rows, n), &dev)?,
            rows_valid: idx.len(),
            idx,
            ev: explained_variance(&values, &returns),
            lag_mean: {
                let steps: usize = batch.iter().map(Trajectory::env_steps).sum();
                let lagged: f64 = batch
                    .iter()
                    .map(|t| {
                        self.version.saturating_sub(t.policy_version) as f64 * t.env_steps() as f64
                    })
                    .sum();
                (lagged / steps.max(1) as f64) as f32
            },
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

    /// Advantages and (denormalised) values `[T·E·N]` of one chunk.
    fn advantages(&self, t: &Trajectory) -> Result<(Vec<f32>, Vec<f32>)> {
        let (steps, e, n) = (t.steps, t.envs, t.agents);
        let parts = self.cfg.algo.parts();
        match parts.advantage {
            AdvantageKind::Gae => {
                let critic = self
                    .model
                    .critic
                    .as_ref()
                    .ok_or_else(|| LearnerError::config("GAE needs a critic"))?;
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
                // Each robot is a GAE column: its own reward when the chunk carries one (see
                // `Credit`), the team reward otherwise.
                let repb = |x: &[bool]| -> Vec<bool> {
                    x.iter().flat_map(|r| std::iter::repeat_n(*r, n)).collect()
                };
                let rewards = self.column_rewards(t);
                let (adv, _ret) = gae(
                    &rewards,
                    &values,
                    &next,
                    &repb(&t.terminated),
                    &repb(&t.truncated),
                    self.cfg.gamma,
                    self.cfg.gae_lambda,
                    steps,
                    e * n,
                )?;
                Ok((adv, values))
            }
            AdvantageKind::GroupRelative | AdvantageKind::TrajectoryStep => {
                let g = t.group_size.max(1);
                let own = t.agent_rewards.len() == steps * e * n;
                // Per (env, robot): the episode's rewards over its valid steps (contiguous from
                // t = 0). Each robot is compared with the same robot in the other episodes of
                // its group, on its own reward when the chunk carries one (see `Credit`).
                let episode = |env: usize, robot: usize| -> Vec<f32> {
                    (0..steps)
                        .filter(|&s| t.valid[s * e + env])
                        .map(|s| {
                            if own {
                                t.agent_rewards[(s * e + env) * n + robot]
                            } else {
                                t.rewards[s * e + env]
                            }
                        })
                        .collect()
                };
                let mut adv = vec![0.0; steps * e * n];
                for group in 0..e / g {
                    for robot in 0..n {
                        let eps: Vec<Vec<f32>> = (group * g..(group + 1) * g)
                            .map(|env| episode(env, robot))
                            .collect();
                        let per_step: Vec<Vec<f32>> =
                            if parts.advantage == AdvantageKind::GroupRelative {
                                if self.cfg.grpo_to_go {
                                    group_to_go(&eps, self.cfg.gamma)
                                } else {
                                    let returns: Vec<f32> =
                                        eps.iter().map(|r| r.iter().sum()).collect();
                                    let a = group_relative(&returns);
                                    eps.iter().zip(a).map(|(r, a)| vec![a; r.len()]).collect()
                                }
                            } else {
                                tgrpo(
                                    &eps,
                                    self.cfg.tgrpo_alpha1,
                                    self.cfg.tgrpo_alpha2,
                                    self.cfg.gamma,
                                    self.cfg.tgrpo_step,
                                )
                            };
                        for (k, env) in (group * g..(group + 1) * g).enumerate() {
                            let mut j = 0;
                            for s in 0..steps {
                                if t.valid[s * e + env] {
                                    adv[(s * e + env) * n + robot] =
                                        per_step[k].get(j).copied().unwrap_or(0.0);
                                    j += 1;
                                }
                            }
                        }
                    }
                }
                Ok((adv, vec![0.0; steps * e * n]))
            }
        }
    }

    /// `[T·E·N]` rewards of each robot's GAE column, divided by the return scale when reward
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
            let scale = (rms.var()[0] + crate::advantage::RMS_EPS).sqrt() as f32;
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
        let gamma = self.cfg.gamma;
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

    /// Epochs × minibatches of the combined loss.
    /// Whether `t` alone gives a finite loss and gradient under the current weights (nothing
    /// is changed: no statistics are updated and no step is taken). Used to find the chunk
    /// that made an update non-finite.
    pub fn probe(&mut self, t: &Trajectory) -> Result<bool> {
        let data = match self.prepare(std::slice::from_ref(t), false) {
            Ok(d) => d,
            Err(_) => return Ok(false),
        };
        let mut times = PhaseTimes::default();
        Ok(matches!(self.optimise(&data, &mut times, true), Ok(s) if s.refused.is_none()))
    }

    /// Epochs × minibatches of the combined loss. With `dry`, one pass over the whole batch
    /// computes the loss and gradient and checks them, without stepping.
    fn optimise(&mut self, d: &Prepared, times: &mut PhaseTimes, dry: bool) -> Result<UpdateStats> {
        let cfg = self.cfg.clone();
        let n = self.spec.agents;
        // cleanrl: anneal_lr decays linearly to 0 over the planned number of updates.
        let total_updates = (cfg.total_timesteps / cfg.batch_env_steps().max(1) as u64).max(1);
        let lr = if cfg.anneal_lr {
            cfg.learning_rate * (1.0 - self.updates as f64 / total_updates as f64).max(0.0)
        } else {
            cfg.learning_rate
        };
        self.opt.set_lr(lr);
        let mut stats = UpdateStats {
            learning_rate: lr,
            samples: d.rows_valid,
            explained_variance: d.ev,
            policy_lag_mean: d.lag_mean,
            policy_lag_max: d.lag_max,
            is_weight_mean: 1.0,
            ..UpdateStats::default()
        };
        if let Some(w) = &d.weight {
            let ids = Tensor::from_slice(&d.idx, d.idx.len(), &Device::Cpu)?;
            stats.is_weight_mean = w.index_select(&ids, 0)?.mean_all()?.to_scalar::<f32>()?;
            stats.is_clipfrac = d.is_clipfrac;
        }
        if d.idx.is_empty() {
            stats.refused = Some("empty batch".into());
            return Ok(stats);
        }
        let mb_size = if dry {
            d.idx.len()
        } else {
            d.idx.len().div_ceil(cfg.num_minibatches).max(1)
        };
        let mut order = d.idx.clone();
        // The shuffle stream is a function of (seed, update), so a resumed run shuffles exactly
        // as the original would have, with no RNG state to checkpoint.
        let mut rng =
            ChaCha8Rng::seed_from_u64(crate::nets::derive_seed(cfg.seed ^ 0x1ea4, self.updates));
        let mut count = 0f32;
        let dev = Device::Cpu;
        let epochs = if dry { 1 } else { cfg.update_epochs };
        'epochs: for epoch in 0..epochs {
            order.shuffle(&mut rng);
            stats.epochs = epoch + 1;
            for mb in order.chunks(mb_size) {
                let m = mb.len();
                // cleanrl normalises advantages per minibatch: the statistics are the whole
                // minibatch's, whichever shard a row is computed in.
                let adv_norm = if cfg.norm_adv && m * n > 1 {
                    let ids = Tensor::from_slice(mb, m, &dev)?;
                    let adv = d.adv.index_select(&ids, 0)?.flatten_all()?;
                    let mean = adv.mean_all()?.to_scalar::<f32>()?;
                    let std = adv
                        .affine(1.0, -f64::from(mean))?
                        .sqr()?
                        .mean_all()?
                        .sqrt()?
                        .to_scalar::<f32>()?;
                    Some((mean, std))
                } else {
                    None
                };
                // Data-parallel shards of the minibatch: each computes its rows' share of the
                // loss (every term is a mean over rows, so the shares add up to the
                // minibatch's loss) and its gradient, on its own thread; the gradients are
                // summed in shard order, so the result does not depend on the thread count.
                // Below MIN_SHARD_ROWS robot rows a shard costs more in hand-off than it
                // saves (a 64-row minibatch ran 1.3× slower in two shards; push-one's 512-row
                // minibatches in two shards of 256 made its cluster 1.1× faster); the count is a
                // function of the config and the minibatch size only, so it stays
                // deterministic.
                let shards = cfg.update_shards.clamp(1, (m * n / MIN_SHARD_ROWS).max(1));
                let per = m.div_ceil(shards);
                let parts: Vec<&[u32]> = mb.chunks(per).collect();
                let this = &*self;
                let outs: Vec<Result<ShardOut>> = if parts.len() == 1 {
                    vec![this.shard_step(d, parts[0], m, adv_norm)]
                } else {
                    use rayon::prelude::*;
                    this.pool()?.install(|| {
                        parts
                            .par_iter()
                            .map(|p| this.shard_step(d, p, m, adv_norm))
                            .collect()
                    })
                };
                let mut grads: Option<candle_core::backprop::GradStore> = None;
                let mut scalars = [0f32; 5];
                let (mut approx_kl, mut old_approx_kl, mut clipfrac) = (0f32, 0f32, 0f32);
                for (k, out) in outs.into_iter().enumerate() {
                    let o = out?;
                    if k == 0 {
                        times.forward += o.forward_ms;
                        times.ref_forward += o.ref_forward_ms;
                        times.backward += o.backward_ms;
                    }
                    for (a, b) in scalars.iter_mut().zip(o.scalars) {
                        *a += b;
                    }
                    approx_kl += o.approx_kl;
                    old_approx_kl += o.old_approx_kl;
                    clipfrac += o.clipfrac;
                    if scalars.iter().any(|x| !x.is_finite()) {
                        stats.refused =
                            Some(format!("non-finite loss {scalars:?} in epoch {epoch}"));
                        return Ok(stats);
                    }
                    grads = Some(match (grads, o.grads) {
                        (None, g) => g,
                        (Some(mut acc), g) => {
                            for (_, v) in &self.vars {
                                if let Some(b) = g.get(v.as_tensor()) {
                                    let sum = match acc.remove(v.as_tensor()) {
                                        Some(a) => (a + b)?,
                                        None => b.clone(),
                                    };
                                    acc.insert(v.as_tensor(), sum);
                                }
                            }
                            acc
                        }
                    });
                }
                let Some(mut grads) = grads else {
                    stats.refused = Some("empty minibatch".into());
                    return Ok(stats);
                };
                let t3 = Instant::now();
                let vars: Vec<Var> = self.vars.iter().map(|(_, v)| v.clone()).collect();
                let norm = match clip_grad_norm(&vars, &mut grads, cfg.max_grad_norm) {
                    Ok(nm) => nm,
                    Err(LearnerError::NonFinite { what }) => {
                        stats.refused = Some(format!("non-finite gradient: {what}"));
                        return Ok(stats);
                    }
                    Err(e) => return Err(e),
                };
                let sur = SurStats {
                    approx_kl,
                    old_approx_kl,
                    clipfrac,
                };
                if dry {
                    return Ok(stats);
                }
                self.opt.step(&grads)?;
                self.project_log_std()?;
                times.optimizer_step += ms(t3);
                stats.policy_loss += scalars[1];
                stats.value_loss += scalars[2];
                stats.entropy += scalars[3];
                stats.kl_ref += scalars[4];
                stats.approx_kl += sur.approx_kl;
                stats.old_approx_kl += sur.old_approx_kl;
                stats.clipfrac += sur.clipfrac;
                stats.grad_norm += norm;
                count += 1.0;
                if cfg.target_kl > 0.0 && sur.approx_kl > cfg.target_kl {
                    break 'epochs;
                }
            }
        }
        for v in [
            &mut stats.policy_loss,
            &mut stats.value_loss,
            &mut stats.entropy,
            &mut stats.kl_ref,
            &mut stats.approx_kl,
            &mut stats.old_approx_kl,
            &mut stats.clipfrac,
            &mut stats.grad_norm,
        ] {
            *v /= count.max(1.0);
        }
        Ok(stats)
    }
}

impl Learner {
    /// `f` over `items` on up to `update_shards` threads (contiguous runs of items per
    /// thread), results in item order.
    fn parallel_map<T: Sync, R: Send>(
        &self,
        items: &[T],
        f: impl Fn(&T) -> Result<R> + Sync,
    ) -> Result<Vec<R>> {
        use rayon::prelude::*;
        if self.cfg.update_shards <= 1 || items.len() <= 1 {
            return items.iter().map(&f).collect();
        }
        self.pool()?.install(|| items.par_iter().map(&f).collect())
    }

    /// The update's worker threads, `update_shards` of them, started on first use and kept
    /// (fresh threads per minibatch paid for new allocator heaps every time).
    fn pool(&self) -> Result<&rayon::ThreadPool> {
        if let Some(p) = self.pool.get() {
            return Ok(p);
        }
        let p = rayon::ThreadPoolBuilder::new()
            .num_threads(self.cfg.update_shards.max(1))
            .thread_name(|i| format!("update-{i}"))
            .build()
            .map_err(|e| LearnerError::config(format!("starting the update threads: {e}")))?;
        Ok(self.pool.get_or_init(|| p))
    }

    /// One shard of a minibatch: its rows' share (`rows / minibatch_rows`) of the combined
    /// loss, and that share's gradient. `adv_norm` is the whole minibatch's advantage mean
    /// and standard deviation.
    fn shard_step(
        &self,
        d: &Prepared,
        rows: &[u32],
        minibatch_rows: usize,
        adv_norm: Option<(f32, f32)>,
    ) -> Result<ShardOut> {
        let cfg = &self.cfg;
        let (n, od, sd, ad) = (
            self.spec.agents,
            self.spec.obs_dim,
            self.spec.state_dim,
            self.spec.action_dim,
        );
        let dev = Device::Cpu;
        let m = rows.len();
        let share = m as f64 / minibatch_rows.max(1) as f64;
        let ids = Tensor::from_slice(rows, m, &dev)?;
        let t0 = Instant::now();
        let obs = d.obs.index_select(&ids, 0)?.reshape(m * n * od)?;
        let state = d.state.index_select(&ids, 0)?.reshape(m * sd)?;
        let actions = d.actions.index_select(&ids, 0)?.reshape((m * n, ad))?;
        let old_logp = d.logp.index_select(&ids, 0)?.reshape(m * n)?;
        let weight = match &d.weight {
            Some(w) => Some(w.index_select(&ids, 0)?.reshape(m * n)?),
            None => None,
        };
        let mut adv = d.adv.index_select(&ids, 0)?.reshape(m * n)?;
        if let Some((mean, std)) = adv_norm {
            adv = adv.affine(
                1.0 / (f64::from(std) + 1e-8),
                -f64::from(mean) / (f64::from(std) + 1e-8),
            )?;
        }
        let inputs = self.model.actor.inputs(&obs)?;
        let dist = self.model.actor.dist(&inputs)?;
        let new_logp = dist.log_prob(&actions)?;
        let entropy = dist.entropy()?.mean_all()?;
        let sur = clipped_surrogate(&new_logp, &old_logp, &adv, cfg.clip_coef, weight.as_ref())?;
        let mut loss = (&sur.loss - (entropy.clone() * cfg.ent_coef as f64)?)?;
        let mut vloss = Tensor::new(0f32, &dev)?;
        if let Some(critic) = &self.model.critic {
            let new_v = critic.values(&obs, &state)?.reshape(m * n)?;
            let old_v = d.old_v.index_select(&ids, 0)?.reshape(m * n)?;
            let targets = d.targets.index_select(&ids, 0)?.reshape(m * n)?;
            vloss = value_loss(
                &new_v,
                &old_v,
                &targets,
                cfg.clip_vloss.then_some(cfg.clip_coef),
                (cfg.huber_delta > 0.0).then_some(cfg.huber_delta),
            )?;
            loss = (loss + (&vloss * cfg.vf_coef as f64)?)?;
        }
        let forward_ms = ms(t0);
        let mut kl_ref = Tensor::new(0f32, &dev)?;
        let mut ref_forward_ms = 0.0;
        if let Some(reference) = &self.reference {
            let t1 = Instant::now();
            let rd = reference.dist(&reference.inputs(&obs)?)?;
            ref_forward_ms = ms(t1);
            kl_ref = dist.kl(&rd)?.mean_all()?;
            loss = (loss + (&kl_ref * cfg.kl_coef as f64)?)?;
        }
        let t2 = Instant::now();
        let loss = (loss * share)?;
        let scalars =
            Tensor::stack(&[&loss, &sur.loss, &vloss, &entropy, &kl_ref], 0)?.to_vec1::<f32>()?;
        let mut out = ShardOut {
            scalars: [0.0; 5],
            approx_kl: sur.approx_kl * share as f32,
            old_approx_kl: sur.old_approx_kl * share as f32,
            clipfrac: sur.clipfrac * share as f32,
            grads: candle_core::backprop::GradStore::default(),
            forward_ms,
            ref_forward_ms,
            backward_ms: 0.0,
        };
        // The loss is already this shard's share; the reported terms are scaled here.
        out.scalars[0] = scalars[0];
        for (o, x) in out.scalars.iter_mut().zip(&scalars).skip(1) {
            *o = x * share as f32;
        }
        if out.scalars.iter().any(|x| !x.is_finite()) {
            return Ok(out);
        }
        out.grads = loss.backward()?;
        out.backward_ms = ms(t2);
        Ok(out)
    }
}

/// Fewest robot rows (env steps × robots) worth a shard of their own.
const MIN_SHARD_ROWS: usize = 256;

/// What one shard of a minibatch contributes: its share of the loss terms (combined loss,
/// policy, value, entropy, KL to the reference) and of the diagnostics, and its gradient.
struct ShardOut {
    scalars: [f32; 5],
    approx_kl: f32,
    old_approx_kl: f32,
    clipfrac: f32,
    grads: candle_core::backprop::GradStore,
    forward_ms: f64,
    ref_forward_ms: f64,
    backward_ms: f64,
}

/// A minibatch's surrogate diagnostics, summed over its shards.
struct SurStats {
    approx_kl: f32,
    old_approx_kl: f32,
    clipfrac: f32,
}

/// Value bounds a chunk must respect: what a behaviour policy on this scenario can produce,
/// with generous margins. A chunk outside them cannot be honest data and would only poison
/// the update (huge but finite rewards or observations make losses overflow).
#[derive(Clone, Debug, PartialEq)]
pub struct ChunkBounds {
    /// |team and per-robot reward| per step.
    pub max_abs_reward: f32,
    /// |observation| and |state| entries.
    pub max_abs_obs: f32,
    /// Behaviour log-probs must lie in `[min_logp, max_logp] × action_dim` (a density can
    /// exceed 1, but not by e^20 per dimension for any policy this learner trains).
    pub min_logp: f32,
    /// See `min_logp`.
    pub max_logp: f32,
    /// Normal actions are sampled unbounded and clipped by the env: they may leave the action
    /// box by at most `action_slack + action_sigmas × σ`, where σ is the std of the policy
    /// version that produced the chunk (the policy's mean may drift past the box by up to
    /// `action_slack`, and a sample lies within `action_sigmas` stds of its mean). Beta
    /// actions must stay inside the box (up to 1e-3).
    pub action_slack: f32,
    /// See `action_slack`: 8 stds, so an honest sample is refused with probability about
    /// 1e-15 per dimension.
    pub action_sigmas: f32,
}

impl Default for ChunkBounds {
    fn default() -> Self {
        Self {
            max_abs_reward: 1e3,
            max_abs_obs: 1e3,
            min_logp: -1e3,
            max_logp: 20.0,
            action_slack: 10.0,
            action_sigmas: 8.0,
        }
    }
}

/// Checks a chunk's shapes against the network spec, its grouping against the config, and its
/// internal consistency and finiteness ([`Trajectory::validate`]).
pub fn check_chunk(
    s: &NetSpec,
    cfg: &TrainConfig,
    t: &Trajectory,
) -> std::result::Result<(), String> {
    check_shape(s, cfg, t)?;
    t.validate()
}

/// The part of [`check_chunk`] that compares the chunk with the run: shapes and grouping.
fn check_shape(s: &NetSpec, cfg: &TrainConfig, t: &Trajectory) -> std::result::Result<(), String> {
    if t.agents != s.agents
        || t.obs_dim != s.obs_dim
        || t.state_dim != s.state_dim
        || t.action_dim != s.action_dim
    {
        return Err(format!(
            "shape mismatch: chunk has agents={} obs_dim={} state_dim={} action_dim={}, the run expects {} {} {} {} (scenario `{}`, hierarchy {})",
            t.agents,
            t.obs_dim,
            t.state_dim,
            t.action_dim,
            s.agents,
            s.obs_dim,
            s.state_dim,
            s.action_dim,
            cfg.scenario,
            cfg.hierarchy.kind
        ));
    }
    if cfg.algo.parts().grouped && t.group_size != cfg.group_size {
        return Err(format!(
            "group_size {} but the learner uses {}",
            t.group_size, cfg.group_size
        ));
    }
    if cfg.hierarchy.kind == HierarchyKind::Learned
        && cfg.hierarchy.high_reward == HighReward::Task
        && !t.high.rows.is_empty()
        && t.high.rewards.is_empty()
    {
        return Err(
            "high.rewards is empty: this run trains its high level on the task reward \
             (hierarchy.high_reward = task), which every chunk with high-level decisions must \
             carry (an actor built before the task reward sends none)"
                .into(),
        );
    }
    if cfg.hierarchy.teacher_weight() > 0.0 && !t.high.rows.is_empty() && t.high.teacher.is_empty()
    {
        return Err(
            "high.teacher is empty: this run trains its high level toward the scripted one \
             (hierarchy.teacher_coef > 0), which every chunk with high-level decisions must \
             carry"
                .into(),
        );
    }
    Ok(())
}

/// [`check_chunk`]'s comparison with the run plus the value bounds of [`ChunkBounds`], for
/// chunks from the wire (already validated by their conversion from the wire message).
///
/// `action_std` is the per-dimension std of the Normal policy version that produced the chunk
/// (`None` when unknown or for a Beta policy: the fixed slack alone applies).
pub fn check_chunk_bounded(
    s: &NetSpec,
    cfg: &TrainConfig,
    b: &ChunkBounds,
    action_std: Option<&[f32]>,
    t: &Trajectory,
) -> std::result::Result<(), String> {
    // `t` came from `TryFrom<pb::TrajectoryChunk>`, which ran `Trajectory::validate`: a
    // chunk is megabytes, and the learner's core checks it once more before training.
    check_shape(s, cfg, t)?;
    let over = |name: &str, v: &[f32], lim: f32| -> std::result::Result<(), String> {
        match boxpush_sim::trajectory::first_where(v, |x| x.abs() > lim) {
            Some(i) => Err(format!("{name}[{i}] = {} exceeds ±{lim}", v[i])),
            None => Ok(()),
        }
    };
    over("rewards", &t.rewards, b.max_abs_reward)?;
    over("agent_rewards", &t.agent_rewards, b.max_abs_reward)?;
    over("obs", &t.obs, b.max_abs_obs)?;
    over("state", &t.state, b.max_abs_obs)?;
    over("last_obs", &t.last_obs, b.max_abs_obs)?;
    over("last_state", &t.last_state, b.max_abs_obs)?;
    for bs in &t.bootstrap {
        over("bootstrap.obs", &bs.obs, b.max_abs_obs)?;
        over("bootstrap.state", &bs.state, b.max_abs_obs)?;
    }
    let a = t.action_dim as f32;
    let (lo, hi) = (b.min_logp * a, b.max_logp * a);
    if let Some(i) = boxpush_sim::trajectory::first_where(&t.logp, |x| x < lo || x > hi) {
        return Err(format!(
            "logp[{i}] = {} is outside [{lo}, {hi}]: no {}-dimensional {} policy gives that log-probability",
            t.logp[i], t.action_dim, cfg.dist
        ));
    }
    let slack: Vec<f32> = (0..s.action_dim)
        .map(|d| match cfg.dist {
            crate::dist::DistKind::Normal => {
                b.action_slack + b.action_sigmas * action_std.and_then(|v| v.get(d)).unwrap_or(&0.0)
            }
            crate::dist::DistKind::Beta => 1e-3,
        })
        .collect();
    for (k, x) in t.actions.iter().enumerate() {
        let d = k % s.action_dim;
        if *x < s.low[d] - slack[d] || *x > s.high[d] + slack[d] {
            return Err(format!(
                "actions[{k}] = {x} is outside [{}, {}] by more than {}{}",
                s.low[d],
                s.high[d],
                slack[d],
                match (cfg.dist, action_std.and_then(|v| v.get(d))) {
                    (crate::dist::DistKind::Normal, Some(sd)) => format!(
                        " ({} + {} stds of policy version {}, std {sd})",
                        b.action_slack, b.action_sigmas, t.policy_version
                    ),
                    _ => String::new(),
                }
            ));
        }
    }
    let h = &t.high;
    over("high.obs", &h.obs, b.max_abs_obs)?;
    over("high.last_obs", &h.last_obs, b.max_abs_obs)?;
    over("high.rewards", &h.rewards, b.max_abs_reward)?;
    let choices = (cfg.env.small_boxes + cfg.env.large_boxes + 1) as f32;
    let boxes = cfg.env.small_boxes + cfg.env.large_boxes;
    let own = h
        .dim
        .saturating_sub(boxes * boxpush_policy::hierarchy::HL_PER_BOX);
    for (name, v) in [("high.actions", &h.actions), ("high.teacher", &h.teacher)] {
        for (i, &x) in v.iter().enumerate() {
            if x < 0.0 || x >= choices || x.fract() != 0.0 {
                return Err(format!(
                    "{name}[{i}] = {x} is not one of the {choices} choices (a box index, or the number of boxes for none)",
                ));
            }
            // A box must be choosable (its flag in the decision's observation): the policy
            // masks the others out, and their log-probability is not a number to train on.
            let b = x as usize;
            let flag = own + b * boxpush_policy::hierarchy::HL_PER_BOX;
            if b < boxes && h.obs.get(i * h.dim + flag).is_some_and(|&f| f < 0.5) {
                return Err(format!(
                    "{name}[{i}] = {x} picks a box its decision's observation marks as not choosable"
                ));
            }
        }
    }
    if let Some(i) = boxpush_sim::trajectory::first_where(&h.logp, |x| x > 1e-4 || x < b.min_logp) {
        return Err(format!(
            "high.logp[{i}] = {} is outside [{}, 0]: a categorical choice has probability at most 1",
            h.logp[i], b.min_logp
        ));
    }
    for e in &t.episodes {
        if !e.ret.is_finite()
            || e.ret.abs() > b.max_abs_reward * e.length.max(1) as f32
            || !(0.0..=1.0).contains(&e.delivered_frac)
            || e.components.iter().any(|c| !c.is_finite())
        {
            return Err("an episode summary holds impossible values".into());
        }
    }
    Ok(())
}

/// A batch ready for minibatching: rows are env steps, columns robots.
struct Prepared {
    obs: Tensor,
    state: Tensor,
    actions: Tensor,
    /// Log-probs the update clips against: the proximal policy's with decoupled PPO, the
    /// behaviour policy's otherwise.
    logp: Tensor,
    /// Truncated importance weights π_prox / π_behaviour (decoupled PPO only).
    weight: Option<Tensor>,
    adv: Tensor,
    targets: Tensor,
    old_v: Tensor,
    idx: Vec<u32>,
    rows_valid: usize,
    ev: f32,
    lag_mean: f32,
    lag_max: u64,
    /// Per chunk, the observation moments of its valid rows (empty without normalisation).
    moments: Vec<Moments>,
    is_clipfrac: f32,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
