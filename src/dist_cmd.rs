//! `boxpush learner`, `actor`, `serve`, `act` and the local-cluster `train`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use boxpush_actor::client::Connect;
use boxpush_actor::worker::{ActorOptions, run_actor};
use boxpush_learner::server::{
    LearnerOptions, Limits, ServeOptions, run_learner, serve_checkpoint, shutdown_signal,
};
use boxpush_learner::train::{RunOptions, resume_config};
use clap::Args;
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use tokio::process::{Child, Command};
use tokio_util::sync::CancellationToken;

use crate::train_cmd::ConfigArgs;

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?)
}

fn read(p: &std::path::Path) -> Result<Vec<u8>> {
    std::fs::read(p).with_context(|| format!("reading {}", p.display()))
}

/// Security flags of a server.
#[derive(Args, Clone, Debug)]
pub struct ServerSecurity {
    /// Require `authorization: Bearer TOKEN` on every Learner/Policy RPC.
    #[arg(long, env = "BOXPUSH_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// TLS certificate chain (PEM), e.g. `server.pem` from `boxpush certs`.
    #[arg(long, requires = "tls_key", env = "BOXPUSH_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// TLS private key (PEM), e.g. `server-key.pem` from `boxpush certs`.
    #[arg(long, requires = "tls_cert", env = "BOXPUSH_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: accept only clients presenting a certificate signed by this CA (PEM).
    #[arg(long, requires = "tls_cert", env = "BOXPUSH_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
}

impl ServerSecurity {
    fn options(&self, listen: SocketAddr) -> Result<ServeOptions> {
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
            _ => None,
        };
        Ok(ServeOptions {
            listen: Some(listen),
            // An empty BOXPUSH_TOKEN (e.g. compose's `${BOXPUSH_TOKEN:-}`) means no token.
            token: self.token.clone().filter(|t| !t.is_empty()),
            tls,
            tls_client_ca: self.tls_client_ca.as_deref().map(read).transpose()?,
        })
    }
}

/// Client-side connection flags.
#[derive(Args, Clone, Debug)]
pub struct ClientSecurity {
    /// Bearer token.
    #[arg(long, env = "BOXPUSH_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// CA certificate (PEM) to verify a TLS server, e.g. `ca.pem` from `boxpush certs`.
    #[arg(long, env = "BOXPUSH_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// Client certificate (PEM) for mutual TLS.
    #[arg(long, requires = "tls_key", env = "BOXPUSH_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// Client private key (PEM) for mutual TLS.
    #[arg(long, requires = "tls_cert", env = "BOXPUSH_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
}

impl ClientSecurity {
    fn connect(&self, url: &str) -> Result<Connect> {
        let tls_identity = match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
            _ => None,
        };
        Ok(Connect {
            url: url.to_string(),
            token: self.token.clone().filter(|t| !t.is_empty()),
            tls_ca: self.tls_ca.as_deref().map(read).transpose()?,
            tls_ca_path: self.tls_ca.as_ref().map(|p| p.display().to_string()),
            tls_identity,
        })
    }
}

/// A token cancelled on Ctrl-C or SIGTERM.
fn signal_token() -> CancellationToken {
    let token = CancellationToken::new();
    let t = token.clone();
    tokio::spawn(async move {
        shutdown_signal().await;
        t.cancel();
    });
    token
}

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
    #[command(flatten)]
    pub sec: ServerSecurity,
}

/// The effective config of a train/learner command: the run's own config when resuming
/// (with safe overrides), else the flags'.
pub fn effective_config(
    cfg: &ConfigArgs,
    run_dir: Option<&std::path::Path>,
    resume: bool,
) -> Result<boxpush_learner::config::TrainConfig> {
    if let (true, Some(dir)) = (resume, run_dir) {
        if cfg.config.is_some() {
            bail!("--config cannot be combined with --resume: the run's own config is used");
        }
        let flags = [
            ("scenario", cfg.scenario.as_deref()),
            ("algo", cfg.algo.as_deref()),
            ("dist", cfg.dist.as_deref()),
            ("hierarchy", cfg.hierarchy.as_deref()),
        ];
        if let Some(c) = resume_config(dir, &flags, &cfg.set)? {
            return Ok(c);
        }
        tracing::warn!(dir = %dir.display(), "no checkpoint to resume from; starting the run");
    }
    cfg.resolve()
}

/// Runs the learner process.
pub fn learner(a: LearnerArgs) -> Result<()> {
    let cfg = effective_config(&a.cfg, a.run_dir.as_deref(), a.resume)?;
    let net = a.sec.options(a.listen)?;
    let run = RunOptions {
        run_dir: a.run_dir,
        resume: a.resume,
        max_updates: None,
        quiet: a.quiet,
    };
    let opts = LearnerOptions {
        limits: Limits {
            max_policy_lag: a.max_policy_lag,
            bounds: boxpush_learner::ppo::ChunkBounds {
                max_abs_reward: a.max_abs_reward,
                max_abs_obs: a.max_abs_obs,
                ..Default::default()
            },
            ..Limits::default()
        },
        serve_after_done: a.serve_after_done,
        ..LearnerOptions::default()
    };
    let rt = runtime()?;
    let summary = rt.block_on(async move {
        if let Some(addr) = a.metrics_listen {
            crate::metrics_http::serve(addr, crate::metrics_http::Role::Learner).await?;
        }
        let shutdown = signal_token();
        Ok::<_, anyhow::Error>(run_learner(cfg, run, net, opts, shutdown).await?)
    });
    rt.shutdown_timeout(Duration::from_secs(2));
    let summary = summary?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

/// `boxpush actor`.
#[derive(Args, Debug)]
pub struct ActorArgs {
    /// Learner URL, e.g. http://127.0.0.1:50051.
    #[arg(long)]
    pub learner: String,
    /// Envs in this actor (default: the learner's num_envs).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Env-stepping threads.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Name in logs and sessions; unique per learner (default: hostname-pid-random, so
    /// actors in containers, which are all pid 1, still differ).
    #[arg(long)]
    pub id: Option<String>,
    /// Serve Prometheus metrics on http://ADDR/metrics.
    #[arg(long)]
    pub metrics_listen: Option<SocketAddr>,
    #[command(flatten)]
    pub sec: ClientSecurity,
}

/// A default actor id that is unique across hosts and containers.
fn default_actor_id() -> String {
    let host = nix::unistd::gethostname()
        .ok()
        .and_then(|h| h.into_string().ok())
        .unwrap_or_else(|| "host".into());
    let nonce: u32 = rand::random();
    format!("{host}-{}-{:04x}", std::process::id(), nonce & 0xffff)
}

/// Runs an actor process. Returns normally when the run completes or a signal stops it; an
/// error retrying cannot fix is returned (the CLI prints it and exits non-zero).
pub fn actor(a: ActorArgs) -> Result<()> {
    let opts = ActorOptions {
        connect: a.sec.connect(&a.learner)?,
        actor_id: a.id.unwrap_or_else(default_actor_id),
        envs: a.envs,
        threads: a.threads,
        max_in_flight: 1,
    };
    runtime()?.block_on(async move {
        if let Some(addr) = a.metrics_listen {
            crate::metrics_http::serve(addr, crate::metrics_http::Role::Actor).await?;
        }
        run_actor(opts, signal_token()).await?;
        Ok::<(), anyhow::Error>(())
    })?;
    Ok(())
}

/// `boxpush serve`.
#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Checkpoint file, checkpoints/ folder or run folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Address.
    #[arg(long, default_value = "127.0.0.1:50052")]
    pub listen: SocketAddr,
    /// Concurrent Act requests one forward pass may combine (1 disables batching).
    #[arg(long, default_value_t = boxpush_learner::server::DEFAULT_MAX_BATCH)]
    pub max_batch: usize,
    #[command(flatten)]
    pub sec: ServerSecurity,
}

/// Serves a checkpoint's policy.
pub fn serve(a: ServeArgs) -> Result<()> {
    let net = a.sec.options(a.listen)?;
    runtime()?.block_on(async move {
        serve_checkpoint(&a.checkpoint, net, a.max_batch, signal_token()).await
    })?;
    Ok(())
}

/// `boxpush act`.
#[derive(Args, Debug)]
pub struct ActArgs {
    /// Policy server URL.
    #[arg(long)]
    pub policy: String,
    /// JSON file: `{"obs": [[...per agent...], ...]}` for one env, or a list of such envs, or a
    /// flat list of floats.
    #[arg(long, required_unless_present = "describe")]
    pub obs_json: Option<PathBuf>,
    /// Use the mode instead of sampling.
    #[arg(long)]
    pub deterministic: bool,
    /// Print the policy's description (GetPolicyInfo) instead of acting.
    #[arg(long)]
    pub describe: bool,
    /// Seconds to keep retrying a server that is not reachable yet (errors retrying cannot
    /// fix, such as a refused certificate or token, end at once).
    #[arg(long, default_value_t = 10.0)]
    pub wait: f64,
    #[command(flatten)]
    pub sec: ClientSecurity,
}

fn read_obs(path: &std::path::Path) -> Result<Vec<f32>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).context("obs file is not JSON")?;
    let v = v.get("obs").cloned().unwrap_or(v);
    let mut flat = Vec::new();
    fn walk(v: &serde_json::Value, out: &mut Vec<f32>) -> Result<()> {
        match v {
            serde_json::Value::Array(a) => a.iter().try_for_each(|x| walk(x, out)),
            serde_json::Value::Number(n) => {
                out.push(n.as_f64().context("bad number")? as f32);
                Ok(())
            }
            other => bail!("obs must contain only numbers, found {other}"),
        }
    }
    walk(&v, &mut flat)?;
    Ok(flat)
}

/// Queries the policy once and prints the answer as JSON. Like the actor, it retries a
/// server that is not reachable yet (capped, jittered backoff, for `--wait` seconds) and
/// stops at once on errors retrying cannot fix.
pub fn act(a: ActArgs) -> Result<()> {
    let flat = match &a.obs_json {
        Some(p) => read_obs(p)?,
        None => Vec::new(),
    };
    let connect = a.sec.connect(&a.policy)?;
    runtime()?.block_on(async move {
        let deadline = std::time::Instant::now() + Duration::from_secs_f64(a.wait.max(0.0));
        let mut backoff = boxpush_actor::client::Backoff::new(
            Duration::from_millis(100),
            Duration::from_secs(2),
        );
        let (mut client, info) = loop {
            let attempt = async {
                let mut client = connect.policy().await?;
                let info = client
                    .get_policy_info(boxpush_proto::pb::PolicyInfoRequest {})
                    .await
                    .map_err(boxpush_actor::ActorError::from)?
                    .into_inner();
                Ok::<_, boxpush_actor::ActorError>((client, info))
            };
            match attempt.await {
                Ok(ok) => break ok,
                Err(e) if e.is_transient() && std::time::Instant::now() < deadline => {
                    tokio::time::sleep(backoff.next_delay()).await;
                }
                Err(e) => return Err(anyhow::Error::from(e)),
            }
        };
        if a.describe {
            println!(
                "{}",
                serde_json::json!({
                    "scenario": info.scenario,
                    "algo": info.algo,
                    "dist": info.dist,
                    "hierarchy": info.hierarchy,
                    "joint": info.joint,
                    "agents": info.agents,
                    "obs_dim": info.obs_dim,
                    "action_dim": info.action_dim,
                    "policy_version": info.policy_version,
                    "checkpoint": info.checkpoint,
                    "obs_layout": info.obs_layout.iter().map(|s| serde_json::json!({"name": s.name, "offset": s.offset, "len": s.len})).collect::<Vec<_>>(),
                })
            );
            return Ok(());
        }
        let per_env = (info.agents * info.obs_dim) as usize;
        let num_envs = if per_env > 0 {
            flat.len().div_ceil(per_env)
        } else {
            1
        };
        let r = client
            .act(boxpush_proto::pb::ActRequest {
                obs: flat,
                num_envs: num_envs as u32,
                deterministic: a.deterministic,
                seed: 0,
                plans: vec![],
            })
            .await
            .map_err(|s| anyhow::anyhow!("{:?}: {}", s.code(), s.message()))?
            .into_inner();
        let ad = info.action_dim as usize;
        let actions: Vec<Vec<f32>> = r.actions.chunks(ad.max(1)).map(|c| c.to_vec()).collect();
        println!(
            "{}",
            serde_json::json!({
                "policy_version": r.policy_version,
                "scenario": info.scenario,
                "hierarchy": info.hierarchy,
                "actions": actions,
                "assignment": r.plans.iter().map(|p| p.assignment.clone()).collect::<Vec<_>>(),
            })
        );
        Ok::<(), anyhow::Error>(())
    })
}

/// Envs per actor of a local cluster: the run's `num_envs` split among the actors, so that one
/// update's batch holds a chunk from every actor, each made with the weights of the update
/// before (policy lag about 1), and the batch has the size it has inline. With one full-size
/// chunk per actor, each update trained on one actor's chunk while the others' waited in the
/// queue (lag 5-7 versions on push-one and pair-large). `None` (every actor runs `num_envs`)
/// when the split is uneven or would break the GRPO groups.
fn actor_envs(num_envs: usize, group_size: usize, actors: usize) -> Option<usize> {
    let n = num_envs / actors.max(1);
    (actors > 1 && n > 0 && num_envs.is_multiple_of(actors) && n.is_multiple_of(group_size.max(1)))
        .then_some(n)
}

/// Distributed `boxpush train`: a learner and N actor child processes on loopback.
pub fn train_cluster(
    cfg: &ConfigArgs,
    actors: usize,
    listen: Option<SocketAddr>,
    metrics_listen: Option<SocketAddr>,
    run_dir: Option<PathBuf>,
    resume: bool,
    quiet: bool,
) -> Result<()> {
    // Free loopback ports for whatever was not given.
    let free =
        || -> Result<SocketAddr> { Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?) };
    let listen = match listen {
        Some(l) => l,
        None => free()?,
    };
    let metrics = match metrics_listen {
        Some(m) => m,
        None => free()?,
    };
    let actor_metrics: Vec<SocketAddr> = (0..actors).map(|_| free()).collect::<Result<_>>()?;
    let exe = std::env::current_exe()?;
    let mut largs: Vec<String> = vec![
        "learner".into(),
        "--listen".into(),
        listen.to_string(),
        "--metrics-listen".into(),
        metrics.to_string(),
    ];
    if let Some(s) = &cfg.scenario {
        largs.extend(["--scenario".into(), s.clone()]);
    }
    if let Some(a) = &cfg.algo {
        largs.extend(["--algo".into(), a.clone()]);
    }
    if let Some(d) = &cfg.dist {
        largs.extend(["--dist".into(), d.clone()]);
    }
    if let Some(h) = &cfg.hierarchy {
        largs.extend(["--hierarchy".into(), h.clone()]);
    }
    if let Some(p) = &cfg.init_from {
        largs.extend(["--init-from".into(), p.display().to_string()]);
    }
    if let Some(c) = &cfg.config {
        largs.extend(["--config".into(), c.display().to_string()]);
    }
    for s in &cfg.set {
        largs.extend(["--set".into(), s.clone()]);
    }
    if let Some(d) = &run_dir {
        largs.extend(["--run-dir".into(), d.display().to_string()]);
    }
    if resume {
        largs.push("--resume".into());
    }
    if quiet {
        largs.push("--quiet".into());
    }
    // Validate the config here so a typo fails before any process starts.
    let resolved = cfg.resolve()?;
    let envs = actor_envs(resolved.num_envs, resolved.group_size, actors);
    let url = format!("http://{listen}");
    runtime()?.block_on(async move {
        let mut learner = Command::new(&exe)
            .args(&largs)
            .kill_on_drop(true)
            .spawn()
            .context("starting the learner")?;
        // Actors started before the learner listens log "learner unreachable" warnings that
        // a newcomer reads as a failure: wait for its port first. A learner that exits first
        // (a bad config) or is slow past the deadline is left to the supervision below, and
        // the actors' retries cover the rest.
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        while tokio::net::TcpStream::connect(listen).await.is_err()
            && learner.try_wait()?.is_none()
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
                .kill_on_drop(true)
                .spawn()
                .context("starting an actor")
        };
        let mut children: Vec<Child> = (0..actors).map(spawn_actor).collect::<Result<_>>()?;
        eprintln!("learner on {listen} with {actors} actors (Ctrl-C stops all)");
        let actor_urls: Vec<String> = actor_metrics
            .iter()
            .map(|a| format!("http://{a}/metrics"))
            .collect();
        eprintln!(
            "metrics: learner http://{metrics}/metrics; actors {}",
            actor_urls.join(" ")
        );
        let mut interrupted = false;
        let mut finished = vec![false; children.len()];
        let status = loop {
            tokio::select! {
                st = learner.wait() => break st?,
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
            if tokio::time::timeout(Duration::from_secs(10), c.wait()).await.is_err() {
                terminate(c);
                let _ = tokio::time::timeout(Duration::from_secs(10), c.wait()).await;
            }
        }
        if !status.success() && !interrupted {
            bail!("learner exited with {status}");
        }
        Ok(())
    })
}

fn terminate(c: &Child) {
    if let Some(pid) = c.id() {
        let _ = kill(Pid::from_raw(pid as i32), Signal::SIGTERM);
    }
}
