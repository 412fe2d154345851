//! Rollouts: what a worker needs to know about a run ([`RolloutConfig`]), the collector that
//! runs a `VecEnv` with a local copy of the policy and records [`Trajectory`] chunks, and the
//! rollout [`Worker`] with the two small traits it talks through (a [`TrajectorySink`] for
//! chunks, a [`WeightSource`] for weights). Inline training connects them with an in-process
//! [`LocalLink`]; actor processes plug in gRPC without touching the worker.
//!
//! The learner derives the [`RolloutConfig`] from its training config and sends it to actors in
//! `RegisterResponse.actor_config_json`; actors never see the learner's own hyperparameters.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use boxpush_sim::trajectory::Bootstrap;
use boxpush_sim::{Scenario, ScenarioConfig, Trajectory, VecEnv, VecEnvConfig};

use crate::agent::{Agent, build_agent, low_level_spec};
use crate::error::Result;
use crate::hierarchy::{HierarchyConfig, Plan};
use crate::model::{Arch, NetSpec, import};

/// The actor's view of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutConfig {
    /// Registered scenario name.
    pub scenario: String,
    /// Curriculum stage this config belongs to (chunks carry it; the learner refuses chunks
    /// of another stage).
    pub stage: u32,
    /// The scenario's full config.
    pub env: ScenarioConfig,
    /// Policy architecture (what the weights fit).
    pub arch: Arch,
    /// Envs per worker.
    pub num_envs: usize,
    /// Steps per env per chunk.
    pub steps: usize,
    /// Envs per group (GRPO/TGRPO group reset); 1 otherwise.
    pub group_size: usize,
    /// Run seed; workers derive their env and sampling seeds from it and their index.
    pub seed: u64,
    /// Env-stepping threads per worker.
    pub threads: usize,
    /// The box-assignment layer.
    pub hierarchy: HierarchyConfig,
    /// Lockstep: after sending a chunk, wait (briefly) for the weights that chunk trains, so
    /// every chunk is made by the newest policy (see the training config's `cluster.lockstep`).
    #[serde(default)]
    pub lockstep: bool,
    /// With `lockstep`: how many versions a chunk may lag the weights that train it. 0 waits
    /// for the weights trained on the last chunk before collecting the next; 1 collects the
    /// next chunk while the learner trains on the last (a lag of exactly one version, which
    /// decoupled PPO corrects, with collection and training overlapped).
    #[serde(default)]
    pub lockstep_lag: u64,
}

impl RolloutConfig {
    /// Builds the scenario and the low-level actor's network spec this config describes.
    pub fn scenario(&self) -> Result<(Arc<dyn Scenario>, NetSpec)> {
        let scenario = boxpush_sim::scenarios::build(&self.scenario, self.env.clone())?;
        let spec = low_level_spec(scenario.spec(), &self.hierarchy)?;
        Ok((scenario, spec))
    }
}

/// Owns the envs and the sampling RNG of one rollout worker.
pub struct Collector {
    env: VecEnv,
    rng: ChaCha8Rng,
    grouped: bool,
    stop: Option<Arc<AtomicBool>>,
    /// One box-assignment plan per env (unused without a hierarchy).
    plans: Vec<Plan>,
    /// Curriculum stage recorded in every chunk.
    pub stage: u32,
}

impl Collector {
    /// Builds `num_envs` envs seeded from `seed`; `group_size > 1` collects whole episodes in
    /// groups that share a start state (GRPO/TGRPO).
    pub fn new(
        scenario: Arc<dyn Scenario>,
        num_envs: usize,
        group_size: usize,
        seed: u64,
        threads: usize,
    ) -> Result<Self> {
        let env = VecEnv::new(
            scenario,
            VecEnvConfig {
                num_envs,
                seed,
                group_size,
                threads,
            },
        )?;
        Ok(Self {
            env,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xac70_0000),
            grouped: group_size > 1,
            stop: None,
            plans: vec![Plan::default(); num_envs],
            stage: 0,
        })
    }

    /// When `flag` is set, [`Collector::collect`] returns early with the steps taken so far
    /// (an actor flushing its partial data on SIGTERM).
    pub fn set_stop_flag(&mut self, flag: Arc<AtomicBool>) {
        self.stop = Some(flag);
    }

    /// The envs.
    pub fn env(&self) -> &VecEnv {
        &self.env
    }

    /// Collects `steps` steps with `agent`. In grouped mode a group is held once its episode
    /// ends, so the chunk holds exactly one complete episode per env when `steps` is the
    /// episode limit. Observations are recorded as the actor saw them (with the hierarchy's
    /// target block, if any).
    pub fn collect(
        &mut self,
        agent: &Agent,
        steps: usize,
        version: u64,
        actor_id: &str,
    ) -> Result<Trajectory> {
        let spec = self.env.spec().clone();
        let (e, n, raw, sd, ad) = (
            self.env.num_envs(),
            spec.agents,
            spec.obs_dim,
            spec.state_dim,
            spec.action_dim,
        );
        let od = agent.actor().spec().obs_dim;
        let mut t = Trajectory {
            steps,
            envs: e,
            agents: n,
            obs_dim: od,
            state_dim: sd,
            action_dim: ad,
            obs: Vec::with_capacity(steps * e * n * od),
            state: Vec::with_capacity(steps * e * sd),
            actions: Vec::with_capacity(steps * e * n * ad),
            logp: Vec::with_capacity(steps * e * n),
            rewards: Vec::with_capacity(steps * e),
            agent_rewards: Vec::with_capacity(steps * e * n),
            terminated: Vec::with_capacity(steps * e),
            truncated: Vec::with_capacity(steps * e),
            valid: Vec::with_capacity(steps * e),
            bootstrap: Vec::new(),
            last_obs: Vec::new(),
            last_state: Vec::new(),
            group_size: self.env.config().group_size,
            policy_version: version,
            stage: self.stage,
            actor_id: actor_id.to_string(),
            episodes: Vec::new(),
            high: boxpush_sim::HighLevelSteps {
                dim: agent.hl_dim(),
                ..Default::default()
            },
        };
        for i in 0..e {
            self.env.set_held(i, false);
        }
        for step in 0..steps {
            if self
                .stop
                .as_ref()
                .is_some_and(|s| s.load(Ordering::Relaxed))
            {
                t.steps = step;
                break;
            }
            t.state.extend_from_slice(&self.env.state);
            let (st, targets) = agent.act(&self.env.obs, &mut self.plans, &mut self.rng, false)?;
            for (i, tg) in targets.iter().enumerate() {
                if !tg.is_empty() {
                    self.env.set_targets(i, tg);
                    self.env.set_routes(i, &self.plans[i].via);
                }
            }
            for d in st.decisions {
                t.high.rows.push((step * e + d.env) as u32);
                t.high.obs.extend_from_slice(&d.obs);
                t.high.actions.extend_from_slice(&d.actions);
                t.high.logp.extend_from_slice(&d.logp);
                t.high.forced.extend_from_slice(&d.forced);
                t.high.teacher.extend_from_slice(&d.teacher);
            }
            let (obs, actions, logp) = (st.obs, st.actions, st.logp);
            t.obs.extend_from_slice(&obs);
            self.env.step(&actions)?;
            t.actions.extend_from_slice(&actions);
            t.logp.extend_from_slice(&logp);
            t.rewards.extend_from_slice(&self.env.reward);
            if t.high.dim > 0 {
                t.high.rewards.extend(
                    self.env
                        .components
                        .iter()
                        .map(boxpush_sim::scenario::task_reward),
                );
                t.high.robot_rewards.extend_from_slice(&self.env.agent_task);
            }
            t.agent_rewards.extend_from_slice(&self.env.agent_reward);
            t.terminated.extend_from_slice(&self.env.terminated);
            t.truncated.extend_from_slice(&self.env.truncated);
            t.valid.extend_from_slice(&self.env.was_active);
            for i in 0..e {
                if self.env.truncated[i] {
                    let fin = &self.env.final_obs[i * n * raw..(i + 1) * n * raw];
                    t.bootstrap.push(Bootstrap {
                        t: step as u32,
                        env: i as u32,
                        obs: agent.peek(fin, &self.plans[i])?,
                        state: self.env.final_state[i * sd..(i + 1) * sd].to_vec(),
                    });
                }
                if self.env.terminated[i] || self.env.truncated[i] {
                    self.plans[i] = Plan::default();
                }
            }
            for ep in self.env.drain_episodes() {
                if self.grouped {
                    // Members that end early wait inactive inside the VecEnv; once the last one
                    // ends the VecEnv resets the whole group (all active again), and the group
                    // is held until the next chunk.
                    let g = t.group_size;
                    let members = ep.group * g..(ep.group + 1) * g;
                    if members.clone().all(|j| self.env.active(j)) {
                        for j in members {
                            self.env.set_held(j, true);
                        }
                    }
                }
                t.episodes.push(ep);
            }
        }
        let mut last = Vec::with_capacity(e * n * od);
        for i in 0..e {
            let r = &self.env.obs[i * n * raw..(i + 1) * n * raw];
            last.extend(agent.peek(r, &self.plans[i])?);
            t.high.last_obs.extend(agent.hl_peek(r, &self.plans[i]));
        }
        t.last_obs = last;
        t.last_state = self.env.state.clone();
        Ok(t)
    }
}

/// Where rollout workers send chunks.
pub trait TrajectorySink {
    /// Hands over one chunk.
    fn submit(&mut self, traj: Trajectory) -> Result<()>;
}

/// Where rollout workers get weights.
pub trait WeightSource {
    /// The newest weights if they changed since the last call: `(version, safetensors bytes)`.
    fn latest(&mut self) -> Result<Option<(u64, Vec<u8>)>>;
}

/// A rollout worker: envs plus a local policy copy.
pub struct Worker {
    collector: Collector,
    varmap: VarMap,
    agent: Agent,
    /// Version of the weights the local policy runs.
    pub version: u64,
    /// Curriculum stage of the envs.
    pub stage: u32,
    steps: usize,
    id: String,
    lockstep: bool,
    lockstep_lag: u64,
}

impl Worker {
    /// Builds a worker for `cfg`; `index` offsets its env seeds so workers never share envs.
    pub fn new(
        cfg: &RolloutConfig,
        scenario: Arc<dyn Scenario>,
        index: u64,
        id: &str,
    ) -> Result<Self> {
        let hierarchy = cfg.hierarchy.for_training();
        let (varmap, agent) = build_agent(&cfg.arch, scenario.spec(), &hierarchy)?;
        let seed = cfg
            .seed
            .wrapping_mul(1_000_003)
            .wrapping_add(index * 100_000);
        let mut collector =
            Collector::new(scenario, cfg.num_envs, cfg.group_size, seed, cfg.threads)?;
        collector.stage = cfg.stage;
        Ok(Self {
            collector,
            varmap,
            agent,
            version: 0,
            stage: cfg.stage,
            steps: cfg.steps,
            id: id.to_string(),
            lockstep: cfg.lockstep,
            lockstep_lag: cfg.lockstep_lag,
        })
    }

    /// Whether the run asks actors to wait for the weights each chunk trains.
    pub fn lockstep(&self) -> bool {
        self.lockstep
    }

    /// With lockstep, how many versions a chunk may lag the weights that train it.
    pub fn lockstep_lag(&self) -> u64 {
        self.lockstep_lag
    }

    /// Collects one chunk with the current local policy and submits it.
    pub fn collect_into(&mut self, sink: &mut dyn TrajectorySink) -> Result<()> {
        let t = self
            .collector
            .collect(&self.agent, self.steps, self.version, &self.id)?;
        sink.submit(t)
    }

    /// Applies new weights if there are any. Bad weights are refused and the old ones kept.
    pub fn sync(&mut self, weights: &mut dyn WeightSource) -> Result<()> {
        if let Some((v, bytes)) = weights.latest()? {
            import(&self.varmap, "", &bytes)?;
            self.version = v;
        }
        Ok(())
    }

    /// See [`Collector::set_stop_flag`].
    pub fn set_stop_flag(&mut self, flag: Arc<AtomicBool>) {
        self.collector.set_stop_flag(flag);
    }

    /// The local policy.
    pub fn agent(&self) -> &Agent {
        &self.agent
    }
}

/// In-process link between a worker and the learner.
#[derive(Default)]
pub struct LocalLink {
    queue: VecDeque<Trajectory>,
    weights: Option<(u64, Vec<u8>)>,
}

impl LocalLink {
    /// Publishes weights for the worker.
    pub fn publish(&mut self, version: u64, bytes: Vec<u8>) {
        self.weights = Some((version, bytes));
    }

    /// Takes every queued chunk.
    pub fn take(&mut self) -> Vec<Trajectory> {
        self.queue.drain(..).collect()
    }
}

impl TrajectorySink for LocalLink {
    fn submit(&mut self, traj: Trajectory) -> Result<()> {
        self.queue.push_back(traj);
        Ok(())
    }
}

impl WeightSource for LocalLink {
    fn latest(&mut self) -> Result<Option<(u64, Vec<u8>)>> {
        Ok(self.weights.take())
    }
}
