//! The high-level layer of seed 001's step 2: who pushes which box.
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

use boxpush_sim::EnvSpec;
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};

/// Which high-level layer runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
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
            .ok_or_else(|| {
                PolicyError::config(format!(
                    "unknown hierarchy `{s}`; valid: none, scripted, learned"
                ))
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
    /// Scripted: weight of a box's distance to its goal in the cost of working on it, so that
    /// boxes close to delivery are preferred.
    pub goal_weight: f32,
    /// Scripted: metres of cost added to a box whose straight path to its goal runs into
    /// another box, so that clear boxes go first and blocked ones wait until deliveries (which
    /// leave the world) clear the way.
    pub blocked_penalty: f32,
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
    /// Learned: the fraction of the run's step budget over which `teacher_coef` falls
    /// linearly to 0 (1: over the whole run; above 1, part of the weight is left at the end,
    /// half of it at 2).
    #[serde(default = "one")]
    pub teacher_frac: f32,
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
    /// The team reward with every shaping term (the behaviour before 2026-12-15's seventh
    /// session).
    Team,
}

fn yes() -> bool {
    true
}

fn one() -> f32 {
    1.0
}

/// The scripted layer's re-decision period: its keep bonus already holds a robot on its box,
/// so frequent re-decisions cost it little.
pub const SCRIPTED_DECIDE_EVERY: u32 = 25;
/// The learned layer's: it has no hysteresis, and with a decision every 25 steps each robot
/// re-drew its box 16 times an episode, breaking up the pairs a large box needs
/// (docs/results.md, "The learned high level's decision period").
pub const LEARNED_DECIDE_EVERY: u32 = 100;

impl HierarchyConfig {
    /// The imitation weight after `step` of a run's `total` env steps: `teacher_coef`,
    /// falling linearly to 0 at `teacher_frac · total`.
    pub fn teacher_coef_at(&self, step: u64, total: u64) -> f32 {
        let end = f64::from(self.teacher_frac) * total as f64;
        let coef = self.teacher_weight();
        if coef <= 0.0 || end <= 0.0 {
            return 0.0;
        }
        (f64::from(coef) * (1.0 - step as f64 / end).max(0.0)) as f32
    }

    /// The imitation weight at the start of a run (`teacher_coef`; unset: 0).
    pub fn teacher_weight(&self) -> f32 {
        self.teacher_coef.unwrap_or(0.0)
    }

    /// Whether a learned level decides for the team at once (`joint`; unset: no).
    pub fn joint(&self) -> bool {
        self.kind == HierarchyKind::Learned && self.joint == Some(true)
    }

    /// Steps between periodic decisions: `decide_every` where set, else the kind's period.
    pub fn decide_every(&self) -> u32 {
        self.decide_every.unwrap_or(match self.kind {
            HierarchyKind::Learned => LEARNED_DECIDE_EVERY,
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
            goal_weight: 0.5,
            blocked_penalty: 2.0,
            large_penalty: 0.0,
            pair_large: true,
            joint: None,
            high_reward: HighReward::Task,
            teacher_coef: None,
            teacher_frac: 1.0,
        }
    }
}

/// Floats in the target block.
pub const TARGET_DIM: usize = 18;
/// The target block's 0/1 flags: large, touching me, delivered, visible (the box part mirrors
/// a box token), partner present, has target.
pub const TARGET_FLAGS: [usize; 6] = [10, 11, 12, 13, 16, 17];
/// Floats per box in the learned high level's observation.
pub const HL_PER_BOX: usize = 10;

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
}

/// The box-assignment layer for one scenario.
#[derive(Clone, Debug)]
pub struct Hierarchy {
    cfg: HierarchyConfig,
    agents: usize,
    boxes: usize,
    obs_dim: usize,
    box_offset: usize,
    box_width: usize,
    robot_offset: Option<usize>,
    own: usize,
    pos_offset: usize,
    time_offset: usize,
    half: [f32; 2],
    sizes: Vec<f32>,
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
            return Err(PolicyError::config(
                "hierarchy.decide_every must be at least 1",
            ));
        }
        let block = env
            .obs_structure
            .block("box")
            .ok_or_else(|| PolicyError::config("a box assignment needs box tokens"))?;
        if block.width != 14 {
            return Err(PolicyError::config(format!(
                "box tokens have {} features; the assignment layer reads the 14 of boxpush",
                block.width
            )));
        }
        let find = |name: &str| {
            env.obs_layout
                .iter()
                .find(|s| s.name == name)
                .map(|s| s.offset)
                .ok_or_else(|| PolicyError::config(format!("observation has no `{name}` block")))
        };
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
        TeamView {
            robots,
            boxes,
            delivered,
            episode_start,
        }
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
        plan.age = 0;
        plan.delivered = view.delivered;
    }

    /// Completes the pairs of a learned decision (`pair_large`): for each large box (in box
    /// order) that exactly one robot chose, the nearest robot not on a large box, robots with
    /// no box first, is put on it too. Returns, per robot, whether its choice was overridden.
    pub fn pair_up(&self, view: &TeamView, assignment: &mut [i32]) -> Vec<bool> {
        let mut forced = vec![false; assignment.len()];
        let is_large = |b: i32| {
            usize::try_from(b)
                .ok()
                .and_then(|b| view.boxes.get(b).copied().flatten())
                .is_some_and(|v| v.large)
        };
        for b in 0..self.boxes {
            let Some(v) = view.boxes[b].filter(|v| v.large) else {
                continue;
            };
            if assignment.iter().filter(|&&a| a == b as i32).count() != 1 {
                continue;
            }
            // Robots with no box first, then the nearest.
            let key = |k: usize| (assignment[k] >= 0, dist(view.robots[k], v.pos));
            let partner = (0..assignment.len())
                .filter(|&j| !is_large(assignment[j]))
                .min_by(|&i, &j| key(i).0.cmp(&key(j).0).then(key(i).1.total_cmp(&key(j).1)));
            if let Some(j) = partner {
                assignment[j] = b as i32;
                forced[j] = true;
            }
        }
        forced
    }

    /// Advances `plan` by one step: decides with the scripted assigner when a decision is due
    /// (returns true then), else ages it.
    pub fn step_scripted(&self, view: &TeamView, plan: &mut Plan) -> bool {
        if self.needs_decision(view, plan) {
            let keep = if view.episode_start {
                Vec::new()
            } else {
                plan.assignment.clone()
            };
            let a = self.scripted_assign(view, &keep);
            self.commit(view, plan, a);
            true
        } else {
            plan.age += 1;
            false
        }
    }

    /// Length of the learned high level's observation per robot: its own block, then per box
    /// (in box order) [`HL_PER_BOX`] floats: choosable, rel pos (2), goal rel. to box (2),
    /// large, path blocked, distance to goal, other robots on it now / N, mine now.
    pub fn hl_dim(&self) -> usize {
        self.own + self.boxes * HL_PER_BOX
    }

    /// Choices of the learned high level: every box, then "none" (index `boxes`).
    pub fn hl_choices(&self) -> usize {
        self.boxes + 1
    }

    /// Offset, within the high-level observation, of box `b`'s "choosable" flag (the action
    /// mask of choice `b`).
    pub fn hl_mask_offset(&self, b: usize) -> usize {
        self.own + b * HL_PER_BOX
    }

    /// The learned high level's observation of every robot of one env, `[N, hl_dim]`, given the
    /// current plan (which boxes robots are on before this decision).
    pub fn hl_obs(&self, raw: &[f32], view: &TeamView, plan: &Plan, out: &mut [f32]) {
        let (od, hd) = (self.obs_dim, self.hl_dim());
        let targets = plan.targets();
        let n = self.agents as f32;
        for i in 0..self.agents {
            let dst = &mut out[i * hd..(i + 1) * hd];
            dst.fill(0.0);
            dst[..self.own].copy_from_slice(&raw[i * od..i * od + self.own]);
            let me = view.robots[i];
            for b in 0..self.boxes {
                let Some(v) = view.boxes[b] else { continue };
                let others = targets
                    .iter()
                    .enumerate()
                    .filter(|&(j, t)| j != i && *t == Some(b))
                    .count() as f32;
                let o = self.own + b * HL_PER_BOX;
                dst[o..o + HL_PER_BOX].copy_from_slice(&[
                    1.0,
                    v.pos[0] - me[0],
                    v.pos[1] - me[1],
                    v.goal[0] - v.pos[0],
                    v.goal[1] - v.pos[1],
                    if v.large { 1.0 } else { 0.0 },
                    if self.blocked(view, b) { 1.0 } else { 0.0 },
                    dist(v.pos, v.goal),
                    others / n,
                    if targets.get(i).copied().flatten() == Some(b) {
                        1.0
                    } else {
                        0.0
                    },
                ]);
            }
        }
    }

    /// Whether box `b`'s straight path to its goal passes through another visible box (their
    /// footprints, inflated by a robot's width, overlap along the way).
    pub fn blocked(&self, view: &TeamView, b: usize) -> bool {
        let Some(v) = view.boxes[b] else { return false };
        let (p, g) = (v.pos, v.goal);
        let d = [g[0] - p[0], g[1] - p[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        if len2 < 1e-6 {
            return false;
        }
        let size = |k: usize| self.sizes.get(k).copied().unwrap_or(0.5);
        (0..self.boxes).any(|k| {
            let Some(o) = view.boxes[k].filter(|_| k != b) else {
                return false;
            };
            let t = (((o.pos[0] - p[0]) * d[0] + (o.pos[1] - p[1]) * d[1]) / len2).clamp(0.0, 1.0);
            let closest = [p[0] + t * d[0], p[1] + t * d[1]];
            let clear = std::f32::consts::FRAC_1_SQRT_2 * (size(b) + size(k)) + 0.15;
            t > 0.0 && dist(closest, o.pos) < clear
        })
    }

    /// The scripted assignment for `view`; `current` (possibly empty) earns the keep bonus.
    pub fn scripted_assign(&self, view: &TeamView, current: &[i32]) -> Vec<i32> {
        let n = self.agents;
        let visible: Vec<usize> = (0..self.boxes)
            .filter(|&b| view.boxes[b].is_some())
            .collect();
        if visible.is_empty() {
            return vec![-1; n];
        }
        let cost_of = |i: usize, b: usize, share: f32| -> f32 {
            let v = view.boxes[b].map_or(
                BoxView {
                    pos: [0.0; 2],
                    vel: [0.0; 2],
                    goal: [0.0; 2],
                    orient: [1.0, 0.0],
                    large: false,
                },
                |v| v,
            );
            let keep = if current.get(i).copied() == Some(b as i32) {
                self.cfg.keep_bonus
            } else {
                0.0
            };
            dist(view.robots[i], v.pos) + self.cfg.goal_weight * dist(v.pos, v.goal) * share - keep
        };
        let mut assign = self.assign_slots(view, cost_of, |_| IDLE_COST, false);
        self.fill_idle(view, &mut assign, |_, _| true);
        assign
    }

    /// Robots left idle (−1) help push the nearest large box that is being worked on (or,
    /// with none, the nearest box at all): more force never hurts. `allowed(i, b)` says
    /// whether robot `i` may be put on box `b`.
    pub fn fill_idle(
        &self,
        view: &TeamView,
        assign: &mut [i32],
        allowed: impl Fn(usize, usize) -> bool,
    ) {
        let visible: Vec<usize> = (0..self.boxes)
            .filter(|&b| view.boxes[b].is_some())
            .collect();
        let worked: Vec<usize> = assign
            .iter()
            .filter_map(|&b| usize::try_from(b).ok())
            .filter(|&b| view.boxes[b].is_some_and(|v| v.large))
            .collect();
        for (i, slot) in assign.iter_mut().enumerate() {
            if *slot >= 0 {
                continue;
            }
            let pool: &[usize] = if worked.is_empty() { &visible } else { &worked };
            if let Some(&b) = pool.iter().filter(|&&b| allowed(i, b)).min_by(|&&a, &&b| {
                let da = view.boxes[a].map_or(f32::INFINITY, |v| dist(view.robots[i], v.pos));
                let db = view.boxes[b].map_or(f32::INFINITY, |v| dist(view.robots[i], v.pos));
                da.total_cmp(&db)
            }) {
                *slot = b as i32;
            }
        }
    }

    /// The learned high level's joint decision (`hierarchy.joint`): the assignment of robots
    /// to box slots that maximises the summed scores, under the scripted level's rules (one
    /// robot per small box, exactly two per large box taken on, any robot may take "none").
    /// `scores` is `[N, boxes + 1]`, robot-major: a robot's log-probability of each choice,
    /// plus Gumbel noise when sampling (perturb-and-MAP), so that with no rules at all this is
    /// each robot's own draw. A choice scored at or below [`MASKED_SCORE`] is never made.
    /// Returns the box per robot, −1 for none. As in the scripted level, a robot on none then
    /// helps ([`Hierarchy::fill_idle`]): the choice "none" means "help where help is needed".
    pub fn joint_assign(&self, view: &TeamView, scores: &[f32]) -> Vec<i32> {
        let c = self.hl_choices();
        debug_assert_eq!(scores.len(), self.agents * c);
        let score = |i: usize, b: usize| scores[i * c + b];
        let cost = |i: usize, b: usize, _share: f32| {
            let s = score(i, b);
            if s > MASKED_SCORE { -s } else { FORBIDDEN_COST }
        };
        let mut assign = self.assign_slots(view, cost, |i| -score(i, self.boxes), true);
        // A forbidden slot is only taken when nothing else fits; it is "none" then.
        for (i, a) in assign.iter_mut().enumerate() {
            if let Ok(b) = usize::try_from(*a)
                && score(i, b) <= MASKED_SCORE
            {
                *a = -1;
            }
        }
        assign
    }

    /// The optimal assignment (Kuhn–Munkres) of robots to box slots, the machinery of both
    /// deciders: one slot per visible small box, two per large box taken on (every subset of
    /// the 10 nearest large boxes is tried, and a taken box with one robot is a bad plan), and
    /// idle slots. `cost(i, b, share)` is robot `i`'s cost of a slot on box `b` (`share` 0.5 on
    /// a large box, 1 on a small one), `idle(i)` that of an idle slot; `idle_for_all` gives
    /// every robot its own idle slot, else idle slots only fill up to one slot per robot.
    /// Returns the box per robot, −1 for idle.
    fn assign_slots(
        &self,
        view: &TeamView,
        cost: impl Fn(usize, usize, f32) -> f32,
        idle: impl Fn(usize) -> f32,
        idle_for_all: bool,
    ) -> Vec<i32> {
        let n = self.agents;
        let visible: Vec<usize> = (0..self.boxes)
            .filter(|&b| view.boxes[b].is_some())
            .collect();
        let large: Vec<usize> = visible
            .iter()
            .copied()
            .filter(|&b| view.boxes[b].is_some_and(|v| v.large))
            .collect();
        let small: Vec<usize> = visible
            .iter()
            .copied()
            .filter(|&b| view.boxes[b].is_some_and(|v| !v.large))
            .collect();
        // Large boxes beyond the 10 nearest to the team are not considered for pairing
        // (2^10 subsets is the most we try).
        let large: Vec<usize> = large.into_iter().take(10).collect();
        // Every robot's cost of every kind of slot, once: the subsets below share them. The
        // costs are in thousandths, truncated, as the solver takes integers, and negated: the
        // solver maximises.
        let scaled = |c: f32| -((c * 1000.0) as i64);
        let (nl, ns) = (large.len(), small.len());
        let mut pair_cost = Vec::with_capacity(n * nl);
        let mut small_cost = Vec::with_capacity(n * ns);
        for i in 0..n {
            pair_cost.extend(large.iter().map(|&b| scaled(cost(i, b, 0.5))));
            small_cost.extend(small.iter().map(|&b| scaled(cost(i, b, 1.0))));
        }
        let idle_cost: Vec<i64> = (0..n).map(|i| scaled(idle(i))).collect();
        /// A slot: the k-th large box, the k-th small box, or idle.
        #[derive(Clone, Copy)]
        enum Slot {
            Pair(usize),
            Small(usize),
            Idle,
        }
        let mut slots: Vec<Slot> = Vec::new();
        let mut per_box = vec![0usize; self.boxes];
        let mut best: Option<(f32, Vec<i32>)> = None;
        let mut solver = crate::assign::Solver::default();
        let mut weights = Vec::new();
        for subset in 0u32..(1 << nl) {
            let paired = subset.count_ones() as usize;
            if 2 * paired > n {
                continue;
            }
            // Slots: two per paired large box, one per small box, idle slots to fill up.
            slots.clear();
            for k in (0..nl).filter(|k| subset & (1 << k) != 0) {
                slots.extend([Slot::Pair(k), Slot::Pair(k)]);
            }
            slots.extend((0..ns).map(Slot::Small));
            let idle_slots = if idle_for_all {
                n
            } else {
                n.saturating_sub(slots.len())
            };
            slots.extend(std::iter::repeat_n(Slot::Idle, idle_slots));
            weights.clear();
            for i in 0..n {
                weights.extend(slots.iter().map(|s| match *s {
                    Slot::Pair(k) => pair_cost[i * nl + k],
                    Slot::Small(k) => small_cost[i * ns + k],
                    Slot::Idle => idle_cost[i],
                }));
            }
            if n > slots.len() {
                continue;
            }
            let (total, cols) = solver.solve(n, slots.len(), &weights);
            let total = -total;
            let box_of = |c: usize| match slots[c] {
                Slot::Pair(k) => large[k] as i32,
                Slot::Small(k) => small[k] as i32,
                Slot::Idle => -1,
            };
            // A paired box with only one robot (its twin slot went unused) cannot move: make
            // that a bad plan rather than a cheap one.
            per_box.fill(0);
            for &c in cols {
                if let Ok(b) = usize::try_from(box_of(c)) {
                    per_box[b] += 1;
                }
            }
            let broken = (0..nl)
                .filter(|&k| subset & (1 << k) != 0 && per_box[large[k]] < 2)
                .count() as f32;
            let total = total as f32 / 1000.0 + broken * IDLE_COST;
            if best.as_ref().is_none_or(|(t, _)| total < *t) {
                best = Some((total, cols.iter().map(|&c| box_of(c)).collect()));
            }
        }
        best.map_or_else(|| vec![-1; n], |(_, a)| a)
    }

    /// Writes every robot's low-level observation: `raw` `[N, obs_dim]` → `out`
    /// `[N, ll_dim]` (see the module docs for the layout).
    pub fn low_level(&self, raw: &[f32], view: &TeamView, plan: &Plan, out: &mut [f32]) {
        let (od, ld) = (self.obs_dim, self.ll_dim());
        let targets = plan.targets();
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
                tb[..14].copy_from_slice(&[
                    v.pos[0] - me[0],
                    v.pos[1] - me[1],
                    v.vel[0],
                    v.vel[1],
                    v.goal[0] - v.pos[0],
                    v.goal[1] - v.pos[1],
                    v.goal[0] - me[0],
                    v.goal[1] - me[1],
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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use boxpush_sim::scenarios;
    use boxpush_sim::{VecEnv, VecEnvConfig};

    fn layer(name: &str) -> (Hierarchy, VecEnv) {
        let s = scenarios::make::<&str>(name, &[]).unwrap();
        let h = Hierarchy::new(
            &HierarchyConfig {
                kind: HierarchyKind::Scripted,
                ..HierarchyConfig::default()
            },
            s.spec(),
        )
        .unwrap()
        .unwrap();
        let env = VecEnv::new(
            s,
            VecEnvConfig {
                num_envs: 1,
                seed: 5,
                group_size: 1,
                threads: 1,
            },
        )
        .unwrap();
        (h, env)
    }

    /// Four robots in a row; box 0 small (near robot 0), boxes 1 (near robots 1 and 3) and 2
    /// large.
    fn four_robots_three_boxes() -> (Hierarchy, TeamView) {
        let (h, _) = layer("pair-large");
        let bx = |pos: [f32; 2], large: bool| {
            Some(BoxView {
                pos,
                vel: [0.0; 2],
                goal: [pos[0], pos[1] + 1.0],
                orient: [1.0, 0.0],
                large,
            })
        };
        let view = TeamView {
            robots: vec![[0.0, 0.0], [3.0, 0.0], [1.0, 0.0], [3.2, 0.0]],
            boxes: vec![
                bx([0.5, 0.5], false),
                bx([3.0, 1.0], true),
                bx([0.0, 3.0], true),
            ],
            delivered: 0,
            episode_start: false,
        };
        let h4 = Hierarchy {
            agents: 4,
            boxes: 3,
            ..h
        };
        (h4, view)
    }

    #[test]
    fn the_view_matches_the_world() {
        let (h, env) = layer("warehouse");
        let v = h.view(&env.obs);
        let w = env.world(0);
        for (i, p) in v.robots.iter().enumerate() {
            assert!(dist(*p, w.robot_states[i].pos) < 1e-5);
        }
        for (b, bv) in v.boxes.iter().enumerate() {
            if let Some(bv) = bv {
                assert!(dist(bv.pos, w.box_states[b].pos) < 1e-4);
                assert!(dist(bv.goal, w.boxes[b].goal) < 1e-4);
                assert_eq!(bv.large, w.boxes[b].large);
            }
        }
        assert!(v.episode_start);
        assert_eq!(v.delivered, 0);
    }

    #[test]
    fn large_boxes_get_two_robots_and_nobody_is_idle() {
        let (h, env) = layer("pair-large");
        let v = h.view(&env.obs);
        let a = h.scripted_assign(&v, &[]);
        assert_eq!(a, vec![0, 0], "both robots on the one large box");
        // Hand-built: two robots, one small box near robot 0 and one large box near robot 1.
        let view = TeamView {
            robots: vec![[0.0, 0.0], [2.0, 0.0], [2.2, 0.5]],
            boxes: vec![
                Some(BoxView {
                    pos: [0.5, 0.0],
                    vel: [0.0; 2],
                    goal: [0.5, 1.0],
                    orient: [1.0, 0.0],
                    large: false,
                }),
                Some(BoxView {
                    pos: [2.0, 1.0],
                    vel: [0.0; 2],
                    goal: [2.0, 2.0],
                    orient: [1.0, 0.0],
                    large: true,
                }),
            ],
            delivered: 0,
            episode_start: false,
        };
        let h3 = Hierarchy {
            agents: 3,
            boxes: 2,
            ..h
        };
        assert_eq!(h3.scripted_assign(&view, &[]), vec![0, 1, 1]);
    }

    #[test]
    fn the_teacher_weight_falls_linearly_to_zero() {
        let mut c = HierarchyConfig {
            kind: HierarchyKind::Learned,
            teacher_coef: Some(2.0),
            teacher_frac: 0.5,
            ..HierarchyConfig::default()
        };
        // Zero at half of 1000 steps; by hand: 2 · (1 − 100/500) = 1.6.
        assert_eq!(c.teacher_coef_at(0, 1000), 2.0);
        assert!((c.teacher_coef_at(100, 1000) - 1.6).abs() < 1e-6);
        assert_eq!(c.teacher_coef_at(500, 1000), 0.0);
        assert_eq!(c.teacher_coef_at(900, 1000), 0.0);
        c.teacher_coef = Some(0.0);
        assert_eq!(c.teacher_coef_at(0, 1000), 0.0);
        assert_eq!(HierarchyConfig::default().teacher_coef_at(0, 1000), 0.0);
    }

    #[test]
    fn a_lone_choice_of_a_large_box_brings_the_nearest_free_partner() {
        // Robots 0-3; box 0 small, boxes 1 and 2 large.
        let (h4, view) = four_robots_three_boxes();
        // Robot 1 alone on large box 1: robot 2 has no box, so it is taken before robot 3,
        // which is nearer but on a small box.
        let mut a = vec![0, 1, -1, 0];
        assert_eq!(h4.pair_up(&view, &mut a), vec![false, false, true, false]);
        assert_eq!(a, vec![0, 1, 1, 0]);
        // Nobody idle: the nearest robot on a small box (robot 3) joins.
        let mut a = vec![0, 1, 0, 0];
        assert_eq!(h4.pair_up(&view, &mut a), vec![false, false, false, true]);
        assert_eq!(a, vec![0, 1, 0, 1]);
        // Two robots on each large box already: nothing changes, and robots on a large box are
        // never taken for another one.
        let mut a = vec![2, 1, 2, 1];
        assert_eq!(h4.pair_up(&view, &mut a), vec![false; 4]);
        let mut a = vec![2, 1, 1, 1];
        assert_eq!(h4.pair_up(&view, &mut a), vec![false; 4]);
        assert_eq!(
            a,
            vec![2, 1, 1, 1],
            "box 2's lone robot finds no free partner"
        );
    }

    #[test]
    fn the_joint_decision_maximises_the_scores_under_the_pairing_rules() {
        // Choices 0, 1, 2 and none (3).
        let (h4, view) = four_robots_three_boxes();
        #[rustfmt::skip]
        let mut scores = vec![
            -0.1, -3.0, -3.0, -5.0, // robot 0: small box 0
            -2.0, -0.2, -4.0, -5.0, // robot 1: large box 1
            -0.3, -1.0, -4.0, -5.0, // robot 2: box 0 too, which only one robot may take
            -3.0, -0.5, -4.0, -5.0, // robot 3: large box 1
        ];
        // Each robot's argmax would put robots 0 and 2 on small box 0. By hand, the best
        // plans: 0→0, {1, 3}→1, 2→none: −0.1 − 0.2 − 0.5 − 5 = −5.8; 2→0, 0→none: −6.0;
        // 0→0, {1, 2}→1, 3→none: −6.3; {1, 3}→1, {0, 2}→2: −7.7. A large box alone is no plan.
        let mut a = h4.joint_assign(&view, &scores);
        assert_eq!(a, vec![0, 1, -1, 1]);
        // Robot 2, on none, helps push the large box being worked on.
        h4.fill_idle(&view, &mut a, |_, _| true);
        assert_eq!(a, vec![0, 1, 1, 1]);
        // Robot 2 happy with none: the same plan, now each robot's own first choice.
        scores[8..12].copy_from_slice(&[-3.0, -3.0, -3.0, -0.1]);
        assert_eq!(h4.joint_assign(&view, &scores), vec![0, 1, -1, 1]);
        // Box 0 masked for robot 0 (its log-probability is −1e9): robot 2 takes it when it
        // wants it, and robot 0 gets none (−0.3 − 0.2 − 0.5 − 5 against −8.5 with 0 on box 1).
        scores[8..12].copy_from_slice(&[-0.3, -1.0, -4.0, -5.0]);
        scores[0] = -1.0e9;
        assert_eq!(h4.joint_assign(&view, &scores), vec![-1, 1, 0, 1]);
        // A masked box is never given, even when nothing else is left.
        let only: Vec<f32> = (0..4)
            .flat_map(|_| [-1.0e9, -1.0e9, -1.0e9, -9.0])
            .collect();
        let mut a = h4.joint_assign(&view, &only);
        assert_eq!(a, vec![-1; 4]);
        h4.fill_idle(&view, &mut a, |i, b| only[i * 4 + b] > MASKED_SCORE);
        assert_eq!(a, vec![-1; 4], "nor is it given to help");
    }

    #[test]
    fn the_low_level_view_holds_target_obstacles_and_mates() {
        let (h, env) = layer("warehouse");
        let v = h.view(&env.obs);
        let mut plan = Plan::default();
        assert!(h.step_scripted(&v, &mut plan));
        let ld = h.ll_dim();
        assert_eq!(
            ld,
            11 + TARGET_DIM + OBSTACLES * PER_OBSTACLE + MATES * PER_MATE
        );
        let mut out = vec![9.0; 4 * ld];
        h.low_level(&env.obs, &v, &plan, &mut out);
        let od = h.obs_dim();
        let w = env.world(0);
        let targets = plan.targets();
        for i in 0..4 {
            let row = &out[i * ld..(i + 1) * ld];
            assert_eq!(&row[..11], &env.obs[i * od..i * od + 11]);
            let tb = &row[11..11 + TARGET_DIM];
            let b = targets[i].unwrap();
            let rel = [
                w.box_states[b].pos[0] - w.robot_states[i].pos[0],
                w.box_states[b].pos[1] - w.robot_states[i].pos[1],
            ];
            assert!((tb[0] - rel[0]).abs() < 1e-4 && (tb[1] - rel[1]).abs() < 1e-4);
            assert_eq!(tb[17], 1.0);
            // Obstacles: nearest first, never the target, all within sensing range.
            let r = w.robots[i].params.sensing_radius;
            let mut last = 0.0;
            for k in 0..OBSTACLES {
                let o = &row[11 + TARGET_DIM + k * PER_OBSTACLE..][..PER_OBSTACLE];
                if o[7] == 0.0 {
                    assert!(o.iter().all(|x| *x == 0.0));
                    continue;
                }
                let d = (o[0] * o[0] + o[1] * o[1]).sqrt();
                assert!(d >= last && d <= r + 1e-4, "{d} {last}");
                last = d;
                let same_as_target = (o[0] - rel[0]).abs() < 1e-5 && (o[1] - rel[1]).abs() < 1e-5;
                assert!(!same_as_target);
            }
            // Mates: a partner on the same large box is flagged.
            for k in 0..MATES {
                let m =
                    &row[11 + TARGET_DIM + OBSTACLES * PER_OBSTACLE + k * PER_MATE..][..PER_MATE];
                if m[4] == 1.0 && m[5] == 1.0 {
                    let j = (0..4)
                        .find(|&j| {
                            j != i
                                && (w.robot_states[j].pos[0] - w.robot_states[i].pos[0] - m[0])
                                    .abs()
                                    < 1e-4
                        })
                        .unwrap();
                    assert_eq!(targets[j], targets[i]);
                }
            }
        }
        // Not the episode start any more and nothing changed: the plan is held and ages.
        let mut later = v.clone();
        later.episode_start = false;
        assert!(!h.step_scripted(&later, &mut plan));
        assert_eq!(plan.age, 1);
        later.delivered = 1;
        assert!(h.step_scripted(&later, &mut plan));
        assert_eq!(plan.age, 0);
    }
}
