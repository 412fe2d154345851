//! `boxpush export`: a checkpoint's acting path as ONNX (`boxpush_policy::export`), with
//! `policy.json` beside it and, for a learned high level, `<stem>-high.onnx`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use boxpush_learner::checkpoint::{self, CheckpointMeta};
use boxpush_learner::config::TrainConfig;
use boxpush_policy::agent::{build_agent, low_level_spec};
use boxpush_policy::export::{DEFAULT_OPSET, ExportInfo, OPSETS, export};
use clap::Args;
use thiserror::Error;

/// `boxpush export`.
#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Checkpoint file, checkpoints/ folder or run folder (its newest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The ONNX file to write; policy.json (and, for a learned high level, <stem>-high.onnx)
    /// go beside it.
    #[arg(long, default_value = "policy.onnx")]
    pub out: PathBuf,
    /// ONNX opset.
    #[arg(long, default_value_t = DEFAULT_OPSET,
          value_parser = clap::value_parser!(i64).range(*OPSETS.start()..=*OPSETS.end()))]
    pub opset: i64,
}

/// Why a checkpoint could not be exported.
#[derive(Debug, Error)]
pub enum ExportError {
    /// Nothing to export where the path points.
    #[error("no checkpoint at {path}: {reason}")]
    NoCheckpoint { path: String, reason: String },
    /// A checkpoint file that cannot be read as one.
    #[error("checkpoint {path} is corrupt: {reason}")]
    Corrupt { path: String, reason: String },
    /// A checkpoint whose config or tensors describe a network this build cannot rebuild.
    #[error("checkpoint {path} has an architecture this build does not know: {reason}")]
    UnknownArchitecture { path: String, reason: String },
    /// Building the graphs failed.
    #[error("exporting {path}: {source}")]
    Build {
        path: String,
        source: boxpush_policy::PolicyError,
    },
    /// Writing an output failed (nothing is left half-written).
    #[error("writing {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
}

/// A stable hash of the resolved config (FNV-1a over its JSON, which serialises fields in
/// declaration order).
fn config_hash(cfg: &TrainConfig) -> String {
    let text = serde_json::to_string(cfg).unwrap_or_default();
    format!("fnv1a64:{:016x}", boxpush_policy::nets::name_hash(&text))
}

/// The checkpoint's metadata, telling a corrupt file from a config this build cannot read.
fn read_meta(path: &Path) -> Result<CheckpointMeta, ExportError> {
    let js = path.with_extension("json");
    let shown = js.display().to_string();
    let bytes = std::fs::read(&js).map_err(|e| ExportError::Corrupt {
        path: shown.clone(),
        reason: e.to_string(),
    })?;
    let mut raw: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| ExportError::Corrupt {
            path: shown.clone(),
            reason: format!("not JSON ({e})"),
        })?;
    let cfg = raw
        .get_mut("config")
        .map(serde_json::Value::take)
        .ok_or_else(|| ExportError::Corrupt {
            path: shown.clone(),
            reason: "no `config`".into(),
        })?;
    let cfg = TrainConfig::from_saved(cfg).map_err(|e| ExportError::UnknownArchitecture {
        path: shown.clone(),
        reason: e.to_string(),
    })?;
    raw["config"] = serde_json::to_value(&cfg).map_err(|e| ExportError::Corrupt {
        path: shown.clone(),
        reason: e.to_string(),
    })?;
    serde_json::from_value(raw).map_err(|e| ExportError::Corrupt {
        path: shown,
        reason: e.to_string(),
    })
}

/// Writes every `(path, bytes)` to a temporary name first, then renames them all: a failure
/// leaves no output behind, and a reader never sees a half-written file.
fn write_all(files: &[(PathBuf, Vec<u8>)]) -> Result<(), ExportError> {
    let tmp = |p: &Path| {
        let mut name = p.file_name().unwrap_or_default().to_os_string();
        name.push(format!(".tmp-{}", std::process::id()));
        p.with_file_name(name)
    };
    let cleanup = |upto: usize| {
        for (p, _) in &files[..upto] {
            let _ = std::fs::remove_file(tmp(p));
        }
    };
    for (k, (p, bytes)) in files.iter().enumerate() {
        if let Err(source) = std::fs::write(tmp(p), bytes) {
            cleanup(k + 1);
            return Err(ExportError::Write {
                path: p.display().to_string(),
                source,
            });
        }
    }
    for (p, _) in files {
        std::fs::rename(tmp(p), p).map_err(|source| {
            cleanup(files.len());
            ExportError::Write {
                path: p.display().to_string(),
                source,
            }
        })?;
    }
    Ok(())
}

/// Runs `boxpush export`.
pub fn run(a: ExportArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    let shown = a.checkpoint.display().to_string();
    let path = checkpoint::resolve(&a.checkpoint).map_err(|e| ExportError::NoCheckpoint {
        path: shown.clone(),
        reason: e.to_string(),
    })?;
    let p = path.display().to_string();
    let meta = read_meta(&path)?;
    let bytes = std::fs::read(&path).map_err(|e| ExportError::Corrupt {
        path: p.clone(),
        reason: e.to_string(),
    })?;
    let cfg = &meta.config;
    let scenario = boxpush_sim::scenarios::build(&cfg.scenario, cfg.env.clone()).map_err(|e| {
        ExportError::UnknownArchitecture {
            path: p.clone(),
            reason: e.to_string(),
        }
    })?;
    let env = scenario.spec();
    let unknown = |e: &dyn std::fmt::Display| ExportError::UnknownArchitecture {
        path: p.clone(),
        reason: e.to_string(),
    };
    let spec = low_level_spec(env, &cfg.hierarchy).map_err(|e| unknown(&e))?;
    checkpoint::check_compatible(&meta, &spec).map_err(|e| unknown(&e))?;
    let (varmap, agent) = build_agent(&cfg.arch(), env, &cfg.hierarchy).map_err(|e| unknown(&e))?;
    boxpush_policy::model::import(&varmap, "", &bytes).map_err(|e| match e {
        boxpush_policy::PolicyError::Candle(_) | boxpush_policy::PolicyError::Safetensors(_) => {
            ExportError::Corrupt {
                path: p.clone(),
                reason: e.to_string(),
            }
        }
        other => unknown(&other),
    })?;
    let file = |p: &Path| {
        p.file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let stem = a
        .out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "policy".into());
    let high_path = a.out.with_file_name(format!("{stem}-high.onnx"));
    let json_path = a.out.with_extension("json");
    let info = ExportInfo {
        scenario: cfg.scenario.clone(),
        algo: cfg.algo.to_string(),
        policy_version: meta.version,
        config_hash: config_hash(cfg),
        boxpush_version: env!("CARGO_PKG_VERSION").to_string(),
        checkpoint: p.clone(),
        model_file: file(&a.out),
        high_model_file: file(&high_path),
    };
    let out = export(&agent, env, &info, a.opset).map_err(|source| ExportError::Build {
        path: p.clone(),
        source,
    })?;
    let mut files = Vec::new();
    if let Some(h) = out.high {
        files.push((high_path.clone(), h));
    }
    let json = serde_json::to_vec_pretty(&out.policy_json)?;
    files.push((json_path.clone(), json));
    let model_bytes = out.model.len();
    files.push((a.out.clone(), out.model));
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| ExportError::Write {
            path: dir.display().to_string(),
            source,
        })?;
    }
    write_all(&files)?;
    println!(
        "{}",
        serde_json::json!({
            "checkpoint": p,
            "model": a.out.display().to_string(),
            "model_bytes": model_bytes,
            "high_model": (files.len() == 3).then(|| high_path.display().to_string()),
            "policy_json": json_path.display().to_string(),
            "opset": a.opset,
            "seconds": start.elapsed().as_secs_f64(),
        })
    );
    Ok(())
}
