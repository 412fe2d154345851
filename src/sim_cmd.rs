//! `boxpush sim …` and `boxpush bench sim`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use boxpush_sim::policy::Baseline;
use boxpush_sim::rollout::rollout;
use boxpush_sim::scenarios::{self, DEFAULT_SCENARIO, REGISTRY};
use boxpush_sim::{VecEnv, VecEnvConfig};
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
        /// random, zero or heuristic.
        #[arg(long, default_value = "heuristic")]
        policy: String,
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
    /// random, zero or heuristic.
    #[arg(long, default_value = "heuristic")]
    policy: String,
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

/// Benchmark subcommands.
#[derive(Subcommand)]
pub enum BenchCmd {
    /// Learner ingest (1/2/4 pushing clients) and Act latency (1/8/32 clients, with and
    /// without server-side batching) over real gRPC on loopback.
    Grpc {
        /// Scenario.
        #[arg(long, default_value = "warehouse")]
        scenario: String,
        /// Seconds per ingest measurement (Act uses half).
        #[arg(long, default_value_t = 4.0)]
        seconds: f64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Training SPS of `train --inline` against `train --actors N`, same config, one run each.
    Train {
        #[command(flatten)]
        cfg: crate::train_cmd::ConfigArgs,
        /// Env steps per run.
        #[arg(long, default_value_t = 500_000)]
        steps: u64,
        /// Actor processes of the distributed run.
        #[arg(long, default_value_t = 2)]
        actors: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The PPO update alone on synthetic data of the given shapes (`ms_per_update`), to set
    /// against PyTorch's time for the same update (bench/peers/torch_update.py).
    Update {
        /// Algorithm (its critic and advantage parts are what matter).
        #[arg(long, default_value = "ippo")]
        algo: String,
        /// Observation length.
        #[arg(long, default_value_t = 30)]
        obs_dim: usize,
        /// Action length.
        #[arg(long, default_value_t = 2)]
        act_dim: usize,
        /// Samples per update.
        #[arg(long, default_value_t = 2048)]
        batch: usize,
        /// Samples per minibatch.
        #[arg(long, default_value_t = 64)]
        minibatch: usize,
        /// Epochs per update.
        #[arg(long, default_value_t = 10)]
        epochs: usize,
        /// Hidden width of the two hidden layers.
        #[arg(long, default_value_t = 64)]
        hidden: usize,
        /// normal or beta.
        #[arg(long, default_value = "normal")]
        dist: String,
        /// Timed updates (after one warm-up).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Raw simulator throughput (policy time excluded).
    Sim {
        #[command(flatten)]
        scen: ScenarioArgs,
        /// Envs.
        #[arg(long, default_value_t = 64)]
        envs: usize,
        /// Steps of the whole VecEnv.
        #[arg(long, default_value_t = 1000)]
        steps: usize,
        /// Worker threads.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Envs sharing one rapier world (1: a world per env, as before shared worlds).
        #[arg(long, default_value_t = boxpush_sim::world::ENVS_PER_WORLD)]
        envs_per_world: usize,
        /// Policy driving the envs (random keeps every body moving).
        #[arg(long, default_value = "random")]
        policy: String,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Runs a `sim` subcommand.
pub fn run_sim(cmd: SimCmd) -> Result<()> {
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
                    "{:<14} {:>6} {:>5} {:>7} {:>9} {:>10}  about",
                    "scenario", "agents", "boxes", "obs_dim", "state_dim", "action_dim"
                );
                for r in rows {
                    println!(
                        "{:<14} {:>6} {:>5} {:>7} {:>9} {:>10}  {}",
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
            let mut policy = a.policy.parse::<Baseline>()?.build(a.seed);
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
            if a.json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&report)?);
            }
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
                    let mut policy = policy.parse::<Baseline>()?.build(seed);
                    boxpush_sim::render::record(scenario, policy.as_mut(), seed)?
                }
            };
            boxpush_sim::render::write(&frames, &out)?;
            eprintln!("wrote {} frames to {}", frames.frames.len(), out.display());
        }
    }
    Ok(())
}

/// Runs a `bench` subcommand.
pub fn run_bench(cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Grpc {
            scenario,
            seconds,
            json,
        } => {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()?;
            let out = rt.block_on(crate::bench_grpc::run(&scenario, seconds))?;
            rt.shutdown_timeout(std::time::Duration::from_secs(1));
            if json {
                println!("{out}");
            } else {
                println!("{}", serde_json::to_string_pretty(&out)?);
            }
        }
        BenchCmd::Train {
            mut cfg,
            steps,
            actors,
            json,
        } => {
            cfg.set.push(format!("total_timesteps={steps}"));
            cfg.set.push("checkpoint_interval=0".into());
            let resolved = cfg.resolve()?;
            let dir =
                std::env::temp_dir().join(format!("boxpush-bench-train-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            let t = Instant::now();
            let inline = boxpush_learner::train::train_inline(
                resolved.clone(),
                &boxpush_learner::train::RunOptions {
                    run_dir: Some(dir.join("inline")),
                    quiet: true,
                    ..Default::default()
                },
            )?;
            let inline_wall = t.elapsed().as_secs_f64();
            let t = Instant::now();
            crate::dist_cmd::train_cluster(
                &cfg,
                actors,
                None,
                None,
                Some(dir.join("cluster")),
                false,
                true,
            )?;
            let cluster_wall = t.elapsed().as_secs_f64();
            let rows = std::fs::read_to_string(dir.join("cluster/metrics.jsonl"))?;
            let last: serde_json::Value =
                serde_json::from_str(rows.lines().last().unwrap_or("{}"))?;
            let cluster_sps = last["charts/SPS"].as_f64().unwrap_or(0.0);
            let out = json!({
                "scenario": resolved.scenario,
                "algo": resolved.algo.to_string(),
                "steps": steps,
                "actors": actors,
                "inline_sps": inline.sps,
                "inline_wall_s": inline_wall,
                "inline_success": inline.success_rate,
                "distributed_sps": cluster_sps,
                "distributed_wall_s": cluster_wall,
                "distributed_success": last["charts/success_rate"],
                "distributed_over_inline": cluster_sps / inline.sps.max(1e-9),
            });
            let _ = std::fs::remove_dir_all(&dir);
            if json {
                println!("{out}");
            } else {
                println!("{}", serde_json::to_string_pretty(&out)?);
            }
        }
        BenchCmd::Update {
            algo,
            obs_dim,
            act_dim,
            batch,
            minibatch,
            epochs,
            hidden,
            dist,
            repeats,
            json,
        } => {
            let r = boxpush_learner::bench::bench_update(&boxpush_learner::bench::UpdateBench {
                algo,
                obs_dim,
                act_dim,
                batch,
                minibatch,
                epochs,
                hidden,
                dist: dist.parse()?,
                repeats,
            })?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("{}", serde_json::to_string_pretty(&r)?);
            }
        }
        BenchCmd::Sim {
            scen,
            envs,
            steps,
            threads,
            envs_per_world,
            policy,
            json,
        } => {
            let scenario = scenarios::make(&scen.scenario, &scen.set)?;
            let agents = scenario.spec().agents;
            let mut policy = policy.parse::<Baseline>()?.build(0);
            let mut env = VecEnv::with_envs_per_world(
                scenario,
                VecEnvConfig {
                    num_envs: envs,
                    seed: 0,
                    group_size: 1,
                    threads,
                },
                envs_per_world,
            )?;
            let mut actions = vec![0.0; envs * agents * env.spec().action_dim];
            // Policy time is excluded: actions are drawn once per step outside the timed region.
            let mut sim_secs = 0.0;
            for _ in 0..steps {
                policy.act(&env, &mut actions);
                let t = Instant::now();
                env.step(&actions)?;
                sim_secs += t.elapsed().as_secs_f64();
            }
            let env_steps = (envs * steps) as f64;
            let out = json!({
                "scenario": scen.scenario,
                "envs": envs,
                "steps": steps,
                "threads": threads,
                "envs_per_world": envs_per_world,
                "env_steps_per_s": env_steps / sim_secs,
                "agent_steps_per_s": env_steps * agents as f64 / sim_secs,
                "ns_per_env_step": sim_secs * 1e9 / env_steps,
            });
            if json {
                println!("{out}");
            } else {
                println!("{}", serde_json::to_string_pretty(&out)?);
            }
        }
    }
    Ok(())
}
