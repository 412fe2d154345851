//! The box-pushing task of "Hierarchical and Heterogeneous MARL for Coordinated Multi-Robot
//! Box-Pushing" (the box-pushing study), used by every registered scenario.
//!
//! # Observation (per robot; relative vectors are world-frame, in metres)
//! | block | floats | meaning |
//! |---|---|---|
//! | `self.pos` | 2 | own position / arena half-size (absolute: walls matter) |
//! | `self.vel` | 2 | own velocity (m/s) |
//! | `self.heading` | 2 | cos, sin of heading (holonomic robots: 1, 0) |
//! | `self.caps` | 4 | diff-drive flag, max_force / 10, max_speed, sensing_radius / 5 |
//! | `self.time` | 1 | fraction of the episode left, 1 − t / max_steps |
//! | `box[k]` × boxes | 14 | rel pos (2), velocity (2), goal rel. to box (2), goal rel. to robot (2), cos 4θ, sin 4θ (2), large, touching me, delivered, visible |
//! | `robot[k]` × (agents − 1) | 5 | rel pos (2), rel velocity (2), visible |
//! | `shelf[k]` × shelves | 7 | nearest point rel. to me (2), centre rel. to me (2), half extents (2), visible |
//!
//! Tokens are in a fixed entity order (box k is always token k; other robots in index order,
//! skipping the observer), so a token never changes identity as robots move. A box is visible
//! when it is within the sensing radius and still in the world; an invisible token is all
//! zeros except `delivered` (deliveries are broadcast). `4θ` because a square looks the same
//! every quarter turn. [`crate::scenario::ObsStructure`] describes this layout to policies.
//!
//! # Action (per robot, in [-1, 1]²)
//! holonomic: world-frame force (fx, fy) × max_force, norm capped at 1; differential drive:
//! (forward force × max_force, torque × max_torque).
//!
//! # Global state
//! per robot: pos (2), vel (2), cos/sin heading (2); per box: pos (2), vel (2), goal (2),
//! cos/sin 4θ (2), large flag, delivered flag, robots touching / agents; then elapsed-time
//! fraction (1); then per shelf: centre (2, / arena half-size), half extents (2).
//!
//! Shelves (`ShelfConfig`, `warehouse-clutter`) are static: a shelf is visible when its
//! nearest point is within the sensing radius.
//!
//! # Reward (team, the box-pushing study's)
//! `R = w_dist·R_dist + β·R_coop + γ·R_goal + α·R_explore + w_approach·R_approach − time`, where R_dist is the decrease
//! of Σ_b‖y_b − g_b‖ (on a floor with shelves, of each box's route length around them), R_coop counts large boxes touched by ≥ 2 robots, R_goal counts boxes
//! delivered this step (paid once), and R_explore is an **occlusion-based contact heuristic**
//! (after Chen et al. 2015): each robot touching an undelivered box scores
//! `max(0, cos∠(box − robot, goal − box))`, i.e. 1 when it pushes from the side occluded from the
//! goal and 0 when it pushes from the side or the front. Summed over robots, it rewards distinct
//! robots spreading over the useful face of boxes, without rewarding pushing the wrong way.
//! R_approach (not in the study) is potential-based shaping on each robot's distance to its
//! target box (or, without a box assignment, its nearest undelivered box): it only adds
//! Φ(s′) − Φ(s)-style progress, so it cannot change which policy is optimal (Ng et al. 1999),
//! but it gives a robot that has not yet touched a box a signal other than the time cost.
//! With a box assignment (hierarchy), R_explore counts only the robot's target box.
//!
//! # Per-robot reward (what each robot learns from; see [`crate::config::Credit`])
//! `team`: the team reward. `own`: the shared terms (dist, coop, goal, time) plus the robot's
//! own explore and approach terms. `target`: the dist, coop and goal terms of the robot's
//! target box, its own explore and approach terms, and the time cost.
//!
//! Each robot's share of the task reward (what a learned high level may pay its choices
//! with): the dist, coop and goal terms of its target box and the time cost, without shaping,
//! whatever the credit; a robot with no target box pays the time cost only.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::{ApproachTo, Credit, Drive, ScenarioConfig};
use crate::error::{Result, SimError};
use crate::plan::Route;
use crate::scenario::{
    EntityBlock, EnvSpec, Info, ObsStructure, RewardBreakdown, Scenario, Segment,
};
use crate::world::{Layout, World};

/// Floats in the own block.
pub const OWN: usize = 11;
/// Floats per box token.
pub const PER_BOX: usize = 14;
/// Floats per robot token.
pub const PER_ROBOT: usize = 5;
/// Floats per box in the global state.
pub const STATE_PER_BOX: usize = 11;
/// Floats per robot in the global state.
pub const STATE_PER_ROBOT: usize = 6;
/// Floats per shelf token.
pub const PER_SHELF: usize = 7;
/// Floats per shelf in the global state.
pub const STATE_PER_SHELF: usize = 4;
/// Names of a shelf token's features.
pub const SHELF_FEATURES: [&str; PER_SHELF] = [
    "near_x", "near_y", "rel_x", "rel_y", "half_x", "half_y", "visible",
];

/// Names of a box token's features.
pub const BOX_FEATURES: [&str; PER_BOX] = [
    "rel_x",
    "rel_y",
    "vel_x",
    "vel_y",
    "goal_box_x",
    "goal_box_y",
    "goal_me_x",
    "goal_me_y",
    "cos4",
    "sin4",
    "large",
    "touching_me",
    "delivered",
    "visible",
];
/// Names of a robot token's features.
pub const ROBOT_FEATURES: [&str; PER_ROBOT] =
    ["rel_x", "rel_y", "rel_vel_x", "rel_vel_y", "visible"];

/// The box-pushing scenario on a given config.
pub struct BoxPush {
    cfg: ScenarioConfig,
    spec: EnvSpec,
    /// A start state found when the scenario was built: the fallback that makes resets
    /// infallible (see [`Layout::sample`]).
    fallback: Layout,
}

impl BoxPush {
    /// Validates `cfg`, checks that start states can be drawn, and derives the spec.
    pub fn new(name: &str, cfg: ScenarioConfig) -> Result<Self> {
        cfg.validate()?;
        let fallback =
            Layout::sample(&cfg, &mut ChaCha8Rng::seed_from_u64(0)).ok_or_else(|| {
                SimError::Unplaceable {
                    boxes: cfg.boxes(),
                    agents: cfg.agents,
                    min_goal_distance: cfg.min_goal_distance,
                    width: cfg.arena.width,
                    height: cfg.arena.height,
                }
            })?;
        let n = cfg.agents;
        let m = cfg.boxes();
        let mut obs_layout = Vec::new();
        let mut off = 0;
        let mut seg = |layout: &mut Vec<Segment>, name: String, len: usize| {
            layout.push(Segment {
                name,
                offset: off,
                len,
            });
            off += len;
        };
        seg(&mut obs_layout, "self.pos".into(), 2);
        seg(&mut obs_layout, "self.vel".into(), 2);
        seg(&mut obs_layout, "self.heading".into(), 2);
        seg(&mut obs_layout, "self.caps".into(), 4);
        seg(&mut obs_layout, "self.time".into(), 1);
        for k in 0..m {
            seg(&mut obs_layout, format!("box[{k}]"), PER_BOX);
        }
        for k in 0..n - 1 {
            seg(&mut obs_layout, format!("robot[{k}]"), PER_ROBOT);
        }
        let shelves = cfg.shelves.count;
        for k in 0..shelves {
            seg(&mut obs_layout, format!("shelf[{k}]"), PER_SHELF);
        }
        let obs_dim = off;
        let mut entities = vec![EntityBlock {
            kind: "box".into(),
            offset: OWN,
            count: m,
            width: PER_BOX,
            mask: 13,
            flags: vec![10, 11, 12, 13],
            features: BOX_FEATURES.iter().map(|f| f.to_string()).collect(),
        }];
        if n > 1 {
            entities.push(EntityBlock {
                kind: "robot".into(),
                offset: OWN + m * PER_BOX,
                count: n - 1,
                width: PER_ROBOT,
                mask: 4,
                flags: vec![4],
                features: ROBOT_FEATURES.iter().map(|f| f.to_string()).collect(),
            });
        }
        if shelves > 0 {
            entities.push(EntityBlock {
                kind: "shelf".into(),
                offset: OWN + m * PER_BOX + (n - 1) * PER_ROBOT,
                count: shelves,
                width: PER_SHELF,
                mask: 6,
                flags: vec![6],
                features: SHELF_FEATURES.iter().map(|f| f.to_string()).collect(),
            });
        }
        let mut state_layout = Vec::new();
        off = 0;
        let mut seg = |layout: &mut Vec<Segment>, name: String, len: usize| {
            layout.push(Segment {
                name,
                offset: off,
                len,
            });
            off += len;
        };
        for i in 0..n {
            seg(&mut state_layout, format!("robot[{i}]"), STATE_PER_ROBOT);
        }
        for b in 0..m {
            seg(&mut state_layout, format!("box[{b}]"), STATE_PER_BOX);
        }
        seg(&mut state_layout, "time".into(), 1);
        for k in 0..shelves {
            seg(&mut state_layout, format!("shelf[{k}]"), STATE_PER_SHELF);
        }
        let state_dim = off;
        let spec = EnvSpec {
            scenario: name.to_string(),
            agents: n,
            boxes: m,
            obs_dim,
            state_dim,
            action_dim: 2,
            action_low: vec![-1.0; 2 * n],
            action_high: vec![1.0; 2 * n],
            drives: (0..n).map(|i| cfg.robot_params(i).drive).collect(),
            max_steps: cfg.max_steps,
            obs_layout,
            state_layout,
            obs_structure: ObsStructure {
                own: OWN,
                own_flags: vec![6],
                entities,
                tail: 0,
                tail_flags: vec![],
            },
            arena_half: [cfg.arena.width / 2.0, cfg.arena.height / 2.0],
            box_sizes: (0..m).map(|b| crate::world::box_size(&cfg, b)).collect(),
        };
        Ok(Self {
            cfg,
            spec,
            fallback,
        })
    }
}

fn sub(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn norm(a: [f32; 2]) -> f32 {
    (a[0] * a[0] + a[1] * a[1]).sqrt()
}

/// Distance from robot `i` to the surface region of box `b`.
fn gap(w: &World, i: usize, b: usize) -> f32 {
    let p = w.robot_states[i].pos;
    (norm(sub(w.box_states[b].pos, p)) - w.boxes[b].size / 2.0 - w.robots[i].params.radius).max(0.0)
}

/// Distance from robot `i` to its push point behind box `b`: the spot from which pushing
/// moves the box straight at its goal. On a large box shared by several robots (same focus),
/// the `slot`-th of `of` robots (in robot order) takes a point shifted sideways along the
/// face, so a pair stands side by side instead of on top of each other.
fn push_gap(
    w: &World,
    routes: &[Route],
    (i, b): (usize, usize),
    (slot, of): (usize, usize),
    around: bool,
) -> f32 {
    let bs = w.box_states[b].pos;
    let to_goal = sub(routes[b].next, bs);
    let len = norm(to_goal);
    let u = if len > 1e-6 {
        [to_goal[0] / len, to_goal[1] / len]
    } else {
        [1.0, 0.0]
    };
    let perp = [-u[1], u[0]];
    let size = w.boxes[b].size;
    let side = if w.boxes[b].large && of >= 2 {
        (slot as f32 / (of - 1) as f32 - 0.5) * 0.5 * size
    } else {
        0.0
    };
    let back = size / 2.0 + w.robots[i].params.radius + 0.02;
    let p = [
        bs[0] - back * u[0] + side * perp[0],
        bs[1] - back * u[1] + side * perp[1],
    ];
    let me = w.robot_states[i].pos;
    if !around {
        return norm(sub(me, p));
    }
    // In the box's frame the box is an axis-aligned square; distances do not change.
    let (sn, cs) = w.box_states[b].angle.sin_cos();
    let local = |q: [f32; 2]| {
        let d = sub(q, bs);
        [cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1]]
    };
    let square = crate::world::Shelf {
        centre: [0.0, 0.0],
        half: [size / 2.0, size / 2.0],
    };
    let far = 2.0 * w.half[0].max(w.half[1]) + size;
    crate::plan::route(
        &[square],
        [far, far],
        local(me),
        local(p),
        w.robots[i].params.radius,
    )
    .length
}

/// Every robot's approach distance (to its focus box, per `approach_to`) and focus box.
fn approach_gaps(w: &World, routes: &[Route], to: ApproachTo, out: &mut [(f32, Option<usize>)]) {
    let n = w.robots.len().min(out.len());
    for (i, o) in out.iter_mut().enumerate().take(n) {
        *o = (0.0, focus(w, i));
    }
    for i in 0..n {
        let Some(b) = out[i].1 else { continue };
        out[i].0 = match to {
            ApproachTo::Box => gap(w, i, b),
            ApproachTo::PushPoint | ApproachTo::PushPointAround => {
                let sharing = (0..n).filter(|&j| out[j].1 == Some(b));
                let of = sharing.clone().count();
                let slot = sharing.take_while(|&j| j < i).count();
                let around = to == ApproachTo::PushPointAround;
                push_gap(w, routes, (i, b), (slot, of), around)
            }
        };
    }
}

/// The box robot `i`'s approach shaping refers to: its target if it has an undelivered one,
/// else its nearest undelivered box (None once every box is delivered).
fn focus(w: &World, i: usize) -> Option<usize> {
    if let Some(b) = w.targets.get(i).copied().flatten()
        && b < w.boxes.len()
        && !w.boxes[b].delivered
    {
        return Some(b);
    }
    (0..w.boxes.len())
        .filter(|&b| !w.boxes[b].delivered)
        .min_by(|&a, &b| gap(w, i, a).total_cmp(&gap(w, i, b)))
}

/// `max(0, cos∠(box − robot, goal − box))` for robot `i` touching box `b` (0 if not touching).
fn occlusion(w: &World, routes: &[Route], i: usize, b: usize) -> f32 {
    let bx = &w.boxes[b];
    if bx.delivered || w.touching[b] & (1 << i) == 0 {
        return 0.0;
    }
    let push = sub(w.box_states[b].pos, w.robot_states[i].pos);
    let to_goal = sub(routes[b].next, w.box_states[b].pos);
    let denom = norm(push) * norm(to_goal);
    if denom > 1e-6 {
        ((push[0] * to_goal[0] + push[1] * to_goal[1]) / denom).max(0.0)
    } else {
        0.0
    }
}

/// Boxes whose routes a step computes (the scenario's limit on boxes is lower).
const MAX_ROUTED: usize = 64;
const NO_ROUTE: Route = Route {
    next: [0.0; 2],
    length: 0.0,
};

impl BoxPush {
    /// Every box's route to its goal: around the shelves ([`crate::plan::route`], the box's
    /// centre kept half its side plus 0.1 m from shelves and walls) when the floor has them and
    /// `shelves.route` is on, else the straight line; a box on route 1 (`World::routes`) goes
    /// around the other boxes too (as squares that hold any rotation). R_dist is the decrease
    /// of its length, and the push point and occlusion credit face its sub-goal.
    fn routes(&self, w: &World, out: &mut [Route]) {
        let mut around: Vec<crate::world::Shelf> = Vec::new();
        for (b, o) in out.iter_mut().enumerate().take(w.boxes.len()) {
            let (pos, goal) = (w.box_states[b].pos, w.boxes[b].goal);
            *o = if self.cfg.shelves.route && !w.shelves.is_empty() && !w.boxes[b].delivered {
                let obstacles = if w.routes.get(b).is_some_and(|&r| r == 1) {
                    w.obstacles_around(b, &mut around);
                    &around[..]
                } else {
                    &w.shelves[..]
                };
                crate::plan::route(obstacles, w.half, pos, goal, box_clearance(w.boxes[b].size))
            } else {
                Route {
                    next: goal,
                    length: norm(sub(pos, goal)),
                }
            };
        }
    }
}

/// How far a box's centre keeps from shelves and walls on its route: half its side (its
/// half-diagonal less a rotation's worth of slack) plus 0.1 m.
pub fn box_clearance(size: f32) -> f32 {
    size / 2.0 + 0.1
}

impl Scenario for BoxPush {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn config(&self) -> &ScenarioConfig {
        &self.cfg
    }

    fn sample_layout(&self, rng: &mut ChaCha8Rng) -> Layout {
        Layout::sample(&self.cfg, rng).unwrap_or_else(|| self.fallback.mirrored(rng))
    }

    fn observe(&self, w: &World, agent: usize, out: &mut [f32]) {
        out.fill(0.0);
        let me = w.robot_states[agent];
        let p = &w.robots[agent].params;
        out[0] = me.pos[0] / w.half[0];
        out[1] = me.pos[1] / w.half[1];
        out[2] = me.vel[0];
        out[3] = me.vel[1];
        let (c, s) = match p.drive {
            Drive::Holonomic => (1.0, 0.0),
            Drive::DiffDrive => (me.angle.cos(), me.angle.sin()),
        };
        out[4] = c;
        out[5] = s;
        out[6] = if p.drive == Drive::DiffDrive {
            1.0
        } else {
            0.0
        };
        out[7] = p.max_force / 10.0;
        out[8] = p.max_speed;
        out[9] = p.sensing_radius / 5.0;
        out[10] = 1.0 - w.t as f32 / self.cfg.max_steps as f32;
        let r2 = p.sensing_radius * p.sensing_radius;
        for (b, (bs, bx)) in w.box_states.iter().zip(&w.boxes).enumerate() {
            let o = OWN + b * PER_BOX;
            let tok = &mut out[o..o + PER_BOX];
            let rel = sub(bs.pos, me.pos);
            if bx.removed || rel[0] * rel[0] + rel[1] * rel[1] > r2 {
                tok[12] = if bx.delivered { 1.0 } else { 0.0 };
                continue;
            }
            let g = sub(bx.goal, me.pos);
            let bg = sub(bx.goal, bs.pos);
            let a4 = 4.0 * bs.angle;
            tok.copy_from_slice(&[
                rel[0],
                rel[1],
                bs.vel[0],
                bs.vel[1],
                bg[0],
                bg[1],
                g[0],
                g[1],
                a4.cos(),
                a4.sin(),
                if bx.large { 1.0 } else { 0.0 },
                if w.touching[b] & (1 << agent) != 0 {
                    1.0
                } else {
                    0.0
                },
                if bx.delivered { 1.0 } else { 0.0 },
                1.0,
            ]);
        }
        let o = OWN + w.boxes.len() * PER_BOX;
        for (slot, j) in (0..w.robots.len()).filter(|&j| j != agent).enumerate() {
            let other = w.robot_states[j];
            let rel = sub(other.pos, me.pos);
            if rel[0] * rel[0] + rel[1] * rel[1] <= r2 {
                let rv = sub(other.vel, me.vel);
                let at = o + slot * PER_ROBOT;
                out[at..at + PER_ROBOT].copy_from_slice(&[rel[0], rel[1], rv[0], rv[1], 1.0]);
            }
        }
        let o = o + (w.robots.len() - 1) * PER_ROBOT;
        for (k, sh) in w.shelves.iter().enumerate() {
            let near = sub(sh.nearest(me.pos), me.pos);
            if near[0] * near[0] + near[1] * near[1] <= r2 {
                let c = sub(sh.centre, me.pos);
                let at = o + k * PER_SHELF;
                out[at..at + PER_SHELF]
                    .copy_from_slice(&[near[0], near[1], c[0], c[1], sh.half[0], sh.half[1], 1.0]);
            }
        }
    }

    fn global_state(&self, w: &World, out: &mut [f32]) {
        let mut o = 0;
        for (s, r) in w.robot_states.iter().zip(&w.robots) {
            let (c, si) = match r.params.drive {
                Drive::Holonomic => (1.0, 0.0),
                Drive::DiffDrive => (s.angle.cos(), s.angle.sin()),
            };
            out[o..o + STATE_PER_ROBOT].copy_from_slice(&[
                s.pos[0] / w.half[0],
                s.pos[1] / w.half[1],
                s.vel[0],
                s.vel[1],
                c,
                si,
            ]);
            o += STATE_PER_ROBOT;
        }
        let n = w.robots.len() as f32;
        for (b, (s, bx)) in w.box_states.iter().zip(&w.boxes).enumerate() {
            let a4 = 4.0 * s.angle;
            out[o..o + STATE_PER_BOX].copy_from_slice(&[
                s.pos[0] / w.half[0],
                s.pos[1] / w.half[1],
                s.vel[0],
                s.vel[1],
                bx.goal[0] / w.half[0],
                bx.goal[1] / w.half[1],
                a4.cos(),
                a4.sin(),
                if bx.large { 1.0 } else { 0.0 },
                if bx.delivered { 1.0 } else { 0.0 },
                w.contacts(b) as f32 / n,
            ]);
            o += STATE_PER_BOX;
        }
        out[o] = w.t as f32 / self.cfg.max_steps as f32;
        o += 1;
        for sh in &w.shelves {
            out[o..o + STATE_PER_SHELF].copy_from_slice(&[
                sh.centre[0] / w.half[0],
                sh.centre[1] / w.half[1],
                sh.half[0],
                sh.half[1],
            ]);
            o += STATE_PER_SHELF;
        }
    }

    fn memory_len(&self) -> usize {
        // Per box: last distance to goal; per robot: last focus gap and which box it was.
        self.spec.boxes + 2 * self.spec.agents
    }

    fn init_memory(&self, w: &World, memory: &mut [f32]) {
        let (boxes, robots) = memory.split_at_mut(self.spec.boxes);
        let (gaps, which) = robots.split_at_mut(self.spec.agents);
        let mut routes = [NO_ROUTE; MAX_ROUTED];
        self.routes(w, &mut routes);
        for (b, d) in boxes.iter_mut().enumerate() {
            *d = routes[b].length;
        }
        let mut ap = [(0.0f32, None); 32];
        approach_gaps(w, &routes, self.cfg.reward.approach_to, &mut ap);
        for i in 0..self.spec.agents {
            gaps[i] = ap[i].0;
            which[i] = ap[i].1.map_or(-1.0, |b| b as f32);
        }
    }

    fn reward(
        &self,
        w: &mut World,
        memory: &mut [f32],
        per_agent: &mut [f32],
        per_agent_task: &mut [f32],
    ) -> RewardBreakdown {
        let rw = &self.cfg.reward;
        let m = self.spec.boxes;
        let (prev_dist, robots) = memory.split_at_mut(m);
        let (prev_gap, prev_focus) = robots.split_at_mut(self.spec.agents);
        // Per box: weighted dist progress, coop and goal terms of this step.
        let mut box_terms = [0.0f32; 64];
        let (mut dist, mut coop, mut goal) = (0.0, 0.0, 0.0);
        let mut delivered_now = Vec::new();
        let mut routes = [NO_ROUTE; MAX_ROUTED];
        self.routes(w, &mut routes);
        for (b, prev) in prev_dist.iter_mut().enumerate() {
            let d = routes[b].length;
            let progress = *prev - d;
            *prev = d;
            let c = if w.boxes[b].large && w.contacts(b) >= 2 {
                1.0
            } else {
                0.0
            };
            let at_goal =
                norm(sub(w.box_states[b].pos, w.boxes[b].goal)) <= self.cfg.goal_tolerance;
            let g = if !w.boxes[b].delivered && at_goal {
                w.boxes[b].delivered = true;
                delivered_now.push(b);
                1.0
            } else {
                0.0
            };
            dist += progress;
            coop += c;
            goal += g;
            if b < box_terms.len() {
                box_terms[b] = rw.dist * progress + rw.coop * c + rw.goal * g;
            }
        }
        let mut explore_total = 0.0;
        let mut approach_total = 0.0;
        let shared = rw.dist * dist + rw.coop * coop + rw.goal * goal - rw.time;
        let mut ap = [(0.0f32, None); 32];
        approach_gaps(w, &routes, rw.approach_to, &mut ap);
        for (i, (slot, task)) in per_agent
            .iter_mut()
            .zip(per_agent_task.iter_mut())
            .enumerate()
        {
            let (now, f) = ap[i];
            // Potential-based: progress toward the same box as last step; when the focus box
            // changes (a delivery, a new assignment) the potential is re-based, with no reward
            // for the jump.
            let same = f.map_or(-1.0, |b| b as f32) == prev_focus[i];
            let approach = if same && f.is_some() {
                prev_gap[i] - now
            } else {
                0.0
            };
            prev_gap[i] = now;
            prev_focus[i] = f.map_or(-1.0, |b| b as f32);
            approach_total += approach;
            let target = w.targets.get(i).copied().flatten().filter(|&b| b < m);
            let explore = match target {
                Some(b) => occlusion(w, &routes, i, b),
                None => (0..m)
                    .map(|b| occlusion(w, &routes, i, b))
                    .fold(0.0, f32::max),
            };
            explore_total += explore;
            let own_shaping = rw.explore * explore + rw.approach * approach;
            // The robot's share of the task: its box's terms whatever the low level's credit; a
            // robot sent to no box moves none, and pays the time cost only.
            *task = match target {
                Some(b) if b < box_terms.len() => box_terms[b] - rw.time,
                _ => -rw.time,
            };
            *slot = match (rw.credit, target) {
                (Credit::Team, _) => 0.0, // filled below, once the team total is known
                (Credit::Target, Some(b)) if b < box_terms.len() => {
                    box_terms[b] + own_shaping - rw.time
                }
                _ => shared + own_shaping,
            };
        }
        let components = [
            rw.dist * dist,
            rw.coop * coop,
            rw.goal * goal,
            rw.explore * explore_total,
            rw.approach * approach_total,
            -rw.time,
        ];
        let team = components.iter().sum();
        if rw.credit == Credit::Team {
            per_agent.fill(team);
        }
        if self.cfg.remove_delivered {
            for b in delivered_now {
                w.remove_box(b);
            }
        }
        RewardBreakdown { team, components }
    }

    fn terminated(&self, w: &World) -> bool {
        w.boxes.iter().all(|b| b.delivered)
    }

    fn info(&self, w: &World) -> Info {
        let pinned = |walls: usize| {
            (0..w.boxes.len())
                .filter(|&b| !w.boxes[b].delivered && w.walls_pinning(b) >= walls)
                .count()
        };
        Info {
            delivered: w.boxes.iter().filter(|b| b.delivered).count(),
            boxes: w.boxes.len(),
            delivered_large: w.boxes.iter().filter(|b| b.delivered && b.large).count(),
            large: w.boxes.iter().filter(|b| b.large).count(),
            coop_contacts: (0..w.boxes.len())
                .filter(|&b| w.boxes[b].large && w.contacts(b) >= 2)
                .count(),
            total_distance: w
                .boxes
                .iter()
                .zip(&w.box_states)
                .map(|(b, s)| norm(sub(s.pos, b.goal)))
                .sum(),
            left_on_wall: pinned(1),
            left_in_corner: pinned(2),
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::world::Shard;

    /// By hand: a robot on the goal side of its box, straight in line. The push point lies
    /// behind the box, `back = h + r + 0.02` from its centre (h half the box's side, r the
    /// robot's radius); straight, the robot is `x0 + back` from it. Around the box (its square
    /// grown by 1.02 r, g = h + 1.02 r) the way runs to a near corner, along a side and down
    /// to the point: hypot(x0 − g, g) + 2 g + hypot(g − back, g).
    #[test]
    fn the_push_point_around_the_box_is_the_way_round() {
        let mut cfg = crate::scenarios::preset("warehouse").unwrap();
        cfg.agents = 1;
        cfg.small_boxes = 1;
        cfg.large_boxes = 0;
        let x0 = 0.6;
        let layout = Layout {
            robots: vec![([x0, 0.0], 0.0)],
            boxes: vec![([0.0, 0.0], 0.0)],
            goals: vec![[2.0, 0.0]],
            shelves: vec![],
        };
        let (_, mut w) = Shard::single(&cfg, &layout);
        let (h, r) = (w.boxes[0].size / 2.0, w.robots[0].params.radius);
        let back = h + r + 0.02;
        let g = h + 1.02 * r;
        let routes = [Route {
            next: [2.0, 0.0],
            length: 2.0,
        }];
        let mut out = [(0.0f32, None); 1];
        approach_gaps(&w, &routes, ApproachTo::PushPoint, &mut out);
        assert!((out[0].0 - (x0 + back)).abs() < 1e-4, "{out:?}");
        approach_gaps(&w, &routes, ApproachTo::PushPointAround, &mut out);
        let expected = (x0 - g).hypot(g) + 2.0 * g + (g - back).hypot(g);
        assert!(
            (out[0].0 - expected).abs() < 1e-3,
            "{out:?} against {expected}"
        );
        // From behind the box nothing is in the way: the straight distance.
        w.robot_states[0].pos = [-x0, 0.0];
        approach_gaps(&w, &routes, ApproachTo::PushPointAround, &mut out);
        assert!((out[0].0 - (x0 - back)).abs() < 1e-4, "{out:?}");
    }

    /// By hand: box 0 moves 0.5 m toward its goal and box 1 0.3 m. Robot 0, sent to box 0,
    /// gets box 0's progress and the time cost as its share of the task; robot 1, sent to no
    /// box, the time cost only; the team's dist term holds both boxes' progress.
    #[test]
    fn each_robot_is_paid_its_own_box_of_the_task() {
        let mut cfg = crate::scenarios::preset("warehouse").unwrap();
        cfg.agents = 2;
        cfg.small_boxes = 2;
        cfg.large_boxes = 0;
        let layout = Layout {
            robots: vec![([-2.0, -2.0], 0.0), ([2.0, -2.0], 0.0)],
            boxes: vec![([0.0, 0.0], 0.0), ([0.0, 1.5], 0.0)],
            goals: vec![[2.0, 0.0], [-2.0, 1.5]],
            shelves: vec![],
        };
        let sc = BoxPush::new("warehouse", cfg.clone()).unwrap();
        let (_, mut w) = Shard::single(&cfg, &layout);
        w.targets = vec![Some(0), None];
        let mut mem = vec![0.0; sc.memory_len()];
        sc.init_memory(&w, &mut mem);
        w.box_states[0].pos = [0.5, 0.0];
        w.box_states[1].pos = [-0.3, 1.5];
        let (mut per_agent, mut task) = ([0.0f32; 2], [0.0f32; 2]);
        let r = sc.reward(&mut w, &mut mem, &mut per_agent, &mut task);
        let rw = &cfg.reward;
        assert!((r.components[0] - rw.dist * 0.8).abs() < 1e-4, "{r:?}");
        assert!(
            (task[0] - (rw.dist * 0.5 - rw.time)).abs() < 1e-4,
            "{task:?}"
        );
        assert!((task[1] + rw.time).abs() < 1e-6, "{task:?}");
    }

    /// By hand, on the warehouse's 6 m floor (walls at ±3 m), small boxes (side 0.4 m) and
    /// robots of radius 0.15 m (no robot fits a gap under 0.3 m): a box in the middle, one
    /// 0.1 m off a wall, one 0.05 m off two walls, and one 0.35 m off a wall, square (free)
    /// and turned 45° (its outline then reaches 0.2·√2 = 0.283 m from its centre: 0.267 m off).
    #[test]
    fn a_box_is_pinned_by_the_walls_no_robot_fits_behind() {
        let mut cfg = crate::scenarios::preset("warehouse").unwrap();
        cfg.agents = 1;
        cfg.small_boxes = 5;
        cfg.large_boxes = 0;
        let layout = Layout {
            robots: vec![([-1.0, -1.0], 0.0)],
            boxes: vec![
                ([0.0, 0.0], 0.0),
                ([2.7, 0.0], 0.0),
                ([-2.75, 2.75], 0.0),
                ([0.0, -2.45], 0.0),
                ([1.0, -2.45], std::f32::consts::FRAC_PI_4),
            ],
            goals: vec![[1.0, 1.0], [1.5, 1.5], [-1.0, 1.0], [-1.5, 1.5], [0.5, 0.5]],
            shelves: vec![],
        };
        let (_, w) = Shard::single(&cfg, &layout);
        assert_eq!(w.half, [3.0, 3.0]);
        let pins: Vec<usize> = (0..5).map(|b| w.walls_pinning(b)).collect();
        assert_eq!(pins, [0, 1, 2, 0, 1]);
        let info = BoxPush::new("warehouse", cfg).unwrap().info(&w);
        assert_eq!((info.left_on_wall, info.left_in_corner), (3, 1));
    }
}
