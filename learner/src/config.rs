//! The training config: every hyperparameter under cleanrl's name, loaded from TOML, with
//! `--set key=value` overrides, resolved in one place.
//!
//! Resolution order: the algorithm's preset defaults → the scenario's preset (under `env`) → the
//! TOML file → `--set` overrides. The whole tree is parsed with `deny_unknown_fields` at the end,
//! so a misspelt key in a file or on the command line is an error that lists the valid keys.

use boxpush_sim::ScenarioConfig;
use boxpush_sim::config::set_path;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::algo::Algo;
use crate::dist::DistKind;
use crate::error::{LearnerError, Result};

/// One stage of a curriculum: the run's scenario config with `set` applied (keys as under
/// `env`, e.g. `large_box.friction=0.2`), trained until the training window's fraction of boxes
/// delivered reaches `advance_at`. After the last stage the run trains on its own scenario
/// config. Stages may change physics, goals, arena and episode length, but not what the
/// network sees (the number of robots and boxes): warm-start with `--init-from` and the entity
/// encoder for that.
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

/// Everything `boxpush train` needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Scenario name.
    pub scenario: String,
    /// Algorithm.
    pub algo: Algo,
    /// Action distribution.
    pub dist: DistKind,
    /// Seed of envs, initialisation and sampling.
    pub seed: u64,
    /// Stop after this many env steps.
    pub total_timesteps: u64,
    /// Also stop after this many seconds of training in this process (0: no wall-time budget).
    /// The final checkpoint is written either way, so a run cut by its clock is still evaluable.
    #[serde(default)]
    pub max_wall_secs: f64,
    /// Envs per rollout (per actor).
    pub num_envs: usize,
    /// Steps per env per update (GRPO/TGRPO: the episode length is used).
    pub num_steps: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Linearly anneal the learning rate to 0 over `total_timesteps`.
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
    /// gradients summed in shard order (the update is the same whatever the thread count;
    /// a minibatch gets at most one shard per 512 robot rows;
    /// 1 = one pass on the calling thread; runs recorded before this key existed read 1).
    #[serde(default = "one_shard")]
    pub update_shards: usize,
    /// Normalise advantages per minibatch.
    pub norm_adv: bool,
    /// PPO clip ε.
    pub clip_coef: f32,
    /// Decoupled PPO (Hilton et al. 2022): clip against the learner's policy at the start of
    /// each update and weight samples by a truncated π_prox / π_behaviour, so data from an
    /// older policy (distributed actors) still teaches instead of being dropped.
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
    /// Normalise observations with running statistics that travel with the weights.
    pub obs_norm: bool,
    /// Floor on the std observation features are divided by (see `ObsStats::affine`).
    pub obs_norm_min_std: f32,
    /// Divide rewards by the running std of the discounted return (cleanrl's
    /// `NormalizeReward`), so the critic and advantages see unit-scale signals whatever the
    /// reward weights.
    pub reward_scale: bool,
    /// Observation encoder of actor and critic: `mlp` (flat) or `entity` (attention over box
    /// and robot tokens; weights independent of the number of boxes and robots).
    pub encoder: boxpush_policy::model::Encoder,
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
    /// Episodes per group for GRPO/TGRPO (group reset); 1 otherwise.
    pub group_size: usize,
    /// β of the KL(π‖π_ref) penalty (GRPO/TGRPO; 0 disables).
    pub kl_coef: f32,
    /// Refresh the reference policy every K updates.
    pub ref_update_interval: u64,
    /// TGRPO α1 (step-level weight).
    pub tgrpo_alpha1: f32,
    /// Actors wait after each chunk for the weights trained on it (up to a couple of
    /// seconds, so a dead peer cannot stall the others): with `num_envs` split among the
    /// actors, each update then trains on chunks of the current policy only, as inline
    /// training does, while the actors still step their envs in parallel.
    #[serde(default)]
    pub lockstep_actors: bool,
    /// With `lockstep_actors`: 0 = each chunk is made by the weights that train it; 1 = actors
    /// collect the next chunk while the learner trains on the last (policy lag exactly 1,
    /// collection and training overlapped).
    #[serde(default)]
    pub lockstep_lag: u64,
    /// GRPO's baseline: `false` gives every step of an episode the group-normalised episode
    /// return (Shao et al. 2024, outcome supervision); `true` compares each step's discounted
    /// return-to-go with the same step of the other episodes of the group, so an action is
    /// credited only with what followed it.
    #[serde(default)]
    pub grpo_to_go: bool,
    /// TGRPO α2 (trajectory-level weight).
    pub tgrpo_alpha2: f32,
    /// TGRPO's step-level term `S`: `to_go` (normalised step rewards summed to go, one baseline
    /// for the whole group) or `group` (each step's return-to-go against the same step of the
    /// group's other episodes, GRPO's per-step baseline).
    #[serde(default)]
    pub tgrpo_step: crate::advantage::TgrpoStep,
    /// Env-stepping threads per rollout worker.
    pub threads: usize,
    /// The box-assignment layer (seed 001's hierarchy): `hierarchy.kind` = none, scripted or
    /// learned.
    pub hierarchy: boxpush_policy::hierarchy::HierarchyConfig,
    /// Entropy bonus of the learned high level's choices (`hierarchy.kind = learned`).
    pub hierarchy_ent_coef: f32,
    /// Checkpoint the run was warm-started from (`train --init-from`); empty for none.
    pub init_from: String,
    /// Curriculum stages before the run's own scenario config (empty: none).
    pub curriculum: Vec<Stage>,
    /// Write a checkpoint every N updates (0 = only at the end).
    pub checkpoint_interval: u64,
    /// Stop after this many consecutive refused (non-finite) updates.
    pub max_bad_updates: u32,
    /// Evaluate success over this many finished training episodes for the logged metrics.
    pub stats_window: usize,
    /// Scenario config (starts as the scenario's preset).
    pub env: ScenarioConfig,
}

impl TrainConfig {
    /// Defaults of an algorithm on a scenario: the values that learn.
    pub fn preset(scenario: &str, algo: Algo) -> Result<Self> {
        let env = boxpush_sim::scenarios::preset(scenario)
            .map_err(|e| LearnerError::config(e.to_string()))?;
        let grouped = algo.parts().grouped;
        let mut c = Self {
            scenario: scenario.to_string(),
            algo,
            dist: DistKind::Normal,
            seed: 1,
            total_timesteps: 2_000_000,
            max_wall_secs: 0.0,
            num_envs: 32,
            num_steps: 64,
            learning_rate: 3e-4,
            anneal_lr: false,
            gamma: 0.99,
            gae_lambda: 0.95,
            num_minibatches: 4,
            update_epochs: 4,
            update_shards: 2,
            norm_adv: true,
            clip_coef: 0.2,
            decoupled: true,
            is_clip: 1.0,
            clip_vloss: false,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            target_kl: 0.0,
            huber_delta: 0.0,
            value_norm: true,
            obs_norm: true,
            obs_norm_min_std: 1.0,
            reward_scale: true,
            encoder: boxpush_policy::model::Encoder::Mlp,
            embed_dim: 32,
            hidden: vec![64, 64],
            agent_id: false,
            init_log_std: -0.5,
            max_log_std: boxpush_policy::model::default_max_log_std(),
            gnn_dim: 32,
            comm_radius: 0.0,
            group_size: 1,
            kl_coef: 0.0,
            ref_update_interval: 10,
            // docs/results.md, "critic-less": the per-step group baseline as S, weighted above
            // the episode-level T, learns pair-large 3.75× better than S = normalised rewards
            // to go with α1 0.5, α2 1 (0.60 against 0.16 in 5 M steps); α2 0.25 (below)
            // another 1.2–1.4× (0.86 / 0.90 against 0.60 / 0.80, seeds 1 / 2).
            tgrpo_alpha1: 1.0,
            grpo_to_go: false,
            lockstep_actors: true,
            lockstep_lag: 0,
            tgrpo_alpha2: 0.25,
            tgrpo_step: crate::advantage::TgrpoStep::Group,
            threads: 1,
            hierarchy: boxpush_policy::hierarchy::HierarchyConfig::default(),
            hierarchy_ent_coef: 0.01,
            init_from: String::new(),
            curriculum: Vec::new(),
            checkpoint_interval: 20,
            max_bad_updates: 5,
            stats_window: 100,
            env,
        };
        if grouped {
            // Seed 003: critic-less GRPO wants more samples per update (groups of 8).
            c.group_size = 8;
            c.num_envs = 32;
            c.kl_coef = 0.02;
            // docs/results.md, "critic-less": at 3e-4 the updates stayed far inside the
            // trust region (approx_kl ≈ 0.001, clipfrac ≈ 1 %); 1e-3 learns pair-large
            // 1.5–2.7× better in 5 M steps (grpo 0.81–0.85, tgrpo 0.60–0.80 over two seeds).
            c.learning_rate = 1e-3;
            c.norm_adv = false;
            // docs/results.md, "critic-less": with Normal actions the mean drifts past the
            // action bounds (the env clips, so nothing pulls it back) and tgrpo diverged; the
            // bounded Beta learns. Seed 002's budget for pair-large is 5 M steps.
            c.dist = DistKind::Beta;
            c.total_timesteps = 5_000_000;
            // docs/results.md: the per-step group baseline learns about twice as fast as the
            // episode-level one (`grpo_to_go=false`, seed 003's form).
            c.grpo_to_go = true;
        }
        if (scenario == "pair-large" || scenario == "transport") && !grouped {
            // docs/results.md, "No regression": on pair-large without an entropy bonus the
            // Normal's std collapsed (entropy below 0) before the pair learned to push, and
            // runs stalled at 0.3-0.5 success; at 0.01 the cluster evaluates at 0.94-0.98 on
            // seeds 1-6. "Transport": with no bonus mappo delivered nothing in 3 M steps on
            // two seeds; at 0.01 it delivers 0.47 / 0.00 / 0.22 / 0.02 / 0.20 (seeds 1-5) in
            // 3 M steps, and 0.32 / 0.42 / 0.30 / 0.29 / 0.28 in 6 M.
            c.ent_coef = 0.01;
            // The budgets docs/results.md reports them at: pair-large about 1.5 minutes of
            // the cluster, transport about 2.5. pair-large mappo at 3 M steps gave 0.93-1.00
            // on cluster seeds 1-6, two of them below 0.95; at 5 M, 0.96-1.00, and 0.97-1.00
            // inline on seeds 1-3 ("No regression").
            c.total_timesteps = if scenario == "transport" {
                6_000_000
            } else {
                5_000_000
            };
        }
        if scenario.starts_with("warehouse") {
            // docs/results.md, "warehouse": the scripted box assignment with an egocentric
            // low-level view, Beta actions, two epochs and a larger step learn the warehouse
            // within the README's 15-minute budget; the wall-time cap keeps the default run
            // inside it on a slower machine (the last checkpoint is written either way).
            c.dist = DistKind::Beta;
            c.hierarchy.kind = boxpush_policy::hierarchy::HierarchyKind::Scripted;
            c.update_epochs = 2;
            if !grouped {
                c.learning_rate = 1e-3;
            }
            // docs/results.md, "warehouse": annealed to 0 over the step budget (cleanrl's
            // default), the 15-minute default went from 0.575 / 0.27 to 0.603 / 0.35 (boxes /
            // full success, seed 1) and 30 minutes on seed 2 from 0.603 / 0.23 to 0.757 / 0.48;
            // at a constant rate the curves turned noisy past ~20 M steps.
            c.anneal_lr = true;
            // About 14 minutes of the lockstep cluster on 2 cores (≈ 25 k env-steps/s);
            // the wall-time cap ends it first on a slower machine.
            c.total_timesteps = 20_000_000;
            c.max_wall_secs = 840.0;
        }
        Ok(c)
    }

    /// Resolves the effective config from the CLI's choices, an optional TOML text and
    /// `key=value` overrides (top-level keys, or `env.<scenario key>`).
    pub fn resolve(
        scenario: Option<&str>,
        algo: Option<&str>,
        toml_text: Option<&str>,
        overrides: &[String],
    ) -> Result<Self> {
        let file: Value = match toml_text {
            Some(t) => {
                let v: toml::Value = toml::from_str(t)
                    .map_err(|e| LearnerError::config(format!("config file: {e}")))?;
                serde_json::to_value(v).map_err(|e| LearnerError::config(e.to_string()))?
            }
            None => Value::Object(Default::default()),
        };
        // The preset depends on the scenario and the algorithm, so find those first: `--set`
        // beats the file, which beats the flags' defaults.
        let pick = |key: &str, flag: Option<&str>, default: &str| -> String {
            let from_set = overrides
                .iter()
                .rev()
                .find_map(|o| o.strip_prefix(&format!("{key}=")).map(str::to_string));
            let from_file = file.get(key).and_then(Value::as_str).map(str::to_string);
            from_set
                .or(flag.map(str::to_string))
                .or(from_file)
                .unwrap_or_else(|| default.to_string())
        };
        let scenario = pick(
            "scenario",
            scenario,
            boxpush_sim::scenarios::DEFAULT_SCENARIO,
        );
        let algo: Algo = pick("algo", algo, "ippo").parse()?;
        let base = Self::preset(&scenario, algo)?;
        let mut tree =
            serde_json::to_value(&base).map_err(|e| LearnerError::config(e.to_string()))?;
        merge(&mut tree, file, "")?;
        for o in overrides {
            let (k, v) = boxpush_sim::config::parse_override(o)
                .map_err(|e| LearnerError::config(e.to_string()))?;
            set_path(&mut tree, &k, v).map_err(|e| LearnerError::config(e.to_string()))?;
        }
        // The CLI flags pin the scenario and algorithm names chosen above.
        tree["scenario"] = Value::String(scenario);
        tree["algo"] = Value::String(algo.name().into());
        Self::from_tree(tree)
    }

    /// The config a merged key tree describes, with its defaults made explicit, validated.
    fn from_tree(tree: Value) -> Result<Self> {
        let mut cfg: Self = serde_json::from_value(tree)
            .map_err(|e| LearnerError::config(format!("config: {e}")))?;
        // The run's config.json records the period it used, whatever later defaults become.
        cfg.hierarchy.decide_every = Some(cfg.hierarchy.decide_every());
        // A learned level decides for the team at once and is kickstarted by the scripted
        // level as teacher unless told otherwise (docs/results.md, "The joint decision"). Both
        // are recorded; a checkpoint that lacks them was trained without them and loads so
        // (`checkpoint::load`).
        if cfg.hierarchy.kind == boxpush_policy::hierarchy::HierarchyKind::Learned {
            cfg.hierarchy.joint.get_or_insert(true);
            cfg.hierarchy.teacher_coef.get_or_insert(1.0);
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Rejects configs that cannot train.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(LearnerError::config(m));
        if self.num_envs == 0
            || self.num_steps == 0
            || self.num_minibatches == 0
            || self.update_epochs == 0
            || self.update_shards == 0
        {
            return bad(
                "num_envs, num_steps, num_minibatches, update_epochs and update_shards must be at least 1"
                    .into(),
            );
        }
        if self.group_size == 0 || !self.num_envs.is_multiple_of(self.group_size) {
            return bad(format!(
                "num_envs ({}) must be a multiple of group_size ({})",
                self.num_envs, self.group_size
            ));
        }
        if self.algo.parts().grouped && self.group_size < 2 {
            return bad(format!("{} needs group_size >= 2", self.algo));
        }
        if !(self.max_wall_secs.is_finite() && self.max_wall_secs >= 0.0) {
            return bad(format!(
                "max_wall_secs must be a non-negative number of seconds, got {}",
                self.max_wall_secs
            ));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad(format!(
                "learning_rate must be positive, got {}",
                self.learning_rate
            ));
        }
        let cap_ok = self.max_log_std.is_finite()
            && self.max_log_std <= 20.0
            && self.init_log_std <= self.max_log_std;
        if !cap_ok {
            return bad(format!(
                "max_log_std must be a number in [init_log_std, 20] (init_log_std = {}), got {}",
                self.init_log_std, self.max_log_std
            ));
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            return bad("gamma and gae_lambda must be in [0, 1]".into());
        }
        if self.hierarchy.decide_every() == 0 {
            return bad("hierarchy.decide_every must be at least 1".into());
        }
        let h = &self.hierarchy;
        let teacher_ok = h.teacher_weight().is_finite()
            && h.teacher_weight() >= 0.0
            && h.teacher_frac.is_finite()
            && h.teacher_frac > 0.0;
        if !teacher_ok {
            return bad(format!(
                "hierarchy.teacher_coef must be a number ≥ 0 and hierarchy.teacher_frac a number > 0, got {} and {}",
                h.teacher_weight(),
                h.teacher_frac
            ));
        }
        if h.teacher_weight() > 0.0 && h.kind != boxpush_policy::hierarchy::HierarchyKind::Learned {
            return bad(format!(
                "hierarchy.teacher_coef trains a learned high level toward the scripted one; this run's hierarchy is {}",
                h.kind
            ));
        }
        if h.joint == Some(true) && h.kind != boxpush_policy::hierarchy::HierarchyKind::Learned {
            return bad(format!(
                "hierarchy.joint makes a learned high level decide for the team at once; this run's hierarchy is {}",
                h.kind
            ));
        }
        if self.hierarchy.kind == boxpush_policy::hierarchy::HierarchyKind::Learned
            && self.algo.parts().grouped
        {
            return bad(format!(
                "hierarchy = learned trains its high level with a critic; {} has none (use ippo, mappo, gppo or hetgppo)",
                self.algo
            ));
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return bad("hidden must list at least one positive width".into());
        }
        self.env
            .validate()
            .map_err(|e| LearnerError::config(e.to_string()))?;
        let base = self.rollout_at(self.curriculum.len())?.scenario()?.1;
        for (i, st) in self.curriculum.iter().enumerate() {
            let spec = self.rollout_at(i)?.scenario()?.1;
            if (spec.agents, spec.obs_dim, spec.state_dim)
                != (base.agents, base.obs_dim, base.state_dim)
            {
                return bad(format!(
                    "curriculum stage `{}` changes what the network sees (agents/obs/state {}/{}/{} instead of {}/{}/{}); stages may change physics, goals and episode length, not the number of robots or boxes (warm-start with --init-from for that)",
                    st.name,
                    spec.agents,
                    spec.obs_dim,
                    spec.state_dim,
                    base.agents,
                    base.obs_dim,
                    base.state_dim
                ));
            }
            if !(0.0..=1.0).contains(&st.advance_at) {
                return bad(format!(
                    "curriculum stage `{}`: advance_at must be in [0, 1]",
                    st.name
                ));
            }
        }
        Ok(())
    }

    /// The scenario config of curriculum stage `stage` (`curriculum.len()` or more: the run's
    /// own).
    pub fn env_at(&self, stage: usize) -> Result<ScenarioConfig> {
        let mut env = self.env.clone();
        if let Some(st) = self.curriculum.get(stage) {
            env.apply_overrides(&st.set).map_err(|e| {
                LearnerError::config(format!("curriculum stage `{}`: {e}", st.name))
            })?;
        }
        Ok(env)
    }

    /// Steps per update across the rollout (env steps).
    pub fn batch_env_steps(&self) -> usize {
        self.num_envs * self.rollout_len()
    }

    /// Rollout length per update: GRPO/TGRPO collect whole episodes.
    pub fn rollout_len(&self) -> usize {
        if self.algo.parts().grouped {
            self.env.max_steps as usize
        } else {
            self.num_steps
        }
    }

    /// The policy architecture this config trains.
    pub fn arch(&self) -> boxpush_policy::model::Arch {
        let parts = self.algo.parts();
        boxpush_policy::model::Arch {
            graph: parts.graph,
            per_robot: parts.per_robot,
            encoder: self.encoder,
            embed_dim: self.embed_dim,
            obs_norm: self.obs_norm,
            hidden: self.hidden.clone(),
            agent_id: self.agent_id,
            gnn_dim: self.gnn_dim,
            comm_radius: (self.comm_radius > 0.0).then_some(self.comm_radius),
            dist: self.dist,
            init_log_std: self.init_log_std,
            max_log_std: self.max_log_std,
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
            num_envs: self.num_envs,
            steps: self.rollout_len(),
            group_size: self.group_size,
            seed: self.seed,
            threads: self.threads,
            hierarchy: self.hierarchy.clone(),
            lockstep: self.lockstep_actors,
            lockstep_lag: self.lockstep_lag,
        }
    }

    /// Pretty TOML for `boxpush config show`.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string_pretty(self).map_err(|e| LearnerError::config(e.to_string()))
    }
}

fn one_shard() -> usize {
    1
}

/// Keys that may change when a run resumes: none of them changes a tensor's shape or what the
/// observations mean, so the checkpoint's weights and optimiser state stay valid.
pub const RESUME_SAFE_KEYS: &[&str] = &[
    "total_timesteps",
    "max_wall_secs",
    "learning_rate",
    "anneal_lr",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "clip_coef",
    "target_kl",
    "update_epochs",
    "update_shards",
    "num_minibatches",
    "num_envs",
    "num_steps",
    "threads",
    "checkpoint_interval",
    "max_bad_updates",
    "stats_window",
    "kl_coef",
    "ref_update_interval",
    "is_clip",
    "decoupled",
    "norm_adv",
    "clip_vloss",
    "huber_delta",
    "gamma",
    "gae_lambda",
    "tgrpo_alpha1",
    "grpo_to_go",
    "lockstep_actors",
    "lockstep_lag",
    "tgrpo_alpha2",
    "tgrpo_step",
];

impl TrainConfig {
    /// The config of a resumed run: the run's own `saved` config, with `overrides` applied
    /// where they are safe ([`RESUME_SAFE_KEYS`]). A flag or override that would change the
    /// network's shapes (scenario, algorithm, distribution, hierarchy, widths, scenario
    /// config) is an error naming it, unless it repeats the saved value.
    pub fn resume_from(
        saved: &TrainConfig,
        flags: &[(&str, Option<&str>)],
        overrides: &[String],
    ) -> Result<Self> {
        let mut tree =
            serde_json::to_value(saved).map_err(|e| LearnerError::config(e.to_string()))?;
        for (key, value) in flags {
            let Some(v) = value else { continue };
            let have = match *key {
                "hierarchy" => saved.hierarchy.kind.to_string(),
                "dist" => saved.dist.to_string(),
                "algo" => saved.algo.to_string(),
                "scenario" => saved.scenario.clone(),
                _ => continue,
            };
            if have != *v {
                return Err(LearnerError::config(format!(
                    "--{key} {v} conflicts with the run being resumed, which trains {key} = {have}: its checkpoint has the shapes of {have}; start a new run (another --run-dir) to change it"
                )));
            }
        }
        for o in overrides {
            let (k, v) = boxpush_sim::config::parse_override(o)
                .map_err(|e| LearnerError::config(e.to_string()))?;
            let mut probe = tree.clone();
            set_path(&mut probe, &k, v).map_err(|e| LearnerError::config(e.to_string()))?;
            if probe != tree && !RESUME_SAFE_KEYS.contains(&k.as_str()) {
                return Err(LearnerError::config(format!(
                    "`{k}` cannot change when a run resumes (it changes the network or what it sees); keys that can: {}",
                    RESUME_SAFE_KEYS.join(", ")
                )));
            }
            tree = probe;
        }
        Self::from_tree(tree)
    }
}

/// Deep-merges `overlay` into `base`, refusing keys `base` does not have.
fn merge(base: &mut Value, overlay: Value, prefix: &str) -> Result<()> {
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
                        let mut valid: Vec<&String> = b.keys().collect();
                        valid.sort();
                        return Err(LearnerError::config(format!(
                            "unknown config key `{path}`; valid keys: {}",
                            valid
                                .iter()
                                .map(|s| s.as_str())
                                .collect::<Vec<_>>()
                                .join(", ")
                        )));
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
