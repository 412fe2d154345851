//! Routes around the shelves: where to push a box next on its way to its goal, and how far
//! it has to go.
//!
//! A box's centre must keep `clearance` from every obstacle (shelves, and for the scripted
//! heuristic the other boxes, all axis-aligned rectangles) and from the walls. The shortest
//! such path bends only at the corners of the obstacles grown by the clearance, so [`route`]
//! searches the visibility graph of those corners (Dijkstra, from the `pathfinding` crate):
//! exact where a grid is not, and a few microseconds per query with three shelves, so the
//! simulator's rewards and the box-assignment layer can call it every step. A route's `next`
//! point is the box's sub-goal: the goal itself when nothing is in the way (so on an open floor
//! the sub-goal is the goal), else the first corner of the detour.

use pathfinding::prelude::dijkstra;

use crate::world::Shelf;

type V2 = [f32; 2];

/// Where a box goes next and how far its goal is along the way.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Route {
    /// The sub-goal: the first point of the path (the goal when the line to it is clear).
    pub next: V2,
    /// Length of the path to the goal (m); the straight distance when no path exists.
    pub length: f32,
}

fn dist(a: V2, b: V2) -> f32 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The route of a box at `from` (centre) to `goal` in an arena of half extents `half`, its
/// centre kept `clearance` from every obstacle and wall. A box pressed closer to an obstacle
/// than the clearance may still slide away from it: legs that start at `from` (or end at
/// `goal`) are tested against the smaller margin that the point itself leaves. With no path
/// (obstacles wall to wall) the route is the straight line.
pub fn route(obstacles: &[Shelf], half: V2, from: V2, goal: V2, clearance: f32) -> Route {
    let straight = Route {
        next: goal,
        length: dist(from, goal),
    };
    if obstacles.is_empty() {
        return straight;
    }
    // Legs are tested a little inside the clearance, so that a leg along a grown side (two
    // corners of one obstacle) does not count as crossing it.
    let margin = 0.9 * clearance;
    let end_margin: Vec<(f32, f32)> = obstacles
        .iter()
        .map(|o| {
            (
                margin.min(0.9 * o.distance(from)),
                margin.min(0.9 * o.distance(goal)),
            )
        })
        .collect();
    // Nodes: 0 the box, 1 the goal, then the corners of every grown obstacle that lie inside
    // the arena's free part and outside every other obstacle.
    let mut nodes: Vec<V2> = vec![from, goal];
    let grow = clearance * 1.02;
    for o in obstacles {
        for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            let p = [
                o.centre[0] + sx * (o.half[0] + grow),
                o.centre[1] + sy * (o.half[1] + grow),
            ];
            if p[0].abs() <= half[0] - clearance
                && p[1].abs() <= half[1] - clearance
                && obstacles.iter().all(|q| q.distance(p) > margin)
            {
                nodes.push(p);
            }
        }
    }
    let visible = |a: usize, b: usize| -> bool {
        obstacles.iter().zip(&end_margin).all(|(o, &(mf, mg))| {
            let mut m = margin;
            if a == 0 || b == 0 {
                m = m.min(mf);
            }
            if a == 1 || b == 1 {
                m = m.min(mg);
            }
            !o.crosses(nodes[a], nodes[b], m)
        })
    };
    if visible(0, 1) {
        return straight;
    }
    // Costs in tenths of a millimetre (the search wants integers); the length is summed in
    // metres from the path found.
    let path = dijkstra(
        &0usize,
        |&u| {
            (0..nodes.len())
                .filter(|&v| v != u && v != 0 && visible(u, v))
                .map(|v| (v, (dist(nodes[u], nodes[v]) * 1.0e4) as u32))
                .collect::<Vec<_>>()
        },
        |&u| u == 1,
    );
    let Some((path, _)) = path else {
        return straight;
    };
    let length = path
        .windows(2)
        .map(|w| dist(nodes[w[0]], nodes[w[1]]))
        .sum();
    // The first point of the path that is not where the box already is (a box sitting on a
    // corner goes on to the next one).
    let next = path
        .iter()
        .skip(1)
        .map(|&k| nodes[k])
        .find(|&p| dist(p, from) > 1.0e-3)
        .unwrap_or(goal);
    Route { next, length }
}

/// The sub-goal of [`route`].
pub fn waypoint(obstacles: &[Shelf], half: V2, from: V2, goal: V2, clearance: f32) -> V2 {
    route(obstacles, half, from, goal, clearance).next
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

    /// The route's length, by hand: around one shelf the shortest path runs from the box to a
    /// corner of the grown shelf, along its short side to the next corner, then to the goal;
    /// the sub-goal is the first corner. With the line clear, the straight distance.
    #[test]
    fn the_route_is_the_shortest_path_over_the_grown_corners() {
        let half = [3.5, 3.5];
        let shelf = Shelf {
            centre: [0.0, 0.0],
            half: [0.15, 1.0],
        };
        let (from, goal, c): (V2, V2, f32) = ([-1.5, 0.0], [1.5, 0.0], 0.4);
        let g = 1.02 * c;
        let corner = [-(0.15 + g), 1.0 + g];
        let leg = (corner[0] - from[0]).hypot(corner[1] - from[1]);
        let expected = 2.0 * leg + 2.0 * (0.15 + g);
        let r = route(&[shelf], half, from, goal, c);
        assert!(
            (r.length - expected).abs() < 1e-4,
            "{r:?} against {expected}"
        );
        // Either way round is as short; the sub-goal is that side's first corner.
        assert!((r.next[0] - corner[0]).abs() < 1e-6, "{r:?}");
        assert!((r.next[1].abs() - corner[1]).abs() < 1e-6, "{r:?}");
        let clear = route(&[shelf], half, [-1.5, 2.5], [1.5, 2.0], c);
        assert_eq!(clear.next, [1.5, 2.0]);
        assert!((clear.length - 3.0f32.hypot(0.5)).abs() < 1e-6);
        // A box pressed against the shelf (closer than the clearance) still gets a route.
        let pressed = route(&[shelf], half, [-0.3, 0.5], goal, c);
        assert!(pressed.length > 1.8 && pressed.length < 4.0, "{pressed:?}");
        assert!(pressed.next[1] > 1.0, "{pressed:?}");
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
