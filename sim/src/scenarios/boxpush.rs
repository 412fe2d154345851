//! The box-pushing task of seed 001, used by every registered scenario.
//!
//! # Observation (per robot, all positions relative to the robot unless noted)
//! | block | floats | meaning |
//! |---|---|---|
//! | `self.pos` | 2 | own position / arena half-size (absolute: walls matter) |
//! | `self.vel` | 2 | own velocity (m/s) |
//! | `self.heading` | 2 | cos, sin of heading (holonomic robots: 1, 0) |
//! | `self.caps` | 4 | diff-drive flag, max_force / 10, max_speed, sensing_radius / 5 |
//! | `box[k]` × obs_boxes | 11 | nearest boxes within sensing radius: rel pos (2), velocity (2), goal rel. to robot (2), goal rel. to box (2), large flag, delivered flag, visible mask |
//! | `robot[k]` × obs_robots | 5 | nearest other robots within sensing radius: rel pos (2), rel velocity (2), visible mask |
//!
//! Invisible or missing slots are all zeros (mask 0). Boxes are sorted nearest first.
//!
//! # Action (per robot, in [-1, 1]²)
//! holonomic: world-frame force (fx, fy) × max_force, norm capped at 1; differential drive:
//! (forward force × max_force, torque × max_torque).
//!
//! # Global state
//! per robot: pos (2), vel (2), cos/sin heading (2); per box: pos (2), vel (2), goal (2),
//! large flag, delivered flag, robots touching / agents; then elapsed-time fraction (1).
//!
//! # Reward (team, seed 001)
//! `R = w_dist·R_dist + β·R_coop + γ·R_goal + α·R_explore + w_approach·R_approach − time`, where R_dist is the decrease
//! of Σ_b‖y_b − g_b‖, R_coop counts large boxes touched by ≥ 2 robots, R_goal counts boxes
//! delivered this step (paid once), and R_explore is an **occlusion-based contact heuristic**
//! (after Chen et al. 2015): each robot touching an undelivered box scores
//! `max(0, cos∠(box − robot, goal − box))`, i.e. 1 when it pushes from the side occluded from the
//! goal and 0 when it pushes from the side or the front. Summed over robots, it rewards distinct
//! robots spreading over the useful face of boxes, without rewarding pushing the wrong way.
//! R_approach (not in seed 001) is potential-based shaping on each robot's distance to its
//! nearest undelivered box: it only adds γΦ(s′) − Φ(s)-style progress, so it cannot change which
//! policy is optimal (Ng et al. 1999), but it gives a robot that has not yet touched a box a
//! signal other than the time cost.
//! Per-agent rewards share every team component except R_explore and R_approach, which are each
//! robot's own terms.

use rand_chacha::ChaCha8Rng;

use crate::config::{Drive, ScenarioConfig};
use crate::error::Result;
use crate::scenario::{EnvSpec, Info, RewardBreakdown, Scenario, Segment};
use crate::world::{Layout, World};

/// Floats per own-state block.
pub const OWN: usize = 10;
/// Floats per observed box.
pub const PER_BOX: usize = 11;
/// Floats per observed robot.
pub const PER_ROBOT: usize = 5;

/// The box-pushing scenario on a given config.
pub struct BoxPush {
    cfg: ScenarioConfig,
    spec: EnvSpec,
}

impl BoxPush {
    /// Validates `cfg` and derives the spec.
    pub fn new(name: &str, cfg: ScenarioConfig) -> Result<Self> {
        cfg.validate()?;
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
        for k in 0..cfg.obs_boxes {
            seg(&mut obs_layout, format!("box[{k}]"), PER_BOX);
        }
        for k in 0..cfg.obs_robots {
            seg(&mut obs_layout, format!("robot[{k}]"), PER_ROBOT);
        }
        let obs_dim = off;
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
            seg(&mut state_layout, format!("robot[{i}]"), 6);
        }
        for b in 0..m {
            seg(&mut state_layout, format!("box[{b}]"), 9);
        }
        seg(&mut state_layout, "time".into(), 1);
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
        };
        Ok(Self { cfg, spec })
    }
}

fn sub(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn norm(a: [f32; 2]) -> f32 {
    (a[0] * a[0] + a[1] * a[1]).sqrt()
}

/// Distance from robot `i` to the surface region of its nearest undelivered box (0 if none).
fn nearest_box(w: &World, i: usize) -> f32 {
    let p = w.robot_states[i].pos;
    w.boxes
        .iter()
        .zip(&w.box_states)
        .filter(|(b, _)| !b.delivered)
        .map(|(b, s)| (norm(sub(s.pos, p)) - b.size / 2.0 - w.robots[i].params.radius).max(0.0))
        .fold(None, |m: Option<f32>, d| Some(m.map_or(d, |m| m.min(d))))
        .unwrap_or(0.0)
}

impl Scenario for BoxPush {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn config(&self) -> &ScenarioConfig {
        &self.cfg
    }

    fn reset(&self, rng: &mut ChaCha8Rng) -> Result<World> {
        let layout = Layout::sample(&self.cfg, rng)?;
        Ok(World::new(&self.cfg, &layout))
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
        let r2 = p.sensing_radius * p.sensing_radius;

        // Nearest-k selection over at most a handful of objects: a small sort on the stack.
        let mut order: [(f32, usize); 32] = [(f32::INFINITY, 0); 32];
        let m = w.boxes.len().min(32);
        for (b, slot) in order.iter_mut().enumerate().take(m) {
            let d = sub(w.box_states[b].pos, me.pos);
            *slot = (d[0] * d[0] + d[1] * d[1], b);
        }
        order[..m].sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut o = OWN;
        for &(d2, b) in order[..m].iter().take(self.cfg.obs_boxes) {
            if d2 <= r2 {
                let bs = w.box_states[b];
                let bx = &w.boxes[b];
                let rel = sub(bs.pos, me.pos);
                let g = sub(bx.goal, me.pos);
                let bg = sub(bx.goal, bs.pos);
                out[o..o + PER_BOX].copy_from_slice(&[
                    rel[0],
                    rel[1],
                    bs.vel[0],
                    bs.vel[1],
                    g[0],
                    g[1],
                    bg[0],
                    bg[1],
                    if bx.large { 1.0 } else { 0.0 },
                    if bx.delivered { 1.0 } else { 0.0 },
                    1.0,
                ]);
            }
            o += PER_BOX;
        }
        let o = OWN + self.cfg.obs_boxes * PER_BOX;
        let n = w.robots.len().min(32);
        let mut k = 0;
        for j in 0..n {
            if j == agent {
                continue;
            }
            let d = sub(w.robot_states[j].pos, me.pos);
            order[k] = (d[0] * d[0] + d[1] * d[1], j);
            k += 1;
        }
        order[..k].sort_by(|a, b| a.0.total_cmp(&b.0));
        for (slot, &(d2, j)) in order[..k].iter().take(self.cfg.obs_robots).enumerate() {
            if d2 <= r2 {
                let other = w.robot_states[j];
                let rel = sub(other.pos, me.pos);
                let rv = sub(other.vel, me.vel);
                let at = o + slot * PER_ROBOT;
                out[at..at + PER_ROBOT].copy_from_slice(&[rel[0], rel[1], rv[0], rv[1], 1.0]);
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
            out[o..o + 6].copy_from_slice(&[
                s.pos[0] / w.half[0],
                s.pos[1] / w.half[1],
                s.vel[0],
                s.vel[1],
                c,
                si,
            ]);
            o += 6;
        }
        let n = w.robots.len() as f32;
        for (b, (s, bx)) in w.box_states.iter().zip(&w.boxes).enumerate() {
            out[o..o + 9].copy_from_slice(&[
                s.pos[0] / w.half[0],
                s.pos[1] / w.half[1],
                s.vel[0],
                s.vel[1],
                bx.goal[0] / w.half[0],
                bx.goal[1] / w.half[1],
                if bx.large { 1.0 } else { 0.0 },
                if bx.delivered { 1.0 } else { 0.0 },
                w.contacts(b) as f32 / n,
            ]);
            o += 9;
        }
        out[o] = w.t as f32 / self.cfg.max_steps as f32;
    }

    fn memory_len(&self) -> usize {
        self.spec.boxes + self.spec.agents
    }

    fn init_memory(&self, w: &World, memory: &mut [f32]) {
        let (boxes, robots) = memory.split_at_mut(self.spec.boxes);
        for (b, d) in boxes.iter_mut().enumerate() {
            *d = norm(sub(w.box_states[b].pos, w.boxes[b].goal));
        }
        for (i, d) in robots.iter_mut().enumerate() {
            *d = nearest_box(w, i);
        }
    }

    fn reward(&self, w: &mut World, memory: &mut [f32], per_agent: &mut [f32]) -> RewardBreakdown {
        let rw = &self.cfg.reward;
        let mut dist = 0.0;
        let mut coop = 0.0;
        let mut goal = 0.0;
        let (prev_dist, prev_near) = memory.split_at_mut(self.spec.boxes);
        for (b, prev) in prev_dist.iter_mut().enumerate() {
            let d = norm(sub(w.box_states[b].pos, w.boxes[b].goal));
            dist += *prev - d;
            *prev = d;
            if w.boxes[b].large && w.contacts(b) >= 2 {
                coop += 1.0;
            }
            if !w.boxes[b].delivered && d <= self.cfg.goal_tolerance {
                w.boxes[b].delivered = true;
                goal += 1.0;
            }
        }
        let mut explore_total = 0.0;
        let mut approach_total = 0.0;
        let shared = rw.dist * dist + rw.coop * coop + rw.goal * goal - rw.time;
        for (i, slot) in per_agent.iter_mut().enumerate() {
            // Deliveries this step change which box is nearest; the potential is re-based then
            // (no reward for a box disappearing from the candidate set).
            let near = nearest_box(w, i);
            let approach = if goal > 0.0 { 0.0 } else { prev_near[i] - near };
            prev_near[i] = near;
            approach_total += approach;
            let mut best = 0.0f32;
            for (b, bx) in w.boxes.iter().enumerate() {
                if bx.delivered || w.touching[b] & (1 << i) == 0 {
                    continue;
                }
                let push = sub(w.box_states[b].pos, w.robot_states[i].pos);
                let to_goal = sub(bx.goal, w.box_states[b].pos);
                let denom = norm(push) * norm(to_goal);
                if denom > 1e-6 {
                    let c = (push[0] * to_goal[0] + push[1] * to_goal[1]) / denom;
                    best = best.max(c);
                }
            }
            explore_total += best;
            *slot = shared + rw.explore * best + rw.approach * approach;
        }
        let components = [
            rw.dist * dist,
            rw.coop * coop,
            rw.goal * goal,
            rw.explore * explore_total,
            rw.approach * approach_total,
            -rw.time,
        ];
        RewardBreakdown {
            team: components.iter().sum(),
            components,
        }
    }

    fn terminated(&self, w: &World) -> bool {
        w.boxes.iter().all(|b| b.delivered)
    }

    fn info(&self, w: &World) -> Info {
        Info {
            delivered: w.boxes.iter().filter(|b| b.delivered).count(),
            boxes: w.boxes.len(),
            coop_contacts: (0..w.boxes.len())
                .filter(|&b| w.boxes[b].large && w.contacts(b) >= 2)
                .count(),
            total_distance: w
                .boxes
                .iter()
                .zip(&w.box_states)
                .map(|(b, s)| norm(sub(s.pos, b.goal)))
                .sum(),
        }
    }
}
