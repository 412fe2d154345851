//! `warehouse-clutter`: seeded shelf layouts that are always placeable, keep every object off
//! the shelves, put a shelf across some boxes' way, and stop what is pushed into them.
#![allow(clippy::unwrap_used)]

use boxpush_sim::scenarios;
use boxpush_sim::world::{Layout, Shard, Shelf};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The segment test by hand: through, beside, ending short of and along the shelf.
#[test]
fn a_segment_crosses_a_shelf_when_it_passes_within_the_margin() {
    let s = Shelf {
        centre: [0.0, 0.0],
        half: [1.0, 0.15],
    };
    assert!(s.crosses([0.0, -1.0], [0.0, 1.0], 0.0));
    assert!(s.crosses([-2.0, -1.0], [2.0, 1.0], 0.0));
    assert!(!s.crosses([1.5, -1.0], [1.5, 1.0], 0.0));
    assert!(s.crosses([1.5, -1.0], [1.5, 1.0], 0.6));
    assert!(!s.crosses([0.0, -1.0], [0.0, -0.5], 0.2));
    assert!(s.crosses([0.0, -1.0], [0.0, -0.5], 0.36));
    assert!(!s.crosses([-3.0, 0.5], [3.0, 0.5], 0.2));
    assert_eq!(s.distance([0.0, 1.15]), 1.0);
    assert_eq!(s.distance([0.5, 0.0]), 0.0);
    assert_eq!(s.nearest([3.0, 3.0]), [1.0, 0.15]);
}

#[test]
fn clutter_layouts_are_seeded_placeable_and_block_some_boxes() {
    let cfg = scenarios::preset("warehouse-clutter").unwrap();
    let sc = &cfg.shelves;
    let (hw, hh) = (cfg.arena.width / 2.0, cfg.arena.height / 2.0);
    let mut drawn = 0;
    for seed in 0..300u64 {
        let l = Layout::sample(&cfg, &mut ChaCha8Rng::seed_from_u64(seed));
        let again = Layout::sample(&cfg, &mut ChaCha8Rng::seed_from_u64(seed));
        assert_eq!(l, again, "seed {seed}: not deterministic");
        let Some(l) = l else { continue };
        drawn += 1;
        assert_eq!(l.shelves.len(), sc.count);
        for (i, s) in l.shelves.iter().enumerate() {
            // Inside the arena with an aisle to the walls.
            assert!(s.centre[0].abs() + s.half[0] + sc.aisle <= hw + 1e-4);
            assert!(s.centre[1].abs() + s.half[1] + sc.aisle <= hh + 1e-4);
            for o in &l.shelves[i + 1..] {
                let gx = (s.centre[0] - o.centre[0]).abs() - s.half[0] - o.half[0];
                let gy = (s.centre[1] - o.centre[1]).abs() - s.half[1] - o.half[1];
                assert!(gx.max(0.0).hypot(gy.max(0.0)) >= sc.aisle - 1e-4);
            }
            for (p, _) in l.robots.iter().chain(&l.boxes) {
                assert!(s.distance(*p) > 0.15, "seed {seed}: an object on a shelf");
            }
            for g in &l.goals {
                assert!(s.distance(*g) > 0.2, "seed {seed}: a goal on a shelf");
            }
        }
        let blocked = l
            .boxes
            .iter()
            .zip(&l.goals)
            .enumerate()
            .filter(|(b, ((p, _), g))| {
                let half = boxpush_sim::world::box_size(&cfg, *b) / 2.0;
                l.shelves.iter().any(|s| s.crosses(*p, **g, half))
            })
            .count();
        assert!(blocked >= sc.min_blocked, "seed {seed}: {blocked} blocked");
    }
    // The fallback (a mirrored layout) is for the rare seed; most draw their own.
    eprintln!("{drawn} of 300 seeds drew their own layout");
    assert!(drawn >= 290, "only {drawn} of 300 seeds placed a layout");
    // And the scenario builds (its fallback layout exists), with the shelves in its dims.
    let s = scenarios::make("warehouse-clutter", &[] as &[&str]).unwrap();
    let base = scenarios::make("warehouse", &[] as &[&str]).unwrap();
    assert_eq!(s.spec().obs_dim, base.spec().obs_dim + 3 * 7);
    assert_eq!(s.spec().state_dim, base.spec().state_dim + 3 * 4);
    assert!(s.spec().obs_structure.block("shelf").is_some());
}

/// A robot driven at a shelf stops at it, and a small box pushed into one stays on its side.
#[test]
fn shelves_stop_robots_and_boxes() {
    let cfg = scenarios::preset("warehouse-clutter").unwrap();
    let mut cfg1 = cfg.clone();
    cfg1.small_boxes = 1;
    cfg1.large_boxes = 0;
    cfg1.agents = 1;
    let shelf = Shelf {
        centre: [0.0, 1.0],
        half: [0.15, 1.0],
    };
    let layout = Layout {
        robots: vec![([-2.0, 1.0], 0.0)],
        boxes: vec![([-1.2, 1.0], 0.0)],
        goals: vec![[2.0, 1.0]],
        shelves: vec![
            shelf,
            Shelf {
                centre: [0.0, -2.5],
                half: [1.0, 0.15],
            },
            Shelf {
                centre: [2.5, -1.0],
                half: [0.15, 1.0],
            },
        ],
    };
    let (mut s, mut w) = Shard::single(&cfg1, &layout);
    for _ in 0..80 {
        s.step_one(&mut w, &[1.0, 0.0]);
    }
    let b = w.box_states[0].pos;
    let r = w.robot_states[0].pos;
    assert!(
        b[0] + 0.2 <= -0.15 + 0.02,
        "the box passed into the shelf: {b:?}"
    );
    assert!(r[0] < b[0], "{r:?} {b:?}");
    // It did move up to the shelf.
    assert!(b[0] > -0.5, "{b:?}");
    // A reset to a layout with the shelf turned and moved moves its body too.
    let mut turned = layout.clone();
    turned.shelves[0] = Shelf {
        centre: [0.0, 2.5],
        half: [1.0, 0.15],
    };
    s.relayout(&mut w, &turned);
    for _ in 0..80 {
        s.step_one(&mut w, &[1.0, 0.0]);
    }
    assert!(w.box_states[0].pos[0] > 0.5, "{:?}", w.box_states[0].pos);
}

/// A robot sees a shelf when the shelf's nearest point is within its sensing radius.
#[test]
fn robots_observe_the_shelves_they_can_see() {
    let s = scenarios::make("warehouse-clutter", &[] as &[&str]).unwrap();
    let spec = s.spec();
    let blk = spec.obs_structure.block("shelf").unwrap().clone();
    let mut env = boxpush_sim::VecEnv::new(
        s.clone(),
        boxpush_sim::VecEnvConfig {
            num_envs: 1,
            seed: 3,
            group_size: 1,
            threads: 1,
        },
    )
    .unwrap();
    let actions = vec![0.0; spec.agents * 2];
    env.step(&actions).unwrap();
    let w = env.world(0);
    let sensing = w.robots[0].params.sensing_radius;
    for a in 0..spec.agents {
        let o = &env.obs[a * spec.obs_dim..(a + 1) * spec.obs_dim];
        let me = w.robot_states[a].pos;
        for (k, sh) in w.shelves.iter().enumerate() {
            let tok = &o[blk.offset + k * blk.width..blk.offset + (k + 1) * blk.width];
            let near = sh.nearest(me);
            let d = ((near[0] - me[0]).powi(2) + (near[1] - me[1]).powi(2)).sqrt();
            if d <= sensing {
                assert_eq!(tok[6], 1.0);
                assert!((tok[0] - (near[0] - me[0])).abs() < 1e-5);
                assert!((tok[2] - (sh.centre[0] - me[0])).abs() < 1e-5);
                assert_eq!(&tok[4..6], &sh.half);
            } else {
                assert!(tok.iter().all(|x| *x == 0.0));
            }
        }
    }
}

/// A box on route 1 (`World::routes`, a learned high level's choice) is routed around the
/// other boxes too: box 0's straight way to its goal runs through box 1, so its route 1 is
/// longer than its route 0 (the straight line: the shelves are out of the way). R_dist is a
/// potential on the chosen route's length: the switch to the detour costs its extra length
/// at the next step, and the switch back pays it back.
#[test]
fn a_box_on_its_second_route_is_paid_along_it() {
    let mut cfg = scenarios::preset("warehouse-clutter").unwrap();
    cfg.small_boxes = 2;
    cfg.large_boxes = 0;
    cfg.agents = 1;
    cfg.shelves.min_blocked = 0;
    let layout = Layout {
        robots: vec![([-3.0, -3.0], 0.0)],
        boxes: vec![([-1.5, 0.0], 0.0), ([0.0, 0.0], 0.0)],
        goals: vec![[1.5, 0.0], [0.0, -2.0]],
        shelves: vec![
            Shelf {
                centre: [0.0, 2.8],
                half: [1.0, 0.15],
            },
            Shelf {
                centre: [-2.8, 2.0],
                half: [0.15, 0.8],
            },
            Shelf {
                centre: [2.8, 2.0],
                half: [0.15, 0.8],
            },
        ],
    };
    let sc = scenarios::build("warehouse-clutter", cfg.clone()).unwrap();
    let (mut s, mut w) = Shard::single(&cfg, &layout);
    let mut mem = vec![0.0; sc.memory_len()];
    sc.init_memory(&w, &mut mem);
    assert!(
        (mem[0] - 3.0).abs() < 1e-3,
        "route 0 is the straight line: {}",
        mem[0]
    );
    let (mut per_agent, mut task) = (vec![0.0; 1], vec![0.0; 1]);
    let mut dist_term = |w: &mut boxpush_sim::world::World, mem: &mut [f32]| {
        s.step_one(w, &[0.0, 0.0]);
        sc.reward(w, mem, &mut per_agent, &mut task).components[0]
    };
    assert!(dist_term(&mut w, &mut mem).abs() < 1e-3, "nothing moves");
    w.routes[0] = 1;
    let detour_cost = dist_term(&mut w, &mut mem);
    let detour = mem[0];
    assert!(detour > 3.05, "route 1 goes round box 1: {detour}");
    assert!(
        (mem[1] - 2.0).abs() < 1e-3,
        "box 1 keeps its route: {}",
        mem[1]
    );
    assert!(
        detour_cost < 0.0,
        "the detour's extra length is charged: {detour_cost}"
    );
    w.routes[0] = 0;
    let back = dist_term(&mut w, &mut mem);
    assert!(
        (back + detour_cost).abs() < 1e-3,
        "{back} against {detour_cost}"
    );
    assert!((mem[0] - 3.0).abs() < 1e-3, "{}", mem[0]);
}
