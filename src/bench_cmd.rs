//! `boxpush bench`: the simulator, training, the update alone and the gRPC services,
//! measured (JSON output; `bench grpc` is in `bench_grpc.rs`).

use std::time::Instant;

use anyhow::Result;
use boxpush_learner::algo::Algo;
use boxpush_policy::dist::DistKind;
use boxpush_server::cluster::{ClusterOptions, train_cluster};
use boxpush_sim::scenarios;
use boxpush_sim::scripted::Baseline;
use boxpush_sim::{VecEnv, VecEnvConfig};
use clap::Subcommand;
use serde_json::json;

use crate::args::{ConfigArgs, print_json};
use crate::sim_cmd::ScenarioArgs;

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
        cfg: ConfigArgs,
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
        #[arg(long, value_enum, default_value = "ippo")]
        algo: Algo,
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
        /// Action distribution.
        #[arg(long, value_enum, default_value = "normal")]
        dist: DistKind,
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
        #[arg(long, value_enum, default_value = "random")]
        policy: Baseline,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Runs a `bench` subcommand.
pub fn run(cmd: BenchCmd) -> Result<()> {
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
            print_json(&out, json)?;
        }
        BenchCmd::Train {
            mut cfg,
            steps,
            actors,
            json,
        } => {
            cfg.set.push(format!("run.total_timesteps={steps}"));
            cfg.set.push("run.checkpoint_interval=0".into());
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
            train_cluster(
                &resolved,
                ClusterOptions {
                    actors,
                    listen: None,
                    metrics_listen: None,
                    run_dir: dir.join("cluster"),
                    resume: false,
                    quiet: true,
                },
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
            print_json(&out, json)?;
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
                dist,
                repeats,
            })?;
            print_json(&r, json)?;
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
            let mut policy = policy.build(0);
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
            print_json(&out, json)?;
        }
    }
    Ok(())
}
