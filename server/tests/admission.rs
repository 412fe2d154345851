//! Admission's content rules on real chunks from a rollout worker: each bad chunk is refused
//! with the reason a peer acts on and a sentence that names what was wrong.
#![allow(clippy::unwrap_used)]

use boxpush_learner::config::TrainConfig;
use boxpush_learner::ppo::Learner;
use boxpush_learner::train::{LocalLink, Worker, scenario_for};
use boxpush_policy::hierarchy::HL_PER_BOX;
use boxpush_server::admission::{ActionEnvelope, ChunkBounds, ChunkRules, RejectReason};
use boxpush_sim::Trajectory;

fn cfg(scenario: &str, set: &[&str]) -> TrainConfig {
    let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
    TrainConfig::resolve(Some(scenario), None, None, &set).unwrap()
}

/// A fresh learner's rules and one chunk its own worker collected.
fn rules_and_chunk(c: &TrainConfig) -> (ChunkRules, Trajectory, Learner) {
    let (scenario, spec) = scenario_for(c).unwrap();
    let learner = Learner::new(c.clone(), spec.clone()).unwrap();
    let mut worker = Worker::new(&c.rollout(), scenario, 0, "t").unwrap();
    let mut link = LocalLink::default();
    link.publish(learner.version, learner.actor_weights().unwrap());
    worker.sync(&mut link).unwrap();
    worker.collect_into(&mut link).unwrap();
    let t = link.take().remove(0);
    (ChunkRules::new(c, spec, ChunkBounds::default()), t, learner)
}

fn refused(
    rules: &ChunkRules,
    t: &Trajectory,
    env: Option<&ActionEnvelope>,
) -> (RejectReason, String) {
    let r = rules.check(t, env).unwrap_err();
    (r.reason, r.message)
}

/// An envelope of std `sd` and mean bound `m` in every one of `dims` dimensions.
fn envelope(dims: usize, sd: f32, m: f32) -> ActionEnvelope {
    ActionEnvelope {
        std: vec![sd; dims],
        mean_bound: vec![m; dims],
    }
}

#[test]
fn malformed_and_misshapen_chunks_are_refused_with_a_reason() {
    let c = cfg("pair-large", &["rollout.num_envs=2", "rollout.num_steps=4"]);
    let (rules, good, _) = rules_and_chunk(&c);
    rules.check(&good, None).unwrap();
    let mut nan = good.clone();
    nan.obs[3] = f32::NAN;
    let (why, msg) = refused(&rules, &nan, None);
    assert_eq!(why, RejectReason::Malformed);
    assert!(msg.contains("obs[3] is not finite"), "{msg}");
    let mut short = good.clone();
    short.obs.pop();
    let (why, msg) = refused(&rules, &short, None);
    assert_eq!(why, RejectReason::Malformed);
    assert!(msg.contains("obs has"), "{msg}");
    let mut empty = good.clone();
    empty.steps = 0;
    (empty.obs, empty.state, empty.actions, empty.logp) = Default::default();
    (
        empty.rewards,
        empty.terminated,
        empty.truncated,
        empty.valid,
    ) = Default::default();
    empty.agent_rewards.clear();
    assert_eq!(refused(&rules, &empty, None).0, RejectReason::Malformed);
    let mut dims = good.clone();
    dims.obs_dim += 1;
    dims.obs = vec![0.0; dims.steps * dims.envs * dims.agents * dims.obs_dim];
    dims.last_obs = vec![0.0; dims.envs * dims.agents * dims.obs_dim];
    let (why, msg) = refused(&rules, &dims, None);
    assert_eq!(why, RejectReason::Shape);
    assert!(msg.contains("shape mismatch"), "{msg}");
    let mut huge = good;
    huge.rewards[0] = 1e6;
    let (why, msg) = refused(&rules, &huge, None);
    assert_eq!(why, RejectReason::Bounds);
    assert!(msg.contains("rewards[0]"), "{msg}");
}

/// A learned high level trained on the task reward refuses a chunk whose decisions carry none;
/// a run paid with the team reward does not ask for it.
#[test]
fn a_learned_high_levels_chunk_must_carry_the_reward_it_trains_on() {
    let set = [
        "rollout.num_envs=2",
        "rollout.num_steps=8",
        "hierarchy.kind=learned",
    ];
    let c = cfg("warehouse", &set);
    let (rules, good, _) = rules_and_chunk(&c);
    assert!(!good.high.rows.is_empty(), "the chunk holds decisions");
    rules.check(&good, None).unwrap();
    let mut none = good;
    none.high.rewards.clear();
    let (why, msg) = refused(&rules, &none, None);
    assert_eq!(why, RejectReason::Shape);
    assert!(
        msg.contains("high.rewards") && msg.contains("task"),
        "{msg}"
    );
    let team = cfg(
        "warehouse",
        &[set[0], set[1], set[2], "hierarchy.high_reward=team"],
    );
    let (team_rules, _, _) = rules_and_chunk(&team);
    team_rules.check(&none, None).unwrap();
    // Paid per robot: the chunk must carry each robot's share, in its full [T, E, N] shape,
    // finite and within the reward bound.
    let target = cfg(
        "warehouse",
        &[set[0], set[1], set[2], "hierarchy.high_reward=target"],
    );
    let (target_rules, good, _) = rules_and_chunk(&target);
    assert_eq!(good.high.robot_rewards.len(), 8 * 2 * good.agents);
    target_rules.check(&good, None).unwrap();
    let mut none = good.clone();
    none.high.robot_rewards.clear();
    let (why, msg) = refused(&target_rules, &none, None);
    assert_eq!(why, RejectReason::Shape);
    assert!(
        msg.contains("high.robot_rewards") && msg.contains("target"),
        "{msg}"
    );
    rules.check(&none, None).unwrap();
    let mut short = good.clone();
    short.high.robot_rewards.pop();
    let (why, msg) = refused(&target_rules, &short, None);
    assert_eq!(why, RejectReason::Malformed);
    assert!(msg.contains("high.robot_rewards has"), "{msg}");
    let mut nan = good.clone();
    nan.high.robot_rewards[3] = f32::NAN;
    let (why, msg) = refused(&target_rules, &nan, None);
    assert_eq!(why, RejectReason::Malformed);
    assert!(msg.contains("high.robot_rewards[3]"), "{msg}");
    let mut huge = good;
    huge.high.robot_rewards[0] = 1e6;
    let (why, msg) = refused(&target_rules, &huge, None);
    assert_eq!(why, RejectReason::Bounds);
    assert!(msg.contains("high.robot_rewards"), "{msg}");
}

/// With a teacher, a chunk without its choices, with a teacher choice that is no choice, or
/// one the decision could not pick, is refused; without a teacher none is asked for.
#[test]
fn a_teachers_choices_are_required_and_checked() {
    let set = [
        "rollout.num_envs=2",
        "rollout.num_steps=64",
        "hierarchy.kind=learned",
        "hierarchy.decide_every=4",
        "hierarchy.teacher_coef=1",
    ];
    let c = cfg("warehouse", &set);
    let (rules, good, _) = rules_and_chunk(&c);
    let h = &good.high;
    assert_eq!(h.teacher.len(), h.actions.len());
    rules.check(&good, None).unwrap();
    let mut none = good.clone();
    none.high.teacher.clear();
    let (why, msg) = refused(&rules, &none, None);
    assert_eq!(why, RejectReason::Shape);
    assert!(
        msg.contains("high.teacher") && msg.contains("teacher_coef"),
        "{msg}"
    );
    let mut far = good.clone();
    far.high.teacher[0] = 99.0;
    let (why, msg) = refused(&rules, &far, None);
    assert_eq!(why, RejectReason::Bounds);
    assert!(msg.contains("high.teacher[0]"), "{msg}");
    // A box the first decision's observation marks as not choosable.
    let boxes = c.env.small_boxes + c.env.large_boxes;
    let own = h.dim - boxes * HL_PER_BOX;
    let mut hidden = good.clone();
    hidden.high.obs[own] = 0.0;
    hidden.high.teacher[0] = 0.0;
    let (_, msg) = refused(&rules, &hidden, None);
    assert!(msg.contains("not choosable"), "{msg}");
    let off = cfg(
        "warehouse",
        &[set[0], set[1], set[2], set[3], "hierarchy.teacher_coef=0"],
    );
    let (off_rules, _, _) = rules_and_chunk(&off);
    off_rules.check(&none, None).unwrap();
}

/// A Normal chunk's actions may leave the box by the slack or to the behaviour policy's
/// mean bound, plus 8 of its stds (what a transport policy of std 2 samples is accepted under
/// the std that sampled it, and so is a drifted mean's); the same action under a narrow policy
/// with no drift, or one far past any std, is refused; a Beta policy's actions must stay in
/// the box.
#[test]
fn action_bounds_follow_the_behaviour_policys_std_and_mean() {
    let c = cfg("pair-large", &["rollout.num_envs=2", "rollout.num_steps=4"]);
    let (rules, mut t, learner) = rules_and_chunk(&c);
    let std = learner.action_std().unwrap().unwrap();
    let mean_bound = learner.model.actor.mean_bound().unwrap().unwrap();
    let own = ActionEnvelope { std, mean_bound };
    rules.check(&t, Some(&own)).unwrap();
    let spec = &learner.spec;
    let a = spec.action_dim;
    // −11.36: what a transport policy of std 2 sampled (refused by a fixed ±10).
    t.actions[0] = -11.36;
    // Refused under std 0.01: the bound is 1 + 10 + 8·0.01 = 11.08 (by hand).
    assert_eq!((spec.low[0], spec.high[0]), (-1.0, 1.0));
    let (why, msg) = refused(&rules, &t, Some(&envelope(a, 0.01, 0.0)));
    assert_eq!(why, RejectReason::Bounds);
    assert!(msg.contains("stds of it (std 0.01)"), "{msg}");
    assert!(msg.contains("[-11.08, 11.08]"), "{msg}");
    // Accepted under std 0.05: 1 + 10 + 8·0.05 = 11.4.
    rules.check(&t, Some(&envelope(a, 0.05, 0.0))).unwrap();
    let wide = envelope(a, 2.0, 0.0);
    rules.check(&t, Some(&wide)).unwrap();
    t.actions[0] = -1e6;
    assert!(rules.check(&t, Some(&wide)).is_err());
    // A mean drifted to ±14 at std 0.37 (what a 60-minute pair-large run reached): its samples
    // near ±14.5 are honest. Refused by the box and slack alone (1 + 10 + 8·0.37 = 13.96),
    // accepted under the version's mean bound of 14 (14 + 2.96 = 16.96); not at 17.
    t.actions[0] = 14.5;
    assert!(rules.check(&t, Some(&envelope(a, 0.37, 0.0))).is_err());
    rules.check(&t, Some(&envelope(a, 0.37, 14.0))).unwrap();
    t.actions[0] = -16.9;
    rules.check(&t, Some(&envelope(a, 0.37, 14.0))).unwrap();
    t.actions[0] = 17.0;
    let (_, msg) = refused(&rules, &t, Some(&envelope(a, 0.37, 14.0)));
    assert!(msg.contains("mean bound 14"), "{msg}");
    // Without a known envelope the fixed slack alone applies.
    t.actions[0] = -11.5;
    assert!(rules.check(&t, None).is_err());
    t.actions[0] = -10.9;
    rules.check(&t, None).unwrap();
    // Beta: inside the box up to 1e-3, whatever envelope is passed.
    let beta = cfg(
        "pair-large",
        &[
            "rollout.num_envs=2",
            "rollout.num_steps=4",
            "model.dist=beta",
        ],
    );
    let beta_rules = ChunkRules::new(&beta, spec.clone(), ChunkBounds::default());
    t.actions[0] = spec.low[0] - 0.01;
    assert!(beta_rules.check(&t, Some(&wide)).is_err());
}

/// The mean bound holds for every observation, however large (the head reads `tanh`
/// features), and is the head's Σ_j |W_gjd| + |b_gd|, maximised over groups, by hand: for a
/// shared MLP (mappo) and per-robot graph networks (hetgppo), with their head scaled up so
/// the bound is far from the box.
#[test]
fn the_mean_bound_holds_for_every_observation() {
    for (algo, head) in [("mappo", "actor.mlp.l2"), ("hetgppo", "actor.head.l0")] {
        let c = TrainConfig::resolve(Some("pair-large"), Some(algo.parse().unwrap()), None, &[])
            .unwrap();
        let (_, spec) = scenario_for(&c).unwrap();
        let learner = Learner::new(c.clone(), spec.clone()).unwrap();
        let (w, b) = {
            let data = learner.model.varmap.data().lock().unwrap();
            let (w, b) = (
                &data[&format!("{head}.weight")],
                &data[&format!("{head}.bias")],
            );
            w.set(&(w.as_tensor() * 300.0).unwrap()).unwrap();
            let ones = b.as_tensor().ones_like().unwrap();
            b.set(&(ones * 0.5).unwrap()).unwrap();
            (
                w.as_tensor().to_vec3::<f32>().unwrap(),
                b.as_tensor().to_vec3::<f32>().unwrap(),
            )
        };
        let got = learner.model.actor.mean_bound().unwrap().unwrap();
        assert_eq!(got.len(), spec.action_dim);
        for (d, &g) in got.iter().enumerate() {
            let want = (0..w.len())
                .map(|grp| w[grp].iter().map(|row| row[d].abs()).sum::<f32>() + b[grp][0][d].abs())
                .fold(f32::MIN, f32::max);
            assert!(
                (g - want).abs() <= 1e-4 * want,
                "{algo} dim {d}: {g} vs {want}"
            );
            assert!(
                g > 5.0,
                "{algo}: the scaled head's bound {g} should be far past the box"
            );
        }
        // Observations of every size: no mean passes the bound.
        let n = spec.agents * spec.obs_dim;
        let mut seen = 0f32;
        for (i, scale) in [0.1f32, 1.0, 10.0, 1e3].iter().enumerate() {
            let obs: Vec<f32> = (0..64 * n)
                .map(|k| scale * (((k * 7919 + i * 104_729) % 2001) as f32 / 1000.0 - 1.0))
                .collect();
            let (mean, _) = learner.model.actor.dist_params(&obs).unwrap();
            for (k, m) in mean.iter().enumerate() {
                let d = k % spec.action_dim;
                assert!(
                    m.abs() <= got[d] * (1.0 + 1e-5),
                    "{algo}: |{m}| > {}",
                    got[d]
                );
                seen = seen.max(m.abs() / got[d]);
            }
        }
        assert!(seen > 0.05, "{algo}: means reach {seen} of the bound");
    }
}

#[test]
fn every_reason_has_its_own_label_and_wire_value() {
    let labels: std::collections::HashSet<_> =
        RejectReason::ALL.iter().map(|r| r.label()).collect();
    let wire: std::collections::HashSet<_> =
        RejectReason::ALL.iter().map(|r| r.wire() as i32).collect();
    assert_eq!(labels.len(), RejectReason::ALL.len());
    assert_eq!(wire.len(), RejectReason::ALL.len());
    assert!(!wire.contains(&0), "0 means accepted");
}

/// A learned level that chooses waypoints (warehouse-clutter) sends box-major choices, two
/// routes per box: a worker's chunk passes; a choice past the last is no choice; a second
/// route that the decision's observation marks as not open (it is the first route) is
/// refused.
#[test]
fn a_route_choice_must_be_one_the_decision_could_make() {
    use boxpush_policy::hierarchy::{ROUTES, hl_field};
    let c = cfg(
        "warehouse-clutter",
        &[
            "rollout.num_envs=2",
            "rollout.num_steps=16",
            "hierarchy.kind=learned",
            "hierarchy.choose_waypoints=true",
            "hierarchy.decide_every=4",
        ],
    );
    let (rules, good, _) = rules_and_chunk(&c);
    rules.check(&good, None).unwrap();
    let boxes = c.env.small_boxes + c.env.large_boxes;
    let h = &good.high;
    let own = h.dim - boxes * hl_field::WITH_ROUTES;
    assert!(h.actions.iter().all(|&a| (a as usize) <= boxes * ROUTES));
    let mut past = good.clone();
    past.high.actions[0] = (boxes * ROUTES + 1) as f32;
    let (why, msg) = refused(&rules, &past, None);
    assert_eq!(why, RejectReason::Bounds);
    assert!(msg.contains("high.actions[0]"), "{msg}");
    let mut closed = good.clone();
    closed.high.obs[own + hl_field::ALT_OPEN] = 0.0;
    closed.high.actions[0] = 1.0;
    let (_, msg) = refused(&rules, &closed, None);
    assert!(msg.contains("not choosable"), "{msg}");
    // Its first route stays choosable.
    closed.high.obs[own] = 1.0;
    closed.high.actions[0] = 0.0;
    let lp = closed.high.logp[0];
    assert!(lp <= 0.0);
    rules.check(&closed, None).unwrap();
}
