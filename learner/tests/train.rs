//! End-to-end tests of the learning core in one process: it learns, it checkpoints and resumes
//! exactly, and it refuses bad data and non-finite updates without touching the weights.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use boxpush_learner::algo::ALL_ALGOS;
use boxpush_learner::checkpoint;
use boxpush_learner::config::TrainConfig;
use boxpush_learner::eval::evaluate;
use boxpush_learner::model::export;
use boxpush_learner::ppo::Learner;
use boxpush_learner::train::{LocalLink, RunOptions, Worker, scenario_for, train_inline};
use boxpush_sim::Trajectory;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("boxpush-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn cfg(scenario: &str, algo: &str, set: &[&str]) -> TrainConfig {
    let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
    TrainConfig::resolve(Some(scenario), Some(algo), None, &set).unwrap()
}

fn collect(
    cfg: &TrainConfig,
    learner: &Learner,
    worker: &mut Worker,
    link: &mut LocalLink,
) -> Vec<Trajectory> {
    link.publish(learner.version, learner.actor_weights().unwrap());
    worker.sync(link).unwrap();
    worker.collect_into(link).unwrap();
    let _ = cfg;
    link.take()
}

#[test]
fn ippo_learns_push_one() {
    let dir = tmp("learn");
    let c = cfg(
        "push-one",
        "ippo",
        &["total_timesteps=800000", "checkpoint_interval=0"],
    );
    let summary = train_inline(
        c,
        &RunOptions {
            run_dir: Some(dir.clone()),
            quiet: true,
            ..RunOptions::default()
        },
    )
    .unwrap();
    let report = evaluate(&dir, 100, true, 7, 16, &[]).unwrap();
    eprintln!("train {summary:?}\neval {report:?}");
    assert!(
        report.success_rate >= 0.9,
        "deterministic success {}",
        report.success_rate
    );
    // The run folder holds the records the issue asks for.
    for f in ["config.json", "metrics.jsonl", "timings.jsonl"] {
        assert!(dir.join(f).is_file(), "{f}");
    }
    let rows = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(rows.lines().last().unwrap()).unwrap();
    for k in [
        "losses/policy_loss",
        "losses/value_loss",
        "losses/entropy",
        "losses/approx_kl",
        "losses/clipfrac",
        "losses/explained_variance",
        "charts/SPS",
        "reward/dist",
    ] {
        assert!(last[k].is_number(), "{k} missing: {last}");
    }
    let timing: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(dir.join("timings.jsonl"))
            .unwrap()
            .lines()
            .last()
            .unwrap(),
    )
    .unwrap();
    for k in [
        "rollout",
        "update_total",
        "forward",
        "backward",
        "optimizer_step",
        "ref_forward",
    ] {
        assert!(timing[k].is_number(), "{k} missing: {timing}");
    }
}

#[test]
fn checkpoint_round_trip_gives_identical_actions_and_updates() {
    let c = cfg("pair-large", "mappo", &["num_envs=8", "num_steps=16"]);
    let (scenario, spec) = scenario_for(&c).unwrap();
    let mut learner = Learner::new(c.clone(), spec.clone()).unwrap();
    let mut worker = Worker::new(&c.rollout(), scenario, 0, "t").unwrap();
    let mut link = LocalLink::default();
    for _ in 0..2 {
        let batch = collect(&c, &learner, &mut worker, &mut link);
        learner.update(&batch).unwrap();
    }
    let dir = tmp("ckpt");
    let path = checkpoint::save(&dir, &learner, 0).unwrap();
    let (mut restored, meta) = checkpoint::restore(&path, spec, None).unwrap();
    assert_eq!(meta.updates, 2);
    assert_eq!(restored.updates, learner.updates);
    let obs = worker.agent().actor().spec().obs_dim * 2 * 3;
    let obs: Vec<f32> = (0..obs)
        .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
        .collect();
    let mut r1 = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
    let mut r2 = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
    assert_eq!(
        learner.model.actor.act(&obs, &mut r1, true).unwrap(),
        restored.model.actor.act(&obs, &mut r2, true).unwrap()
    );
    assert_eq!(
        learner.model.actor.act(&obs, &mut r1, false).unwrap(),
        restored.model.actor.act(&obs, &mut r2, false).unwrap()
    );
    // The optimiser state came back too: one more update on the same batch gives bit-identical
    // weights.
    let batch = collect(&c, &learner, &mut worker, &mut link);
    learner.update(&batch).unwrap();
    restored.update(&batch).unwrap();
    assert_eq!(
        export(&learner.model.varmap, "").unwrap(),
        export(&restored.model.varmap, "").unwrap()
    );
}

#[test]
fn resume_continues_the_update_counter_and_records() {
    let dir = tmp("resume");
    let c = cfg(
        "push-one",
        "ippo",
        &["num_envs=8", "num_steps=16", "checkpoint_interval=1"],
    );
    let opts = RunOptions {
        run_dir: Some(dir.clone()),
        max_updates: Some(3),
        quiet: true,
        ..RunOptions::default()
    };
    assert_eq!(train_inline(c.clone(), &opts).unwrap().updates, 3);
    let s = train_inline(
        c,
        &RunOptions {
            resume: true,
            max_updates: Some(2),
            ..opts
        },
    )
    .unwrap();
    assert_eq!(s.updates, 5);
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let updates: Vec<u64> = rows.iter().map(|r| r["update"].as_u64().unwrap()).collect();
    assert_eq!(updates, vec![1, 2, 3, 4, 5]);
    assert!(rows[4]["global_step"].as_u64().unwrap() > rows[2]["global_step"].as_u64().unwrap());
}

#[test]
fn non_finite_updates_are_refused_and_the_weights_kept() {
    let c = cfg(
        "push-one",
        "ippo",
        // Reward scaling and value normalisation would divide absurd rewards back to unit
        // scale; the refusal path is what this test exercises.
        &[
            "num_envs=4",
            "num_steps=8",
            "max_bad_updates=2",
            "reward_scale=false",
            "value_norm=false",
        ],
    );
    let (scenario, spec) = scenario_for(&c).unwrap();
    let mut learner = Learner::new(c.clone(), spec).unwrap();
    let mut worker = Worker::new(&c.rollout(), scenario, 0, "t").unwrap();
    let mut link = LocalLink::default();
    let mut batch = collect(&c, &learner, &mut worker, &mut link);
    // Finite but absurd rewards overflow the advantages to inf/NaN inside the update.
    let chunk = &mut batch[0];
    for r in chunk
        .rewards
        .iter_mut()
        .chain(chunk.agent_rewards.iter_mut())
    {
        *r = f32::MAX;
    }
    assert!(learner.check(&batch[0]).is_ok());
    let before = export(&learner.model.varmap, "").unwrap();
    let (stats, _) = learner.update(&batch).unwrap();
    assert!(stats.refused.is_some(), "{stats:?}");
    assert_eq!(export(&learner.model.varmap, "").unwrap(), before);
    assert_eq!(learner.updates, 0);
    learner.update(&batch).unwrap();
    // The third refusal in a row exceeds max_bad_updates=2: a clear error, weights still intact.
    let err = learner.update(&batch).err().unwrap().to_string();
    assert!(err.contains("consecutive"), "{err}");
    assert_eq!(export(&learner.model.varmap, "").unwrap(), before);
}

#[test]
fn bad_chunks_are_rejected_with_a_reason() {
    let c = cfg("pair-large", "ippo", &["num_envs=2", "num_steps=4"]);
    let (scenario, spec) = scenario_for(&c).unwrap();
    let learner = Learner::new(c.clone(), spec).unwrap();
    let mut worker = Worker::new(&c.rollout(), scenario, 0, "t").unwrap();
    let mut link = LocalLink::default();
    let good = collect(&c, &learner, &mut worker, &mut link).remove(0);
    assert!(learner.check(&good).is_ok());
    let mut nan = good.clone();
    nan.obs[3] = f32::NAN;
    assert!(learner.check(&nan).unwrap_err().contains("not finite"));
    let mut shape = good.clone();
    shape.obs.pop();
    assert!(learner.check(&shape).unwrap_err().contains("obs has"));
    let mut dims = good;
    dims.obs_dim += 1;
    assert!(learner.check(&dims).unwrap_err().contains("shape mismatch"));
}

#[test]
fn every_algorithm_and_distribution_runs_an_update() {
    for algo in ALL_ALGOS {
        for dist in ["normal", "beta"] {
            let c = cfg(
                "pair-large",
                algo.name(),
                &[
                    "num_envs=4",
                    "num_steps=8",
                    &format!("dist={dist}"),
                    "env.max_steps=20",
                    "group_size=2",
                ],
            );
            let (scenario, spec) = scenario_for(&c).unwrap();
            let mut learner = Learner::new(c.clone(), spec).unwrap();
            let mut worker = Worker::new(&c.rollout(), scenario, 0, "t").unwrap();
            let mut link = LocalLink::default();
            for _ in 0..2 {
                let batch = collect(&c, &learner, &mut worker, &mut link);
                if algo.parts().grouped {
                    // Whole episodes, one per env, all of them valid from t = 0.
                    assert_eq!(batch[0].steps, 20);
                }
                let (stats, _) = learner.update(&batch).unwrap();
                assert!(stats.refused.is_none(), "{algo} {dist}: {stats:?}");
                assert!(
                    stats.policy_loss.is_finite() && stats.entropy.is_finite(),
                    "{algo} {dist}"
                );
            }
            assert_eq!(learner.updates, 2, "{algo} {dist}");
        }
    }
}

#[test]
fn config_errors_name_the_valid_choices() {
    let e = TrainConfig::resolve(None, Some("ppo2"), None, &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("ippo") && e.contains("tgrpo"), "{e}");
    let e = TrainConfig::resolve(None, None, Some("learning_rat = 0.1\n"), &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("learning_rate"), "{e}");
    let e = TrainConfig::resolve(None, None, None, &["dist=gamma".into()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("normal") || e.contains("beta"), "{e}");
    let e = TrainConfig::resolve(Some("nowhere"), None, None, &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("push-one"), "{e}");
    let e = TrainConfig::resolve(None, None, None, &["env.agents=0".into()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("agents"), "{e}");
    // A TOML file and --set compose, --set winning.
    let c = TrainConfig::resolve(
        None,
        None,
        Some("learning_rate = 0.001\n[env]\nmax_steps = 50\n"),
        &["learning_rate=0.002".into()],
    )
    .unwrap();
    assert_eq!(c.learning_rate, 0.002);
    assert_eq!(c.env.max_steps, 50);
}

#[test]
fn a_checkpoint_for_another_scenario_shape_is_refused_clearly() {
    let dir = tmp("mismatch");
    let c = cfg("push-one", "ippo", &["num_envs=2", "num_steps=4"]);
    train_inline(
        c,
        &RunOptions {
            run_dir: Some(dir.clone()),
            max_updates: Some(1),
            quiet: true,
            ..RunOptions::default()
        },
    )
    .unwrap();
    let e = evaluate(&dir, 1, true, 0, 1, &["agents=2".into()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("agents=2") && e.contains("agents=1"), "{e}");
}
