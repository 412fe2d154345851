//! Who pushes which box: the scripted assignment (Kuhn–Munkres on costs), the learned
//! level's pairing rule and joint decision, and the slot solver both kinds share.

use super::assign::Solver;
use super::*;

impl Hierarchy {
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
    /// large, path blocked, distance to goal, other robots on it now / N, mine now; with a
    /// choice of waypoints ([`Hierarchy::routes`] > 1) seven more ([`hl_field::SUB_X`]).
    pub fn hl_dim(&self) -> usize {
        self.own + self.boxes * hl_per_box(self.routes())
    }

    /// Choices of the learned high level: every box along each candidate route (box-major,
    /// [`Hierarchy::choice_box`]), then "none" (the last).
    pub fn hl_choices(&self) -> usize {
        self.boxes * self.routes() + 1
    }

    /// Offset, within the high-level observation, of box `b`'s floats (its first, the
    /// "choosable" flag, is the mask of the box's first route).
    pub fn hl_mask_offset(&self, b: usize) -> usize {
        self.own + b * hl_per_box(self.routes())
    }

    /// Offsets, within the high-level observation, of what choice `c` (a box and a route, not
    /// "none") is scored by: its box's floats, its mask, its route's length and its route's
    /// blocked flag.
    pub fn hl_choice_offsets(&self, c: usize) -> ChoiceOffsets {
        let b = c / self.routes();
        let k = c % self.routes();
        let base = self.hl_mask_offset(b);
        let (to_goal, blocked) = hl_field::route_fields(k);
        ChoiceOffsets {
            base,
            mask: base + hl_field::route_mask(k),
            to_goal: base + to_goal,
            blocked: base + blocked,
        }
    }

    /// The learned high level's observation of every robot of one env, `[N, hl_dim]`, given the
    /// current plan (which boxes robots are on before this decision).
    pub fn hl_obs(&self, raw: &[f32], view: &TeamView, plan: &Plan, out: &mut [f32]) {
        let (od, hd) = (self.obs_dim, self.hl_dim());
        let per_box = hl_per_box(self.routes());
        let targets = plan.targets();
        let n = self.agents as f32;
        // Per box, what every robot sees alike: blocked, its routes.
        struct Shared {
            view: BoxView,
            blocked: bool,
            first: Route,
            second: Option<(Route, bool)>,
        }
        let shared: Vec<Option<Shared>> = (0..self.boxes)
            .map(|b| {
                let view_b = view.boxes[b]?;
                let second = (self.routes() > 1).then(|| {
                    let r = self.route_via(view, b, 1);
                    (r, self.blocked_toward(view, b, r.next))
                });
                Some(Shared {
                    view: view_b,
                    blocked: self.blocked(view, b),
                    first: self.route(view, b),
                    second,
                })
            })
            .collect();
        for i in 0..self.agents {
            let dst = &mut out[i * hd..(i + 1) * hd];
            dst.fill(0.0);
            dst[..self.own].copy_from_slice(&raw[i * od..i * od + self.own]);
            let me = view.robots[i];
            for (b, sh) in shared.iter().enumerate() {
                let Some(Shared {
                    view: v,
                    blocked,
                    first,
                    second,
                }) = sh
                else {
                    continue;
                };
                let (v, blocked, first) = (*v, *blocked, *first);
                let others = targets
                    .iter()
                    .enumerate()
                    .filter(|&(j, t)| j != i && *t == Some(b))
                    .count() as f32;
                let o = self.own + b * per_box;
                dst[o..o + HL_PER_BOX].copy_from_slice(&[
                    1.0,
                    v.pos[0] - me[0],
                    v.pos[1] - me[1],
                    v.goal[0] - v.pos[0],
                    v.goal[1] - v.pos[1],
                    if v.large { 1.0 } else { 0.0 },
                    if blocked { 1.0 } else { 0.0 },
                    first.length,
                    others / n,
                    if targets.get(i).copied().flatten() == Some(b) {
                        1.0
                    } else {
                        0.0
                    },
                ]);
                if let Some((alt, alt_blocked)) = *second {
                    let open = dist(alt.next, first.next) > 1e-3;
                    dst[o + HL_PER_BOX..o + per_box].copy_from_slice(&[
                        first.next[0] - v.pos[0],
                        first.next[1] - v.pos[1],
                        alt.next[0] - v.pos[0],
                        alt.next[1] - v.pos[1],
                        alt.length,
                        if alt_blocked { 1.0 } else { 0.0 },
                        if open { 1.0 } else { 0.0 },
                    ]);
                }
            }
        }
    }

    /// The route the teacher takes box `b` along, for a robot whose high-level observation is
    /// `robot_obs` (`hl_dim` floats): the open route of least scripted cost
    /// ([`Prior::cost_via`]: its length and blocked flag), so that the teacher and the prior of
    /// an untrained level agree; 0 with one route.
    pub fn teacher_route(&self, robot_obs: &[f32], b: usize) -> usize {
        if self.routes() == 1 {
            return 0;
        }
        let prior = Prior {
            weight: 1.0,
            goal_weight: self.cfg.goal_weight,
            keep_bonus: self.cfg.keep_bonus,
            blocked_penalty: self.cfg.blocked_penalty,
            large_penalty: self.cfg.large_penalty,
        };
        let f = &robot_obs[self.hl_mask_offset(b)..][..hl_per_box(self.routes())];
        (0..self.routes())
            .filter(|&k| f[hl_field::route_mask(k)] > 0.5)
            .min_by(|&a, &c| prior.cost_via(f, a).total_cmp(&prior.cost_via(f, c)))
            .unwrap_or(0)
    }

    /// Per robot, the best score of each box over its routes, and "none": `scores` `[N,
    /// hl_choices]` → `[N, boxes + 1]` (what [`Hierarchy::joint_assign`] takes), with the
    /// route that scored it `[N, boxes]`. With one route per box, the scores as they are.
    pub fn fold_routes(&self, scores: &[f32]) -> (Vec<f32>, Vec<usize>) {
        let (c, r) = (self.hl_choices(), self.routes());
        let mut folded = Vec::with_capacity(self.agents * (self.boxes + 1));
        let mut best = Vec::with_capacity(self.agents * self.boxes);
        for row in scores.chunks(c).take(self.agents) {
            for b in 0..self.boxes {
                let (k, s) = row[b * r..(b + 1) * r].iter().copied().enumerate().fold(
                    (0, f32::NEG_INFINITY),
                    |m, (k, s)| if s > m.1 { (k, s) } else { m },
                );
                folded.push(s);
                best.push(k);
            }
            folded.push(row[c - 1]);
        }
        (folded, best)
    }

    /// The route of each box under `assignment` (box per robot, −1 for none): the one chosen
    /// by the lowest-numbered robot on it, `route_of(i, b)` (0 for a box nobody is on).
    pub fn routes_of(
        &self,
        assignment: &[i32],
        route_of: impl Fn(usize, usize) -> usize,
    ) -> Vec<u8> {
        if self.routes() == 1 {
            return Vec::new();
        }
        let mut via = vec![u8::MAX; self.boxes];
        for (i, &a) in assignment.iter().enumerate() {
            if let Ok(b) = usize::try_from(a)
                && b < self.boxes
                && via[b] == u8::MAX
            {
                via[b] = route_of(i, b).min(self.routes() - 1) as u8;
            }
        }
        via.iter_mut()
            .for_each(|v| *v = if *v == u8::MAX { 0 } else { *v });
        via
    }

    /// Whether box `b`'s straight path to its goal passes through another visible box (their
    /// footprints, inflated by a robot's width, overlap along the way).
    pub fn blocked(&self, view: &TeamView, b: usize) -> bool {
        let Some(v) = view.boxes[b] else { return false };
        self.blocked_toward(view, b, v.goal)
    }

    /// Whether box `b`'s straight path to the point `g` passes through another visible box.
    pub fn blocked_toward(&self, view: &TeamView, b: usize, g: [f32; 2]) -> bool {
        let Some(v) = view.boxes[b] else { return false };
        let p = v.pos;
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
        // Per box, the parts of the cost every robot pays alike: a blocked straight path and a
        // large box (each robot on it pays the penalty in full).
        // Each box's distance to its goal: around the shelves, its route's length.
        let to_goal: Vec<f32> = (0..self.boxes)
            .map(|b| self.route(view, b).length)
            .collect();
        let box_cost: Vec<f32> = (0..self.boxes)
            .map(|b| {
                let blocked = if self.cfg.blocked_penalty != 0.0 && self.blocked(view, b) {
                    self.cfg.blocked_penalty
                } else {
                    0.0
                };
                let large = match view.boxes[b] {
                    Some(v) if v.large => self.cfg.large_penalty,
                    _ => 0.0,
                };
                blocked + large
            })
            .collect();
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
            dist(view.robots[i], v.pos) + self.cfg.goal_weight * to_goal[b] * share - keep
                + box_cost[b]
        };
        let mut assign = self.assign_slots(view, cost_of, |_| IDLE_COST, false);
        self.fill_idle(view, &mut assign, |_, _| true);
        assign
    }

    /// Robots left idle (−1) help push the nearest large box that is being worked on, or with
    /// none the nearest box of the kinds `idle` allows ([`IdleHelp`]). `allowed(i, b)` says
    /// whether robot `i` may be put on box `b`.
    pub fn fill_idle(
        &self,
        view: &TeamView,
        assign: &mut [i32],
        allowed: impl Fn(usize, usize) -> bool,
    ) {
        let is_large = |b: usize| view.boxes[b].is_some_and(|v| v.large);
        let worked: Vec<usize> = assign
            .iter()
            .filter_map(|&b| usize::try_from(b).ok())
            .filter(|&b| is_large(b))
            .collect();
        // The same pool for every idle robot: the large boxes being pushed, else the boxes in
        // view that `idle` allows.
        let pool: Vec<usize> = if worked.is_empty() {
            (0..self.boxes)
                .filter(|&b| match self.cfg.idle {
                    IdleHelp::Any => view.boxes[b].is_some(),
                    IdleHelp::Large => is_large(b),
                })
                .collect()
        } else {
            worked
        };
        for (i, slot) in assign.iter_mut().enumerate() {
            if *slot >= 0 {
                continue;
            }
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
    /// `scores` is `[N, boxes + 1]`, robot-major: a robot's log-probability of each box (its
    /// best route's, [`Hierarchy::fold_routes`]) and of none,
    /// plus Gumbel noise when sampling (perturb-and-MAP), so that with no rules at all this is
    /// each robot's own draw. A choice scored at or below [`MASKED_SCORE`] is never made.
    /// Returns the box per robot, −1 for none. As in the scripted level, a robot on none then
    /// helps ([`Hierarchy::fill_idle`]): the choice "none" means "help where help is needed".
    pub fn joint_assign(&self, view: &TeamView, scores: &[f32]) -> Vec<i32> {
        let c = self.boxes + 1;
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
        let mut solver = Solver::default();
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
            // The scripted level's idle robot costs IDLE_COST, so a broken pair at that cost
            // never beats it; a joint decision's idle score is a log-probability, which can be
            // lower, so there a broken pair costs as much as a forbidden slot. The plan with no
            // pairs never breaks one.
            let broken_cost = if idle_for_all {
                FORBIDDEN_COST
            } else {
                IDLE_COST
            };
            let total = total as f32 / 1000.0 + broken * broken_cost;
            if best.as_ref().is_none_or(|(t, _)| total < *t) {
                best = Some((total, cols.iter().map(|&c| box_of(c)).collect()));
            }
        }
        best.map_or_else(|| vec![-1; n], |(_, a)| a)
    }
}
