//! Sub-goals around the shelves: where to push a box next on its way to the goal.
//!
//! A box's centre must keep `clearance` from every shelf and wall. [`waypoint`] plans on a
//! grid of [`CELL`]-metre cells over the arena (A*, 8-connected, Euclidean costs, from the
//! `pathfinding` crate) and returns the farthest point of the path that the box can reach in a
//! straight line from where it is: the goal itself when nothing is in the way (so on an open
//! floor the sub-goal is the goal), else a corner of the detour.

use pathfinding::prelude::astar;

use crate::world::Shelf;

/// Grid cell side (m).
pub const CELL: f32 = 0.1;

type V2 = [f32; 2];

fn blocked(shelves: &[Shelf], a: V2, b: V2, margin: f32) -> bool {
    shelves.iter().any(|s| s.crosses(a, b, margin))
}

/// The next sub-goal for a box at `from` (centre) with goal `goal`, in an arena of half
/// extents `half`, keeping the box centre `clearance` from shelves and walls. `goal` when the
/// straight line is clear or no path exists.
pub fn waypoint(shelves: &[Shelf], half: V2, from: V2, goal: V2, clearance: f32) -> V2 {
    // A box touching a shelf's grown outline is still free to slide along it: test lines a
    // little inside the clearance, so the box's own position does not count as blocked.
    let margin = 0.9 * clearance;
    if shelves.is_empty() || !blocked(shelves, from, goal, margin) {
        return goal;
    }
    let nx = (2.0 * half[0] / CELL).floor() as i32;
    let ny = (2.0 * half[1] / CELL).floor() as i32;
    let centre = |c: (i32, i32)| -> V2 {
        [
            -half[0] + (c.0 as f32 + 0.5) * CELL,
            -half[1] + (c.1 as f32 + 0.5) * CELL,
        ]
    };
    let free = |c: (i32, i32)| -> bool {
        if c.0 < 0 || c.1 < 0 || c.0 >= nx || c.1 >= ny {
            return false;
        }
        let p = centre(c);
        p[0].abs() <= half[0] - clearance
            && p[1].abs() <= half[1] - clearance
            && shelves.iter().all(|s| s.distance(p) > clearance)
    };
    let cell_of = |p: V2| -> (i32, i32) {
        (
            (((p[0] + half[0]) / CELL).floor() as i32).clamp(0, nx - 1),
            (((p[1] + half[1]) / CELL).floor() as i32).clamp(0, ny - 1),
        )
    };
    // The nearest free cell to a point (the box may sit closer to a shelf than the clearance).
    let nearest_free = |p: V2| -> Option<(i32, i32)> {
        let c = cell_of(p);
        (0..=8).find_map(|r: i32| {
            let mut best: Option<((i32, i32), f32)> = None;
            for dx in -r..=r {
                for dy in -r..=r {
                    if dx.abs().max(dy.abs()) != r {
                        continue;
                    }
                    let q = (c.0 + dx, c.1 + dy);
                    if free(q) {
                        let d = {
                            let m = centre(q);
                            (m[0] - p[0]).hypot(m[1] - p[1])
                        };
                        if best.is_none_or(|(_, bd)| d < bd) {
                            best = Some((q, d));
                        }
                    }
                }
            }
            best.map(|(q, _)| q)
        })
    };
    let (Some(start), Some(end)) = (nearest_free(from), nearest_free(goal)) else {
        return goal;
    };
    // Costs in millimetres: straight 100, diagonal 141.
    let path = astar(
        &start,
        |&(x, y)| {
            let mut next = Vec::with_capacity(8);
            for (dx, dy) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let q = (x + dx, y + dy);
                // A diagonal step must not cut a blocked corner.
                if free(q) && (dx == 0 || dy == 0 || (free((x + dx, y)) && free((x, y + dy)))) {
                    next.push((q, if dx == 0 || dy == 0 { 100u32 } else { 141 }));
                }
            }
            next
        },
        |&(x, y)| {
            let (dx, dy) = ((x - end.0).abs(), (y - end.1).abs());
            (100 * dx.max(dy) + 41 * dx.min(dy)) as u32
        },
        |&c| c == end,
    );
    let Some((cells, _)) = path else {
        return goal;
    };
    // The farthest point along the path (the goal counts as its end) seen in a straight line.
    let mut points: Vec<V2> = cells.iter().map(|&c| centre(c)).collect();
    points.push(goal);
    points
        .iter()
        .rev()
        .find(|p| !blocked(shelves, from, **p, margin))
        .copied()
        .unwrap_or_else(|| points[points.len().min(2) - 1])
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A wall-like shelf between box and goal: the sub-goal is beside its end, on the box's
    /// line of sight, and on the far side the goal itself.
    #[test]
    fn the_sub_goal_goes_around_a_shelf_and_is_the_goal_when_clear() {
        let half = [3.5, 3.5];
        let shelf = Shelf {
            centre: [0.0, 0.0],
            half: [0.15, 1.0],
        };
        let (from, goal) = ([-1.5, 0.0], [1.5, 0.0]);
        let w = waypoint(&[shelf], half, from, goal, 0.4);
        // Past the shelf's end, clear of it, not beyond it in x yet, and reachable.
        assert!(w[1].abs() > 1.0, "{w:?}");
        assert!(shelf.distance(w) > 0.4, "{w:?}");
        assert!(w[0] > -1.5 && w[0] < 0.6, "{w:?}");
        assert!(!shelf.crosses(from, w, 0.36));
        // Hop by hop, every leg clear of the shelf and moving on, the goal within a few hops.
        let mut at = w;
        let mut hops = 1;
        while at != goal {
            let next = waypoint(&[shelf], half, at, goal, 0.4);
            assert!(!shelf.crosses(at, next, 0.36), "{at:?} → {next:?}");
            assert!(next[0] > at[0], "{at:?} → {next:?}: no progress");
            at = next;
            hops += 1;
            assert!(hops <= 6, "{hops} hops");
        }
        // No shelf in the way, or none at all: the goal.
        assert_eq!(
            waypoint(&[shelf], half, [-1.5, 2.5], [1.5, 2.5], 0.4),
            [1.5, 2.5]
        );
        assert_eq!(waypoint(&[], half, from, goal, 0.4), goal);
    }

    /// Shelves that close the arena off (wall to wall): no path, so the goal is returned.
    #[test]
    fn no_path_gives_the_goal() {
        let half = [2.0, 2.0];
        let shelf = Shelf {
            centre: [0.0, 0.0],
            half: [0.15, 2.0],
        };
        assert_eq!(
            waypoint(&[shelf], half, [-1.0, 0.0], [1.0, 0.0], 0.3),
            [1.0, 0.0]
        );
    }
}
