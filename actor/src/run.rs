//! The actor loop: sessions with the learner, each one register → watch weights → collect and
//! stream chunks, until the run completes, a signal stops the actor, or an error retrying
//! cannot fix. Transient failures (and a learner that forgot the session) start a new
//! session after a capped, jittered backoff.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;

use boxpush_policy::RolloutConfig;
use boxpush_policy::rollout::{TrajectorySink, WeightSource, Worker};
use boxpush_proto::convert::chunk_from_owned;
use boxpush_proto::{PROTOCOL_VERSION, pb};
use boxpush_sim::Trajectory;

use crate::ActorError;
use crate::client::{Backoff, Connect};
use crate::metrics::{self as series, InFlight};

/// The shortest time an actor in lockstep waits for the update its chunk feeds before it
/// gives up on the count (see [`Patience`]).
const LOCKSTEP_WAIT: Duration = Duration::from_secs(2);

/// The lockstep wait before the learner has answered one (see [`Patience`]).
const LOCKSTEP_FIRST_WAIT: Duration = Duration::from_secs(10);

/// Which envs an actor runs (its worker's seed offset): the run's seed plus this, derived
/// from the actor id, so the actors of a local cluster (`actor-0`, `actor-1`, …) run the same
/// envs every time and the run replays its seed. (A random id per process here made every
/// cluster run different.) A standalone actor's default id carries a random nonce, so two of
/// those differ too.
fn env_index(actor_id: &str) -> u64 {
    boxpush_policy::nets::name_hash(actor_id) % 1_000_000
}

/// How long a lockstep actor waits for the weights its count says come next.
///
/// A timeout means the count may be wrong (a learner that needs more chunks per update than
/// the count assumes, a dead peer), so the actor starts its next chunk and re-bases the count
/// on the weights at hand. But a learner that is merely slow (a busy machine) also times out,
/// and re-basing then puts the actor one version off for good. So the wait adapts to how
/// long updates actually take here: at least [`LOCKSTEP_WAIT`], and at least four times the
/// slowest recent wait that the learner did answer (that memory decays by a tenth per chunk).
///
/// Until the learner has answered once, the wait is [`LOCKSTEP_FIRST_WAIT`]: the first
/// update needs every actor's first chunk, and actor processes start at their own pace.
#[derive(Debug, Default)]
struct Patience {
    slowest: Duration,
    answered: bool,
}

impl Patience {
    /// The wait to allow for the next chunk.
    fn limit(&self) -> Duration {
        if !self.answered {
            return LOCKSTEP_FIRST_WAIT;
        }
        LOCKSTEP_WAIT.max(self.slowest * 4)
    }

    /// Records a wait that ended with the awaited weights after `waited`.
    fn answered(&mut self, waited: Duration) {
        self.answered = true;
        self.slowest = waited.max(self.slowest.mul_f64(0.9));
    }
}

/// Settings of one actor process.
#[derive(Clone, Debug)]
pub struct ActorOptions {
    /// Where the learner is.
    pub connect: Connect,
    /// Name in logs.
    pub actor_id: String,
    /// Override the learner's `num_envs`.
    pub envs: Option<usize>,
    /// Override the learner's `threads`.
    pub threads: Option<usize>,
    /// Chunks in flight before collection waits (bounded buffering).
    pub max_in_flight: usize,
}

/// Latest weights from `WatchWeights`, taken by the worker between chunks.
#[derive(Clone, Default)]
struct WeightSlot(Arc<Mutex<Option<Versioned>>>);

/// A weights version and its safetensors bytes.
type Versioned = (u64, Vec<u8>);

impl WeightSource for WeightSlot {
    fn latest(&mut self) -> boxpush_policy::Result<Option<(u64, Vec<u8>)>> {
        Ok(self.0.lock().unwrap_or_else(|p| p.into_inner()).take())
    }
}

/// Collected chunks land here before going on the wire.
#[derive(Default)]
struct Outbox(Option<Trajectory>);

impl TrajectorySink for Outbox {
    fn submit(&mut self, traj: Trajectory) -> boxpush_policy::Result<()> {
        self.0 = Some(traj);
        Ok(())
    }
}

/// A session's name in logs and the learner's ledger: a hash of its token, which is a
/// credential and is never written down.
pub fn session_tag(token: &str) -> String {
    format!("{:016x}", boxpush_policy::nets::name_hash(token))
}

/// How an actor (or one of its sessions) ended without error.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ended {
    /// Stop was requested and partial data flushed.
    Stopped,
    /// The learner said the run reached its budget.
    Complete,
}

/// Runs the actor until `shutdown` is cancelled (SIGTERM/Ctrl-C in the CLI), the run
/// completes, or an error that retrying cannot fix; reconnects on transient failures.
pub async fn run_actor(
    opts: ActorOptions,
    shutdown: CancellationToken,
) -> Result<Ended, ActorError> {
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        tokio::spawn(async move {
            shutdown.cancelled().await;
            tracing::info!("stop requested: flushing and exiting");
            stop.store(true, Ordering::Relaxed);
        });
    }
    let run_id = uuid::Uuid::new_v4().to_string();
    let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
    let mut worker: Option<(String, Worker)> = None;
    let chunk_ids = AtomicU64::new(0);
    let mut failures = 0u32;
    while !stop.load(Ordering::Relaxed) {
        match session(&opts, &run_id, &mut worker, &stop, &chunk_ids, &mut backoff).await {
            Ok(Ended::Stopped) => break,
            Ok(Ended::Complete) => {
                tracing::info!("the run is complete; actor exiting");
                return Ok(Ended::Complete);
            }
            Err(e) if !e.is_transient() => return Err(e),
            Err(e @ (ActorError::UnknownSession | ActorError::StageChanged { .. })) => {
                // Not a failure: the learner asks for a new session; register at once.
                tracing::info!("{e}");
            }
            Err(e) => {
                let d = backoff.next_delay();
                failures += 1;
                metrics::counter!(series::RECONNECTS).increment(1);
                // The first failure and then every tenth are worth a line; the rest is noise.
                if failures == 1 || failures.is_multiple_of(10) {
                    tracing::warn!(error = %e, failures, retry_in_ms = d.as_millis() as u64, "learner unreachable; retrying");
                } else {
                    tracing::debug!(error = %e, retry_in_ms = d.as_millis() as u64, "learner unreachable; retrying");
                }
                tokio::select! {
                    _ = tokio::time::sleep(d) => {},
                    _ = wait_flag(&stop) => {},
                }
            }
        }
    }
    tracing::info!("actor stopped");
    Ok(Ended::Stopped)
}

async fn wait_flag(f: &AtomicBool) {
    while !f.load(Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn session(
    opts: &ActorOptions,
    run_id: &str,
    worker: &mut Option<(String, Worker)>,
    stop: &Arc<AtomicBool>,
    chunk_ids: &AtomicU64,
    backoff: &mut Backoff,
) -> Result<Ended, ActorError> {
    let mut client = opts.connect.learner().await?;
    let reg = client
        .register(pb::RegisterRequest {
            protocol_version: PROTOCOL_VERSION,
            actor_id: opts.actor_id.clone(),
            run_id: run_id.to_string(),
            capabilities: vec![
                format!("envs={}", opts.envs.unwrap_or(0)),
                format!("threads={}", opts.threads.unwrap_or(0)),
            ],
        })
        .await?
        .into_inner();
    backoff.reset();
    if reg.run_complete {
        return Ok(Ended::Complete);
    }
    tracing::info!(version = reg.policy_version, "registered with learner");
    // (Re)build the envs only when the run's config changed (e.g. a different learner).
    if worker
        .as_ref()
        .is_none_or(|(c, _)| *c != reg.actor_config_json)
    {
        let mut cfg: RolloutConfig =
            serde_json::from_str(&reg.actor_config_json).map_err(|e| ActorError::BadConfig {
                reason: e.to_string(),
            })?;
        if let Some(e) = opts.envs {
            cfg.num_envs = e.div_ceil(cfg.group_size) * cfg.group_size;
        }
        if let Some(t) = opts.threads {
            cfg.threads = t;
        }
        let (scenario, _) = cfg.scenario()?;
        let index = env_index(&opts.actor_id);
        let mut w = Worker::new(&cfg, scenario, index, &opts.actor_id)?;
        w.set_stop_flag(stop.clone());
        *worker = Some((reg.actor_config_json.clone(), w));
    }
    let Some((_, w)) = worker.as_mut() else {
        return Err(ActorError::Disconnected {
            what: "no rollout worker for this session",
        });
    };

    // Weights: a background stream keeps the newest version in a slot.
    let slot = WeightSlot::default();
    let mut weights = client
        .watch_weights(pb::WatchWeightsRequest {
            session: reg.session.clone(),
            after_version: 0,
        })
        .await?
        .into_inner();
    let first = weights.next().await.ok_or(ActorError::Disconnected {
        what: "weights stream closed",
    })??;
    if first.run_complete {
        return Ok(Ended::Complete);
    }
    *slot.0.lock().unwrap_or_else(|p| p.into_inner()) =
        Some((first.version, first.safetensors.to_vec()));
    let (ver_tx, mut ver_rx) = tokio::sync::watch::channel(first.version);
    let watch_slot = slot.clone();
    let complete = Arc::new(AtomicBool::new(false));
    let watch_complete = complete.clone();
    let my_stage = w.stage;
    let watcher = tokio::spawn(async move {
        while let Some(msg) = weights.next().await {
            match msg {
                Ok(wm) => {
                    if wm.run_complete {
                        watch_complete.store(true, Ordering::Relaxed);
                        return Ok(());
                    }
                    if wm.stage != my_stage {
                        // A new curriculum stage: register again for its scenario config.
                        return Err(ActorError::StageChanged { stage: wm.stage });
                    }
                    let v = wm.version;
                    *watch_slot.0.lock().unwrap_or_else(|p| p.into_inner()) =
                        Some((v, wm.safetensors.to_vec()));
                    ver_tx.send_replace(v);
                }
                Err(e) => return Err::<(), ActorError>(ActorError::from(e)),
            }
        }
        Err(ActorError::Disconnected {
            what: "weights stream ended",
        })
    });

    // Trajectories: a bounded channel feeds the client stream; acks are read concurrently.
    let (tx, rx) = mpsc::channel::<pb::TrajectoryChunk>(opts.max_in_flight.max(1));
    let mut acks = client
        .push_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    // Backpressure that bounds staleness: a chunk is sent only once the previous one is acked
    // (the learner acks when the chunk is in its training queue), so a busy learner slows the
    // actor down instead of letting old data pile up in transport buffers.
    let (acked_tx, mut acked_rx) = tokio::sync::watch::channel(0u64);
    let ack_complete = complete.clone();
    let in_flight = Arc::new(InFlight::default());
    let ack_times = in_flight.clone();
    // The session as the learner's ledger names it (a hash: the token itself is a credential).
    let session_tag = session_tag(&reg.session);
    let ack_actor = opts.actor_id.clone();
    let mut acker = tokio::spawn(async move {
        let mut accepted = 0u64;
        while let Some(ack) = acks.next().await {
            let ack = ack.map_err(ActorError::from)?;
            acked_tx.send_replace(ack.chunk_id + 1);
            let steps = ack_times.acked(ack.chunk_id);
            if ack.accepted {
                // One line per acknowledged chunk: what a chaos soak checks the learner's
                // ledger of trained chunks against.
                tracing::debug!(
                    actor = %ack_actor,
                    session = %session_tag,
                    chunk = ack.chunk_id,
                    steps = steps.unwrap_or(0),
                    "chunk acked"
                );
            }
            let reject = pb::RejectReason::try_from(ack.reject).unwrap_or_default();
            // The typed reason, never the text: the end of the run, and a session the
            // learner no longer knows (it expired or the learner restarted).
            if ack.run_complete || reject == pb::RejectReason::RunComplete {
                ack_complete.store(true, Ordering::Relaxed);
                if !ack.accepted {
                    return Ok(accepted);
                }
            }
            if ack.accepted {
                accepted += 1;
                continue;
            }
            metrics::counter!(series::CHUNKS_REJECTED).increment(1);
            tracing::warn!(chunk = ack.chunk_id, reason = %ack.reason, kind = reject.as_str_name(), "learner rejected a chunk");
            if reject == pb::RejectReason::UnknownSession {
                return Err(ActorError::UnknownSession);
            }
        }
        Ok::<u64, ActorError>(accepted)
    });

    let mut slot_src = slot.clone();
    // Lockstep: the weights version the next chunk must wait for, counted from the first.
    let mut next_needed: Option<u64> = None;
    let mut patience = Patience::default();
    let first_id = chunk_ids.load(Ordering::Relaxed);
    let result = loop {
        if complete.load(Ordering::Relaxed) {
            break Ok(Ended::Complete);
        }
        if watcher.is_finished() || acker.is_finished() {
            if complete.load(Ordering::Relaxed) {
                break Ok(Ended::Complete);
            }
            // The acks' end says why (a forgotten session re-registers at once).
            if acker.is_finished()
                && let Ok(Err(e)) = (&mut acker).await
            {
                break Err(e);
            }
            break Err(ActorError::Disconnected {
                what: "learner stream closed",
            });
        }
        let before = w.version;
        let mut out = Outbox::default();
        let started = std::time::Instant::now();
        let collected = tokio::task::block_in_place(|| {
            w.sync(&mut slot_src)?;
            w.collect_into(&mut out)
        });
        tracing::debug!(
            version = w.version,
            ms = started.elapsed().as_secs_f64() * 1e3,
            "rollout collected"
        );
        if let Err(e) = collected {
            break Err(ActorError::Local(e));
        }
        if w.version != before {
            tracing::debug!(version = w.version, "applied new weights");
            metrics::gauge!(series::POLICY_VERSION).set(w.version as f64);
        }
        let Some(t) = out.0 else { continue };
        if t.steps > 0 {
            let id = chunk_ids.fetch_add(1, Ordering::Relaxed);
            if id > first_id {
                let waited =
                    tokio::time::timeout(Duration::from_secs(30), acked_rx.wait_for(|a| *a >= id))
                        .await;
                if !matches!(waited, Ok(Ok(_))) {
                    if complete.load(Ordering::Relaxed) {
                        break Ok(Ended::Complete);
                    }
                    break Err(ActorError::Disconnected {
                        what: "no ack from the learner",
                    });
                }
            }
            let (env_steps, used) = (t.env_steps(), t.policy_version);
            in_flight.sent(id, env_steps as u64);
            if tx
                .send(chunk_from_owned(t, &reg.session, id))
                .await
                .is_err()
            {
                break Err(ActorError::Disconnected {
                    what: "trajectory stream closed",
                });
            }
            metrics::counter!(series::CHUNKS_SENT).increment(1);
            metrics::counter!(series::ENV_STEPS).increment(env_steps as u64);
            if w.lockstep() {
                // In a local cluster each update trains one chunk from every actor, so chunk j
                // after the first is trained by update j: for a lag of at most L, chunk j + 1
                // may start once the weights count j + 1 − L updates past the first chunk's.
                // Never less than the weights trained on this chunk when L = 0. A timeout (a
                // dead peer, a learner that needs more chunks) lets the next chunk start and
                // re-bases the count on the weights at hand; how long that takes adapts to the
                // learner's pace ([`Patience`]), so a slow learner is not mistaken for one.
                let lag = w.lockstep_lag();
                let needed = match next_needed {
                    Some(n) => n + 1,
                    None => (used + 1).saturating_sub(lag),
                };
                let needed = if lag == 0 {
                    needed.max(used + 1)
                } else {
                    needed
                };
                let waiting = std::time::Instant::now();
                let waited =
                    tokio::time::timeout(patience.limit(), ver_rx.wait_for(|v| *v >= needed))
                        .await
                        .map(|r| r.map(drop));
                let in_step = matches!(waited, Ok(Ok(())));
                if in_step {
                    patience.answered(waiting.elapsed());
                } else if waited.is_err() {
                    tracing::debug!(
                        needed,
                        at_hand = *ver_rx.borrow(),
                        "lockstep wait timed out; re-basing the count"
                    );
                }
                next_needed = Some(if in_step { needed } else { *ver_rx.borrow() });
            }
        }
        if stop.load(Ordering::Relaxed) {
            break Ok(Ended::Stopped);
        }
    };
    drop(tx);
    watcher.abort();
    if matches!(result, Ok(Ended::Stopped)) {
        // Closing the stream lets the learner ack what is in flight; wait briefly for it.
        if let Ok(Ok(Ok(n))) = tokio::time::timeout(Duration::from_secs(5), acker).await {
            tracing::info!(accepted = n, "flushed");
        }
    } else {
        acker.abort();
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A local cluster's actor ids give every actor its own envs.
    #[test]
    fn local_actor_ids_seed_distinct_envs() {
        let idx: std::collections::HashSet<u64> =
            (0..256).map(|i| env_index(&format!("actor-{i}"))).collect();
        assert_eq!(idx.len(), 256);
    }

    /// The first wait is long (actors start at their own pace); after it the wait is never under
    /// the floor, grows with a slow learner, and forgets it slowly.
    #[test]
    fn patience_follows_the_slowest_answered_wait_and_decays() {
        let mut p = Patience::default();
        assert_eq!(p.limit(), LOCKSTEP_FIRST_WAIT);
        p.answered(Duration::from_millis(40));
        assert_eq!(p.limit(), LOCKSTEP_WAIT);
        // A busy machine: updates answered after 1.5 s allow 6 s before re-basing.
        p.answered(Duration::from_millis(1500));
        assert_eq!(p.limit(), Duration::from_millis(6000));
        // Fast answers again: the memory decays by a tenth per chunk, back to the floor.
        for _ in 0..3 {
            p.answered(Duration::from_millis(40));
        }
        assert_eq!(
            p.limit(),
            Duration::from_secs_f64(1.5 * 0.9f64.powi(3) * 4.0)
        );
        for _ in 0..20 {
            p.answered(Duration::from_millis(40));
        }
        assert_eq!(p.limit(), LOCKSTEP_WAIT);
    }
}
