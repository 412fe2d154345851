//! `boxpush train`, `boxpush config show` and `boxpush eval`.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use boxpush_learner::config::TrainConfig;
use boxpush_learner::eval::evaluate;
use boxpush_learner::train::{RunOptions, train_inline};
use clap::Args;

/// Flags that pick the effective config (shared by train, learner and config show).
#[derive(Args, Clone, Debug)]
pub struct ConfigArgs {
    /// Scenario (see `boxpush sim scenarios`).
    #[arg(long)]
    pub scenario: Option<String>,
    /// Algorithm: ippo, mappo, gppo, hetgppo, grpo, tgrpo.
    #[arg(long)]
    pub algo: Option<String>,
    /// Action distribution: normal or beta.
    #[arg(long)]
    pub dist: Option<String>,
    /// Box assignment layer (seed 001's hierarchy): none, scripted or learned.
    #[arg(long)]
    pub hierarchy: Option<String>,
    /// Warm-start from another run's checkpoint (file, checkpoints/ or run folder): tensors
    /// with the same name and shape are copied; recorded in config.json as `init_from`.
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// TOML config file (keys as printed by `boxpush config show`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config key: `--set learning_rate=1e-3 --set env.agents=1`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

impl ConfigArgs {
    /// Resolves the effective config.
    pub fn resolve(&self) -> Result<TrainConfig> {
        let text = match &self.config {
            Some(p) => Some(
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            ),
            None => None,
        };
        let mut set = self.set.clone();
        if let Some(d) = &self.dist {
            d.parse::<boxpush_learner::dist::DistKind>()?;
            set.push(format!("dist={d}"));
        }
        if let Some(h) = &self.hierarchy {
            h.parse::<boxpush_policy::hierarchy::HierarchyKind>()?;
            set.push(format!("hierarchy.kind={h}"));
        }
        if let Some(p) = &self.init_from {
            if !p.exists() {
                bail!(
                    "--init-from {}: no such checkpoint or run folder",
                    p.display()
                );
            }
            set.push(format!(
                "init_from={}",
                serde_json::to_string(&p.display().to_string())?
            ));
        }
        Ok(TrainConfig::resolve(
            self.scenario.as_deref(),
            self.algo.as_deref(),
            text.as_deref(),
            &set,
        )?)
    }
}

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
    /// Stop after this many updates.
    #[arg(long)]
    pub max_updates: Option<u64>,
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `boxpush train`.
pub fn train(a: TrainArgs) -> Result<()> {
    let cfg = a.cfg.resolve()?;
    if a.resume && a.run_dir.is_none() {
        bail!("--resume needs --run-dir");
    }
    let run_dir = a.run_dir.or_else(|| {
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        Some(PathBuf::from(format!(
            "runs/{}-{}-{stamp}",
            cfg.scenario, cfg.algo
        )))
    });
    if let Some(d) = &run_dir {
        eprintln!("run folder: {}", d.display());
    }
    if !a.inline {
        return crate::dist_cmd::train_cluster(
            &a.cfg,
            a.actors,
            a.listen,
            a.metrics_listen,
            run_dir,
            a.resume,
            a.quiet,
        );
    }
    let summary = train_inline(
        cfg,
        &RunOptions {
            run_dir,
            resume: a.resume,
            max_updates: a.max_updates,
            quiet: a.quiet,
        },
    )?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

/// Prints the effective config as TOML.
pub fn config_show(c: ConfigArgs) -> Result<()> {
    print!("{}", c.resolve()?.to_toml()?);
    Ok(())
}

/// `boxpush eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Checkpoint file, checkpoints/ folder or run folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Episodes.
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Act with the distribution's mode instead of sampling.
    #[arg(long)]
    pub deterministic: bool,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Envs stepped together.
    #[arg(long, default_value_t = 16)]
    pub envs: usize,
    /// Override scenario config fields (shapes must still match the checkpoint).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `boxpush eval`.
pub fn eval(a: EvalArgs) -> Result<()> {
    let r = evaluate(
        &a.checkpoint,
        a.episodes,
        a.deterministic,
        a.seed,
        a.envs,
        &a.set,
    )?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&r)?);
    }
    Ok(())
}
