//! The rollout collector: runs a `VecEnv` with a local copy of the policy and records
//! [`Trajectory`] chunks. Inline training and actor processes use exactly this code.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use boxpush_sim::trajectory::Bootstrap;
use boxpush_sim::{Scenario, Trajectory, VecEnv, VecEnvConfig};

use crate::agent::Agent;
use crate::error::Result;
use crate::hierarchy::Plan;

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
