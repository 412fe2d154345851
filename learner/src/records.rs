//! Run folders: `config.json`, `metrics.jsonl`, `timings.jsonl` and `checkpoints/`.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::config::TrainConfig;
use crate::error::{LearnerError, Result};

/// An open run folder. Rows are appended and flushed one by one, so a killed run keeps every
/// row it wrote and a resumed run continues the same files.
pub struct RunDir {
    root: PathBuf,
    metrics: File,
    timings: File,
    ledger: File,
}

/// One trained chunk in `ledger.jsonl`: which actor and session sent it, its id and env
/// steps. The learner process writes a row for every chunk an applied update trained, before
/// the update's checkpoint, tagged with the update's number; a resume drops the rows past its
/// checkpoint with the rest of the records, so the ledger is exactly what the checkpoint holds.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct LedgerEntry {
    /// The sender's actor id.
    pub actor: String,
    /// Its session, as a hash of the session token.
    pub session: String,
    /// The chunk id (per session).
    pub chunk: u64,
    /// Valid env steps of the chunk.
    pub steps: u64,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> LearnerError + '_ {
    move |source| LearnerError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The commit this binary runs from, or "unknown" outside a git checkout.
pub fn git_commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

/// Writes a run folder's `config.json` (the resolved config and the commit) and returns its
/// path: what a run's child processes and later readers load ([`TrainConfig::from_saved`]).
pub fn write_config(root: &Path, cfg: &TrainConfig) -> Result<PathBuf> {
    crate::private::create_dir(root).map_err(io(root))?;
    let config = serde_json::json!({ "config": cfg, "git_commit": git_commit() });
    let path = root.join("config.json");
    crate::private::write(&path, &serde_json::to_vec_pretty(&config)?).map_err(io(&path))?;
    Ok(path)
}

impl RunDir {
    /// Creates (or, when resuming, reopens) a run folder and writes `config.json`. When resuming
    /// from a checkpoint taken at update `U`, rows for updates after `U` are removed: those
    /// updates died with the old process and will be redone, so the records never count an
    /// update twice.
    pub fn open(root: &Path, cfg: &TrainConfig, resumed_at: Option<u64>) -> Result<Self> {
        crate::private::create_dir(root).map_err(io(root))?;
        crate::private::create_dir(&root.join("checkpoints")).map_err(io(root))?;
        if let Some(u) = resumed_at {
            for name in ["metrics.jsonl", "timings.jsonl", "ledger.jsonl"] {
                let p = root.join(name);
                if let Ok(text) = std::fs::read_to_string(&p) {
                    let kept: String = text
                        .lines()
                        .filter(|l| {
                            serde_json::from_str::<serde_json::Value>(l)
                                .ok()
                                .and_then(|v| v["update"].as_u64())
                                .is_some_and(|n| n <= u)
                        })
                        .map(|l| format!("{l}\n"))
                        .collect();
                    crate::private::write(&p, kept.as_bytes()).map_err(io(&p))?;
                }
            }
        }
        write_config(root, cfg)?;
        let append = |name: &str| -> Result<File> {
            let p = root.join(name);
            crate::private::append(&p).map_err(io(&p))
        };
        Ok(Self {
            root: root.to_path_buf(),
            metrics: append("metrics.jsonl")?,
            timings: append("timings.jsonl")?,
            ledger: append("ledger.jsonl")?,
        })
    }

    /// `time/wall_s` of the last metrics row (0 for a new run): a resumed run's wall clock
    /// continues from there, so curves against wall time and wall-time budgets span restarts.
    pub fn last_wall_s(&self) -> f64 {
        std::fs::read_to_string(self.root.join("metrics.jsonl"))
            .ok()
            .and_then(|t| {
                t.lines()
                    .rev()
                    .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            })
            .and_then(|v| v["time/wall_s"].as_f64())
            .unwrap_or(0.0)
    }

    /// The run folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `checkpoints/` inside the run folder.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }

    /// Appends one row to `metrics.jsonl`.
    pub fn metrics(&mut self, row: &impl Serialize) -> Result<()> {
        let p = self.root.join("metrics.jsonl");
        write_row(&mut self.metrics, row).map_err(io(&p))
    }

    /// Appends the chunks update `update` trained to `ledger.jsonl`.
    pub fn ledger(&mut self, update: u64, entries: &[LedgerEntry]) -> Result<()> {
        let p = self.root.join("ledger.jsonl");
        let mut text = Vec::new();
        for e in entries {
            let mut row = serde_json::to_value(e)?;
            row["update"] = update.into();
            text.extend(serde_json::to_vec(&row)?);
            text.push(b'\n');
        }
        self.ledger
            .write_all(&text)
            .and_then(|_| self.ledger.flush())
            .map_err(io(&p))
    }

    /// Appends one row to `timings.jsonl`.
    pub fn timings(&mut self, row: &impl Serialize) -> Result<()> {
        let p = self.root.join("timings.jsonl");
        write_row(&mut self.timings, row).map_err(io(&p))
    }
}

fn write_row(f: &mut File, row: &impl Serialize) -> std::io::Result<()> {
    let mut line = serde_json::to_vec(row).map_err(std::io::Error::other)?;
    line.push(b'\n');
    f.write_all(&line)?;
    f.flush()
}
