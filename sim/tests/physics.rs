//! Physics acceptance tests: the large/small box distinction must come out of floor friction
//! against force limits, and nothing may leave the arena.
#![allow(clippy::unwrap_used)]

use boxpush_sim::scenarios;
use boxpush_sim::world::{Layout, World};

fn push(agents: usize, large: bool, steps: usize) -> f32 {
    let name = if large { "pair-large" } else { "push-one" };
    let mut cfg = scenarios::preset(name).unwrap();
    cfg.agents = agents;
    let (size, bx) = if large {
        (cfg.large_box.size, [-1.0, 0.0])
    } else {
        (cfg.small_box.size, [-1.0, 0.0])
    };
    let r = cfg.robot.radius;
    let x = bx[0] - size / 2.0 - r - 0.005;
    let robots = match agents {
        1 => vec![([x, 0.0], 0.0)],
        _ => vec![([x, -size / 4.0], 0.0), ([x, size / 4.0], 0.0)],
    };
    let layout = Layout {
        robots,
        boxes: vec![(bx, 0.0)],
        goals: vec![[1.5, 0.0]],
    };
    let mut w = World::new(&cfg, &layout);
    let start = w.box_states[0].pos;
    let actions: Vec<f32> = (0..agents).flat_map(|_| [1.0, 0.0]).collect();
    for _ in 0..steps {
        w.step(&actions);
    }
    let end = w.box_states[0].pos;
    ((end[0] - start[0]).powi(2) + (end[1] - start[1]).powi(2)).sqrt()
}

#[test]
fn one_robot_cannot_move_a_large_box_two_can() {
    let width = scenarios::preset("pair-large").unwrap().arena.width;
    let one = push(1, true, 100);
    let two = push(2, true, 100);
    eprintln!("large box: one robot {one} m, two robots {two} m");
    assert!(one < 0.01 * width, "one robot moved the large box {one} m");
    assert!(
        two > 0.1 * width,
        "two robots moved the large box only {two} m"
    );
    assert!(two > 10.0 * one.max(1e-4), "two={two} one={one}");
}

#[test]
fn one_robot_moves_a_small_box() {
    let d = push(1, false, 50);
    assert!(d > 0.5, "small box moved only {d} m");
}

#[test]
fn the_large_box_threshold_follows_friction_not_a_flag() {
    // With a lighter large box (μ·m·g below one robot's force limit) one robot moves it.
    let mut cfg = scenarios::preset("pair-large").unwrap();
    cfg.large_box.mass = 1.0;
    cfg.agents = 1;
    let size = cfg.large_box.size;
    let layout = Layout {
        robots: vec![([-1.0 - size / 2.0 - cfg.robot.radius - 0.005, 0.0], 0.0)],
        boxes: vec![([-1.0, 0.0], 0.0)],
        goals: vec![[1.5, 0.0]],
    };
    let mut w = World::new(&cfg, &layout);
    for _ in 0..100 {
        w.step(&[1.0, 0.0]);
    }
    assert!(w.box_states[0].pos[0] > -0.6);
}

#[test]
fn nothing_tunnels_through_walls() {
    let cfg = scenarios::preset("warehouse").unwrap();
    let (hw, hh) = (cfg.arena.width / 2.0, cfg.arena.height / 2.0);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
    let layout = Layout::sample(&cfg, &mut rng).unwrap();
    let mut w = World::new(&cfg, &layout);
    // Every robot drives flat out into a corner and then into each wall in turn.
    for phase in 0..4 {
        let dir = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]][phase];
        let actions: Vec<f32> = (0..cfg.agents).flat_map(|_| dir).collect();
        for _ in 0..150 {
            w.step(&actions);
            for s in w.robot_states.iter().chain(&w.box_states) {
                assert!(
                    s.pos[0].abs() < hw + 0.05 && s.pos[1].abs() < hh + 0.05,
                    "{s:?}"
                );
            }
        }
    }
}

#[test]
fn contact_graph_reports_pushers() {
    let cfg = scenarios::preset("pair-large").unwrap();
    let size = cfg.large_box.size;
    let x = -1.0 - size / 2.0 - cfg.robot.radius - 0.005;
    let layout = Layout {
        robots: vec![([x, -size / 4.0], 0.0), ([x, size / 4.0], 0.0)],
        boxes: vec![([-1.0, 0.0], 0.0)],
        goals: vec![[1.5, 0.0]],
    };
    let mut w = World::new(&cfg, &layout);
    for _ in 0..5 {
        w.step(&[1.0, 0.0, 1.0, 0.0]);
    }
    assert_eq!(w.contacts(0), 2);
    assert_eq!(w.touching[0], 0b11);
}
