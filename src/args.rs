//! Flags shared by several commands: the config choices, server and client security, and the
//! runtime and signal plumbing every networked command uses.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use boxpush_actor::client::Connect;
use boxpush_learner::algo::Algo;
use boxpush_learner::config::{ResumeFlags, TrainConfig};
use boxpush_policy::dist::DistKind;
use boxpush_policy::hierarchy::HierarchyKind;
use boxpush_server::ServeOptions;
use clap::Args;
use tokio_util::sync::CancellationToken;

/// Flags that pick the effective config (shared by train, learner and config show).
#[derive(Args, Clone, Debug, Default)]
pub struct ConfigArgs {
    /// Scenario (see `boxpush sim scenarios`).
    #[arg(long)]
    pub scenario: Option<String>,
    /// Algorithm.
    #[arg(long, value_enum)]
    pub algo: Option<Algo>,
    /// Action distribution (`model.dist`).
    #[arg(long, value_enum)]
    pub dist: Option<DistKind>,
    /// Box-assignment layer (`hierarchy.kind`).
    #[arg(long, value_enum)]
    pub hierarchy: Option<HierarchyKind>,
    /// Seed of the run (`seed`): envs, initial weights and minibatch order.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Warm-start from another run's checkpoint (file, checkpoints/ or run folder): tensors
    /// with the same name and shape are copied; recorded in config.json as `run.init_from`.
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// TOML config file (keys as printed by `boxpush config show`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config key: `--set ppo.learning_rate=1e-3 --set env.agents=1`
    /// (`boxpush config keys` lists the keys that were renamed).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// A resolved config, used as it is (a run's `config.json`, as `train --actors N` writes
    /// it for its learner and `study` for its cells): no preset, file or override applies.
    #[arg(long, conflicts_with_all = ["scenario", "algo", "dist", "hierarchy", "seed", "init_from", "config", "set"])]
    pub config_json: Option<PathBuf>,
}

impl ConfigArgs {
    /// The `--set` overrides with the choice flags appended (a flag beats a file).
    fn overrides(&self) -> Result<Vec<String>> {
        let mut set = self.set.clone();
        if let Some(d) = self.dist {
            set.push(format!("model.dist={d}"));
        }
        if let Some(h) = self.hierarchy {
            set.push(format!("hierarchy.kind={h}"));
        }
        if let Some(k) = self.seed {
            set.push(format!("seed={k}"));
        }
        if let Some(p) = &self.init_from {
            if !p.exists() {
                bail!(
                    "--init-from {}: no such checkpoint or run folder",
                    p.display()
                );
            }
            set.push(format!(
                "run.init_from={}",
                serde_json::to_string(&p.display().to_string())?
            ));
        }
        Ok(set)
    }

    /// Resolves the effective config of a new run (or loads `--config-json`).
    pub fn resolve(&self) -> Result<TrainConfig> {
        if let Some(p) = &self.config_json {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let v = serde_json::from_str(&text)
                .with_context(|| format!("{}: not a run's config.json", p.display()))?;
            return Ok(TrainConfig::from_saved(v)?);
        }
        let text = match &self.config {
            Some(p) => Some((
                p.display().to_string(),
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )),
            None => None,
        };
        Ok(TrainConfig::resolve(
            self.scenario.as_deref(),
            self.algo,
            text.as_ref().map(|(p, t)| (p.as_str(), t.as_str())),
            &self.overrides()?,
        )?)
    }

    /// The effective config of a train or learner command: the run's own config when resuming
    /// (with safe overrides), else [`ConfigArgs::resolve`].
    pub fn effective(&self, run_dir: Option<&Path>, resume: bool) -> Result<TrainConfig> {
        if self.config_json.is_some() {
            // Already resolved (a resumed run's too): the given value is the run's config.
            return self.resolve();
        }
        if let (true, Some(dir)) = (resume, run_dir) {
            if self.config.is_some() {
                bail!("--config cannot be combined with --resume: the run's own config is used");
            }
            let flags = ResumeFlags {
                scenario: self.scenario.as_deref(),
                algo: self.algo,
                dist: self.dist,
                hierarchy: self.hierarchy,
            };
            if let Some(c) = boxpush_learner::train::resume_config(dir, flags, &self.set)? {
                return Ok(c);
            }
            tracing::warn!(dir = %dir.display(), "no checkpoint to resume from; starting the run");
        }
        self.resolve()
    }
}

fn read(p: &Path) -> Result<Vec<u8>> {
    std::fs::read(p).with_context(|| format!("reading {}", p.display()))
}

/// The bearer token from `--token-file` (the documented way: a file, not the command line,
/// which `ps` shows) or `--token` / `BOXPUSH_TOKEN`. Trailing newlines are not part of it, and
/// an empty token means none.
fn token(token: &Option<String>, file: &Option<PathBuf>) -> Result<Option<String>> {
    let t = match file {
        Some(p) => Some(
            std::fs::read_to_string(p)
                .with_context(|| format!("reading the token file {}", p.display()))?
                .trim_end_matches(['\n', '\r'])
                .to_string(),
        ),
        None => token.clone(),
    };
    Ok(t.filter(|t| !t.is_empty()))
}

/// Security flags of a server.
#[derive(Args, Clone, Debug)]
pub struct ServerSecurity {
    /// A file holding the bearer token every Learner/Policy RPC must carry
    /// (`authorization: Bearer TOKEN`).
    #[arg(long, env = "BOXPUSH_TOKEN_FILE", conflicts_with = "token")]
    pub token_file: Option<PathBuf>,
    /// The token itself (prefer --token-file: the command line is visible to `ps`).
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
    /// The server options for `listen`, with `limits`.
    pub fn options(
        &self,
        listen: SocketAddr,
        limits: boxpush_server::TransportLimits,
    ) -> Result<ServeOptions> {
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
            _ => None,
        };
        let token = token(&self.token, &self.token_file)?;
        if token.is_some() && tls.is_none() && !listen.ip().is_loopback() {
            tracing::warn!(
                %listen,
                "a bearer token is required but TLS is off: the token crosses the network in clear text; add --tls-cert and --tls-key"
            );
        }
        Ok(ServeOptions {
            listen: Some(listen),
            token,
            tls,
            tls_client_ca: self.tls_client_ca.as_deref().map(read).transpose()?,
            limits,
        })
    }
}

/// Client-side connection flags.
#[derive(Args, Clone, Debug)]
pub struct ClientSecurity {
    /// A file holding the bearer token.
    #[arg(long, env = "BOXPUSH_TOKEN_FILE", conflicts_with = "token")]
    pub token_file: Option<PathBuf>,
    /// The bearer token itself (prefer --token-file: the command line is visible to `ps`).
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
    /// How to connect to `url`.
    pub fn connect(&self, url: &str) -> Result<Connect> {
        let tls_identity = match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
            _ => None,
        };
        let token = token(&self.token, &self.token_file)?;
        if token.is_some() && url.starts_with("http://") && !loopback_url(url) {
            tracing::warn!(
                url,
                "a bearer token over plain http://: it crosses the network in clear text; use https:// with --tls-ca"
            );
        }
        Ok(Connect {
            url: url.to_string(),
            token,
            tls_ca: self.tls_ca.as_deref().map(read).transpose()?,
            tls_ca_path: self.tls_ca.as_ref().map(|p| p.display().to_string()),
            tls_identity,
        })
    }
}

/// Whether an `http://host:port` URL names this machine.
fn loopback_url(url: &str) -> bool {
    let host = url
        .trim_start_matches("http://")
        .split(['/', ':'])
        .next()
        .unwrap_or_default();
    host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
        || url.starts_with("http://[::1]")
}

/// The multi-threaded runtime every networked command runs in (two workers: these machines'
/// cores).
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?)
}

/// A token cancelled on Ctrl-C or SIGTERM.
pub fn signal_token() -> CancellationToken {
    let token = CancellationToken::new();
    let t = token.clone();
    tokio::spawn(async move {
        boxpush_server::shutdown_signal().await;
        t.cancel();
    });
    token
}

/// Prints `v` as one JSON line (`json`) or pretty-printed.
pub fn print_json(v: &impl serde::Serialize, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(v)?);
    } else {
        println!("{}", serde_json::to_string_pretty(v)?);
    }
    Ok(())
}

/// The transport limits of a server (`boxpush learner`, `boxpush serve`).
#[derive(Args, Clone, Debug)]
pub struct TransportArgs {
    /// Concurrent HTTP/2 streams one connection may open.
    #[arg(long, default_value_t = 64)]
    pub max_streams_per_connection: u32,
    /// Open connections at most; more are closed at once.
    #[arg(long, default_value_t = 512)]
    pub max_connections: usize,
    /// Seconds of silence after which a connection is pinged (HTTP/2 keepalive).
    #[arg(long, default_value_t = 30.0)]
    pub keepalive_interval: f64,
    /// Seconds a keepalive ping may go unanswered before the connection is closed.
    #[arg(long, default_value_t = 10.0)]
    pub keepalive_timeout: f64,
    /// Seconds a TLS handshake may take.
    #[arg(long, default_value_t = 10.0)]
    pub tls_handshake_timeout: f64,
    /// Seconds a unary call (Register, Act, GetPolicyInfo) may take.
    #[arg(long, default_value_t = 30.0)]
    pub unary_timeout: f64,
    /// Act requests waiting for a forward at most (more get RESOURCE_EXHAUSTED).
    #[arg(long, default_value_t = 4096)]
    pub max_act_queue: usize,
    /// Envs one Act request may carry.
    #[arg(long, default_value_t = 4096)]
    pub max_act_envs: usize,
    /// Bytes of messages still arriving that one connection may hold (a message that would
    /// pass it gets RESOURCE_EXHAUSTED).
    #[arg(long, default_value_t = 96 << 20)]
    pub max_inflight_per_connection: usize,
    /// Bytes of messages still arriving that all connections together may hold.
    #[arg(long, default_value_t = 256 << 20)]
    pub max_inflight: usize,
}

fn secs(s: f64) -> std::time::Duration {
    std::time::Duration::from_secs_f64(s.max(0.001))
}

impl TransportArgs {
    /// The transport limits.
    pub fn limits(&self) -> boxpush_server::TransportLimits {
        boxpush_server::TransportLimits {
            max_streams_per_connection: self.max_streams_per_connection.max(1),
            max_connections: self.max_connections.max(1),
            keepalive_interval: secs(self.keepalive_interval),
            keepalive_timeout: secs(self.keepalive_timeout),
            tls_handshake_timeout: secs(self.tls_handshake_timeout),
            unary_timeout: secs(self.unary_timeout),
            inflight: boxpush_server::inflight::InFlightLimits {
                per_connection: self.max_inflight_per_connection.max(1),
                total: self.max_inflight.max(1),
            },
        }
    }

    /// What Act callers may ask, with `max_batch` requests per forward and observations
    /// bounded by `max_abs_obs`.
    pub fn act(&self, max_batch: usize, max_abs_obs: f32) -> boxpush_server::ActLimits {
        boxpush_server::ActLimits {
            max_batch,
            max_queue: self.max_act_queue.max(1),
            max_envs: self.max_act_envs.max(1),
            max_abs_obs,
        }
    }
}
