//! `boxpush train`: inline (one process) or a local cluster (a learner and N actors).

use std::path::PathBuf;

use anyhow::{Result, bail};
use boxpush_learner::train::{RunOptions, train_inline};
use boxpush_server::cluster::{ClusterOptions, train_cluster};
use clap::Args;

use crate::args::ConfigArgs;

/// `boxpush train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    #[command(flatten)]
    pub cfg: ConfigArgs,
    /// Train in this process (the rollout worker and the learner share one loop).
    #[arg(long)]
    pub inline: bool,
    /// Actor processes for the local cluster (without --inline).
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// Learner address for the local cluster (default: a free loopback port).
    #[arg(long)]
    pub listen: Option<std::net::SocketAddr>,
    /// Where the local cluster's learner serves Prometheus metrics (default: a free loopback
    /// port; the address is printed, with each actor's).
    #[arg(long)]
    pub metrics_listen: Option<std::net::SocketAddr>,
    /// Run folder for config.json, metrics.jsonl, timings.jsonl and checkpoints/.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Continue from the latest checkpoint in --run-dir.
    #[arg(long)]
    pub resume: bool,
    /// Stop after this many updates (inline).
    #[arg(long)]
    pub max_updates: Option<u64>,
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `boxpush train`. The config is resolved here, once; a cluster's learner and actors
/// receive that value.
pub fn train(a: TrainArgs) -> Result<()> {
    if a.resume && a.run_dir.is_none() {
        bail!("--resume needs --run-dir");
    }
    let cfg = a.cfg.effective(a.run_dir.as_deref(), a.resume)?;
    let run_dir = a.run_dir.unwrap_or_else(|| {
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        PathBuf::from(format!("runs/{}-{}-{stamp}", cfg.scenario, cfg.algo))
    });
    eprintln!("run folder: {}", run_dir.display());
    if !a.inline {
        if a.max_updates.is_some() {
            bail!("--max-updates applies to --inline training");
        }
        return Ok(train_cluster(
            &cfg,
            ClusterOptions {
                actors: a.actors,
                listen: a.listen,
                metrics_listen: a.metrics_listen,
                run_dir,
                resume: a.resume,
                quiet: a.quiet,
            },
        )?);
    }
    let summary = train_inline(
        cfg,
        &RunOptions {
            run_dir: Some(run_dir),
            resume: a.resume,
            max_updates: a.max_updates,
            quiet: a.quiet,
        },
    )?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
