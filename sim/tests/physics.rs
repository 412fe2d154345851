//! Physics acceptance tests: the large/small box distinction must come out of floor friction
//! against force limits, and nothing may leave the arena.
#![allow(clippy::unwrap_used)]

use boxpush_sim::scenarios;
use boxpush_sim::world::{Layout, Shard};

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
        shelves: vec![],
        robots,
        boxes: vec![(bx, 0.0)],
        goals: vec![[1.5, 0.0]],
    };
    let (mut s, mut w) = Shard::single(&cfg, &layout);
    let start = w.box_states[0].pos;
    let actions: Vec<f32> = (0..agents).flat_map(|_| [1.0, 0.0]).collect();
    for _ in 0..steps {
        s.step_one(&mut w, &actions);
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
        shelves: vec![],
        robots: vec![([-1.0 - size / 2.0 - cfg.robot.radius - 0.005, 0.0], 0.0)],
        boxes: vec![([-1.0, 0.0], 0.0)],
        goals: vec![[1.5, 0.0]],
    };
    let (mut s, mut w) = Shard::single(&cfg, &layout);
    for _ in 0..100 {
        s.step_one(&mut w, &[1.0, 0.0]);
    }
    assert!(w.box_states[0].pos[0] > -0.6);
}

#[test]
fn nothing_tunnels_through_walls() {
    let cfg = scenarios::preset("warehouse").unwrap();
    let (hw, hh) = (cfg.arena.width / 2.0, cfg.arena.height / 2.0);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
    let layout = Layout::sample(&cfg, &mut rng).unwrap();
    let (mut s, mut w) = Shard::single(&cfg, &layout);
    // Every robot drives flat out into a corner and then into each wall in turn.
    for phase in 0..4 {
        let dir = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]][phase];
        let actions: Vec<f32> = (0..cfg.agents).flat_map(|_| dir).collect();
        for _ in 0..150 {
            s.step_one(&mut w, &actions);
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
        shelves: vec![],
        robots: vec![([x, -size / 4.0], 0.0), ([x, size / 4.0], 0.0)],
        boxes: vec![([-1.0, 0.0], 0.0)],
        goals: vec![[1.5, 0.0]],
    };
    let (mut s, mut w) = Shard::single(&cfg, &layout);
    for _ in 0..5 {
        s.step_one(&mut w, &[1.0, 0.0, 1.0, 0.0]);
    }
    assert_eq!(w.contacts(0), 2);
    assert_eq!(w.touching[0], 0b11);
}

#[test]
fn robots_driven_head_on_never_pass_through_each_other_or_a_box() {
    // The physics runs without CCD (config validation bounds a robot's travel per substep), so
    // the fastest closing speeds every preset allows must still end in contact, not overlap.
    for name in scenarios::REGISTRY.iter().map(|e| e.name) {
        let mut cfg = scenarios::preset(name).unwrap();
        cfg.agents = 2;
        cfg.robot_variants.truncate(2);
        let r = cfg.robot_params(0).radius.max(cfg.robot_params(1).radius);
        let size = cfg.small_box.size.min(cfg.large_box.size);
        // Robots 1.2 m apart on the x axis, a box between them off to the side (y = 0.6).
        let layout = Layout {
            shelves: vec![],
            robots: vec![([-0.6, 0.0], 0.0), ([0.6, 0.0], std::f32::consts::PI)],
            boxes: vec![([0.0, 0.6], 0.0); cfg.boxes()],
            goals: vec![[1.0, 1.0]; cfg.boxes()],
        };
        let mut cfg1 = cfg.clone();
        cfg1.small_boxes = 0;
        cfg1.large_boxes = 0;
        let empty = Layout {
            boxes: vec![],
            goals: vec![],
            ..layout.clone()
        };
        let (mut s, mut w) = Shard::single(&cfg1, &empty);
        for _ in 0..40 {
            s.step_one(&mut w, &[1.0, 0.0, 1.0, 0.0]);
            let (a, b) = (w.robot_states[0].pos, w.robot_states[1].pos);
            assert!(
                a[0] < b[0],
                "{name}: robots passed through each other: {a:?} {b:?}"
            );
        }
        // A robot driven flat out at a box from 1 m away stops at its face.
        let one = Layout {
            shelves: vec![],
            robots: vec![([-1.0, 0.0], 0.0)],
            boxes: vec![([0.0, 0.0], 0.0)],
            goals: vec![[0.0, 1.0]],
        };
        let mut cfg2 = cfg.clone();
        cfg2.agents = 1;
        cfg2.small_boxes = usize::from(cfg.small_box.size <= cfg.large_box.size);
        cfg2.large_boxes = 1 - cfg2.small_boxes;
        let (mut s, mut w) = Shard::single(&cfg2, &one);
        for _ in 0..40 {
            s.step_one(&mut w, &[1.0, 0.0]);
            let (a, bx) = (w.robot_states[0].pos, w.box_states[0].pos);
            assert!(
                a[0] < bx[0] - size / 2.0 + r * 0.5,
                "{name}: robot {a:?} went into the box at {bx:?}"
            );
        }
    }
}
