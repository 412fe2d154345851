//! Tests of the hierarchy: the team view, the scripted and joint assignments, pairing, the
//! teacher's schedule and the low-level view.
#![allow(clippy::unwrap_used)]
use super::*;
use boxpush_sim::scenarios;
use boxpush_sim::{VecEnv, VecEnvConfig};

fn layer(name: &str) -> (Hierarchy, VecEnv) {
    let s = scenarios::make::<&str>(name, &[]).unwrap();
    let h = Hierarchy::new(
        &HierarchyConfig {
            kind: HierarchyKind::Scripted,
            ..HierarchyConfig::default()
        },
        s.spec(),
    )
    .unwrap()
    .unwrap();
    let env = VecEnv::new(
        s,
        VecEnvConfig {
            num_envs: 1,
            seed: 5,
            group_size: 1,
            threads: 1,
        },
    )
    .unwrap();
    (h, env)
}

/// Four robots in a row; box 0 small (near robot 0), boxes 1 (near robots 1 and 3) and 2
/// large.
fn four_robots_three_boxes() -> (Hierarchy, TeamView) {
    let (h, _) = layer("pair-large");
    let bx = |pos: [f32; 2], large: bool| {
        Some(BoxView {
            pos,
            vel: [0.0; 2],
            goal: [pos[0], pos[1] + 1.0],
            orient: [1.0, 0.0],
            large,
        })
    };
    let view = TeamView {
        robots: vec![[0.0, 0.0], [3.0, 0.0], [1.0, 0.0], [3.2, 0.0]],
        boxes: vec![
            bx([0.5, 0.5], false),
            bx([3.0, 1.0], true),
            bx([0.0, 3.0], true),
        ],
        delivered: 0,
        episode_start: false,
        shelves: vec![],
    };
    let h4 = Hierarchy {
        agents: 4,
        boxes: 3,
        ..h
    };
    (h4, view)
}

#[test]
fn the_view_matches_the_world() {
    let (h, env) = layer("warehouse");
    let v = h.view(&env.obs);
    let w = env.world(0);
    for (i, p) in v.robots.iter().enumerate() {
        assert!(dist(*p, w.robot_states[i].pos) < 1e-5);
    }
    for (b, bv) in v.boxes.iter().enumerate() {
        if let Some(bv) = bv {
            assert!(dist(bv.pos, w.box_states[b].pos) < 1e-4);
            assert!(dist(bv.goal, w.boxes[b].goal) < 1e-4);
            assert_eq!(bv.large, w.boxes[b].large);
        }
    }
    assert!(v.episode_start);
    assert_eq!(v.delivered, 0);
}

#[test]
fn large_boxes_get_two_robots_and_nobody_is_idle() {
    let (h, env) = layer("pair-large");
    let v = h.view(&env.obs);
    let a = h.scripted_assign(&v, &[]);
    assert_eq!(a, vec![0, 0], "both robots on the one large box");
    // Hand-built: two robots, one small box near robot 0 and one large box near robot 1.
    let view = TeamView {
        robots: vec![[0.0, 0.0], [2.0, 0.0], [2.2, 0.5]],
        boxes: vec![
            Some(BoxView {
                pos: [0.5, 0.0],
                vel: [0.0; 2],
                goal: [0.5, 1.0],
                orient: [1.0, 0.0],
                large: false,
            }),
            Some(BoxView {
                pos: [2.0, 1.0],
                vel: [0.0; 2],
                goal: [2.0, 2.0],
                orient: [1.0, 0.0],
                large: true,
            }),
        ],
        delivered: 0,
        episode_start: false,
        shelves: vec![],
    };
    let h3 = Hierarchy {
        agents: 3,
        boxes: 2,
        ..h
    };
    assert_eq!(h3.scripted_assign(&view, &[]), vec![0, 1, 1]);
}

/// By hand: box 0's straight path to its goal runs through box 1, so with the blocked penalty
/// the robot takes box 1 first. Costs (goal_weight 0.5): box 0: 0.5 + 0.5 · 2.5 = 1.75 (+ 2
/// blocked = 3.75); box 1: 1.5 + 0.5 · 2 = 2.5 (clear: its own path points away from box 0).
#[test]
fn a_blocked_box_pays_its_penalty() {
    let (h, _) = layer("pair-large");
    let bx = |pos: [f32; 2], goal: [f32; 2], large: bool| {
        Some(BoxView {
            pos,
            vel: [0.0; 2],
            goal,
            orient: [1.0, 0.0],
            large,
        })
    };
    let view = TeamView {
        robots: vec![[0.0, 0.0]],
        boxes: vec![
            bx([0.5, 0.0], [3.0, 0.0], false),
            bx([1.5, 0.0], [1.5, -2.0], false),
        ],
        delivered: 0,
        episode_start: false,
        shelves: vec![],
    };
    let with = |blocked_penalty: f32| Hierarchy {
        agents: 1,
        boxes: 2,
        cfg: HierarchyConfig {
            blocked_penalty,
            ..h.cfg.clone()
        },
        ..h.clone()
    };
    assert!(with(2.0).blocked(&view, 0));
    assert!(!with(2.0).blocked(&view, 1));
    assert_eq!(with(0.0).scripted_assign(&view, &[]), vec![0]);
    assert_eq!(with(2.0).scripted_assign(&view, &[]), vec![1]);
    // 0.7 of penalty leaves box 0 the cheaper (2.45 < 2.5).
    assert_eq!(with(0.7).scripted_assign(&view, &[]), vec![0]);
}

#[test]
fn the_teacher_weight_falls_linearly_to_zero() {
    let mut c = HierarchyConfig {
        kind: HierarchyKind::Learned,
        teacher_coef: Some(2.0),
        teacher_frac: 0.5,
        ..HierarchyConfig::default()
    };
    // Zero at half of the run; by hand, a tenth in: 2 · (1 − 0.1/0.5) = 1.6.
    assert_eq!(c.teacher_coef_at(0.0), 2.0);
    assert!((c.teacher_coef_at(0.1) - 1.6).abs() < 1e-6);
    assert_eq!(c.teacher_coef_at(0.5), 0.0);
    assert_eq!(c.teacher_coef_at(0.9), 0.0);
    c.teacher_coef = Some(0.0);
    assert_eq!(c.teacher_coef_at(0.0), 0.0);
    assert_eq!(HierarchyConfig::default().teacher_coef_at(0.0), 0.0);
}

#[test]
fn a_lone_choice_of_a_large_box_brings_the_nearest_free_partner() {
    // Robots 0-3; box 0 small, boxes 1 and 2 large.
    let (h4, view) = four_robots_three_boxes();
    // Robot 1 alone on large box 1: robot 2 has no box, so it is taken before robot 3,
    // which is nearer but on a small box.
    let mut a = vec![0, 1, -1, 0];
    assert_eq!(h4.pair_up(&view, &mut a), vec![false, false, true, false]);
    assert_eq!(a, vec![0, 1, 1, 0]);
    // Nobody idle: the nearest robot on a small box (robot 3) joins.
    let mut a = vec![0, 1, 0, 0];
    assert_eq!(h4.pair_up(&view, &mut a), vec![false, false, false, true]);
    assert_eq!(a, vec![0, 1, 0, 1]);
    // Two robots on each large box already: nothing changes, and robots on a large box are
    // never taken for another one.
    let mut a = vec![2, 1, 2, 1];
    assert_eq!(h4.pair_up(&view, &mut a), vec![false; 4]);
    let mut a = vec![2, 1, 1, 1];
    assert_eq!(h4.pair_up(&view, &mut a), vec![false; 4]);
    assert_eq!(
        a,
        vec![2, 1, 1, 1],
        "box 2's lone robot finds no free partner"
    );
}

#[test]
fn the_joint_decision_maximises_the_scores_under_the_pairing_rules() {
    // Choices 0, 1, 2 and none (3).
    let (h4, view) = four_robots_three_boxes();
    #[rustfmt::skip]
    let mut scores = vec![
        -0.1, -3.0, -3.0, -5.0, // robot 0: small box 0
        -2.0, -0.2, -4.0, -5.0, // robot 1: large box 1
        -0.3, -1.0, -4.0, -5.0, // robot 2: box 0 too, which only one robot may take
        -3.0, -0.5, -4.0, -5.0, // robot 3: large box 1
    ];
    // Each robot's argmax would put robots 0 and 2 on small box 0. By hand, the best
    // plans: 0→0, {1, 3}→1, 2→none: −0.1 − 0.2 − 0.5 − 5 = −5.8; 2→0, 0→none: −6.0;
    // 0→0, {1, 2}→1, 3→none: −6.3; {1, 3}→1, {0, 2}→2: −7.7. A large box alone is no plan.
    let mut a = h4.joint_assign(&view, &scores);
    assert_eq!(a, vec![0, 1, -1, 1]);
    // Robot 2, on none, helps push the large box being worked on.
    h4.fill_idle(&view, &mut a, |_, _| true);
    assert_eq!(a, vec![0, 1, 1, 1]);
    // Robot 2 happy with none: the same plan, now each robot's own first choice.
    scores[8..12].copy_from_slice(&[-3.0, -3.0, -3.0, -0.1]);
    assert_eq!(h4.joint_assign(&view, &scores), vec![0, 1, -1, 1]);
    // Box 0 masked for robot 0 (its log-probability is −1e9): robot 2 takes it when it
    // wants it, and robot 0 gets none (−0.3 − 0.2 − 0.5 − 5 against −8.5 with 0 on box 1).
    scores[8..12].copy_from_slice(&[-0.3, -1.0, -4.0, -5.0]);
    scores[0] = -1.0e9;
    assert_eq!(h4.joint_assign(&view, &scores), vec![-1, 1, 0, 1]);
    // A masked box is never given, even when nothing else is left.
    let only: Vec<f32> = (0..4)
        .flat_map(|_| [-1.0e9, -1.0e9, -1.0e9, -9.0])
        .collect();
    let mut a = h4.joint_assign(&view, &only);
    assert_eq!(a, vec![-1; 4]);
    h4.fill_idle(&view, &mut a, |i, b| only[i * 4 + b] > MASKED_SCORE);
    assert_eq!(a, vec![-1; 4], "nor is it given to help");
}

/// Idle robots by hand (box 0 small at (0.5, 0.5), boxes 1 and 2 large at (3, 1) and (0, 3)):
/// with no large box being pushed, `any` sends robot 0 (at the origin) to the nearest box,
/// small box 0, and `large` to the nearest large box, box 2; with only the small box left,
/// `large` leaves it without one.
#[test]
fn idle_robots_join_the_kinds_of_box_their_setting_allows() {
    let (h4, mut view) = four_robots_three_boxes();
    let large = Hierarchy {
        cfg: HierarchyConfig {
            idle: IdleHelp::Large,
            ..h4.cfg.clone()
        },
        ..h4.clone()
    };
    for (h, expected) in [(&h4, 0), (&large, 2)] {
        let mut a = vec![-1, 0, 0, 0];
        h.fill_idle(&view, &mut a, |_, _| true);
        assert_eq!(a, vec![expected, 0, 0, 0]);
    }
    // A large box being pushed takes idle robots under either setting.
    let mut a = vec![-1, 1, 0, 1];
    large.fill_idle(&view, &mut a, |_, _| true);
    assert_eq!(a, vec![1, 1, 0, 1]);
    view.boxes[1] = None;
    view.boxes[2] = None;
    let mut a = vec![-1, 0, -1, -1];
    large.fill_idle(&view, &mut a, |_, _| true);
    assert_eq!(a, vec![-1, 0, -1, -1]);
    h4.fill_idle(&view, &mut a, |_, _| true);
    assert_eq!(a, vec![0; 4]);
}

#[test]
fn the_low_level_view_holds_target_obstacles_and_mates() {
    let (h, env) = layer("warehouse");
    let v = h.view(&env.obs);
    let mut plan = Plan::default();
    assert!(h.step_scripted(&v, &mut plan));
    let ld = h.ll_dim();
    assert_eq!(
        ld,
        11 + TARGET_DIM + OBSTACLES * PER_OBSTACLE + MATES * PER_MATE
    );
    let mut out = vec![9.0; 4 * ld];
    h.low_level(&env.obs, &v, &plan, &mut out);
    let od = h.obs_dim();
    let w = env.world(0);
    let targets = plan.targets();
    for i in 0..4 {
        let row = &out[i * ld..(i + 1) * ld];
        assert_eq!(&row[..11], &env.obs[i * od..i * od + 11]);
        let tb = &row[11..11 + TARGET_DIM];
        let b = targets[i].unwrap();
        let rel = [
            w.box_states[b].pos[0] - w.robot_states[i].pos[0],
            w.box_states[b].pos[1] - w.robot_states[i].pos[1],
        ];
        assert!((tb[0] - rel[0]).abs() < 1e-4 && (tb[1] - rel[1]).abs() < 1e-4);
        assert_eq!(tb[17], 1.0);
        // Obstacles: nearest first, never the target, all within sensing range.
        let r = w.robots[i].params.sensing_radius;
        let mut last = 0.0;
        for k in 0..OBSTACLES {
            let o = &row[11 + TARGET_DIM + k * PER_OBSTACLE..][..PER_OBSTACLE];
            if o[7] == 0.0 {
                assert!(o.iter().all(|x| *x == 0.0));
                continue;
            }
            let d = (o[0] * o[0] + o[1] * o[1]).sqrt();
            assert!(d >= last && d <= r + 1e-4, "{d} {last}");
            last = d;
            let same_as_target = (o[0] - rel[0]).abs() < 1e-5 && (o[1] - rel[1]).abs() < 1e-5;
            assert!(!same_as_target);
        }
        // Mates: a partner on the same large box is flagged.
        for k in 0..MATES {
            let m = &row[11 + TARGET_DIM + OBSTACLES * PER_OBSTACLE + k * PER_MATE..][..PER_MATE];
            if m[4] == 1.0 && m[5] == 1.0 {
                let j = (0..4)
                    .find(|&j| {
                        j != i
                            && (w.robot_states[j].pos[0] - w.robot_states[i].pos[0] - m[0]).abs()
                                < 1e-4
                    })
                    .unwrap();
                assert_eq!(targets[j], targets[i]);
            }
        }
    }
    // Not the episode start any more and nothing changed: the plan is held and ages.
    let mut later = v.clone();
    later.episode_start = false;
    assert!(!h.step_scripted(&later, &mut plan));
    assert_eq!(plan.age, 1);
    later.delivered = 1;
    assert!(h.step_scripted(&later, &mut plan));
    assert_eq!(plan.age, 0);
}

/// On `warehouse-clutter` the view rebuilds the shelves the team sees, and a box whose
/// straight line to its goal crosses a shelf gets its route's first corner as the goal of the
/// low level's target block; with `sub_goals` off, the goal itself.
#[test]
fn around_shelves_the_target_block_holds_the_sub_goal() {
    let (h, env) = layer("warehouse-clutter");
    let v = h.view(&env.obs);
    let w = env.world(0);
    assert!(h.has_shelves() && !v.shelves.is_empty());
    for s in &v.shelves {
        let same = w
            .shelves
            .iter()
            .any(|t| dist(s.centre, t.centre) < 1e-4 && dist(s.half, t.half) < 1e-4);
        assert!(same, "{s:?} is not one of {:?}", w.shelves);
    }
    let mut plan = Plan::default();
    assert!(h.step_scripted(&v, &mut plan));
    let (od, ld) = (h.obs_dim(), h.ll_dim());
    let mut out = vec![0.0; h.agents() * ld];
    h.low_level(&env.obs, &v, &plan, &mut out);
    let off = Hierarchy {
        cfg: HierarchyConfig {
            sub_goals: false,
            ..h.cfg.clone()
        },
        ..h.clone()
    };
    let mut straight = vec![0.0; h.agents() * ld];
    off.low_level(&env.obs, &v, &plan, &mut straight);
    let targets = plan.targets();
    let mut detours = 0;
    for i in 0..h.agents() {
        let Some(b) = targets[i] else { continue };
        let bv = v.boxes[b].unwrap();
        let r = h.route(&v, b);
        let tb = &out[i * ld + 11..i * ld + 11 + TARGET_DIM];
        assert!((tb[4] - (r.next[0] - bv.pos[0])).abs() < 1e-5);
        assert!((tb[5] - (r.next[1] - bv.pos[1])).abs() < 1e-5);
        let sb = &straight[i * ld + 11..i * ld + 11 + TARGET_DIM];
        assert!((sb[4] - (bv.goal[0] - bv.pos[0])).abs() < 1e-5);
        assert_eq!(&out[i * ld..i * ld + 11], &env.obs[i * od..i * od + 11]);
    }
    for (b, bv) in v.boxes.iter().enumerate() {
        let (Some(bv), r) = (bv, h.route(&v, b)) else {
            continue;
        };
        if dist(r.next, bv.goal) > 1e-3 {
            detours += 1;
            assert!(r.length > dist(bv.pos, bv.goal) + 1e-3, "{r:?}");
        }
    }
    assert!(detours > 0, "some box starts behind a shelf");
}

#[test]
fn training_runs_its_own_costs_and_idle_help_and_the_policy_keeps_its_own() {
    let served = HierarchyConfig {
        kind: HierarchyKind::Scripted,
        keep_bonus: 0.0,
        train_keep_bonus: Some(0.5),
        blocked_penalty: 4.0,
        train_blocked_penalty: Some(2.0),
        idle: IdleHelp::Large,
        train_idle: IdleHelp::Any,
        ..HierarchyConfig::default()
    };
    let training = served.for_training();
    assert_eq!((training.keep_bonus, training.blocked_penalty), (0.5, 2.0));
    assert_eq!(training.idle, IdleHelp::Any);
    assert_eq!(training.goal_weight, served.goal_weight);
    assert_eq!((served.keep_bonus, served.idle), (0.0, IdleHelp::Large));
    assert_eq!(served.blocked_penalty, 4.0);
    // A learned level trains its prior on the same costs.
    let learned = HierarchyConfig {
        kind: HierarchyKind::Learned,
        ..served.clone()
    }
    .for_training();
    assert_eq!((learned.keep_bonus, learned.blocked_penalty), (0.5, 2.0));
    // Unset, training runs the policy's own keep bonus.
    let plain = HierarchyConfig {
        keep_bonus: 0.3,
        idle: IdleHelp::Large,
        train_idle: IdleHelp::Large,
        ..HierarchyConfig::default()
    };
    assert_eq!(plain.for_training(), plain);
}

/// A small MLP for the high level's tests.
fn small_arch() -> crate::model::Arch {
    crate::model::Arch {
        graph: false,
        per_robot: false,
        encoder: crate::model::Encoder::Mlp,
        embed_dim: 8,
        obs_norm: false,
        hidden: vec![16],
        agent_id: false,
        gnn_dim: 8,
        comm_radius: None,
        dist: crate::dist::DistKind::Normal,
        init_log_std: 0.0,
        max_log_std: 20.0,
        seed: 0,
    }
}

/// With `hierarchy.prior`, an untrained learned level (a network whose every weight is 0)
/// decides as the scripted level: each choice's logit is −prior × the scripted cost, which for
/// robot 1 (at (3, 0), on large box 1 at (3, 1) now, its goal 1 m away) is by hand
/// 1 + 0.5 · 1 · 0.5 − keep 0.5 + large 0.3 = 1.05 m, and the log-probabilities as the joint
/// decision's scores give the scripted assignment.
#[test]
fn the_prior_makes_an_untrained_learned_level_decide_as_the_scripted_one() {
    use crate::model::HighLevelActor;
    use candle_core::{DType, Device};
    let (h4, view) = four_robots_three_boxes();
    let cfg = HierarchyConfig {
        kind: HierarchyKind::Learned,
        prior: 2.0,
        keep_bonus: 0.5,
        large_penalty: 0.3,
        ..h4.cfg.clone()
    };
    assert_eq!(cfg.decide_every(), SCRIPTED_DECIDE_EVERY);
    let h = Hierarchy { cfg, ..h4 };
    let arch = small_arch();
    let vb = candle_nn::VarBuilder::zeros(DType::F32, &Device::Cpu);
    let high = HighLevelActor::new(vb, &arch, &h).unwrap();
    let plan = Plan {
        assignment: vec![0, 1, -1, 1],
        age: 3,
        delivered: 0,
        via: vec![],
    };
    let raw = vec![0.0; h.agents() * h.obs_dim()];
    let mut obs = vec![0.0; h.agents() * h.hl_dim()];
    h.hl_obs(&raw, &view, &plan, &mut obs);
    let prior = Prior::of(h.config()).unwrap();
    let hd = h.hl_dim();
    let box1 = &obs[hd + h.hl_mask_offset(1)..][..HL_PER_BOX];
    assert!(
        (prior.cost(box1) - 1.05).abs() < 1e-5,
        "{}",
        prior.cost(box1)
    );
    let lp = high.log_probs(&obs).unwrap();
    let c = h.hl_choices();
    for i in 0..h.agents() {
        // Log-probabilities differ from −prior × cost by one constant per robot.
        let row = &lp[i * c..(i + 1) * c];
        let cost = |b: usize| prior.cost(&obs[i * hd + h.hl_mask_offset(b)..][..HL_PER_BOX]);
        for b in 1..h.boxes() {
            let want = -2.0 * (cost(b) - cost(0));
            assert!((row[b] - row[0] - want).abs() < 1e-4, "robot {i} box {b}");
        }
        let costs: Vec<f32> = (0..h.boxes()).map(cost).collect();
        let none = -2.0 * (Prior::none_cost(&costs) - cost(0));
        assert!(
            (row[h.boxes()] - row[0] - none).abs() < 1e-4,
            "robot {i} none"
        );
        // By hand: "none" costs 1 m more than the costliest box.
        let top = costs.iter().copied().fold(f32::MIN, f32::max);
        assert!((Prior::none_cost(&costs) - top - 1.0).abs() < 1e-6);
    }
    let mut joint = h.joint_assign(&view, &lp);
    h.fill_idle(&view, &mut joint, |_, _| true);
    assert_eq!(joint, h.scripted_assign(&view, &plan.assignment));
    // At the largest weight a config allows (50), a forced "none" keeps a log-probability
    // that a chunk may carry (the learner refuses one below −1000).
    let strong = Hierarchy {
        cfg: HierarchyConfig {
            prior: 50.0,
            ..h.cfg.clone()
        },
        ..h.clone()
    };
    let vb = candle_nn::VarBuilder::zeros(DType::F32, &Device::Cpu);
    let lp50 = HighLevelActor::new(vb, &arch, &strong)
        .unwrap()
        .log_probs(&obs)
        .unwrap();
    for i in 0..h.agents() {
        assert!(
            lp50[i * c + h.boxes()] > -1000.0,
            "robot {i}: {}",
            lp50[i * c + h.boxes()]
        );
    }
    // Without the prior the same network scores every choice alike.
    let plain = Hierarchy {
        cfg: HierarchyConfig {
            prior: 0.0,
            ..h.cfg.clone()
        },
        ..h
    };
    let vb = candle_nn::VarBuilder::zeros(DType::F32, &Device::Cpu);
    let flat = HighLevelActor::new(vb, &arch, &plain).unwrap();
    let lp = flat.log_probs(&obs).unwrap();
    assert!(lp[..c].iter().all(|&l| (l - lp[0]).abs() < 1e-6));
}

/// On a floor with shelves a learned level chooses each box's route too: around the shelves
/// (the scripted sub-goal) or around the shelves and the other boxes. Box 0's straight line to
/// its goal runs through box 1, and the shelf is out of the way, so its first route heads
/// straight for the goal (blocked) and its second goes round box 1 (open); box 1's two routes
/// coincide, so its second is masked. Under the prior an untrained level scores each route by
/// its own length (and the box's blocked flag on both), so it takes the first, as the
/// scripted level does; the route a decision picks is the box's sub-goal in the low level's
/// target block.
#[test]
fn a_learned_level_chooses_each_boxs_route_around_the_other_boxes() {
    use crate::model::HighLevelActor;
    use candle_core::{DType, Device};
    let (scripted, _) = layer("warehouse-clutter");
    assert_eq!(
        scripted.routes(),
        1,
        "the scripted level has no choice to make"
    );
    let cfg = HierarchyConfig {
        kind: HierarchyKind::Learned,
        prior: 2.0,
        joint: Some(true),
        choose_waypoints: true,
        ..scripted.cfg.clone()
    };
    let s = scenarios::make::<&str>("warehouse-clutter", &[]).unwrap();
    let h = Hierarchy::new(&cfg, s.spec()).unwrap().unwrap();
    let nb = h.boxes();
    assert_eq!(h.routes(), ROUTES);
    assert_eq!(h.hl_choices(), nb * ROUTES + 1);
    assert_eq!(h.hl_dim(), h.own + nb * hl_field::WITH_ROUTES);
    assert_eq!((h.choice_box(3), h.choice_route(3)), (Some(1), 1));
    assert_eq!(h.choice_box(nb * ROUTES), None);
    assert_eq!(h.choice_of(Some(2), 1), 5);
    let off = Hierarchy::new(
        &HierarchyConfig {
            choose_waypoints: false,
            ..cfg.clone()
        },
        s.spec(),
    )
    .unwrap()
    .unwrap();
    assert_eq!((off.routes(), off.hl_choices()), (1, nb + 1));
    let bx = |pos: [f32; 2], goal: [f32; 2]| {
        Some(BoxView {
            pos,
            vel: [0.0; 2],
            goal,
            orient: [1.0, 0.0],
            large: false,
        })
    };
    let mut boxes = vec![None; nb];
    boxes[0] = bx([-1.5, 0.0], [1.5, 0.0]);
    boxes[1] = bx([0.0, 0.0], [0.0, -2.0]);
    let view = TeamView {
        robots: (0..h.agents()).map(|i| [-2.5, -2.0 + i as f32]).collect(),
        boxes,
        delivered: 0,
        episode_start: false,
        shelves: vec![Shelf {
            centre: [0.0, 2.8],
            half: [1.0, 0.15],
        }],
    };
    let (first, second) = (h.route(&view, 0), h.route_via(&view, 0, 1));
    assert!(dist(first.next, [1.5, 0.0]) < 1e-5, "{first:?}");
    assert!(dist(second.next, [1.5, 0.0]) > 0.1, "{second:?}");
    assert!(second.length > first.length + 0.05);
    assert!(h.blocked(&view, 0));
    let plan = Plan::default();
    let hd = h.hl_dim();
    let mut obs = vec![0.0; h.agents() * hd];
    h.hl_obs(&vec![0.0; h.agents() * h.obs_dim()], &view, &plan, &mut obs);
    let f0 = &obs[h.hl_mask_offset(0)..][..hl_field::WITH_ROUTES];
    let f1 = &obs[h.hl_mask_offset(1)..][..hl_field::WITH_ROUTES];
    use hl_field::*;
    assert_eq!(
        (f0[0], f0[BLOCKED], f0[ALT_OPEN], f0[ALT_BLOCKED]),
        (1.0, 1.0, 1.0, 0.0)
    );
    assert!((f0[TO_GOAL] - 3.0).abs() < 1e-5);
    assert!((f0[ALT_TO_GOAL] - second.length).abs() < 1e-5);
    assert!((f0[ALT_X] - (second.next[0] + 1.5)).abs() < 1e-5);
    assert!((f0[SUB_X] - 3.0).abs() < 1e-5);
    assert_eq!((f1[0], f1[ALT_OPEN]), (1.0, 0.0));
    // An untrained level under the prior: each route's logit is −prior × its own cost.
    let arch = small_arch();
    let vb = candle_nn::VarBuilder::zeros(DType::F32, &Device::Cpu);
    let high = HighLevelActor::new(vb, &arch, &h).unwrap();
    let lp = high.log_probs(&obs).unwrap();
    let prior = Prior::of(h.config()).unwrap();
    let c = h.hl_choices();
    // By hand: the detour adds half its extra length (goal weight 0.5, a small box); the
    // box's blocked penalty applies on either route.
    let extra = 0.5 * (second.length - 3.0);
    assert!(extra > 0.0);
    assert!((prior.cost_via(f0, 1) - prior.cost_via(f0, 0) - extra).abs() < 1e-4);
    assert!(
        (lp[1] - lp[0] + 2.0 * extra).abs() < 1e-3,
        "{} {}",
        lp[0],
        lp[1]
    );
    assert!(
        lp[3] < MASKED_SCORE,
        "box 1's second route is its first: masked"
    );
    assert!(lp[2 * ROUTES] < MASKED_SCORE, "box 2 is not in view");
    let (folded, best) = h.fold_routes(&lp);
    assert_eq!(folded.len(), h.agents() * (nb + 1));
    assert_eq!((best[0], best[1]), (usize::from(extra < 0.0), 0));
    assert!((folded[0] - lp[0].max(lp[1])).abs() < 1e-6);
    assert_eq!(folded[nb], lp[c - 1]);
    // The teacher takes each box along its cheaper open route, as the prior does.
    assert_eq!(h.teacher_route(&obs[..hd], 0), usize::from(extra < 0.0));
    assert_eq!(
        h.teacher_route(&obs[..hd], 1),
        0,
        "box 1's second route is closed"
    );
    assert_eq!(off.teacher_route(&obs[..off.hl_dim()], 0), 0);
    // The route the lowest-numbered robot on a box chose is the box's sub-goal.
    let mut plan = Plan::default();
    h.commit(&view, &mut plan, vec![0, 0, 1, -1]);
    plan.via = h.routes_of(&plan.assignment, |i, _| if i == 0 { 1 } else { 0 });
    assert_eq!(&plan.via[..2], &[1, 0]);
    let ld = h.ll_dim();
    let raw = vec![0.0; h.agents() * h.obs_dim()];
    let mut out = vec![0.0; h.agents() * ld];
    h.low_level(&raw, &view, &plan, &mut out);
    for i in [0, 1] {
        let tb = &out[i * ld + h.own..][..TARGET_DIM];
        assert!((tb[4] - (second.next[0] + 1.5)).abs() < 1e-5, "robot {i}");
        assert!((tb[5] - second.next[1]).abs() < 1e-5, "robot {i}");
    }
    // Without a choice, the first route's waypoint.
    plan.via.clear();
    h.low_level(&raw, &view, &plan, &mut out);
    assert!((out[h.own + 4] - 3.0).abs() < 1e-5);
}
