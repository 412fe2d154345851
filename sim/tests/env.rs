//! VecEnv, determinism, reward bookkeeping, scripted baselines and bad input.
#![allow(clippy::unwrap_used)]

use boxpush_sim::scenarios::{self, REGISTRY};
use boxpush_sim::scripted::Baseline;
use boxpush_sim::scripted::rollout;
use boxpush_sim::{SimError, VecEnv, VecEnvConfig};

fn cfg(envs: usize, seed: u64) -> VecEnvConfig {
    VecEnvConfig {
        num_envs: envs,
        seed,
        group_size: 1,
        threads: 1,
    }
}

fn run(
    name: &str,
    policy: &str,
    episodes: usize,
    seed: u64,
    overrides: &[&str],
) -> boxpush_sim::scripted::RolloutReport {
    let s = scenarios::make(name, overrides).unwrap();
    let mut p = policy.parse::<Baseline>().unwrap().build(seed);
    rollout(s, p.as_mut(), episodes, cfg(16, seed)).unwrap()
}

#[test]
fn same_seed_same_hash_different_seed_different_hash() {
    let a = run("warehouse", "random", 16, 7, &[]);
    let b = run("warehouse", "random", 16, 7, &[]);
    let c = run("warehouse", "random", 16, 8, &[]);
    assert_eq!(a.state_hash, b.state_hash);
    assert_ne!(a.state_hash, c.state_hash);
}

/// Per-env hashes after `steps` steps of the heuristic (whose actions for an env depend on that
/// env alone), with `envs` envs on `threads` threads.
fn env_hashes(name: &str, envs: usize, threads: usize, steps: usize) -> Vec<u64> {
    let s = scenarios::make::<&str>(name, &[]).unwrap();
    let mut env = VecEnv::new(
        s,
        VecEnvConfig {
            threads,
            ..cfg(envs, 11)
        },
    )
    .unwrap();
    let mut p = Baseline::Heuristic.build(0);
    let spec = env.spec().clone();
    let mut actions = vec![0.0; envs * spec.agents * spec.action_dim];
    let mut episodes = 0;
    for _ in 0..steps {
        p.act(&env, &mut actions);
        env.step(&actions).unwrap();
        episodes += env.drain_episodes().len();
    }
    assert!(
        episodes >= envs,
        "every env should have reset at least once"
    );
    (0..envs).map(|i| env.env_hash(i)).collect()
}

#[test]
fn an_envs_trajectory_does_not_depend_on_the_batch_it_shares_a_world_with() {
    // 70 envs fill shared rapier worlds (32 each) and start a third; each env must evolve exactly
    // as it does with fewer (or no) neighbours in its world, and on any number of threads.
    const { assert!(boxpush_sim::world::ENVS_PER_WORLD <= 64) };
    for name in ["warehouse", "warehouse-het"] {
        let big = env_hashes(name, 70, 1, 420);
        assert_eq!(env_hashes(name, 3, 1, 420)[..], big[..3], "{name}");
        assert_eq!(env_hashes(name, 66, 1, 420)[..], big[..66], "{name}");
        assert_eq!(env_hashes(name, 70, 2, 420), big, "{name}");
    }
}

#[test]
fn threads_do_not_change_the_trajectory() {
    let s = scenarios::make::<&str>("warehouse-het", &[]).unwrap();
    let mut hashes = Vec::new();
    for threads in [1, 2] {
        let mut p = Baseline::Random.build(3);
        let c = VecEnvConfig {
            threads,
            ..cfg(6, 3)
        };
        hashes.push(rollout(s.clone(), p.as_mut(), 6, c).unwrap().state_hash);
    }
    assert_eq!(hashes[0], hashes[1]);
}

#[test]
fn r_dist_sums_to_initial_minus_final_distance() {
    let s = scenarios::make::<&str>("warehouse", &[]).unwrap();
    let mut env = VecEnv::new(s, cfg(2, 11)).unwrap();
    let initial: Vec<f32> = (0..2).map(|e| env.info(e).total_distance).collect();
    let w_dist = env.scenario().config().reward.dist;
    let mut p = Baseline::Heuristic.build(0);
    let spec = env.spec().clone();
    let mut actions = vec![0.0; 2 * spec.agents * 2];
    let mut sum = [0.0f64; 2];
    for _ in 0..150 {
        p.act(&env, &mut actions);
        env.step(&actions).unwrap();
        for (e, s) in sum.iter_mut().enumerate() {
            *s += env.components[e][0] as f64 / w_dist as f64;
        }
    }
    for e in 0..2 {
        let fin = env.info(e).total_distance;
        assert!(
            (sum[e] - (initial[e] - fin) as f64).abs() < 1e-3,
            "env {e}: sum R_dist {} vs initial-final {}",
            sum[e],
            initial[e] - fin
        );
        assert!(sum[e] > 0.1, "the heuristic should make progress");
    }
}

#[test]
fn heuristic_solves_push_one_and_pair_large() {
    let one = run("push-one", "heuristic", 100, 0, &[]);
    assert!(
        one.success_rate >= 0.95,
        "push-one success {}",
        one.success_rate
    );
    let pair = run("pair-large", "heuristic", 100, 0, &[]);
    assert!(
        pair.success_rate >= 0.9,
        "pair-large success {}",
        pair.success_rate
    );
    let random = run("pair-large", "random", 100, 0, &[]);
    assert!(random.success_rate <= 0.05 && random.mean_return < pair.mean_return - 10.0);
    let random_one = run("push-one", "random", 100, 0, &[]);
    assert!(random_one.success_rate + 0.5 < one.success_rate);
}

#[test]
fn a_single_robot_fails_pair_large() {
    let r = run("pair-large", "heuristic", 50, 0, &["agents=1"]);
    assert_eq!(r.success_rate, 0.0);
}

#[test]
fn heuristic_makes_progress_on_warehouse() {
    let r = run("warehouse", "heuristic", 16, 0, &[]);
    let random = run("warehouse", "random", 16, 0, &[]);
    assert!(r.boxes_delivered_frac > 0.1, "{}", r.boxes_delivered_frac);
    assert!(r.boxes_delivered_frac > random.boxes_delivered_frac + 0.1);
}

#[test]
fn shapes_match_the_spec_for_every_scenario() {
    for e in REGISTRY {
        let s = scenarios::make::<&str>(e.name, &[]).unwrap();
        let spec = s.spec().clone();
        let mut env = VecEnv::new(s, cfg(3, 0)).unwrap();
        assert_eq!(env.obs.len(), 3 * spec.agents * spec.obs_dim, "{}", e.name);
        assert_eq!(env.state.len(), 3 * spec.state_dim, "{}", e.name);
        assert_eq!(spec.action_low.len(), spec.agents * spec.action_dim);
        let layout_len: usize = spec.obs_layout.iter().map(|s| s.len).sum();
        assert_eq!(layout_len, spec.obs_dim);
        let state_len: usize = spec.state_layout.iter().map(|s| s.len).sum();
        assert_eq!(state_len, spec.state_dim);
        let mut p = Baseline::Random.build(0);
        let mut a = vec![0.0; 3 * spec.agents * spec.action_dim];
        p.act(&env, &mut a);
        env.step(&a).unwrap();
        assert!(env.obs.iter().all(|v| v.is_finite()));
        assert_eq!(env.agent_reward.len(), 3 * spec.agents);
    }
}

#[test]
fn non_finite_actions_are_rejected_without_touching_state() {
    let s = scenarios::make::<&str>("pair-large", &[]).unwrap();
    let mut env = VecEnv::new(s, cfg(2, 0)).unwrap();
    let before_hash = env.state_hash();
    let before_obs = env.obs.clone();
    let mut a = vec![0.5; 2 * 2 * 2];
    a[5] = f32::NAN;
    let err = env.step(&a).unwrap_err();
    assert!(matches!(err, SimError::NonFiniteAction { .. }), "{err}");
    assert_eq!(env.state_hash(), before_hash);
    assert_eq!(env.obs, before_obs);
    assert!(matches!(
        env.step(&[0.0; 3]).unwrap_err(),
        SimError::ActionShape { .. }
    ));
    // Out-of-range actions are clipped, not rejected.
    env.step(&[5.0; 8]).unwrap();
}

#[test]
fn clipped_actions_equal_bounds() {
    let s = scenarios::make::<&str>("push-one", &[]).unwrap();
    let mut a = VecEnv::new(s.clone(), cfg(1, 4)).unwrap();
    let mut b = VecEnv::new(s, cfg(1, 4)).unwrap();
    for _ in 0..20 {
        a.step(&[7.0, -9.0]).unwrap();
        b.step(&[1.0, -1.0]).unwrap();
    }
    assert_eq!(a.state_hash(), b.state_hash());
}

#[test]
fn group_reset_gives_identical_starts_and_waits_for_the_group() {
    let s = scenarios::make::<&str>("push-one", &[]).unwrap();
    let mut env = VecEnv::new(
        s,
        VecEnvConfig {
            num_envs: 8,
            seed: 5,
            group_size: 4,
            threads: 1,
        },
    )
    .unwrap();
    let od = env.spec().obs_dim;
    for g in 0..2 {
        for i in 1..4 {
            assert_eq!(
                env.obs[(g * 4) * od..(g * 4 + 1) * od],
                env.obs[(g * 4 + i) * od..(g * 4 + i + 1) * od]
            );
        }
    }
    assert_ne!(env.obs[..od], env.obs[4 * od..5 * od]);
    // Heuristic in env 0 finishes early; the others stand still until truncation.
    let mut p = Baseline::Heuristic.build(0);
    let mut a = vec![0.0; 8 * 2];
    let mut saw_waiting = false;
    let mut episodes = Vec::new();
    for _ in 0..200 {
        p.act(&env, &mut a);
        for v in a[2..8].iter_mut() {
            *v = 0.0;
        }
        env.step(&a).unwrap();
        saw_waiting |= !env.active(0) && env.active(1);
        episodes.extend(env.drain_episodes());
    }
    assert!(saw_waiting);
    let first_group: Vec<_> = episodes.iter().filter(|e| e.group == 0).collect();
    assert_eq!(first_group.len(), 4);
    assert!(first_group.iter().any(|e| e.success) && first_group.iter().any(|e| !e.success));
    // After the whole group ended it restarted together from one new state.
    for i in 1..4 {
        assert_eq!(env.obs[..od], env.obs[i * od..(i + 1) * od]);
    }
}

#[test]
fn bad_configs_get_clear_errors() {
    let e = scenarios::make::<&str>("no-such", &[])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("push-one") && e.contains("warehouse"), "{e}");
    let e = scenarios::make("warehouse", &["agentz=1"])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("agentz") && e.contains("agents"), "{e}");
    let e = scenarios::make("warehouse", &["large_box.weight=1"])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("large_box.mass"), "{e}");
    let e = scenarios::make("warehouse", &["agents=many"])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("agents"), "{e}");
    for (bad, key) in [
        ("agents=0", "agents"),
        ("large_box.mass=-1", "large_box.mass"),
        ("small_boxes=200", "small_boxes"),
        ("goals=[[9,9],[0,0],[0,0],[0,0],[0,0],[0,0]]", "goals"),
        ("dt=0", "dt"),
    ] {
        let r = scenarios::make("warehouse", &[bad]);
        assert!(
            matches!(&r, Err(SimError::InvalidValue { key: k, .. }) if k == key),
            "{bad}: {:?}",
            r.err()
        );
    }
    assert!(scenarios::make("warehouse", &["noequals"]).is_err());
    assert!(
        "greedy"
            .parse::<Baseline>()
            .unwrap_err()
            .to_string()
            .contains("heuristic")
    );
    // Valid overrides work, including nested and list values.
    let s = scenarios::make("pair-large", &["agents=1", "large_box.mass=40"]).unwrap();
    assert_eq!(s.config().agents, 1);
    assert_eq!(s.config().large_box.mass, 40.0);
}

#[test]
fn unfinished_episodes_say_how_far_they_got_and_whether_they_were_still_delivering() {
    use boxpush_sim::{EpisodeStats, summarize};
    let ep = |success, delivered_frac, length, last_delivery| EpisodeStats {
        success,
        delivered_frac,
        length,
        last_delivery,
        ..EpisodeStats::default()
    };
    let s = summarize(&[
        ep(true, 1.0, 200, 200),
        // Still delivering in the last quarter (300 >= 3/4 of 400).
        ep(false, 0.5, 400, 300),
        // Stuck after an early delivery.
        ep(false, 0.25, 400, 100),
        // Nothing delivered at all.
        ep(false, 0.0, 400, 0),
    ]);
    let u = s.unfinished;
    assert_eq!(u.episodes, 3);
    assert!((u.boxes_left_frac - (0.5 + 0.75 + 1.0) / 3.0).abs() < 1e-6);
    assert!((u.last_delivery_step - 400.0 / 3.0).abs() < 1e-4);
    assert!((u.delivering_at_the_end - 1.0 / 3.0).abs() < 1e-6);
    // Pinned boxes are pooled over every box left: 1 of 2 and 2 of 3 on walls, one in a corner.
    let pinned = |left, wall, corner| EpisodeStats {
        boxes_left: left,
        left_on_wall: wall,
        left_in_corner: corner,
        ..ep(false, 0.5, 400, 100)
    };
    let u = summarize(&[pinned(2, 1, 0), pinned(3, 2, 1), ep(true, 1.0, 100, 100)]).unfinished;
    assert!((u.left_on_wall_frac - 3.0 / 5.0).abs() < 1e-6);
    assert!((u.left_in_corner_frac - 1.0 / 5.0).abs() < 1e-6);
    assert_eq!(u.with_a_pinned_box, 1.0);
    // A real rollout records its deliveries' steps: every delivered episode has one.
    let r = run("warehouse", "heuristic", 20, 3, &[]);
    assert!(r.unfinished.episodes <= 20);
    assert!(r.unfinished.last_delivery_step > 0.0 && r.unfinished.last_delivery_step <= 400.0);
}

/// Delivery times by rank, by hand: three episodes with 2, 1 and 0 deliveries.
#[test]
fn delivery_times_say_when_each_rank_of_delivery_came() {
    use boxpush_sim::{EpisodeStats, summarize};
    let ep = |steps: &[u32]| {
        let mut e = EpisodeStats::default();
        e.delivery_steps[..steps.len()].copy_from_slice(steps);
        e
    };
    let t = summarize(&[ep(&[50, 120]), ep(&[90]), ep(&[])]).delivery_times;
    assert!((t.reached[0] - 2.0 / 3.0).abs() < 1e-6);
    assert!((t.reached[1] - 1.0 / 3.0).abs() < 1e-6);
    assert_eq!(t.reached[2], 0.0);
    assert_eq!(t.mean_step[0], 70.0);
    assert_eq!(t.mean_step[1], 120.0);
    let json = serde_json::to_value(t).unwrap();
    assert_eq!(
        json,
        serde_json::json!([
            {"k": 1, "episodes_frac": t.reached[0], "mean_step": 70.0},
            {"k": 2, "episodes_frac": t.reached[1], "mean_step": 120.0},
        ])
    );
    // A real rollout: ranks are reached by fewer episodes and later, one after another, and
    // the last delivery is the last rank's step.
    let r = run("warehouse", "heuristic", 20, 3, &[]);
    let d = r.delivery_times;
    for k in 1..6 {
        assert!(d.reached[k] <= d.reached[k - 1]);
        if d.reached[k] > 0.0 {
            assert!(d.mean_step[k] > d.mean_step[k - 1] - 1e-3 || d.reached[k] < d.reached[k - 1]);
        }
    }
    assert!(d.reached[0] > 0.0);
}
