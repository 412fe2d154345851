//! The rapier2d world: an arena with walls, disc robots and square boxes on a frictional floor.
//!
//! The world is top-down with zero gravity, so rapier has no floor contact to compute friction
//! from. Coulomb floor friction is modelled the way Box2D's friction joint does it: every box is
//! tied to a fixed, collider-less ground body by a free joint whose velocity motors target zero
//! with a force limit of μ·m·g (and a torque limit for spin). The constraint solver then holds a
//! box still until the contact forces from robots exceed that limit, which is exactly the
//! static-friction threshold. Whether one robot can move a box is therefore decided by the physics
//! (μ·m·g against the robot's force limit), not by a rule.

use rand::Rng;
use rapier2d::math::Vector;
use rapier2d::prelude::*;

use crate::config::{Drive, RobotConfig, ScenarioConfig};

/// Collider user-data tags, so a contact pair can be traced back to a robot or a box.
const TAG_WALL: u128 = 0;
const TAG_ROBOT: u128 = 1 << 32;
const TAG_BOX: u128 = 2 << 32;
/// Wall thickness (m); thick walls plus CCD on robots keep anything from tunnelling.
const WALL: f32 = 0.5;

/// Start state of an episode: everything that randomness decides.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// Robot positions and headings (rad).
    pub robots: Vec<([f32; 2], f32)>,
    /// Box centre positions and rotations (rad); small boxes first.
    pub boxes: Vec<([f32; 2], f32)>,
    /// One goal per box.
    pub goals: Vec<[f32; 2]>,
    /// Static shelves (`ShelfConfig::count` of them).
    pub shelves: Vec<Shelf>,
}

/// An axis-aligned static shelf.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shelf {
    /// Centre (env frame).
    pub centre: [f32; 2],
    /// Half extents along x and y.
    pub half: [f32; 2],
}

impl Shelf {
    /// A box of side `size` centred on `centre`, as the square that holds it at any rotation
    /// (half side `size / √2`): an obstacle that planning can treat as a shelf.
    pub fn square_around(centre: [f32; 2], size: f32) -> Self {
        let h = size * std::f32::consts::FRAC_1_SQRT_2;
        Self {
            centre,
            half: [h, h],
        }
    }

    /// Distance from `p` to the shelf (0 inside).
    pub fn distance(&self, p: [f32; 2]) -> f32 {
        let dx = ((p[0] - self.centre[0]).abs() - self.half[0]).max(0.0);
        let dy = ((p[1] - self.centre[1]).abs() - self.half[1]).max(0.0);
        (dx * dx + dy * dy).sqrt()
    }

    /// The point of the shelf nearest to `p`.
    pub fn nearest(&self, p: [f32; 2]) -> [f32; 2] {
        let c = self.centre;
        [
            p[0].clamp(c[0] - self.half[0], c[0] + self.half[0]),
            p[1].clamp(c[1] - self.half[1], c[1] + self.half[1]),
        ]
    }

    /// Whether the segment `a`→`b` passes within `margin` of the shelf (slab test on the
    /// shelf grown by `margin` along both axes).
    pub fn crosses(&self, a: [f32; 2], b: [f32; 2], margin: f32) -> bool {
        let (mut t0, mut t1) = (0.0f32, 1.0f32);
        for ax in 0..2 {
            let (lo, hi) = (
                self.centre[ax] - self.half[ax] - margin,
                self.centre[ax] + self.half[ax] + margin,
            );
            let d = b[ax] - a[ax];
            if d.abs() < 1e-9 {
                if a[ax] < lo || a[ax] > hi {
                    return false;
                }
                continue;
            }
            let (mut u, mut v) = ((lo - a[ax]) / d, (hi - a[ax]) / d);
            if u > v {
                std::mem::swap(&mut u, &mut v);
            }
            t0 = t0.max(u);
            t1 = t1.min(v);
            if t0 > t1 {
                return false;
            }
        }
        true
    }

    /// Gap between two shelves (0 when they overlap).
    fn gap(&self, o: &Shelf) -> f32 {
        let dx = ((self.centre[0] - o.centre[0]).abs() - self.half[0] - o.half[0]).max(0.0);
        let dy = ((self.centre[1] - o.centre[1]).abs() - self.half[1] - o.half[1]).max(0.0);
        (dx * dx + dy * dy).sqrt()
    }
}

impl Layout {
    /// Draws a non-overlapping start state by rejection sampling: each object gets a bounded
    /// number of tries, and a layout that gets stuck is thrown away and drawn again from the
    /// same stream (so the result is still a function of the seed). `None` only if
    /// [`MAX_RESTARTS`] layouts in a row got stuck, which a config that passed validation
    /// makes vanishingly unlikely; callers then fall back to [`Layout::mirrored`] of a layout
    /// found at validation time, so a valid config always yields a start state.
    pub fn sample(cfg: &ScenarioConfig, rng: &mut impl Rng) -> Option<Self> {
        (0..MAX_RESTARTS).find_map(|_| Self::try_sample(cfg, rng))
    }

    fn try_sample(cfg: &ScenarioConfig, rng: &mut impl Rng) -> Option<Self> {
        let (hw, hh) = (cfg.arena.width / 2.0, cfg.arena.height / 2.0);
        // Shelves first (none on an open floor, and then no draw is taken from the stream).
        let sc = &cfg.shelves;
        let mut shelves: Vec<Shelf> = Vec::with_capacity(sc.count);
        for _ in 0..sc.count {
            let mut found = None;
            for _ in 0..TRIES_PER_OBJECT {
                let half = if rng.random_bool(0.5) {
                    [sc.length / 2.0, sc.thickness / 2.0]
                } else {
                    [sc.thickness / 2.0, sc.length / 2.0]
                };
                let (mx, my) = (hw - half[0] - sc.aisle, hh - half[1] - sc.aisle);
                if mx <= 0.0 || my <= 0.0 {
                    continue;
                }
                let c = [rng.random_range(-mx..mx), rng.random_range(-my..my)];
                let s = Shelf { centre: c, half };
                if shelves.iter().all(|o| s.gap(o) >= sc.aisle) {
                    found = Some(s);
                    break;
                }
            }
            shelves.push(found?);
        }
        let shelves_ref = &shelves;
        // Each placed object is a (centre, clearance radius).
        let mut placed: Vec<([f32; 2], f32)> = Vec::new();
        let draw =
            |r: f32, placed: &mut Vec<([f32; 2], f32)>, rng: &mut dyn FnMut() -> [f32; 2]| {
                for _ in 0..TRIES_PER_OBJECT {
                    let p = rng();
                    if p[0].abs() > hw - r || p[1].abs() > hh - r {
                        continue;
                    }
                    if placed.iter().all(|(q, rq)| dist(p, *q) > r + rq + 0.05)
                        && shelves_ref.iter().all(|s| s.distance(p) > r + 0.05)
                    {
                        placed.push((p, r));
                        return Some(p);
                    }
                }
                None
            };
        let mut uniform = || [rng.random_range(-hw..hw), rng.random_range(-hh..hh)];
        let mut boxes = Vec::new();
        for b in 0..cfg.boxes() {
            let size = box_size(cfg, b);
            // Keep boxes off the walls by a robot diameter so they can be pushed from every side.
            let clear = size * std::f32::consts::FRAC_1_SQRT_2 + 2.0 * cfg.robot.radius;
            let p = draw(clear, &mut placed, &mut uniform)?;
            boxes.push((p, 0.0));
        }
        let mut robots = Vec::new();
        for i in 0..cfg.agents {
            let r = cfg.robot_params(i).radius;
            let p = draw(r, &mut placed, &mut uniform)?;
            robots.push((p, 0.0));
        }
        let mut goals = Vec::new();
        if cfg.goals.is_empty() {
            for (b, (start, _)) in boxes.iter().enumerate() {
                let size = box_size(cfg, b);
                let m = size * std::f32::consts::FRAC_1_SQRT_2 + 0.05;
                // `min_blocked` boxes, spread evenly over the small and the large ones, get a
                // goal with a shelf across the way.
                let n = cfg.boxes();
                let blocked = (b + 1) * sc.min_blocked / n > b * sc.min_blocked / n;
                let mut goal = None;
                for _ in 0..TRIES_PER_OBJECT {
                    let g = [
                        rng.random_range(-hw + m..hw - m),
                        rng.random_range(-hh + m..hh - m),
                    ];
                    if dist(g, *start) >= cfg.min_goal_distance
                        && goals
                            .iter()
                            .all(|q: &[f32; 2]| dist(g, *q) > 2.0 * cfg.goal_tolerance)
                        && shelves.iter().all(|s| s.distance(g) > m)
                        && (!blocked || shelves.iter().any(|s| s.crosses(*start, g, size / 2.0)))
                    {
                        goal = Some(g);
                        break;
                    }
                }
                goals.push(goal?);
            }
        } else {
            goals = cfg.goals.clone();
        }
        // Headings matter for differential-drive robots only, but are drawn for all so the RNG
        // stream does not depend on the drive mix.
        for r in robots.iter_mut() {
            r.1 = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        }
        Some(Self {
            robots,
            boxes,
            goals,
            shelves,
        })
    }

    /// This layout mirrored across the x and/or y axis (chosen by `rng`): a rectangle centred
    /// on the origin maps onto itself, so the result is as valid as the original.
    pub fn mirrored(&self, rng: &mut impl Rng) -> Self {
        let (fx, fy) = (
            if rng.random_bool(0.5) { -1.0 } else { 1.0 },
            if rng.random_bool(0.5) { -1.0 } else { 1.0 },
        );
        let flip = |p: [f32; 2]| [p[0] * fx, p[1] * fy];
        // A mirror reverses orientation; a single flip negates angles.
        let turn = |a: f32| if fx * fy < 0.0 { -a } else { a };
        Self {
            robots: self
                .robots
                .iter()
                .map(|(p, a)| (flip(*p), turn(*a)))
                .collect(),
            boxes: self
                .boxes
                .iter()
                .map(|(p, a)| (flip(*p), turn(*a)))
                .collect(),
            goals: self.goals.iter().map(|g| flip(*g)).collect(),
            shelves: self
                .shelves
                .iter()
                .map(|s| Shelf {
                    centre: flip(s.centre),
                    half: s.half,
                })
                .collect(),
        }
    }
}

/// Whole-layout restarts before [`Layout::sample`] gives up.
pub const MAX_RESTARTS: usize = 64;
/// Placement tries per object within one layout attempt.
const TRIES_PER_OBJECT: usize = 500;

/// Side length of box `b` (small boxes come first).
pub fn box_size(cfg: &ScenarioConfig, b: usize) -> f32 {
    if b < cfg.small_boxes {
        cfg.small_box.size
    } else {
        cfg.large_box.size
    }
}

/// The pose of shelf `s` with its centre at `at` (shard frame): turned a quarter when its long
/// side is along y.
fn shelf_pose(at: Vector, s: &Shelf) -> Pose {
    let angle = if s.half[1] > s.half[0] {
        std::f32::consts::FRAC_PI_2
    } else {
        0.0
    };
    Pose::new(at, angle)
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// A robot's handles and parameters.
#[derive(Clone, Debug)]
pub struct Robot {
    /// Rapier body.
    pub body: RigidBodyHandle,
    /// Its disc collider.
    pub collider: ColliderHandle,
    /// Physical parameters.
    pub params: RobotConfig,
}

/// A box's handles and task state.
#[derive(Clone, Debug)]
pub struct BoxObj {
    /// Rapier body.
    pub body: RigidBodyHandle,
    /// Its cuboid collider.
    pub collider: ColliderHandle,
    /// Large boxes need two robots.
    pub large: bool,
    /// Side length.
    pub size: f32,
    /// Goal position.
    pub goal: [f32; 2],
    /// Latched once the box has reached its goal (R_goal is paid once).
    pub delivered: bool,
    /// Taken out of the physics after delivery (`remove_delivered`).
    pub removed: bool,
}

/// Kinematic snapshot of one body, in plain arrays so observation code need not touch rapier.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BodyState {
    /// Position.
    pub pos: [f32; 2],
    /// Linear velocity.
    pub vel: [f32; 2],
    /// Heading angle (rad).
    pub angle: f32,
    /// Angular velocity.
    pub angvel: f32,
}

/// One environment's task state and its bodies' handles. The bodies themselves live in a
/// [`Shard`], a rapier world shared with other envs; every position here is in the env's own
/// frame (its arena centred on the origin), whatever the env's place in the shard.
pub struct World {
    /// Robots, in agent order.
    pub robots: Vec<Robot>,
    /// Boxes, small first.
    pub boxes: Vec<BoxObj>,
    /// Per box, a bitmask of the robots touching it after the last step (from the contact graph).
    pub touching: Vec<u32>,
    /// Cached body states, refreshed after every step.
    pub robot_states: Vec<BodyState>,
    /// Cached box states, refreshed after every step.
    pub box_states: Vec<BodyState>,
    /// Half extents of the arena.
    pub half: [f32; 2],
    /// Env steps taken since reset.
    pub t: u32,
    /// Box each robot is assigned to by a high-level layer (hierarchy), if any; shapes rewards.
    pub targets: Vec<Option<usize>>,
    /// Route each box is pushed along (a learned high level's choice of waypoint): 0 around
    /// the shelves, 1 around the shelves and the other boxes. R_dist follows it.
    pub routes: Vec<u8>,
    /// Static shelves, as placed by the current layout.
    pub shelves: Vec<Shelf>,
    /// Their fixed bodies.
    shelf_bodies: Vec<RigidBodyHandle>,
    /// Where this env's arena centre sits in its shard.
    origin: Vector,
    /// Boxes delivered and removed since the last physics step, still to be taken out of it.
    pending_removal: Vec<usize>,
}

/// Envs whose physics share one rapier world, unless a caller asks otherwise
/// ([`crate::VecEnv::with_envs_per_world`]). One rapier step costs a fixed overhead (islands,
/// broad phase, solver set-up) plus work per body; with a handful of bodies per env the overhead
/// dominates, so sharing it between many envs is what makes large batches fast.
pub const ENVS_PER_WORLD: usize = 32;
/// Arenas per row of a shard's grid.
const GRID_COLUMNS: usize = 8;

/// One rapier world holding the physics of several envs. Each env gets its own walled arena at
/// its own place on a grid, far enough from the others that no body of one env can ever touch a
/// body of another (the walls keep everything inside), so the envs are as independent as if each
/// had a world of its own: contacts, joints and solver islands never span two envs.
///
/// Start positions are rounded to a power-of-two quantum (a few µm) at which adding and
/// removing any env's origin is exact, so two envs given the same start state observe exactly
/// the same numbers wherever they sit (group reset relies on it).
pub struct Shard {
    physics: PhysicsWorld,
    substeps: u32,
    spacing: f32,
    quantum: f32,
    slots: usize,
}

impl Shard {
    /// An empty shard for up to `capacity` envs of `cfg`.
    pub fn new(cfg: &ScenarioConfig, capacity: usize) -> Self {
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::ZERO;
        physics.integration_parameters.dt = cfg.dt / cfg.substeps as f32;
        // No CCD at all (rapier's automatic CCD sweeps every body that moves more than half its
        // radius in a step against the fixed walls). Config validation bounds a robot's travel
        // per substep by its radius, and walls are 1 m thick, so nothing can tunnel; the sweeps
        // cost a fifth of a step.
        physics.integration_parameters.max_ccd_substeps = 0;
        let reach = cfg.arena.width.max(cfg.arena.height) / 2.0 + 2.0 * WALL;
        // Whole metres apart, so every origin is a multiple of the quantum below.
        let spacing = (2.0 * reach + 1.0).ceil();
        let mut s = Self {
            physics,
            substeps: cfg.substeps,
            spacing,
            quantum: 1.0,
            slots: 0,
        };
        // Largest coordinate a start state can have, over every place of the grid.
        let extent = (0..capacity.max(1))
            .map(|k| {
                let o = s.origin(k);
                o.x.abs().max(o.y.abs()) + reach
            })
            .fold(1.0_f32, f32::max);
        // f32 spacing below 2^(e+1) is 2^(e-23); one step coarser leaves a margin.
        s.quantum = 2.0_f32.powi(extent.log2().floor() as i32 - 22);
        s
    }

    /// A shard holding one env with the start state `layout`.
    pub fn single(cfg: &ScenarioConfig, layout: &Layout) -> (Self, World) {
        let mut s = Self::new(cfg, 1);
        let w = s.insert(cfg, layout);
        (s, w)
    }

    /// Physics substeps per env step.
    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    /// Arena centre of the `k`-th env of a shard: a grid of [`GRID_COLUMNS`] columns centred on
    /// the origin (for up to 64 envs), so coordinates stay small (and f32 precise).
    fn origin(&self, k: usize) -> Vector {
        let half = (GRID_COLUMNS - 1) as f32 / 2.0;
        Vector::new(
            ((k % GRID_COLUMNS) as f32 - half) * self.spacing,
            ((k / GRID_COLUMNS) as f32 - half) * self.spacing,
        )
    }

    /// `p` (env frame) in the shard's frame, for an env at `origin`: rounded to the quantum, so
    /// that subtracting the origin again gives back exactly the rounded `p`.
    fn place(&self, origin: Vector, p: [f32; 2]) -> Vector {
        let q = self.quantum;
        origin + Vector::new((p[0] / q).round() * q, (p[1] / q).round() * q)
    }

    /// Adds an env with the start state `layout` in the next free place of the grid.
    pub fn insert(&mut self, cfg: &ScenarioConfig, layout: &Layout) -> World {
        let origin = self.origin(self.slots);
        self.slots += 1;
        let robot_at: Vec<Vector> = layout
            .robots
            .iter()
            .map(|(p, _)| self.place(origin, *p))
            .collect();
        let box_at: Vec<Vector> = layout
            .boxes
            .iter()
            .map(|(p, _)| self.place(origin, *p))
            .collect();
        let shelf_at: Vec<Pose> = layout
            .shelves
            .iter()
            .map(|s| shelf_pose(self.place(origin, s.centre), s))
            .collect();
        let physics = &mut self.physics;
        let (hw, hh) = (cfg.arena.width / 2.0, cfg.arena.height / 2.0);

        // Walls: four thick fixed cuboids outside the inner rectangle.
        let walls = [
            (0.0, hh + WALL, hw + 2.0 * WALL, WALL),
            (0.0, -hh - WALL, hw + 2.0 * WALL, WALL),
            (hw + WALL, 0.0, WALL, hh + 2.0 * WALL),
            (-hw - WALL, 0.0, WALL, hh + 2.0 * WALL),
        ];
        for (x, y, ex, ey) in walls {
            let body = physics
                .insert_body(RigidBodyBuilder::fixed().translation(origin + Vector::new(x, y)));
            physics.insert_collider(
                ColliderBuilder::cuboid(ex, ey)
                    .friction(0.3)
                    .user_data(TAG_WALL),
                Some(body),
            );
        }
        // Shelves: fixed cuboids of the long side along x, turned a quarter for a vertical one
        // (so a reset to a layout of other orientations only moves them).
        let mut shelf_bodies = Vec::with_capacity(layout.shelves.len());
        for pose in shelf_at {
            let body = physics.insert_body(RigidBodyBuilder::fixed().pose(pose));
            physics.insert_collider(
                ColliderBuilder::cuboid(cfg.shelves.length / 2.0, cfg.shelves.thickness / 2.0)
                    .friction(0.3)
                    .user_data(TAG_WALL),
                Some(body),
            );
            shelf_bodies.push(body);
        }
        let ground = physics.insert_body(RigidBodyBuilder::fixed().translation(origin));

        let mut boxes = Vec::with_capacity(layout.boxes.len());
        for (b, ((at, (_, angle)), goal)) in box_at
            .iter()
            .zip(&layout.boxes)
            .zip(&layout.goals)
            .enumerate()
        {
            let large = b >= cfg.small_boxes;
            let bc = if large {
                &cfg.large_box
            } else {
                &cfg.small_box
            };
            let half = bc.size / 2.0;
            let (body, collider) = physics.insert(
                RigidBodyBuilder::dynamic()
                    .translation(*at)
                    .rotation(*angle)
                    // A trace of damping keeps a frictionless (transport) box from drifting forever.
                    .linear_damping(0.05)
                    .angular_damping(0.5)
                    // Rapier puts islands to sleep together, and islands of different envs of a
                    // shard can be grouped: a sleeping box would make one env's trajectory
                    // depend on its neighbours.
                    .can_sleep(false),
                ColliderBuilder::cuboid(half, half)
                    .mass(bc.mass)
                    .friction(0.4)
                    .user_data(TAG_BOX | b as u128),
            );
            if bc.friction > 0.0 {
                let f = bc.friction * bc.mass * cfg.gravity;
                // Friction torque of a uniformly loaded square patch ≈ μ·m·g·0.38·side.
                let t = f * 0.38 * bc.size;
                let joint = GenericJointBuilder::new(JointAxesMask::empty())
                    .motor_velocity(JointAxis::LinX, 0.0, 1.0e5)
                    .motor_max_force(JointAxis::LinX, f)
                    .motor_velocity(JointAxis::LinY, 0.0, 1.0e5)
                    .motor_max_force(JointAxis::LinY, f)
                    .motor_velocity(JointAxis::AngX, 0.0, 1.0e5)
                    .motor_max_force(JointAxis::AngX, t)
                    .build();
                physics.insert_impulse_joint(ground, body, joint);
            }
            boxes.push(BoxObj {
                body,
                collider,
                large,
                size: bc.size,
                goal: *goal,
                delivered: false,
                removed: false,
            });
        }

        let mut robots = Vec::with_capacity(layout.robots.len());
        for (i, (at, (_, heading))) in robot_at.iter().zip(&layout.robots).enumerate() {
            let rc = cfg.robot_params(i).clone();
            let mut rb = RigidBodyBuilder::dynamic()
                .translation(*at)
                .linear_damping(rc.linear_damping)
                .can_sleep(false);
            rb = match rc.drive {
                Drive::Holonomic => rb.lock_rotations(),
                Drive::DiffDrive => rb.rotation(*heading).angular_damping(4.0),
            };
            let (body, collider) = physics.insert(
                rb,
                ColliderBuilder::ball(rc.radius)
                    .mass(rc.mass)
                    .friction(0.2)
                    .user_data(TAG_ROBOT | i as u128),
            );
            robots.push(Robot {
                body,
                collider,
                params: rc,
            });
        }
        let mut w = World {
            touching: vec![0; boxes.len()],
            robot_states: vec![BodyState::default(); robots.len()],
            box_states: vec![BodyState::default(); boxes.len()],
            robots,
            boxes,
            half: [hw, hh],
            t: 0,
            targets: vec![None; layout.robots.len()],
            routes: vec![0; layout.boxes.len()],
            shelves: layout.shelves.clone(),
            shelf_bodies,
            origin,
            pending_removal: Vec::new(),
        };
        self.refresh_states(&mut w);
        w
    }

    /// Puts env `w` back to a new start state: every body is moved to `layout`, at rest, and
    /// removed boxes come back. The bodies (and their handles) are reused, so a reset allocates
    /// nothing. Contacts are read again only after the next step, as for a new world.
    pub fn relayout(&mut self, w: &mut World, layout: &Layout) {
        let o = w.origin;
        for (r, (p, heading)) in w.robots.iter().zip(&layout.robots) {
            let at = self.place(o, *p);
            if let Some(rb) = self.physics.bodies.get_mut(r.body) {
                let angle = match r.params.drive {
                    Drive::Holonomic => 0.0,
                    Drive::DiffDrive => *heading,
                };
                rb.set_position(Pose::new(at, angle), true);
                rb.set_linvel(Vector::ZERO, true);
                rb.set_angvel(0.0, true);
                rb.reset_forces(true);
                rb.reset_torques(true);
            }
        }
        for (b, ((p, angle), goal)) in w
            .boxes
            .iter_mut()
            .zip(layout.boxes.iter().zip(&layout.goals))
        {
            if b.removed
                && let Some(c) = self.physics.colliders.get_mut(b.collider)
            {
                c.set_enabled(true);
            }
            let at = self.place(o, *p);
            if let Some(rb) = self.physics.bodies.get_mut(b.body) {
                rb.set_enabled(true);
                rb.set_position(Pose::new(at, *angle), true);
                rb.set_linvel(Vector::ZERO, true);
                rb.set_angvel(0.0, true);
            }
            b.goal = *goal;
            b.delivered = false;
            b.removed = false;
        }
        for (body, s) in w.shelf_bodies.iter().zip(&layout.shelves) {
            let pose = shelf_pose(self.place(o, s.centre), s);
            if let Some(rb) = self.physics.bodies.get_mut(*body) {
                rb.set_position(pose, true);
            }
        }
        w.shelves.clone_from(&layout.shelves);
        w.touching.fill(0);
        w.t = 0;
        w.targets.fill(None);
        w.routes.fill(0);
        w.pending_removal.clear();
        self.refresh_states(w);
    }

    /// Sets the forces of env `w`'s robots for the next physics step from `actions` (2 values
    /// per robot, already clipped to [-1, 1], scaled by each robot's force and torque limits),
    /// or clears them (`None`: an env that is not stepped). Takes boxes removed since the last
    /// step out of the physics first.
    pub fn apply(&mut self, w: &mut World, actions: Option<&[f32]>) {
        for b in w.pending_removal.drain(..) {
            let (body, collider) = (w.boxes[b].body, w.boxes[b].collider);
            if let Some(c) = self.physics.colliders.get_mut(collider) {
                c.set_enabled(false);
            }
            if let Some(rb) = self.physics.bodies.get_mut(body) {
                rb.set_enabled(false);
            }
        }
        for (i, r) in w.robots.iter().enumerate() {
            let Some(rb) = self.physics.bodies.get_mut(r.body) else {
                continue;
            };
            rb.reset_forces(true);
            rb.reset_torques(true);
            let Some(actions) = actions else {
                continue;
            };
            let (a0, a1) = (actions[2 * i], actions[2 * i + 1]);
            let p = &r.params;
            match p.drive {
                Drive::Holonomic => {
                    // The action is a force in a disc of radius max_force (the box-pushing study: ‖u‖ ≤ u_max).
                    let mut f = Vector::new(a0, a1);
                    let n = f.length();
                    if n > 1.0 {
                        f /= n;
                    }
                    rb.add_force(f * p.max_force, true);
                }
                Drive::DiffDrive => {
                    let angle = rb.rotation().angle();
                    let fwd = Vector::new(angle.cos(), angle.sin());
                    let side = Vector::new(-fwd.y, fwd.x);
                    // Wheels resist sideways slip: a stiff lateral damper.
                    let v_side = rb.linvel().dot(side);
                    let lateral = side * (-v_side * p.mass * 20.0);
                    rb.add_force(fwd * (a0 * p.max_force) + lateral, true);
                    rb.add_torque(a1 * p.max_torque, true);
                }
            }
        }
    }

    /// One physics substep of every env in the shard.
    pub fn step_physics(&mut self) {
        self.physics.step();
    }

    /// Motor speed limit of env `w`'s robots, after a substep.
    pub fn limit_speed(&mut self, w: &World) {
        for r in &w.robots {
            if let Some(rb) = self.physics.bodies.get_mut(r.body) {
                let v = rb.linvel();
                let s = v.length();
                if s > r.params.max_speed {
                    rb.set_linvel(v * (r.params.max_speed / s), true);
                }
            }
        }
    }

    /// Ends env `w`'s step: counts it and re-reads its body states and contacts.
    pub fn finish_step(&mut self, w: &mut World) {
        w.t += 1;
        self.refresh_states(w);
        self.refresh_contacts(w);
    }

    /// Advances the single env `w` of this shard one control period (tests and tools; a
    /// `VecEnv` steps all of a shard's envs together).
    pub fn step_one(&mut self, w: &mut World, actions: &[f32]) {
        for _ in 0..self.substeps {
            self.apply(w, Some(actions));
            self.step_physics();
            self.limit_speed(w);
        }
        self.finish_step(w);
    }

    fn refresh_states(&self, w: &mut World) {
        let o = w.origin;
        for (s, r) in w.robot_states.iter_mut().zip(&w.robots) {
            *s = body_state(&self.physics, r.body, o);
        }
        for (s, b) in w.box_states.iter_mut().zip(&w.boxes) {
            if !b.removed {
                *s = body_state(&self.physics, b.body, o);
            }
        }
    }

    /// Re-reads the robot–box contact graph.
    fn refresh_contacts(&self, w: &mut World) {
        for (mask, b) in w.touching.iter_mut().zip(&w.boxes) {
            *mask = 0;
            if b.removed {
                continue;
            }
            for pair in self.physics.contact_pairs_with(b.collider) {
                if !pair.has_any_active_contact() {
                    continue;
                }
                let other = if pair.collider1 == b.collider {
                    pair.collider2
                } else {
                    pair.collider1
                };
                if let Some(c) = self.physics.colliders.get(other) {
                    let tag = c.user_data;
                    if tag >> 32 == TAG_ROBOT >> 32 {
                        *mask |= 1 << (tag & 0xffff_ffff) as u32;
                    }
                }
            }
        }
    }
}

impl World {
    /// The shelves, then every box still in the world but `b` as a square that holds any of
    /// its rotations (half extent side/√2): what a route around the other boxes avoids.
    pub fn obstacles_around(&self, b: usize, out: &mut Vec<Shelf>) {
        out.clone_from(&self.shelves);
        out.extend(
            self.boxes
                .iter()
                .zip(&self.box_states)
                .enumerate()
                .filter(|(o, (ob, _))| *o != b && !ob.removed && !ob.delivered)
                .map(|(_, (ob, st))| Shelf::square_around(st.pos, ob.size)),
        );
    }

    /// Takes box `b` out of the physics: from the next step on it no longer collides, moves or
    /// is touched. Its last pose stays in `box_states` (for rendering and the frozen
    /// box-to-goal distance).
    pub fn remove_box(&mut self, b: usize) {
        if !self.boxes[b].removed {
            self.pending_removal.push(b);
        }
        self.touching[b] = 0;
        self.boxes[b].removed = true;
    }

    /// Number of robots touching box `b`.
    pub fn contacts(&self, b: usize) -> u32 {
        self.touching[b].count_ones()
    }

    /// How many arena walls pin box `b`: walls closer to the box's outline (its bounding box at
    /// its current heading) than the narrowest robot's diameter, so that no robot fits between
    /// them to push the box away from the wall. Robots cannot pull, so a pinned box moves only
    /// along the wall, and one pinned by two (a corner) not at all.
    pub fn walls_pinning(&self, b: usize) -> usize {
        self.wall_gaps(b).iter().filter(|&&g| g < 1.0).count()
    }

    /// The gaps between box `b`'s outline and the nearest wall along x and along y, in units
    /// of the narrowest robot's diameter (below 1: no robot fits).
    fn wall_gaps(&self, b: usize) -> [f32; 2] {
        let gap = 2.0
            * self
                .robots
                .iter()
                .map(|r| r.params.radius)
                .fold(f32::INFINITY, f32::min);
        let s = &self.box_states[b];
        let h = self.boxes[b].size / 2.0 * (s.angle.cos().abs() + s.angle.sin().abs());
        [0, 1].map(|k| ((self.half[k] - s.pos[k].abs() - h) / gap).max(0.0))
    }

    /// Bit-exact fingerprint of the dynamic state (positions, velocities, angles), for determinism
    /// checks. [`fnv`] over the raw float bits.
    pub fn hash_into(&self, h: &mut u64) {
        for s in self.robot_states.iter().chain(&self.box_states) {
            for v in [s.pos[0], s.pos[1], s.vel[0], s.vel[1], s.angle, s.angvel] {
                fnv(h, v.to_bits() as u64);
            }
        }
        for m in &self.touching {
            fnv(h, *m as u64);
        }
    }
}

/// One round of an FNV-1a-style hash over a whole 64-bit word: xor, multiply by the FNV
/// prime, then fold the high half down (the multiply only carries bits upward). Each round is
/// a bijection of the state for a given word, so two trajectories that differ in one word
/// always hash differently. Byte-wise FNV-1a would take eight multiplies a word, and every env
/// hashes its state at every step.
pub fn fnv(h: &mut u64, word: u64) {
    *h = (*h ^ word).wrapping_mul(0x0000_0100_0000_01b3);
    *h ^= *h >> 32;
}

/// FNV-1a offset basis.
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

fn body_state(p: &PhysicsWorld, h: RigidBodyHandle, origin: Vector) -> BodyState {
    match p.bodies.get(h) {
        Some(rb) => {
            let t = rb.translation() - origin;
            let v = rb.linvel();
            BodyState {
                pos: [t.x, t.y],
                vel: [v.x, v.y],
                angle: rb.rotation().angle(),
                angvel: rb.angvel(),
            }
        }
        None => BodyState::default(),
    }
}
