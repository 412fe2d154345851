//! `boxpush learner`: the learner process (gRPC Learner and Policy services).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Result, bail};
use boxpush_learner::train::RunOptions;
use boxpush_server::admission::ChunkBounds;
use boxpush_server::{LearnerOptions, Limits, run_learner};
use clap::Args;

use crate::args::{ConfigArgs, ServerSecurity, TransportArgs, runtime, signal_token};

/// `boxpush learner`.
#[derive(Args, Debug)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub cfg: ConfigArgs,
    /// Address to serve Learner and Policy on.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Run folder.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Continue from the latest checkpoint in --run-dir.
    #[arg(long)]
    pub resume: bool,
    /// Refuse chunks from a policy more than this many versions old (younger lagged data is
    /// corrected by decoupled PPO's importance weights).
    #[arg(long, default_value_t = 4)]
    pub max_policy_lag: u64,
    /// Refuse chunks with a reward beyond ±this per step.
    #[arg(long, default_value_t = 1000.0)]
    pub max_abs_reward: f32,
    /// Refuse chunks with an observation or state entry beyond ±this.
    #[arg(long, default_value_t = 1000.0)]
    pub max_abs_obs: f32,
    /// After the budget is spent, keep serving Policy and health (until a signal).
    #[arg(long)]
    pub serve_after_done: bool,
    /// Serve Prometheus metrics on http://ADDR/metrics.
    #[arg(long)]
    pub metrics_listen: Option<SocketAddr>,
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
    /// Live actor sessions at most (only idle ones are evicted to make room).
    #[arg(long, default_value_t = 1024)]
    pub max_sessions: usize,
    /// Live sessions registered from one peer address at most.
    #[arg(long, default_value_t = 256)]
    pub max_sessions_per_peer: usize,
    /// Trajectory and weights streams one peer address may hold open.
    #[arg(long, default_value_t = 512)]
    pub max_streams_per_peer: usize,
    /// Weights streams one session may hold open.
    #[arg(long, default_value_t = 2)]
    pub max_watchers_per_session: u32,
    /// Seconds without an accepted chunk (or weights) after which a session is idle and a
    /// trajectory stream is closed.
    #[arg(long, default_value_t = 120.0)]
    pub session_idle: f64,
    /// Chunks rejected in a row that close a trajectory stream and cool its actor down.
    #[arg(long, default_value_t = 16)]
    pub max_rejected_in_a_row: u32,
    /// Seconds an actor is refused after its stream was closed for rejected chunks.
    #[arg(long, default_value_t = 60.0)]
    pub cooldown: f64,
    #[command(flatten)]
    pub transport: TransportArgs,
    #[command(flatten)]
    pub sec: ServerSecurity,
}

/// Runs the learner process.
pub fn learner(a: LearnerArgs) -> Result<()> {
    let cfg = a.cfg.effective(a.run_dir.as_deref(), a.resume)?;
    if a.resume && a.run_dir.is_none() {
        bail!("--resume needs --run-dir");
    }
    let net = a.sec.options(a.listen, a.transport.limits())?;
    let run = RunOptions {
        run_dir: a.run_dir,
        resume: a.resume,
        max_updates: None,
        quiet: a.quiet,
    };
    let opts = LearnerOptions {
        limits: Limits {
            max_policy_lag: a.max_policy_lag,
            bounds: ChunkBounds {
                max_abs_reward: a.max_abs_reward,
                max_abs_obs: a.max_abs_obs,
                ..Default::default()
            },
            session_idle: std::time::Duration::from_secs_f64(a.session_idle.max(1.0)),
            max_sessions: a.max_sessions.max(1),
            max_sessions_per_peer: a.max_sessions_per_peer.max(1),
            max_streams_per_peer: a.max_streams_per_peer.max(1),
            max_watchers_per_session: a.max_watchers_per_session.max(1),
            max_rejected_in_a_row: a.max_rejected_in_a_row.max(1),
            cooldown: std::time::Duration::from_secs_f64(a.cooldown.max(0.0)),
            ..Limits::default()
        },
        act: a
            .transport
            .act(boxpush_server::DEFAULT_MAX_BATCH, a.max_abs_obs),
        serve_after_done: a.serve_after_done,
        ..LearnerOptions::default()
    };
    let rt = runtime()?;
    let summary = rt.block_on(async move {
        if let Some(addr) = a.metrics_listen {
            boxpush_server::metrics::serve(
                addr,
                boxpush_server::metrics::LEARNER_HISTOGRAMS,
                boxpush_server::metrics::describe,
            )
            .await?;
        }
        let shutdown = signal_token();
        Ok::<_, anyhow::Error>(run_learner(cfg, run, net, opts, shutdown).await?)
    });
    rt.shutdown_timeout(Duration::from_secs(2));
    let summary = summary?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
