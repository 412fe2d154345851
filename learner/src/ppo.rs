//! The one PPO update. Every algorithm runs through [`Learner::update`]; what differs is the
//! critic (if any), the advantage estimator ([`crate::advantage::AdvantageEstimator`]) and the
//! optional KL to a reference policy, all chosen by [`crate::algo::Parts`].
//!
//! - [`batch`]: the batch assembly (flattened chunks, advantages, value targets, decoupled
//!   PPO's proximal log-probs and importance weights).
//! - [`update`]: the epoch/minibatch loop, shared with the learned high level, and the
//!   low-level policy's loss.
//! - [`pool`]: the worker threads of advantages and minibatch shards.
//!
//! Implementation details follow cleanrl's `ppo_continuous_action.py` (named in comments),
//! with MAPPO's value normalisation (Yu et al. 2022, "The Surprising Effectiveness of PPO in
//! Cooperative Multi-Agent Games") and GRPO/TGRPO's group-relative advantages.

mod batch;
pub mod pool;
pub mod update;

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use serde::Serialize;

use boxpush_policy::model::{
    Actor, Arch, NetSpec, OBS_NORM_INV_STD, OBS_NORM_MEAN, named_vars, restore, snapshot,
};
use boxpush_policy::obs_norm::{Moments, NormLayout, ObsStats};
use boxpush_sim::Trajectory;

use crate::advantage::{AdvantageEstimator, RunningMeanStd, estimator};
use crate::algo::{AdvantageKind, CriticKind};
use crate::config::TrainConfig;
use crate::critic::Model;
use crate::error::{LearnerError, Result};
use crate::optim::{Adam, AdamConfig};
use pool::Pool;
use update::{Epochs, PolicyObjective, run_epochs};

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
    pub high: Option<crate::high_level::HighStats>,
}

/// The update's phases, milliseconds.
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

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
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
    estimator: Box<dyn AdvantageEstimator>,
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
    pub high: Option<crate::high_level::HighLearner>,
    /// Whether more than `max_bad_updates` refused updates in a row end the run (an error).
    /// Inline training stops a diverging run; the learner process never stops because of
    /// data a peer sent (it drops the culprits instead).
    pub stop_on_bad_updates: bool,
    /// The share of the run's wall-time budget (`run.max_wall_secs`) already used, set by the
    /// trainer before each update; the annealed learning rate follows whichever of it and the
    /// share of the step budget is further along.
    pub wall_frac: f64,
    pool: Pool,
}

impl Learner {
    /// A freshly initialised learner.
    pub fn new(cfg: TrainConfig, spec: NetSpec) -> Result<Self> {
        let arch = cfg.arch();
        let parts = cfg.algo.parts();
        let model = Model::new(&arch, parts.critic, &spec)?;
        let vars = model.named_vars();
        let opt = Adam::new(
            vars.clone(),
            AdamConfig {
                lr: cfg.ppo.learning_rate,
                ..AdamConfig::default()
            },
        )?;
        let value_rms = (cfg.ppo.value_norm && parts.critic != CriticKind::None)
            .then(|| RunningMeanStd::new(1));
        let ret_rms = (cfg.ppo.reward_scale && parts.advantage == AdvantageKind::Gae)
            .then(|| RunningMeanStd::new(1));
        let norm_layout = if cfg.model.obs_norm {
            Some(NormLayout::new(&spec.structure, spec.obs_dim)?)
        } else {
            None
        };
        let obs_stats = norm_layout.as_ref().map(|l| ObsStats::new(l.slots));
        let high = {
            let (scenario, _) = cfg.rollout().scenario()?;
            crate::high_level::HighLearner::new(&cfg, scenario.spec())?
        };
        let mut l = Self {
            estimator: estimator(parts.advantage, &cfg.ppo),
            pool: Pool::new(cfg.ppo.update_shards),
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
            wall_frac: 0.0,
            stage: 0,
            high,
        };
        l.refresh_reference()?;
        Ok(l)
    }

    /// Safetensors bytes of what rollout workers load: the actor's tensors (observation
    /// statistics included) and, with a learned hierarchy, the high level's policy.
    pub fn actor_weights(&self) -> Result<Vec<u8>> {
        let mut tensors: Vec<(String, Tensor)> = named_vars(&self.model.varmap, "actor.")
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect();
        if let Some(h) = &self.high {
            tensors.extend(
                named_vars(&h.varmap, "hl.actor.")
                    .into_iter()
                    .map(|(k, v)| (k, v.as_tensor().clone())),
            );
        }
        Ok(safetensors::tensor::serialize(tensors, None)?)
    }

    /// The Normal policy's per-dimension std (`exp` of its state-independent `actor.log_std`),
    /// or `None` for a Beta policy. Admission bounds a chunk's actions by the std of the
    /// version that produced them.
    pub fn action_std(&self) -> Result<Option<Vec<f32>>> {
        match self.log_std_var() {
            Some(v) => Ok(Some(
                boxpush_policy::model::capped_log_std(v.as_tensor(), self.cfg.model.max_log_std)?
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

    /// Rebuilds the frozen reference policy from the current actor (KL term of GRPO/TGRPO).
    /// It is built on plain tensors, so no gradient is tracked through it.
    pub fn refresh_reference(&mut self) -> Result<()> {
        if self.cfg.ppo.kl_coef <= 0.0 {
            self.reference = None;
            return Ok(());
        }
        // Every actor tensor, observation statistics included (they are not in `vars`).
        let mut ts: HashMap<String, Tensor> = HashMap::new();
        for (k, v) in named_vars(&self.model.varmap, "actor.") {
            ts.insert(k, v.as_tensor().copy()?.detach());
        }
        let vb = VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu);
        self.reference = Some(Actor::new(vb.pp("actor"), &self.arch, &self.spec)?);
        Ok(())
    }

    /// One update on `batch` (chunks from this run's own workers, or admitted by the
    /// server). On a non-finite loss or gradient the whole update is rolled back (weights and
    /// optimiser state) and `refused` says why.
    pub fn update(&mut self, batch: &[Trajectory]) -> Result<(UpdateStats, PhaseTimes)> {
        let mut times = PhaseTimes::default();
        let t0 = Instant::now();
        let data = self.prepare(batch, true)?;
        times.advantages = ms(t0);
        let weights_before = snapshot(&self.vars)?;
        let opt_before = self.opt.state()?;
        let result = self.optimise(&data, &mut times, false);
        let stats = match result {
            Ok(mut s) if s.refused.is_none() => {
                self.bad_updates = 0;
                self.updates += 1;
                self.version += 1;
                self.env_steps += data.idx.len() as u64;
                // The statistics move after the update, so the update itself saw observations
                // normalised exactly as the behaviour policy did.
                self.merge_obs_stats(&data.moments)?;
                // Both levels step at the same annealed rate: a high level still learning at
                // the full rate while the low level it drives has frozen drifts
                // (docs/results.md, "The learned high level at three budgets").
                let teacher = self.cfg.hierarchy.teacher_coef_at(self.progress());
                if let Some(h) = self.high.as_mut() {
                    let seed = crate::nets::derive_seed(self.cfg.seed ^ 0x4819, self.updates);
                    let lr = s.learning_rate * f64::from(self.cfg.hierarchy.lr_scale);
                    s.high = Some(h.update(batch, &self.cfg, seed, teacher, lr)?);
                }
                if self.reference.is_some()
                    && self
                        .updates
                        .is_multiple_of(self.cfg.ppo.ref_update_interval.max(1))
                {
                    self.refresh_reference()?;
                }
                s
            }
            Ok(mut s) => {
                self.rollback(&weights_before, &opt_before)?;
                self.bad_updates += 1;
                tracing::warn!(
                    reason = s.refused.as_deref().unwrap_or(""),
                    "update refused; previous weights kept"
                );
                s.refused.get_or_insert_with(String::new);
                s
            }
            Err(e) => {
                self.rollback(&weights_before, &opt_before)?;
                self.bad_updates += 1;
                tracing::warn!(error = %e, "update failed; previous weights kept");
                UpdateStats {
                    refused: Some(e.to_string()),
                    ..UpdateStats::default()
                }
            }
        };
        if self.stop_on_bad_updates && self.bad_updates > self.cfg.run.max_bad_updates {
            return Err(LearnerError::Diverged {
                count: self.bad_updates,
                last: stats.refused.clone().unwrap_or_default(),
            });
        }
        Ok((stats, times))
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
        let (mean, inv) = stats.affine(layout, f64::from(self.cfg.model.obs_norm_min_std));
        let data = self
            .model
            .varmap
            .data()
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        for (name, values) in [(OBS_NORM_MEAN, mean), (OBS_NORM_INV_STD, inv)] {
            let key = format!("actor.{name}");
            let var = data.get(&key).ok_or_else(|| LearnerError::MissingTensor {
                path: "the model".into(),
                tensor: key.clone(),
            })?;
            var.set(&Tensor::from_vec(values, self.spec.obs_dim, &Device::Cpu)?)?;
        }
        Ok(())
    }

    fn rollback(&mut self, w: &[Tensor], opt: &[(String, Tensor)]) -> Result<()> {
        restore(&self.vars, w)?;
        self.opt.load_state(opt.iter().map(|(k, v)| (k, v)))?;
        Ok(())
    }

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

    /// The learning rate of the next update: cleanrl's `anneal_lr` decays it linearly to 0
    /// over the planned number of updates, or, when the wall-time budget will end the run
    /// first, over that budget ([`Learner::wall_frac`]): a run the cap stops still ends at a
    /// rate of 0. Only such a run depends on the machine's speed; a run its step budget ends is
    /// the same on every machine.
    pub fn learning_rate(&self) -> f64 {
        let cfg = &self.cfg;
        if cfg.ppo.anneal_lr {
            cfg.ppo.learning_rate * (1.0 - self.progress())
        } else {
            cfg.ppo.learning_rate
        }
    }

    /// How far the run is through its budget, from 0 to 1: the share of its planned updates
    /// done, or of its wall-time budget when that is further ([`Learner::wall_frac`]). The
    /// annealed learning rate and the fading teacher of a learned high level both follow it.
    pub fn progress(&self) -> f64 {
        let cfg = &self.cfg;
        let total_updates = (cfg.run.total_timesteps / cfg.batch_env_steps().max(1) as u64).max(1);
        (self.updates as f64 / total_updates as f64)
            .max(self.wall_frac)
            .clamp(0.0, 1.0)
    }

    /// Epochs × minibatches of the combined loss ([`run_epochs`] over the low level's
    /// objective). With `dry`, one pass over the whole batch computes the loss and gradient
    /// and checks them, without stepping.
    fn optimise(
        &mut self,
        d: &batch::Prepared,
        times: &mut PhaseTimes,
        dry: bool,
    ) -> Result<UpdateStats> {
        let lr = self.learning_rate();
        self.opt.set_lr(lr);
        let mut stats = UpdateStats {
            learning_rate: lr,
            samples: d.idx.len(),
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
        let p = &self.cfg.ppo;
        let epochs = Epochs {
            update_epochs: p.update_epochs,
            num_minibatches: p.num_minibatches,
            max_grad_norm: p.max_grad_norm,
            target_kl: p.target_kl,
            // The shuffle stream is a function of (seed, update), so a resumed run shuffles
            // exactly as the original would have, with no RNG state to checkpoint.
            seed: crate::nets::derive_seed(self.cfg.seed ^ 0x1ea4, self.updates),
            dry,
        };
        let vars: Vec<Var> = self.vars.iter().map(|(_, v)| v.clone()).collect();
        let obj = PolicyObjective {
            cfg: &self.cfg,
            spec: &self.spec,
            model: &self.model,
            reference: self.reference.as_ref(),
            vars: &vars,
            pool: &self.pool,
            data: d,
        };
        let max_log_std = self.cfg.model.max_log_std;
        let log_std = self.log_std_var();
        let out = run_epochs(&obj, &d.idx, &vars, &mut self.opt, &epochs, times, || {
            project_log_std(log_std.as_ref(), max_log_std)
        })?;
        stats.epochs = out.epochs;
        if out.refused.is_some() {
            stats.refused = out.refused;
            return Ok(stats);
        }
        if let [policy, value, entropy, kl_ref, old_kl, clipfrac] = out.terms[..] {
            stats.policy_loss = policy;
            stats.value_loss = value;
            stats.entropy = entropy;
            stats.kl_ref = kl_ref;
            stats.old_approx_kl = old_kl;
            stats.clipfrac = clipfrac;
        }
        stats.approx_kl = out.approx_kl;
        stats.grad_norm = out.grad_norm;
        Ok(stats)
    }
}

/// Projects the Normal's log-std parameter back under `max_log_std` after a step: the
/// forward pass caps it too, but a parameter left above the cap would get no gradient and
/// hold the std at the cap for good. A no-op at the default cap (20), which never binds.
fn project_log_std(log_std: Option<&Var>, max: f32) -> Result<()> {
    if max >= boxpush_policy::model::default_max_log_std() {
        return Ok(());
    }
    if let Some(v) = log_std {
        v.set(&boxpush_policy::model::capped_log_std(v.as_tensor(), max)?)?;
    }
    Ok(())
}
