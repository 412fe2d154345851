//! End-to-end tests of the learning core in one process: it learns, it checkpoints and resumes
//! exactly, and it refuses non-finite updates without touching the weights. (The rules a chunk
//! from the wire must pass are the server's admission, tested there.)
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use boxpush_learner::algo::ALL_ALGOS;
use boxpush_learner::checkpoint;
use boxpush_learner::config::TrainConfig;
use boxpush_learner::eval::evaluate;
use boxpush_learner::ppo::Learner;
use boxpush_learner::train::{LocalLink, RunOptions, Worker, scenario_for, train_inline};
use boxpush_policy::model::export;
use boxpush_sim::Trajectory;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("boxpush-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn cfg(scenario: &str, algo: &str, set: &[&str]) -> TrainConfig {
    let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
    TrainConfig::resolve(Some(scenario), Some(algo.parse().unwrap()), None, &set).unwrap()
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
        &["run.total_timesteps=800000", "run.checkpoint_interval=0"],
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
    let c = cfg(
        "pair-large",
        "mappo",
        &["rollout.num_envs=8", "rollout.num_steps=16"],
    );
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
        &[
            "rollout.num_envs=8",
            "rollout.num_steps=16",
            "run.checkpoint_interval=1",
        ],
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
            "rollout.num_envs=4",
            "rollout.num_steps=8",
            "run.max_bad_updates=2",
            "ppo.reward_scale=false",
            "ppo.value_norm=false",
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
    let before = export(&learner.model.varmap, "").unwrap();
    let (stats, _) = learner.update(&batch).unwrap();
    assert!(stats.refused.is_some(), "{stats:?}");
    assert_eq!(export(&learner.model.varmap, "").unwrap(), before);
    assert_eq!(learner.updates, 0);
    learner.update(&batch).unwrap();
    // The third refusal in a row exceeds run.max_bad_updates=2: a clear error, weights still intact.
    let err = learner.update(&batch).err().unwrap().to_string();
    assert!(err.contains("consecutive"), "{err}");
    assert_eq!(export(&learner.model.varmap, "").unwrap(), before);
}

/// A run paid with the team reward does not need the task reward's array: the update trains
/// on a chunk whose decisions carry none. `hierarchy.lr_scale` scales the high level's step.
#[test]
fn a_team_paid_high_level_trains_without_the_task_reward() {
    let set = [
        "rollout.num_envs=2",
        "rollout.num_steps=8",
        "hierarchy.kind=learned",
    ];
    let c = cfg("warehouse", "ippo", &set);
    let (scenario, spec) = scenario_for(&c).unwrap();
    let learner = Learner::new(c.clone(), spec.clone()).unwrap();
    let mut worker = Worker::new(&c.rollout(), scenario, 0, "t").unwrap();
    let mut link = LocalLink::default();
    let good = collect(&c, &learner, &mut worker, &mut link).remove(0);
    assert!(!good.high.rows.is_empty(), "the chunk holds decisions");
    assert_eq!(good.high.rewards.len(), good.rewards.len());
    let good_len = good.rewards.len();
    let mut none = good;
    none.high.rewards.clear();
    let team = cfg(
        "warehouse",
        "ippo",
        &[set[0], set[1], set[2], "hierarchy.high_reward=team"],
    );
    let mut team_learner = Learner::new(team, spec.clone()).unwrap();
    let (s, _) = team_learner.update(&[none.clone()]).unwrap();
    assert!(s.refused.is_none() && s.high.unwrap().decisions > 0);
    // Paid per robot, the update trains on each robot's share, which every chunk carries.
    let target = cfg(
        "warehouse",
        "ippo",
        &[set[0], set[1], set[2], "hierarchy.high_reward=target"],
    );
    assert_eq!(none.high.robot_rewards.len(), good_len * none.agents);
    let mut target_learner = Learner::new(target, spec.clone()).unwrap();
    let (s, _) = target_learner.update(std::slice::from_ref(&none)).unwrap();
    assert!(s.refused.is_none() && s.high.unwrap().decisions > 0);
    // `hierarchy.lr_scale` sets the high level's step as a multiple of the low level's.
    let scaled = cfg(
        "warehouse",
        "ippo",
        &[
            set[0],
            set[1],
            set[2],
            "hierarchy.high_reward=target",
            "hierarchy.lr_scale=0.25",
        ],
    );
    let mut scaled_learner = Learner::new(scaled, spec).unwrap();
    let (s, _) = scaled_learner.update(&[none]).unwrap();
    let high = s.high.expect("the high level updated");
    assert!(s.learning_rate > 0.0);
    assert!(
        (high.learning_rate - 0.25 * s.learning_rate).abs() < 1e-12,
        "{} against {}",
        high.learning_rate,
        s.learning_rate
    );
}

/// With a teacher (`hierarchy.teacher_coef`), every decision carries the scripted assigner's
/// choices, and the imitation term pulls the high level toward the teacher: on a batch whose
/// task reward is 0 everywhere, updates raise the policy's probability of the teacher's
/// choices and lower the cross-entropy the stats report.
#[test]
fn a_teacher_is_carried_and_imitated() {
    let set = [
        "rollout.num_envs=2",
        "rollout.num_steps=64",
        "hierarchy.kind=learned",
        "hierarchy.decide_every=4",
        "hierarchy.teacher_coef=1",
        "ppo.update_epochs=4",
    ];
    let c = cfg("warehouse", "ippo", &set);
    let (scenario, spec) = scenario_for(&c).unwrap();
    let mut learner = Learner::new(c.clone(), spec.clone()).unwrap();
    let mut worker = Worker::new(&c.rollout(), scenario, 0, "t").unwrap();
    let mut link = LocalLink::default();
    let good = collect(&c, &learner, &mut worker, &mut link).remove(0);
    let h = &good.high;
    assert!(!h.rows.is_empty(), "the chunk holds decisions");
    assert_eq!(h.teacher.len(), h.actions.len());
    // Imitation alone: no task reward, so the surrogate has nothing to say.
    let mut quiet = good.clone();
    quiet.high.rewards.iter_mut().for_each(|r| *r = 0.0);
    let prob = |l: &Learner| {
        let high = l.high.as_ref().unwrap();
        let q = &quiet.high;
        let d = high
            .actor
            .dist(&candle_core::Tensor::new(q.obs.as_slice(), &candle_core::Device::Cpu).unwrap())
            .unwrap();
        let t = candle_core::Tensor::new(q.teacher.as_slice(), &candle_core::Device::Cpu)
            .unwrap()
            .reshape((q.teacher.len(), 1))
            .unwrap();
        d.log_prob(&t)
            .unwrap()
            .exp()
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let before = prob(&learner);
    let mut ce = Vec::new();
    for _ in 0..5 {
        let (s, _) = learner.update(std::slice::from_ref(&quiet)).unwrap();
        let lr = s.learning_rate;
        let hs = s.high.unwrap();
        // Both levels step at the one annealed rate.
        assert_eq!(hs.learning_rate, lr, "{hs:?}");
        assert!(hs.teacher_coef > 0.0 && hs.teacher_coef <= 1.0, "{hs:?}");
        assert!((0.0..=1.0).contains(&hs.teacher_agree), "{hs:?}");
        ce.push(hs.teacher_ce);
    }
    let after = prob(&learner);
    assert!(after > before + 0.05, "P(teacher) {before} → {after}");
    assert!(ce[4] < ce[0], "cross-entropy did not fall: {ce:?}");
    // Off, actors send no teacher and the learner asks for none.
    let off = cfg(
        "warehouse",
        "ippo",
        &[set[0], set[1], set[2], set[3], "hierarchy.teacher_coef=0"],
    );
    assert_eq!(off.hierarchy.teacher_weight(), 0.0);
    let off_learner = Learner::new(off.clone(), spec).unwrap();
    let mut w = Worker::new(&off.rollout(), scenario_for(&off).unwrap().0, 0, "t").unwrap();
    let plain = collect(&off, &off_learner, &mut w, &mut link).remove(0);
    assert!(plain.high.teacher.is_empty());
}

/// The std admission bounds a Normal chunk's actions by is the policy's own: exp of its
/// log-std per dimension; a Beta policy has none.
#[test]
fn the_action_std_is_the_normal_policys_own() {
    let c = cfg(
        "pair-large",
        "ippo",
        &["rollout.num_envs=2", "rollout.num_steps=4"],
    );
    let (_, spec) = scenario_for(&c).unwrap();
    let learner = Learner::new(c, spec.clone()).unwrap();
    let std = learner.action_std().unwrap().unwrap();
    assert_eq!(std.len(), spec.action_dim);
    for s in &std {
        assert!((s - (-0.5f32).exp()).abs() < 1e-6, "{s}");
    }
    let beta = cfg("pair-large", "ippo", &["model.dist=beta"]);
    let beta_learner = Learner::new(beta, spec).unwrap();
    assert!(beta_learner.action_std().unwrap().is_none());
}

/// `max_log_std` caps the Normal's log-std wherever the policy uses it: sampling, log-probs,
/// entropy and the std ingest bounds actions by; a config outside [init_log_std, 20] is refused.
#[test]
fn the_log_std_cap_binds_wherever_the_policy_uses_it() {
    use candle_core::{Device, Tensor};
    let c = cfg("pair-large", "ippo", &["model.max_log_std=0.0"]);
    let (_, spec) = scenario_for(&c).unwrap();
    let learner = Learner::new(c.clone(), spec.clone()).unwrap();
    let var = boxpush_policy::model::named_vars(&learner.model.varmap, "actor.log_std")
        .remove(0)
        .1;
    // The parameter grows past the cap (as an entropy bonus makes it do)...
    var.set(&Tensor::new(&[3.0f32, -2.0], &Device::Cpu).unwrap())
        .unwrap();
    // ...the policy's std stays at e^0 = 1 in the capped dimension.
    let std = learner.action_std().unwrap().unwrap();
    assert!((std[0] - 1.0).abs() < 1e-6 && (std[1] - (-2.0f32).exp()).abs() < 1e-6);
    let obs = Tensor::zeros(
        spec.agents * spec.obs_dim,
        candle_core::DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    let actor = &learner.model.actor;
    let d = actor.dist(&actor.inputs(&obs).unwrap()).unwrap();
    // Entropy of N(μ, diag(1, e^-2)) by hand: Σ (½ + ½ ln 2π + log σ) = 2.8379 − 2.
    let h: Vec<f32> = d.entropy().unwrap().to_vec1().unwrap();
    assert_eq!(h.len(), spec.agents);
    for x in &h {
        assert!(
            (x - (2.0 * (0.5 + 0.918_938_5) - 2.0)).abs() < 1e-4,
            "{h:?}"
        );
    }
    // An update projects the parameter back under the cap (left above it, it would get no
    // gradient and pin the std at the cap for good); entries below it move freely.
    let mut learner = learner;
    let (scenario, _) = scenario_for(&c).unwrap();
    let mut worker = Worker::new(&c.rollout(), scenario, 0, "t").unwrap();
    let mut link = LocalLink::default();
    let batch = collect(&c, &learner, &mut worker, &mut link);
    let (stats, _) = learner.update(&batch).unwrap();
    assert!(stats.refused.is_none(), "{stats:?}");
    let ls: Vec<f32> = var.as_tensor().to_vec1().unwrap();
    assert!(ls[0] <= 0.0 && ls[0] > -0.1, "{ls:?}");
    assert!((ls[1] + 2.0).abs() < 0.1 && ls[1] != -2.0, "{ls:?}");
    // Out-of-range caps are refused when the config is loaded.
    for bad in ["model.max_log_std=-1.0", "model.max_log_std=21.0"] {
        let set = vec![bad.to_string()];
        let e = boxpush_learner::config::TrainConfig::resolve(Some("pair-large"), None, None, &set)
            .unwrap_err();
        assert!(e.to_string().contains("max_log_std"), "{e}");
    }
}

#[test]
fn every_algorithm_and_distribution_runs_an_update() {
    for algo in ALL_ALGOS {
        for dist in ["normal", "beta"] {
            let c = cfg(
                "pair-large",
                algo.name(),
                &[
                    "rollout.num_envs=4",
                    "rollout.num_steps=8",
                    &format!("model.dist={dist}"),
                    "env.max_steps=20",
                    "rollout.group_size=2",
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
    let e = TrainConfig::resolve(None, None, None, &["algo=ppo2".into()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("ippo") && e.contains("tgrpo"), "{e}");
    let e = TrainConfig::resolve(
        None,
        None,
        Some(("t.toml", "[ppo]\nlearning_rat = 0.1\n")),
        &[],
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("learning_rate"), "{e}");
    let e = TrainConfig::resolve(None, None, None, &["model.dist=gamma".into()])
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
    // A value of the wrong type names its key, from --set and from a file alike.
    let e = TrainConfig::resolve(None, None, None, &["env.arena.width=wide".into()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("`env.arena.width`") && e.contains("wide"), "{e}");
    let e = TrainConfig::resolve(
        None,
        None,
        Some(("t.toml", "[ppo]\nlearning_rate = \"fast\"\n")),
        &[],
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("`ppo.learning_rate`"), "{e}");
    // A TOML file and --set compose, --set winning; a file's old flat key still works.
    let c = TrainConfig::resolve(
        None,
        None,
        Some(("t.toml", "learning_rate = 0.001\n[env]\nmax_steps = 50\n")),
        &["ppo.learning_rate=0.002".into()],
    )
    .unwrap();
    assert_eq!(c.ppo.learning_rate, 0.002);
    assert_eq!(c.env.max_steps, 50);
    let c = TrainConfig::resolve(
        None,
        None,
        Some(("t.toml", "[ppo]\nlearning_rate = 0.001\n")),
        &[],
    )
    .unwrap();
    assert_eq!(c.ppo.learning_rate, 0.001);
}

#[test]
fn a_checkpoint_for_another_scenario_shape_is_refused_clearly() {
    let dir = tmp("mismatch");
    let c = cfg(
        "push-one",
        "ippo",
        &["rollout.num_envs=2", "rollout.num_steps=4"],
    );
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

fn train_small(dir: &std::path::Path, c: TrainConfig) -> boxpush_learner::train::TrainSummary {
    train_inline(
        c,
        &RunOptions {
            run_dir: Some(dir.to_path_buf()),
            quiet: true,
            ..RunOptions::default()
        },
    )
    .unwrap()
}

const SMALL: [&str; 3] = [
    "rollout.num_envs=4",
    "rollout.num_steps=32",
    "run.checkpoint_interval=0",
];

#[test]
fn init_from_copies_every_matching_tensor_and_is_recorded() {
    let a = tmp("init-a");
    let mut set = SMALL.to_vec();
    set.push("run.total_timesteps=1024");
    train_small(&a, cfg("push-one", "ippo", &set));
    let from = format!(
        "run.init_from={}",
        serde_json::to_string(a.to_str().unwrap()).unwrap()
    );
    let mut set_b = SMALL.to_vec();
    set_b.push(&from);
    set_b.push("seed=9");
    let c = cfg("push-one", "ippo", &set_b);
    let (learner, _) = boxpush_learner::train::make_learner(&c, &RunOptions::default()).unwrap();
    assert_eq!(learner.updates, 0, "a warm start is a new run");
    let path = checkpoint::resolve(&a).unwrap();
    let (_, saved) = checkpoint::load(&path).unwrap();
    let mut compared = 0;
    for (name, var) in learner.model.named_vars() {
        if boxpush_policy::model::is_buffer(&name) {
            continue;
        }
        let want = saved
            .get(&name)
            .unwrap_or_else(|| panic!("{name} not in checkpoint"));
        let got: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let want: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(got, want, "{name} was not copied");
        compared += 1;
    }
    assert!(compared >= 4, "{compared} tensors");
    // A fresh learner with another seed differs, so the equality above is the warm start's.
    let fresh = cfg("push-one", "ippo", &["seed=9"]);
    let (l2, _) = boxpush_learner::train::make_learner(&fresh, &RunOptions::default()).unwrap();
    let (n0, v0) = &l2.model.named_vars()[0];
    let w0: Vec<f32> = v0.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
    let s0: Vec<f32> = saved[n0].flatten_all().unwrap().to_vec1().unwrap();
    assert_ne!(w0, s0);
    // The run records where it started from.
    let b = tmp("init-b");
    let mut set_run = set_b.clone();
    set_run.push("run.total_timesteps=256");
    train_small(&b, cfg("push-one", "ippo", &set_run));
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(b.join("config.json")).unwrap()).unwrap();
    assert_eq!(rec["config"]["run"]["init_from"], a.to_str().unwrap());
}

#[test]
fn curriculum_stages_advance_on_their_threshold_and_are_recorded() {
    let toml = r#"
stats_window = 4
[[curriculum]]
name = "near"
set = ["min_goal_distance=0.3"]
advance_at = 0.0
[[curriculum]]
name = "all"
set = []
advance_at = 1.0
"#;
    let set: Vec<String> = SMALL
        .iter()
        .map(|s| s.to_string())
        .chain(["run.total_timesteps=8192".to_string()])
        .collect();
    let c = TrainConfig::resolve(
        Some("push-one"),
        None,
        Some(("curriculum.toml", toml)),
        &set,
    )
    .unwrap();
    let dir = tmp("curriculum");
    train_small(&dir, c);
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let stages: Vec<u64> = rows
        .iter()
        .map(|r| r["curriculum/stage"].as_u64().unwrap())
        .collect();
    assert_eq!(stages[0], 0);
    assert_eq!(
        *stages.last().unwrap(),
        1,
        "passes stage 0 (threshold 0) and stays in stage 1 (every box of every episode)"
    );
    assert!(
        stages.windows(2).all(|w| w[1] >= w[0]),
        "stages only advance"
    );
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    assert_eq!(rec["config"]["curriculum"][0]["name"], "near");
    // A stage whose overrides are not scenario keys is refused when the config is loaded.
    let bad = toml.replace("min_goal_distance=0.3", "no_such_key=1");
    let e = TrainConfig::resolve(
        Some("push-one"),
        None,
        Some(("curriculum.toml", &bad)),
        &set,
    );
    assert!(
        e.is_err(),
        "a bad stage override must be rejected at load time"
    );
}

#[test]
fn the_learned_hierarchy_trains_its_high_level_and_evaluates_as_one_policy() {
    // Each robot's own draw, and the joint decision.
    for joint in [false, true] {
        let dir = tmp(&format!("learned-hl-{joint}"));
        let mut set = SMALL.to_vec();
        set.push("run.total_timesteps=512");
        set.push("hierarchy.kind=learned");
        let j = format!("hierarchy.joint={joint}");
        set.push(&j);
        let c = cfg("warehouse", "ippo", &set);
        assert_eq!(c.hierarchy.joint, Some(joint));
        train_small(&dir, c);
        let rows = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        let last: serde_json::Value = serde_json::from_str(rows.lines().last().unwrap()).unwrap();
        assert!(last["high/decisions"].as_f64().unwrap() > 0.0, "{last}");
        for k in ["high/entropy", "high/policy_loss", "high/value_loss"] {
            assert!(last[k].as_f64().unwrap().is_finite(), "{k}: {last}");
        }
        let forced = last["high/forced_frac"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&forced), "{last}");
        if joint {
            assert_eq!(forced, 0.0, "the solver pairs robots; nothing is forced");
        }
        let r = evaluate(&dir, 2, true, 0, 2, &[]).unwrap();
        assert_eq!(r.episodes, 2);
        assert!(r.boxes_delivered_frac.is_finite());
        if joint {
            // A checkpoint from before the key (here: the key removed) was trained with
            // per-robot draws, and loads as such.
            let ck = checkpoint::resolve(&dir).unwrap();
            let js = ck.with_extension("json");
            let mut v: serde_json::Value =
                serde_json::from_slice(&std::fs::read(&js).unwrap()).unwrap();
            assert_eq!(v["config"]["hierarchy"]["joint"], true);
            v["config"]["hierarchy"]
                .as_object_mut()
                .unwrap()
                .remove("joint");
            assert_eq!(v["config"]["hierarchy"]["teacher_coef"], 1.0);
            v["config"]["hierarchy"]
                .as_object_mut()
                .unwrap()
                .remove("teacher_coef");
            std::fs::write(&js, serde_json::to_vec(&v).unwrap()).unwrap();
            let (meta, _) = checkpoint::load(&ck).unwrap();
            assert_eq!(meta.config.hierarchy.joint, Some(false));
            assert_eq!(meta.config.hierarchy.teacher_weight(), 0.0);
        }
    }
}

#[test]
fn a_wall_time_budget_ends_the_run_with_a_checkpoint() {
    let dir = tmp("wall");
    let mut set = SMALL.to_vec();
    set.push("run.total_timesteps=1000000000");
    set.push("run.max_wall_secs=1.5");
    let s = train_small(&dir, cfg("push-one", "ippo", &set));
    assert!(s.env_steps < 1_000_000_000);
    assert!(s.wall_s >= 1.5, "stopped before its budget: {}", s.wall_s);
    assert!(checkpoint::resolve(&dir).is_ok(), "no final checkpoint");
    let rows = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(rows.lines().last().unwrap()).unwrap();
    assert!(last["time/wall_s"].as_f64().unwrap() >= 1.4, "{last}");
    let e = TrainConfig::resolve(
        Some("push-one"),
        None,
        None,
        &["run.max_wall_secs=-1".into()],
    );
    assert!(e.unwrap_err().to_string().contains("max_wall_secs"));
}

#[test]
fn warehouse_defaults_are_the_documented_ones() {
    let c = cfg("warehouse", "ippo", &[]);
    assert_eq!(c.model.dist, boxpush_policy::dist::DistKind::Beta);
    assert_eq!(
        c.hierarchy.kind,
        boxpush_policy::hierarchy::HierarchyKind::Scripted
    );
    assert_eq!(c.env.reward.credit, boxpush_sim::config::Credit::Target);
    assert!(c.ppo.anneal_lr, "the warehouse anneals its learning rate");
    // Each kind of high level re-decides at its own period unless told otherwise, and the
    // resolved config records the number (docs/results.md, "decision period").
    assert_eq!(c.hierarchy.decide_every, Some(25));
    // A learned level starting from the scripted prior decides on the scripted period; the
    // network alone, every 100 steps.
    let l = cfg("warehouse", "ippo", &["hierarchy.kind=learned"]);
    assert_eq!(
        (l.hierarchy.prior, l.hierarchy.decide_every),
        (10.0, Some(25))
    );
    let l = cfg(
        "warehouse",
        "ippo",
        &["hierarchy.kind=learned", "hierarchy.prior=0"],
    );
    assert_eq!(l.hierarchy.decide_every, Some(100));
    for bad in ["-1", "60"] {
        let e = TrainConfig::resolve(
            Some("warehouse"),
            None,
            None,
            &[
                "hierarchy.kind=learned".into(),
                format!("hierarchy.prior={bad}"),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("hierarchy.prior") && e.contains("[0, 50]"),
            "{e}"
        );
    }
    let k = cfg(
        "warehouse",
        "ippo",
        &["hierarchy.kind=learned", "hierarchy.decide_every=25"],
    );
    assert_eq!(k.hierarchy.decide_every, Some(25));
    let zero = TrainConfig::resolve(
        Some("warehouse"),
        None,
        None,
        &["hierarchy.decide_every=0".into()],
    );
    assert!(zero.unwrap_err().to_string().contains("decide_every"));
    // A learned level has a teacher by default and decides jointly unless told otherwise,
    // and the config records both. A teacher is only for a learned level, with a weight ≥ 0
    // and a fraction of the run above 0; so is the joint decision.
    assert_eq!(
        l.hierarchy.teacher_coef,
        Some(1.0),
        "kickstarted by default"
    );
    assert_eq!(c.hierarchy.teacher_coef, None);
    assert_eq!(l.hierarchy.joint, Some(true));
    assert_eq!(c.hierarchy.joint, None);
    for (bad, named) in [
        (vec!["hierarchy.teacher_coef=1"], "teacher"),
        (
            vec!["hierarchy.kind=learned", "hierarchy.teacher_coef=-1"],
            "teacher",
        ),
        (
            vec![
                "hierarchy.kind=learned",
                "hierarchy.teacher_coef=1",
                "hierarchy.teacher_frac=0",
            ],
            "teacher",
        ),
        (vec!["hierarchy.joint=true"], "joint"),
        (
            vec!["hierarchy.kind=learned", "hierarchy.lr_scale=0"],
            "lr_scale",
        ),
        (
            vec!["hierarchy.kind=learned", "hierarchy.lr_scale=nan"],
            "lr_scale",
        ),
    ] {
        let set: Vec<String> = bad.iter().map(|s| s.to_string()).collect();
        let e = TrainConfig::resolve(Some("warehouse"), None, None, &set);
        assert!(e.unwrap_err().to_string().contains(named), "{bad:?}");
    }
    assert!(
        c.run.max_wall_secs > 0.0 && c.run.max_wall_secs <= 900.0,
        "the README run fits 15 minutes"
    );
    // warehouse-het shares them; other scenarios keep theirs.
    let h = cfg("warehouse-het", "mappo", &[]);
    assert_eq!(h.env.reward.credit, boxpush_sim::config::Credit::Target);
    let p = cfg("push-one", "ippo", &[]);
    assert_eq!(
        p.hierarchy.kind,
        boxpush_policy::hierarchy::HierarchyKind::None
    );
    assert_eq!(p.run.max_wall_secs, 0.0);
    // pair-large's and transport's critic presets carry the entropy bonus that keeps their
    // std from collapsing (docs/results.md, "No regression", "Transport"), with budgets of
    // 5 M and 6 M steps; the grouped ones keep their own settings.
    for (s, steps) in [("pair-large", 5_000_000), ("transport", 6_000_000)] {
        let c = cfg(s, "mappo", &[]);
        assert_eq!(
            (c.ppo.ent_coef, c.run.total_timesteps),
            (0.01, steps),
            "{s}"
        );
        assert_eq!(cfg(s, "grpo", &[]).ppo.ent_coef, 0.0, "{s}");
    }
    assert_eq!(cfg("push-one", "ippo", &[]).ppo.ent_coef, 0.0);
}

/// A minibatch split into data-parallel shards gives the update a single pass gives (to f32
/// rounding: the gradients are summed in another order), for a critic, a critic-less and a
/// KL-regularised algorithm, with Beta and Normal actions; the same shard count is
/// bit-for-bit reproducible.
#[test]
fn sharded_minibatches_give_the_single_pass_update() {
    for (scenario, algo, extra) in [
        ("pair-large", "mappo", "model.dist=beta"),
        ("pair-large", "ippo", "model.dist=normal"),
        ("pair-large", "tgrpo", "model.dist=beta"),
    ] {
        let weights = |shards: usize| -> (Vec<f32>, Vec<f32>) {
            let c = cfg(
                scenario,
                algo,
                // 32 × 32 steps × 2 robots in 2 minibatches: 1,024 robot rows each, room
                // for 3 shards or more (one per 256 rows).
                &[
                    "rollout.num_envs=32",
                    "rollout.num_steps=32",
                    "ppo.num_minibatches=2",
                    extra,
                    &format!("ppo.update_shards={shards}"),
                ],
            );
            let (sc, spec) = scenario_for(&c).unwrap();
            let mut learner = Learner::new(c.clone(), spec).unwrap();
            let mut worker = Worker::new(&c.rollout(), sc, 0, "t").unwrap();
            let mut link = LocalLink::default();
            let mut losses = Vec::new();
            for _ in 0..2 {
                let batch = collect(&c, &learner, &mut worker, &mut link);
                let (s, _) = learner.update(&batch).unwrap();
                assert!(s.refused.is_none(), "{algo}: {:?}", s.refused);
                losses.extend([s.policy_loss, s.value_loss, s.entropy, s.kl_ref, s.clipfrac]);
                losses.extend([s.approx_kl]);
            }
            let mut all = Vec::new();
            for (_, v) in boxpush_policy::model::named_vars(&learner.model.varmap, "") {
                all.extend(
                    v.as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap(),
                );
            }
            (all, losses)
        };
        let ((one, l1), (two, l2), (three, l3)) = (weights(1), weights(2), weights(3));
        // Summing two shards' gradients rounds differently from one pass: bitwise-equal
        // weights would mean the shards never ran.
        assert_ne!(one, two, "{algo}: the sharded path did not run");
        assert_eq!(
            (two.clone(), l2.clone()),
            weights(2),
            "{algo}: shards must be deterministic"
        );
        // The reported loss terms are the minibatch's whole ones, not a shard's share.
        for other in [&l2, &l3] {
            for (a, b) in l1.iter().zip(other) {
                assert!(
                    (a - b).abs() <= 1e-4 * a.abs().max(1.0),
                    "{algo}: {l1:?} vs {other:?}"
                );
            }
        }
        for other in [&two, &three] {
            let worst = one
                .iter()
                .zip(other)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(worst < 1e-4, "{algo}: sharded update differs by {worst}");
        }
        assert_ne!(one, vec![0.0; one.len()]);
    }
}

/// A learned level's prior reads the training costs (`hierarchy.train_blocked_penalty`,
/// `train_keep_bonus`) in the learner as in the rollout workers: on the same weights and
/// observations, the learner's high level gives the log-probabilities the workers drew their
/// choices from (what PPO's ratio divides by), and the served costs give others.
#[test]
fn a_learned_levels_prior_reads_the_training_costs_in_the_learner_as_in_the_actors() {
    use boxpush_learner::high_level::HighLearner;
    use boxpush_policy::agent::build_agent;
    use boxpush_policy::dist::ActionDist;
    use boxpush_policy::hierarchy::HierarchyConfig;
    use boxpush_policy::model::{HL_ACTOR, HighLevelActor, high_level_spec};
    use candle_core::{Device, Tensor};
    let c = cfg(
        "warehouse",
        "ippo",
        &[
            "hierarchy.kind=learned",
            "hierarchy.blocked_penalty=4",
            "hierarchy.train_blocked_penalty=1",
            "hierarchy.keep_bonus=0",
            "hierarchy.train_keep_bonus=0.5",
        ],
    );
    let (scenario, _) = scenario_for(&c).unwrap();
    let spec = scenario.spec().clone();
    let learner = HighLearner::new(&c, &spec).unwrap().unwrap();
    // The workers' high level under `h`, on the learner's weights.
    let worker = |h: &HierarchyConfig| {
        let (mut vm, agent) = build_agent(&c.arch(), &spec, h).unwrap();
        for (name, var) in learner.named_vars() {
            if name.starts_with(HL_ACTOR) {
                vm.set_one(&name, var.as_tensor()).unwrap();
            }
        }
        let hier = agent.hierarchy().unwrap().clone();
        let vb = candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &Device::Cpu);
        (
            HighLevelActor::new(vb.pp(HL_ACTOR), &c.arch(), &hier).unwrap(),
            hier,
        )
    };
    let (trained, hier) = worker(&c.hierarchy.for_training());
    let (served, _) = worker(&c.hierarchy);
    // Four decisions' observations, every float in [0, 1): distances, flags and masks alike.
    let n = 4 * spec.agents * high_level_spec(&hier).obs_dim;
    let obs: Vec<f32> = (0..n).map(|i| (i as f32 * 0.618_034).fract()).collect();
    let obs = Tensor::from_vec(obs, n, &Device::Cpu).unwrap();
    let log_probs = |a: &HighLevelActor| -> Vec<f32> {
        match a.dist(&obs).unwrap() {
            ActionDist::Categorical(d) => d.log_probs().flatten_all().unwrap().to_vec1().unwrap(),
            _ => unreachable!("the high level is categorical"),
        }
    };
    let (l, t, s) = (
        log_probs(&learner.actor),
        log_probs(&trained),
        log_probs(&served),
    );
    let gap = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    let finite = |v: &[f32]| v.iter().filter(|x| x.is_finite()).count();
    assert!(
        finite(&l) > l.len() / 4,
        "most choices masked: {}",
        finite(&l)
    );
    assert_eq!(finite(&l), finite(&t));
    assert!(
        gap(&l, &t) < 1e-5,
        "learner and workers differ by {}",
        gap(&l, &t)
    );
    assert!(
        gap(&l, &s) > 0.1,
        "the served costs change nothing: {}",
        gap(&l, &s)
    );
}

/// The joint decision (`hierarchy.joint`), sampled as in training: no small box gets two
/// robots, a large box none or exactly two, nothing is forced, and each robot's recorded
/// log-probability is its own categorical's at the choice the solver gave it (what PPO's ratio
/// is computed from). On warehouse-clutter a choice is a box and one of its routes: the robots
/// on one box record the same route, the one the plan pushes the box along.
#[test]
fn a_joint_decision_obeys_the_pairing_rules_and_records_each_robots_own_choice() {
    use boxpush_policy::agent::build_agent;
    use boxpush_policy::hierarchy::Plan;
    use boxpush_policy::model::{HL_ACTOR, HighLevelActor};
    use rand::SeedableRng;
    for scenario_name in ["warehouse", "warehouse-clutter"] {
        let c = cfg(
            scenario_name,
            "ippo",
            &[
                "hierarchy.kind=learned",
                "hierarchy.joint=true",
                "hierarchy.choose_waypoints=true",
            ],
        );
        let (scenario, _) = scenario_for(&c).unwrap();
        let spec = scenario.spec().clone();
        // The rollout workers' settings (spare robots on any box, `train_idle`).
        let (vm, agent) = build_agent(&c.arch(), &spec, &c.hierarchy.for_training()).unwrap();
        let h = agent.hierarchy().unwrap().clone();
        assert_eq!(h.routes(), if scenario_name == "warehouse" { 1 } else { 2 });
        let vb = candle_nn::VarBuilder::from_varmap(
            &vm,
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        );
        let high = HighLevelActor::new(vb.pp(HL_ACTOR), &c.arch(), &h).unwrap();
        let envs = 8;
        let mut env = boxpush_sim::VecEnv::new(
            scenario,
            boxpush_sim::VecEnvConfig {
                num_envs: envs,
                seed: 3,
                ..Default::default()
            },
        )
        .unwrap();
        let mut plans = vec![Plan::default(); envs];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (n, per_env, choices) = (spec.agents, spec.agents * spec.obs_dim, h.hl_choices());
        let (mut decisions, mut paired, mut none, mut second) = (0, 0, 0, 0);
        for _ in 0..120 {
            let (step, _) = agent.act(&env.obs, &mut plans, &mut rng, false).unwrap();
            for d in &step.decisions {
                decisions += 1;
                let view = h.view(&env.obs[d.env * per_env..(d.env + 1) * per_env]);
                assert_eq!(d.forced, vec![false; n]);
                let box_of = |a: f32| h.choice_box(a as usize);
                for b in 0..h.boxes() {
                    let on: Vec<usize> = (0..n)
                        .filter(|&i| box_of(d.actions[i]) == Some(b))
                        .collect();
                    match view.boxes[b] {
                        None => assert!(on.is_empty(), "box {b} cannot be chosen"),
                        Some(v) if v.large => {
                            assert!(on.is_empty() || on.len() == 2, "large box {b}: {on:?}");
                            paired += usize::from(on.len() == 2);
                        }
                        Some(_) => assert!(on.len() <= 1, "small box {b}: {on:?}"),
                    }
                    // One route per box, and the plan pushes the box along it.
                    for &i in &on {
                        let k = h.choice_route(d.actions[i] as usize);
                        assert_eq!(k, h.choice_route(d.actions[on[0]] as usize));
                        let via = plans[d.env].via.get(b).copied().unwrap_or(0);
                        assert_eq!(usize::from(via), k, "box {b}");
                        second += usize::from(k == 1);
                    }
                }
                none += d
                    .actions
                    .iter()
                    .filter(|&&a| a as usize == choices - 1)
                    .count();
                let lp = high.log_probs(&d.obs).unwrap();
                for i in 0..n {
                    let want = lp[i * choices + d.actions[i] as usize];
                    assert!((d.logp[i] - want).abs() < 1e-5, "{} vs {want}", d.logp[i]);
                }
                // A robot that chose none helps push (the scripted level's rule): with a box
                // in view, every robot is on one.
                let plan = &plans[d.env].assignment;
                assert_eq!(plan.len(), n);
                if view.boxes.iter().any(Option::is_some) {
                    assert!(plan.iter().all(|&b| b >= 0), "{plan:?}");
                }
                for (&got, &chose) in plan.iter().zip(&d.actions) {
                    if let Some(b) = box_of(chose) {
                        assert_eq!(got, b as i32);
                    }
                }
            }
            env.step(&step.actions).unwrap();
        }
        assert!(
            decisions >= envs,
            "every env decides at its start: {decisions}"
        );
        eprintln!(
            "{scenario_name}: {decisions} decisions, {paired} pairs on large boxes, {none} robots \
             on none, {second} robots on a box's second route"
        );
    }
}

/// The annealed rate, by hand: 1e-3 over 4 planned updates falls to 7.5e-4 after one; when
/// half the wall-time budget is gone it follows the wall (5e-4), and at the cap it is 0.
#[test]
fn the_annealed_rate_follows_the_steps_or_the_wall_whichever_is_further() {
    let c = cfg(
        "pair-large",
        "mappo",
        &[
            "rollout.num_envs=8",
            "rollout.num_steps=16",
            "run.total_timesteps=512",
            "ppo.anneal_lr=true",
            "ppo.learning_rate=0.001",
        ],
    );
    let (_, spec) = scenario_for(&c).unwrap();
    let mut l = Learner::new(c, spec).unwrap();
    assert!((l.learning_rate() - 1e-3).abs() < 1e-12);
    l.updates = 1;
    assert!((l.learning_rate() - 7.5e-4).abs() < 1e-12);
    l.wall_frac = 0.1;
    assert!(
        (l.learning_rate() - 7.5e-4).abs() < 1e-12,
        "the steps are further"
    );
    l.wall_frac = 0.5;
    assert!(
        (l.learning_rate() - 5e-4).abs() < 1e-12,
        "the wall is further"
    );
    l.wall_frac = 1.0;
    assert_eq!(l.learning_rate(), 0.0);
}
