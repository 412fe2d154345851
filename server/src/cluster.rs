//! `boxpush train --actors N`: a learner and N actor child processes on loopback.
//!
//! The parent resolves the run's config once and writes it as the run's `config.json`; the
//! learner child loads that file as it is (`learner --config-json`), and the actors receive
//! it from the learner when they register. No process rebuilds the config from flags.
//!
//! The parent restarts an actor that dies, and on Ctrl-C or SIGTERM stops them all (actors
//! flush their partial chunk, the learner checkpoints). The cluster is guarded by a random
//! bearer token of its own, handed to the children in their environment (not on their command
//! lines, which `ps` shows) and written to `<run>/token` (mode 0600) for other local clients.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use boxpush_learner::config::TrainConfig;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use tokio::process::{Child, Command};

use crate::error::{Result, ServerError};
use crate::transport::shutdown_signal;

/// How to run a local cluster.
#[derive(Clone, Debug)]
pub struct ClusterOptions {
    /// Actor processes.
    pub actors: usize,
    /// Learner address (default: a free loopback port).
    pub listen: Option<SocketAddr>,
    /// Learner metrics address (default: a free loopback port).
    pub metrics_listen: Option<SocketAddr>,
    /// The run folder.
    pub run_dir: PathBuf,
    /// Continue from the run folder's latest checkpoint (`cfg` is then the resumed config).
    pub resume: bool,
    /// No progress output.
    pub quiet: bool,
}

/// Envs per actor of a local cluster: the run's `num_envs` split among the actors, so that one
/// update's batch holds a chunk from every actor, made by the current weights, and the batch
/// has the size it has inline. `None` (every actor runs `num_envs`) when the split is uneven
/// or would break the GRPO groups.
pub fn actor_envs(num_envs: usize, group_size: usize, actors: usize) -> Option<usize> {
    let n = num_envs / actors.max(1);
    (actors > 1 && n > 0 && num_envs.is_multiple_of(actors) && n.is_multiple_of(group_size.max(1)))
        .then_some(n)
}

fn free_port() -> Result<SocketAddr> {
    let err = |source| ServerError::Listen {
        addr: "127.0.0.1:0".into(),
        source,
    };
    std::net::TcpListener::bind("127.0.0.1:0")
        .map_err(err)?
        .local_addr()
        .map_err(err)
}

fn child_err(process: &str) -> impl Fn(std::io::Error) -> ServerError + '_ {
    move |e| ServerError::Child {
        process: process.to_string(),
        reason: e.to_string(),
    }
}

/// Runs the cluster until the learner exits (the budget is spent) or a signal stops it.
pub fn train_cluster(cfg: &TrainConfig, opts: ClusterOptions) -> Result<()> {
    let listen = match opts.listen {
        Some(l) => l,
        None => free_port()?,
    };
    let metrics = match opts.metrics_listen {
        Some(m) => m,
        None => free_port()?,
    };
    let actor_metrics: Vec<SocketAddr> = (0..opts.actors)
        .map(|_| free_port())
        .collect::<Result<_>>()?;
    let exe = std::env::current_exe().map_err(child_err("boxpush"))?;
    let config = boxpush_learner::records::write_config(&opts.run_dir, cfg)?;
    let token = uuid::Uuid::new_v4().simple().to_string();
    let token_file = opts.run_dir.join("token");
    boxpush_learner::private::write(&token_file, token.as_bytes()).map_err(|source| {
        ServerError::Io {
            path: token_file.display().to_string(),
            source,
        }
    })?;
    let mut largs: Vec<String> = vec![
        "learner".into(),
        "--listen".into(),
        listen.to_string(),
        "--metrics-listen".into(),
        metrics.to_string(),
        "--config-json".into(),
        config.display().to_string(),
        "--run-dir".into(),
        opts.run_dir.display().to_string(),
    ];
    if opts.resume {
        largs.push("--resume".into());
    }
    if opts.quiet {
        largs.push("--quiet".into());
    }
    let envs = actor_envs(cfg.rollout.num_envs, cfg.rollout.group_size, opts.actors);
    let url = format!("http://{listen}");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(child_err("tokio runtime"))?;
    rt.block_on(async move {
        let mut learner = Command::new(&exe)
            .args(&largs)
            .env("BOXPUSH_TOKEN", &token)
            .env_remove("BOXPUSH_TOKEN_FILE")
            .kill_on_drop(true)
            .spawn()
            .map_err(child_err("learner"))?;
        // Actors started before the learner listens log "learner unreachable" warnings that
        // a newcomer reads as a failure: wait for its port first. A learner that exits first
        // (a bad config) or is slow past the deadline is left to the supervision below, and
        // the actors' retries cover the rest.
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        while tokio::net::TcpStream::connect(listen).await.is_err()
            && learner.try_wait().map_err(child_err("learner"))?.is_none()
            && std::time::Instant::now() < deadline
        {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let spawn_actor = |i: usize| -> Result<Child> {
            Command::new(&exe)
                .args(["actor", "--learner", &url, "--id", &format!("actor-{i}")])
                .args(["--metrics-listen", &actor_metrics[i].to_string()])
                .args(envs.iter().flat_map(|n| ["--envs".to_string(), n.to_string()]))
                .env("RAYON_NUM_THREADS", "1")
                .env("BOXPUSH_TOKEN", &token)
                .env_remove("BOXPUSH_TOKEN_FILE")
                .kill_on_drop(true)
                .spawn()
                .map_err(child_err("actor"))
        };
        let mut children: Vec<Child> = (0..opts.actors).map(spawn_actor).collect::<Result<_>>()?;
        eprintln!(
            "learner on {listen} with {} actors (Ctrl-C stops all)",
            opts.actors
        );
        let actor_urls: Vec<String> = actor_metrics
            .iter()
            .map(|a| format!("http://{a}/metrics"))
            .collect();
        eprintln!(
            "metrics: learner http://{metrics}/metrics; actors {}",
            actor_urls.join(" ")
        );
        eprintln!(
            "the cluster's token is in {} (boxpush act --policy http://{listen} --token-file {} ...)",
            token_file.display(),
            token_file.display()
        );
        let mut interrupted = false;
        let mut finished = vec![false; children.len()];
        let status = loop {
            tokio::select! {
                st = learner.wait() => break st.map_err(child_err("learner"))?,
                _ = shutdown_signal(), if !interrupted => {
                    interrupted = true;
                    eprintln!("stopping: actors flush, learner checkpoints");
                    for c in children.iter().chain(std::iter::once(&learner)) {
                        terminate(c);
                    }
                }
                _ = tokio::time::sleep(Duration::from_millis(500)) => {
                    for (i, c) in children.iter_mut().enumerate() {
                        if finished[i] || interrupted {
                            continue;
                        }
                        match c.try_wait() {
                            // Exit 0: the run is complete (or the actor was stopped); a
                            // failure is restarted while the learner lives.
                            Ok(Some(st)) if st.success() => finished[i] = true,
                            Ok(Some(st)) => {
                                tracing::warn!(actor = i, status = %st, "actor died; restarting it");
                                *c = spawn_actor(i)?;
                            }
                            _ => {}
                        }
                    }
                }
            }
        };
        // Actors that heard the run is complete exit by themselves; give them a moment, then
        // stop the rest.
        for c in children.iter_mut() {
            if tokio::time::timeout(Duration::from_secs(10), c.wait())
                .await
                .is_err()
            {
                terminate(c);
                let _ = tokio::time::timeout(Duration::from_secs(10), c.wait()).await;
            }
        }
        if !status.success() && !interrupted {
            return Err(ServerError::Child {
                process: "learner".into(),
                reason: format!("exited with {status}"),
            });
        }
        Ok(())
    })
}

fn terminate(c: &Child) {
    if let Some(pid) = c.id() {
        let _ = kill(Pid::from_raw(pid as i32), Signal::SIGTERM);
    }
}

#[cfg(test)]
mod tests {
    use super::actor_envs;

    #[test]
    fn envs_split_evenly_and_keep_groups_whole() {
        assert_eq!(actor_envs(32, 1, 2), Some(16));
        assert_eq!(actor_envs(32, 8, 2), Some(16));
        assert_eq!(
            actor_envs(32, 8, 8),
            None,
            "4 envs per actor would break groups of 8"
        );
        assert_eq!(actor_envs(30, 1, 4), None, "uneven");
        assert_eq!(actor_envs(32, 1, 1), None, "one actor runs every env");
    }
}
