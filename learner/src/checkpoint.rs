//! Checkpoints: `checkpoints/update_NNNNNN.safetensors` (weights and Adam moments) next to
//! `update_NNNNNN.json` (config, counters, value-norm statistics). Both are written to a
//! temporary name and renamed, the JSON last, so a crash or a full disk never leaves a
//! half-written checkpoint that `--resume` would pick up.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::advantage::RunningMeanStd;
use crate::config::TrainConfig;
use crate::error::{LearnerError, Result};
use crate::ppo::Learner;
use boxpush_policy::model::{NetSpec, named_vars};

/// Everything but the tensors.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Effective training config (scenario config included).
    pub config: TrainConfig,
    /// Updates applied.
    pub updates: u64,
    /// Weight version.
    pub version: u64,
    /// Env steps consumed.
    pub env_steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Robots per env the weights were trained for.
    pub agents: usize,
    /// Observation length the weights were trained for.
    pub obs_dim: usize,
    /// Global state length.
    pub state_dim: usize,
    /// Value-normalisation statistics (f64, exact through JSON).
    pub value_rms: Option<RunningMeanStd>,
    /// Reward-scale statistics.
    #[serde(default)]
    pub ret_rms: Option<RunningMeanStd>,
    /// Observation statistics (the actor's `obs_norm` tensors are derived from these).
    #[serde(default)]
    pub obs_stats: Option<boxpush_policy::obs_norm::ObsStats>,
    /// Curriculum stage.
    #[serde(default)]
    pub stage: usize,
    /// The learned high level's value-normalisation statistics.
    #[serde(default)]
    pub high_value_rms: Option<RunningMeanStd>,
    /// Commit of the code that wrote it.
    pub git_commit: String,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> LearnerError + '_ {
    move |source| LearnerError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Writes a checkpoint of `learner` into `dir`; returns the `.safetensors` path.
pub fn save(dir: &Path, learner: &Learner, episodes: u64) -> Result<PathBuf> {
    crate::private::create_dir(dir).map_err(io(dir))?;
    let stem = format!("update_{:06}", learner.updates);
    let mut tensors: Vec<(String, Tensor)> = named_vars(&learner.model.varmap, "")
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    tensors.extend(learner.opt.state()?);
    if let Some(h) = &learner.high {
        tensors.extend(
            h.named_vars()
                .into_iter()
                .map(|(k, v)| (k, v.as_tensor().clone())),
        );
        // The high level's Adam state, under `hl.` so its names (and `adam.step`) do not
        // collide with the low level's.
        tensors.extend(
            h.opt
                .state()?
                .into_iter()
                .map(|(k, v)| (format!("hl.{k}"), v)),
        );
    }
    let bytes = safetensors::tensor::serialize(tensors, None)?;
    let st = dir.join(format!("{stem}.safetensors"));
    let meta = CheckpointMeta {
        config: learner.cfg.clone(),
        updates: learner.updates,
        version: learner.version,
        env_steps: learner.env_steps,
        episodes,
        agents: learner.spec.agents,
        obs_dim: learner.spec.obs_dim,
        state_dim: learner.spec.state_dim,
        value_rms: learner.value_rms.clone(),
        ret_rms: learner.ret_rms.clone(),
        obs_stats: learner.obs_stats.clone(),
        stage: learner.stage,
        high_value_rms: learner.high.as_ref().map(|h| h.value_rms.clone()),
        git_commit: crate::records::git_commit(),
    };
    let js = dir.join(format!("{stem}.json"));
    write_atomic(&st, &bytes)?;
    write_atomic(&js, &serde_json::to_vec_pretty(&meta)?)?;
    Ok(st)
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    crate::private::write(path, bytes).map_err(io(path))
}

/// The update number in a checkpoint's file name (`update_000123.safetensors` → 123).
fn update_number(p: &Path) -> Option<u64> {
    p.file_stem()?
        .to_str()?
        .strip_prefix("update_")?
        .parse()
        .ok()
}

/// Resolves a checkpoint path: a `.safetensors` file, a `checkpoints/` folder or a run folder
/// (the latest complete checkpoint in it).
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    let dir = if path.join("checkpoints").is_dir() {
        path.join("checkpoints")
    } else {
        path.to_path_buf()
    };
    // The newest is the highest update number, compared as a number (names compared as text
    // would put update_1000000 before update_999999).
    let mut best: Option<(u64, PathBuf)> = None;
    for entry in std::fs::read_dir(&dir).map_err(io(&dir))? {
        let p = entry.map_err(io(&dir))?.path();
        let complete =
            p.extension().is_some_and(|e| e == "safetensors") && p.with_extension("json").is_file();
        let Some(n) = update_number(&p).filter(|_| complete) else {
            continue;
        };
        if best.as_ref().is_none_or(|(b, _)| n > *b) {
            best = Some((n, p));
        }
    }
    let best = best.map(|(_, p)| p);
    best.ok_or_else(|| LearnerError::NoCheckpoint {
        dir: dir.display().to_string(),
    })
}

/// Reads a checkpoint's metadata and tensors.
pub fn load(path: &Path) -> Result<(CheckpointMeta, HashMap<String, Tensor>)> {
    let path = resolve(path)?;
    let js = path.with_extension("json");
    let mut raw: serde_json::Value = serde_json::from_slice(&std::fs::read(&js).map_err(io(&js))?)?;
    // The config is read as a saved config: older checkpoints' flat keys are migrated, and
    // keys they predate take their scenario's preset values.
    let config = TrainConfig::from_saved(
        raw.get_mut("config")
            .map(serde_json::Value::take)
            .unwrap_or_default(),
    )?;
    raw["config"] = serde_json::to_value(&config)?;
    let meta: CheckpointMeta = serde_json::from_value(raw)?;
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
    Ok((meta, tensors))
}

/// Checks that a checkpoint fits a scenario's shapes, with an error naming both.
pub fn check_compatible(meta: &CheckpointMeta, spec: &NetSpec) -> Result<()> {
    if meta.agents != spec.agents
        || meta.obs_dim != spec.obs_dim
        || meta.state_dim != spec.state_dim
    {
        return Err(LearnerError::Incompatible {
            path: "the checkpoint".into(),
            agents: meta.agents,
            obs_dim: meta.obs_dim,
            state_dim: meta.state_dim,
            want_agents: spec.agents,
            want_obs: spec.obs_dim,
            want_state: spec.state_dim,
        });
    }
    Ok(())
}

/// Rebuilds a learner from a checkpoint: weights, optimiser state and counters. `config`, when
/// given, replaces the checkpoint's own (a resume with safe overrides, see
/// [`TrainConfig::resume_from`]).
pub fn restore(
    path: &Path,
    spec: NetSpec,
    config: Option<TrainConfig>,
) -> Result<(Learner, CheckpointMeta)> {
    let (meta, tensors) = load(path)?;
    check_compatible(&meta, &spec)?;
    let mut learner = Learner::new(config.unwrap_or_else(|| meta.config.clone()), spec)?;
    for (name, var) in named_vars(&learner.model.varmap, "") {
        let t = tensors
            .get(&name)
            .ok_or_else(|| LearnerError::MissingTensor {
                path: path.display().to_string(),
                tensor: name.clone(),
            })?;
        if t.dims() != var.dims() {
            return Err(LearnerError::shape(
                format!("checkpoint `{name}`"),
                format!("{:?}", var.dims()),
                format!("{:?}", t.dims()),
            ));
        }
        var.set(t)?;
    }
    learner.opt.load_state(tensors.iter())?;
    learner.updates = meta.updates;
    learner.version = meta.version;
    learner.env_steps = meta.env_steps;
    learner.stage = meta.stage;
    if let Some(h) = learner.high.as_mut() {
        for (name, var) in h.named_vars() {
            let t = tensors
                .get(&name)
                .ok_or_else(|| LearnerError::MissingTensor {
                    path: path.display().to_string(),
                    tensor: name.clone(),
                })?;
            var.set(t)?;
        }
        let hl: Vec<(String, Tensor)> = tensors
            .iter()
            .filter_map(|(k, v)| k.strip_prefix("hl.").map(|s| (s.to_string(), v.clone())))
            .collect();
        h.opt.load_state(hl.iter().map(|(k, v)| (k, v)))?;
        if let Some(r) = &meta.high_value_rms {
            h.value_rms = r.clone();
        }
    }
    if let (Some(rms), Some(saved)) = (learner.value_rms.as_mut(), meta.value_rms.as_ref()) {
        *rms = saved.clone();
    }
    if let (Some(rms), Some(saved)) = (learner.ret_rms.as_mut(), meta.ret_rms.as_ref()) {
        *rms = saved.clone();
    }
    if let (Some(st), Some(saved)) = (learner.obs_stats.as_mut(), meta.obs_stats.as_ref()) {
        *st = saved.clone();
    }
    learner.refresh_reference()?;
    learner.write_obs_norm()?;
    Ok((learner, meta))
}
