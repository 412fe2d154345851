//! `boxpush train --actors N`: a learner and N actor child processes on loopback.
//!
//! The parent resolves the run's config once and writes it as the run's `config.json`; the
//! learner child loads that file as it is (`learner --config-json`), and the actors receive
//! it from the learner when they register. No process rebuilds the config from flags.
//!
//! The parent restarts an actor that dies, and stops the cluster with an error when one fails
//! again and again right after starting. On Ctrl-C or SIGTERM it stops them all (actors flush
//! their partial chunk, the learner checkpoints); if the parent itself dies, its children get
//! SIGTERM and do the same. The cluster is guarded by a random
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

/// `n` free loopback ports, distinct from each other and from `taken`: every listener is held
/// until all are chosen, since the kernel may hand a just-released port out again (two
/// children told the same port would leave one failing to bind, and restarted, forever).
fn free_ports(n: usize, taken: &[SocketAddr]) -> Result<Vec<SocketAddr>> {
    let err = |source| ServerError::Listen {
        addr: "127.0.0.1:0".into(),
        source,
    };
    let mut held = Vec::with_capacity(n);
    let mut addrs = Vec::with_capacity(n);
    while addrs.len() < n {
        let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(err)?;
        let a = l.local_addr().map_err(err)?;
        held.push(l);
        if !taken.iter().any(|t| t.port() == a.port()) {
            addrs.push(a);
        }
    }
    Ok(addrs)
}

/// Consecutive failures of an actor, each within [`QUICK_FAILURE`] of its start, after which
/// the cluster stops: a fault that restarting does not fix (a port it cannot bind, a bad
/// binary) is reported instead of retried forever.
const MAX_QUICK_FAILURES: u32 = 5;
const QUICK_FAILURE: Duration = Duration::from_secs(10);

/// One supervised actor: its process, when that process started, and its run of failures
/// right after starting.
struct Supervised {
    child: Child,
    started: std::time::Instant,
    quick: u32,
    /// Exited 0: the run is complete (or it was stopped); never restarted.
    finished: bool,
}

impl Supervised {
    fn new(child: Child) -> Self {
        Self {
            child,
            started: std::time::Instant::now(),
            quick: 0,
            finished: false,
        }
    }

    /// Records a failure of the current process; true when the cluster should give up.
    fn failed(&mut self) -> bool {
        self.quick = quick_failures(self.quick, self.started.elapsed());
        self.quick >= MAX_QUICK_FAILURES
    }

    /// The restarted process replaces the failed one; the run of failures goes on.
    fn restarted(&mut self, child: Child) {
        self.child = child;
        self.started = std::time::Instant::now();
    }
}

/// The run of quick failures after one more failure of a process that lived `lived`: a
/// failure after a longer life starts the count again.
fn quick_failures(before: u32, lived: Duration) -> u32 {
    if lived < QUICK_FAILURE { before + 1 } else { 1 }
}

fn child_err(process: &str) -> impl Fn(std::io::Error) -> ServerError + '_ {
    move |e| ServerError::Child {
        process: process.to_string(),
        reason: e.to_string(),
    }
}

/// Runs the cluster until the learner exits (the budget is spent) or a signal stops it.
pub fn train_cluster(cfg: &TrainConfig, opts: ClusterOptions) -> Result<()> {
    let given: Vec<SocketAddr> = [opts.listen, opts.metrics_listen]
        .into_iter()
        .flatten()
        .collect();
    let mut ports = free_ports(2 + opts.actors, &given)?.into_iter();
    let mut next = || ports.next().expect("free_ports returns as many as asked");
    let listen = opts.listen.unwrap_or_else(&mut next);
    let metrics = opts.metrics_listen.unwrap_or_else(&mut next);
    let actor_metrics: Vec<SocketAddr> = (0..opts.actors).map(|_| next()).collect();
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
        let mut learner = child(Command::new(&exe).args(&largs), &token)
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
            child(
                Command::new(&exe)
                    .args(["actor", "--learner", &url, "--id", &format!("actor-{i}")])
                    .args(["--metrics-listen", &actor_metrics[i].to_string()])
                    .args(envs.iter().flat_map(|n| ["--envs".to_string(), n.to_string()]))
                    .env("RAYON_NUM_THREADS", "1"),
                &token,
            )
            .spawn()
            .map_err(child_err("actor"))
        };
        let mut actors: Vec<Supervised> = (0..opts.actors)
            .map(|i| spawn_actor(i).map(Supervised::new))
            .collect::<Result<_>>()?;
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
        let mut gave_up: Option<ServerError> = None;
        let stop_all = |actors: &[Supervised], learner: &Child| {
            for a in actors {
                terminate(&a.child);
            }
            terminate(learner);
        };
        let status = loop {
            tokio::select! {
                st = learner.wait() => break st.map_err(child_err("learner"))?,
                _ = shutdown_signal(), if !interrupted => {
                    interrupted = true;
                    eprintln!("stopping: actors flush, learner checkpoints");
                    stop_all(&actors, &learner);
                }
                _ = tokio::time::sleep(Duration::from_millis(500)), if !interrupted => {
                    for (i, a) in actors.iter_mut().enumerate() {
                        if a.finished {
                            continue;
                        }
                        match a.child.try_wait() {
                            // Exit 0: the run is complete (or the actor was stopped); a
                            // failure is restarted while the learner lives.
                            Ok(Some(st)) if st.success() => a.finished = true,
                            Ok(Some(st)) => {
                                if a.failed() {
                                    tracing::error!(actor = i, status = %st, "actor keeps failing; stopping the cluster");
                                    gave_up = Some(ServerError::Child {
                                        process: format!("actor-{i}"),
                                        reason: format!(
                                            "failed {MAX_QUICK_FAILURES} times in a row, each within \
                                             {}s of its start (last: {st}); its log is above",
                                            QUICK_FAILURE.as_secs()
                                        ),
                                    });
                                    break;
                                }
                                tracing::warn!(actor = i, status = %st, "actor died; restarting it");
                                a.restarted(spawn_actor(i)?);
                            }
                            _ => {}
                        }
                    }
                    if gave_up.is_some() {
                        interrupted = true;
                        stop_all(&actors, &learner);
                    }
                }
            }
        };
        // Actors that heard the run is complete exit by themselves; give them a moment, then
        // stop the rest.
        for c in actors.iter_mut().map(|a| &mut a.child) {
            if tokio::time::timeout(Duration::from_secs(10), c.wait())
                .await
                .is_err()
            {
                terminate(c);
                let _ = tokio::time::timeout(Duration::from_secs(10), c.wait()).await;
            }
        }
        if let Some(e) = gave_up {
            return Err(e);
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

/// A child of the cluster: it gets the cluster's token in its environment, is killed if its
/// `Child` is dropped, and gets SIGTERM if this process dies, however it dies (a `kill -9` of
/// `train` would otherwise leave an orphaned learner holding its port and its run folder).
#[allow(unsafe_code)]
fn child<'a>(cmd: &'a mut Command, token: &str) -> &'a mut Command {
    let parent = nix::unistd::getpid();
    cmd.env("BOXPUSH_TOKEN", token)
        .env_remove("BOXPUSH_TOKEN_FILE")
        .kill_on_drop(true);
    // SAFETY: the closure runs between fork and exec and makes only async-signal-safe
    // system calls (prctl, getppid), allocating nothing.
    unsafe {
        cmd.pre_exec(move || {
            nix::sys::prctl::set_pdeathsig(Signal::SIGTERM)?;
            // The parent may have died before the death signal was armed.
            if nix::unistd::getppid() != parent {
                return Err(std::io::Error::other("the parent exited"));
            }
            Ok(())
        });
    }
    cmd
}

fn terminate(c: &Child) {
    if let Some(pid) = c.id() {
        let _ = kill(Pid::from_raw(pid as i32), Signal::SIGTERM);
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::{MAX_QUICK_FAILURES, actor_envs, free_ports, quick_failures};

    #[test]
    fn an_actor_that_fails_five_times_right_after_starting_stops_the_cluster() {
        let quick = Duration::from_secs(1);
        let long = Duration::from_secs(60);
        // The runs of quick failures after each failure, by hand: 1, 2, 3, 4, 5 (the fifth
        // gives up); a long life in between starts again at 1.
        let run = |lives: &[Duration]| {
            lives
                .iter()
                .scan(0, |n, &l| {
                    *n = quick_failures(*n, l);
                    Some(*n)
                })
                .collect::<Vec<u32>>()
        };
        assert_eq!(run(&[quick; 5]), [1, 2, 3, 4, 5]);
        assert_eq!(
            run(&[quick, quick, quick, quick, long, quick, quick, quick, quick]),
            [1, 2, 3, 4, 1, 2, 3, 4, 5]
        );
        assert_eq!(MAX_QUICK_FAILURES, 5);
    }

    #[test]
    fn free_ports_are_distinct_and_avoid_the_given_ones() {
        let given: Vec<std::net::SocketAddr> = free_ports(2, &[]).expect("two ports");
        for _ in 0..200 {
            let p = free_ports(6, &given).expect("six ports");
            let mut ports: Vec<u16> = p.iter().map(|a| a.port()).collect();
            assert!(ports.iter().all(|q| given.iter().all(|g| g.port() != *q)));
            ports.sort_unstable();
            ports.dedup();
            assert_eq!(ports.len(), 6);
        }
    }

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
