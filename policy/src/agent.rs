//! The whole policy as one thing: observations in, actions out.
//!
//! An [`Agent`] is the low-level actor plus, when the run has one, the box-assignment layer
//! ([`crate::hierarchy`]). Rollout workers, `eval` and `Policy.Act` all act through it, so a
//! hierarchical policy behaves the same wherever it runs. The assignment of each env is a
//! [`Plan`] the caller keeps between steps (rollouts keep one per env; `Policy.Act` clients may
//! send the one they were given back).

use boxpush_sim::EnvSpec;
use rand::Rng;

use crate::error::{PolicyError, Result};
use crate::hierarchy::{Hierarchy, HierarchyConfig, HierarchyKind, Plan, TARGET_DIM, TARGET_FLAGS};
use crate::model::{Actor, NetSpec};

/// The network spec the low-level actor is built for: the scenario's observation, plus the
/// target block when a hierarchy is on.
pub fn low_level_spec(env: &EnvSpec, hierarchy: &HierarchyConfig) -> Result<NetSpec> {
    let base = NetSpec::from_env(env)?;
    Ok(match hierarchy.kind {
        HierarchyKind::None => base,
        _ => base.with_tail(TARGET_DIM, TARGET_FLAGS.to_vec()),
    })
}

/// Each env's robot targets (empty per env without a hierarchy).
pub type Targets = Vec<Vec<Option<usize>>>;

/// Everything one step of acting produced.
#[derive(Clone, Debug, Default)]
pub struct Step {
    /// What the actor saw, `[B, N, obs_dim]` (the raw observation with the target block
    /// appended when a hierarchy is on): trajectories record this.
    pub obs: Vec<f32>,
    /// Actions `[B, N, action_dim]`.
    pub actions: Vec<f32>,
    /// Their log-probs `[B, N]`.
    pub logp: Vec<f32>,
}

/// Low-level actor plus optional assignment layer.
pub struct Agent {
    actor: Actor,
    hierarchy: Option<Hierarchy>,
    raw_dim: usize,
    agents: usize,
}

impl Agent {
    /// Wraps `actor` (built for [`low_level_spec`]) for the scenario `env`.
    pub fn new(actor: Actor, env: &EnvSpec, hierarchy: &HierarchyConfig) -> Result<Self> {
        let h = Hierarchy::new(hierarchy, env)?;
        if hierarchy.kind == HierarchyKind::Learned {
            return Err(PolicyError::config(
                "hierarchy = learned needs its high-level policy (see Agent::with_high_level)",
            ));
        }
        let want = low_level_spec(env, hierarchy)?.obs_dim;
        if actor.spec().obs_dim != want {
            return Err(PolicyError::shape(
                "low-level actor input",
                format!("{want} floats per robot"),
                format!("an actor built for {}", actor.spec().obs_dim),
            ));
        }
        Ok(Self {
            actor,
            hierarchy: h,
            raw_dim: env.obs_dim,
            agents: env.agents,
        })
    }

    /// The low-level actor.
    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// The assignment layer, if any.
    pub fn hierarchy(&self) -> Option<&Hierarchy> {
        self.hierarchy.as_ref()
    }

    /// Raw (scenario) observation length per robot.
    pub fn raw_dim(&self) -> usize {
        self.raw_dim
    }

    /// Turns raw observations `[B, N, raw]` into the actor's input, advancing each env's plan
    /// (`plans` has one per env). Returns the input and each env's robot targets.
    pub fn prepare(&self, raw: &[f32], plans: &mut [Plan]) -> Result<(Vec<f32>, Targets)> {
        let per_env = self.agents * self.raw_dim;
        if per_env == 0 || !raw.len().is_multiple_of(per_env) || raw.len() / per_env != plans.len()
        {
            return Err(PolicyError::shape(
                "observations",
                format!("{} envs × {per_env} floats", plans.len()),
                format!("{} floats", raw.len()),
            ));
        }
        let Some(h) = &self.hierarchy else {
            return Ok((raw.to_vec(), vec![Vec::new(); plans.len()]));
        };
        let ad = h.aug_dim() * self.agents;
        let mut out = vec![0.0; plans.len() * ad];
        let mut targets = Vec::with_capacity(plans.len());
        for (e, plan) in plans.iter_mut().enumerate() {
            let r = &raw[e * per_env..(e + 1) * per_env];
            let view = h.view(r);
            h.step_scripted(&view, plan);
            h.augment(r, &view, plan, &mut out[e * ad..(e + 1) * ad]);
            targets.push(plan.targets());
        }
        Ok((out, targets))
    }

    /// The actor's input for raw observations of one env under `plan` as it stands (no
    /// decision is taken or recorded): what bootstrap values are computed from.
    pub fn peek(&self, raw_env: &[f32], plan: &Plan) -> Vec<f32> {
        match &self.hierarchy {
            None => raw_env.to_vec(),
            Some(h) => {
                let view = h.view(raw_env);
                let mut p = plan.clone();
                if h.needs_decision(&view, &p) {
                    let a = h.scripted_assign(&view, &p.assignment);
                    h.commit(&view, &mut p, a);
                }
                let mut out = vec![0.0; h.aug_dim() * self.agents];
                h.augment(raw_env, &view, &p, &mut out);
                out
            }
        }
    }

    /// Acts on raw observations: prepares the input, then samples (or takes the mode).
    pub fn act(
        &self,
        raw: &[f32],
        plans: &mut [Plan],
        rng: &mut impl Rng,
        deterministic: bool,
    ) -> Result<(Step, Targets)> {
        let (obs, targets) = self.prepare(raw, plans)?;
        let (actions, logp) = self.actor.act(&obs, rng, deterministic)?;
        Ok((Step { obs, actions, logp }, targets))
    }
}
