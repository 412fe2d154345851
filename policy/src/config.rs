//! What a rollout worker needs to know about a run: the scenario, the policy's architecture
//! and the shape of the chunks it collects. The learner derives it from its training config
//! and sends it to actors in `RegisterResponse.actor_config_json`; actors never see the
//! learner's own hyperparameters.

use std::sync::Arc;

use boxpush_sim::{Scenario, ScenarioConfig};
use serde::{Deserialize, Serialize};

use crate::agent::low_level_spec;
use crate::error::Result;
use crate::hierarchy::HierarchyConfig;
use crate::model::{Arch, NetSpec};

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
    /// every chunk is made by the newest policy (see `TrainConfig::lockstep_actors`).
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
