//! The `Scenario` trait, the environment spec it declares, and the reward breakdown.
//!
//! A scenario is a small plug-in (cf. VMAS's `BaseScenario`): it builds a world for a start
//! state, writes observations and the global state into caller-owned buffers (no allocation in
//! the hot loop), and computes the team reward with named components.

use rand_chacha::ChaCha8Rng;

use crate::config::{Drive, ScenarioConfig};
use crate::world::{Layout, World};

/// Names of the reward components, in the order of [`RewardBreakdown::components`].
pub const REWARD_COMPONENTS: [&str; NUM_COMPONENTS] =
    ["dist", "coop", "goal", "explore", "approach", "time"];

/// Number of reward components.
pub const NUM_COMPONENTS: usize = 6;

/// Which components are shaping for the pushing skill (explore, approach) rather than the
/// task (box progress, cooperation, deliveries, time).
pub const SHAPING_COMPONENTS: [bool; NUM_COMPONENTS] = [false, false, false, true, true, false];

/// The task reward of one step: its components without the shaping terms. What a learned
/// high level is trained on, since the approach shaping re-bases when a robot's box changes
/// and so pays again for every switch of box.
pub fn task_reward(components: &[f32; NUM_COMPONENTS]) -> f32 {
    components
        .iter()
        .zip(SHAPING_COMPONENTS)
        .filter(|(_, shaping)| !shaping)
        .map(|(c, _)| c)
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_task_reward_leaves_out_explore_and_approach() {
        // dist 1, coop 0.5, goal 5, explore 0.25, approach 2, time −0.01.
        let c = [1.0, 0.5, 5.0, 0.25, 2.0, -0.01];
        assert!((task_reward(&c) - 6.49).abs() < 1e-6);
        assert_eq!(REWARD_COMPONENTS[3], "explore");
        assert_eq!(REWARD_COMPONENTS[4], "approach");
    }
}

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

/// A block of `count` tokens of `width` floats each, one per entity of one kind (boxes, other
/// robots), in a fixed entity order so that token k always describes the same entity.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EntityBlock {
    /// Entity kind, e.g. `box` or `robot`.
    pub kind: String,
    /// Offset of the first token in the observation.
    pub offset: usize,
    /// Number of tokens.
    pub count: usize,
    /// Floats per token.
    pub width: usize,
    /// Index, within a token, of the visibility mask (1 = the entity is seen and present).
    pub mask: usize,
    /// Indices, within a token, of 0/1 flags (not normalised by running statistics).
    pub flags: Vec<usize>,
    /// Names of the token's features, in order.
    pub features: Vec<String>,
}

/// The structure of a per-agent observation: a robot's own features followed by entity
/// tokens. Entity encoders (deep sets, attention), observation normalisation and the box
/// assignment layer all read the observation through this, not through hard-coded offsets.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ObsStructure {
    /// Length of the robot's own block, which starts at offset 0.
    pub own: usize,
    /// Indices of 0/1 flags within the own block.
    pub own_flags: Vec<usize>,
    /// Entity token blocks, after the own block.
    pub entities: Vec<EntityBlock>,
    /// Own features appended after the entity tokens by a policy layer (a box assignment's
    /// target block); 0 for a scenario's own observation.
    pub tail: usize,
    /// Indices of 0/1 flags within the tail.
    pub tail_flags: Vec<usize>,
}

impl ObsStructure {
    /// Observation length this structure describes.
    pub fn len(&self) -> usize {
        let tokens = self
            .entities
            .iter()
            .map(|e| e.offset + e.count * e.width)
            .max()
            .unwrap_or(self.own);
        tokens.max(self.own) + self.tail
    }

    /// Whether the structure describes an empty observation.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The entity block of `kind`, if the observation has one.
    pub fn block(&self, kind: &str) -> Option<&EntityBlock> {
        self.entities.iter().find(|e| e.kind == kind)
    }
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
    /// Own block and entity tokens of the observation.
    pub obs_structure: ObsStructure,
    /// Half extents of the arena (m): `self.pos` in the observation is position / half.
    pub arena_half: [f32; 2],
    /// Side length of every box (m), in box order.
    pub box_sizes: Vec<f32>,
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
    /// Large boxes delivered so far.
    pub delivered_large: usize,
    /// Large boxes in the scenario.
    pub large: usize,
    /// Large boxes touched by at least two robots right now.
    pub coop_contacts: usize,
    /// Sum over boxes of the box-to-goal distance.
    pub total_distance: f32,
    /// Undelivered boxes pinned against at least one arena wall ([`World::walls_pinning`]).
    pub left_on_wall: usize,
    /// Undelivered boxes pinned against two walls (in a corner).
    pub left_in_corner: usize,
}

/// A box-pushing task: the world's start state, what robots see, and how they are rewarded.
pub trait Scenario: Send + Sync {
    /// The shapes this scenario produces.
    fn spec(&self) -> &EnvSpec;
    /// The typed config it was built from.
    fn config(&self) -> &ScenarioConfig;
    /// Draws a start state from `rng`. Never fails for a scenario that was built: a config
    /// whose start states cannot be drawn is rejected when the scenario is built.
    fn sample_layout(&self, rng: &mut ChaCha8Rng) -> Layout;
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
    /// each robot's own reward, and `per_agent_task` each robot's share of the task reward: the
    /// task terms (box progress, cooperation, delivery) of the box it was sent to, and the time
    /// cost (what a learned high level pays each robot's choice with,
    /// `hierarchy.high_reward = target`).
    fn reward(
        &self,
        world: &mut World,
        memory: &mut [f32],
        per_agent: &mut [f32],
        per_agent_task: &mut [f32],
    ) -> RewardBreakdown;
    /// True once the task is complete (every box delivered).
    fn terminated(&self, world: &World) -> bool;
    /// Progress counters.
    fn info(&self, world: &World) -> Info;
}
