//! The acting path as ONNX graphs (`boxpush export`), built with the ONNX protobuf types
//! (compiled from `proto/onnx.proto` by the build script) and encoded by prost.
//!
//! The low-level graph takes the scenario's raw observations and, for a hierarchical policy,
//! the box each robot is assigned, and holds everything between them and the action `Policy.Act`
//! returns: the egocentric low-level observation ([`crate::hierarchy`]), the observation
//! normalisation, the network (MLP or entity encoder, graph layer, shared or per-robot
//! parameters) and the distribution head. A learned high level is a second graph that turns
//! the same raw observations and the current assignment into each robot's log-probability of
//! every choice. What stays outside is what is not arithmetic on tensors: when to decide, and
//! the assignment itself (a small optimisation), which [`policy_json`] documents and
//! `examples/python/act_onnx.py` runs.
//!
//! Names of the graphs' inputs and outputs: [`OBS`], [`ASSIGNMENT`], [`ACTION`], the
//! distribution's parameters (`mean`/`log_std` or `alpha`/`beta`), [`LL_OBS`], and for the
//! high level [`LOG_PROBS`] and [`HL_OBS`].

mod graph;
mod net;
mod view;

/// The ONNX model format's messages (`proto/onnx.proto`).
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

use pb::{GraphProto, ModelProto, OperatorSetIdProto, StringStringEntryProto, ValueInfoProto};
use prost::Message;
use serde_json::{Value, json};

use boxpush_sim::EnvSpec;

use crate::agent::Agent;
use crate::dist::DistKind;
use crate::error::{PolicyError, Result};
use crate::hierarchy::{Hierarchy, HierarchyKind, MASKED_SCORE};
use crate::model::HighLevelActor;
use graph::{Builder, Dim, Elem, value_info};

pub use graph::OPSETS;

/// The default opset.
pub const DEFAULT_OPSET: i64 = 17;
/// Input: raw observations `[batch, agents, obs_dim]`, f32.
pub const OBS: &str = "obs";
/// Input of hierarchical graphs: each robot's box, `[batch, agents]`, i64 (−1: none).
pub const ASSIGNMENT: &str = "assignment";
/// Output: the deterministic action `[batch, agents, action_dim]`.
pub const ACTION: &str = "action";
/// Output of hierarchical low-level graphs: the egocentric observation the network reads.
pub const LL_OBS: &str = "ll_obs";
/// Output of the high-level graph: log-probabilities of every choice `[batch, agents, boxes + 1]`.
pub const LOG_PROBS: &str = "log_probs";
/// Output of the high-level graph: its observation `[batch, agents, hl_dim]`.
pub const HL_OBS: &str = "hl_obs";

/// What the graphs' metadata says about the policy.
#[derive(Clone, Debug)]
pub struct ExportInfo {
    pub scenario: String,
    pub algo: String,
    pub policy_version: u64,
    /// A hash of the resolved training config.
    pub config_hash: String,
    pub boxpush_version: String,
    /// The checkpoint file exported.
    pub checkpoint: String,
    /// File name of the low-level model (as policy.json refers to it).
    pub model_file: String,
    /// File name of the high-level model.
    pub high_model_file: String,
}

/// The encoded models and the policy description.
#[derive(Debug)]
pub struct Exported {
    /// The low-level (or only) model.
    pub model: Vec<u8>,
    /// The learned high level's model.
    pub high: Option<Vec<u8>>,
    /// `policy.json`.
    pub policy_json: Value,
}

/// Exports `agent` (built for `env`) at `opset`.
pub fn export(agent: &Agent, env: &EnvSpec, info: &ExportInfo, opset: i64) -> Result<Exported> {
    if !OPSETS.contains(&opset) {
        return Err(PolicyError::InvalidSetting {
            key: "--opset",
            reason: format!(
                "{opset} is not supported; choose {} to {}",
                OPSETS.start(),
                OPSETS.end()
            ),
        });
    }
    let h = agent.hierarchy();
    if let Some(h) = h
        && h.config().sub_goals
        && h.has_shelves()
    {
        return Err(PolicyError::UnsupportedScenario {
            reason: "the box-assignment layer routes boxes around shelves (hierarchy.sub_goals), \
                     which policy.json does not describe yet; export a policy trained with \
                     hierarchy.sub_goals = false or on a floor without shelves"
                .into(),
        });
    }
    let meta = metadata(agent, env, info, "low_level");
    let model = model_of(low_graph(agent, env)?, meta, opset).encode_to_vec();
    let high = match (agent.high(), h) {
        (Some(high), Some(h)) => {
            let meta = metadata(agent, env, info, "high_level");
            Some(model_of(high_graph(high, h, env)?, meta, opset).encode_to_vec())
        }
        _ => None,
    };
    Ok(Exported {
        model,
        high,
        policy_json: policy_json(agent, env, info),
    })
}

fn model_of(g: GraphProto, meta: Vec<StringStringEntryProto>, opset: i64) -> ModelProto {
    ModelProto {
        ir_version: graph::ir_version(opset),
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: opset,
        }],
        producer_name: "boxpush".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        model_version: 1,
        doc_string: "A boxpush policy: see metadata_props and policy.json beside it.".into(),
        graph: Some(g),
        metadata_props: meta,
        ..Default::default()
    }
}

fn obs_dims(env: &EnvSpec) -> [Dim; 3] {
    [Dim::Batch, Dim::Fixed(env.agents), Dim::Fixed(env.obs_dim)]
}

fn inputs(env: &EnvSpec, hierarchical: bool) -> Vec<ValueInfoProto> {
    let mut v = vec![value_info(
        OBS,
        Elem::F32,
        &obs_dims(env),
        "raw observations, one row per robot, laid out as metadata obs_layout",
    )];
    if hierarchical {
        v.push(value_info(
            ASSIGNMENT,
            Elem::I64,
            &[Dim::Batch, Dim::Fixed(env.agents)],
            "each robot's box (index into the box tokens), or -1 for none",
        ));
    }
    v
}

/// The low level (or the whole policy, without a hierarchy).
fn low_graph(agent: &Agent, env: &EnvSpec) -> Result<GraphProto> {
    let mut b = Builder::default();
    let actor = agent.actor();
    let h = agent.hierarchy();
    let x = match h {
        Some(h) => {
            b.scope("low_level_obs");
            view::low_level(&mut b, h, OBS, ASSIGNMENT)
        }
        None => OBS.to_string(),
    };
    let head = net::actor(&mut b, actor, &x)?;
    let a = env.action_dim;
    let adims = [Dim::Batch, Dim::Fixed(env.agents), Dim::Fixed(a)];
    b.output(&head.action, ACTION);
    let mut outputs = vec![value_info(
        ACTION,
        Elem::F32,
        &adims,
        "the deterministic action, as Policy.Act returns it (a Normal's mean is not clipped: the environment clips)",
    )];
    for (name, v) in &head.params {
        b.output(v, name);
        outputs.push(value_info(
            name,
            Elem::F32,
            &adims,
            "a parameter of the action distribution",
        ));
    }
    if let Some(h) = h {
        b.output(&x, LL_OBS);
        outputs.push(value_info(
            LL_OBS,
            Elem::F32,
            &[Dim::Batch, Dim::Fixed(env.agents), Dim::Fixed(h.ll_dim())],
            "the egocentric low-level observation the network reads",
        ));
    }
    let parts = b.finish();
    Ok(GraphProto {
        name: "boxpush_policy".into(),
        node: parts.nodes,
        initializer: parts.inits,
        input: inputs(env, h.is_some()),
        output: outputs,
        doc_string: "raw observations (and the box assignment) in, actions out".into(),
        ..Default::default()
    })
}

/// The learned high level: per robot, the log-probability of every choice (each box, then
/// none), with choices that cannot be made masked as the policy masks them (about −1e9).
fn high_graph(high: &HighLevelActor, h: &Hierarchy, env: &EnvSpec) -> Result<GraphProto> {
    let mut b = Builder::default();
    b.scope("high_level_obs");
    let hl = view::high_obs(&mut b, h, OBS, ASSIGNMENT);
    b.scope("high_level");
    let pos = b.slice(&hl, 2, 0, 2);
    let logits = net::trunk(&mut b, &high.trunk, &hl, None, &pos, &pos, h.agents())?;
    let offsets: Vec<i64> = (0..h.boxes()).map(|k| h.hl_mask_offset(k) as i64).collect();
    let logits = match high.prior {
        Some(p) => {
            // −weight × the scripted cost of each choice, as `HighLevelActor::prior_logits`.
            use crate::hierarchy::hl_field::*;
            let mut col = |f: usize| {
                let idx: Vec<i64> = offsets.iter().map(|&o| o + f as i64).collect();
                b.gather_const(&hl, &idx, &[idx.len()], 2)
            };
            let (rx, ry, large) = (col(REL_X), col(REL_Y), col(LARGE));
            let (to_goal, mine, blocked) = (col(TO_GOAL), col(MINE), col(BLOCKED));
            let dist = b.hypot(&rx, &ry);
            let share = b.mul_scalar(&large, -0.5);
            let share = b.add_scalar(&share, 1.0);
            let g = b.mul(&to_goal, &share);
            let g = b.mul_scalar(&g, p.goal_weight);
            let k = b.mul_scalar(&mine, -p.keep_bonus);
            let bl = b.mul_scalar(&blocked, p.blocked_penalty);
            let l = b.mul_scalar(&large, p.large_penalty);
            let cost = b.add(&dist, &g);
            let cost = b.add(&cost, &k);
            let cost = b.add(&cost, &bl);
            let cost = b.add(&cost, &l);
            // `Prior::none_cost`: the margin above the costliest box, or above 0.
            let per_box: Vec<String> = (0..offsets.len())
                .map(|k| b.slice(&cost, 2, k, k + 1))
                .collect();
            let zero = b.scalar(0.0);
            let mut args: Vec<&str> = per_box.iter().map(String::as_str).collect();
            args.push(&zero);
            let none = b.op("Max", &args, vec![]);
            let none = b.add_scalar(&none, crate::hierarchy::Prior::NONE_MARGIN);
            let cost = b.concat(&[&cost, &none], 2);
            let prior = b.mul_scalar(&cost, -p.weight);
            b.add(&logits, &prior)
        }
        None => logits,
    };
    let m = b.gather_const(&hl, &offsets, &[offsets.len()], 2); // [B, N, K]
    let half = b.scalar(0.5);
    let m = b.cmp("GreaterOrEqual", &m, &half);
    let m = b.as_f32(&m);
    let none = b.slice(&m, 2, 0, 1);
    let none = b.mul_scalar(&none, 0.0);
    let none = b.add_scalar(&none, 1.0);
    let m = b.concat(&[&m, &none], 2);
    // logits · m + (1 − m) · MASKED_LOGIT, as the categorical builds them.
    let kept = b.mul(&logits, &m);
    let one = b.scalar(1.0);
    let off = b.sub(&one, &m);
    let off = b.mul_scalar(&off, crate::dist::MASKED_LOGIT as f32);
    let masked = b.add(&kept, &off);
    let lp = b.op("LogSoftmax", &[&masked], vec![graph::int("axis", -1)]);
    b.output(&lp, LOG_PROBS);
    b.output(&hl, HL_OBS);
    let parts = b.finish();
    let n = env.agents;
    Ok(GraphProto {
        name: "boxpush_high_level".into(),
        node: parts.nodes,
        initializer: parts.inits,
        input: inputs(env, true),
        output: vec![
            value_info(
                LOG_PROBS,
                Elem::F32,
                &[Dim::Batch, Dim::Fixed(n), Dim::Fixed(h.hl_choices())],
                "each robot's log-probability of each choice: box 0..boxes-1, then none; a masked choice is about -1e9",
            ),
            value_info(
                HL_OBS,
                Elem::F32,
                &[Dim::Batch, Dim::Fixed(n), Dim::Fixed(h.hl_dim())],
                "the high level's observation",
            ),
        ],
        doc_string: "raw observations and the current assignment in, per-robot choice scores out"
            .into(),
        ..Default::default()
    })
}

fn layout_json(env: &EnvSpec) -> Value {
    Value::Array(
        env.obs_layout
            .iter()
            .map(|s| json!({"name": s.name, "offset": s.offset, "len": s.len}))
            .collect(),
    )
}

fn dist_name(agent: &Agent) -> &'static str {
    agent.actor().dist.name()
}

fn metadata(
    agent: &Agent,
    env: &EnvSpec,
    info: &ExportInfo,
    role: &str,
) -> Vec<StringStringEntryProto> {
    let a = env.action_dim;
    let kind = agent
        .hierarchy()
        .map_or(HierarchyKind::None, |h| h.config().kind);
    let params = match agent.actor().dist {
        DistKind::Normal => "mean,log_std",
        DistKind::Beta => "alpha,beta",
    };
    let inputs = if agent.hierarchy().is_some() {
        format!("{OBS},{ASSIGNMENT}")
    } else {
        OBS.to_string()
    };
    let outputs = match role {
        "high_level" => format!("{LOG_PROBS},{HL_OBS}"),
        _ if agent.hierarchy().is_some() => format!("{ACTION},{params},{LL_OBS}"),
        _ => format!("{ACTION},{params}"),
    };
    let entries: Vec<(&str, String)> = vec![
        ("scenario", info.scenario.clone()),
        ("algo", info.algo.clone()),
        ("dist", dist_name(agent).to_string()),
        ("hierarchy", kind.to_string()),
        ("role", role.to_string()),
        ("agents", env.agents.to_string()),
        ("obs_dim", env.obs_dim.to_string()),
        ("action_dim", a.to_string()),
        ("obs_layout", layout_json(env).to_string()),
        ("action_low", json!(env.action_low[..a]).to_string()),
        ("action_high", json!(env.action_high[..a]).to_string()),
        ("policy_version", info.policy_version.to_string()),
        ("config_hash", info.config_hash.clone()),
        ("boxpush_version", info.boxpush_version.clone()),
        ("checkpoint", info.checkpoint.clone()),
        ("inputs", inputs),
        ("outputs", outputs),
    ];
    entries
        .into_iter()
        .map(|(k, v)| StringStringEntryProto {
            key: k.to_string(),
            value: v,
        })
        .collect()
}

/// `policy.json`: what a caller needs besides the graphs: the layouts, the inputs and outputs,
/// and for a hierarchical policy when and how its high level decides.
pub fn policy_json(agent: &Agent, env: &EnvSpec, info: &ExportInfo) -> Value {
    let a = env.action_dim;
    let h = agent.hierarchy();
    let (p1, p2) = match agent.actor().dist {
        DistKind::Normal => ("mean", "log_std"),
        DistKind::Beta => ("alpha", "beta"),
    };
    let mut inputs = json!({
        OBS: {"shape": ["batch", env.agents, env.obs_dim], "dtype": "float32",
              "what": "raw observations, one row per robot, laid out as obs_layout"},
    });
    let mut outputs = json!({
        ACTION: {"shape": ["batch", env.agents, a], "dtype": "float32",
                 "what": "the deterministic action as Policy.Act returns it (a Normal's mean is not clipped: the environment clips to the action bounds)"},
        p1: {"shape": ["batch", env.agents, a], "dtype": "float32", "what": "distribution parameter"},
        p2: {"shape": ["batch", env.agents, a], "dtype": "float32", "what": "distribution parameter"},
    });
    let mut out = json!({
        "format": "boxpush-policy/1",
        "boxpush_version": info.boxpush_version,
        "scenario": info.scenario,
        "algo": info.algo,
        "dist": dist_name(agent),
        "policy_version": info.policy_version,
        "config_hash": info.config_hash,
        "checkpoint": info.checkpoint,
        "model": info.model_file,
        "agents": env.agents,
        "obs_dim": env.obs_dim,
        "action_dim": a,
        "action_low": env.action_low[..a].to_vec(),
        "action_high": env.action_high[..a].to_vec(),
        "obs_layout": layout_json(env),
        "distribution": match agent.actor().dist {
            DistKind::Normal => "diagonal Normal(mean, exp(log_std)); the deterministic action is the mean",
            DistKind::Beta => "Beta(alpha, beta) per dimension on [0, 1], mapped to [low, high]; the deterministic action is the mode (alpha-1)/(alpha+beta-2), or the mean alpha/(alpha+beta) where alpha+beta-2 < 1e-6",
        },
    });
    let high_level = match h {
        None => json!({"kind": "none"}),
        Some(h) => {
            inputs[ASSIGNMENT] = json!({"shape": ["batch", env.agents], "dtype": "int64",
                "what": "each robot's box (index into the box[k] tokens), -1 for none: the high level's decision"});
            outputs[LL_OBS] = json!({"shape": ["batch", env.agents, h.ll_dim()], "dtype": "float32",
                "what": "the egocentric low-level observation (own | target | obstacle[3] | mate[3])"});
            high_level_json(h, info)
        }
    };
    out["inputs"] = inputs;
    out["outputs"] = outputs;
    out["high_level"] = high_level;
    if let Some(h) = h {
        out["view"] = json!({
            "what": "how the team's view of the boxes is read from the raw observations (Hierarchy::view)",
            "arena_half": h.half,
            "self_pos_offset": h.pos_offset,
            "self_time_offset": h.time_offset,
            "box_offset": h.box_offset,
            "box_width": h.box_width,
            "boxes": h.boxes(),
            "box_sizes": h.sizes,
            "own": h.own,
            "robot_offset": h.robot_offset,
            "box_token": ["rel_x", "rel_y", "vel_x", "vel_y", "goal_rel_box_x", "goal_rel_box_y",
                          "goal_rel_robot_x", "goal_rel_robot_y", "cos4", "sin4", "large",
                          "touching", "delivered", "visible"],
            "rules": "robot position = self.pos * arena_half; a box is present when some robot's token has visible > 0.5 and no robot's has delivered > 0.5; its position is the first such robot's position + (rel_x, rel_y) and its goal that position + (goal_rel_box_x, goal_rel_box_y), velocity, orientation and large (> 0.5) from the same token; an episode starts when robot 0's self.time >= 0.9999",
        });
    }
    out
}

fn high_level_json(h: &Hierarchy, info: &ExportInfo) -> Value {
    let c = h.config();
    let schedule = "a decision is taken when the plan is empty (a new client), at an episode start, when the set of delivered boxes changed since the last decision, when a robot's box is no longer present, or when the plan's age reaches decide_every; otherwise the assignment is kept and its age grows by one each step";
    let mut v = json!({
        "kind": c.kind.to_string(),
        "decide_every": c.decide_every(),
        "schedule": schedule,
        "plan": "per env: assignment (box per robot, -1 none), age (steps since the decision), delivered (bit b: box b was delivered at the decision)",
        "idle": c.idle,
    });
    match c.kind {
        HierarchyKind::Scripted => {
            v["hysteresis"] = json!({"keep_bonus": c.keep_bonus,
                "what": "metres taken off the cost of a robot's current box (none at an episode start)"});
            v["assignment"] = json!({
                "minimises": "the sum over robots of cost(i, slot) over slot assignments (scipy.optimize.linear_sum_assignment on the integer weights), over every subset of the first 10 present large boxes taken on (in box order, subsets in increasing bit order, at most agents/2 of them)",
                "slots": "two per large box of the subset (share 0.5), one per present small box (share 1), then idle slots up to one slot per robot",
                "cost": "cost(i, b) = dist(robot_i, box_b) + goal_weight * dist(box_b, goal_b) * share - (keep_bonus if b is robot i's current box) + box_cost(b); box_cost(b) = (blocked_penalty if blocked(b) else 0) + (large_penalty if b is large else 0); blocked(b): some other present box k has t in (0, 1] and dist(p + t d, pos_k) < sqrt(0.5) * (size_b + size_k) + 0.15, with p = pos_b, d = goal_b - p, t = clamp(((pos_k - p) . d) / (d . d), 0, 1) (never when d . d < 1e-6); dist(p, q) = sqrt((p_x - q_x)^2 + (p_y - q_y)^2); all in float32 in this order",
                "idle_cost": 100.0,
                "weights": "w = -trunc(cost * 1000) as int64 (cost * 1000 in float32); the solver maximises the summed w",
                "plan_total": "total = float32(-sum w) / 1000 + 100 * (number of subset boxes with fewer than two robots), float32; the first subset with the smallest total wins",
                "idle_robots": "a robot left idle (-1) joins the nearest large box some robot is on (the first in robot order when tied); when none is, with idle = any the nearest present box, with idle = large the nearest present large box, and with none present it stays idle",
                "goal_weight": c.goal_weight,
                "keep_bonus": c.keep_bonus,
                "blocked_penalty": c.blocked_penalty,
                "large_penalty": c.large_penalty,
            });
        }
        HierarchyKind::Learned => {
            v["model"] = json!(info.high_model_file);
            v["joint"] = json!(c.joint());
            v["pair_large"] = json!(c.pair_large);
            v["choices"] = json!(h.hl_choices());
            v["prior"] = json!({"weight": c.prior,
                "what": "inside the model: each logit is the network's output minus weight * the scripted cost of that robot on that box (goal_weight, keep_bonus, blocked_penalty and large_penalty below), read from the high level's observation; none costs none_margin more than the robot's costliest box (a box it cannot choose costs 0)",
                "none_margin": crate::hierarchy::Prior::NONE_MARGIN,
                "goal_weight": c.goal_weight,
                "keep_bonus": c.keep_bonus,
                "blocked_penalty": c.blocked_penalty,
                "large_penalty": c.large_penalty});
            v["inputs"] = json!({OBS: "raw observations", ASSIGNMENT: "the plan's assignment before this decision (all -1 at an episode start or for a new plan)"});
            v["outputs"] = json!({LOG_PROBS: "[batch, agents, boxes + 1]: log-probability of each box, then of none", HL_OBS: "the high level's observation"});
            v["decision"] = if c.joint() {
                json!({
                    "rule": "scores = log_probs; the assignment of robots to slots (two per large box of the subset, one per present small box, and one idle slot per robot) that minimises the summed cost, every subset of the first 10 present large boxes tried as for the scripted level",
                    "cost": "slot on box b: -score(i, b) if score(i, b) > masked_score, else forbidden_cost; idle slot: -score(i, none); weights -trunc(cost * 1000) as int64 (float32 product)",
                    "plan_total": "as for the scripted level, with forbidden_cost in place of 100 per subset box with fewer than two robots",
                    "masked_score": MASKED_SCORE,
                    "forbidden_cost": 1.0e5,
                    "after": "a robot put on a box whose score is <= masked_score gets none; then robots on none join the nearest large box some robot is on, or when none is the nearest present box (idle = any) or present large box (idle = large), among the boxes whose score for them is > masked_score",
                })
            } else {
                json!({
                    "rule": "each robot takes its most likely choice (argmax of log_probs, the first on ties); with pair_large, each present large box that exactly one robot chose (in box order) also gets the nearest robot not on a large box, robots on none first",
                })
            };
        }
        HierarchyKind::None => {}
    }
    v
}
