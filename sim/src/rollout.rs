//! Runs a scripted policy for E episodes over a `VecEnv` and summarises the result.

use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use crate::error::Result;
use crate::policy::ScriptedPolicy;
use crate::scenario::{NUM_COMPONENTS, Scenario};
use crate::vec_env::{EpisodeStats, VecEnv, VecEnvConfig};

/// Summary printed by `boxpush sim rollout --json`.
#[derive(Clone, Debug, Serialize)]
pub struct RolloutReport {
    /// Scenario name.
    pub scenario: String,
    /// Episodes summarised.
    pub episodes: usize,
    /// Mean undiscounted team return.
    pub mean_return: f32,
    /// Fraction of episodes that delivered every box.
    pub success_rate: f32,
    /// Mean fraction of boxes delivered.
    pub boxes_delivered_frac: f32,
    /// Mean fraction of large boxes delivered.
    pub large_delivered_frac: f32,
    /// Mean fraction of small boxes delivered.
    pub small_delivered_frac: f32,
    /// Mean episode length.
    pub mean_episode_steps: f32,
    /// Mean return per reward component (see `REWARD_COMPONENTS`).
    pub mean_components: [f32; NUM_COMPONENTS],
    /// Fingerprint of every env's whole trajectory (hex).
    pub state_hash: String,
    /// Env steps taken.
    pub env_steps: u64,
    /// Env steps per second of wall time (policy included).
    pub env_steps_per_s: f64,
}

/// Means over a set of finished episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Summary {
    /// Mean undiscounted team return.
    pub mean_return: f32,
    /// Fraction of episodes that delivered every box.
    pub success_rate: f32,
    /// Mean fraction of boxes delivered.
    pub boxes_delivered_frac: f32,
    /// Mean fraction of large boxes delivered.
    pub large_delivered_frac: f32,
    /// Mean fraction of small boxes delivered.
    pub small_delivered_frac: f32,
    /// Mean episode length.
    pub mean_episode_steps: f32,
    /// Mean return per reward component (see `REWARD_COMPONENTS`).
    pub components: [f32; NUM_COMPONENTS],
}

/// Summarises finished episodes.
pub fn summarize(eps: &[EpisodeStats]) -> Summary {
    let k = eps.len().max(1) as f32;
    let mut comps = [0.0; NUM_COMPONENTS];
    for e in eps {
        for (c, v) in comps.iter_mut().zip(e.components) {
            *c += v / k;
        }
    }
    let mean = |f: fn(&EpisodeStats) -> f32| eps.iter().map(f).sum::<f32>() / k;
    Summary {
        mean_return: mean(|e| e.ret),
        success_rate: eps.iter().filter(|e| e.success).count() as f32 / k,
        boxes_delivered_frac: mean(|e| e.delivered_frac),
        large_delivered_frac: mean(|e| e.large_frac),
        small_delivered_frac: mean(|e| e.small_frac),
        mean_episode_steps: mean(|e| e.length as f32),
        components: comps,
    }
}

/// Runs `policy` until `episodes` episodes have finished; the first `episodes` to finish are
/// summarised (deterministic: envs finish in a fixed order for fixed seeds).
pub fn rollout(
    scenario: Arc<dyn Scenario>,
    policy: &mut dyn ScriptedPolicy,
    episodes: usize,
    cfg: VecEnvConfig,
) -> Result<RolloutReport> {
    let name = scenario.spec().scenario.clone();
    let mut env = VecEnv::new(scenario, cfg)?;
    let spec = env.spec().clone();
    let mut actions = vec![0.0; env.num_envs() * spec.agents * spec.action_dim];
    let mut done = Vec::new();
    let mut steps = 0u64;
    let start = Instant::now();
    while done.len() < episodes {
        policy.act(&env, &mut actions);
        env.step(&actions)?;
        steps += env.was_active.iter().filter(|a| **a).count() as u64;
        done.extend(env.drain_episodes());
    }
    let secs = start.elapsed().as_secs_f64();
    done.truncate(episodes);
    let Summary {
        mean_return,
        success_rate,
        boxes_delivered_frac,
        large_delivered_frac,
        small_delivered_frac,
        mean_episode_steps,
        components: mean_components,
    } = summarize(&done);
    Ok(RolloutReport {
        scenario: name,
        episodes,
        mean_return,
        success_rate,
        boxes_delivered_frac,
        large_delivered_frac,
        small_delivered_frac,
        mean_episode_steps,
        mean_components,
        state_hash: format!("{:016x}", env.state_hash()),
        env_steps: steps,
        env_steps_per_s: steps as f64 / secs.max(1e-9),
    })
}
