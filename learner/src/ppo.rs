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

use crate::advantage::{RunningMeanStd, gae, group_relative, tgrpo};
use crate::algo::{AdvantageKind, CriticKind};
use crate::config::TrainConfig;
use crate::error::{LearnerError, Result};
use crate::loss::{clip_grad_norm, clipped_surrogate, explained_variance, value_loss};
use crate::model::{Actor, Arch, Model, NetSpec, export, restore, snapshot};
use crate::optim::{Adam, AdamConfig};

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
    /// Learning rate used.
    pub learning_rate: f64,
    /// Epochs actually run (target_kl may stop early).
    pub epochs: usize,
    /// Samples (env steps) in the batch.
    pub samples: usize,
    /// Set when the update was refused (non-finite loss or gradient); weights were kept.
    pub refused: Option<String>,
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
    /// Updates applied.
    pub updates: u64,
    /// Version of the current weights (bumped by every applied update).
    pub version: u64,
    /// Env steps consumed.
    pub env_steps: u64,
    /// Consecutive refused updates.
    pub bad_updates: u32,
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
        let mut l = Self {
            cfg,
            spec,
            arch,
            model,
            vars,
            opt,
            reference: None,
            value_rms,
            updates: 0,
            version: 0,
            env_steps: 0,
            bad_updates: 0,
        };
        l.refresh_reference()?;
        Ok(l)
    }

    /// Safetensors bytes of the actor (what rollout workers load).
    pub fn actor_weights(&self) -> Result<Vec<u8>> {
        Ok(export(&self.model.varmap, "actor.")?)
    }

    /// Rebuilds the frozen reference policy from the current actor (KL term of GRPO/TGRPO).
    /// It is built on plain tensors, so no gradient is tracked through it.
    pub fn refresh_reference(&mut self) -> Result<()> {
        if self.cfg.kl_coef <= 0.0 {
            self.reference = None;
            return Ok(());
        }
        let mut ts: HashMap<String, Tensor> = HashMap::new();
        for (k, v) in &self.vars {
            if k.starts_with("actor.") {
                ts.insert(k.clone(), v.as_tensor().copy()?.detach());
            }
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
        let data = self.prepare(batch)?;
        times.advantages = ms(t0);
        let weights_before = snapshot(&self.vars)?;
        let opt_before = self.opt.state()?;
        let step_before = self.opt.step_count();
        let result = self.optimise(&data, &mut times);
        let stats = match result {
            Ok(s) if s.refused.is_none() => {
                self.bad_updates = 0;
                self.updates += 1;
                self.version += 1;
                self.env_steps += data.rows_valid as u64;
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
        if self.bad_updates > self.cfg.max_bad_updates {
            return Err(LearnerError::non_finite(format!(
                "{} consecutive updates were refused (last: {}); stopping",
                self.bad_updates,
                stats.refused.as_deref().unwrap_or("?")
            )));
        }
        Ok((stats, times))
    }

    fn rollback(&mut self, w: &[Tensor], opt: &[(String, Tensor)], _step: u64) -> Result<()> {
        restore(&self.vars, w)?;
        self.opt.load_state(opt.iter().map(|(k, v)| (k, v)))?;
        Ok(())
    }

    /// Flattens chunks into row-major tensors and computes advantages and returns.
    fn prepare(&mut self, batch: &[Trajectory]) -> Result<Prepared> {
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
        for t in batch {
            obs.extend_from_slice(&t.obs);
            state.extend_from_slice(&t.state);
            actions.extend_from_slice(&t.actions);
            logp.extend_from_slice(&t.logp);
            valid.extend_from_slice(&t.valid);
            let (a, v) = self.advantages(t)?;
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
            rms.update(&valid_ret)?;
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
        Ok(Prepared {
            obs: Tensor::from_vec(obs, (rows, n * od), &dev)?,
            state: Tensor::from_vec(state, (rows, sd), &dev)?,
            actions: Tensor::from_vec(actions, (rows, n * ad), &dev)?,
            logp: Tensor::from_vec(logp, (rows, n), &dev)?,
            adv: Tensor::from_vec(adv.clone(), (rows, n), &dev)?,
            targets: Tensor::from_vec(targets, (rows, n), &dev)?,
            old_v: Tensor::from_vec(old_v, (rows, n), &dev)?,
            rows_valid: idx.len(),
            idx,
            ev: explained_variance(&values, &returns),
        })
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
                // The team reward is every robot's reward; each robot is a GAE column.
                let rep = |x: &[f32]| -> Vec<f32> {
                    x.iter().flat_map(|r| std::iter::repeat_n(*r, n)).collect()
                };
                let repb = |x: &[bool]| -> Vec<bool> {
                    x.iter().flat_map(|r| std::iter::repeat_n(*r, n)).collect()
                };
                let (adv, _ret) = gae(
                    &rep(&t.rewards),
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
                // Per env: its episode's rewards over its valid steps (contiguous from t = 0).
                let episode = |env: usize| -> Vec<f32> {
                    (0..steps)
                        .filter(|&s| t.valid[s * e + env])
                        .map(|s| t.rewards[s * e + env])
                        .collect()
                };
                let mut adv = vec![0.0; steps * e * n];
                for group in 0..e / g {
                    let eps: Vec<Vec<f32>> = (group * g..(group + 1) * g).map(episode).collect();
                    let per_step: Vec<Vec<f32>> = if parts.advantage == AdvantageKind::GroupRelative
                    {
                        let returns: Vec<f32> = eps.iter().map(|r| r.iter().sum()).collect();
                        let a = group_relative(&returns);
                        eps.iter().zip(a).map(|(r, a)| vec![a; r.len()]).collect()
                    } else {
                        tgrpo(&eps, self.cfg.tgrpo_alpha1, self.cfg.tgrpo_alpha2)
                    };
                    for (k, env) in (group * g..(group + 1) * g).enumerate() {
                        let mut j = 0;
                        for s in 0..steps {
                            if t.valid[s * e + env] {
                                let a = per_step[k].get(j).copied().unwrap_or(0.0);
                                adv[(s * e + env) * n..(s * e + env + 1) * n].fill(a);
                                j += 1;
                            }
                        }
                    }
                }
                Ok((adv, vec![0.0; steps * e * n]))
            }
        }
    }

    /// Epochs × minibatches of the combined loss.
    fn optimise(&mut self, d: &Prepared, times: &mut PhaseTimes) -> Result<UpdateStats> {
        let cfg = self.cfg.clone();
        let (n, od, sd, ad) = (
            self.spec.agents,
            self.spec.obs_dim,
            self.spec.state_dim,
            self.spec.action_dim,
        );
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
            ..UpdateStats::default()
        };
        if d.idx.is_empty() {
            stats.refused = Some("empty batch".into());
            return Ok(stats);
        }
        let mb_size = d.idx.len().div_ceil(cfg.num_minibatches).max(1);
        let mut order = d.idx.clone();
        // The shuffle stream is a function of (seed, update), so a resumed run shuffles exactly
        // as the original would have, with no RNG state to checkpoint.
        let mut rng =
            ChaCha8Rng::seed_from_u64(crate::nets::derive_seed(cfg.seed ^ 0x1ea4, self.updates));
        let mut count = 0f32;
        let dev = Device::Cpu;
        'epochs: for epoch in 0..cfg.update_epochs {
            order.shuffle(&mut rng);
            stats.epochs = epoch + 1;
            for mb in order.chunks(mb_size) {
                let m = mb.len();
                let ids = Tensor::from_slice(mb, m, &dev)?;
                let t0 = Instant::now();
                let obs = d.obs.index_select(&ids, 0)?.reshape(m * n * od)?;
                let state = d.state.index_select(&ids, 0)?.reshape(m * sd)?;
                let actions = d.actions.index_select(&ids, 0)?.reshape((m * n, ad))?;
                let old_logp = d.logp.index_select(&ids, 0)?.reshape(m * n)?;
                let mut adv = d.adv.index_select(&ids, 0)?.reshape(m * n)?;
                if cfg.norm_adv && m * n > 1 {
                    // cleanrl normalises advantages per minibatch.
                    let mean = adv.mean_all()?;
                    let centered = adv.broadcast_sub(&mean)?;
                    let std = centered.sqr()?.mean_all()?.sqrt()?;
                    adv = centered.broadcast_div(&(std + 1e-8)?)?;
                }
                let inputs = self.model.actor.inputs(&obs)?;
                let dist = self.model.actor.dist(&inputs)?;
                let new_logp = dist.log_prob(&actions)?;
                let entropy = dist.entropy()?.mean_all()?;
                let sur = clipped_surrogate(&new_logp, &old_logp, &adv, cfg.clip_coef)?;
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
                times.forward += ms(t0);
                let mut kl_ref = Tensor::new(0f32, &dev)?;
                if let Some(reference) = &self.reference {
                    let t1 = Instant::now();
                    let rd = reference.dist(&reference.inputs(&obs)?)?;
                    times.ref_forward += ms(t1);
                    kl_ref = dist.kl(&rd)?.mean_all()?;
                    loss = (loss + (&kl_ref * cfg.kl_coef as f64)?)?;
                }
                let t2 = Instant::now();
                let scalars = Tensor::stack(&[&loss, &sur.loss, &vloss, &entropy, &kl_ref], 0)?
                    .to_vec1::<f32>()?;
                if scalars.iter().any(|x| !x.is_finite()) {
                    stats.refused = Some(format!("non-finite loss {scalars:?} in epoch {epoch}"));
                    return Ok(stats);
                }
                let mut grads = loss.backward()?;
                times.backward += ms(t2);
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
                self.opt.step(&grads)?;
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

/// Checks a chunk's shapes against the network spec, its grouping against the config, and its
/// internal consistency and finiteness ([`Trajectory::validate`]).
pub fn check_chunk(
    s: &NetSpec,
    cfg: &TrainConfig,
    t: &Trajectory,
) -> std::result::Result<(), String> {
    if t.agents != s.agents
        || t.obs_dim != s.obs_dim
        || t.state_dim != s.state_dim
        || t.action_dim != s.action_dim
    {
        return Err(format!(
            "shape mismatch: chunk has agents={} obs_dim={} state_dim={} action_dim={}, scenario expects {} {} {} {}",
            t.agents,
            t.obs_dim,
            t.state_dim,
            t.action_dim,
            s.agents,
            s.obs_dim,
            s.state_dim,
            s.action_dim
        ));
    }
    if cfg.algo.parts().grouped && t.group_size != cfg.group_size {
        return Err(format!(
            "group_size {} but the learner uses {}",
            t.group_size, cfg.group_size
        ));
    }
    t.validate()
}

/// A batch ready for minibatching: rows are env steps, columns robots.
struct Prepared {
    obs: Tensor,
    state: Tensor,
    actions: Tensor,
    logp: Tensor,
    adv: Tensor,
    targets: Tensor,
    old_v: Tensor,
    idx: Vec<u32>,
    rows_valid: usize,
    ev: f32,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
