//! The whole policy as one thing: observations in, actions out.
//!
//! An [`Agent`] is the low-level actor plus, when the run has one, the box-assignment layer
//! ([`crate::hierarchy`]) and, for `hierarchy = learned`, the high-level policy that makes
//! its decisions. Rollout workers, `eval` and `Policy.Act` all act through it, so a
//! hierarchical policy behaves the same wherever it runs. The assignment of each env is a
//! [`Plan`] the caller keeps between steps (rollouts keep one per env; `Policy.Act` clients may
//! send the one they were given back).

use boxpush_sim::EnvSpec;
use rand::Rng;

use crate::error::{PolicyError, Result};
use crate::hierarchy::{Hierarchy, HierarchyConfig, HierarchyKind, MASKED_SCORE, Plan, TeamView};
use crate::model::{Actor, HighLevelActor, NetSpec};

/// The network spec the low-level actor is built for: the scenario's observation, or the
/// hierarchy's egocentric low-level observation when one is on.
pub fn low_level_spec(env: &EnvSpec, hierarchy: &HierarchyConfig) -> Result<NetSpec> {
    let mut spec = NetSpec::from_env(env)?;
    if let Some(h) = Hierarchy::new(hierarchy, env)? {
        spec.obs_dim = h.ll_dim();
        spec.structure = h.ll_structure(&env.obs_structure.own_flags);
    }
    Ok(spec)
}

/// A freshly initialised agent for `env` in its own `VarMap`: the low-level actor under
/// `actor.*` and, for `hierarchy = learned`, the high level under `hl.actor.*` (what rollout
/// workers and policy servers build before loading weights into it).
pub fn build_agent(
    arch: &crate::model::Arch,
    env: &EnvSpec,
    hierarchy: &HierarchyConfig,
) -> Result<(candle_nn::VarMap, Agent)> {
    let varmap = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(
        &varmap,
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    );
    let spec = low_level_spec(env, hierarchy)?;
    let actor = Actor::new(vb.pp("actor"), arch, &spec)?;
    let high = match (hierarchy.kind, Hierarchy::new(hierarchy, env)?) {
        (HierarchyKind::Learned, Some(h)) => Some(HighLevelActor::new(
            vb.pp(crate::model::HL_ACTOR),
            arch,
            &h,
        )?),
        _ => None,
    };
    let agent = Agent::new(actor, env, hierarchy, high)?;
    Ok((varmap, agent))
}

/// Each env's robot targets (empty per env without a hierarchy).
pub type Targets = Vec<Vec<Option<usize>>>;

/// One decision of the learned high level, for one env: what its robots saw and chose.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    /// Env index.
    pub env: usize,
    /// High-level observations `[N, hl_dim]`.
    pub obs: Vec<f32>,
    /// Choices `[N]` (box index, or `boxes` for none), as f32.
    pub actions: Vec<f32>,
    /// Their log-probs `[N]`.
    pub logp: Vec<f32>,
    /// `[N]`: choices overridden to complete a pair on a large box
    /// ([`Hierarchy::pair_up`]); they carry no policy gradient.
    pub forced: Vec<bool>,
    /// `[N]`, or empty without a teacher (`hierarchy.teacher_coef` = 0) or when acting
    /// deterministically: the scripted assigner's choice for each robot in the same state (as
    /// `actions`).
    pub teacher: Vec<f32>,
}

/// Everything one step of acting produced.
#[derive(Clone, Debug, Default)]
pub struct Step {
    /// What the actor saw, `[B, N, obs_dim]` (the low-level observation when a hierarchy is
    /// on): trajectories record this.
    pub obs: Vec<f32>,
    /// Actions `[B, N, action_dim]`.
    pub actions: Vec<f32>,
    /// Their log-probs `[B, N]`.
    pub logp: Vec<f32>,
    /// The learned high level's decisions this step (empty otherwise).
    pub decisions: Vec<Decision>,
}

/// Low-level actor plus optional assignment layer.
pub struct Agent {
    actor: Actor,
    hierarchy: Option<Hierarchy>,
    high: Option<HighLevelActor>,
    raw_dim: usize,
    agents: usize,
}

impl Agent {
    /// Wraps `actor` (built for [`low_level_spec`]) for the scenario `env`; `high` is the
    /// learned high level, required exactly when `hierarchy.kind` is `learned`.
    pub fn new(
        actor: Actor,
        env: &EnvSpec,
        hierarchy: &HierarchyConfig,
        high: Option<HighLevelActor>,
    ) -> Result<Self> {
        let h = Hierarchy::new(hierarchy, env)?;
        match (hierarchy.kind, &high) {
            (HierarchyKind::Learned, None) => {
                return Err(PolicyError::HighLevel {
                    reason: "hierarchy = learned needs its high-level policy",
                });
            }
            (HierarchyKind::None | HierarchyKind::Scripted, Some(_)) => {
                return Err(PolicyError::HighLevel {
                    reason: "a high-level policy was given but hierarchy is not learned",
                });
            }
            _ => {}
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
            high,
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

    /// The learned high level's policy, if any.
    pub fn high(&self) -> Option<&HighLevelActor> {
        self.high.as_ref()
    }

    /// Raw (scenario) observation length per robot.
    pub fn raw_dim(&self) -> usize {
        self.raw_dim
    }

    /// Length of the learned high level's observation per robot (0 without one).
    pub fn hl_dim(&self) -> usize {
        match (&self.high, &self.hierarchy) {
            (Some(_), Some(h)) => h.hl_dim(),
            _ => 0,
        }
    }

    /// The learned high level's observation of one env under `plan` as it stands (what its
    /// value is bootstrapped from at the end of a chunk).
    pub fn hl_peek(&self, raw_env: &[f32], plan: &Plan) -> Vec<f32> {
        match (&self.high, &self.hierarchy) {
            (Some(_), Some(h)) => {
                let view = h.view(raw_env);
                let mut out = vec![0.0; h.hl_dim() * self.agents];
                h.hl_obs(raw_env, &view, plan, &mut out);
                out
            }
            _ => Vec::new(),
        }
    }

    /// Turns raw observations `[B, N, raw]` into the actor's input, advancing each env's plan
    /// (`plans` has one per env): the scripted layer decides itself; the learned one samples
    /// (or, `deterministic`, takes its mode) for every env due a decision, in one batch.
    /// Returns the input, each env's robot targets, and the learned decisions.
    pub fn prepare(
        &self,
        raw: &[f32],
        plans: &mut [Plan],
        rng: &mut impl Rng,
        deterministic: bool,
    ) -> Result<(Vec<f32>, Targets, Vec<Decision>)> {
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
            return Ok((raw.to_vec(), vec![Vec::new(); plans.len()], Vec::new()));
        };
        let env_raw = |e: usize| &raw[e * per_env..(e + 1) * per_env];
        let views: Vec<_> = (0..plans.len()).map(|e| h.view(env_raw(e))).collect();
        let mut decisions = Vec::new();
        match &self.high {
            None => {
                for (view, plan) in views.iter().zip(plans.iter_mut()) {
                    h.step_scripted(view, plan);
                }
            }
            Some(high) => {
                let hd = h.hl_dim() * self.agents;
                let due: Vec<usize> = (0..plans.len())
                    .filter(|&e| h.needs_decision(&views[e], &plans[e]))
                    .collect();
                for (e, plan) in plans.iter_mut().enumerate() {
                    if !due.contains(&e) {
                        plan.age += 1;
                    } else if views[e].episode_start {
                        // A new episode: nobody is on a box yet.
                        *plan = Plan::default();
                    }
                }
                if !due.is_empty() {
                    let mut obs = vec![0.0; due.len() * hd];
                    for (k, &e) in due.iter().enumerate() {
                        h.hl_obs(
                            env_raw(e),
                            &views[e],
                            &plans[e],
                            &mut obs[k * hd..(k + 1) * hd],
                        );
                    }
                    let n = self.agents;
                    let joint = h.config().joint();
                    let (choices, logp, assigned) = if joint {
                        let views: Vec<&TeamView> = due.iter().map(|&e| &views[e]).collect();
                        let d = decide_jointly(h, high, &obs, &views, rng, deterministic)?;
                        (d.choices, d.logp, Some((d.assigned, d.via)))
                    } else {
                        let (c, l) = high.act(&obs, rng, deterministic)?;
                        (c, l, None)
                    };
                    // Only sampled acting feeds training: eval and the mode skip the teacher.
                    let with_teacher = h.config().teacher_weight() > 0.0 && !deterministic;
                    for (k, &e) in due.iter().enumerate() {
                        let (a, forced, via) = match &assigned {
                            Some((a, via)) => (a[k].clone(), vec![false; n], via[k].clone()),
                            None => resolve(h, &views[e], &choices[k * n..(k + 1) * n]),
                        };
                        // What the scripted level would decide here, from the same plan. (For
                        // a joint decision, its slots with none for the robots it sends to
                        // help were measured as the teacher and imitated worse: 0.89×.)
                        let teacher = if with_teacher {
                            let rd = h.hl_dim();
                            h.scripted_assign(&views[e], &plans[e].assignment)
                                .iter()
                                .enumerate()
                                .map(|(i, &b)| {
                                    let b = usize::try_from(b).ok();
                                    let o = &obs[k * hd + i * rd..k * hd + (i + 1) * rd];
                                    let route = b.map_or(0, |b| h.teacher_route(o, b));
                                    h.choice_of(b, route) as f32
                                })
                                .collect()
                        } else {
                            Vec::new()
                        };
                        h.commit(&views[e], &mut plans[e], a);
                        plans[e].via = via;
                        decisions.push(Decision {
                            env: e,
                            obs: obs[k * hd..(k + 1) * hd].to_vec(),
                            actions: choices[k * n..(k + 1) * n].to_vec(),
                            logp: logp[k * n..(k + 1) * n].to_vec(),
                            forced,
                            teacher,
                        });
                    }
                }
            }
        }
        let ad = h.ll_dim() * self.agents;
        let mut out = vec![0.0; plans.len() * ad];
        let mut targets = Vec::with_capacity(plans.len());
        for (e, plan) in plans.iter().enumerate() {
            h.low_level(env_raw(e), &views[e], plan, &mut out[e * ad..(e + 1) * ad]);
            targets.push(plan.targets());
        }
        Ok((out, targets, decisions))
    }

    /// The actor's input for raw observations of one env under `plan` as it stands (a due
    /// decision is taken, the scripted way or the learned mode, but not recorded): what
    /// bootstrap values are computed from.
    pub fn peek(&self, raw_env: &[f32], plan: &Plan) -> Result<Vec<f32>> {
        let Some(h) = &self.hierarchy else {
            return Ok(raw_env.to_vec());
        };
        let view = h.view(raw_env);
        let mut p = plan.clone();
        if h.needs_decision(&view, &p) {
            let (a, via) = match &self.high {
                None => (h.scripted_assign(&view, &p.assignment), Vec::new()),
                Some(high) => {
                    let mut obs = vec![0.0; h.hl_dim() * self.agents];
                    h.hl_obs(raw_env, &view, &p, &mut obs);
                    // The mode: the RNG is not drawn from.
                    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
                    if h.config().joint() {
                        let mut d = decide_jointly(h, high, &obs, &[&view], &mut rng, true)?;
                        (d.assigned.remove(0), d.via.remove(0))
                    } else {
                        let (c, _) = high.act(&obs, &mut rng, true)?;
                        let (a, _, via) = resolve(h, &view, &c);
                        (a, via)
                    }
                }
            };
            h.commit(&view, &mut p, a);
            p.via = via;
        }
        let mut out = vec![0.0; h.ll_dim() * self.agents];
        h.low_level(raw_env, &view, &p, &mut out);
        Ok(out)
    }

    /// Acts on raw observations: prepares the input, then samples (or takes the mode).
    pub fn act(
        &self,
        raw: &[f32],
        plans: &mut [Plan],
        rng: &mut impl Rng,
        deterministic: bool,
    ) -> Result<(Step, Targets)> {
        let (obs, targets, decisions) = self.prepare(raw, plans, rng, deterministic)?;
        let (actions, logp) = self.actor.act(&obs, rng, deterministic)?;
        Ok((
            Step {
                obs,
                actions,
                logp,
                decisions,
            },
            targets,
        ))
    }
}

/// A learned decision for some envs: per robot, its choice (as f32) and that choice's
/// log-probability, `[E·N]`; per env, the assignment and each box's route.
struct Decided {
    choices: Vec<f32>,
    logp: Vec<f32>,
    assigned: Vec<Vec<i32>>,
    via: Vec<Vec<u8>>,
}

/// The learned high level's joint decision (`hierarchy.joint`) for the envs of `views`, whose
/// high-level observations `obs` are `[E, N, hl_dim]`: every choice's log-probability, plus
/// standard Gumbel noise when sampling, is folded to each box's best route
/// ([`Hierarchy::fold_routes`]) and scores [`Hierarchy::joint_assign`]. Returns the choices
/// (a box along the route the lowest-numbered robot on it chose, or "none"), each one's
/// log-probability under the robot's own categorical (what PPO trains on), and the assignment,
/// where a robot that chose none helps push ([`Hierarchy::fill_idle`]).
fn decide_jointly(
    h: &Hierarchy,
    high: &HighLevelActor,
    obs: &[f32],
    views: &[&TeamView],
    rng: &mut impl Rng,
    deterministic: bool,
) -> Result<Decided> {
    let (n, c, nb) = (h.agents(), h.hl_choices(), h.boxes());
    let table = high.log_probs(obs)?;
    if table.len() != views.len() * n * c {
        return Err(PolicyError::shape(
            "high-level log-probabilities",
            format!("{} envs × {n} robots × {c} choices", views.len()),
            format!("{} floats", table.len()),
        ));
    }
    let mut out = Decided {
        choices: Vec::with_capacity(views.len() * n),
        logp: Vec::with_capacity(views.len() * n),
        assigned: Vec::with_capacity(views.len()),
        via: Vec::with_capacity(views.len()),
    };
    for (k, view) in views.iter().enumerate() {
        let lp = &table[k * n * c..(k + 1) * n * c];
        let scores: Vec<f32> = if deterministic {
            lp.to_vec()
        } else {
            lp.iter()
                .map(|&l| {
                    let u: f64 = rng.random_range(1e-12..1.0);
                    l + (-(-u.ln()).ln()) as f32
                })
                .collect()
        };
        let (folded, best) = h.fold_routes(&scores);
        let mut a = h.joint_assign(view, &folded);
        let via = h.routes_of(&a, |i, b| best[i * nb + b]);
        for (i, &b) in a.iter().enumerate() {
            let bx = usize::try_from(b).ok();
            let route = bx.map_or(0, |b| via.get(b).copied().map_or(0, usize::from));
            let choice = h.choice_of(bx, route);
            out.choices.push(choice as f32);
            out.logp.push(lp[i * c + choice]);
        }
        // A robot that chose none helps, as in the scripted level, on a box it may choose.
        let (open, _) = h.fold_routes(lp);
        h.fill_idle(view, &mut a, |i, b| open[i * (nb + 1) + b] > MASKED_SCORE);
        out.assigned.push(a);
        out.via.push(via);
    }
    Ok(out)
}

/// The assignment a learned decision makes: each robot's choice (a box along a route, or
/// "none"), with large boxes' pairs completed when `pair_large` is on. Returns it, which
/// choices were overridden, and each box's route (the lowest-numbered robot's choice).
fn resolve(h: &Hierarchy, view: &TeamView, choices: &[f32]) -> (Vec<i32>, Vec<bool>, Vec<u8>) {
    let mut a: Vec<i32> = choices
        .iter()
        .map(|&c| h.choice_box(c as usize).map_or(-1, |b| b as i32))
        .collect();
    let via = h.routes_of(&a, |i, _| h.choice_route(choices[i] as usize));
    let forced = if h.config().pair_large {
        h.pair_up(view, &mut a)
    } else {
        vec![false; a.len()]
    };
    (a, forced, via)
}
