//! `boxpush sim`: list scenarios, roll out scripted policies, render episodes.

use std::path::PathBuf;

use anyhow::Result;
use boxpush_sim::VecEnvConfig;
use boxpush_sim::scenarios::{self, DEFAULT_SCENARIO, REGISTRY};
use boxpush_sim::scripted::{Baseline, rollout};
use clap::{Args, Subcommand};
use serde_json::json;

/// Simulator subcommands.
#[derive(Subcommand)]
pub enum SimCmd {
    /// List every scenario with its agents, observation and action dimensions.
    Scenarios {
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Run a scripted policy for E episodes and print a summary.
    Rollout(RolloutArgs),
    /// Draw one episode as an animated .svg or .gif.
    Render {
        #[command(flatten)]
        scen: ScenarioArgs,
        /// Scripted policy.
        #[arg(long, value_enum, default_value = "heuristic")]
        policy: Baseline,
        /// Render a trained policy instead: a checkpoint file, checkpoints/ folder or run
        /// folder (its scenario is used; `--set` may change the scenario config).
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// With --checkpoint: sample actions instead of taking the mode.
        #[arg(long)]
        stochastic: bool,
        /// Seed of the episode.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output file (.svg or .gif).
        #[arg(long)]
        out: PathBuf,
    },
}

/// Which scenario, with overrides.
#[derive(Args, Clone)]
pub struct ScenarioArgs {
    /// Scenario name (see `boxpush sim scenarios`).
    #[arg(long, default_value = DEFAULT_SCENARIO)]
    pub scenario: String,
    /// Override a scenario config field, e.g. `--set agents=1 --set large_box.mass=40`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// `sim rollout` arguments.
#[derive(Args)]
pub struct RolloutArgs {
    #[command(flatten)]
    scen: ScenarioArgs,
    /// Scripted policy.
    #[arg(long, value_enum, default_value = "heuristic")]
    policy: Baseline,
    /// Episodes to summarise.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Base seed (env i uses seed + i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Envs stepped together.
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// Worker threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Runs a `sim` subcommand.
pub fn run(cmd: SimCmd) -> Result<()> {
    match cmd {
        SimCmd::Scenarios { json } => {
            let mut rows = Vec::new();
            for e in REGISTRY {
                let s = scenarios::make::<&str>(e.name, &[])?;
                let spec = s.spec();
                rows.push(json!({
                    "name": e.name,
                    "about": e.about,
                    "agents": spec.agents,
                    "boxes": spec.boxes,
                    "obs_dim": spec.obs_dim,
                    "state_dim": spec.state_dim,
                    "action_dim": spec.action_dim,
                    "max_steps": spec.max_steps,
                    "drives": spec.drives,
                    "obs_layout": spec.obs_layout,
                }));
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                println!(
                    "{:<17} {:>6} {:>5} {:>7} {:>9} {:>10}  about",
                    "scenario", "agents", "boxes", "obs_dim", "state_dim", "action_dim"
                );
                for r in rows {
                    println!(
                        "{:<17} {:>6} {:>5} {:>7} {:>9} {:>10}  {}",
                        r["name"].as_str().unwrap_or(""),
                        r["agents"],
                        r["boxes"],
                        r["obs_dim"],
                        r["state_dim"],
                        r["action_dim"],
                        r["about"].as_str().unwrap_or("")
                    );
                }
            }
        }
        SimCmd::Rollout(a) => {
            let scenario = scenarios::make(&a.scen.scenario, &a.scen.set)?;
            let mut policy = a.policy.build(a.seed);
            let report = rollout(
                scenario,
                policy.as_mut(),
                a.episodes,
                VecEnvConfig {
                    num_envs: a.envs,
                    seed: a.seed,
                    group_size: 1,
                    threads: a.threads,
                },
            )?;
            crate::args::print_json(&report, a.json)?;
        }
        SimCmd::Render {
            scen,
            policy,
            checkpoint,
            stochastic,
            seed,
            out,
        } => {
            let frames = match checkpoint {
                Some(ck) => {
                    let (scenario, mut p) =
                        boxpush_learner::eval::load_policy(&ck, &scen.set, seed, !stochastic)?;
                    boxpush_sim::render::record(scenario, &mut p, seed)?
                }
                None => {
                    let scenario = scenarios::make(&scen.scenario, &scen.set)?;
                    let mut policy = policy.build(seed);
                    boxpush_sim::render::record(scenario, policy.as_mut(), seed)?
                }
            };
            boxpush_sim::render::write(&frames, &out)?;
            eprintln!("wrote {} frames to {}", frames.frames.len(), out.display());
        }
    }
    Ok(())
}
