//! Scripted baselines (`random`, `zero` and `heuristic`) and [`rollout`], which runs one for
//! E episodes and summarises them (`boxpush sim rollout`).
//!
//! The heuristic is the physics' acceptance test and the bar learned policies must clear: each
//! robot is assigned a box (two robots for a large box, sticky until the box is delivered), goes
//! around to the side of the box occluded from the goal, and pushes along the box-to-goal line,
//! correcting sideways drift. It reads the true world state (it is a baseline, not a POMDP agent).

use std::str::FromStr;
use std::sync::Arc;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::Drive;
use crate::error::{Result, SimError};
use crate::scenario::{NUM_COMPONENTS, Scenario};
use crate::vec_env::{Summary, VecEnv, VecEnvConfig, summarize};
use crate::world::World;

/// A policy that reads the envs and writes `[B, N, action_dim]` actions.
pub trait ScriptedPolicy {
    /// Fills `actions` for the current state of every env.
    fn act(&mut self, env: &VecEnv, actions: &mut [f32]);
}

/// The scripted baselines by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Baseline {
    /// Uniform actions in the bounds.
    Random,
    /// All zeros (robots stand still).
    Zero,
    /// Go behind the box and push; pair up on large boxes.
    Heuristic,
    /// The heuristic pushing each box toward its next sub-goal around the shelves (the
    /// shortest route around them, `plan::route`) instead of straight at its goal.
    HeuristicWaypoints,
}

impl FromStr for Baseline {
    type Err = SimError;
    fn from_str(s: &str) -> std::result::Result<Self, SimError> {
        match s {
            "random" => Ok(Self::Random),
            "zero" => Ok(Self::Zero),
            "heuristic" => Ok(Self::Heuristic),
            "heuristic-waypoints" => Ok(Self::HeuristicWaypoints),
            _ => Err(SimError::UnknownPolicy {
                name: s.to_string(),
                valid: "random, zero, heuristic, heuristic-waypoints".into(),
            }),
        }
    }
}

impl Baseline {
    /// Builds the policy; `seed` drives the random policy.
    pub fn build(self, seed: u64) -> Box<dyn ScriptedPolicy> {
        match self {
            Self::Random => Box::new(RandomPolicy {
                rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5eed),
            }),
            Self::Zero => Box::new(ZeroPolicy),
            Self::Heuristic => Box::new(Heuristic::default()),
            Self::HeuristicWaypoints => Box::new(Heuristic {
                waypoints: true,
                ..Heuristic::default()
            }),
        }
    }
}

/// Uniform random actions.
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl ScriptedPolicy for RandomPolicy {
    fn act(&mut self, env: &VecEnv, actions: &mut [f32]) {
        let spec = env.spec();
        let per = spec.agents * spec.action_dim;
        for (k, a) in actions.iter_mut().enumerate() {
            let j = k % per;
            *a = self
                .rng
                .random_range(spec.action_low[j]..=spec.action_high[j]);
        }
    }
}

/// Zero actions.
pub struct ZeroPolicy;

impl ScriptedPolicy for ZeroPolicy {
    fn act(&mut self, _env: &VecEnv, actions: &mut [f32]) {
        actions.fill(0.0);
    }
}

/// Per-env memory of the heuristic.
#[derive(Clone, Default)]
struct Plan {
    /// Box assigned to each robot, and the robot's slot on that box (0 or 1).
    assign: Vec<Option<(usize, usize)>>,
    /// Face of each box being pushed (0..4, in the box frame), kept with hysteresis.
    face: Vec<Option<usize>>,
    /// Where each box is pushed toward (its goal, or its next sub-goal), and the box position
    /// and step it was planned at.
    sub_goal: Vec<(V2, V2, u32)>,
    /// Per robot, with waypoints: where it heads next on its way to a target around the
    /// shelves, and the target, its position and the step it was planned at.
    route: Vec<(V2, V2, V2, u32)>,
    last_t: u32,
}

/// Go-behind-and-push controller with sticky pair assignment.
#[derive(Default)]
pub struct Heuristic {
    plans: Vec<Plan>,
    /// Push toward sub-goals around the shelves, not straight at the goal.
    waypoints: bool,
}

type V2 = [f32; 2];

fn sub(a: V2, b: V2) -> V2 {
    [a[0] - b[0], a[1] - b[1]]
}
fn add(a: V2, b: V2) -> V2 {
    [a[0] + b[0], a[1] + b[1]]
}
fn scale(a: V2, s: f32) -> V2 {
    [a[0] * s, a[1] * s]
}
fn dot(a: V2, b: V2) -> f32 {
    a[0] * b[0] + a[1] * b[1]
}
fn len(a: V2) -> f32 {
    dot(a, a).sqrt()
}
fn unit(a: V2) -> V2 {
    let l = len(a);
    if l > 1e-6 {
        scale(a, 1.0 / l)
    } else {
        [0.0, 0.0]
    }
}

/// Outward normal of face `k` of a box rotated by `angle`, as the direction a robot behind that
/// face pushes in.
fn face_normal(angle: f32, k: usize) -> V2 {
    let a = angle + k as f32 * std::f32::consts::FRAC_PI_2;
    [a.cos(), a.sin()]
}

impl Heuristic {
    /// Re-plans robot-to-box assignment: keeps existing assignments to undelivered boxes, then
    /// gives free robots to boxes in order (large boxes first, each needing two robots), nearest
    /// robot first.
    fn plan(plan: &mut Plan, w: &World, waypoints: bool) {
        let n = w.robots.len();
        if plan.assign.len() != n || w.t < plan.last_t || w.t == 0 {
            plan.assign = vec![None; n];
            plan.face = vec![None; w.boxes.len()];
            plan.sub_goal = vec![([0.0; 2], [f32::INFINITY; 2], 0); w.boxes.len()];
            plan.route = vec![([0.0; 2], [f32::INFINITY; 2], [f32::INFINITY; 2], 0); n];
        }
        for (b, sg) in plan.sub_goal.iter_mut().enumerate() {
            let (bx, at) = (&w.boxes[b], w.box_states[b].pos);
            if !waypoints || w.shelves.is_empty() {
                sg.0 = bx.goal;
                continue;
            }
            // Re-plan when the box has moved on, reached its sub-goal, or every 20 steps. The
            // other boxes still in the world are in the way too (as squares that hold any
            // rotation).
            if len(sub(at, sg.1)) > 0.2 || len(sub(at, sg.0)) < 0.3 || w.t >= sg.2 + 20 {
                let clearance = crate::scenarios::boxpush::box_clearance(bx.size);
                let mut obstacles = Vec::new();
                w.obstacles_around(b, &mut obstacles);
                *sg = (
                    crate::plan::waypoint(&obstacles, w.half, at, bx.goal, clearance),
                    at,
                    w.t,
                );
            }
        }
        // A square box slides well only along a face normal, so robots push along the face
        // normal closest to the goal direction (Manhattan-style) and switch faces only when
        // another normal is clearly better: this avoids pushing on corners.
        for (b, face) in plan.face.iter_mut().enumerate() {
            let d = unit(sub(plan.sub_goal[b].0, w.box_states[b].pos));
            let score = |k: usize| dot(face_normal(w.box_states[b].angle, k), d);
            let best = (0..4)
                .max_by(|&i, &j| score(i).total_cmp(&score(j)))
                .unwrap_or(0);
            *face = match *face {
                Some(cur) if score(cur) + 0.35 >= score(best) => Some(cur),
                _ => Some(best),
            };
        }
        plan.last_t = w.t;
        for a in plan.assign.iter_mut() {
            if matches!(*a, Some((b, _)) if w.boxes[b].delivered) {
                *a = None;
            }
        }
        let mut order: Vec<usize> = (0..w.boxes.len())
            .filter(|&b| !w.boxes[b].delivered)
            .collect();
        order.sort_by_key(|&b| (!w.boxes[b].large, b));
        for b in order {
            let need = if w.boxes[b].large { 2 } else { 1 };
            let have: Vec<usize> = (0..n)
                .filter(|&i| matches!(plan.assign[i], Some((bb, _)) if bb == b))
                .collect();
            if have.len() >= need {
                continue;
            }
            let mut free: Vec<usize> = (0..n).filter(|&i| plan.assign[i].is_none()).collect();
            if have.len() + free.len() < need {
                continue;
            }
            let bp = w.box_states[b].pos;
            free.sort_by(|&i, &j| {
                len(sub(w.robot_states[i].pos, bp)).total_cmp(&len(sub(w.robot_states[j].pos, bp)))
            });
            let mut used_slots: Vec<usize> = have
                .iter()
                .filter_map(|&i| plan.assign[i].map(|(_, s)| s))
                .collect();
            for &i in free.iter().take(need - have.len()) {
                let slot = (0..2).find(|s| !used_slots.contains(s)).unwrap_or(0);
                used_slots.push(slot);
                plan.assign[i] = Some((b, slot));
            }
        }
    }

    /// World-frame command (a force direction scaled to ≤ 1) for robot `i`.
    fn command(plan: &mut Plan, w: &World, i: usize, waypoints: bool) -> V2 {
        let me = w.robot_states[i];
        let r = w.robots[i].params.radius;
        let vmax = w.robots[i].params.max_speed;
        let Some((b, slot)) = plan.assign[i] else {
            // Idle robots hold still (damping stops them).
            return scale(me.vel, -1.0);
        };
        let bx = &w.boxes[b];
        let bp = w.box_states[b].pos;
        let d = face_normal(w.box_states[b].angle, plan.face[b].unwrap_or(0));
        let perp = [-d[1], d[0]];
        let half = bx.size / 2.0;
        // The pair splits the face by where they are now (left one takes the left half), so
        // they never have to cross each other.
        let partner = (0..w.robots.len())
            .find(|&j| j != i && matches!(plan.assign[j], Some((bb, _)) if bb == b));
        let off = match partner {
            Some(j) if bx.large => {
                let mine = dot(sub(me.pos, bp), perp);
                let theirs = dot(sub(w.robot_states[j].pos, bp), perp);
                let left = mine < theirs || (mine == theirs && slot == 0);
                if left { -0.25 } else { 0.25 }
            }
            _ => 0.0,
        } * bx.size;
        let behind = add(sub(bp, scale(d, half + r + 0.02)), scale(perp, off));
        let rel = sub(me.pos, bp);
        let along = dot(rel, d);
        let side = dot(rel, perp);
        let route = &mut plan.route;
        let mut go_to = |target: V2, speed: f32| -> V2 {
            // Around the shelves: head for the route's next corner (re-planned when the target
            // or the robot has moved on, or every 10 steps).
            let target = if waypoints && !w.shelves.is_empty() {
                let rt = &mut route[i];
                if len(sub(target, rt.1)) > 0.2
                    || len(sub(me.pos, rt.2)) > 0.3
                    || len(sub(me.pos, rt.0)) < 0.1
                    || w.t >= rt.3 + 10
                {
                    let wp = crate::plan::waypoint(&w.shelves, w.half, me.pos, target, r + 0.05);
                    *rt = (wp, target, me.pos, w.t);
                }
                // A clear line at planning time: follow the target itself as it moves.
                if rt.0 == rt.1 { target } else { rt.0 }
            } else {
                target
            };
            let want = sub(target, me.pos);
            let dist = len(want);
            let v_des = scale(unit(want), (2.0 * dist).min(speed));
            let f = scale(sub(v_des, me.vel), 3.0);
            if len(f) > 1.0 { unit(f) } else { f }
        };
        if along > -(half + 0.5 * r) {
            // Not behind the box: go around it on the near side.
            let s = if side >= 0.0 { 1.0 } else { -1.0 };
            let waypoint = add(
                bp,
                add(
                    scale(perp, s * (half * std::f32::consts::SQRT_2 + r + 0.12)),
                    scale(d, -(half + r + 0.1)),
                ),
            );
            return go_to(waypoint, vmax);
        }
        let err = sub(me.pos, behind);
        let lateral = dot(err, perp);
        if len(err) > 0.12 + 0.2 * half {
            return go_to(behind, vmax);
        }
        // Pushing: full force along the line, steering back onto it.
        unit(sub(d, scale(perp, 4.0 * lateral)))
    }
}

impl ScriptedPolicy for Heuristic {
    fn act(&mut self, env: &VecEnv, actions: &mut [f32]) {
        let spec = env.spec();
        let (n, ad) = (spec.agents, spec.action_dim);
        self.plans.resize(env.num_envs(), Plan::default());
        for (e, plan) in self.plans.iter_mut().enumerate() {
            let w = env.world(e);
            Self::plan(plan, w, self.waypoints);
            for i in 0..n {
                let f = Self::command(plan, w, i, self.waypoints);
                let out = &mut actions[(e * n + i) * ad..(e * n + i + 1) * ad];
                match w.robots[i].params.drive {
                    Drive::Holonomic => {
                        out[0] = f[0];
                        out[1] = f[1];
                    }
                    Drive::DiffDrive => {
                        let me = w.robot_states[i];
                        let want = f[1].atan2(f[0]);
                        let mut err = want - me.angle;
                        while err > std::f32::consts::PI {
                            err -= 2.0 * std::f32::consts::PI;
                        }
                        while err < -std::f32::consts::PI {
                            err += 2.0 * std::f32::consts::PI;
                        }
                        let c = err.cos();
                        out[0] = if c > 0.0 { len(f) * c * c } else { 0.0 };
                        out[1] = (3.0 * err - 0.6 * me.angvel).clamp(-1.0, 1.0);
                    }
                }
            }
        }
    }
}

/// Summary printed by `boxpush sim rollout --json`.
#[derive(Clone, Debug, Serialize)]
pub struct RolloutReport {
    /// Scenario name.
    pub scenario: String,
    /// Episodes summarised.
    pub episodes: usize,
    /// Mean undiscounted team return.
    pub mean_return: f32,
    /// Fraction of episodes that delivered every box.
    pub success_rate: f32,
    /// Mean fraction of boxes delivered.
    pub boxes_delivered_frac: f32,
    /// Mean fraction of large boxes delivered.
    pub large_delivered_frac: f32,
    /// Mean fraction of small boxes delivered.
    pub small_delivered_frac: f32,
    /// Mean episode length.
    pub mean_episode_steps: f32,
    /// Mean return per reward component (see `REWARD_COMPONENTS`).
    pub mean_components: [f32; NUM_COMPONENTS],
    /// The episodes that did not deliver every box (see [`crate::vec_env::Unfinished`]).
    pub unfinished: crate::vec_env::Unfinished,
    /// When each episode's first, second, ... delivery came.
    pub delivery_times: crate::vec_env::DeliveryTimes,
    /// Fingerprint of every env's whole trajectory (hex).
    pub state_hash: String,
    /// Env steps taken.
    pub env_steps: u64,
    /// Env steps per second of wall time (policy included).
    pub env_steps_per_s: f64,
}

/// Runs `policy` until `episodes` episodes have finished; the first `episodes` to finish are
/// summarised (deterministic: envs finish in a fixed order for fixed seeds).
pub fn rollout(
    scenario: Arc<dyn Scenario>,
    policy: &mut dyn ScriptedPolicy,
    episodes: usize,
    cfg: VecEnvConfig,
) -> Result<RolloutReport> {
    let name = scenario.spec().scenario.clone();
    let mut env = VecEnv::new(scenario, cfg)?;
    let spec = env.spec().clone();
    let mut actions = vec![0.0; env.num_envs() * spec.agents * spec.action_dim];
    let mut done = Vec::new();
    let mut steps = 0u64;
    let start = Instant::now();
    while done.len() < episodes {
        policy.act(&env, &mut actions);
        env.step(&actions)?;
        steps += env.was_active.iter().filter(|a| **a).count() as u64;
        done.extend(env.drain_episodes());
    }
    let secs = start.elapsed().as_secs_f64();
    done.truncate(episodes);
    let Summary {
        mean_return,
        success_rate,
        boxes_delivered_frac,
        large_delivered_frac,
        small_delivered_frac,
        mean_episode_steps,
        components: mean_components,
        unfinished,
        delivery_times,
    } = summarize(&done);
    Ok(RolloutReport {
        scenario: name,
        episodes,
        mean_return,
        success_rate,
        boxes_delivered_frac,
        large_delivered_frac,
        small_delivered_frac,
        mean_episode_steps,
        mean_components,
        unfinished,
        delivery_times,
        state_hash: format!("{:016x}", env.state_hash()),
        env_steps: steps,
        env_steps_per_s: steps as f64 / secs.max(1e-9),
    })
}
