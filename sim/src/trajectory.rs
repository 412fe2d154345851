//! `Trajectory`: the one rollout record used by the actor, the wire and the learner buffer.
//!
//! Time-major struct of arrays for T steps of E envs with N agents. Critic values are not here:
//! actors run only the policy, and the learner evaluates its critic on the whole batch at once.
//! A chunk from the wire is checked against its own dims and the run's rules by the server's
//! admission, once, before anything reads it.

use serde::{Deserialize, Serialize};

use crate::vec_env::EpisodeStats;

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
    /// `[T, E, N]`, or empty: each robot's share of the task reward at every step (its target
    /// box's task terms and the time cost; [`crate::Scenario::reward`]). A learner paying each
    /// robot's choice with its own share (`hierarchy.high_reward = target`) refuses a chunk
    /// with decisions and none of these.
    #[serde(default)]
    pub robot_rewards: Vec<f32>,
    /// `[D, N]`, or empty: the scripted assigner's choice for each robot at each decision (a
    /// box index, or the number of boxes for none), the imitation target of
    /// `hierarchy.teacher_coef`. A learner with a teacher refuses a chunk with decisions and
    /// none of these.
    #[serde(default)]
    pub teacher: Vec<f32>,
}

impl Trajectory {
    /// Number of valid env steps.
    pub fn env_steps(&self) -> usize {
        self.valid.iter().filter(|v| **v).count()
    }
}
