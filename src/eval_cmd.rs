//! `boxpush eval`: a checkpoint's policy over N episodes.

use std::path::PathBuf;

use anyhow::Result;
use boxpush_learner::eval::evaluate;
use clap::Args;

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
    crate::args::print_json(&r, a.json)
}
