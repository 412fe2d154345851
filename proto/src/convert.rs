//! Conversions between wire messages and crate types: `TryFrom` both ways, so generated types
//! stop at the crates that speak gRPC (server, actor). A conversion only maps fields; whether
//! a chunk's arrays agree with its dims and with the run is the server's admission's to say.

use boxpush_sim::scenario::NUM_COMPONENTS;
use boxpush_sim::trajectory::Bootstrap;
use boxpush_sim::{EpisodeStats, Trajectory};

use crate::pb;

/// Wire chunk from a trajectory (the session and chunk id are the sender's); copies the arrays.
pub fn chunk_from_trajectory(t: &Trajectory, session: &str, chunk_id: u64) -> pb::TrajectoryChunk {
    chunk_from_owned(t.clone(), session, chunk_id)
}

/// [`chunk_from_trajectory`] that moves the arrays (a warehouse chunk holds megabytes).
pub fn chunk_from_owned(t: Trajectory, session: &str, chunk_id: u64) -> pb::TrajectoryChunk {
    pb::TrajectoryChunk {
        session: session.to_string(),
        actor_id: t.actor_id,
        chunk_id,
        policy_version: t.policy_version,
        stage: t.stage,
        steps: t.steps as u32,
        envs: t.envs as u32,
        agents: t.agents as u32,
        obs_dim: t.obs_dim as u32,
        state_dim: t.state_dim as u32,
        action_dim: t.action_dim as u32,
        group_size: t.group_size as u32,
        obs: t.obs,
        state: t.state,
        actions: t.actions,
        logp: t.logp,
        rewards: t.rewards,
        agent_rewards: t.agent_rewards,
        terminated: t.terminated,
        truncated: t.truncated,
        valid: t.valid,
        bootstrap: t
            .bootstrap
            .into_iter()
            .map(|b| pb::Bootstrap {
                t: b.t,
                env: b.env,
                obs: b.obs,
                state: b.state,
            })
            .collect(),
        last_obs: t.last_obs,
        last_state: t.last_state,
        high: (t.high.dim > 0 || !t.high.rows.is_empty()).then_some(pb::HighLevelSteps {
            dim: t.high.dim as u32,
            rows: t.high.rows,
            obs: t.high.obs,
            actions: t.high.actions,
            logp: t.high.logp,
            last_obs: t.high.last_obs,
            forced: t.high.forced,
            rewards: t.high.rewards,
            robot_rewards: t.high.robot_rewards,
            teacher: t.high.teacher,
        }),
        episodes: t
            .episodes
            .into_iter()
            .map(|e| pb::EpisodeSummary {
                env: e.env as u32,
                group: e.group as u32,
                ret: e.ret,
                length: e.length,
                success: e.success,
                delivered_frac: e.delivered_frac,
                components: e.components.to_vec(),
                large_frac: e.large_frac,
                small_frac: e.small_frac,
            })
            .collect(),
    }
}

/// Why a wire message does not convert to a crate type.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    /// An episode summary with more reward components than the simulator reports.
    #[error("episode summary {index} has {got} reward components; the simulator reports {max}")]
    Components {
        index: usize,
        got: usize,
        max: usize,
    },
    /// A count that does not fit this machine's `usize`.
    #[error("{field} = {value} does not fit in memory")]
    TooLarge { field: &'static str, value: u64 },
}

fn size(field: &'static str, v: u32) -> Result<usize, ConvertError> {
    usize::try_from(v).map_err(|_| ConvertError::TooLarge {
        field,
        value: u64::from(v),
    })
}

impl TryFrom<pb::TrajectoryChunk> for Trajectory {
    type Error = ConvertError;

    /// Moves the arrays (no copies). The arrays are not checked against the dims here.
    fn try_from(c: pb::TrajectoryChunk) -> Result<Self, ConvertError> {
        if let Some((index, e)) = c
            .episodes
            .iter()
            .enumerate()
            .find(|(_, e)| e.components.len() > NUM_COMPONENTS)
        {
            return Err(ConvertError::Components {
                index,
                got: e.components.len(),
                max: NUM_COMPONENTS,
            });
        }
        Ok(Trajectory {
            steps: size("steps", c.steps)?,
            envs: size("envs", c.envs)?,
            agents: size("agents", c.agents)?,
            obs_dim: size("obs_dim", c.obs_dim)?,
            state_dim: size("state_dim", c.state_dim)?,
            action_dim: size("action_dim", c.action_dim)?,
            obs: c.obs,
            state: c.state,
            actions: c.actions,
            logp: c.logp,
            rewards: c.rewards,
            agent_rewards: c.agent_rewards,
            terminated: c.terminated,
            truncated: c.truncated,
            valid: c.valid,
            bootstrap: c
                .bootstrap
                .into_iter()
                .map(|b| Bootstrap {
                    t: b.t,
                    env: b.env,
                    obs: b.obs,
                    state: b.state,
                })
                .collect(),
            last_obs: c.last_obs,
            last_state: c.last_state,
            high: c
                .high
                .map(|h| boxpush_sim::HighLevelSteps {
                    dim: h.dim as usize,
                    rows: h.rows,
                    obs: h.obs,
                    actions: h.actions,
                    logp: h.logp,
                    last_obs: h.last_obs,
                    forced: h.forced,
                    rewards: h.rewards,
                    robot_rewards: h.robot_rewards,
                    teacher: h.teacher,
                })
                .unwrap_or_default(),
            group_size: size("group_size", c.group_size)?,
            policy_version: c.policy_version,
            stage: c.stage,
            actor_id: c.actor_id,
            episodes: c
                .episodes
                .into_iter()
                .map(|e| {
                    let mut components = [0.0; NUM_COMPONENTS];
                    for (d, s) in components.iter_mut().zip(&e.components) {
                        *d = *s;
                    }
                    EpisodeStats {
                        env: e.env as usize,
                        group: e.group as usize,
                        ret: e.ret,
                        length: e.length,
                        success: e.success,
                        delivered_frac: e.delivered_frac,
                        large_frac: e.large_frac,
                        small_frac: e.small_frac,
                        components,
                        // Not on the wire: only local evals read them.
                        last_delivery: 0,
                        delivery_steps: Default::default(),
                        boxes_left: 0,
                        left_on_wall: 0,
                        left_in_corner: 0,
                    }
                })
                .collect(),
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_rejection() {
        let t = Trajectory {
            steps: 2,
            envs: 1,
            agents: 1,
            obs_dim: 2,
            state_dim: 1,
            action_dim: 1,
            obs: vec![0.0, 1.0, 2.0, 3.0],
            state: vec![0.5, 0.6],
            actions: vec![0.1, 0.2],
            logp: vec![-1.0, -2.0],
            rewards: vec![1.0, 2.0],
            agent_rewards: vec![0.5, 1.5],
            terminated: vec![false, false],
            truncated: vec![false, true],
            valid: vec![true, true],
            bootstrap: vec![Bootstrap {
                t: 1,
                env: 0,
                obs: vec![4.0, 5.0],
                state: vec![0.7],
            }],
            last_obs: vec![6.0, 7.0],
            last_state: vec![0.8],
            group_size: 1,
            policy_version: 3,
            stage: 1,
            actor_id: "a".into(),
            episodes: vec![EpisodeStats {
                env: 0,
                ret: 3.0,
                length: 2,
                ..EpisodeStats::default()
            }],
            high: boxpush_sim::HighLevelSteps {
                dim: 1,
                rows: vec![0],
                obs: vec![0.5],
                actions: vec![1.0],
                logp: vec![-0.7],
                last_obs: vec![0.25],
                forced: vec![true],
                rewards: Vec::new(),
                robot_rewards: vec![0.25],
                teacher: vec![0.0],
            },
        };
        let c = chunk_from_trajectory(&t, "s", 9);
        assert_eq!(c.chunk_id, 9);
        let back = Trajectory::try_from(c.clone()).unwrap();
        assert_eq!(back, t);
        let mut bad = c;
        bad.episodes[0].components = vec![0.0; NUM_COMPONENTS + 1];
        assert!(matches!(
            Trajectory::try_from(bad),
            Err(ConvertError::Components { index: 0, .. })
        ));
    }
}
