//! The simulator's config: the typed scenario configuration and `--set key=value` overrides.
//! (The training config, which holds one of these under `env`, is the learner's.)
//!
//! One struct, [`ScenarioConfig`], describes every scenario; the named scenarios are presets of
//! it (see `scenarios/`). Overrides go through serde: the config is turned into a JSON tree, the
//! dotted path is set, and the tree is parsed back with `deny_unknown_fields`, so an unknown key
//! or a value of the wrong type is caught by the same code that parses config files.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{Result, SimError};

/// How a robot turns its 2-D action into forces.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Drive {
    /// The action is a 2-D force in world axes (an omni-wheel base).
    Holonomic,
    /// The action is (forward force, turning torque); the robot can only push along its heading,
    /// and sideways slip is damped as wheels would.
    DiffDrive,
}

/// Physical and sensing parameters of one robot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Disc radius in metres.
    pub radius: f32,
    /// Mass in kg.
    pub mass: f32,
    /// Force limit in newtons: the action 1.0 means this force.
    pub max_force: f32,
    /// Speed cap in m/s (motor limit).
    pub max_speed: f32,
    /// Torque limit for differential drive, N·m.
    pub max_torque: f32,
    /// Viscous drag (rapier linear damping, 1/s).
    pub linear_damping: f32,
    /// Robots and boxes farther than this (m) are invisible to the robot.
    pub sensing_radius: f32,
    /// Drive model.
    pub drive: Drive,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            radius: 0.15,
            mass: 1.0,
            max_force: 8.0,
            max_speed: 1.0,
            max_torque: 1.0,
            linear_damping: 0.5,
            sensing_radius: 3.0,
            drive: Drive::Holonomic,
        }
    }
}

/// One box class (small or large).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxConfig {
    /// Side length of the square box, metres.
    pub size: f32,
    /// Mass in kg.
    pub mass: f32,
    /// Coulomb floor-friction coefficient μ: the box stays put until the net push exceeds
    /// μ·m·g. This number, against the robots' force limit, is what makes a box "large".
    pub friction: f32,
}

/// Which reward each robot is trained on (its GAE column); the team reward is always reported.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Credit {
    /// Every robot gets the summed team reward, including every robot's shaping terms.
    Team,
    /// The shared team terms (dist, coop, goal, time) plus the robot's own shaping terms
    /// (explore, approach): the part of the team's shaping a robot cannot influence is left out.
    Own,
    /// The terms of the robot's target box only (dist progress, coop and goal of that box) plus
    /// its own shaping and the time cost. Needs a box assignment (hierarchy); a robot without a
    /// target falls back to `own`.
    Target,
}

/// What a robot's approach shaping measures its distance to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ApproachTo {
    /// The surface of its box.
    Box,
    /// The point behind its box from which a push moves the box straight toward its goal
    /// (for a large box shared by two robots, one of two points side by side).
    PushPoint,
    /// The push point, along the shortest way there around the box (`plan::route` in the
    /// box's frame, keeping the robot's centre its radius off the box), so that walking
    /// through the box toward a point behind it earns nothing.
    PushPointAround,
}

/// Weights of the box-pushing study's reward components. Each component is also reported on its own.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    /// Weight of R_dist = −Σ_b (δ_b^t − δ_b^{t−1}), per metre of progress.
    pub dist: f32,
    /// β of R_coop: paid per large box touched by ≥ 2 robots, per step.
    pub coop: f32,
    /// γ_b of R_goal: paid once when box b is delivered.
    pub goal: f32,
    /// α of R_explore (occlusion-based contact heuristic, see `scenarios::boxpush`).
    pub explore: f32,
    /// Weight of R_approach: potential-based shaping (Ng et al. 1999) on each robot's distance to
    /// its nearest undelivered box, per metre of progress. Not in the study; without it a robot
    /// that never touches a box sees no signal but the time cost.
    pub approach: f32,
    /// What R_approach measures the distance to.
    pub approach_to: ApproachTo,
    /// Cost per step (the objective is total delivery time); subtracted each step.
    pub time: f32,
    /// Which reward each robot's learning signal is (see [`Credit`]).
    pub credit: Credit,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            dist: 10.0,
            coop: 0.01,
            goal: 5.0,
            explore: 0.005,
            approach: 1.0,
            approach_to: ApproachTo::PushPoint,
            time: 0.01,
            credit: Credit::Own,
        }
    }
}

/// Rectangular arena, centred on the origin, with walls.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArenaConfig {
    /// Inner width, metres.
    pub width: f32,
    /// Inner height, metres.
    pub height: f32,
}

/// Static shelves: fixed rectangles, axis-aligned, that neither boxes nor robots pass through,
/// drawn anew (seeded) for every episode. A straight push to a goal behind one fails.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShelfConfig {
    /// Number of shelves (0: an open floor).
    pub count: usize,
    /// Long side (m).
    pub length: f32,
    /// Short side (m).
    pub thickness: f32,
    /// Free space kept between a shelf and a wall or another shelf (m): an aisle wide enough
    /// for a large box with a robot beside it.
    pub aisle: f32,
    /// At least this many boxes (spread evenly over the small and the large ones) start with
    /// a shelf across the straight line to their goal.
    pub min_blocked: usize,
    /// Rewards follow the route around the shelves (`plan::route`): R_dist is the decrease of
    /// a box's path length to its goal, and the push point and occlusion credit face its
    /// sub-goal. `false`: straight lines, as on an open floor.
    #[serde(default = "route_default")]
    pub route: bool,
}

fn route_default() -> bool {
    true
}

impl Default for ShelfConfig {
    fn default() -> Self {
        Self {
            count: 0,
            length: 2.0,
            thickness: 0.3,
            aisle: 1.1,
            min_blocked: 0,
            route: true,
        }
    }
}

/// Everything a scenario needs. Named scenarios are presets; `--set` changes any field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioConfig {
    /// Number of robots.
    pub agents: usize,
    /// Number of small boxes.
    pub small_boxes: usize,
    /// Number of large boxes.
    pub large_boxes: usize,
    /// Parameters shared by all robots unless `robot_variants` is non-empty.
    pub robot: RobotConfig,
    /// Heterogeneous teams: robot i uses `robot_variants[i % len]`.
    pub robot_variants: Vec<RobotConfig>,
    /// Small box class.
    pub small_box: BoxConfig,
    /// Large box class.
    pub large_box: BoxConfig,
    /// Arena size.
    pub arena: ArenaConfig,
    /// A box is delivered when its centre is within this distance of its goal (m).
    pub goal_tolerance: f32,
    /// Goals closer than this to their box's start are re-drawn (m).
    pub min_goal_distance: f32,
    /// Fixed goal positions (one per box, small boxes first); empty means random goals.
    pub goals: Vec<[f32; 2]>,
    /// Episode length in env steps (truncation).
    pub max_steps: u32,
    /// Control period in seconds (one env step).
    pub dt: f32,
    /// Physics sub-steps per env step.
    pub substeps: u32,
    /// Gravity used for the floor's normal force in μ·m·g (the world itself has zero gravity).
    pub gravity: f32,
    /// Delivered boxes leave the world (no collisions, no further reward): a delivered box is
    /// done, and leaving it in place would make it an obstacle that costs reward to bump.
    pub remove_delivered: bool,
    /// Reward weights.
    pub reward: RewardConfig,
    /// Static shelves (none by default).
    #[serde(default)]
    pub shelves: ShelfConfig,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self {
            agents: 4,
            small_boxes: 3,
            large_boxes: 3,
            robot: RobotConfig::default(),
            robot_variants: Vec::new(),
            small_box: BoxConfig {
                size: 0.4,
                mass: 1.0,
                friction: 0.5,
            },
            large_box: BoxConfig {
                size: 0.7,
                mass: 2.5,
                friction: 0.5,
            },
            arena: ArenaConfig {
                width: 6.0,
                height: 6.0,
            },
            goal_tolerance: 0.2,
            min_goal_distance: 1.0,
            goals: Vec::new(),
            max_steps: 400,
            dt: 0.1,
            substeps: 1,
            gravity: 9.81,
            remove_delivered: true,
            reward: RewardConfig::default(),
            shelves: ShelfConfig::default(),
        }
    }
}

impl ScenarioConfig {
    /// Parameters of robot `i` (heterogeneous teams cycle through `robot_variants`).
    pub fn robot_params(&self, i: usize) -> &RobotConfig {
        if self.robot_variants.is_empty() {
            &self.robot
        } else {
            &self.robot_variants[i % self.robot_variants.len()]
        }
    }

    /// Total number of boxes.
    pub fn boxes(&self) -> usize {
        self.small_boxes + self.large_boxes
    }

    /// Checks that the config describes a world that can exist, before anything runs.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, reason: String| {
            Err(SimError::InvalidValue {
                key: key.to_string(),
                reason,
            })
        };
        if self.agents == 0 {
            return bad("agents", "must be at least 1".into());
        }
        if self.agents > 32 {
            return bad("agents", format!("{} exceeds the limit of 32", self.agents));
        }
        if self.boxes() == 0 {
            return bad(
                "small_boxes",
                "the scenario needs at least one box (small_boxes + large_boxes)".into(),
            );
        }
        if self.boxes() > 64 {
            return bad(
                "small_boxes",
                format!("{} boxes exceed the limit of 64", self.boxes()),
            );
        }
        let pos = |name: &str, v: f32| -> Result<()> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(SimError::InvalidValue {
                    key: name.to_string(),
                    reason: format!("must be positive and finite, got {v}"),
                })
            }
        };
        let nonneg = |name: &str, v: f32| -> Result<()> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(SimError::InvalidValue {
                    key: name.to_string(),
                    reason: format!("must be non-negative and finite, got {v}"),
                })
            }
        };
        pos("arena.width", self.arena.width)?;
        pos("arena.height", self.arena.height)?;
        pos("dt", self.dt)?;
        pos("gravity", self.gravity)?;
        pos("goal_tolerance", self.goal_tolerance)?;
        nonneg("min_goal_distance", self.min_goal_distance)?;
        if self.substeps == 0 || self.max_steps == 0 {
            return bad(
                "substeps",
                "substeps and max_steps must be at least 1".into(),
            );
        }
        for (name, b) in [
            ("small_box", &self.small_box),
            ("large_box", &self.large_box),
        ] {
            pos(&format!("{name}.size"), b.size)?;
            pos(&format!("{name}.mass"), b.mass)?;
            nonneg(&format!("{name}.friction"), b.friction)?;
        }
        let robots: Vec<&RobotConfig> = if self.robot_variants.is_empty() {
            vec![&self.robot]
        } else {
            self.robot_variants.iter().collect()
        };
        for (i, r) in robots.iter().enumerate() {
            let p = if self.robot_variants.is_empty() {
                "robot".to_string()
            } else {
                format!("robot_variants.{i}")
            };
            pos(&format!("{p}.radius"), r.radius)?;
            pos(&format!("{p}.mass"), r.mass)?;
            pos(&format!("{p}.max_force"), r.max_force)?;
            pos(&format!("{p}.max_speed"), r.max_speed)?;
            nonneg(&format!("{p}.max_torque"), r.max_torque)?;
            nonneg(&format!("{p}.linear_damping"), r.linear_damping)?;
            pos(&format!("{p}.sensing_radius"), r.sensing_radius)?;
            // The physics runs without CCD: a robot must not move further than its own radius
            // in one substep by more than its diameter, or it could pass through another robot.
            let travel = r.max_speed * self.dt / self.substeps as f32;
            if travel > 2.0 * r.radius {
                return bad(
                    &format!("{p}.max_speed"),
                    format!(
                        "{p}.max_speed × dt / substeps = {travel} m exceeds the diameter of {p} ({}): a robot \
                     could pass through objects in one substep; raise substeps or lower max_speed",
                        2.0 * r.radius
                    ),
                );
            }
        }
        if !self.goals.is_empty() && self.goals.len() != self.boxes() {
            return bad(
                "goals",
                format!(
                    "goals lists {} positions but the scenario has {} boxes",
                    self.goals.len(),
                    self.boxes()
                ),
            );
        }
        let (hw, hh) = (self.arena.width / 2.0, self.arena.height / 2.0);
        for (b, g) in self.goals.iter().enumerate() {
            if !(g[0].abs() < hw && g[1].abs() < hh) {
                return bad(
                    "goals",
                    format!(
                        "goal {b} at ({}, {}) is outside the arena (|x| < {hw}, |y| < {hh})",
                        g[0], g[1]
                    ),
                );
            }
        }
        // Area check: boxes and robots (with clearance) must fit in well under the arena area,
        // otherwise rejection sampling of the start state cannot succeed.
        let mut need = 0.0f32;
        need += self.small_boxes as f32 * (self.small_box.size + 0.2).powi(2);
        need += self.large_boxes as f32 * (self.large_box.size + 0.2).powi(2);
        for i in 0..self.agents {
            need += (2.0 * self.robot_params(i).radius + 0.1).powi(2);
        }
        let area = self.arena.width * self.arena.height;
        if need > 0.5 * area {
            return bad(
                "arena",
                format!(
                    "{} boxes and {} robots need about {need:.2} m² but the {}x{} arena only fits {:.2} m² of objects",
                    self.boxes(),
                    self.agents,
                    self.arena.width,
                    self.arena.height,
                    0.5 * area
                ),
            );
        }
        let biggest = self.small_box.size.max(self.large_box.size);
        if biggest * std::f32::consts::SQRT_2 + 0.1 >= self.arena.width.min(self.arena.height) {
            return bad("arena", "a box does not fit in the arena".into());
        }
        let sh = &self.shelves;
        if sh.count > 0 {
            pos("shelves.length", sh.length)?;
            pos("shelves.thickness", sh.thickness)?;
            nonneg("shelves.aisle", sh.aisle)?;
            if sh.count > 16 {
                return bad(
                    "shelves.count",
                    format!("{} exceeds the limit of 16", sh.count),
                );
            }
            if sh.length + 2.0 * sh.aisle >= self.arena.width.min(self.arena.height) {
                return bad(
                    "shelves.length",
                    format!(
                        "a shelf of {} m with aisles of {} m on both sides does not fit in the {}x{} arena",
                        sh.length, sh.aisle, self.arena.width, self.arena.height
                    ),
                );
            }
            if sh.min_blocked > self.boxes() {
                return bad(
                    "shelves.min_blocked",
                    format!("{} exceeds the {} boxes", sh.min_blocked, self.boxes()),
                );
            }
        } else if sh.min_blocked > 0 {
            return bad(
                "shelves.min_blocked",
                "needs shelves (shelves.count > 0)".into(),
            );
        }
        Ok(())
    }

    /// Applies `key=value` overrides (dotted keys, list indices as numbers: `robot_variants.0.mass`).
    /// The value is parsed as JSON when it can be (numbers, booleans, lists), else as a string.
    pub fn apply_overrides<S: AsRef<str>>(&mut self, overrides: &[S]) -> Result<()> {
        if overrides.is_empty() {
            return Ok(());
        }
        let mut tree = serde_json::to_value(&*self).map_err(|e| SimError::BadValue {
            key: "<config>".into(),
            msg: e.to_string(),
        })?;
        for arg in overrides {
            let (key, value) = parse_override(arg.as_ref())?;
            set_path(&mut tree, &key, value)?;
            // Parse after each override so the error names the key that broke it.
            *self = serde_json::from_value(tree.clone()).map_err(|e| SimError::BadValue {
                key: key.clone(),
                msg: e.to_string(),
            })?;
        }
        Ok(())
    }
}

/// Splits `key=value` and parses the value as JSON, falling back to a plain string.
pub fn parse_override(arg: &str) -> Result<(String, Value)> {
    let (k, v) = arg
        .split_once('=')
        .ok_or_else(|| SimError::MalformedOverride {
            arg: arg.to_string(),
        })?;
    let value = serde_json::from_str(v).unwrap_or_else(|_| Value::String(v.to_string()));
    Ok((k.trim().to_string(), value))
}

/// Sets a dotted path in a JSON tree; fails on unknown keys, naming the valid ones.
pub fn set_path(tree: &mut Value, key: &str, value: Value) -> Result<()> {
    let mut node = tree;
    let parts: Vec<&str> = key.split('.').collect();
    for (depth, part) in parts.iter().enumerate() {
        let last = depth + 1 == parts.len();
        node = match node {
            Value::Object(map) => {
                if !map.contains_key(*part) {
                    let mut valid: Vec<&String> = map.keys().collect();
                    valid.sort();
                    let prefix = parts[..depth].join(".");
                    let valid = valid
                        .iter()
                        .map(|k| {
                            if prefix.is_empty() {
                                k.to_string()
                            } else {
                                format!("{prefix}.{k}")
                            }
                        })
                        .collect::<Vec<_>>()
                        .join(", ");
                    return Err(SimError::UnknownKey {
                        key: key.to_string(),
                        valid,
                    });
                }
                let slot = map.get_mut(*part).ok_or_else(|| SimError::UnknownKey {
                    key: key.to_string(),
                    valid: String::new(),
                })?;
                if last {
                    *slot = value;
                    return Ok(());
                }
                slot
            }
            Value::Array(items) => {
                let idx: usize = part.parse().map_err(|_| SimError::BadValue {
                    key: key.to_string(),
                    msg: format!("`{part}` is not a list index"),
                })?;
                let len = items.len();
                let slot = items.get_mut(idx).ok_or_else(|| SimError::BadValue {
                    key: key.to_string(),
                    msg: format!("index {idx} out of range (list has {len} items)"),
                })?;
                if last {
                    *slot = value;
                    return Ok(());
                }
                slot
            }
            _ => {
                return Err(SimError::UnknownKey {
                    key: key.to_string(),
                    valid: format!("`{}` is a value, not a section", parts[..depth].join(".")),
                });
            }
        };
    }
    Ok(())
}
