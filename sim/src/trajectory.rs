//! `Trajectory`: the one rollout record used by the actor, the wire and the learner buffer.
//!
//! Time-major struct of arrays for T steps of E envs with N agents. Critic values are not here:
//! actors run only the policy, and the learner evaluates its critic on the whole batch at once.

use serde::{Deserialize, Serialize};

use crate::vec_env::EpisodeStats;

/// Index of the first value of `v` for which `bad` holds. Chunks are megabytes of floats and
/// are checked several times on the learner's critical path: an early-exit scan runs one
/// element at a time, so this scans blocks with a branch-free fold (which vectorises) and
/// looks for the index only inside a block that holds one.
pub fn first_where(v: &[f32], bad: impl Fn(f32) -> bool + Copy) -> Option<usize> {
    const BLOCK: usize = 512;
    for (b, block) in v.chunks(BLOCK).enumerate() {
        if block.iter().fold(false, |acc, &x| acc | bad(x)) {
            return block.iter().position(|&x| bad(x)).map(|i| b * BLOCK + i);
        }
    }
    None
}

/// A bootstrap observation for a step whose episode was truncated (the real next state before
/// auto-reset, which GAE bootstraps from at truncation but not at termination).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bootstrap {
    /// Step index in the chunk.
    pub t: u32,
    /// Env index in the chunk.
    pub env: u32,
    /// Observations of every agent, `[N, obs_dim]`.
    pub obs: Vec<f32>,
    /// Global state, `[state_dim]`.
    pub state: Vec<f32>,
}

/// T steps of E envs.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// Steps.
    pub steps: usize,
    /// Envs.
    pub envs: usize,
    /// Agents per env.
    pub agents: usize,
    /// Per-agent observation length.
    pub obs_dim: usize,
    /// Global state length.
    pub state_dim: usize,
    /// Per-agent action length.
    pub action_dim: usize,
    /// `[T, E, N, obs_dim]`: the observation each action was taken from.
    pub obs: Vec<f32>,
    /// `[T, E, state_dim]`.
    pub state: Vec<f32>,
    /// `[T, E, N, action_dim]`: the unclipped sampled actions (log-probs refer to these).
    pub actions: Vec<f32>,
    /// `[T, E, N]`: behaviour-policy log-probabilities, so PPO's ratio stays exact off-actor.
    pub logp: Vec<f32>,
    /// `[T, E]`: team reward.
    pub rewards: Vec<f32>,
    /// `[T, E, N]`: each robot's own reward (see `Credit`); empty means every robot learns
    /// from the team reward.
    pub agent_rewards: Vec<f32>,
    /// `[T, E]`: the episode ended because the task was done.
    pub terminated: Vec<bool>,
    /// `[T, E]`: the episode ended at the step limit.
    pub truncated: Vec<bool>,
    /// `[T, E]`: false where the env was waiting for its group (the step carries no data).
    pub valid: Vec<bool>,
    /// Next-state observations of truncated steps.
    pub bootstrap: Vec<Bootstrap>,
    /// `[E, N, obs_dim]`: observations after the last step (to bootstrap the chunk's end).
    pub last_obs: Vec<f32>,
    /// `[E, state_dim]`.
    pub last_state: Vec<f32>,
    /// Envs per group (1 = no groups); group of env e is `e / group_size`.
    pub group_size: usize,
    /// Version of the policy that produced the actions.
    pub policy_version: u64,
    /// Curriculum stage of the scenario config the envs ran (0 without a curriculum).
    #[serde(default)]
    pub stage: u32,
    /// Producer.
    pub actor_id: String,
    /// Episodes that finished during this chunk (for the learner's success statistics).
    pub episodes: Vec<EpisodeStats>,
    /// The learned high level's decisions (empty without one); see [`HighLevelSteps`].
    #[serde(default)]
    pub high: HighLevelSteps,
}

/// The learned high level's side of a chunk: a decision is taken for all robots of an env at
/// once, at some of its steps; between decisions the assignment holds (a semi-MDP option).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HighLevelSteps {
    /// High-level observation length per robot (0: no learned high level).
    pub dim: usize,
    /// Row `t · E + e` of every decision, in increasing order.
    pub rows: Vec<u32>,
    /// `[D, N, dim]`: what the robots saw at each decision.
    pub obs: Vec<f32>,
    /// `[D, N]`: their choices (box index, or the number of boxes for none).
    pub actions: Vec<f32>,
    /// `[D, N]`: the choices' log-probs under the behaviour policy.
    pub logp: Vec<f32>,
    /// `[E, N, dim]`: the high-level observation after the last step (to bootstrap the
    /// options still running when the chunk ends).
    pub last_obs: Vec<f32>,
    /// `[D, N]`, or empty for none: choices that were made for the robot (a partner put on a
    /// large box that one other robot chose), not sampled; they carry no policy gradient.
    #[serde(default)]
    pub forced: Vec<bool>,
    /// `[T, E]`, or empty: the task reward of every step
    /// ([`crate::scenario::task_reward`]), which the high level is trained on. A learner
    /// paid the task reward refuses a chunk with decisions and none of these.
    #[serde(default)]
    pub rewards: Vec<f32>,
    /// `[D, N]`, or empty: the scripted assigner's choice for each robot at each decision (a
    /// box index, or the number of boxes for none), the imitation target of
    /// `hierarchy.teacher_coef`. A learner with a teacher refuses a chunk with decisions and
    /// none of these.
    #[serde(default)]
    pub teacher: Vec<f32>,
}

impl Trajectory {
    /// Checks internal consistency of every array length and that every float is finite.
    /// Returns a reason string on failure (used to reject chunks from the wire).
    pub fn validate(&self) -> Result<(), String> {
        let (t, e, n) = (self.steps, self.envs, self.agents);
        let checks = [
            ("obs", self.obs.len(), t * e * n * self.obs_dim),
            ("state", self.state.len(), t * e * self.state_dim),
            ("actions", self.actions.len(), t * e * n * self.action_dim),
            ("logp", self.logp.len(), t * e * n),
            ("rewards", self.rewards.len(), t * e),
            ("terminated", self.terminated.len(), t * e),
            ("truncated", self.truncated.len(), t * e),
            ("valid", self.valid.len(), t * e),
            ("last_obs", self.last_obs.len(), e * n * self.obs_dim),
            ("last_state", self.last_state.len(), e * self.state_dim),
        ];
        if !self.agent_rewards.is_empty() && self.agent_rewards.len() != t * e * n {
            return Err(format!(
                "agent_rewards has {} values, expected {} (or none)",
                self.agent_rewards.len(),
                t * e * n
            ));
        }
        for (name, got, want) in checks {
            if got != want {
                return Err(format!("{name} has {got} values, expected {want}"));
            }
        }
        if t == 0 || e == 0 || n == 0 {
            return Err("empty trajectory".into());
        }
        if self.group_size == 0 || e % self.group_size != 0 {
            return Err(format!(
                "envs {e} is not a multiple of group_size {}",
                self.group_size
            ));
        }
        let floats: [(&str, &[f32]); 8] = [
            ("obs", &self.obs),
            ("state", &self.state),
            ("actions", &self.actions),
            ("logp", &self.logp),
            ("rewards", &self.rewards),
            ("agent_rewards", &self.agent_rewards),
            ("last_obs", &self.last_obs),
            ("last_state", &self.last_state),
        ];
        for (name, v) in floats {
            if let Some(i) = first_where(v, |x| !x.is_finite()) {
                return Err(format!("{name}[{i}] is not finite ({})", v[i]));
            }
        }
        let h = &self.high;
        if h.dim > 0 || !h.rows.is_empty() {
            let d = h.rows.len();
            let hl = [
                ("high.obs", h.obs.len(), d * n * h.dim),
                ("high.actions", h.actions.len(), d * n),
                ("high.logp", h.logp.len(), d * n),
                ("high.last_obs", h.last_obs.len(), e * n * h.dim),
            ];
            for (name, got, want) in hl {
                if got != want {
                    return Err(format!("{name} has {got} values, expected {want}"));
                }
            }
            // Optional arrays: empty, or their full shape.
            for (name, got, want) in [
                ("high.rewards", h.rewards.len(), t * e),
                ("high.forced", h.forced.len(), d * n),
                ("high.teacher", h.teacher.len(), d * n),
            ] {
                if got != 0 && got != want {
                    return Err(format!("{name} has {got} values, expected 0 or {want}"));
                }
            }
            if h.rows.windows(2).any(|w| w[0] >= w[1])
                || h.rows.last().is_some_and(|r| *r as usize >= t * e)
            {
                return Err("high.rows must increase and lie within the chunk".into());
            }
            for (name, v) in [
                ("high.obs", &h.obs),
                ("high.actions", &h.actions),
                ("high.logp", &h.logp),
                ("high.last_obs", &h.last_obs),
                ("high.rewards", &h.rewards),
                ("high.teacher", &h.teacher),
            ] {
                if let Some(i) = first_where(v, |x| !x.is_finite()) {
                    return Err(format!("{name}[{i}] is not finite"));
                }
            }
        }
        for b in &self.bootstrap {
            if b.t as usize >= t || b.env as usize >= e {
                return Err(format!(
                    "bootstrap at t={} env={} is out of range",
                    b.t, b.env
                ));
            }
            if b.obs.len() != n * self.obs_dim || b.state.len() != self.state_dim {
                return Err("bootstrap has the wrong shape".into());
            }
            if b.obs.iter().chain(&b.state).any(|x| !x.is_finite()) {
                return Err("bootstrap is not finite".into());
            }
            if !self.truncated[b.t as usize * e + b.env as usize] {
                return Err(format!(
                    "bootstrap at t={} env={} is not a truncated step",
                    b.t, b.env
                ));
            }
        }
        Ok(())
    }

    /// Number of valid env steps.
    pub fn env_steps(&self) -> usize {
        self.valid.iter().filter(|v| **v).count()
    }
}

#[cfg(test)]
mod tests {
    use super::first_where;

    #[test]
    fn first_where_finds_the_first_bad_value_across_blocks() {
        let mut v = vec![0.5f32; 2000];
        assert_eq!(first_where(&v, |x| !x.is_finite()), None);
        v[1500] = f32::NAN;
        v[1700] = f32::INFINITY;
        assert_eq!(first_where(&v, |x| !x.is_finite()), Some(1500));
        v[511] = -3.0;
        v[512] = 7.0;
        assert_eq!(first_where(&v, |x| x.abs() > 2.0), Some(511));
        assert_eq!(first_where(&v, |x| x > 2.0), Some(512));
        assert_eq!(first_where(&[], |x| x > 0.0), None);
    }
}
