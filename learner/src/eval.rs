//! `boxpush eval`: runs a checkpoint's policy for N episodes.

use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use boxpush_sim::{VecEnv, VecEnvConfig};

use crate::checkpoint;
use crate::error::{LearnerError, Result};
use crate::model::{NetSpec, actor_only, import};

/// Evaluation result (`--json`).
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// Checkpoint evaluated.
    pub checkpoint: String,
    /// Scenario.
    pub scenario: String,
    /// Episodes.
    pub episodes: usize,
    /// Fraction of episodes that delivered every box.
    pub success_rate: f32,
    /// Mean team return.
    pub mean_return: f32,
    /// Mean fraction of boxes delivered.
    pub boxes_delivered_frac: f32,
    /// Mean episode length.
    pub mean_episode_steps: f32,
    /// Policy version of the checkpoint.
    pub policy_version: u64,
}

/// Evaluates the actor of a checkpoint on its own scenario (or on `overrides` of it).
pub fn evaluate(
    path: &Path,
    episodes: usize,
    deterministic: bool,
    seed: u64,
    envs: usize,
    overrides: &[String],
) -> Result<EvalReport> {
    let path = checkpoint::resolve(path)?;
    let (meta, _) = checkpoint::load(&path)?;
    let mut env_cfg = meta.config.env.clone();
    env_cfg
        .apply_overrides(overrides)
        .map_err(|e| LearnerError::config(e.to_string()))?;
    let scenario = boxpush_sim::scenarios::build(&meta.config.scenario, env_cfg)
        .map_err(|e| LearnerError::config(e.to_string()))?;
    let spec = NetSpec::from_env(scenario.spec())?;
    checkpoint::check_compatible(&meta, &spec)?;
    let (varmap, actor) = actor_only(&meta.config.arch(), &spec)?;
    import(
        &varmap,
        "actor.",
        &std::fs::read(&path).map_err(|source| LearnerError::Io {
            path: path.display().to_string(),
            source,
        })?,
    )?;
    let mut env = VecEnv::new(
        scenario,
        VecEnvConfig {
            num_envs: envs.max(1),
            // Evaluation seeds are disjoint from training's.
            seed: seed.wrapping_add(1 << 40),
            group_size: 1,
            threads: 1,
        },
    )
    .map_err(|e| LearnerError::config(e.to_string()))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut done = Vec::new();
    while done.len() < episodes {
        let (a, _) = actor.act(&env.obs, &mut rng, deterministic)?;
        env.step(&a)
            .map_err(|e| LearnerError::config(e.to_string()))?;
        done.extend(env.drain_episodes());
    }
    done.truncate(episodes);
    let (mean_return, success_rate, boxes_delivered_frac, mean_episode_steps, _) =
        boxpush_sim::rollout::summarize(&done);
    Ok(EvalReport {
        checkpoint: path.display().to_string(),
        scenario: meta.config.scenario.clone(),
        episodes,
        success_rate,
        mean_return,
        boxes_delivered_frac,
        mean_episode_steps,
        policy_version: meta.version,
    })
}
