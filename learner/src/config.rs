//! The training config: one typed value, nested by concern, resolved once.
//!
//! This is the training side's config; the simulator's `ScenarioConfig` (under `env`) and the
//! actor's `RolloutConfig` (derived from this one) are the other crates' own.
//!
//! Resolution ([`TrainConfig::resolve`]) layers, later winning key by key: the presets
//! ([`presets`]: `defaults.toml`, `critic-less.toml`, `scenarios/<name>.toml`, embedded from
//! `learner/presets/`), the scenario's own `env` preset, a TOML file, then `--set
//! section.key=value` overrides. The merged tree is parsed with `deny_unknown_fields` at the
//! end, so a misspelt key is an error that lists the valid ones. Old flat key spellings are
//! accepted with a warning ([`keys`]). The resolved value is the run's `config.json`: child
//! learners and actors receive it, never a rebuilt argument list.

pub mod keys;
pub mod presets;

use boxpush_policy::dist::DistKind;
use boxpush_policy::hierarchy::{HierarchyConfig, HierarchyKind};
use boxpush_policy::model::Encoder;
use boxpush_sim::ScenarioConfig;
use boxpush_sim::config::set_path;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::advantage::TgrpoStep;
use crate::algo::Algo;
use crate::error::{LearnerError, Result};

/// The run's budget and bookkeeping.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunParams {
    /// Stop after this many env steps.
    pub total_timesteps: u64,
    /// Also stop after this many seconds of training (0: no wall-time budget). The final
    /// checkpoint is written either way, so a run cut by its clock is still evaluable.
    #[serde(default)]
    pub max_wall_secs: f64,
    /// Write a checkpoint every N updates (0 = only at the end).
    pub checkpoint_interval: u64,
    /// Stop (inline) after this many consecutive refused (non-finite) updates.
    pub max_bad_updates: u32,
    /// Finished training episodes the logged statistics are computed over.
    pub stats_window: usize,
    /// Checkpoint the run was warm-started from (`train --init-from`); empty for none.
    pub init_from: String,
}

/// What one rollout collects.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutParams {
    /// Envs per rollout (split among a local cluster's actors).
    pub num_envs: usize,
    /// Steps per env per update (GRPO/TGRPO: the episode length is used).
    pub num_steps: usize,
    /// Episodes per group for GRPO/TGRPO (group reset); 1 otherwise.
    pub group_size: usize,
    /// Env-stepping threads per rollout worker.
    pub threads: usize,
}

/// The update: cleanrl's names, plus value normalisation, decoupled PPO and the group
/// advantages' settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoParams {
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Linearly anneal the learning rate to 0 over `run.total_timesteps`.
    pub anneal_lr: bool,
    /// Discount.
    pub gamma: f32,
    /// GAE λ.
    pub gae_lambda: f32,
    /// Minibatches per epoch.
    pub num_minibatches: usize,
    /// Epochs per update.
    pub update_epochs: usize,
    /// Data-parallel shards of each minibatch, computed on their own threads with their
    /// gradients summed in shard order (the update is the same whatever the thread count; a
    /// minibatch gets at most one shard per 256 robot rows; 1 = one pass on the calling
    /// thread; runs recorded before this key existed read 1).
    #[serde(default = "one")]
    pub update_shards: usize,
    /// Normalise advantages per minibatch.
    pub norm_adv: bool,
    /// PPO clip ε.
    pub clip_coef: f32,
    /// Decoupled PPO (Hilton et al. 2022, "Batch size-invariance for policy optimization"):
    /// clip against the learner's policy at the start of each update and weight samples by a
    /// truncated π_prox / π_behaviour, so data from an older policy still teaches.
    pub decoupled: bool,
    /// Truncation ρ̄ of decoupled PPO's importance weight (V-trace's ρ̄).
    pub is_clip: f32,
    /// Clip the value loss (cleanrl `clip_vloss`).
    pub clip_vloss: bool,
    /// Entropy bonus coefficient.
    pub ent_coef: f32,
    /// Value loss coefficient.
    pub vf_coef: f32,
    /// Global gradient-norm clip.
    pub max_grad_norm: f32,
    /// Stop the epochs early when approx_kl exceeds this (0 = never).
    pub target_kl: f32,
    /// Huber value loss with this δ (0 = squared error).
    pub huber_delta: f32,
    /// Normalise value targets with running statistics (MAPPO's ValueNorm).
    pub value_norm: bool,
    /// Divide rewards by the running std of the discounted return (cleanrl's
    /// `NormalizeReward`), so the critic and advantages see unit-scale signals.
    pub reward_scale: bool,
    /// β of the KL(π‖π_ref) penalty (GRPO/TGRPO; 0 disables).
    pub kl_coef: f32,
    /// Refresh the reference policy every K updates.
    pub ref_update_interval: u64,
    /// GRPO's baseline: `false` gives every step of an episode the group-normalised episode
    /// return (outcome supervision); `true` compares each step's discounted return-to-go with
    /// the same step of the group's other episodes.
    #[serde(default)]
    pub grpo_to_go: bool,
    /// TGRPO α1 (step-level weight).
    pub tgrpo_alpha1: f32,
    /// TGRPO α2 (trajectory-level weight).
    pub tgrpo_alpha2: f32,
    /// TGRPO's step-level term.
    #[serde(default)]
    pub tgrpo_step: TgrpoStep,
}

/// The networks of actor and critic.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelParams {
    /// Action distribution.
    pub dist: DistKind,
    /// Observation encoder: `mlp` (flat) or `entity` (attention over box and robot tokens).
    pub encoder: Encoder,
    /// Embedding width of the entity encoder.
    pub embed_dim: usize,
    /// Hidden layer widths of actor and critic.
    pub hidden: Vec<usize>,
    /// Append a one-hot robot id to the input of shared networks.
    pub agent_id: bool,
    /// Initial log-std of the Normal policy (state-independent parameter).
    pub init_log_std: f32,
    /// Cap on the Normal policy's log-std (20, the default, never binds).
    #[serde(default = "boxpush_policy::model::default_max_log_std")]
    pub max_log_std: f32,
    /// Graph layer message and output width.
    pub gnn_dim: usize,
    /// Communication radius of the graph layer in metres (0 = all robots connected).
    pub comm_radius: f32,
    /// Normalise observations with running statistics that travel with the weights.
    pub obs_norm: bool,
    /// Floor on the std observation features are divided by.
    pub obs_norm_min_std: f32,
}

/// How a local cluster's actors pace themselves against the learner.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClusterParams {
    /// Actors wait after each chunk for the weights trained on it (up to a couple of
    /// seconds, so a dead peer cannot stall the others): with `rollout.num_envs` split among
    /// the actors, each update then trains on chunks of the current policy only.
    #[serde(default)]
    pub lockstep: bool,
    /// With `lockstep`: 0 = each chunk is made by the weights that train it; 1 = actors
    /// collect the next chunk while the learner trains on the last (lag exactly 1).
    #[serde(default)]
    pub lockstep_lag: u64,
}

/// One stage of a curriculum: the run's scenario config with `set` applied (keys as under
/// `env`, e.g. `large_box.friction=0.2`), trained until the training window's fraction of boxes
/// delivered reaches `advance_at`. After the last stage the run trains on its own scenario
/// config. Stages may change physics, goals, arena and episode length, but not what the
/// network sees (the number of robots and boxes).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    /// Name in logs and metrics.
    pub name: String,
    /// Scenario-config overrides of this stage.
    pub set: Vec<String>,
    /// Advance once the window's boxes-delivered fraction reaches this.
    pub advance_at: f32,
}

/// Everything `boxpush train` needs, nested by concern.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Scenario name.
    pub scenario: String,
    /// Algorithm.
    pub algo: Algo,
    /// Seed of envs, initialisation and sampling.
    pub seed: u64,
    /// Budget and bookkeeping.
    pub run: RunParams,
    /// What a rollout collects.
    pub rollout: RolloutParams,
    /// The update.
    pub ppo: PpoParams,
    /// The networks.
    pub model: ModelParams,
    /// The box-assignment layer (`hierarchy.kind` = none, scripted or learned).
    pub hierarchy: HierarchyConfig,
    /// Curriculum stages before the run's own scenario config (empty: none).
    pub curriculum: Vec<Stage>,
    /// A local cluster's pacing.
    pub cluster: ClusterParams,
    /// Scenario config (starts as the scenario's preset).
    pub env: ScenarioConfig,
}

fn one() -> usize {
    1
}

/// A JSON tree from a TOML text (a `--config` file).
fn toml_tree(path: &str, text: &str) -> Result<Value> {
    let v: toml::Value = toml::from_str(text).map_err(|e| LearnerError::ConfigFile {
        path: path.to_string(),
        reason: e.to_string(),
    })?;
    Ok(serde_json::to_value(v)?)
}

/// Applies one `key=value` override to a config tree, renaming an old key (with a warning).
fn apply_override(tree: &mut Value, arg: &str) -> Result<String> {
    let (k, v) = boxpush_sim::config::parse_override(arg).map_err(|e| LearnerError::BadValue {
        key: arg.to_string(),
        reason: e.to_string(),
    })?;
    let key = match keys::renamed(&k) {
        Some(new) => {
            tracing::warn!(
                "config key `{k}` is now `{new}` (`boxpush config keys` lists every renamed key)"
            );
            new
        }
        None => k,
    };
    set_path(tree, &key, v).map_err(|e| match e {
        boxpush_sim::SimError::UnknownKey { valid, .. } => LearnerError::UnknownKey {
            key: key.clone(),
            valid,
        },
        other => LearnerError::BadValue {
            key: key.clone(),
            reason: other.to_string(),
        },
    })?;
    Ok(key)
}

impl TrainConfig {
    /// Defaults of an algorithm on a scenario: the layered presets and the scenario's `env`.
    pub fn preset(scenario: &str, algo: Algo) -> Result<Self> {
        Self::from_tree(Self::preset_tree(scenario, algo)?)
    }

    fn preset_tree(scenario: &str, algo: Algo) -> Result<Value> {
        let env = boxpush_sim::scenarios::preset(scenario)?;
        let with_critic = algo.parts().critic != crate::algo::CriticKind::None;
        let mut tree = presets::layered(scenario, with_critic)?;
        if let Value::Object(m) = &mut tree {
            m.insert("scenario".into(), Value::String(scenario.to_string()));
            m.insert("algo".into(), serde_json::to_value(algo)?);
            m.insert("curriculum".into(), Value::Array(Vec::new()));
            m.insert("env".into(), serde_json::to_value(env)?);
        }
        // Through the typed config and back, so every key exists in the tree (TOML has no
        // null: the optional keys a preset leaves unset come back as null), and `--set` can
        // reach each of them.
        let typed: Self = serde_json::from_value(tree).map_err(|e| LearnerError::BadValue {
            key: "presets".into(),
            reason: e.to_string(),
        })?;
        Ok(serde_json::to_value(typed)?)
    }

    /// Resolves the effective config from the CLI's choices, an optional TOML text and
    /// `key=value` overrides. The scenario and algorithm pick the presets, so they are found
    /// first: `--set` beats the flag, which beats the file, which beats the defaults.
    pub fn resolve(
        scenario: Option<&str>,
        algo: Option<Algo>,
        toml_text: Option<(&str, &str)>,
        overrides: &[String],
    ) -> Result<Self> {
        let mut file = match toml_text {
            Some((path, text)) => toml_tree(path, text)?,
            None => Value::Object(Default::default()),
        };
        for old in keys::migrate(&mut file) {
            tracing::warn!(
                "config file key `{old}` is now `{}` (`boxpush config keys` lists every renamed key)",
                keys::renamed(&old).unwrap_or_default()
            );
        }
        let from_set = |key: &str| {
            overrides
                .iter()
                .rev()
                .find_map(|o| o.strip_prefix(&format!("{key}=")).map(str::to_string))
        };
        let scenario = from_set("scenario")
            .or(scenario.map(str::to_string))
            .or(file
                .get("scenario")
                .and_then(Value::as_str)
                .map(str::to_string))
            .unwrap_or_else(|| boxpush_sim::scenarios::DEFAULT_SCENARIO.to_string());
        let algo = match from_set("algo")
            .or(file.get("algo").and_then(Value::as_str).map(str::to_string))
        {
            Some(name) if algo.is_none() || from_set("algo").is_some() => name.parse()?,
            _ => algo.unwrap_or(Algo::Ippo),
        };
        let mut tree = Self::preset_tree(&scenario, algo)?;
        merge(&mut tree, file, "")?;
        for o in overrides {
            apply_override(&mut tree, o)?;
        }
        // The scenario and algorithm chosen above pick the presets: pin them.
        tree["scenario"] = Value::String(scenario);
        tree["algo"] = serde_json::to_value(algo)?;
        Self::from_tree(tree)
    }

    /// A config as written to a run's `config.json` or a checkpoint (either the bare config
    /// or `{"config": ...}`), used as it is: no preset is applied. Runs recorded with the old
    /// flat keys are migrated, and keys they predate take their scenario's preset values.
    pub fn from_saved(value: Value) -> Result<Self> {
        let mut v = match value {
            Value::Object(mut m) if m.contains_key("config") => {
                m.remove("config").unwrap_or(Value::Null)
            }
            other => other,
        };
        keys::migrate(&mut v);
        let scenario = v.get("scenario").and_then(Value::as_str);
        let algo = v.get("algo").and_then(Value::as_str);
        let (Some(scenario), Some(algo)) = (scenario, algo) else {
            return Self::from_tree(v);
        };
        let mut full = Self::preset_tree(scenario, algo.parse()?)?;
        // `hierarchy.joint`, a default teacher and the scripted prior came after the per-robot
        // draws without them: a learned level's config that does not record them was trained
        // without them (a resumed run would otherwise resolve them to the current defaults).
        if let Some(h) = v.get_mut("hierarchy").and_then(|h| h.as_object_mut())
            && h.get("kind").and_then(Value::as_str) == Some("learned")
        {
            for (key, off) in [
                ("joint", serde_json::json!(false)),
                ("teacher_coef", 0.0.into()),
                ("prior", 0.0.into()),
            ] {
                if h.get(key).is_none_or(Value::is_null) {
                    h.insert(key.into(), off);
                }
            }
        }
        overlay(&mut full, v);
        Self::from_tree(full)
    }

    /// The config a merged key tree describes, with its defaults made explicit, validated.
    fn from_tree(tree: Value) -> Result<Self> {
        // A value of the wrong type is reported under its own key (`hierarchy.prior`), not
        // the whole config's.
        let mut cfg: Self = serde_path_to_error::deserialize(tree).map_err(|e| {
            let key = e.path().to_string();
            LearnerError::BadValue {
                key: if key == "." { "config".into() } else { key },
                reason: e.into_inner().to_string(),
            }
        })?;
        // The run's config.json records the period it used, whatever later defaults become.
        cfg.hierarchy.decide_every = Some(cfg.hierarchy.decide_every());
        // A learned level decides for the team at once and is kickstarted by the scripted
        // level as teacher unless told otherwise (docs/results.md, "Hierarchy"). Both are
        // recorded; a saved config that lacks them was trained without them
        // ([`TrainConfig::from_saved`]).
        if cfg.hierarchy.kind == HierarchyKind::Learned {
            cfg.hierarchy.joint.get_or_insert(true);
            cfg.hierarchy.teacher_coef.get_or_insert(1.0);
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Rejects configs that cannot train, naming the key.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &'static str, m: String| Err(LearnerError::invalid(key, m));
        let r = &self.rollout;
        let p = &self.ppo;
        for (key, v) in [
            ("rollout.num_envs", r.num_envs),
            ("rollout.num_steps", r.num_steps),
            ("ppo.num_minibatches", p.num_minibatches),
            ("ppo.update_epochs", p.update_epochs),
            ("ppo.update_shards", p.update_shards),
        ] {
            if v == 0 {
                return bad(key, "must be at least 1".into());
            }
        }
        if r.group_size == 0 || !r.num_envs.is_multiple_of(r.group_size) {
            return bad(
                "rollout.group_size",
                format!(
                    "rollout.num_envs ({}) must be a multiple of rollout.group_size ({})",
                    r.num_envs, r.group_size
                ),
            );
        }
        if self.algo.parts().grouped && r.group_size < 2 {
            return bad(
                "rollout.group_size",
                format!("{} needs rollout.group_size >= 2", self.algo),
            );
        }
        if !(self.run.max_wall_secs.is_finite() && self.run.max_wall_secs >= 0.0) {
            return bad(
                "run.max_wall_secs",
                format!(
                    "must be a non-negative number of seconds, got {}",
                    self.run.max_wall_secs
                ),
            );
        }
        if !(p.learning_rate.is_finite() && p.learning_rate > 0.0) {
            return bad(
                "ppo.learning_rate",
                format!("must be positive, got {}", p.learning_rate),
            );
        }
        let m = &self.model;
        if !(m.max_log_std.is_finite() && m.max_log_std <= 20.0 && m.init_log_std <= m.max_log_std)
        {
            return bad(
                "model.max_log_std",
                format!(
                    "must be a number in [model.init_log_std, 20] (init_log_std = {}), got {}",
                    m.init_log_std, m.max_log_std
                ),
            );
        }
        if !(0.0..=1.0).contains(&p.gamma) {
            return bad("ppo.gamma", format!("must be in [0, 1], got {}", p.gamma));
        }
        if !(0.0..=1.0).contains(&p.gae_lambda) {
            return bad(
                "ppo.gae_lambda",
                format!("must be in [0, 1], got {}", p.gae_lambda),
            );
        }
        let h = &self.hierarchy;
        if h.decide_every() == 0 {
            return bad("hierarchy.decide_every", "must be at least 1".into());
        }
        if !(h.teacher_weight().is_finite() && h.teacher_weight() >= 0.0) {
            return bad(
                "hierarchy.teacher_coef",
                format!("must be a number ≥ 0, got {}", h.teacher_weight()),
            );
        }
        // Above 50, "none" (−prior × the idle cost of 100 m) would fall to the joint
        // decision's masked score (−1e4) and never be chosen, even when nothing else fits.
        if !(h.prior.is_finite() && (0.0..=50.0).contains(&h.prior)) {
            return bad(
                "hierarchy.prior",
                format!("must be a number in [0, 50], got {}", h.prior),
            );
        }
        if !(h.teacher_frac.is_finite() && h.teacher_frac > 0.0) {
            return bad(
                "hierarchy.teacher_frac",
                format!("must be a number > 0, got {}", h.teacher_frac),
            );
        }
        if !(h.lr_scale.is_finite() && h.lr_scale > 0.0) {
            return bad(
                "hierarchy.lr_scale",
                format!("must be a number > 0, got {}", h.lr_scale),
            );
        }
        if h.teacher_weight() > 0.0 && h.kind != HierarchyKind::Learned {
            return bad(
                "hierarchy.teacher_coef",
                format!(
                    "trains a learned high level toward the scripted one; this run's hierarchy is {}",
                    h.kind
                ),
            );
        }
        if h.joint == Some(true) && h.kind != HierarchyKind::Learned {
            return bad(
                "hierarchy.joint",
                format!(
                    "makes a learned high level decide for the team at once; this run's hierarchy is {}",
                    h.kind
                ),
            );
        }
        if h.kind == HierarchyKind::Learned && self.algo.parts().grouped {
            return bad(
                "hierarchy.kind",
                format!(
                    "a learned high level trains with a critic; {} has none (use ippo, mappo, gppo or hetgppo)",
                    self.algo
                ),
            );
        }
        if m.hidden.is_empty() || m.hidden.contains(&0) {
            return bad(
                "model.hidden",
                "must list at least one positive width".into(),
            );
        }
        self.env.validate()?;
        let base = self.rollout_at(self.curriculum.len())?.scenario()?.1;
        for (i, st) in self.curriculum.iter().enumerate() {
            let spec = self.rollout_at(i)?.scenario()?.1;
            if (spec.agents, spec.obs_dim, spec.state_dim)
                != (base.agents, base.obs_dim, base.state_dim)
            {
                return Err(LearnerError::Stage {
                    stage: st.name.clone(),
                    reason: format!(
                        "it changes what the network sees (agents/obs/state {}/{}/{} instead of {}/{}/{}); stages may change physics, goals and episode length, not the number of robots or boxes (warm-start with --init-from for that)",
                        spec.agents,
                        spec.obs_dim,
                        spec.state_dim,
                        base.agents,
                        base.obs_dim,
                        base.state_dim
                    ),
                });
            }
            if !(0.0..=1.0).contains(&st.advance_at) {
                return Err(LearnerError::Stage {
                    stage: st.name.clone(),
                    reason: "advance_at must be in [0, 1]".into(),
                });
            }
        }
        Ok(())
    }

    /// The scenario config of curriculum stage `stage` (`curriculum.len()` or more: the run's
    /// own).
    pub fn env_at(&self, stage: usize) -> Result<ScenarioConfig> {
        let mut env = self.env.clone();
        if let Some(st) = self.curriculum.get(stage) {
            env.apply_overrides(&st.set)
                .map_err(|e| LearnerError::Stage {
                    stage: st.name.clone(),
                    reason: e.to_string(),
                })?;
        }
        Ok(env)
    }

    /// Steps per update across the rollout (env steps).
    pub fn batch_env_steps(&self) -> usize {
        self.rollout.num_envs * self.rollout_len()
    }

    /// Rollout length per update: GRPO/TGRPO collect whole episodes.
    pub fn rollout_len(&self) -> usize {
        if self.algo.parts().grouped {
            self.env.max_steps as usize
        } else {
            self.rollout.num_steps
        }
    }

    /// The policy architecture this config trains.
    pub fn arch(&self) -> boxpush_policy::model::Arch {
        let parts = self.algo.parts();
        let m = &self.model;
        boxpush_policy::model::Arch {
            graph: parts.graph,
            per_robot: parts.per_robot,
            encoder: m.encoder,
            embed_dim: m.embed_dim,
            obs_norm: m.obs_norm,
            hidden: m.hidden.clone(),
            agent_id: m.agent_id,
            gnn_dim: m.gnn_dim,
            comm_radius: (m.comm_radius > 0.0).then_some(m.comm_radius),
            dist: m.dist,
            init_log_std: m.init_log_std,
            max_log_std: m.max_log_std,
            seed: self.seed,
        }
    }

    /// What rollout workers need of this config (sent to actors when they register), for the
    /// run's own scenario config.
    pub fn rollout(&self) -> boxpush_policy::RolloutConfig {
        let mut r = self.rollout_base();
        r.stage = self.curriculum.len() as u32;
        r
    }

    /// [`TrainConfig::rollout`] at curriculum stage `stage`.
    pub fn rollout_at(&self, stage: usize) -> Result<boxpush_policy::RolloutConfig> {
        let mut r = self.rollout_base();
        r.env = self.env_at(stage)?;
        r.stage = stage.min(self.curriculum.len()) as u32;
        Ok(r)
    }

    fn rollout_base(&self) -> boxpush_policy::RolloutConfig {
        boxpush_policy::RolloutConfig {
            scenario: self.scenario.clone(),
            stage: 0,
            env: self.env.clone(),
            arch: self.arch(),
            num_envs: self.rollout.num_envs,
            steps: self.rollout_len(),
            group_size: self.rollout.group_size,
            seed: self.seed,
            threads: self.rollout.threads,
            hierarchy: self.hierarchy.clone(),
            lockstep: self.cluster.lockstep,
            lockstep_lag: self.cluster.lockstep_lag,
        }
    }

    /// Pretty TOML for `boxpush config show`.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string_pretty(self).map_err(|e| LearnerError::BadValue {
            key: "config".into(),
            reason: e.to_string(),
        })
    }
}

/// Keys that may change when a run resumes: none of them changes a tensor's shape or what the
/// observations mean, so the checkpoint's weights and optimiser state stay valid.
pub const RESUME_SAFE_KEYS: &[&str] = &[
    "run.total_timesteps",
    "run.max_wall_secs",
    "run.checkpoint_interval",
    "run.max_bad_updates",
    "run.stats_window",
    "rollout.num_envs",
    "rollout.num_steps",
    "rollout.threads",
    "ppo.learning_rate",
    "ppo.anneal_lr",
    "ppo.ent_coef",
    "ppo.vf_coef",
    "ppo.max_grad_norm",
    "ppo.clip_coef",
    "ppo.target_kl",
    "ppo.update_epochs",
    "ppo.update_shards",
    "ppo.num_minibatches",
    "ppo.kl_coef",
    "ppo.ref_update_interval",
    "ppo.is_clip",
    "ppo.decoupled",
    "ppo.norm_adv",
    "ppo.clip_vloss",
    "ppo.huber_delta",
    "ppo.gamma",
    "ppo.gae_lambda",
    "ppo.tgrpo_alpha1",
    "ppo.tgrpo_alpha2",
    "ppo.tgrpo_step",
    "ppo.grpo_to_go",
    "cluster.lockstep",
    "cluster.lockstep_lag",
];

/// The CLI's choices that must match a run being resumed.
#[derive(Clone, Copy, Debug, Default)]
pub struct ResumeFlags<'a> {
    /// `--scenario`.
    pub scenario: Option<&'a str>,
    /// `--algo`.
    pub algo: Option<Algo>,
    /// `--dist`.
    pub dist: Option<DistKind>,
    /// `--hierarchy`.
    pub hierarchy: Option<HierarchyKind>,
}

impl TrainConfig {
    /// The config of a resumed run: the run's own `saved` config, with `overrides` applied
    /// where they are safe ([`RESUME_SAFE_KEYS`]). A flag or override that would change the
    /// network's shapes (scenario, algorithm, distribution, hierarchy, widths, scenario
    /// config) is an error naming it, unless it repeats the saved value.
    pub fn resume_from(
        saved: &TrainConfig,
        flags: ResumeFlags<'_>,
        overrides: &[String],
    ) -> Result<Self> {
        let conflict = |key: &'static str, have: String, want: String| {
            Err(LearnerError::ResumeConflict { key, have, want })
        };
        if let Some(s) = flags.scenario
            && s != saved.scenario
        {
            return conflict("scenario", saved.scenario.clone(), s.to_string());
        }
        if let Some(a) = flags.algo
            && a != saved.algo
        {
            return conflict("algo", saved.algo.to_string(), a.to_string());
        }
        if let Some(d) = flags.dist
            && d != saved.model.dist
        {
            return conflict("dist", saved.model.dist.to_string(), d.to_string());
        }
        if let Some(h) = flags.hierarchy
            && h != saved.hierarchy.kind
        {
            return conflict("hierarchy", saved.hierarchy.kind.to_string(), h.to_string());
        }
        let mut tree = serde_json::to_value(saved)?;
        for o in overrides {
            let mut probe = tree.clone();
            let key = apply_override(&mut probe, o)?;
            if probe != tree && !RESUME_SAFE_KEYS.contains(&key.as_str()) {
                return Err(LearnerError::ResumeUnsafe {
                    key,
                    safe: RESUME_SAFE_KEYS.join(", "),
                });
            }
            tree = probe;
        }
        Self::from_tree(tree)
    }
}

/// Deep-merges `overlay` into `base`, refusing keys `base` does not have.
pub(crate) fn merge(base: &mut Value, overlay: Value, prefix: &str) -> Result<()> {
    match (base, overlay) {
        (Value::Object(b), Value::Object(o)) => {
            for (k, v) in o {
                let path = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v, &path)?,
                    None => {
                        let mut valid: Vec<String> = b
                            .keys()
                            .map(|k| {
                                if prefix.is_empty() {
                                    k.clone()
                                } else {
                                    format!("{prefix}.{k}")
                                }
                            })
                            .collect();
                        valid.sort();
                        return Err(LearnerError::UnknownKey {
                            key: path,
                            valid: valid.join(", "),
                        });
                    }
                }
            }
            Ok(())
        }
        (slot, v) => {
            *slot = v;
            Ok(())
        }
    }
}

/// Recursively writes `top`'s values over `base` (objects merge key by key; keys `base` lacks
/// are added, and the typed parse afterwards refuses the unknown ones).
fn overlay(base: &mut Value, top: Value) {
    match (base, top) {
        (Value::Object(b), Value::Object(t)) => {
            for (k, v) in t {
                match b.get_mut(&k) {
                    Some(slot) => overlay(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

#[cfg(test)]
mod tests;
