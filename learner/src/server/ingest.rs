//! The `Learner` service: actor sessions, trajectory ingest and weight broadcast.
//!
//! Handlers stay thin: they authenticate (in the transport layer), convert and validate, then
//! hand chunks to the training core over a bounded channel (backpressure, never an unbounded
//! queue). State that peers can make the learner hold is bounded:
//! - a session per actor id (re-registering replaces the old one), at most `max_sessions` of
//!   them, idle ones expiring after `session_idle`;
//! - duplicates are caught by a per-session high-water mark on chunk ids (ids only grow),
//!   checked and advanced under one lock;
//! - at most `max_streams` trajectory streams at once, each closed after `session_idle`
//!   without a chunk.
//!
//! Validation rejects anything no behaviour policy could have produced (bounds documented in
//! `proto/boxpush/v1/boxpush.proto`), and the core gives a *strike* to a session whose chunks
//! make an update non-finite; `max_strikes` strikes refuse the session.

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use boxpush_proto::pb;
use boxpush_proto::{MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use boxpush_sim::Trajectory;
use prost::Message as _;
use tokio::sync::{mpsc, watch};
use tokio_stream::{Stream, StreamExt};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use super::{WeightsMsg, internal};
use crate::config::TrainConfig;
use crate::model::NetSpec;
use crate::ppo::{ChunkBounds, check_chunk_bounded};
use crate::telemetry;

/// What peers may make the learner hold, and what they may send.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Chunks from a policy more than this many versions old are refused.
    pub max_policy_lag: u64,
    /// Value bounds of accepted chunks.
    pub bounds: ChunkBounds,
    /// A session with no chunk for this long expires; so does a silent stream.
    pub session_idle: Duration,
    /// Live sessions at most (the least recently active one is evicted beyond).
    pub max_sessions: usize,
    /// Concurrent trajectory streams at most.
    pub max_streams: usize,
    /// Strikes (chunks that made an update non-finite) that refuse a session.
    pub max_strikes: u32,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_policy_lag: 4,
            bounds: ChunkBounds::default(),
            session_idle: Duration::from_secs(120),
            max_sessions: 1024,
            max_streams: 256,
            max_strikes: 3,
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
    /// Trajectory streams open now.
    pub streams: AtomicUsize,
}

/// One actor's session.
#[derive(Debug)]
struct Session {
    actor_id: String,
    run_id: String,
    /// Smallest chunk id still acceptable (the high-water mark).
    next_chunk: u64,
    /// Latest policy version the actor reported running.
    version: u64,
    last_seen: Instant,
    strikes: u32,
}

/// Every live session, by token, plus each actor id's current token.
#[derive(Debug, Default)]
struct Sessions {
    by_token: HashMap<String, Session>,
    by_actor: HashMap<String, String>,
}

impl Sessions {
    fn remove(&mut self, token: &str) {
        if let Some(s) = self.by_token.remove(token)
            && self.by_actor.get(&s.actor_id).is_some_and(|t| t == token)
        {
            self.by_actor.remove(&s.actor_id);
        }
    }

    /// Drops sessions idle for longer than `idle`, then the least recently seen ones until
    /// at most `cap - 1` remain (room for one more). Returns how many went.
    fn sweep(&mut self, idle: Duration, cap: usize) -> u64 {
        let now = Instant::now();
        let stale: Vec<String> = self
            .by_token
            .iter()
            .filter(|(_, s)| now.duration_since(s.last_seen) > idle)
            .map(|(t, _)| t.clone())
            .collect();
        let mut gone = stale.len() as u64;
        for t in stale {
            self.remove(&t);
        }
        while self.by_token.len() >= cap.max(1) {
            let Some(oldest) = self
                .by_token
                .iter()
                .min_by_key(|(_, s)| s.last_seen)
                .map(|(t, _)| t.clone())
            else {
                break;
            };
            self.remove(&oldest);
            gone += 1;
        }
        gone
    }
}

/// A chunk that passed validation, with the session that sent it.
pub struct Admitted {
    /// Session token (for strikes).
    pub session: String,
    /// The chunk.
    pub traj: Trajectory,
}

/// Shared state of the `Learner` service.
pub struct LearnerState {
    cfg: TrainConfig,
    spec: NetSpec,
    limits: Limits,
    weights: watch::Receiver<WeightsMsg>,
    sessions: Mutex<Sessions>,
    /// The Normal policy's std per published version, for the versions still within
    /// `max_policy_lag` (oldest first): a chunk's actions are bounded by its own version's std.
    stds: Mutex<std::collections::VecDeque<(u64, Vec<f32>)>>,
    chunks: mpsc::Sender<Admitted>,
    /// Cancelled when the learner stops; long-lived streams end on it, so graceful shutdown
    /// does not wait forever for actors' `WatchWeights` streams.
    stop: CancellationToken,
    /// Counters.
    pub counters: Counters,
}

impl LearnerState {
    /// The service state; chunks that pass validation go to `chunks`.
    pub fn new(
        cfg: TrainConfig,
        spec: NetSpec,
        limits: Limits,
        weights: watch::Receiver<WeightsMsg>,
        chunks: mpsc::Sender<Admitted>,
        stop: CancellationToken,
    ) -> Arc<Self> {
        Arc::new(Self {
            cfg,
            spec,
            limits,
            weights,
            sessions: Mutex::new(Sessions::default()),
            stds: Mutex::new(Default::default()),
            chunks,
            stop,
            counters: Counters::default(),
        })
    }

    fn version(&self) -> u64 {
        self.weights.borrow().version
    }

    fn complete(&self) -> bool {
        self.weights.borrow().complete
    }

    fn stage(&self) -> u32 {
        self.weights.borrow().stage
    }

    /// Records the std of the Normal policy published as `version` (call it for every
    /// published version; versions past `max_policy_lag` are forgotten).
    pub fn note_policy_std(&self, version: u64, std: Vec<f32>) {
        let mut q = self.stds.lock().unwrap_or_else(|p| p.into_inner());
        q.retain(|(v, _)| *v != version);
        q.push_back((version, std));
        while q.len() as u64 > self.limits.max_policy_lag + 1 {
            q.pop_front();
        }
    }

    /// The std of policy `version`: its own if recorded, else the widest recorded (a version
    /// from before a restart), else `None` (a Beta policy, or none recorded yet).
    fn policy_std(&self, version: u64) -> Option<Vec<f32>> {
        let q = self.stds.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((_, s)) = q.iter().find(|(v, _)| *v == version) {
            return Some(s.clone());
        }
        q.iter()
            .map(|(_, s)| s)
            .cloned()
            .reduce(|a, b| a.iter().zip(&b).map(|(x, y)| x.max(*y)).collect())
    }

    fn sessions(&self) -> std::sync::MutexGuard<'_, Sessions> {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Live sessions.
    pub fn live_sessions(&self) -> usize {
        self.sessions().by_token.len()
    }

    /// Expires idle sessions (also done on every Register).
    pub fn sweep(&self) {
        let gone = self
            .sessions()
            .sweep(self.limits.session_idle, self.limits.max_sessions + 1);
        self.counters
            .sessions_expired
            .fetch_add(gone, Ordering::Relaxed);
        metrics::gauge!(telemetry::SESSIONS).set(self.live_sessions() as f64);
    }

    /// Updates the training-queue depth gauge.
    pub fn queue_gauge(&self) {
        let depth = self.chunks.max_capacity() - self.chunks.capacity();
        metrics::gauge!(telemetry::QUEUE_DEPTH).set(depth as f64);
    }

    /// Gives the session a strike for sending chunks that poisoned an update; returns the
    /// actor id and its strikes so far.
    pub fn strike(&self, token: &str) -> Option<(String, u32)> {
        self.counters.strikes.fetch_add(1, Ordering::Relaxed);
        let mut s = self.sessions();
        let sess = s.by_token.get_mut(token)?;
        sess.strikes += 1;
        Some((sess.actor_id.clone(), sess.strikes))
    }

    /// Checks one wire chunk; returns the trajectory or the rejection reason.
    fn admit(
        &self,
        chunk: pb::TrajectoryChunk,
    ) -> std::result::Result<Trajectory, (&'static str, String)> {
        if self.complete() {
            return Err(("run_complete", "the run is complete".into()));
        }
        let chunk_id = chunk.chunk_id;
        let token = chunk.session.clone();
        {
            // Check and advance the high-water mark under one lock: two streams of the same
            // session cannot both get the same id in.
            let mut sessions = self.sessions();
            let Some(s) = sessions.by_token.get_mut(&token) else {
                return Err((
                    "unknown_session",
                    format!(
                        "unknown actor session `{token}`: call Register first (sessions expire after {} s idle)",
                        self.limits.session_idle.as_secs()
                    ),
                ));
            };
            if s.strikes >= self.limits.max_strikes {
                return Err((
                    "struck",
                    format!(
                        "session of {} refused: {} of its chunks made updates non-finite",
                        s.actor_id, s.strikes
                    ),
                ));
            }
            if chunk_id < s.next_chunk {
                return Err((
                    "duplicate",
                    format!(
                        "duplicate or out-of-order chunk {chunk_id} from {} (next expected id ≥ {})",
                        s.actor_id, s.next_chunk
                    ),
                ));
            }
            s.next_chunk = chunk_id + 1;
            s.last_seen = Instant::now();
        }
        let t = Trajectory::try_from(chunk).map_err(|e| ("malformed", e))?;
        let stage = self.stage();
        if t.stage != stage {
            return Err((
                "stage",
                format!(
                    "chunk of curriculum stage {} but the run is at stage {stage}: register again for the stage's config",
                    t.stage
                ),
            ));
        }
        let current = self.version();
        if t.policy_version > current {
            return Err((
                "future_version",
                format!(
                    "policy version {} is newer than the learner's {current}",
                    t.policy_version
                ),
            ));
        }
        if current - t.policy_version > self.limits.max_policy_lag {
            return Err((
                "stale",
                format!(
                    "stale: policy version {} is {} behind the learner's {current} (max_policy_lag = {})",
                    t.policy_version,
                    current - t.policy_version,
                    self.limits.max_policy_lag
                ),
            ));
        }
        let std = self.policy_std(t.policy_version);
        check_chunk_bounded(
            &self.spec,
            &self.cfg,
            &self.limits.bounds,
            std.as_deref(),
            &t,
        )
        .map_err(|e| ("bounds", e))?;
        if let Some(s) = self.sessions().by_token.get_mut(&token) {
            s.version = s.version.max(t.policy_version);
        }
        Ok(t)
    }

    /// Policy versions actors last reported: (actor id, run id, version).
    pub fn actor_versions(&self) -> Vec<(String, String, u64)> {
        self.sessions()
            .by_token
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

impl LearnerSvc {
    /// The service over `state`.
    pub fn new(state: Arc<LearnerState>) -> Self {
        Self { state }
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = std::result::Result<T, Status>> + Send>>;

/// Decrements the open-stream count when a stream task ends, however it ends.
struct StreamSlot(Arc<LearnerState>);

impl Drop for StreamSlot {
    fn drop(&mut self) {
        self.0.counters.streams.fetch_sub(1, Ordering::Relaxed);
    }
}

#[tonic::async_trait]
impl pb::learner_server::Learner for LearnerSvc {
    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> std::result::Result<Response<pb::RegisterResponse>, Status> {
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
        let st = &self.state;
        let token = uuid::Uuid::new_v4().to_string();
        let version = st.version();
        let replaced = {
            let mut s = st.sessions();
            let old = s.by_actor.get(&r.actor_id).cloned();
            if let Some(old) = &old {
                s.remove(old);
            }
            let gone = s.sweep(st.limits.session_idle, st.limits.max_sessions);
            st.counters
                .sessions_expired
                .fetch_add(gone, Ordering::Relaxed);
            s.by_actor.insert(r.actor_id.clone(), token.clone());
            s.by_token.insert(
                token.clone(),
                Session {
                    actor_id: r.actor_id.clone(),
                    run_id: r.run_id.clone(),
                    next_chunk: 0,
                    version,
                    last_seen: Instant::now(),
                    strikes: 0,
                },
            );
            metrics::gauge!(telemetry::SESSIONS).set(s.by_token.len() as f64);
            old.is_some()
        };
        tracing::info!(actor = %r.actor_id, replaced, version, "actor registered");
        Ok(Response::new(pb::RegisterResponse {
            protocol_version: PROTOCOL_VERSION,
            session: token,
            config_json: serde_json::to_string(&st.cfg).map_err(internal)?,
            actor_config_json: serde_json::to_string(
                &st.cfg.rollout_at(st.stage() as usize).map_err(internal)?,
            )
            .map_err(internal)?,
            policy_version: version,
            min_policy_version: version.saturating_sub(st.limits.max_policy_lag),
            run_complete: st.complete(),
        }))
    }

    type PushTrajectoriesStream = BoxStream<pb::PushAck>;

    async fn push_trajectories(
        &self,
        req: Request<Streaming<pb::TrajectoryChunk>>,
    ) -> std::result::Result<Response<Self::PushTrajectoriesStream>, Status> {
        let st = self.state.clone();
        let open = st.counters.streams.fetch_add(1, Ordering::Relaxed);
        let slot = StreamSlot(st.clone());
        if open >= st.limits.max_streams {
            return Err(Status::resource_exhausted(format!(
                "{open} trajectory streams are open; the limit is {}",
                st.limits.max_streams
            )));
        }
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel::<std::result::Result<pb::PushAck, Status>>(16);
        tokio::spawn(async move {
            let _slot = slot;
            let (mut ok, mut bad) = (0u64, 0u64);
            let idle = st.limits.session_idle;
            loop {
                let next = tokio::select! {
                    n = tokio::time::timeout(idle, inbound.next()) => match n {
                        Ok(n) => n,
                        Err(_) => {
                            let _ = tx.send(Err(Status::deadline_exceeded(format!(
                                "no chunk for {} s; stream closed", idle.as_secs()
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
                let ack = match st.admit(chunk) {
                    Ok(t) => {
                        let steps = t.env_steps() as u64;
                        let admitted = Admitted { session, traj: t };
                        if st.chunks.send(admitted).await.is_err() {
                            metrics::counter!(telemetry::CHUNKS_REJECTED, "reason" => "queue_closed").increment(1);
                            // The core stopped taking chunks (shutdown or end of run): this one
                            // is not acked, so the actor knows it was not trained.
                            let status = if st.complete() {
                                Status::failed_precondition("the run is complete")
                            } else {
                                Status::unavailable("learner is shutting down")
                            };
                            let _ = tx.send(Err(status)).await;
                            break;
                        }
                        ok += 1;
                        st.counters.accepted.fetch_add(1, Ordering::Relaxed);
                        metrics::counter!(telemetry::CHUNKS_ACCEPTED).increment(1);
                        st.queue_gauge();
                        st.counters
                            .steps_accepted
                            .fetch_add(steps, Ordering::Relaxed);
                        st.counters
                            .bytes_accepted
                            .fetch_add(bytes, Ordering::Relaxed);
                        pb::PushAck {
                            chunk_id,
                            accepted: true,
                            reason: String::new(),
                            accepted_total: ok,
                            rejected_total: bad,
                            policy_version: st.version(),
                            run_complete: st.complete(),
                        }
                    }
                    Err((kind, reason)) => {
                        bad += 1;
                        if kind == "run_complete" {
                            st.counters.after_complete.fetch_add(1, Ordering::Relaxed);
                        } else {
                            st.counters.rejected.fetch_add(1, Ordering::Relaxed);
                        }
                        metrics::counter!(telemetry::CHUNKS_REJECTED, "reason" => kind)
                            .increment(1);
                        tracing::debug!(chunk_id, actor = %actor, %reason, "chunk rejected");
                        pb::PushAck {
                            chunk_id,
                            accepted: false,
                            reason,
                            accepted_total: ok,
                            rejected_total: bad,
                            policy_version: st.version(),
                            run_complete: st.complete(),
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
        let stop = self.state.stop.clone();
        let (tx, out) = mpsc::channel(4);
        tokio::spawn(async move {
            loop {
                let w = rx.borrow_and_update().clone();
                if w.version > after || after == 0 || w.complete {
                    let msg = pb::Weights {
                        version: w.version,
                        safetensors: w.bytes.clone(),
                        run_complete: w.complete,
                        stage: w.stage,
                    };
                    if tx.send(Ok(msg)).await.is_err() || w.complete {
                        return;
                    }
                }
                tokio::select! {
                    r = rx.changed() => if r.is_err() { return },
                    _ = stop.cancelled() => {
                        let _ = tx.send(Err(Status::unavailable("learner is shutting down"))).await;
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(out),
        )))
    }
}

/// Largest message a stream accepts (re-exported for the transport layer's limits).
pub const MAX_CHUNK_BYTES: usize = MAX_MESSAGE_BYTES;
