//! The rollout collector: runs a `VecEnv` with a local copy of the policy and records
//! [`Trajectory`] chunks. Inline training and actor processes use exactly this code.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use boxpush_sim::trajectory::Bootstrap;
use boxpush_sim::{Scenario, Trajectory, VecEnv, VecEnvConfig};

use crate::error::Result;
use crate::model::Actor;

/// Owns the envs and the sampling RNG of one rollout worker.
pub struct Collector {
    env: VecEnv,
    rng: ChaCha8Rng,
    grouped: bool,
    stop: Option<Arc<AtomicBool>>,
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

    /// Collects `steps` steps with `actor`. In grouped mode a group is held once its episode
    /// ends, so the chunk holds exactly one complete episode per env when `steps` is the
    /// episode limit.
    pub fn collect(
        &mut self,
        actor: &Actor,
        steps: usize,
        version: u64,
        actor_id: &str,
    ) -> Result<Trajectory> {
        let spec = self.env.spec().clone();
        let (e, n, od, sd, ad) = (
            self.env.num_envs(),
            spec.agents,
            spec.obs_dim,
            spec.state_dim,
            spec.action_dim,
        );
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
            terminated: Vec::with_capacity(steps * e),
            truncated: Vec::with_capacity(steps * e),
            valid: Vec::with_capacity(steps * e),
            bootstrap: Vec::new(),
            last_obs: Vec::new(),
            last_state: Vec::new(),
            group_size: self.env.config().group_size,
            policy_version: version,
            actor_id: actor_id.to_string(),
            episodes: Vec::new(),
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
            t.obs.extend_from_slice(&self.env.obs);
            t.state.extend_from_slice(&self.env.state);
            let (actions, logp) = actor.act(&self.env.obs, &mut self.rng, false)?;
            self.env.step(&actions)?;
            t.actions.extend_from_slice(&actions);
            t.logp.extend_from_slice(&logp);
            t.rewards.extend_from_slice(&self.env.reward);
            t.terminated.extend_from_slice(&self.env.terminated);
            t.truncated.extend_from_slice(&self.env.truncated);
            t.valid.extend_from_slice(&self.env.was_active);
            for i in 0..e {
                if self.env.truncated[i] {
                    t.bootstrap.push(Bootstrap {
                        t: step as u32,
                        env: i as u32,
                        obs: self.env.final_obs[i * n * od..(i + 1) * n * od].to_vec(),
                        state: self.env.final_state[i * sd..(i + 1) * sd].to_vec(),
                    });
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
        t.last_obs = self.env.obs.clone();
        t.last_state = self.env.state.clone();
        Ok(t)
    }
}
