//! The `Scenario` trait, the environment spec it declares, and the reward breakdown.
//!
//! A scenario is a small plug-in (cf. VMAS's `BaseScenario`): it builds a world for a start
//! state, writes observations and the global state into caller-owned buffers (no allocation in
//! the hot loop), and computes the team reward with named components.

use rand_chacha::ChaCha8Rng;

use crate::config::{Drive, ScenarioConfig};
use crate::error::Result;
use crate::world::World;

/// Names of the reward components, in the order of [`RewardBreakdown::components`].
pub const REWARD_COMPONENTS: [&str; NUM_COMPONENTS] =
    ["dist", "coop", "goal", "explore", "approach", "time"];

/// Number of reward components.
pub const NUM_COMPONENTS: usize = 6;

/// One named, contiguous block of an observation or state vector.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Segment {
    /// What the block holds, e.g. `box[0].rel_pos`.
    pub name: String,
    /// Offset into the vector.
    pub offset: usize,
    /// Number of floats.
    pub len: usize,
}

/// Shapes and bounds an environment declares; learners size their networks from it.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EnvSpec {
    /// Registry name.
    pub scenario: String,
    /// Number of robots.
    pub agents: usize,
    /// Number of boxes.
    pub boxes: usize,
    /// Per-agent observation length (the same for every agent, padded where needed).
    pub obs_dim: usize,
    /// Global state length (for centralized critics).
    pub state_dim: usize,
    /// Per-agent action length.
    pub action_dim: usize,
    /// Per-agent lower action bounds, `agents × action_dim`.
    pub action_low: Vec<f32>,
    /// Per-agent upper action bounds, `agents × action_dim`.
    pub action_high: Vec<f32>,
    /// Drive model of each robot (what its two action values mean).
    pub drives: Vec<Drive>,
    /// Episode length (truncation).
    pub max_steps: u32,
    /// Observation layout.
    pub obs_layout: Vec<Segment>,
    /// Global state layout.
    pub state_layout: Vec<Segment>,
}

/// One step's team reward and its components (already weighted).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RewardBreakdown {
    /// Sum of the components.
    pub team: f32,
    /// Weighted components, in [`REWARD_COMPONENTS`] order.
    pub components: [f32; NUM_COMPONENTS],
}

/// Task progress of one env.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Info {
    /// Boxes delivered so far.
    pub delivered: usize,
    /// Boxes in the scenario.
    pub boxes: usize,
    /// Large boxes touched by at least two robots right now.
    pub coop_contacts: usize,
    /// Sum over boxes of the box-to-goal distance.
    pub total_distance: f32,
}

/// A box-pushing task: the world's start state, what robots see, and how they are rewarded.
pub trait Scenario: Send + Sync {
    /// The shapes this scenario produces.
    fn spec(&self) -> &EnvSpec;
    /// The typed config it was built from.
    fn config(&self) -> &ScenarioConfig;
    /// Builds a fresh world for a start state drawn from `rng`.
    fn reset(&self, rng: &mut ChaCha8Rng) -> Result<World>;
    /// Writes agent `agent`'s local observation into `out` (`obs_dim` floats).
    fn observe(&self, world: &World, agent: usize, out: &mut [f32]);
    /// Writes the global state into `out` (`state_dim` floats).
    fn global_state(&self, world: &World, out: &mut [f32]);
    /// Length of the per-env reward memory (e.g. last distances for progress terms).
    fn memory_len(&self) -> usize;
    /// Fills the reward memory for a freshly reset world.
    fn init_memory(&self, world: &World, memory: &mut [f32]);
    /// Computes the reward of the step just taken and latches deliveries. `memory` holds what
    /// [`Scenario::init_memory`] or the previous step left and is updated; `per_agent` receives
    /// each robot's own reward.
    fn reward(
        &self,
        world: &mut World,
        memory: &mut [f32],
        per_agent: &mut [f32],
    ) -> RewardBreakdown;
    /// True once the task is complete (every box delivered).
    fn terminated(&self, world: &World) -> bool;
    /// Progress counters.
    fn info(&self, world: &World) -> Info;
}
