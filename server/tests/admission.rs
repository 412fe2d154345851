//! Admission's content rules on real chunks from a rollout worker: each bad chunk is refused
//! with the reason a peer acts on and a sentence that names what was wrong.
#![allow(clippy::unwrap_used)]

use boxpush_learner::config::TrainConfig;
use boxpush_learner::ppo::Learner;
use boxpush_learner::train::{LocalLink, Worker, scenario_for};
use boxpush_policy::hierarchy::HL_PER_BOX;
use boxpush_server::admission::{ChunkBounds, ChunkRules, RejectReason};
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

fn refused(rules: &ChunkRules, t: &Trajectory, std: Option<&[f32]>) -> (RejectReason, String) {
    let r = rules.check(t, std).unwrap_err();
    (r.reason, r.message)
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

/// A wide honest Normal policy's actions pass (the bound scales with the std of the version
/// that sampled them); the same action under a narrow policy, or one far past any std, is
/// refused; a Beta policy's actions must stay in the box.
#[test]
fn action_bounds_follow_the_behaviour_policys_std() {
    let c = cfg("pair-large", &["rollout.num_envs=2", "rollout.num_steps=4"]);
    let (rules, mut t, learner) = rules_and_chunk(&c);
    let std = learner.action_std().unwrap().unwrap();
    rules.check(&t, Some(&std)).unwrap();
    let spec = &learner.spec;
    // −11.36: what a transport policy of std 2 sampled (refused by a fixed ±10).
    t.actions[0] = -11.36;
    // Refused under std 0.01: the bound is 1 + 10 + 8·0.01 = 11.08 (by hand).
    assert_eq!((spec.low[0], spec.high[0]), (-1.0, 1.0));
    let narrow = vec![0.01; spec.action_dim];
    let (why, msg) = refused(&rules, &t, Some(&narrow));
    assert_eq!(why, RejectReason::Bounds);
    assert!(msg.contains("stds of policy version"), "{msg}");
    assert!(msg.contains("std 0.01"), "{msg}");
    // Accepted under std 0.05: 1 + 10 + 8·0.05 = 11.4.
    let five = vec![0.05; spec.action_dim];
    rules.check(&t, Some(&five)).unwrap();
    let wide = vec![2.0; spec.action_dim];
    rules.check(&t, Some(&wide)).unwrap();
    t.actions[0] = -1e6;
    assert!(rules.check(&t, Some(&wide)).is_err());
    // Without a known std the fixed slack alone applies.
    t.actions[0] = -11.5;
    assert!(rules.check(&t, None).is_err());
    t.actions[0] = -10.9;
    rules.check(&t, None).unwrap();
    // Beta: inside the box up to 1e-3, whatever std is passed.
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
