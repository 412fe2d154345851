//! Renamed config keys: the flat spellings of runs recorded before the config was nested, and
//! the section each now lives in. One table serves three readers: `--set` and `--config`
//! files with an old key (accepted, with a warning), old checkpoints' and run folders'
//! `config.json` (migrated silently), and `boxpush config keys` (printed).

use serde_json::{Map, Value};

/// `(old key, new key)`, in the order `boxpush config keys` prints them.
pub const RENAMED: &[(&str, &str)] = &[
    ("dist", "model.dist"),
    ("total_timesteps", "run.total_timesteps"),
    ("max_wall_secs", "run.max_wall_secs"),
    ("checkpoint_interval", "run.checkpoint_interval"),
    ("max_bad_updates", "run.max_bad_updates"),
    ("stats_window", "run.stats_window"),
    ("init_from", "run.init_from"),
    ("num_envs", "rollout.num_envs"),
    ("num_steps", "rollout.num_steps"),
    ("group_size", "rollout.group_size"),
    ("threads", "rollout.threads"),
    ("learning_rate", "ppo.learning_rate"),
    ("anneal_lr", "ppo.anneal_lr"),
    ("gamma", "ppo.gamma"),
    ("gae_lambda", "ppo.gae_lambda"),
    ("num_minibatches", "ppo.num_minibatches"),
    ("update_epochs", "ppo.update_epochs"),
    ("update_shards", "ppo.update_shards"),
    ("norm_adv", "ppo.norm_adv"),
    ("clip_coef", "ppo.clip_coef"),
    ("decoupled", "ppo.decoupled"),
    ("is_clip", "ppo.is_clip"),
    ("clip_vloss", "ppo.clip_vloss"),
    ("ent_coef", "ppo.ent_coef"),
    ("vf_coef", "ppo.vf_coef"),
    ("max_grad_norm", "ppo.max_grad_norm"),
    ("target_kl", "ppo.target_kl"),
    ("huber_delta", "ppo.huber_delta"),
    ("value_norm", "ppo.value_norm"),
    ("reward_scale", "ppo.reward_scale"),
    ("kl_coef", "ppo.kl_coef"),
    ("ref_update_interval", "ppo.ref_update_interval"),
    ("grpo_to_go", "ppo.grpo_to_go"),
    ("tgrpo_alpha1", "ppo.tgrpo_alpha1"),
    ("tgrpo_alpha2", "ppo.tgrpo_alpha2"),
    ("tgrpo_step", "ppo.tgrpo_step"),
    ("obs_norm", "model.obs_norm"),
    ("obs_norm_min_std", "model.obs_norm_min_std"),
    ("encoder", "model.encoder"),
    ("embed_dim", "model.embed_dim"),
    ("hidden", "model.hidden"),
    ("agent_id", "model.agent_id"),
    ("init_log_std", "model.init_log_std"),
    ("max_log_std", "model.max_log_std"),
    ("gnn_dim", "model.gnn_dim"),
    ("comm_radius", "model.comm_radius"),
    ("hierarchy_ent_coef", "hierarchy.ent_coef"),
    ("lockstep_actors", "cluster.lockstep"),
    ("lockstep_lag", "cluster.lockstep_lag"),
];

/// The new spelling of `key` if it is an old one: the top-level key itself, or `key.rest`
/// for a key below a renamed one (`hidden.0` → `model.hidden.0`).
pub fn renamed(key: &str) -> Option<String> {
    let (head, rest) = match key.split_once('.') {
        Some((h, r)) => (h, Some(r)),
        None => (key, None),
    };
    let new = RENAMED.iter().find(|(old, _)| *old == head)?.1;
    Some(match rest {
        Some(r) => format!("{new}.{r}"),
        None => new.to_string(),
    })
}

/// Moves every old top-level key of a config tree to its new place; returns the old keys it
/// found (for a warning). A tree with both spellings keeps the new one.
pub fn migrate(tree: &mut Value) -> Vec<String> {
    let Value::Object(map) = tree else {
        return Vec::new();
    };
    let mut moved = Vec::new();
    for (old, new) in RENAMED {
        let Some(v) = map.remove(*old) else { continue };
        moved.push((*old).to_string());
        let (section, key) = new.split_once('.').unwrap_or((new, ""));
        let slot = map
            .entry(section.to_string())
            .or_insert_with(|| Value::Object(Map::new()));
        if let Value::Object(s) = slot {
            s.entry(key.to_string()).or_insert(v);
        }
    }
    moved
}

/// The table `boxpush config keys` prints (Markdown).
pub fn table() -> String {
    let mut out = String::from(
        "Config keys were nested by concern. The old spellings still work in --set and --config\n\
         files (with a warning) and in run folders and checkpoints written before.\n\n\
         | old key | new key |\n|---|---|\n",
    );
    for (old, new) in RENAMED {
        out.push_str(&format!("| `{old}` | `{new}` |\n"));
    }
    out.push_str(
        "\nUnchanged: `scenario`, `algo`, `seed`, `curriculum`, `env.*`, `hierarchy.*`.\n",
    );
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn old_keys_and_their_subkeys_get_their_new_names() {
        assert_eq!(
            renamed("learning_rate").as_deref(),
            Some("ppo.learning_rate")
        );
        assert_eq!(renamed("hidden.0").as_deref(), Some("model.hidden.0"));
        assert_eq!(
            renamed("lockstep_actors").as_deref(),
            Some("cluster.lockstep")
        );
        assert_eq!(renamed("ppo.learning_rate"), None);
        assert_eq!(renamed("env.agents"), None);
        assert_eq!(renamed("seed"), None);
    }

    #[test]
    fn a_flat_tree_is_nested_and_the_new_spelling_wins() {
        let mut t = serde_json::json!({
            "seed": 3, "learning_rate": 0.5, "hidden": [8],
            "ppo": {"learning_rate": 0.25}, "hierarchy_ent_coef": 0.1,
            "hierarchy": {"kind": "none"}
        });
        let moved = migrate(&mut t);
        assert_eq!(moved, ["learning_rate", "hidden", "hierarchy_ent_coef"]);
        assert_eq!(t["ppo"]["learning_rate"], 0.25);
        assert_eq!(t["model"]["hidden"][0], 8);
        assert_eq!(t["hierarchy"]["ent_coef"], 0.1);
        assert_eq!(t["hierarchy"]["kind"], "none");
        assert_eq!(t["seed"], 3);
    }

    #[test]
    fn every_new_key_names_a_section_and_no_old_key_repeats() {
        let mut seen = std::collections::HashSet::new();
        for (old, new) in RENAMED {
            assert!(seen.insert(*old), "{old} twice");
            assert!(new.contains('.'), "{new}");
        }
        assert!(table().contains("| `num_envs` | `rollout.num_envs` |"));
    }
}
