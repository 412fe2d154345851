//! The learner process's gRPC services: `Learner` (register, push trajectories, watch weights)
//! and `Policy` (act, policy info), plus standard health and reflection.
//!
//! Handlers stay thin: they authenticate, convert and validate, then hand chunks to the
//! training core over a bounded channel (backpressure, never an unbounded queue). The core runs
//! on a blocking thread, because updates are CPU-bound, and publishes each new version of the
//! weights through a `watch` channel that `WatchWeights` streams and `Act` reads.

use std::collections::{HashMap, HashSet};
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use boxpush_proto::pb;
use boxpush_proto::{MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use boxpush_sim::{EnvSpec, Trajectory};
use candle_nn::VarMap;
use prost::Message as _;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::{Stream, StreamExt};
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Response, Status, Streaming};

use crate::config::TrainConfig;
use crate::error::{LearnerError, Result};
use crate::model::{Actor, Arch, NetSpec, actor_only, import};
use crate::train::{RunOptions, Trainer};

/// Current weights: version and safetensors bytes.
pub type WeightsMsg = Arc<(u64, Vec<u8>)>;

/// Network and security settings of a server.
#[derive(Clone, Debug, Default)]
pub struct ServeOptions {
    /// Address to bind (port 0 picks a free port; the bound address is printed).
    pub listen: Option<SocketAddr>,
    /// Bearer token required on every Learner/Policy RPC (health stays open for probes).
    pub token: Option<String>,
    /// PEM certificate and key for TLS.
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
}

/// Serves the policy from fixed or changing weights.
pub struct PolicyState {
    env: EnvSpec,
    arch: Arch,
    spec: NetSpec,
    cfg: TrainConfig,
    weights: watch::Receiver<WeightsMsg>,
    checkpoint: String,
    cache: Mutex<Option<(u64, VarMap, Actor)>>,
    batcher: mpsc::Sender<ActJob>,
    max_batch: usize,
}

/// Actions, log-probs and the policy version that produced them.
type ActResult = std::result::Result<(Vec<f32>, Vec<f32>, u64), Status>;

struct ActJob {
    obs: Vec<f32>,
    deterministic: bool,
    seed: u64,
    reply: oneshot::Sender<ActResult>,
}

impl PolicyState {
    /// Builds the policy state and starts its batching worker.
    pub fn new(
        cfg: &TrainConfig,
        env: EnvSpec,
        weights: watch::Receiver<WeightsMsg>,
        checkpoint: String,
        max_batch: usize,
    ) -> Result<Arc<Self>> {
        let spec = NetSpec::from_env(&env)?;
        let (tx, rx) = mpsc::channel(1024);
        let state = Arc::new(Self {
            env,
            arch: cfg.arch(),
            spec,
            cfg: cfg.clone(),
            weights,
            checkpoint,
            cache: Mutex::new(None),
            batcher: tx,
            max_batch: max_batch.max(1),
        });
        // The worker holds a weak reference: when the server drops the state, the channel closes
        // and the worker ends (a strong one would keep itself alive and block runtime shutdown).
        let weak = Arc::downgrade(&state);
        tokio::task::spawn_blocking(move || Self::batch_loop(weak, rx));
        Ok(state)
    }

    /// Server-side batching: concurrent `Act` calls that arrive together share one forward pass
    /// (requests of the same mode are concatenated along the env axis).
    fn batch_loop(this: std::sync::Weak<Self>, mut rx: mpsc::Receiver<ActJob>) {
        while let Some(first) = rx.blocking_recv() {
            let Some(this) = this.upgrade() else { return };
            let mut jobs = vec![first];
            while jobs.len() < this.max_batch {
                match rx.try_recv() {
                    Ok(j) => jobs.push(j),
                    Err(_) => break,
                }
            }
            for deterministic in [true, false] {
                let group: Vec<ActJob> = jobs
                    .extract_if(.., |j| j.deterministic == deterministic)
                    .collect();
                if group.is_empty() {
                    continue;
                }
                let obs: Vec<f32> = group.iter().flat_map(|j| j.obs.iter().copied()).collect();
                let seed = group[0].seed;
                let result = this.forward(&obs, deterministic, seed);
                let per_row = this.spec.agents * this.spec.obs_dim;
                let (ad, n) = (this.spec.action_dim, this.spec.agents);
                let mut offset = 0;
                for j in group {
                    let envs = j.obs.len() / per_row;
                    let out = match &result {
                        Ok((a, lp, v)) => Ok((
                            a[offset * n * ad..(offset + envs) * n * ad].to_vec(),
                            lp[offset * n..(offset + envs) * n].to_vec(),
                            *v,
                        )),
                        Err(e) => Err(e.clone()),
                    };
                    offset += envs;
                    let _ = j.reply.send(out);
                }
            }
        }
    }

    fn forward(
        &self,
        obs: &[f32],
        deterministic: bool,
        seed: u64,
    ) -> std::result::Result<(Vec<f32>, Vec<f32>, u64), Status> {
        let w = self.weights.borrow().clone();
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        if cache.as_ref().is_none_or(|(v, ..)| *v != w.0) {
            let (vm, actor) = actor_only(&self.arch, &self.spec).map_err(internal)?;
            import(&vm, "actor.", &w.1).map_err(internal)?;
            *cache = Some((w.0, vm, actor));
        }
        let Some((v, _, actor)) = cache.as_ref() else {
            return Err(Status::unavailable("no policy loaded"));
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (a, lp) = actor.act(obs, &mut rng, deterministic).map_err(internal)?;
        Ok((a, lp, *v))
    }

    fn layout(&self) -> String {
        let segs: Vec<String> = self
            .env
            .obs_layout
            .iter()
            .map(|s| format!("{}[{}]", s.name, s.len))
            .collect();
        format!(
            "[num_envs, agents={}, obs_dim={}] with obs = {}",
            self.env.agents,
            self.env.obs_dim,
            segs.join(" ")
        )
    }
}

fn internal(e: impl std::fmt::Display) -> Status {
    Status::internal(e.to_string())
}

/// gRPC `Policy` service.
#[derive(Clone)]
pub struct PolicySvc {
    state: Arc<PolicyState>,
}

#[tonic::async_trait]
impl pb::policy_server::Policy for PolicySvc {
    async fn act(
        &self,
        req: Request<pb::ActRequest>,
    ) -> std::result::Result<Response<pb::ActResponse>, Status> {
        let size = req.get_ref().encoded_len();
        if size > MAX_MESSAGE_BYTES {
            return Err(Status::resource_exhausted(format!(
                "request is {size} bytes; the limit is {MAX_MESSAGE_BYTES}"
            )));
        }
        let r = req.into_inner();
        let s = &self.state;
        let per_env = s.env.agents * s.env.obs_dim;
        if r.num_envs == 0 || r.obs.len() != r.num_envs as usize * per_env {
            return Err(Status::invalid_argument(format!(
                "obs has {} floats for num_envs={}; expected num_envs × {} floats, layout {}",
                r.obs.len(),
                r.num_envs,
                per_env,
                s.layout()
            )));
        }
        if let Some(i) = r.obs.iter().position(|x| !x.is_finite()) {
            return Err(Status::invalid_argument(format!("obs[{i}] is not finite")));
        }
        let (tx, rx) = oneshot::channel();
        s.batcher
            .send(ActJob {
                obs: r.obs,
                deterministic: r.deterministic,
                seed: r.seed,
                reply: tx,
            })
            .await
            .map_err(|_| Status::unavailable("policy worker stopped"))?;
        let (actions, logp, policy_version) = rx
            .await
            .map_err(|_| Status::unavailable("policy worker stopped"))??;
        Ok(Response::new(pb::ActResponse {
            actions,
            logp,
            policy_version,
        }))
    }

    async fn get_policy_info(
        &self,
        _req: Request<pb::PolicyInfoRequest>,
    ) -> std::result::Result<Response<pb::PolicyInfo>, Status> {
        let s = &self.state;
        let a = s.env.action_dim;
        Ok(Response::new(pb::PolicyInfo {
            scenario: s.env.scenario.clone(),
            algo: s.cfg.algo.to_string(),
            dist: s.cfg.dist.to_string(),
            agents: s.env.agents as u32,
            obs_dim: s.env.obs_dim as u32,
            action_dim: a as u32,
            action_low: s.env.action_low[..a].to_vec(),
            action_high: s.env.action_high[..a].to_vec(),
            obs_layout: s
                .env
                .obs_layout
                .iter()
                .map(|g| pb::Segment {
                    name: g.name.clone(),
                    offset: g.offset as u32,
                    len: g.len as u32,
                })
                .collect(),
            policy_version: s.weights.borrow().0,
            checkpoint: s.checkpoint.clone(),
        }))
    }
}

/// Counters the learner exposes (logs, tests, benchmarks).
#[derive(Default, Debug)]
pub struct Counters {
    /// Chunks accepted into the training queue.
    pub accepted: AtomicU64,
    /// Chunks rejected at the door.
    pub rejected: AtomicU64,
    /// Accepted chunks dropped later for staleness.
    pub dropped_stale: AtomicU64,
    /// Env steps accepted.
    pub steps_accepted: AtomicU64,
    /// Bytes of accepted chunks.
    pub bytes_accepted: AtomicU64,
}

struct Session {
    actor_id: String,
    run_id: String,
    seen_chunks: HashSet<u64>,
    /// Latest policy version this actor reported running (from its chunks).
    version: u64,
}

/// Shared state of the `Learner` service.
pub struct LearnerState {
    cfg: TrainConfig,
    spec: NetSpec,
    max_policy_lag: u64,
    weights: watch::Receiver<WeightsMsg>,
    sessions: Mutex<HashMap<String, Session>>,
    chunks: mpsc::Sender<Trajectory>,
    /// Flips to true when the learner shuts down; long-lived streams end on it, so graceful
    /// shutdown does not wait forever for actors' `WatchWeights` streams.
    stop: watch::Receiver<bool>,
    /// Counters.
    pub counters: Counters,
}

impl LearnerState {
    fn version(&self) -> u64 {
        self.weights.borrow().0
    }

    /// Checks one wire chunk; returns the trajectory or the rejection reason.
    fn admit(&self, chunk: pb::TrajectoryChunk) -> std::result::Result<Trajectory, String> {
        let chunk_id = chunk.chunk_id;
        let session = chunk.session.clone();
        {
            let sessions = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
            let Some(s) = sessions.get(&session) else {
                return Err(format!(
                    "unknown actor session `{session}`: call Register first"
                ));
            };
            if s.seen_chunks.contains(&chunk_id) {
                return Err(format!("duplicate chunk {chunk_id} from {}", s.actor_id));
            }
        }
        let t = Trajectory::try_from(chunk)?;
        let current = self.version();
        if t.policy_version > current {
            return Err(format!(
                "policy version {} is newer than the learner's {current} (the learner restarted from a checkpoint)",
                t.policy_version
            ));
        }
        if current - t.policy_version > self.max_policy_lag {
            return Err(format!(
                "stale: policy version {} is {} behind the learner's {current} (max_policy_lag = {})",
                t.policy_version,
                current - t.policy_version,
                self.max_policy_lag
            ));
        }
        crate::ppo::check_chunk(&self.spec, &self.cfg, &t)?;
        let mut sessions = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(s) = sessions.get_mut(&session) {
            s.seen_chunks.insert(chunk_id);
            s.version = s.version.max(t.policy_version);
        }
        Ok(t)
    }

    /// Policy versions actors last reported, by actor id.
    pub fn actor_versions(&self) -> Vec<(String, String, u64)> {
        let sessions = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
        sessions
            .values()
            .map(|s| (s.actor_id.clone(), s.run_id.clone(), s.version))
            .collect()
    }
}

/// gRPC `Learner` service.
#[derive(Clone)]
pub struct LearnerSvc {
    state: Arc<LearnerState>,
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = std::result::Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl pb::learner_server::Learner for LearnerSvc {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> std::result::Result<Response<pb::RegisterResponse>, Status> {
        let r = req.into_inner();
        if r.protocol_version != PROTOCOL_VERSION {
            return Err(Status::failed_precondition(format!(
                "protocol version mismatch: actor speaks {}, learner speaks {PROTOCOL_VERSION}",
                r.protocol_version
            )));
        }
        let session = uuid::Uuid::new_v4().to_string();
        let version = self.state.version();
        tracing::info!(actor = %r.actor_id, run = %r.run_id, caps = ?r.capabilities, version, "actor registered");
        self.state
            .sessions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(
                session.clone(),
                Session {
                    actor_id: r.actor_id,
                    run_id: r.run_id,
                    seen_chunks: HashSet::new(),
                    version,
                },
            );
        Ok(Response::new(pb::RegisterResponse {
            protocol_version: PROTOCOL_VERSION,
            session,
            config_json: serde_json::to_string(&self.state.cfg).map_err(internal)?,
            actor_config_json: serde_json::to_string(&self.state.cfg.rollout())
                .map_err(internal)?,
            policy_version: version,
            min_policy_version: version.saturating_sub(self.state.max_policy_lag),
        }))
    }

    type PushTrajectoriesStream = BoxStream<pb::PushAck>;

    async fn push_trajectories(
        &self,
        req: Request<Streaming<pb::TrajectoryChunk>>,
    ) -> std::result::Result<Response<Self::PushTrajectoriesStream>, Status> {
        let mut inbound = req.into_inner();
        let state = self.state.clone();
        let mut stop = self.state.stop.clone();
        let (tx, rx) = mpsc::channel::<std::result::Result<pb::PushAck, Status>>(16);
        tokio::spawn(async move {
            let (mut ok, mut bad) = (0u64, 0u64);
            loop {
                let next = tokio::select! {
                    n = inbound.next() => n,
                    _ = wait_stop(&mut stop) => {
                        let _ = tx.send(Err(Status::unavailable("learner is shutting down"))).await;
                        break;
                    }
                };
                let chunk = match next {
                    None => break,
                    Some(Ok(c)) => c,
                    Some(Err(status)) => {
                        // tonic reports an over-limit message as OUT_OF_RANGE; gRPC's code for
                        // "message too large" is RESOURCE_EXHAUSTED, which is what clients expect.
                        let status = if status.message().contains("too large") {
                            Status::resource_exhausted(status.message().to_string())
                        } else {
                            status
                        };
                        // The stream is broken (e.g. the actor died mid-message): nothing partial
                        // was queued, since chunks are only queued whole.
                        tracing::info!(code = ?status.code(), "trajectory stream ended: {}", status.message());
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let chunk_id = chunk.chunk_id;
                let bytes = chunk.encoded_len() as u64;
                let ack = match state.admit(chunk) {
                    Ok(t) => {
                        let steps = t.env_steps() as u64;
                        if state.chunks.send(t).await.is_err() {
                            let _ = tx
                                .send(Err(Status::unavailable("learner is shutting down")))
                                .await;
                            break;
                        }
                        ok += 1;
                        state.counters.accepted.fetch_add(1, Ordering::Relaxed);
                        state
                            .counters
                            .steps_accepted
                            .fetch_add(steps, Ordering::Relaxed);
                        state
                            .counters
                            .bytes_accepted
                            .fetch_add(bytes, Ordering::Relaxed);
                        pb::PushAck {
                            chunk_id,
                            accepted: true,
                            reason: String::new(),
                            accepted_total: ok,
                            rejected_total: bad,
                            policy_version: state.version(),
                        }
                    }
                    Err(reason) => {
                        bad += 1;
                        state.counters.rejected.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(chunk_id, %reason, "chunk rejected");
                        pb::PushAck {
                            chunk_id,
                            accepted: false,
                            reason,
                            accepted_total: ok,
                            rejected_total: bad,
                            policy_version: state.version(),
                        }
                    }
                };
                if tx.send(Ok(ack)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    type WatchWeightsStream = BoxStream<pb::Weights>;

    async fn watch_weights(
        &self,
        req: Request<pb::WatchWeightsRequest>,
    ) -> std::result::Result<Response<Self::WatchWeightsStream>, Status> {
        let after = req.into_inner().after_version;
        let mut rx = self.state.weights.clone();
        let mut stop = self.state.stop.clone();
        let stream = async_stream(
            move |tx: mpsc::Sender<std::result::Result<pb::Weights, Status>>| async move {
                loop {
                    let w = rx.borrow_and_update().clone();
                    if w.0 > after || after == 0 {
                        let msg = pb::Weights {
                            version: w.0,
                            safetensors: w.1.clone(),
                        };
                        if tx.send(Ok(msg)).await.is_err() {
                            return;
                        }
                    }
                    tokio::select! {
                        r = rx.changed() => if r.is_err() { return },
                        _ = wait_stop(&mut stop) => {
                            let _ = tx.send(Err(Status::unavailable("learner is shutting down"))).await;
                            return;
                        }
                    }
                }
            },
        );
        Ok(Response::new(stream))
    }
}

/// Resolves once the stop flag is true (the guard is dropped inside, keeping callers `Send`).
async fn wait_stop(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|v| *v).await;
}

/// Runs `f` as a task feeding a bounded channel and returns the channel as a stream.
fn async_stream<T, F, Fut>(f: F) -> BoxStream<T>
where
    T: Send + 'static,
    F: FnOnce(mpsc::Sender<std::result::Result<T, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = mpsc::channel(4);
    tokio::spawn(f(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}

/// Checks `authorization: Bearer TOKEN` when a token is configured.
#[derive(Clone)]
pub struct Auth {
    token: Option<Arc<String>>,
}

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> std::result::Result<Request<()>, Status> {
        let Some(token) = &self.token else {
            return Ok(req);
        };
        let got = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        match got.and_then(|v| v.strip_prefix("Bearer ")) {
            Some(t) if t == token.as_str() => Ok(req),
            Some(_) => Err(Status::unauthenticated("bad bearer token")),
            None => Err(Status::unauthenticated(
                "missing `authorization: Bearer <token>` metadata",
            )),
        }
    }
}

async fn serve_router(
    opts: &ServeOptions,
    learner: Option<LearnerSvc>,
    policy: PolicySvc,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let addr = opts
        .listen
        .unwrap_or_else(|| SocketAddr::from(([127, 0, 0, 1], 50051)));
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| LearnerError::config(format!("cannot listen on {addr}: {e}")))?;
    let bound = listener
        .local_addr()
        .map_err(|e| LearnerError::config(e.to_string()))?;
    let auth = Auth {
        token: opts.token.clone().map(Arc::new),
    };
    let (health, health_svc) = tonic_health::server::health_reporter();
    health
        .set_serving::<pb::policy_server::PolicyServer<PolicySvc>>()
        .await;
    if learner.is_some() {
        health
            .set_serving::<pb::learner_server::LearnerServer<LearnerSvc>>()
            .await;
    }
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(boxpush_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| LearnerError::config(e.to_string()))?;
    let mut builder = Server::builder();
    if let Some((cert, key)) = &opts.tls {
        builder = builder
            .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))
            .map_err(|e| LearnerError::config(format!("tls: {e}")))?;
    }
    // Act requests are size-checked in the handler (to answer RESOURCE_EXHAUSTED); tonic's own
    // limit sits above ours so that check is reached.
    let policy_server = pb::policy_server::PolicyServer::new(policy)
        .max_decoding_message_size(2 * MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut router = builder
        .add_service(health_svc)
        .add_service(reflection)
        .add_service(tonic::service::interceptor::InterceptedService::new(
            policy_server,
            auth.clone(),
        ));
    if let Some(l) = learner {
        let learner_server = pb::learner_server::LearnerServer::new(l)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        router = router.add_service(tonic::service::interceptor::InterceptedService::new(
            learner_server,
            auth,
        ));
    }
    eprintln!("listening on {bound}");
    router
        .serve_with_incoming_shutdown(
            tokio_stream::wrappers::TcpListenerStream::new(listener),
            shutdown,
        )
        .await
        .map_err(|e| LearnerError::config(format!("server: {e}")))
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// Runs the learner process until the step budget is spent or a signal arrives; checkpoints on
/// the way out.
pub async fn run_learner(
    cfg: TrainConfig,
    run: RunOptions,
    net: ServeOptions,
    max_policy_lag: u64,
) -> Result<crate::train::TrainSummary> {
    let (env, _) = {
        let s = boxpush_sim::scenarios::build(&cfg.scenario, cfg.env.clone())
            .map_err(|e| LearnerError::config(e.to_string()))?;
        (s.spec().clone(), ())
    };
    let trainer = tokio::task::block_in_place(|| Trainer::new(&cfg, &run))?;
    let cfg = trainer.learner.cfg.clone();
    let (wtx, wrx) = watch::channel(Arc::new((
        trainer.learner.version,
        trainer.learner.actor_weights()?,
    )));
    // Room for two chunks: enough to keep actors busy during an
    // update, small enough that data never gets much staler than one version.
    let (ctx, crx) = mpsc::channel::<Trajectory>(2);
    let (stop_tx, stop_rx) = watch::channel(false);
    let state = Arc::new(LearnerState {
        spec: trainer.learner.spec.clone(),
        cfg: cfg.clone(),
        max_policy_lag,
        weights: wrx.clone(),
        sessions: Mutex::new(HashMap::new()),
        chunks: ctx,
        stop: stop_rx.clone(),
        counters: Counters::default(),
    });
    let policy = PolicySvc {
        state: PolicyState::new(
            &cfg,
            env,
            wrx.clone(),
            run.run_dir
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            DEFAULT_MAX_BATCH,
        )?,
    };
    let core_state = state.clone();
    let mut core_stop = stop_rx.clone();
    let core = tokio::task::spawn_blocking(move || {
        let handle = tokio::runtime::Handle::current();
        core_loop(
            trainer,
            crx,
            wtx,
            &core_state,
            max_policy_lag,
            &handle,
            &mut core_stop,
        )
    });
    let server_stop = {
        let mut s = stop_rx.clone();
        async move {
            wait_stop(&mut s).await;
            // Let streams see the stop flag and say goodbye.
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    };
    let signal_stop = stop_tx.clone();
    tokio::spawn(async move {
        shutdown_signal().await;
        tracing::info!("signal received: checkpointing and shutting down");
        let _ = signal_stop.send(true);
    });
    let svc = LearnerSvc {
        state: state.clone(),
    };
    let server =
        tokio::spawn(async move { serve_router(&net, Some(svc), policy, server_stop).await });
    let summary = core
        .await
        .map_err(|e| LearnerError::config(format!("training core panicked: {e}")));
    let _ = stop_tx.send(true);
    // Graceful shutdown, bounded: clients that keep connections open cannot hold the exit.
    match tokio::time::timeout(Duration::from_secs(3), server).await {
        Ok(Ok(r)) => r?,
        Ok(Err(e)) => return Err(LearnerError::config(format!("server task: {e}"))),
        Err(_) => tracing::warn!("server did not shut down within 3 s; exiting anyway"),
    }
    summary?
}

fn core_loop(
    mut trainer: Trainer,
    mut rx: mpsc::Receiver<Trajectory>,
    weights: watch::Sender<WeightsMsg>,
    state: &LearnerState,
    max_policy_lag: u64,
    handle: &tokio::runtime::Handle,
    stop: &mut watch::Receiver<bool>,
) -> Result<crate::train::TrainSummary> {
    let target = trainer.learner.cfg.batch_env_steps();
    let mut batch: Vec<Trajectory> = Vec::new();
    let mut steps = 0usize;
    let mut wait_started = Instant::now();
    while !trainer.done() {
        let next = handle.block_on(async {
            tokio::select! {
                c = rx.recv() => c,
                _ = wait_stop(stop) => None,
            }
        });
        let Some(t) = next else { break };
        if batch.is_empty() {
            wait_started = Instant::now();
        }
        steps += t.env_steps();
        batch.push(t);
        if steps < target {
            continue;
        }
        // The policy-lag gate, again at update time: versions moved while chunks queued.
        let version = trainer.learner.version;
        let before = batch.len();
        batch.retain(|t| version - t.policy_version.min(version) <= max_policy_lag);
        let dropped = (before - batch.len()) as u64;
        if dropped > 0 {
            state
                .counters
                .dropped_stale
                .fetch_add(dropped, Ordering::Relaxed);
            tracing::info!(dropped, version, "stale chunks dropped at update time");
        }
        steps = batch.iter().map(Trajectory::env_steps).sum();
        if steps < target {
            continue;
        }
        let wait_ms = wait_started.elapsed().as_secs_f64() * 1e3;
        let stats = trainer.step(std::mem::take(&mut batch), wait_ms)?;
        steps = 0;
        if stats.refused.is_none() {
            let bytes = trainer.learner.actor_weights()?;
            weights.send_replace(Arc::new((trainer.learner.version, bytes)));
        }
    }
    tracing::info!(
        updates = trainer.learner.updates,
        "training core stopping; writing checkpoint"
    );
    trainer.finish()
}

/// Requests one `Act` forward pass may combine.
pub const DEFAULT_MAX_BATCH: usize = 256;

/// Runs the `Policy` service alone from a checkpoint (`boxpush serve`); `max_batch = 1`
/// disables server-side batching (for benchmarks).
pub async fn serve_checkpoint(
    path: &std::path::Path,
    net: ServeOptions,
    max_batch: usize,
) -> Result<()> {
    let path = crate::checkpoint::resolve(path)?;
    let (meta, _) = crate::checkpoint::load(&path)?;
    let scenario = boxpush_sim::scenarios::build(&meta.config.scenario, meta.config.env.clone())
        .map_err(|e| LearnerError::config(e.to_string()))?;
    let bytes = std::fs::read(&path).map_err(|source| LearnerError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let (_wtx, wrx) = watch::channel(Arc::new((meta.version, bytes)));
    let policy = PolicySvc {
        state: PolicyState::new(
            &meta.config,
            scenario.spec().clone(),
            wrx,
            path.display().to_string(),
            max_batch,
        )?,
    };
    serve_router(&net, None, policy, shutdown_signal()).await
}

/// Small helper for clients: a deadline-free connect with a timeout.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
