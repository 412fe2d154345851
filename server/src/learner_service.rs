//! The `Learner` service: `Register`, `PushTrajectories` and `WatchWeights`.
//!
//! Handlers stay thin: they authenticate (in the transport layer), pass each chunk through
//! admission ([`crate::admission`]: every rule, once), then hand it to the training core over
//! a bounded channel (backpressure, never an unbounded queue). Sessions live in
//! [`crate::sessions`], weights streams in [`crate::weights`]. At most `max_streams`
//! trajectory streams are open at once, each closed after `session_idle` without a chunk.
//! The core gives a *strike* to a session whose chunks make an update non-finite;
//! `max_strikes` strikes refuse the session.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use boxpush_learner::config::TrainConfig;
use boxpush_policy::model::NetSpec;
use boxpush_proto::PROTOCOL_VERSION;
use boxpush_proto::pb;
use boxpush_sim::Trajectory;
use prost::Message as _;
use tokio::sync::{mpsc, watch};
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::admission::{ChunkBounds, ChunkRules, Gate, RejectReason, Rejection, RunState};
use crate::internal;
use crate::metrics as series;
use crate::sessions::Sessions;
use crate::weights::{BoxStream, WeightsMsg};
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
    limits: Limits,
    weights: watch::Receiver<WeightsMsg>,
    sessions: Mutex<Sessions>,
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
        Arc::new(Self {
            cfg,
            limits,
            weights,
            sessions: Mutex::new(Sessions::default()),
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

    /// Records the std of the Normal policy published as `version` (see [`Gate`]).
    pub fn note_policy_std(&self, version: u64, std: Vec<f32>) {
        self.gate.note_policy_std(version, std);
    }

    fn sessions(&self) -> std::sync::MutexGuard<'_, Sessions> {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Live sessions.
    pub fn live_sessions(&self) -> usize {
        self.sessions().len()
    }

    /// Expires idle sessions (also done on every Register).
    pub fn sweep(&self) {
        let gone = self
            .sessions()
            .sweep(self.limits.session_idle, self.limits.max_sessions + 1);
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
        self.sessions().strike(token)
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
        let run = st.run();
        let replaced = {
            let mut s = st.sessions();
            let (replaced, gone) = s.register(
                &r.actor_id,
                token.clone(),
                st.limits.session_idle,
                st.limits.max_sessions,
            );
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
            config_json: serde_json::to_string(&st.cfg).map_err(internal)?,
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
                let verdict = st.gate.admit(chunk, &st.sessions, st.run());
                let mut closed = false;
                let verdict = match verdict {
                    Ok(t) => {
                        let steps = t.env_steps() as u64;
                        let admitted = Admitted {
                            session,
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
                let ack = match verdict {
                    Ok(()) => {
                        ok += 1;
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
        Ok(Response::new(crate::weights::watch(
            self.state.weights.clone(),
            after,
            self.state.stop.clone(),
        )))
    }
}
