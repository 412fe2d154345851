//! The high-level layer of the box-pushing study's second step ("Hierarchical and
//! Heterogeneous MARL for Coordinated Multi-Robot Box-Pushing"): who pushes which box.
//!
//! A [`Hierarchy`] sits between the environment's observations and the low-level pushing
//! policy. From the *joint* observation of an env's robots (a team-level planner may see what
//! any of its robots sees) it reconstructs where the visible boxes and their goals are, decides
//! which robot works on which box, and gives every robot an **egocentric low-level
//! observation** built around that decision:
//!
//! | block | floats | meaning |
//! |---|---|---|
//! | own | 11 | the robot's own block of the scenario observation |
//! | target | 18 | its box: rel pos, velocity, goal rel. to box, goal rel. to robot, cos/sin 4θ, large, touching me, delivered (0), present; its partner's rel pos and presence (large boxes need two robots); has-target |
//! | `obstacle[k]` × 3 | 8 | the nearest other boxes the robot sees: rel pos, velocity, cos/sin 4θ, large, present |
//! | `mate[k]` × 3 | 6 | the nearest other robots it sees: rel pos, rel velocity, present, same box as me |
//!
//! Its size does not depend on how many boxes or robots the scenario has, so one low-level
//! pushing skill runs (and warm-starts, `--init-from`) on any of them; what it does not need
//! — boxes far away, who else is where in the arena — the planner has already used. The
//! decision is also handed to the simulator (`VecEnv::set_targets`) so each robot's approach
//! shaping and `target` credit refer to its own box.
//!
//! On a floor with shelves (`warehouse-clutter`) the layer also rebuilds the shelves its
//! robots see and, with `sub_goals` (the default), gives each box a **sub-goal**: the next
//! corner of its shortest route around them (`boxpush_sim::plan::route`). The target block's
//! "goal" is then that sub-goal, so the low level pushes toward it, and the scripted cost and
//! the learned level's distance feature are the route's length.
//!
//! Decisions are made at the start of an episode, whenever a box is delivered, when a robot's
//! box drops out of view, and every `decide_every` steps; in between the assignment is held
//! (a [`Plan`] carries it from step to step, and `Policy.Act` clients can pass it back).
//!
//! Two deciders share this machinery:
//! - **scripted** ([`Hierarchy::scripted_assign`]): an optimal assignment (Kuhn–Munkres) of
//!   robots to box slots — one slot per small box, two per large box that is taken on, with
//!   every subset of large boxes tried — minimising robot-to-box distance plus a share of each
//!   box's distance to its goal, with a bonus for keeping the current box. Robots left over
//!   join a large box being pushed.
//! - **learned**: a categorical policy over the visible boxes, trained by the same PPO core
//!   (see `boxpush_learner`). Each robot draws its own box, or, with `joint`, the robots'
//!   log-probabilities (Gumbel-perturbed when sampling) are the scores of the same slot
//!   assignment the scripted level solves ([`Hierarchy::joint_assign`]), so the team decides
//!   at once.
//!   On a floor with shelves a choice is a box and one of its [`ROUTES`] candidate routes
//!   (`choose_waypoints`, [`Hierarchy::route_via`]): around the shelves, or around the shelves
//!   and the other boxes; the plan carries each box's route (`Plan::via`).

mod assign;
mod decide;
#[cfg(test)]
mod tests;

use boxpush_sim::EnvSpec;
use boxpush_sim::plan::Route;
use boxpush_sim::world::Shelf;
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};

/// Which high-level layer runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum HierarchyKind {
    /// No box assignment: the policy sees the environment's observation as it is.
    None,
    /// Kuhn–Munkres assignment of robots to boxes.
    Scripted,
    /// A learned categorical policy chooses each robot's box.
    Learned,
}

impl HierarchyKind {
    /// Every kind, for error messages.
    pub const ALL: [HierarchyKind; 3] = [Self::None, Self::Scripted, Self::Learned];

    /// Command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Scripted => "scripted",
            Self::Learned => "learned",
        }
    }
}

impl std::fmt::Display for HierarchyKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for HierarchyKind {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| PolicyError::UnknownChoice {
                what: "hierarchy",
                name: s.to_string(),
                valid: "none, scripted, learned".into(),
            })
    }
}

/// Settings of the high-level layer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HierarchyConfig {
    /// Which layer.
    pub kind: HierarchyKind,
    /// Re-decide at least every this many steps (deliveries and lost boxes also trigger).
    /// Unset: the kind's own period ([`HierarchyConfig::decide_every`]); a resolved training
    /// config always records the number it used.
    #[serde(default)]
    pub decide_every: Option<u32>,
    /// Scripted: metres of cost saved by keeping a robot on its current box (hysteresis).
    pub keep_bonus: f32,
    /// Training only: the keep bonus while training (unset: `keep_bonus`), as
    /// `train_blocked_penalty` is for the blocked penalty. The policy itself (`eval`,
    /// `Policy.Act`, export) always uses `keep_bonus`: held longer on one box, the low level
    /// learns its pushes from longer stretches, and served, the team re-solves its assignment
    /// afresh.
    #[serde(default)]
    pub train_keep_bonus: Option<f32>,
    /// Scripted: weight of a box's distance to its goal in the cost of working on it, so that
    /// boxes close to delivery are preferred.
    pub goal_weight: f32,
    /// Scripted: metres of cost added to a box whose straight path to its goal runs into
    /// another box, so that clear boxes go first and blocked ones wait until deliveries (which
    /// leave the world) clear the way.
    pub blocked_penalty: f32,
    /// Training only: the blocked penalty of the scripted cost while training (unset:
    /// `blocked_penalty`), in the rollout workers that collect training data and, for a learned
    /// level's prior, in the learner that scores their choices. The policy itself (`eval`,
    /// `Policy.Act`, export) always uses `blocked_penalty`.
    #[serde(default)]
    pub train_blocked_penalty: Option<f32>,
    /// Scripted: metres of cost added to each robot put on a large box, so that small boxes
    /// (one robot each, a skill learned much sooner) go first and pairs form once they are
    /// done.
    pub large_penalty: f32,
    /// Learned: a choice of a large box that no other robot made also brings a partner (the
    /// nearest robot not on a large box, idle ones first), so that one robot's decision can
    /// take on a box that needs two. The partner's own choice is overridden and recorded as
    /// forced, and carries no policy gradient. `false`: every robot's choice stands alone.
    #[serde(default = "yes")]
    pub pair_large: bool,
    /// Learned: decide for the team at once. The robots' log-probabilities of each choice
    /// (plus Gumbel noise when sampling) are the scores of an optimal assignment under the
    /// scripted level's rules ([`Hierarchy::joint_assign`]: one robot per small box, two per
    /// large box taken on), so pairing and exclusivity come from the solver and learning goes
    /// into the scores. Each robot's executed choice trains with its own log-probability, and
    /// `pair_large` does not apply. `false`: every robot draws its own choice. Unset: `false`
    /// (what checkpoints from before this key meant); a training config resolves it to `true`
    /// for a learned level ([`HierarchyConfig::joint`]) and records it.
    #[serde(default)]
    pub joint: Option<bool>,
    /// Learned: the reward of the high level's options.
    #[serde(default)]
    pub high_reward: HighReward,
    /// Learned: weight of the imitation term that pulls the high level's choices toward the
    /// scripted assigner's (the cross-entropy to its choice at every decision, added to the
    /// PPO loss; "kickstarting" with the scripted level as teacher). 0: no teacher, and
    /// actors send no teacher choices. Unset: 0 (what checkpoints from before this default
    /// meant); a training config resolves it to 1 for a learned level and records it
    /// ([`HierarchyConfig::teacher_weight`]).
    #[serde(default)]
    pub teacher_coef: Option<f32>,
    /// Learned: the fraction of the run's budget (its steps, or its wall time when that ends it
    /// first) over which `teacher_coef` falls linearly to 0 (1: over the whole run; above 1,
    /// part of the weight is left at the end, half of it at 2).
    #[serde(default = "one")]
    pub teacher_frac: f32,
    /// Learned, training only: the entropy bonus of the high level's choices.
    #[serde(default = "hundredth")]
    pub ent_coef: f32,
    /// Learned, training only: the high level's step size as a multiple of the low level's
    /// (which it follows through the same annealing).
    #[serde(default = "one")]
    pub lr_scale: f32,
    /// Learned: logits per metre of the scripted level's cost. Each choice's logit is the
    /// network's output minus `prior` × the scripted cost of that robot working on that box
    /// ([`Hierarchy::prior_cost`]: the same distance, route length, keep bonus and penalties
    /// the scripted assignment sums), so an untrained level decides as the scripted one does
    /// and learning goes into the difference; it also decides on the scripted level's period.
    /// 0: the network alone, every 100 steps. Unset: 0 (what checkpoints from before this key
    /// meant).
    #[serde(default)]
    pub prior: f32,
    /// On a floor with shelves, each box's goal in the low level's target block is its
    /// sub-goal (the next corner of its route around the shelves the team sees,
    /// `boxpush_sim::plan::route`), and the scripted cost and the learned level's distance
    /// measure the route's length. `false`, or no shelves: the goal and straight lines.
    #[serde(default = "yes")]
    pub sub_goals: bool,
    /// Learned, on a floor with shelves (with `sub_goals`): each choice is a box *and* the
    /// route it is pushed along, one of [`ROUTES`] candidate waypoints: the next corner of its
    /// route around the shelves (the scripted level's sub-goal), or the next corner of its
    /// route around the shelves and the other boxes. The chosen waypoint is the box's sub-goal
    /// until the next decision. `false` (the default: it delivered fewer boxes, docs/results.md),
    /// or no shelves: a box, and the first route.
    #[serde(default)]
    pub choose_waypoints: bool,
    /// Which box a robot that a decision left without one joins ([`Hierarchy::fill_idle`]),
    /// in the policy (`eval`, `Policy.Act`, export). Unset: `any` (what checkpoints from
    /// before this key meant).
    #[serde(default)]
    pub idle: IdleHelp,
    /// The same for the rollout workers that collect training data. Apart from `idle`: a
    /// robot left without a box in training learns from the team's reward and no box of its
    /// own, while served, the same robot does best keeping out of a small box's way
    /// (docs/results.md, "What limits full success").
    #[serde(default)]
    pub train_idle: IdleHelp,
}

/// The scripted level's cost as the learned level's logits ([`HierarchyConfig::prior`]): what
/// [`Hierarchy::scripted_assign`] charges a robot for a box, read from that box's floats of the
/// learned level's observation ([`hl_field`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prior {
    /// Logits per metre of cost.
    pub weight: f32,
    /// The scripted level's settings of the same names.
    pub goal_weight: f32,
    /// See [`HierarchyConfig::keep_bonus`].
    pub keep_bonus: f32,
    /// See [`HierarchyConfig::blocked_penalty`].
    pub blocked_penalty: f32,
    /// See [`HierarchyConfig::large_penalty`].
    pub large_penalty: f32,
}

impl Prior {
    /// Metres by which "none" costs more than a robot's costliest box
    /// ([`Prior::none_cost`]).
    pub const NONE_MARGIN: f32 = 1.0;

    /// The prior of a learned level under `cfg`; `None` for another kind or a weight of 0.
    pub fn of(cfg: &HierarchyConfig) -> Option<Self> {
        (cfg.kind == HierarchyKind::Learned && cfg.prior > 0.0).then_some(Self {
            weight: cfg.prior,
            goal_weight: cfg.goal_weight,
            keep_bonus: cfg.keep_bonus,
            blocked_penalty: cfg.blocked_penalty,
            large_penalty: cfg.large_penalty,
        })
    }

    /// The scripted cost (m) of the box whose [`HL_PER_BOX`] floats are `f`: the robot's
    /// distance to it, `goal_weight` × its distance to its goal × the robot's share of it
    /// (half of a large box), less the keep bonus when the robot is on it, plus the blocked
    /// and large penalties.
    pub fn cost(&self, f: &[f32]) -> f32 {
        self.cost_via(f, 0)
    }

    /// The same along candidate route `k` of the box ([`Hierarchy::route_via`]): the length is
    /// that route's ([`hl_field::route_fields`]).
    pub fn cost_via(&self, f: &[f32], k: usize) -> f32 {
        use hl_field::*;
        let (to_goal, blocked) = route_fields(k);
        let share = 1.0 - 0.5 * f[LARGE];
        f[REL_X].hypot(f[REL_Y]) + self.goal_weight * f[to_goal] * share - self.keep_bonus * f[MINE]
            + self.blocked_penalty * f[blocked]
            + self.large_penalty * f[LARGE]
    }

    /// The cost of "none" for a robot whose boxes cost `costs` (every box, in box order; one
    /// that cannot be chosen has all-zero floats, so costs 0): [`Prior::NONE_MARGIN`] above
    /// the largest, or above 0 when every one is below. Every box then beats "none" for every
    /// robot, so the joint decision leaves
    /// a robot without a box only when no slot is left, as the scripted level does with its
    /// idle cost of 100 m; a fixed 100 m would put a forced "none" at a log-probability near
    /// −100 × `weight`, below what a peer's chunk may carry.
    pub fn none_cost(costs: &[f32]) -> f32 {
        costs.iter().copied().fold(0.0_f32, f32::max) + Self::NONE_MARGIN
    }
}

/// Where robots that a decision left without a box go.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IdleHelp {
    /// The nearest large box being pushed, or with none the nearest box of any kind: more
    /// force never hurts a large box.
    #[default]
    Any,
    /// The nearest large box being pushed, or with none the nearest large box; with no large
    /// box left, none: a small box needs one robot, and more crowd it.
    Large,
}

/// What the learned high level's options are rewarded with.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HighReward {
    /// The team's task reward: box progress, cooperation, deliveries and time, without the low
    /// level's shaping (explore, approach). The approach shaping re-bases when a robot's box
    /// changes, so a high level paid with it learns to switch boxes for the reward.
    #[default]
    Task,
    /// Each robot's own share of the task reward: the progress, cooperation and delivery
    /// terms of the box it was sent to, and the time cost; a robot sent to no box pays the
    /// time cost only. Each choice is credited with what its own box did, not with the other
    /// robots' boxes (the credit the low level learns from, `env.reward.credit = target`).
    Target,
    /// The team reward with every shaping term.
    Team,
}

fn yes() -> bool {
    true
}

fn one() -> f32 {
    1.0
}

fn hundredth() -> f32 {
    0.01
}

/// The scripted layer's re-decision period: its keep bonus already holds a robot on its box,
/// so frequent re-decisions cost it little.
pub const SCRIPTED_DECIDE_EVERY: u32 = 25;
/// The learned layer's: it has no hysteresis, and with a decision every 25 steps each robot
/// re-drew its box 16 times an episode, breaking up the pairs a large box needs
/// (docs/results.md, "The learned high level's decision period").
pub const LEARNED_DECIDE_EVERY: u32 = 100;

impl HierarchyConfig {
    /// The imitation weight once `progress` (0 to 1) of the run's budget is spent:
    /// `teacher_coef`, falling linearly to 0 at `teacher_frac` of it.
    pub fn teacher_coef_at(&self, progress: f64) -> f32 {
        let end = f64::from(self.teacher_frac);
        let coef = self.teacher_weight();
        if coef <= 0.0 || end <= 0.0 {
            return 0.0;
        }
        (f64::from(coef) * (1.0 - progress / end).max(0.0)) as f32
    }

    /// The imitation weight at the start of a run (`teacher_coef`; unset: 0).
    pub fn teacher_weight(&self) -> f32 {
        self.teacher_coef.unwrap_or(0.0)
    }

    /// Whether a learned level decides for the team at once (`joint`; unset: no).
    pub fn joint(&self) -> bool {
        self.kind == HierarchyKind::Learned && self.joint == Some(true)
    }

    /// The settings a run trains with: `train_keep_bonus` and `train_blocked_penalty`, where
    /// set, in place of `keep_bonus` and `blocked_penalty`, and `train_idle` in place of
    /// `idle`. The rollout workers that collect training data and the learner that scores a
    /// learned level's choices (its prior reads the same costs) both take these, so the two
    /// agree; the policy as served takes the config as it is.
    pub fn for_training(&self) -> Self {
        Self {
            keep_bonus: self.train_keep_bonus.unwrap_or(self.keep_bonus),
            blocked_penalty: self.train_blocked_penalty.unwrap_or(self.blocked_penalty),
            idle: self.train_idle,
            ..self.clone()
        }
    }

    /// Steps between periodic decisions: `decide_every` where set, else the kind's period.
    pub fn decide_every(&self) -> u32 {
        self.decide_every.unwrap_or(match self.kind {
            HierarchyKind::Learned if self.prior <= 0.0 => LEARNED_DECIDE_EVERY,
            _ => SCRIPTED_DECIDE_EVERY,
        })
    }
}

impl Default for HierarchyConfig {
    fn default() -> Self {
        Self {
            kind: HierarchyKind::None,
            decide_every: None,
            keep_bonus: 0.5,
            train_keep_bonus: None,
            goal_weight: 0.5,
            blocked_penalty: 2.0,
            train_blocked_penalty: None,
            large_penalty: 0.0,
            pair_large: true,
            joint: None,
            high_reward: HighReward::Task,
            teacher_coef: None,
            teacher_frac: 1.0,
            ent_coef: 0.01,
            lr_scale: 1.0,
            prior: 10.0,
            sub_goals: true,
            choose_waypoints: false,
            idle: IdleHelp::Any,
            train_idle: IdleHelp::Any,
        }
    }
}

/// Floats in the target block.
pub const TARGET_DIM: usize = 18;
/// The target block's 0/1 flags: large, touching me, delivered, visible (the box part mirrors
/// a box token), partner present, has target.
pub const TARGET_FLAGS: [usize; 6] = [10, 11, 12, 13, 16, 17];
/// Floats per shelf token of the raw observation the layer reads.
const SHELF_WIDTH: usize = 7;
/// Floats per box in the learned high level's observation.
pub const HL_PER_BOX: usize = 10;
/// Where, within a box's [`HL_PER_BOX`] floats of the learned high level's observation, the
/// parts of the scripted cost sit ([`Hierarchy::hl_obs`]): the box relative to the robot (x,
/// y), large, path blocked, distance to its goal, and whether the robot is on it now.
pub mod hl_field {
    /// The box's position relative to the robot, x.
    pub const REL_X: usize = 1;
    /// The same, y.
    pub const REL_Y: usize = 2;
    /// 1 for a large box.
    pub const LARGE: usize = 5;
    /// 1 when its straight path to its goal runs into another box.
    pub const BLOCKED: usize = 6;
    /// Its distance to its goal (around the shelves, its route's length).
    pub const TO_GOAL: usize = 7;
    /// 1 when the robot is on it now.
    pub const MINE: usize = 9;
    /// With a choice of waypoints ([`super::Hierarchy::routes`] = 2), seven more floats per
    /// box: the first route's waypoint relative to the box (x, y), the second route's (x, y),
    /// the second route's length and blocked flag, and whether the second route differs from
    /// the first (its choice's mask).
    pub const SUB_X: usize = 10;
    /// See [`SUB_X`].
    pub const SUB_Y: usize = 11;
    /// The second route's waypoint relative to the box, x.
    pub const ALT_X: usize = 12;
    /// The same, y.
    pub const ALT_Y: usize = 13;
    /// The second route's length to the goal.
    pub const ALT_TO_GOAL: usize = 14;
    /// 1 when the straight line to the second route's waypoint runs into another box.
    pub const ALT_BLOCKED: usize = 15;
    /// 1 when the second route is choosable (the box is, and its waypoint is not the first's).
    pub const ALT_OPEN: usize = 16;
    /// Floats per box with a choice of waypoints.
    pub const WITH_ROUTES: usize = 17;

    /// Where the length and the blocked flag that the scripted cost of candidate route `k`
    /// reads sit. The blocked flag is the box's own (its straight path to its goal) on either
    /// route, as the scripted level charges it: a detour never drops the penalty, so the cost
    /// of the second route is never below the first's and an untrained level, like the
    /// scripted one, takes the first (docs/results.md, "warehouse-clutter: the learned level
    /// choosing waypoints").
    pub fn route_fields(k: usize) -> (usize, usize) {
        if k == 0 {
            (TO_GOAL, BLOCKED)
        } else {
            (ALT_TO_GOAL, BLOCKED)
        }
    }

    /// Where candidate route `k`'s choice mask sits.
    pub fn route_mask(k: usize) -> usize {
        if k == 0 { 0 } else { ALT_OPEN }
    }
}

/// Where, in the learned level's observation, one choice's scores come from
/// ([`Hierarchy::hl_choice_offsets`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChoiceOffsets {
    /// The first of its box's floats ([`hl_field`] counts from here).
    pub base: usize,
    /// Its mask: 1 when it may be chosen.
    pub mask: usize,
    /// Its route's length to the goal.
    pub to_goal: usize,
    /// Its route's blocked flag.
    pub blocked: usize,
}

/// Candidate waypoints per box when the learned level chooses them
/// ([`HierarchyConfig::choose_waypoints`]).
pub const ROUTES: usize = 2;

/// Candidate routes per box among a learned level's choices under `cfg`, on a floor with
/// shelves (`shelves`) or without ([`Hierarchy::routes`]); what admission checks chunks by.
pub fn hl_routes(cfg: &HierarchyConfig, shelves: bool) -> usize {
    if cfg.kind == HierarchyKind::Learned && cfg.choose_waypoints && cfg.sub_goals && shelves {
        ROUTES
    } else {
        1
    }
}

/// Floats per box of a learned level's observation with `routes` candidate routes.
pub fn hl_per_box(routes: usize) -> usize {
    if routes > 1 {
        hl_field::WITH_ROUTES
    } else {
        HL_PER_BOX
    }
}

/// The scripted assigner's cost (m) of leaving a robot idle, and of each broken pair.
const IDLE_COST: f32 = 100.0;
/// A joint decision's score at or below which a choice is masked (the categorical gives a
/// masked choice a log-probability near −1e9).
pub const MASKED_SCORE: f32 = -1.0e4;
/// The cost of a masked slot in the joint decision: taken only when no other slot fits.
const FORBIDDEN_COST: f32 = 1.0e5;

/// Nearest other boxes in the low-level observation.
pub const OBSTACLES: usize = 3;
/// Floats per obstacle token.
pub const PER_OBSTACLE: usize = 8;
/// Nearest other robots in the low-level observation.
pub const MATES: usize = 3;
/// Floats per mate token.
pub const PER_MATE: usize = 6;

/// The assignment of one env, carried between steps.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Plan {
    /// Box index per robot, −1 for none; empty before the first decision.
    pub assignment: Vec<i32>,
    /// Steps since the last decision.
    pub age: u32,
    /// Boxes delivered at the last decision (bit b = box b).
    pub delivered: u64,
    /// The route each box is pushed along (index into the learned level's candidate
    /// waypoints, [`Hierarchy::route_via`]); empty, or a box beyond it: the first route.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub via: Vec<u8>,
}

impl Plan {
    /// The assignment as box indices.
    pub fn targets(&self) -> Vec<Option<usize>> {
        self.assignment
            .iter()
            .map(|&b| usize::try_from(b).ok())
            .collect()
    }
}

/// What the team sees of one box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoxView {
    /// Absolute position (m).
    pub pos: [f32; 2],
    /// Velocity.
    pub vel: [f32; 2],
    /// Goal (absolute).
    pub goal: [f32; 2],
    /// cos 4θ, sin 4θ.
    pub orient: [f32; 2],
    /// Needs two robots.
    pub large: bool,
}

/// The team's reconstruction of one env from its robots' observations.
#[derive(Clone, Debug, PartialEq)]
pub struct TeamView {
    /// Robot positions (absolute, m).
    pub robots: Vec<[f32; 2]>,
    /// Boxes some robot sees and that are not delivered.
    pub boxes: Vec<Option<BoxView>>,
    /// Delivered boxes (bit b).
    pub delivered: u64,
    /// The first step of an episode (time left = 1).
    pub episode_start: bool,
    /// Shelves some robot sees (absolute).
    pub shelves: Vec<Shelf>,
}

/// The box-assignment layer for one scenario.
#[derive(Clone, Debug)]
pub struct Hierarchy {
    cfg: HierarchyConfig,
    agents: usize,
    boxes: usize,
    obs_dim: usize,
    pub(crate) box_offset: usize,
    pub(crate) box_width: usize,
    pub(crate) robot_offset: Option<usize>,
    pub(crate) own: usize,
    pub(crate) pos_offset: usize,
    pub(crate) time_offset: usize,
    pub(crate) half: [f32; 2],
    pub(crate) sizes: Vec<f32>,
    /// Offset and count of the shelf tokens in the raw observation, if the scenario has any.
    pub(crate) shelf_block: Option<(usize, usize)>,
    /// Candidate routes per box of the learned level's choices (1: the box alone).
    routes: usize,
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl Hierarchy {
    /// The layer for `env`, or `None` when `cfg.kind` is `none`.
    pub fn new(cfg: &HierarchyConfig, env: &EnvSpec) -> Result<Option<Self>> {
        if cfg.kind == HierarchyKind::None {
            return Ok(None);
        }
        if cfg.decide_every() == 0 {
            return Err(PolicyError::InvalidSetting {
                key: "hierarchy.decide_every",
                reason: "must be at least 1".into(),
            });
        }
        let block = env
            .obs_structure
            .block("box")
            .ok_or_else(|| PolicyError::MissingBlock { name: "box".into() })?;
        if block.width != 14 {
            return Err(PolicyError::UnsupportedScenario {
                reason: format!(
                    "box tokens have {} features; the assignment layer reads the 14 of boxpush",
                    block.width
                ),
            });
        }
        let find = |name: &str| {
            env.obs_layout
                .iter()
                .find(|s| s.name == name)
                .map(|s| s.offset)
                .ok_or_else(|| PolicyError::MissingBlock { name: name.into() })
        };
        let shelf_block = env
            .obs_structure
            .block("shelf")
            .filter(|b| b.width == SHELF_WIDTH && b.count > 0)
            .map(|b| (b.offset, b.count));
        let routes = hl_routes(cfg, shelf_block.is_some());
        Ok(Some(Self {
            cfg: cfg.clone(),
            agents: env.agents,
            boxes: block.count,
            obs_dim: env.obs_dim,
            box_offset: block.offset,
            box_width: block.width,
            robot_offset: env.obs_structure.block("robot").map(|b| b.offset),
            own: env.obs_structure.own,
            pos_offset: find("self.pos")?,
            time_offset: find("self.time")?,
            half: env.arena_half,
            sizes: env.box_sizes.clone(),
            shelf_block,
            routes,
        }))
    }

    /// The configuration.
    pub fn config(&self) -> &HierarchyConfig {
        &self.cfg
    }

    /// Raw observation length.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Length of the low-level observation.
    pub fn ll_dim(&self) -> usize {
        self.own + TARGET_DIM + OBSTACLES * PER_OBSTACLE + MATES * PER_MATE
    }

    /// The structure of the low-level observation (for normalisation and entity encoders).
    pub fn ll_structure(&self, own_flags: &[usize]) -> boxpush_sim::scenario::ObsStructure {
        use boxpush_sim::scenario::EntityBlock;
        let own = self.own + TARGET_DIM;
        let mut flags = own_flags.to_vec();
        flags.extend(TARGET_FLAGS.iter().map(|f| self.own + f));
        boxpush_sim::scenario::ObsStructure {
            own,
            own_flags: flags,
            entities: vec![
                EntityBlock {
                    kind: "box".into(),
                    offset: own,
                    count: OBSTACLES,
                    width: PER_OBSTACLE,
                    mask: 7,
                    flags: vec![6, 7],
                    features: [
                        "rel_x", "rel_y", "vel_x", "vel_y", "cos4", "sin4", "large", "visible",
                    ]
                    .map(String::from)
                    .to_vec(),
                },
                EntityBlock {
                    kind: "robot".into(),
                    offset: own + OBSTACLES * PER_OBSTACLE,
                    count: MATES,
                    width: PER_MATE,
                    mask: 4,
                    flags: vec![4, 5],
                    features: [
                        "rel_x",
                        "rel_y",
                        "rel_vel_x",
                        "rel_vel_y",
                        "visible",
                        "same_box",
                    ]
                    .map(String::from)
                    .to_vec(),
                },
            ],
            tail: 0,
            tail_flags: vec![],
        }
    }

    /// Whether the scenario's observation carries shelves (sub-goals apply).
    pub fn has_shelves(&self) -> bool {
        self.shelf_block.is_some()
    }

    /// Candidate routes per box among the learned level's choices: [`ROUTES`] when it chooses
    /// waypoints ([`HierarchyConfig::choose_waypoints`] on a floor with shelves), else 1.
    pub fn routes(&self) -> usize {
        self.routes
    }

    /// The box of learned choice `c` (`None` for "none"): choices are box-major, one per
    /// candidate route of each box, then "none".
    pub fn choice_box(&self, c: usize) -> Option<usize> {
        (c < self.boxes * self.routes).then(|| c / self.routes)
    }

    /// The candidate route of learned choice `c` (0 for "none").
    pub fn choice_route(&self, c: usize) -> usize {
        if c < self.boxes * self.routes {
            c % self.routes
        } else {
            0
        }
    }

    /// The learned choice of box `b` (`None`: "none") along route `k`.
    pub fn choice_of(&self, b: Option<usize>, k: usize) -> usize {
        match b {
            Some(b) => b * self.routes + k.min(self.routes - 1),
            None => self.boxes * self.routes,
        }
    }

    /// Robots per env.
    pub fn agents(&self) -> usize {
        self.agents
    }

    /// Boxes per env.
    pub fn boxes(&self) -> usize {
        self.boxes
    }

    fn token<'a>(&self, robot_obs: &'a [f32], b: usize) -> &'a [f32] {
        let o = self.box_offset + b * self.box_width;
        &robot_obs[o..o + self.box_width]
    }

    /// Reconstructs the team's view from the joint raw observation `[N, obs_dim]` of one env.
    pub fn view(&self, raw: &[f32]) -> TeamView {
        let od = self.obs_dim;
        let robots: Vec<[f32; 2]> = (0..self.agents)
            .map(|i| {
                let o = &raw[i * od..(i + 1) * od];
                [
                    o[self.pos_offset] * self.half[0],
                    o[self.pos_offset + 1] * self.half[1],
                ]
            })
            .collect();
        let mut boxes = vec![None; self.boxes];
        let mut delivered = 0u64;
        for (b, slot) in boxes.iter_mut().enumerate() {
            for (i, p) in robots.iter().enumerate() {
                let t = self.token(&raw[i * od..(i + 1) * od], b);
                if t[12] > 0.5 {
                    delivered |= 1 << b;
                }
                if t[13] > 0.5 && slot.is_none() {
                    let pos = [p[0] + t[0], p[1] + t[1]];
                    *slot = Some(BoxView {
                        pos,
                        vel: [t[2], t[3]],
                        goal: [pos[0] + t[4], pos[1] + t[5]],
                        orient: [t[8], t[9]],
                        large: t[10] > 0.5,
                    });
                }
            }
            if delivered & (1 << b) != 0 {
                *slot = None;
            }
        }
        let episode_start = raw[self.time_offset] >= 0.9999;
        // Shelf tokens: nearest point rel. to the robot (2), centre rel. to it (2), half
        // extents (2), visible.
        let mut shelves = Vec::new();
        if let Some((offset, count)) = self.shelf_block {
            for k in 0..count {
                let seen = robots.iter().enumerate().find_map(|(i, p)| {
                    let o = i * od + offset + k * SHELF_WIDTH;
                    let t = &raw[o..o + SHELF_WIDTH];
                    (t[6] > 0.5).then(|| Shelf {
                        centre: [p[0] + t[2], p[1] + t[3]],
                        half: [t[4], t[5]],
                    })
                });
                shelves.extend(seen);
            }
        }
        TeamView {
            robots,
            boxes,
            delivered,
            episode_start,
            shelves,
        }
    }

    /// Box `b`'s route to its goal around the shelves the team sees (`sub_goals`; the goal and
    /// the straight line without shelves, with `sub_goals` off, or for a box not in view).
    pub fn route(&self, view: &TeamView, b: usize) -> Route {
        let Some(v) = view.boxes.get(b).copied().flatten() else {
            return Route {
                next: [0.0; 2],
                length: 0.0,
            };
        };
        if !self.cfg.sub_goals || view.shelves.is_empty() {
            return Route {
                next: v.goal,
                length: dist(v.pos, v.goal),
            };
        }
        let size = self.sizes.get(b).copied().unwrap_or(0.5);
        boxpush_sim::plan::route(
            &view.shelves,
            self.half,
            v.pos,
            v.goal,
            boxpush_sim::scenarios::boxpush::box_clearance(size),
        )
    }

    /// Box `b`'s candidate route `k`: 0 is [`Hierarchy::route`]; 1 also goes around the other
    /// boxes in view (as squares that hold any rotation, as the `heuristic-waypoints`
    /// controller plans), so that a box can be steered past a jam instead of into it.
    pub fn route_via(&self, view: &TeamView, b: usize, k: usize) -> Route {
        if k == 0 || !self.cfg.sub_goals || view.shelves.is_empty() {
            return self.route(view, b);
        }
        let Some(v) = view.boxes.get(b).copied().flatten() else {
            return self.route(view, b);
        };
        let size = |k: usize| self.sizes.get(k).copied().unwrap_or(0.5);
        let mut obstacles = view.shelves.clone();
        obstacles.extend(
            view.boxes
                .iter()
                .enumerate()
                .filter(|&(o, _)| o != b)
                .filter_map(|(o, ov)| ov.map(|ov| Shelf::square_around(ov.pos, size(o)))),
        );
        boxpush_sim::plan::route(
            &obstacles,
            self.half,
            v.pos,
            v.goal,
            boxpush_sim::scenarios::boxpush::box_clearance(size(b)),
        )
    }

    /// Whether `plan` must be re-decided for `view`.
    pub fn needs_decision(&self, view: &TeamView, plan: &Plan) -> bool {
        plan.assignment.len() != self.agents
            || view.episode_start
            || view.delivered != plan.delivered
            || plan.age >= self.cfg.decide_every()
            || plan
                .targets()
                .iter()
                .any(|t| t.is_some_and(|b| b >= self.boxes || view.boxes[b].is_none()))
    }

    /// Records a new decision in `plan`.
    pub fn commit(&self, view: &TeamView, plan: &mut Plan, assignment: Vec<i32>) {
        plan.assignment = assignment;
        plan.via.clear();
        plan.age = 0;
        plan.delivered = view.delivered;
    }

    /// Writes every robot's low-level observation: `raw` `[N, obs_dim]` → `out`
    /// `[N, ll_dim]` (see the module docs for the layout).
    pub fn low_level(&self, raw: &[f32], view: &TeamView, plan: &Plan, out: &mut [f32]) {
        let (od, ld) = (self.obs_dim, self.ll_dim());
        let targets = plan.targets();
        let mut sub_goals: Vec<(usize, [f32; 2])> = Vec::with_capacity(self.agents);
        for i in 0..self.agents {
            let src = &raw[i * od..(i + 1) * od];
            let dst = &mut out[i * ld..(i + 1) * ld];
            dst.fill(0.0);
            dst[..self.own].copy_from_slice(&src[..self.own]);
            let me = view.robots[i];
            let target = targets.get(i).copied().flatten();
            let tb = &mut dst[self.own..self.own + TARGET_DIM];
            if let Some(b) = target
                && let Some(v) = view.boxes.get(b).copied().flatten()
            {
                let own_token = self.token(src, b);
                // The box's goal, or around shelves its sub-goal (one route per box a step).
                let goal = match sub_goals.iter().find(|(k, _)| *k == b) {
                    Some(&(_, g)) => g,
                    None => {
                        let k = plan.via.get(b).copied().unwrap_or(0);
                        let g = self.route_via(view, b, usize::from(k)).next;
                        sub_goals.push((b, g));
                        g
                    }
                };
                tb[..14].copy_from_slice(&[
                    v.pos[0] - me[0],
                    v.pos[1] - me[1],
                    v.vel[0],
                    v.vel[1],
                    goal[0] - v.pos[0],
                    goal[1] - v.pos[1],
                    goal[0] - me[0],
                    goal[1] - me[1],
                    v.orient[0],
                    v.orient[1],
                    if v.large { 1.0 } else { 0.0 },
                    own_token[11],
                    0.0,
                    1.0,
                ]);
                let partner = (0..self.agents)
                    .filter(|&j| j != i && targets.get(j).copied().flatten() == Some(b))
                    .min_by(|&a, &c| dist(view.robots[a], me).total_cmp(&dist(view.robots[c], me)));
                if let Some(j) = partner {
                    tb[14] = view.robots[j][0] - me[0];
                    tb[15] = view.robots[j][1] - me[1];
                    tb[16] = 1.0;
                }
                tb[17] = 1.0;
            }
            // The nearest other boxes this robot sees (its own sensing: what it may bump).
            let mut near: [(f32, usize); 64] = [(f32::INFINITY, 0); 64];
            let mut k = 0;
            for b in 0..self.boxes.min(64) {
                let t = self.token(src, b);
                if t[13] > 0.5 && Some(b) != target {
                    near[k] = (t[0] * t[0] + t[1] * t[1], b);
                    k += 1;
                }
            }
            near[..k].sort_by(|a, b| a.0.total_cmp(&b.0));
            let ob = self.own + TARGET_DIM;
            for (slot, &(_, b)) in near[..k].iter().take(OBSTACLES).enumerate() {
                let t = self.token(src, b);
                let o = ob + slot * PER_OBSTACLE;
                dst[o..o + PER_OBSTACLE]
                    .copy_from_slice(&[t[0], t[1], t[2], t[3], t[8], t[9], t[10], 1.0]);
            }
            // The nearest other robots it sees, and whether they work on the same box.
            let mo = ob + OBSTACLES * PER_OBSTACLE;
            if let Some(ro) = self.robot_offset {
                let mut mates: [(f32, usize); 32] = [(f32::INFINITY, 0); 32];
                let mut m = 0;
                for (slot, j) in (0..self.agents).filter(|&j| j != i).enumerate().take(32) {
                    let t = &src[ro + slot * 5..ro + slot * 5 + 5];
                    if t[4] > 0.5 {
                        mates[m] = (t[0] * t[0] + t[1] * t[1], j);
                        m += 1;
                    }
                }
                mates[..m].sort_by(|a, b| a.0.total_cmp(&b.0));
                for (s2, &(_, j)) in mates[..m].iter().take(MATES).enumerate() {
                    let slot = if j < i { j } else { j - 1 };
                    let t = &src[ro + slot * 5..ro + slot * 5 + 5];
                    let same = target.is_some() && targets.get(j).copied().flatten() == target;
                    let o = mo + s2 * PER_MATE;
                    dst[o..o + PER_MATE].copy_from_slice(&[
                        t[0],
                        t[1],
                        t[2],
                        t[3],
                        1.0,
                        if same { 1.0 } else { 0.0 },
                    ]);
                }
            }
        }
    }
}
