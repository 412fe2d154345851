//! The learned high level of the hierarchy (`hierarchy = learned`, the second step of the
//! box-pushing study's plan): a categorical policy choosing each robot's box, trained by the
//! PPO core's losses and its one epoch/minibatch loop ([`crate::ppo::update::run_epochs`]) on
//! the semi-MDP of its decisions.
//!
//! A decision is taken for all robots of an env at once (at an episode's start, after a
//! delivery, when a box is lost from view, and every `decide_every` steps) and holds until
//! the next one: each is an *option* whose reward is the discounted task reward it collected
//! ([`semi_mdp_gae`]): the team reward without the low level's shaping terms
//! (`hierarchy.high_reward = task`; `team` keeps them), or each robot's own share of it, the
//! task terms of the box it was sent to (`target`). The approach shaping re-bases when a
//! robot's box changes, so a high level paid with it learned to switch boxes for the reward
//! (docs/results.md). A lone choice of a large box brings a partner
//! (`hierarchy.pair_large`, [`Hierarchy::pair_up`]); the partner's overridden choice is masked
//! out of the surrogate. The high level has its own local critic (on its observation), its own
//! Adam, and value normalisation; its update uses the clipped surrogate, value loss, entropy
//! bonus, gradient clipping and decoupled-PPO importance weights of the low level's update
//! (`crate::loss`), on the decisions of the same batch, and the same loop.

use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use serde::Serialize;

use boxpush_policy::hierarchy::{Hierarchy, HighReward};
use boxpush_policy::model::{
    HL_ACTOR, HighLevelActor, NetSpec, Trunk, high_level_arch, high_level_spec, named_vars,
};
use boxpush_sim::{EnvSpec, Trajectory};

use crate::advantage::{RunningMeanStd, semi_mdp_gae};
use crate::config::TrainConfig;
use crate::error::{LearnerError, Result};
use crate::loss::{clipped_surrogate, value_loss};
use crate::optim::{Adam, AdamConfig};
use crate::ppo::PhaseTimes;
use crate::ppo::update::{
    Epochs, Minibatch, Objective, advantage_moments, normalize_with, run_epochs,
};

/// The rewards of robot `robot` in env `env` over `steps` steps: from `[T, E, N]` where
/// `per_robot`, else from `[T, E]`, shared by the env's `n` robots.
fn option_rewards(
    reward: &[f32],
    per_robot: bool,
    steps: usize,
    envs: usize,
    n: usize,
    env: usize,
    robot: usize,
) -> Vec<f32> {
    (0..steps)
        .map(|s| {
            if per_robot {
                reward[(s * envs + env) * n + robot]
            } else {
                reward[s * envs + env]
            }
        })
        .collect()
}

/// Variable prefix of the high level's critic.
pub const HL_CRITIC: &str = "hl.critic";

/// Diagnostics of one high-level update.
#[derive(Clone, Debug, Default, Serialize)]
pub struct HighStats {
    /// Decisions (robot choices) trained on.
    pub decisions: usize,
    /// Clipped surrogate loss.
    pub policy_loss: f32,
    /// Value loss.
    pub value_loss: f32,
    /// Mean entropy of the choices.
    pub entropy: f32,
    /// k3 KL estimate to the proximal policy.
    pub approx_kl: f32,
    /// Fraction of ratios outside the clip range.
    pub clipfrac: f32,
    /// Mean option length (steps).
    pub option_len: f32,
    /// Fraction of choices that were "none".
    pub none_frac: f32,
    /// Fraction of choices overridden to complete a pair (`hierarchy.pair_large`).
    pub forced_frac: f32,
    /// The imitation weight this update used (`hierarchy.teacher_coef`, decayed).
    pub teacher_coef: f32,
    /// The step size this update used: the low level's, annealed on the same schedule.
    pub learning_rate: f64,
    /// Mean cross-entropy of the policy to the scripted assigner's choices (0 without a
    /// teacher).
    pub teacher_ce: f32,
    /// Fraction of the sampled (not forced) choices that matched the scripted assigner's.
    pub teacher_agree: f32,
}

/// The high level's networks, optimiser and statistics.
pub struct HighLearner {
    /// `hl.actor.*` and `hl.critic.*`.
    pub varmap: VarMap,
    /// The policy (what actors run).
    pub actor: HighLevelActor,
    critic: Trunk,
    vars: Vec<(String, Var)>,
    /// Optimiser.
    pub opt: Adam,
    /// Value normalisation.
    pub value_rms: RunningMeanStd,
    spec: NetSpec,
    none: usize,
}

impl HighLearner {
    /// The high level of `cfg`, or `None` unless `hierarchy.kind` is `learned`.
    pub fn new(cfg: &TrainConfig, env: &EnvSpec) -> Result<Option<Self>> {
        if cfg.hierarchy.kind != boxpush_policy::hierarchy::HierarchyKind::Learned {
            return Ok(None);
        }
        // The costs the rollout workers sample with (`for_training`), so that its prior scores
        // their choices as they did.
        let h = Hierarchy::new(&cfg.hierarchy.for_training(), env)?.ok_or_else(|| {
            LearnerError::invalid("hierarchy.kind", "a learned hierarchy needs its layer")
        })?;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let arch = cfg.arch();
        let actor = HighLevelActor::new(vb.pp(HL_ACTOR), &arch, &h)?;
        let spec = high_level_spec(&h);
        let critic = Trunk::new(vb.pp(HL_CRITIC), &high_level_arch(&arch), &spec, 0, 1, 1.0)?;
        let vars = named_vars(&varmap, "");
        let opt = Adam::new(
            vars.clone(),
            AdamConfig {
                lr: cfg.ppo.learning_rate,
                ..AdamConfig::default()
            },
        )?;
        Ok(Some(Self {
            varmap,
            actor,
            critic,
            vars,
            opt,
            value_rms: RunningMeanStd::new(1),
            spec,
            none: h.hl_choices() - 1,
        }))
    }

    fn values(&self, obs: &Tensor) -> Result<Tensor> {
        values(&self.critic, &self.spec, obs)
    }

    /// One PPO update on the decisions in `batch` (chunks already checked), at step size
    /// `lr` (the low level's rate for the same update, so that both levels anneal together).
    /// Non-finite values leave the weights as they were and report nothing.
    pub fn update(
        &mut self,
        batch: &[Trajectory],
        cfg: &TrainConfig,
        seed: u64,
        teacher_coef: f32,
        lr: f64,
    ) -> Result<HighStats> {
        let n = self.spec.agents;
        let hd = self.spec.obs_dim;
        let dev = Device::Cpu;
        // Values of every decision and every chunk end, in one pass each.
        let mut obs_all = Vec::new();
        let mut act_all = Vec::new();
        let mut logp_all = Vec::new();
        let mut adv_all = Vec::new();
        let mut ret_all = Vec::new();
        // 1 where the robot's own draw took effect, 0 where it was forced (no policy gradient).
        let mut free_all = Vec::new();
        // The scripted assigner's choices, where the chunks carry them (all or none do when a
        // teacher is on: admission checks it).
        let mut teacher_all = Vec::new();
        let mut option_steps = 0usize;
        for t in batch {
            let h = &t.high;
            if h.dim != hd || h.rows.is_empty() {
                continue;
            }
            let d = h.rows.len();
            let v = self.denorm(
                self.values(&Tensor::from_slice(&h.obs, d * n * hd, &dev)?)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            )?;
            let last = self.denorm(
                self.values(&Tensor::from_slice(&h.last_obs, t.envs * n * hd, &dev)?)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            )?;
            let e_n = t.envs;
            // A chunk with decisions carries the task reward whenever the config asks for it
            // (admission refuses one that does not). `per_robot`: one value per robot and
            // step (`[T, E, N]`), else one per step shared by the env's robots (`[T, E]`).
            let (reward, per_robot) = match cfg.hierarchy.high_reward {
                HighReward::Task if h.rewards.len() == t.rewards.len() => (&h.rewards, false),
                HighReward::Task => {
                    return Err(LearnerError::shape(
                        "high.rewards (hierarchy.high_reward = task)",
                        t.rewards.len(),
                        h.rewards.len(),
                    ));
                }
                HighReward::Target if h.robot_rewards.len() == t.rewards.len() * n => {
                    (&h.robot_rewards, true)
                }
                HighReward::Target => {
                    return Err(LearnerError::shape(
                        "high.robot_rewards (hierarchy.high_reward = target)",
                        t.rewards.len() * n,
                        h.robot_rewards.len(),
                    ));
                }
                HighReward::Team => (&t.rewards, false),
            };
            let mut adv = vec![0f32; d * n];
            let mut ret = vec![0f32; d * n];
            for env in 0..e_n {
                let ks: Vec<usize> = (0..d)
                    .filter(|&k| h.rows[k] as usize % e_n == env)
                    .collect();
                if ks.is_empty() {
                    continue;
                }
                let steps: Vec<usize> = ks.iter().map(|&k| h.rows[k] as usize / e_n).collect();
                let done: Vec<bool> = (0..t.steps)
                    .map(|s| t.terminated[s * e_n + env] || t.truncated[s * e_n + env])
                    .collect();
                option_steps += t.steps - steps[0];
                for robot in 0..n {
                    let rewards = option_rewards(reward, per_robot, t.steps, e_n, n, env, robot);
                    let vals: Vec<f32> = ks.iter().map(|&k| v[k * n + robot]).collect();
                    let (a, r) = semi_mdp_gae(
                        &rewards,
                        &done,
                        &steps,
                        &vals,
                        last[env * n + robot],
                        cfg.ppo.gamma,
                        cfg.ppo.gae_lambda,
                    )?;
                    for (j, &k) in ks.iter().enumerate() {
                        adv[k * n + robot] = a[j];
                        ret[k * n + robot] = r[j];
                    }
                }
            }
            obs_all.extend_from_slice(&h.obs);
            act_all.extend_from_slice(&h.actions);
            logp_all.extend_from_slice(&h.logp);
            if h.forced.is_empty() {
                free_all.extend(std::iter::repeat_n(1f32, d * n));
            } else {
                free_all.extend(h.forced.iter().map(|&f| if f { 0f32 } else { 1.0 }));
            }
            teacher_all.extend_from_slice(&h.teacher);
            adv_all.extend(adv);
            ret_all.extend(ret);
        }
        let rows = act_all.len() / n.max(1);
        let mut stats = HighStats {
            decisions: act_all.len(),
            ..HighStats::default()
        };
        if rows == 0 {
            return Ok(stats);
        }
        stats.option_len = option_steps as f32 / rows as f32;
        stats.none_frac = act_all.iter().filter(|a| **a as usize == self.none).count() as f32
            / act_all.len() as f32;
        stats.forced_frac =
            free_all.iter().filter(|f| **f == 0.0).count() as f32 / free_all.len() as f32;
        let teacher = if teacher_coef > 0.0 && teacher_all.len() == act_all.len() {
            let (agree, free) = act_all
                .iter()
                .zip(&teacher_all)
                .zip(&free_all)
                .filter(|(_, f)| **f > 0.0)
                .fold((0usize, 0usize), |(a, n), ((x, t), _)| {
                    (a + usize::from(x == t), n + 1)
                });
            stats.teacher_agree = agree as f32 / free.max(1) as f32;
            stats.teacher_coef = teacher_coef;
            Some(Tensor::from_vec(teacher_all, (rows, n), &dev)?)
        } else {
            None
        };
        if ret_all.iter().chain(&adv_all).any(|x| !x.is_finite()) {
            tracing::warn!("high-level advantages are not finite; update skipped");
            return Ok(stats);
        }
        let old_v = {
            let mut v: Vec<f32> = ret_all.iter().zip(&adv_all).map(|(r, a)| r - a).collect();
            self.value_rms.update(&ret_all)?;
            self.value_rms.normalize(&mut v)?;
            v
        };
        let mut targets = ret_all.clone();
        self.value_rms.normalize(&mut targets)?;
        let obs = Tensor::from_vec(obs_all, (rows, n * hd), &dev)?;
        let actions = Tensor::from_vec(act_all, (rows, n), &dev)?;
        let behaviour = Tensor::from_vec(logp_all, (rows, n), &dev)?;
        let prox = {
            let d = self.actor.dist(&obs.reshape(rows * n * hd)?)?;
            d.log_prob(&actions.reshape((rows * n, 1))?)?
                .detach()
                .reshape((rows, n))?
        };
        let free = Tensor::from_vec(free_all, (rows, n), &dev)?;
        let weight = ((&prox - &behaviour)?
            .exp()?
            .clamp(0.0, f64::from(cfg.ppo.is_clip))?
            * free)?;
        let obj = HighObjective {
            actor: &self.actor,
            critic: &self.critic,
            spec: &self.spec,
            obs: &obs,
            actions: &actions,
            prox: &prox,
            weight: &weight,
            adv: &Tensor::from_vec(adv_all, (rows, n), &dev)?,
            targets: &Tensor::from_vec(targets, (rows, n), &dev)?,
            old_v: &Tensor::from_vec(old_v, (rows, n), &dev)?,
            teacher: teacher.as_ref(),
            teacher_coef,
            cfg,
        };
        let weights_before = boxpush_policy::model::snapshot(&self.vars)?;
        let opt_before = self.opt.state()?;
        self.opt.set_lr(lr);
        stats.learning_rate = lr;
        let order: Vec<u32> = (0..rows as u32).collect();
        let vars: Vec<Var> = self.vars.iter().map(|(_, v)| v.clone()).collect();
        let epochs = Epochs {
            update_epochs: cfg.ppo.update_epochs,
            num_minibatches: cfg.ppo.num_minibatches,
            max_grad_norm: cfg.ppo.max_grad_norm,
            target_kl: 0.0,
            seed,
            dry: false,
        };
        let mut times = PhaseTimes::default();
        let out = run_epochs(
            &obj,
            &order,
            &vars,
            &mut self.opt,
            &epochs,
            &mut times,
            || Ok(()),
        )?;
        if let Some(why) = out.refused {
            boxpush_policy::model::restore(&self.vars, &weights_before)?;
            self.opt
                .load_state(opt_before.iter().map(|(k, v)| (k, v)))?;
            tracing::warn!(reason = %why, "high-level update went non-finite; weights kept");
            return Ok(HighStats::default());
        }
        if let [policy, value, entropy, ce, clipfrac] = out.terms[..] {
            stats.policy_loss = policy;
            stats.value_loss = value;
            stats.entropy = entropy;
            stats.teacher_ce = ce;
            stats.clipfrac = clipfrac;
        }
        stats.approx_kl = out.approx_kl;
        Ok(stats)
    }

    fn denorm(&self, mut v: Vec<f32>) -> Result<Vec<f32>> {
        self.value_rms.denormalize(&mut v)?;
        Ok(v)
    }

    /// Trainable variables (for checkpoints).
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        named_vars(&self.varmap, "")
    }
}

/// The high level's critic: a value per robot from its decision observation.
fn values(critic: &Trunk, spec: &NetSpec, obs: &Tensor) -> Result<Tensor> {
    let x = obs.reshape(((), spec.agents, spec.obs_dim))?;
    let pos = x.narrow(2, 0, 2)?;
    Ok(critic.forward(&x, None, &pos, &pos)?.squeeze(D::Minus1)?)
}

/// The high level's PPO loss over its decisions: clipped surrogate (forced choices weighted
/// 0), entropy bonus, value loss, and the cross-entropy to the scripted teacher's choices.
struct HighObjective<'a> {
    actor: &'a HighLevelActor,
    critic: &'a Trunk,
    spec: &'a NetSpec,
    obs: &'a Tensor,
    actions: &'a Tensor,
    prox: &'a Tensor,
    weight: &'a Tensor,
    adv: &'a Tensor,
    targets: &'a Tensor,
    old_v: &'a Tensor,
    teacher: Option<&'a Tensor>,
    teacher_coef: f32,
    cfg: &'a TrainConfig,
}

impl Objective for HighObjective<'_> {
    fn minibatch(&self, ids: &[u32], _epoch: usize, _: &mut PhaseTimes) -> Result<Minibatch> {
        let (n, hd) = (self.spec.agents, self.spec.obs_dim);
        let dev = Device::Cpu;
        let m = ids.len();
        let ix = Tensor::from_slice(ids, m, &dev)?;
        let o = self.obs.index_select(&ix, 0)?.reshape(m * n * hd)?;
        let a = self.actions.index_select(&ix, 0)?.reshape((m * n, 1))?;
        let old = self.prox.index_select(&ix, 0)?.reshape(m * n)?;
        let w = self.weight.index_select(&ix, 0)?.reshape(m * n)?;
        let mut ad = self.adv.index_select(&ix, 0)?.reshape(m * n)?;
        if let Some(stats) = advantage_moments(&ad)? {
            ad = normalize_with(&ad, stats)?;
        }
        let dist = self.actor.dist(&o)?;
        let new_logp = dist.log_prob(&a)?;
        let entropy = dist.entropy()?.mean_all()?;
        let p = &self.cfg.ppo;
        let sur = clipped_surrogate(&new_logp, &old, &ad, p.clip_coef, Some(&w))?;
        let nv = values(self.critic, self.spec, &o)?.reshape(m * n)?;
        let vl = value_loss(
            &nv,
            &self.old_v.index_select(&ix, 0)?.reshape(m * n)?,
            &self.targets.index_select(&ix, 0)?.reshape(m * n)?,
            None,
            None,
        )?;
        let mut loss = ((&sur.loss - (&entropy * f64::from(self.cfg.hierarchy.ent_coef))?)?
            + (&vl * f64::from(p.vf_coef))?)?;
        // Kickstarting: the cross-entropy to the scripted choice, every robot's.
        let ce = match self.teacher {
            Some(t) => {
                let t = t.index_select(&ix, 0)?.reshape((m * n, 1))?;
                let ce = dist.log_prob(&t)?.mean_all()?.neg()?;
                loss = (loss + (&ce * f64::from(self.teacher_coef))?)?;
                ce
            }
            None => Tensor::zeros((), DType::F32, &dev)?,
        };
        let scalars =
            Tensor::stack(&[&loss, &sur.loss, &vl, &entropy, &ce], 0)?.to_vec1::<f32>()?;
        if scalars.iter().any(|x| !x.is_finite()) {
            return Ok(Minibatch::Refused(format!(
                "non-finite high-level loss {scalars:?}"
            )));
        }
        Ok(Minibatch::Grads {
            grads: loss.backward()?,
            terms: vec![scalars[1], scalars[2], scalars[3], scalars[4], sur.clipfrac],
            approx_kl: sur.approx_kl,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::option_rewards;

    /// By hand: 2 steps, 2 envs, 3 robots. Row-major `[T, E, N]` puts step s, env e, robot r
    /// at (s·2 + e)·3 + r; shared `[T, E]` puts step s, env e at s·2 + e.
    #[test]
    fn each_robot_reads_its_own_rewards_or_the_envs() {
        let per: Vec<f32> = (0..12).map(|i| i as f32).collect();
        assert_eq!(option_rewards(&per, true, 2, 2, 3, 1, 2), [5.0, 11.0]);
        assert_eq!(option_rewards(&per, true, 2, 2, 3, 0, 1), [1.0, 7.0]);
        let shared = [10.0, 20.0, 30.0, 40.0];
        assert_eq!(option_rewards(&shared, false, 2, 2, 3, 1, 2), [20.0, 40.0]);
        assert_eq!(option_rewards(&shared, false, 2, 2, 3, 0, 0), [10.0, 30.0]);
    }
}
