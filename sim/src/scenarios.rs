//! The scenario registry: names are the contract, configs are typed presets.
//!
//! Every scenario is the [`boxpush::BoxPush`] task on a different [`ScenarioConfig`]; adding a
//! scenario means adding a preset here (or a new `Scenario` impl for a different task).

pub mod boxpush;

use std::sync::Arc;

use crate::config::{Drive, RewardConfig, RobotConfig, ScenarioConfig};
use crate::error::{Result, SimError};
use crate::scenario::Scenario;

/// A registry entry.
pub struct Entry {
    /// Name used on the command line.
    pub name: &'static str,
    /// One-line description.
    pub about: &'static str,
    /// Default config of the scenario.
    pub preset: fn() -> ScenarioConfig,
}

/// All scenarios, default first.
pub const REGISTRY: &[Entry] = &[
    Entry {
        name: "warehouse",
        about: "the box-pushing study's figure 2: 4 robots, 3 small + 3 large boxes, each with a goal (default)",
        preset: warehouse,
    },
    Entry {
        name: "push-one",
        about: "1 robot, 1 small box",
        preset: push_one,
    },
    Entry {
        name: "pair-large",
        about: "2 robots, 1 large box that one robot cannot move",
        preset: pair_large,
    },
    Entry {
        name: "transport",
        about: "VMAS transport rules: 4 robots, one heavy package, no floor friction, 100 steps",
        preset: transport,
    },
    Entry {
        name: "warehouse-het",
        about: "warehouse with robots that differ in drive, force, speed and sensing radius",
        preset: warehouse_het,
    },
    Entry {
        name: "warehouse-clutter",
        about: "warehouse with 3 static shelves (seeded per episode); at least 3 boxes have a shelf across the straight line to their goal",
        preset: warehouse_clutter,
    },
];

/// The scenario `boxpush train` and `sim rollout` use when none is named.
pub const DEFAULT_SCENARIO: &str = "warehouse";

/// Comma-separated list of scenario names, for error messages.
pub fn names() -> String {
    REGISTRY
        .iter()
        .map(|e| e.name)
        .collect::<Vec<_>>()
        .join(", ")
}

/// Looks up a scenario's preset config by name.
pub fn preset(name: &str) -> Result<ScenarioConfig> {
    REGISTRY
        .iter()
        .find(|e| e.name == name)
        .map(|e| (e.preset)())
        .ok_or_else(|| SimError::UnknownScenario {
            name: name.to_string(),
            valid: names(),
        })
}

/// Builds a scenario from its name and `key=value` overrides, validating the result.
pub fn make<S: AsRef<str>>(name: &str, overrides: &[S]) -> Result<Arc<dyn Scenario>> {
    let mut cfg = preset(name)?;
    cfg.apply_overrides(overrides)?;
    build(name, cfg)
}

/// Builds a scenario from an explicit config (e.g. one stored in a checkpoint).
pub fn build(name: &str, cfg: ScenarioConfig) -> Result<Arc<dyn Scenario>> {
    preset(name)?; // name must be registered
    Ok(Arc::new(boxpush::BoxPush::new(name, cfg)?))
}

/// Credit by target box: with a box assignment (`--hierarchy scripted|learned`) each robot
/// learns from its own box's progress, which its critic can predict; without one it falls back
/// to `own` (docs/results.md, "credit").
fn warehouse() -> ScenarioConfig {
    let mut c = ScenarioConfig::default();
    c.reward.credit = crate::config::Credit::Target;
    c
}

/// The warehouse with shelves: 2 m × 0.3 m, 1.1 m aisles (a large box and a robot side by
/// side), horizontal or vertical, redrawn every episode; three boxes (one small, two large)
/// start with a shelf across the straight line to their goal. A 7 m floor (the warehouse's is
/// 6 m) leaves room for the shelves and their aisles; a longer episode, for the detours.
fn warehouse_clutter() -> ScenarioConfig {
    let mut c = warehouse();
    c.arena.width = 7.0;
    c.arena.height = 7.0;
    c.max_steps = 500;
    c.shelves = crate::config::ShelfConfig {
        count: 3,
        length: 2.0,
        thickness: 0.3,
        aisle: 1.1,
        min_blocked: 3,
        route: true,
    };
    c
}

fn push_one() -> ScenarioConfig {
    ScenarioConfig {
        agents: 1,
        small_boxes: 1,
        large_boxes: 0,
        robot: RobotConfig {
            sensing_radius: 10.0,
            ..RobotConfig::default()
        },
        arena: crate::config::ArenaConfig {
            width: 4.0,
            height: 4.0,
        },
        max_steps: 200,
        ..ScenarioConfig::default()
    }
}

fn pair_large() -> ScenarioConfig {
    ScenarioConfig {
        agents: 2,
        small_boxes: 0,
        large_boxes: 1,
        robot: RobotConfig {
            sensing_radius: 10.0,
            ..RobotConfig::default()
        },
        arena: crate::config::ArenaConfig {
            width: 4.0,
            height: 4.0,
        },
        max_steps: 300,
        ..ScenarioConfig::default()
    }
}

/// VMAS `transport`: 4 agents push one package of mass 50 to a goal; there is no floor friction,
/// only the package's inertia, so the agents must gang up to move it in time. The reward is VMAS's
/// shaping, 100 × the decrease of the package–goal distance, and the episode lasts 100 steps.
/// Sizes are VMAS's scaled up (its world is [-1,1]², here 2 m wide); agent forces are sized so
/// that one agent alone moves the package far too slowly to deliver it within the episode.
fn transport() -> ScenarioConfig {
    ScenarioConfig {
        agents: 4,
        small_boxes: 0,
        large_boxes: 1,
        robot: RobotConfig {
            radius: 0.05,
            mass: 1.0,
            max_force: 2.0,
            max_speed: 1.0,
            linear_damping: 2.5,
            sensing_radius: 10.0,
            ..RobotConfig::default()
        },
        large_box: crate::config::BoxConfig {
            size: 0.3,
            mass: 50.0,
            friction: 0.0,
        },
        arena: crate::config::ArenaConfig {
            width: 2.0,
            height: 2.0,
        },
        goal_tolerance: 0.15,
        min_goal_distance: 0.6,
        max_steps: 100,
        reward: RewardConfig {
            dist: 100.0,
            coop: 0.0,
            goal: 0.0,
            explore: 0.0,
            approach: 0.0,
            approach_to: crate::config::ApproachTo::PushPoint,
            time: 0.0,
            credit: crate::config::Credit::Own,
        },
        ..ScenarioConfig::default()
    }
}

fn warehouse_het() -> ScenarioConfig {
    let base = RobotConfig::default();
    ScenarioConfig {
        robot_variants: vec![
            // A strong, slow, short-sighted holonomic pusher.
            RobotConfig {
                max_force: 10.0,
                max_speed: 0.7,
                sensing_radius: 2.0,
                ..base.clone()
            },
            // A fast, weak scout with long sensing.
            RobotConfig {
                radius: 0.12,
                max_force: 6.5,
                max_speed: 1.4,
                sensing_radius: 4.5,
                ..base.clone()
            },
            // A differential-drive robot.
            RobotConfig {
                drive: Drive::DiffDrive,
                max_force: 9.0,
                max_torque: 1.5,
                sensing_radius: 3.0,
                ..base.clone()
            },
            // A larger differential-drive robot.
            RobotConfig {
                radius: 0.2,
                mass: 1.5,
                drive: Drive::DiffDrive,
                max_force: 8.0,
                max_speed: 0.9,
                max_torque: 2.0,
                sensing_radius: 2.5,
                ..base
            },
        ],
        ..warehouse()
    }
}

/// Looks up an entry (for `sim scenarios`).
pub fn entry(name: &str) -> Option<&'static Entry> {
    REGISTRY.iter().find(|e| e.name == name)
}
