//! `boxpush eval`: runs a checkpoint's policy for N episodes.

use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use boxpush_sim::scripted::ScriptedPolicy;
use boxpush_sim::{VecEnv, VecEnvConfig};

use crate::checkpoint;
use crate::error::{LearnerError, Result};
use boxpush_policy::agent::{Agent, build_agent, low_level_spec};
use boxpush_policy::hierarchy::Plan;
use boxpush_policy::model::import;

/// Evaluation result (`--json`).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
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
    /// Mean fraction of large boxes delivered.
    pub large_delivered_frac: f32,
    /// Mean fraction of small boxes delivered.
    pub small_delivered_frac: f32,
    /// Mean episode length.
    pub mean_episode_steps: f32,
    /// Policy version of the checkpoint.
    pub policy_version: u64,
    /// The episodes that did not deliver every box: how far they got, and whether they were
    /// still delivering when time ran out.
    pub unfinished: boxpush_sim::Unfinished,
    /// When each episode's first, second, ... delivery came (see
    /// [`boxpush_sim::DeliveryTimes`]); not read back from JSON.
    #[serde(default, skip_deserializing)]
    pub delivery_times: boxpush_sim::DeliveryTimes,
}

/// A checkpoint's policy behind the simulator's [`ScriptedPolicy`] interface, so the
/// renderer (and anything else that drives a `VecEnv` with a policy) can run it.
pub struct LearnedPolicy {
    agent: Agent,
    plans: Vec<Plan>,
    rng: ChaCha8Rng,
    deterministic: bool,
}

impl ScriptedPolicy for LearnedPolicy {
    fn act(&mut self, env: &VecEnv, actions: &mut [f32]) {
        self.plans.resize(env.num_envs(), Plan::default());
        for i in 0..env.num_envs() {
            if env.world(i).t == 0 {
                self.plans[i] = Plan::default();
            }
        }
        match self
            .agent
            .act(&env.obs, &mut self.plans, &mut self.rng, self.deterministic)
        {
            Ok((st, _)) => actions.copy_from_slice(&st.actions),
            Err(e) => {
                tracing::error!(error = %e, "policy failed; acting with zeros");
                actions.fill(0.0);
            }
        }
    }
}

/// Loads a checkpoint's policy for `scenario` (the checkpoint's own scenario config unless
/// `overrides` change it), returning the scenario and the policy.
pub fn load_policy(
    path: &Path,
    overrides: &[String],
    seed: u64,
    deterministic: bool,
) -> Result<(std::sync::Arc<dyn boxpush_sim::Scenario>, LearnedPolicy)> {
    let path = checkpoint::resolve(path)?;
    let (meta, _) = checkpoint::load(&path)?;
    let mut env_cfg = meta.config.env.clone();
    env_cfg.apply_overrides(overrides)?;
    let scenario = boxpush_sim::scenarios::build(&meta.config.scenario, env_cfg)?;
    let spec = low_level_spec(scenario.spec(), &meta.config.hierarchy)?;
    checkpoint::check_compatible(&meta, &spec)?;
    let (varmap, agent) =
        build_agent(&meta.config.arch(), scenario.spec(), &meta.config.hierarchy)?;
    import(
        &varmap,
        "",
        &std::fs::read(&path).map_err(|source| LearnerError::Io {
            path: path.display().to_string(),
            source,
        })?,
    )?;
    Ok((
        scenario,
        LearnedPolicy {
            agent,
            plans: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            deterministic,
        },
    ))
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
    let (scenario, policy) = load_policy(&path, overrides, seed, deterministic)?;
    let agent = policy.agent;
    let mut env = VecEnv::new(
        scenario,
        VecEnvConfig {
            num_envs: envs.max(1),
            // Evaluation seeds are disjoint from training's.
            seed: seed.wrapping_add(1 << 40),
            group_size: 1,
            threads: 1,
        },
    )?;
    let sm = run_episodes(&agent, &mut env, episodes, seed, deterministic)?;
    Ok(EvalReport {
        checkpoint: path.display().to_string(),
        scenario: meta.config.scenario.clone(),
        episodes,
        success_rate: sm.success_rate,
        mean_return: sm.mean_return,
        boxes_delivered_frac: sm.boxes_delivered_frac,
        large_delivered_frac: sm.large_delivered_frac,
        small_delivered_frac: sm.small_delivered_frac,
        mean_episode_steps: sm.mean_episode_steps,
        policy_version: meta.version,
        unfinished: sm.unfinished,
        delivery_times: sm.delivery_times,
    })
}

/// A deterministic eval of in-memory actor weights (`Learner::actor_weights`) on curriculum
/// stage `stage` of `cfg`: `episodes` episodes from seed `seed` (disjoint from training's).
pub fn evaluate_weights(
    cfg: &crate::config::TrainConfig,
    stage: usize,
    weights: &[u8],
    episodes: usize,
    seed: u64,
) -> Result<boxpush_sim::Summary> {
    let rc = cfg.rollout_at(stage)?;
    let (scenario, _) = rc.scenario()?;
    let (varmap, agent) = build_agent(&rc.arch, scenario.spec(), &rc.hierarchy)?;
    import(&varmap, "", weights)?;
    let mut env = VecEnv::new(
        scenario,
        VecEnvConfig {
            num_envs: episodes.clamp(1, 16),
            seed: seed.wrapping_add(1 << 41),
            group_size: 1,
            threads: 1,
        },
    )?;
    run_episodes(&agent, &mut env, episodes, seed, true)
}

/// Runs `agent` on `env` until `episodes` episodes finish and summarises the first ones
/// (deterministic for fixed seeds: envs finish in a fixed order).
fn run_episodes(
    agent: &Agent,
    env: &mut VecEnv,
    episodes: usize,
    seed: u64,
    deterministic: bool,
) -> Result<boxpush_sim::Summary> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut done = Vec::new();
    let mut plans = vec![Plan::default(); env.num_envs()];
    while done.len() < episodes {
        let (st, targets) = agent.act(&env.obs, &mut plans, &mut rng, deterministic)?;
        for (i, t) in targets.iter().enumerate() {
            if !t.is_empty() {
                env.set_targets(i, t);
                env.set_routes(i, &plans[i].via);
            }
        }
        env.step(&st.actions)?;
        for (i, plan) in plans.iter_mut().enumerate() {
            if env.terminated[i] || env.truncated[i] {
                *plan = Plan::default();
            }
        }
        done.extend(env.drain_episodes());
    }
    done.truncate(episodes);
    Ok(boxpush_sim::summarize(&done))
}
