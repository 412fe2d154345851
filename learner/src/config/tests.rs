//! Tests of the training config: presets, resolution, overrides, old keys.
#![allow(clippy::unwrap_used)]

use super::*;
use boxpush_policy::hierarchy::IdleHelp;

/// The presets give, for every scenario and algorithm, the values the flat presets gave
/// (read off `boxpush config show` of the build before the config was nested).
#[test]
fn presets_keep_the_documented_defaults() {
    let wh = TrainConfig::preset("warehouse", Algo::Ippo).unwrap();
    assert_eq!(wh.model.dist, DistKind::Beta);
    assert_eq!(wh.hierarchy.kind, HierarchyKind::Scripted);
    assert_eq!(wh.hierarchy.decide_every, Some(25));
    assert_eq!((wh.ppo.update_epochs, wh.ppo.learning_rate), (1, 1e-3));
    assert!(wh.ppo.anneal_lr);
    assert_eq!(
        (wh.run.total_timesteps, wh.run.max_wall_secs),
        (150_000_000, 840.0)
    );
    assert_eq!(wh.hierarchy.keep_bonus, 0.0);
    // The low level's entropy bonus is the warehouse's own: not the critic-less algorithms',
    // nor the floors that extend it.
    assert_eq!(wh.ppo.ent_coef, 0.005);
    assert_eq!(
        TrainConfig::preset("warehouse", Algo::Grpo)
            .unwrap()
            .ppo
            .ent_coef,
        0.0
    );
    for s in ["warehouse-het", "warehouse-clutter"] {
        assert_eq!(
            TrainConfig::preset(s, Algo::Ippo).unwrap().ppo.ent_coef,
            0.0,
            "{s}"
        );
    }
    assert_eq!(
        (wh.hierarchy.idle, wh.hierarchy.train_idle),
        (IdleHelp::Large, IdleHelp::Any)
    );
    let het = TrainConfig::preset("warehouse-het", Algo::Mappo).unwrap();
    assert_eq!(
        (het.model.dist, het.hierarchy.kind, het.run.total_timesteps),
        (DistKind::Beta, HierarchyKind::Scripted, 150_000_000)
    );
    let pl = TrainConfig::preset("pair-large", Algo::Mappo).unwrap();
    assert_eq!((pl.ppo.ent_coef, pl.run.total_timesteps), (0.01, 5_000_000));
    let tr = TrainConfig::preset("transport", Algo::Mappo).unwrap();
    assert_eq!((tr.ppo.ent_coef, tr.run.total_timesteps), (0.01, 6_000_000));
    let g = TrainConfig::preset("pair-large", Algo::Grpo).unwrap();
    assert_eq!(
        (
            g.ppo.ent_coef,
            g.rollout.group_size,
            g.ppo.kl_coef,
            g.model.dist
        ),
        (0.0, 8, 0.02, DistKind::Beta)
    );
    assert!(g.ppo.grpo_to_go && !g.ppo.norm_adv);
    let gw = TrainConfig::preset("warehouse", Algo::Tgrpo).unwrap();
    assert_eq!(
        (
            gw.run.total_timesteps,
            gw.rollout.group_size,
            gw.ppo.learning_rate
        ),
        (150_000_000, 8, 1e-3)
    );
    let po = TrainConfig::preset("push-one", Algo::Ippo).unwrap();
    assert_eq!(
        (po.ppo.learning_rate, po.run.total_timesteps, po.model.dist),
        (3e-4, 2_000_000, DistKind::Normal)
    );
    assert_eq!(
        po.hierarchy,
        HierarchyConfig {
            decide_every: Some(25),
            ..HierarchyConfig::default()
        }
    );
}

#[test]
fn old_keys_on_the_command_line_still_set_their_new_place() {
    let c = TrainConfig::resolve(
        Some("push-one"),
        None,
        None,
        &[
            "learning_rate=0.002".into(),
            "lockstep_actors=false".into(),
            "hidden=[16]".into(),
        ],
    )
    .unwrap();
    assert_eq!(c.ppo.learning_rate, 0.002);
    assert!(!c.cluster.lockstep);
    assert_eq!(c.model.hidden, [16]);
    let e = TrainConfig::resolve(Some("push-one"), None, None, &["ppo.learnin_rate=1".into()])
        .unwrap_err();
    assert!(e.to_string().contains("ppo.learning_rate"), "{e}");
    // Keys a preset leaves unset can still be set.
    let c = TrainConfig::resolve(
        Some("warehouse"),
        None,
        None,
        &[
            "hierarchy.kind=learned".into(),
            "hierarchy.joint=false".into(),
            "hierarchy.decide_every=7".into(),
        ],
    )
    .unwrap();
    assert_eq!(
        (c.hierarchy.joint, c.hierarchy.decide_every),
        (Some(false), Some(7))
    );
}

#[test]
fn a_saved_config_round_trips_and_an_old_flat_one_migrates() {
    let c = TrainConfig::resolve(Some("pair-large"), Some(Algo::Mappo), None, &[]).unwrap();
    let back = TrainConfig::from_saved(serde_json::json!({ "config": c.clone() })).unwrap();
    assert_eq!(back, c);
    let old = serde_json::json!({
        "scenario": "pair-large", "algo": "mappo", "dist": "normal", "seed": 4,
        "learning_rate": 0.0007, "lockstep_actors": false, "hierarchy_ent_coef": 0.05,
    });
    let m = TrainConfig::from_saved(old).unwrap();
    assert_eq!((m.seed, m.ppo.learning_rate), (4, 0.0007));
    assert!(!m.cluster.lockstep);
    assert_eq!(m.hierarchy.ent_coef, 0.05);
    assert_eq!(
        m.run.total_timesteps, 5_000_000,
        "keys it predates come from the preset"
    );
}

/// A learned level's config saved before the joint decision, the default teacher and the
/// scripted prior resumes without them, on the period it recorded.
#[test]
fn an_old_learned_config_resumes_without_the_keys_it_predates() {
    let c = TrainConfig::resolve(
        Some("warehouse"),
        None,
        None,
        &["hierarchy.kind=learned".into()],
    )
    .unwrap();
    assert_eq!(
        (
            c.hierarchy.joint,
            c.hierarchy.teacher_coef,
            c.hierarchy.prior
        ),
        (Some(true), Some(1.0), 10.0)
    );
    let mut saved = serde_json::to_value(&c).unwrap();
    let h = saved["hierarchy"].as_object_mut().unwrap();
    for key in ["joint", "teacher_coef", "prior"] {
        h.remove(key);
    }
    h.insert("decide_every".into(), 100.into());
    let old = TrainConfig::from_saved(serde_json::json!({ "config": saved })).unwrap();
    assert_eq!(
        (
            old.hierarchy.joint,
            old.hierarchy.teacher_coef,
            old.hierarchy.prior,
            old.hierarchy.decide_every
        ),
        (Some(false), Some(0.0), 0.0, Some(100))
    );
}
