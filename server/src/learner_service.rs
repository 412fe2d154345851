//! The `Learner` service: `Register`, `PushTrajectories` and `WatchWeights`.
//!
//! Handlers stay thin: they authenticate (in the transport layer), pass each chunk through
//! admission ([`crate::admission`]: every rule, once), then hand it to the training core over
//! a bounded channel (backpressure, never an unbounded queue). Sessions live in
//! [`crate::sessions`], weights streams in [`crate::weights`]. At most `max_streams`
//! trajectory streams are open at once, each closed after `session_idle` without a chunk.
//! The core gives a *strike* to a session whose chunks make an update non-finite;
//! `max_strikes` strikes refuse the session.

use std::net::IpAddr;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use boxpush_learner::config::TrainConfig;
use boxpush_learner::ppo::Learner;
use boxpush_policy::model::NetSpec;
use boxpush_proto::PROTOCOL_VERSION;
use boxpush_proto::pb;
use boxpush_sim::Trajectory;
use prost::Message as _;
use tokio::sync::{mpsc, watch};
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::admission::{
    ActionEnvelope, ChunkBounds, ChunkRules, Gate, RejectReason, Rejection, RunState,
};
use crate::internal;
use crate::metrics as series;
use crate::sessions::{Caps, Sessions};
use crate::weights::{BoxStream, WeightsMsg};
/// What peers may make the learner hold, and what they may send.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Chunks from a policy more than this many versions old are refused.
    pub max_policy_lag: u64,
    /// Value bounds of accepted chunks.
    pub bounds: ChunkBounds,
    /// A session with no accepted chunk or weights for this long is idle (evictable, then
    /// expired); a trajectory stream with no accepted chunk for this long is closed.
    pub session_idle: Duration,
    /// Live sessions at most (only idle ones are ever evicted to make room).
    pub max_sessions: usize,
    /// Live sessions registered from one peer address at most.
    pub max_sessions_per_peer: usize,
    /// Concurrent trajectory and weights streams from one peer address at most.
    pub max_streams_per_peer: usize,
    /// `WatchWeights` streams one session may hold open.
    pub max_watchers_per_session: u32,
    /// Strikes (chunks that made an update non-finite) that refuse an actor.
    pub max_strikes: u32,
    /// Chunks rejected in a row that close a trajectory stream and cool its actor down.
    pub max_rejected_in_a_row: u32,
    /// How long an actor whose stream was closed for rejections is refused.
    pub cooldown: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_policy_lag: 4,
            bounds: ChunkBounds::default(),
            session_idle: Duration::from_secs(120),
            max_sessions: 1024,
            max_sessions_per_peer: 256,
            max_streams_per_peer: 512,
            max_watchers_per_session: 2,
            max_strikes: 3,
            max_rejected_in_a_row: 16,
            cooldown: Duration::from_secs(60),
        }
    }
}

/// Counters the learner exposes (logs, metrics, tests, benchmarks).
#[derive(Default, Debug)]
pub struct Counters {
    /// Chunks accepted into the training queue.
    pub accepted: AtomicU64,
    /// Chunks rejected at the door (bad, stale, unknown session, ...).
    pub rejected: AtomicU64,
    /// Chunks that arrived after the run completed (actors collect while the last update
    /// runs): turned away, but not a fault of the peer.
    pub after_complete: AtomicU64,
    /// Env steps accepted.
    pub steps_accepted: AtomicU64,
    /// Bytes of accepted chunks.
    pub bytes_accepted: AtomicU64,
    /// Sessions expired or evicted.
    pub sessions_expired: AtomicU64,
    /// Strikes given.
    pub strikes: AtomicU64,
    /// Trajectory and weights streams open now.
    pub streams: AtomicUsize,
    /// Trajectory streams closed for rejected chunks (their actors cooled down).
    pub cooled_down: AtomicU64,
    /// Ids of `WatchWeights` streams.
    watch_ids: AtomicU64,
}

/// A chunk that passed admission, with the session that sent it.
pub struct Admitted {
    /// Session token (for strikes).
    pub session: String,
    /// The chunk's id in its session (for the ledger).
    pub chunk_id: u64,
    /// The chunk.
    pub traj: Trajectory,
}

/// Shared state of the `Learner` service.
pub struct LearnerState {
    cfg: TrainConfig,
    /// What `Register` tells actors of the config: no server paths.
    public_cfg: TrainConfig,
    limits: Limits,
    weights: watch::Receiver<WeightsMsg>,
    sessions: Mutex<Sessions>,
    /// Open streams per peer address.
    peer_streams: Mutex<std::collections::HashMap<IpAddr, usize>>,
    gate: Gate,
    chunks: mpsc::Sender<Admitted>,
    /// Set by the training core when the budget is spent, before it stops taking chunks (the
    /// final weights are published after the last update): a chunk turned away then is
    /// refused as `RunComplete`, not `ShuttingDown`.
    finished: std::sync::atomic::AtomicBool,
    /// Cancelled when the learner stops; long-lived streams end on it, so graceful shutdown
    /// does not wait forever for actors' `WatchWeights` streams.
    stop: CancellationToken,
    /// Counters.
    pub counters: Counters,
}

impl LearnerState {
    /// The service state; chunks that pass admission go to `chunks`.
    pub fn new(
        cfg: TrainConfig,
        spec: NetSpec,
        limits: Limits,
        weights: watch::Receiver<WeightsMsg>,
        chunks: mpsc::Sender<Admitted>,
        stop: CancellationToken,
    ) -> Arc<Self> {
        let gate = Gate::new(
            ChunkRules::new(&cfg, spec, limits.bounds.clone()),
            limits.max_policy_lag,
            limits.max_strikes,
            limits.session_idle.as_secs(),
        );
        let mut public_cfg = cfg.clone();
        if !public_cfg.run.init_from.is_empty() {
            public_cfg.run.init_from = "(a checkpoint on the learner)".into();
        }
        Arc::new(Self {
            public_cfg,
            cfg,
            limits,
            weights,
            sessions: Mutex::new(Sessions::default()),
            peer_streams: Mutex::new(Default::default()),
            gate,
            chunks,
            finished: std::sync::atomic::AtomicBool::new(false),
            stop,
            counters: Counters::default(),
        })
    }

    fn run(&self) -> RunState {
        let w = self.weights.borrow();
        RunState {
            version: w.version,
            stage: w.stage,
            complete: w.complete,
        }
    }

    /// The budget is spent: chunks turned away from now on are refused as `RunComplete`.
    pub fn budget_spent(&self) {
        self.finished.store(true, Ordering::SeqCst);
    }

    /// Records what the learner's current Normal policy, published as `version`, can sample
    /// (see [`Gate`]); nothing for a Beta policy.
    pub fn note_policy(&self, version: u64, learner: &Learner) -> boxpush_learner::Result<()> {
        if let Some(std) = learner.action_std()? {
            let mean_bound = learner.model.actor.mean_bound()?.unwrap_or_default();
            self.gate
                .note_policy(version, ActionEnvelope { std, mean_bound });
        }
        Ok(())
    }

    fn sessions(&self) -> std::sync::MutexGuard<'_, Sessions> {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Live sessions.
    pub fn live_sessions(&self) -> usize {
        self.sessions().len()
    }

    fn caps(&self) -> Caps {
        Caps {
            sessions: self.limits.max_sessions,
            per_peer: self.limits.max_sessions_per_peer,
            idle: self.limits.session_idle,
        }
    }

    /// Opens a stream slot for `peer`, or says the peer has its share.
    fn open_stream(self: &Arc<Self>, peer: Option<IpAddr>) -> Result<StreamSlot, Status> {
        if let Some(ip) = peer {
            let mut m = self.peer_streams.lock().unwrap_or_else(|p| p.into_inner());
            let n = m.entry(ip).or_default();
            if *n >= self.limits.max_streams_per_peer {
                return Err(Status::resource_exhausted(format!(
                    "{n} streams are open from this address; the limit is {}",
                    self.limits.max_streams_per_peer
                )));
            }
            *n += 1;
        }
        self.counters.streams.fetch_add(1, Ordering::Relaxed);
        Ok(StreamSlot {
            state: self.clone(),
            peer,
        })
    }

    /// Expires idle sessions (also done on every Register).
    pub fn sweep(&self) {
        let gone = self.sessions().sweep(self.limits.session_idle);
        self.counters
            .sessions_expired
            .fetch_add(gone, Ordering::Relaxed);
        ::metrics::gauge!(series::SESSIONS).set(self.live_sessions() as f64);
    }

    /// Updates the training-queue depth gauge.
    pub fn queue_gauge(&self) {
        let depth = self.chunks.max_capacity() - self.chunks.capacity();
        ::metrics::gauge!(series::QUEUE_DEPTH).set(depth as f64);
    }

    /// Gives the session a strike for sending chunks that poisoned an update; returns the
    /// actor id and its strikes so far.
    pub fn strike(&self, token: &str) -> Option<(String, u32)> {
        self.counters.strikes.fetch_add(1, Ordering::Relaxed);
        let cap = 2 * self.limits.max_sessions;
        self.sessions().strike(token, cap)
    }
}

/// gRPC `Learner` service.
#[derive(Clone)]
pub struct LearnerSvc {
    state: Arc<LearnerState>,
}

impl LearnerSvc {
    /// The service over `state`.
    pub fn new(state: Arc<LearnerState>) -> Self {
        Self { state }
    }
}

/// Gives back a stream's slot (global and per peer) when its task ends, however it ends.
struct StreamSlot {
    state: Arc<LearnerState>,
    peer: Option<IpAddr>,
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        self.state.counters.streams.fetch_sub(1, Ordering::Relaxed);
        if let Some(ip) = self.peer {
            let mut m = self
                .state
                .peer_streams
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            if let Some(n) = m.get_mut(&ip) {
                *n = n.saturating_sub(1);
                if *n == 0 {
                    m.remove(&ip);
                }
            }
        }
    }
}

/// Takes a `WatchWeights` stream out of its session when the stream ends.
struct WatcherSlot {
    state: Arc<LearnerState>,
    session: String,
    id: u64,
}

impl Drop for WatcherSlot {
    fn drop(&mut self) {
        self.state.sessions().unwatch(&self.session, self.id);
    }
}

#[tonic::async_trait]
impl pb::learner_server::Learner for LearnerSvc {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> std::result::Result<Response<pb::RegisterResponse>, Status> {
        let peer = req.remote_addr().map(|a| a.ip());
        let r = req.into_inner();
        if r.protocol_version != PROTOCOL_VERSION {
            return Err(Status::failed_precondition(format!(
                "protocol version mismatch: the actor speaks boxpush.v1 protocol {}, the learner speaks {PROTOCOL_VERSION}; run the same boxpush release on both",
                r.protocol_version
            )));
        }
        if r.actor_id.is_empty() || r.actor_id.len() > 256 {
            return Err(Status::invalid_argument("actor_id must be 1 to 256 bytes"));
        }
        if r.run_id.len() > 256 || r.capabilities.iter().any(|c| c.len() > 256) {
            return Err(Status::invalid_argument(
                "run_id and each capability must be at most 256 bytes",
            ));
        }
        let st = &self.state;
        let token = uuid::Uuid::new_v4().to_string();
        let run = st.run();
        let replaced = {
            let mut s = st.sessions();
            let (replaced, gone) = s
                .register(&r.actor_id, peer, token.clone(), st.caps())
                .map_err(|why| {
                    tracing::debug!(actor = %r.actor_id, %why, "register refused");
                    Status::resource_exhausted(why.to_string())
                })?;
            st.counters
                .sessions_expired
                .fetch_add(gone, Ordering::Relaxed);
            ::metrics::gauge!(series::SESSIONS).set(s.len() as f64);
            replaced
        };
        tracing::info!(actor = %r.actor_id, replaced, version = run.version, "actor registered");
        Ok(Response::new(pb::RegisterResponse {
            protocol_version: PROTOCOL_VERSION,
            session: token,
            config_json: serde_json::to_string(&st.public_cfg).map_err(internal)?,
            actor_config_json: serde_json::to_string(
                &st.cfg.rollout_at(run.stage as usize).map_err(internal)?,
            )
            .map_err(internal)?,
            policy_version: run.version,
            min_policy_version: run.version.saturating_sub(st.limits.max_policy_lag),
            run_complete: run.complete,
        }))
    }

    type PushTrajectoriesStream = BoxStream<pb::PushAck>;

    async fn push_trajectories(
        &self,
        req: Request<Streaming<pb::TrajectoryChunk>>,
    ) -> std::result::Result<Response<Self::PushTrajectoriesStream>, Status> {
        let st = self.state.clone();
        let slot = st.open_stream(req.remote_addr().map(|a| a.ip()))?;
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel::<std::result::Result<pb::PushAck, Status>>(16);
        tokio::spawn(async move {
            let _slot = slot;
            let (mut ok, mut bad) = (0u64, 0u64);
            let idle = st.limits.session_idle;
            // A stream lives on accepted chunks: rejected ones do not keep it open, and a run
            // of them closes it and cools its actor down.
            let mut last_accepted = tokio::time::Instant::now();
            let mut rejected_in_a_row = 0u32;
            loop {
                let next = tokio::select! {
                    n = tokio::time::timeout_at(last_accepted + idle, inbound.next()) => match n {
                        Ok(n) => n,
                        Err(_) => {
                            let _ = tx.send(Err(Status::deadline_exceeded(format!(
                                "no accepted chunk for {} s; stream closed", idle.as_secs()
                            )))).await;
                            break;
                        }
                    },
                    _ = st.stop.cancelled() => {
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
                        tracing::debug!(code = ?status.code(), "trajectory stream ended: {}", status.message());
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let chunk_id = chunk.chunk_id;
                let session = chunk.session.clone();
                let actor = chunk.actor_id.clone();
                let bytes = chunk.encoded_len() as u64;
                let verdict = st.gate.admit(chunk, &st.sessions, st.run());
                let mut closed = false;
                let verdict = match verdict {
                    Ok(t) => {
                        let steps = t.env_steps() as u64;
                        let admitted = Admitted {
                            session: session.clone(),
                            chunk_id,
                            traj: t,
                        };
                        if st.chunks.send(admitted).await.is_err() {
                            // The core stopped taking chunks (shutdown or end of run): this
                            // one is not acked as accepted, so the actor knows it was not
                            // trained, and the stream ends.
                            closed = true;
                            let why = if st.run().complete || st.finished.load(Ordering::SeqCst) {
                                Rejection {
                                    reason: RejectReason::RunComplete,
                                    message: "the run is complete".into(),
                                }
                            } else {
                                Rejection {
                                    reason: RejectReason::ShuttingDown,
                                    message: "learner is shutting down".into(),
                                }
                            };
                            Err(why)
                        } else {
                            st.counters.accepted.fetch_add(1, Ordering::Relaxed);
                            ::metrics::counter!(series::CHUNKS_ACCEPTED).increment(1);
                            st.queue_gauge();
                            st.counters
                                .steps_accepted
                                .fetch_add(steps, Ordering::Relaxed);
                            st.counters
                                .bytes_accepted
                                .fetch_add(bytes, Ordering::Relaxed);
                            Ok(())
                        }
                    }
                    Err(r) => Err(r),
                };
                let run = st.run();
                let mut cool = false;
                let ack = match verdict {
                    Ok(()) => {
                        ok += 1;
                        last_accepted = tokio::time::Instant::now();
                        rejected_in_a_row = 0;
                        if let Some(s) = st.sessions().get_mut(&session) {
                            s.last_active = Some(std::time::Instant::now());
                        }
                        pb::PushAck {
                            chunk_id,
                            accepted: true,
                            reason: String::new(),
                            accepted_total: ok,
                            rejected_total: bad,
                            policy_version: run.version,
                            run_complete: run.complete,
                            reject: pb::RejectReason::Unspecified as i32,
                        }
                    }
                    Err(why) => {
                        bad += 1;
                        if why.reason == RejectReason::RunComplete {
                            st.counters.after_complete.fetch_add(1, Ordering::Relaxed);
                        } else {
                            st.counters.rejected.fetch_add(1, Ordering::Relaxed);
                        }
                        // Rejections a peer cannot help (the run's end, a shutdown, a chunk
                        // made just before a version moved past the lag) do not count.
                        if !matches!(
                            why.reason,
                            RejectReason::RunComplete
                                | RejectReason::ShuttingDown
                                | RejectReason::Stale
                        ) {
                            rejected_in_a_row += 1;
                            cool = rejected_in_a_row >= st.limits.max_rejected_in_a_row;
                        }
                        ::metrics::counter!(series::CHUNKS_REJECTED, "reason" => why.reason.label())
                            .increment(1);
                        tracing::debug!(chunk_id, actor = %actor, reason = %why, "chunk rejected");
                        pb::PushAck {
                            chunk_id,
                            accepted: false,
                            reason: why.message,
                            accepted_total: ok,
                            rejected_total: bad,
                            policy_version: run.version,
                            run_complete: run.complete,
                            reject: why.reason.wire() as i32,
                        }
                    }
                };
                if tx.send(Ok(ack)).await.is_err() || closed {
                    break;
                }
                if cool {
                    let cap = 2 * st.limits.max_sessions;
                    let actor = st.sessions().cool_down(&session, st.limits.cooldown, cap);
                    st.counters.cooled_down.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(
                        actor = actor.as_deref().unwrap_or("?"),
                        rejected = rejected_in_a_row,
                        cooldown_s = st.limits.cooldown.as_secs(),
                        "a stream's chunks kept being rejected; closed it and cooled its actor down"
                    );
                    let _ = tx
                        .send(Err(Status::resource_exhausted(format!(
                            "{rejected_in_a_row} chunks in a row were rejected; this actor is refused for {} s",
                            st.limits.cooldown.as_secs()
                        ))))
                        .await;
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
        let st = self.state.clone();
        let slot = st.open_stream(req.remote_addr().map(|a| a.ip()))?;
        let r = req.into_inner();
        let id = st.counters.watch_ids.fetch_add(1, Ordering::Relaxed);
        let Some(end) = st
            .sessions()
            .watch(&r.session, id, st.limits.max_watchers_per_session)
        else {
            return Err(Status::not_found(
                "unknown session: WatchWeights needs the session of a Register (call Register first)",
            ));
        };
        let watcher = WatcherSlot {
            state: st.clone(),
            session: r.session,
            id,
        };
        Ok(Response::new(crate::weights::watch(
            st.weights.clone(),
            r.after_version,
            end,
            st.stop.clone(),
            Box::new((slot, watcher)),
        )))
    }
}
