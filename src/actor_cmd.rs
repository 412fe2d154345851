//! `boxpush actor`: a rollout actor process.

use std::net::SocketAddr;

use anyhow::Result;
use boxpush_actor::run::{ActorOptions, run_actor};
use clap::Args;

use crate::args::{ClientSecurity, runtime, signal_token};

/// `boxpush actor`.
#[derive(Args, Debug)]
pub struct ActorArgs {
    /// Learner URL, e.g. http://127.0.0.1:50051.
    #[arg(long)]
    pub learner: String,
    /// Envs in this actor (default: the learner's rollout.num_envs).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Env-stepping threads.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Name in logs and sessions; unique per learner (default: hostname-pid-random, so
    /// actors in containers, which are all pid 1, still differ). A restarted actor with the
    /// same id takes over its session.
    #[arg(long)]
    pub id: Option<String>,
    /// Use the hostname as the id: in a container the hostname names the container, so the id
    /// is unique and stays the same when the container restarts (compose `--scale`).
    #[arg(long, conflicts_with = "id")]
    pub id_from_host: bool,
    /// Serve Prometheus metrics on http://ADDR/metrics.
    #[arg(long)]
    pub metrics_listen: Option<SocketAddr>,
    #[command(flatten)]
    pub sec: ClientSecurity,
}

fn hostname() -> String {
    nix::unistd::gethostname()
        .ok()
        .and_then(|h| h.into_string().ok())
        .unwrap_or_else(|| "host".into())
}

/// A default actor id that is unique across hosts and containers.
fn default_actor_id() -> String {
    let nonce: u32 = rand::random();
    format!(
        "{}-{}-{:04x}",
        hostname(),
        std::process::id(),
        nonce & 0xffff
    )
}

/// Runs an actor process. Returns normally when the run completes or a signal stops it; an
/// error retrying cannot fix is returned (the CLI prints it and exits non-zero).
pub fn actor(a: ActorArgs) -> Result<()> {
    let opts = ActorOptions {
        connect: a.sec.connect(&a.learner)?,
        actor_id: match (a.id, a.id_from_host) {
            (Some(id), _) => id,
            (None, true) => hostname(),
            (None, false) => default_actor_id(),
        },
        envs: a.envs,
        threads: a.threads,
        max_in_flight: 1,
    };
    runtime()?.block_on(async move {
        if let Some(addr) = a.metrics_listen {
            boxpush_server::metrics::serve(
                addr,
                &[(
                    boxpush_actor::metrics::ACK_LATENCY,
                    boxpush_actor::metrics::ACK_BUCKETS,
                )],
                boxpush_actor::metrics::describe,
            )
            .await?;
        }
        run_actor(opts, signal_token()).await?;
        Ok::<(), anyhow::Error>(())
    })?;
    Ok(())
}
