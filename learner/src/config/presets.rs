//! The presets: TOML files under `learner/presets/`, embedded in the binary.
//!
//! A run's defaults are layered, later files winning key by key: `defaults.toml`, then
//! `critic-less.toml` for an algorithm without a critic, then `scenarios/<scenario>.toml`
//! when the scenario has one. A scenario file may start from another (`extends = "name"`),
//! and its `[with_critic]` table applies only to algorithms that train a critic. The scenario
//! config itself (`env`) is the simulator's own preset of the scenario.

use serde_json::Value;

use crate::config::merge;
use crate::error::{LearnerError, Result};

/// Every preset file, by its path under `learner/presets/` (without `.toml`).
pub const FILES: &[(&str, &str)] = &[
    ("defaults", include_str!("../../presets/defaults.toml")),
    (
        "critic-less",
        include_str!("../../presets/critic-less.toml"),
    ),
    (
        "scenarios/pair-large",
        include_str!("../../presets/scenarios/pair-large.toml"),
    ),
    (
        "scenarios/transport",
        include_str!("../../presets/scenarios/transport.toml"),
    ),
    (
        "scenarios/warehouse",
        include_str!("../../presets/scenarios/warehouse.toml"),
    ),
    (
        "scenarios/warehouse-het",
        include_str!("../../presets/scenarios/warehouse-het.toml"),
    ),
    (
        "scenarios/warehouse-clutter",
        include_str!("../../presets/scenarios/warehouse-clutter.toml"),
    ),
];

fn file(name: &str) -> Option<&'static str> {
    FILES.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

fn parse(name: &str, text: &str) -> Result<Value> {
    let v: toml::Value = toml::from_str(text).map_err(|e| LearnerError::ConfigFile {
        path: format!("preset {name}"),
        reason: e.to_string(),
    })?;
    serde_json::to_value(v).map_err(LearnerError::from)
}

/// The tree of scenario preset `scenario` (with what it extends), for an algorithm with or
/// without a critic; `None` when the scenario has no preset file.
fn scenario_tree(scenario: &str, with_critic: bool, depth: usize) -> Result<Option<Value>> {
    let name = format!("scenarios/{scenario}");
    let Some(text) = file(&name) else {
        return Ok(None);
    };
    let mut own = parse(&name, text)?;
    let Value::Object(map) = &mut own else {
        return Ok(None);
    };
    let base = match map.remove("extends") {
        Some(Value::String(parent)) if depth < 4 => scenario_tree(&parent, with_critic, depth + 1)?,
        Some(other) => {
            return Err(LearnerError::ConfigFile {
                path: format!("preset {name}"),
                reason: format!("`extends` must name another scenario preset, got {other}"),
            });
        }
        None => None,
    };
    let critic_part = map.remove("with_critic");
    let mut tree = base.unwrap_or_else(|| Value::Object(Default::default()));
    merge_any(&mut tree, own);
    if let (true, Some(c)) = (with_critic, critic_part) {
        merge_any(&mut tree, c);
    }
    Ok(Some(tree))
}

/// Deep-merges `top` over `base`, adding keys `base` lacks (presets may set any key of the
/// defaults; the result is checked against the defaults' keys by [`layered`]).
fn merge_any(base: &mut Value, top: Value) {
    match (base, top) {
        (Value::Object(b), Value::Object(t)) => {
            for (k, v) in t {
                match b.get_mut(&k) {
                    Some(slot) => merge_any(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// The layered preset tree of a scenario and algorithm (everything but `scenario`, `algo`
/// and `env`). A key in a preset file that the defaults do not have is an error naming it.
pub fn layered(scenario: &str, with_critic: bool) -> Result<Value> {
    let mut tree = parse("defaults", file("defaults").unwrap_or_default())?;
    if !with_critic {
        let cl = parse("critic-less", file("critic-less").unwrap_or_default())?;
        merge(&mut tree, cl, "")?;
    }
    if let Some(sc) = scenario_tree(scenario, with_critic, 0)? {
        merge(&mut tree, sc, "")?;
    }
    Ok(tree)
}
