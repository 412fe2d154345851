//! The learner process from start to end: the training core, publishing weights, the end of
//! the run, and shutdown.
//!
//! - **Start**: `--resume` restores the run's checkpoint; weight versions continue from the
//!   run folder's high-water mark (`version_hwm`), so a version number never names two sets of
//!   weights, even after a crash between checkpoints.
//! - **Updates**: the core takes chunks from the ingest queue until it has a batch, updates,
//!   and publishes the new weights. If an update still goes non-finite, the chunks that cause
//!   it on their own are found (one probe each), their sessions get a strike, and the update is
//!   redone without them; nothing a peer sends stops the learner.
//! - **End of budget**: the final checkpoint is written, every actor is told the run is
//!   complete (last `Weights`, acks, `Register`), and the process exits after a short grace
//!   period, or keeps serving `Policy` and health with `serve_after_done`.
//! - **Shutdown** (SIGTERM/Ctrl-C): ingest stops taking chunks, the queue and the partial batch
//!   are drained into one final update, then the learner checkpoints. An acked chunk is never
//!   lost: steps accepted equal steps trained.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use boxpush_sim::Trajectory;
use serde::Serialize;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;

use boxpush_learner::config::TrainConfig;
use boxpush_learner::ppo::Learner;
use boxpush_learner::records::LedgerEntry;
use boxpush_learner::train::{RunOptions, TrainSummary, Trainer};
use prost::bytes::Bytes;

use crate::error::{Result, ServerError};
use crate::learner_service::{Admitted, LearnerState, LearnerSvc, Limits};
use crate::policy_service::{ActLimits, PolicyState, PolicySvc};
use crate::transport::{ServeOptions, serve};
use crate::weights::{Published, WeightsMsg, publish_final, read_hwm, write_hwm};

/// Learner-process settings that are not hyperparameters.
#[derive(Clone, Debug)]
pub struct LearnerOptions {
    /// What peers may send and make the learner hold.
    pub limits: Limits,
    /// What `Act` callers may ask of the policy service.
    pub act: ActLimits,
    /// Keep serving `Policy` and health after the budget is spent (until a signal).
    pub serve_after_done: bool,
    /// How long actors get to hear that the run is complete before the learner exits.
    pub done_grace: Duration,
    /// Seconds between INFO summary lines.
    pub summary_every: Duration,
}

impl Default for LearnerOptions {
    fn default() -> Self {
        Self {
            limits: Limits::default(),
            act: ActLimits::default(),
            serve_after_done: false,
            done_grace: Duration::from_secs(2),
            summary_every: Duration::from_secs(10),
        }
    }
}

/// What the learner process prints when it ends.
#[derive(Clone, Debug, Serialize)]
pub struct LearnerSummary {
    /// The training summary.
    #[serde(flatten)]
    pub train: TrainSummary,
    /// Env steps of chunks the learner acknowledged.
    pub steps_accepted: u64,
    /// Env steps of acknowledged chunks left out of training because they made an update
    /// non-finite (their sessions got strikes).
    pub steps_discarded: u64,
    /// Chunks rejected at the door.
    pub chunks_rejected: u64,
    /// Chunks that arrived after the run completed (not acked as trained, not a fault).
    pub chunks_after_complete: u64,
    /// Whether the run reached its budget (false: stopped by a signal).
    pub complete: bool,
}

/// Runs the learner process until the step budget is spent or `shutdown` is cancelled;
/// checkpoints on the way out.
pub async fn run_learner(
    cfg: TrainConfig,
    run: RunOptions,
    net: ServeOptions,
    opts: LearnerOptions,
    shutdown: CancellationToken,
) -> Result<LearnerSummary> {
    let mut trainer = tokio::task::block_in_place(|| Trainer::new(&cfg, &run))?;
    trainer.observe(crate::metrics::record_update);
    // A resumed learner continues the version sequence past anything it ever published.
    if let Some(dir) = &run.run_dir {
        let hwm = read_hwm(dir);
        if hwm >= trainer.learner.version {
            trainer.learner.version = hwm + 1;
        }
    }
    trainer.learner.stop_on_bad_updates = false;
    let cfg = trainer.learner.cfg.clone();
    let env = boxpush_sim::scenarios::build(&cfg.scenario, cfg.env.clone())
        .map_err(boxpush_policy::PolicyError::from)?
        .spec()
        .clone();
    let first = Arc::new(Published {
        version: trainer.learner.version,
        bytes: Bytes::from(trainer.learner.actor_weights()?),
        complete: trainer.done(),
        stage: trainer.learner.stage as u32,
    });
    if let Some(dir) = &run.run_dir {
        boxpush_learner::private::create_dir(dir).map_err(|source| ServerError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        write_hwm(dir, first.version);
    }
    tracing::debug!(version = first.version, "weights published");
    let (wtx, wrx) = watch::channel(first);
    // Room for two chunks: enough to keep actors busy during an update, small enough that
    // data never gets much staler than one version.
    let (ctx, crx) = mpsc::channel::<Admitted>(2);
    let stop = CancellationToken::new();
    let state = LearnerState::new(
        cfg.clone(),
        trainer.learner.spec.clone(),
        opts.limits.clone(),
        wrx.clone(),
        ctx,
        stop.clone(),
    );
    state.note_policy(trainer.learner.version, &trainer.learner)?;
    // GetPolicyInfo names the run, never a server path.
    let run_name = run
        .run_dir
        .as_ref()
        .and_then(|p| p.file_name())
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let policy = PolicySvc::new(PolicyState::new(
        &cfg,
        env,
        wrx.clone(),
        run_name,
        opts.act.clone(),
    )?);
    // The core stops taking chunks on a signal (and drains), or by itself at the end.
    let drain = CancellationToken::new();
    {
        let drain = drain.clone();
        let shutdown = shutdown.clone();
        tokio::spawn(async move {
            shutdown.cancelled().await;
            tracing::info!("stop requested: draining the queue, training it, checkpointing");
            drain.cancel();
        });
    }
    let core_state = state.clone();
    let core_drain = drain.clone();
    let run_dir = run.run_dir.clone();
    let core = tokio::task::spawn_blocking(move || {
        let handle = tokio::runtime::Handle::current();
        core_loop(
            trainer,
            crx,
            wtx,
            &core_state,
            &core_drain,
            run_dir,
            &handle,
        )
    });
    {
        let state = state.clone();
        let stop = stop.clone();
        let every = opts.summary_every;
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            tick.tick().await;
            loop {
                tokio::select! {
                    _ = tick.tick() => state.sweep(),
                    _ = stop.cancelled() => return,
                }
            }
        });
    }
    let svc = LearnerSvc::new(state.clone());
    let server_stop = stop.clone();
    let server = tokio::spawn(async move { serve(&net, Some(svc), policy, server_stop).await });
    let outcome = core.await.map_err(|e| ServerError::Task {
        task: "training core",
        reason: e.to_string(),
    })?;
    let (train, complete, discarded) = outcome?;
    if complete && opts.serve_after_done {
        tracing::info!(
            "run complete; serving Policy and health until stopped (--serve-after-done)"
        );
        shutdown.cancelled().await;
    } else if complete {
        // Let actors hear it on their streams before the server goes away.
        tokio::select! {
            _ = tokio::time::sleep(opts.done_grace) => {},
            _ = shutdown.cancelled() => {},
        }
    }
    stop.cancel();
    // Graceful shutdown, bounded: clients that keep connections open cannot hold the exit.
    match tokio::time::timeout(Duration::from_secs(3), server).await {
        Ok(Ok(r)) => r?,
        Ok(Err(e)) => {
            return Err(ServerError::Task {
                task: "server",
                reason: e.to_string(),
            });
        }
        Err(_) => tracing::warn!("server did not shut down within 3 s; exiting anyway"),
    }
    Ok(LearnerSummary {
        train,
        steps_accepted: state.counters.steps_accepted.load(Ordering::Relaxed),
        steps_discarded: discarded,
        chunks_rejected: state.counters.rejected.load(Ordering::Relaxed),
        chunks_after_complete: state.counters.after_complete.load(Ordering::Relaxed),
        complete,
    })
}

/// Trains until the budget is spent (→ complete) or `drain` is cancelled (→ drained).
/// Returns the summary, whether the run completed, and the env steps discarded.
fn core_loop(
    mut trainer: Trainer,
    mut rx: mpsc::Receiver<Admitted>,
    weights: watch::Sender<WeightsMsg>,
    state: &LearnerState,
    drain: &CancellationToken,
    run_dir: Option<PathBuf>,
    handle: &tokio::runtime::Handle,
) -> Result<(TrainSummary, bool, u64)> {
    let target = trainer.learner.cfg.batch_env_steps();
    let mut fill = BatchFill::new(target, trainer.learner.cfg.cluster.lockstep);
    let mut discarded = 0u64;
    let mut wait_started = Instant::now();
    let mut last_info = Instant::now();
    let publish = |learner: &Learner| -> boxpush_learner::Result<()> {
        let version = learner.version;
        let bytes = Bytes::from(learner.actor_weights()?);
        if let Some(dir) = &run_dir {
            write_hwm(dir, version);
        }
        state.note_policy(version, learner)?;
        tracing::debug!(version, "weights published");
        weights.send_replace(Arc::new(Published {
            version,
            bytes,
            complete: false,
            stage: learner.stage as u32,
        }));
        Ok(())
    };
    while !trainer.done() {
        if !fill.full() {
            let was_empty = fill.is_empty();
            let held = fill.holding();
            let next = handle.block_on(async {
                tokio::select! {
                    c = rx.recv() => Some(c),
                    _ = tokio::time::sleep(HOLD_WAIT), if held => None,
                    _ = drain.cancelled() => Some(None),
                }
            });
            match next {
                Some(Some(a)) => {
                    tracing::debug!(actor = %a.traj.actor_id, "chunk reached the training core");
                    state.queue_gauge();
                    fill.offer(a);
                }
                Some(None) => break,
                // A held chunk's peer sent nothing for HOLD_WAIT (dead or slow): stop holding.
                None => fill.release(),
            }
            if was_empty && !fill.is_empty() {
                wait_started = Instant::now();
            }
            if !fill.full() {
                continue;
            }
        }
        let wait_ms = wait_started.elapsed().as_secs_f64() * 1e3;
        tracing::debug!(wait_ms, "batch full; updating");
        // The new weights go out from inside the step, before its bookkeeping.
        discarded += train_robust(&mut trainer, fill.take(), wait_ms, state, &publish)?;
        tracing::debug!(update = trainer.learner.updates, "update done");
        wait_started = Instant::now();
        if last_info.elapsed() >= Duration::from_secs(10) {
            last_info = Instant::now();
            let w = trainer.window.summary();
            let (ret, success, boxes) = (w.mean_return, w.success_rate, w.boxes_delivered_frac);
            tracing::info!(
                update = trainer.learner.updates,
                steps = trainer.learner.env_steps,
                sps = trainer.sps() as u64,
                success,
                boxes,
                ret,
                version = trainer.learner.version,
                sessions = state.live_sessions(),
                rejected = state.counters.rejected.load(Ordering::Relaxed),
                "training"
            );
        }
    }
    let complete = trainer.done();
    if complete {
        state.budget_spent();
    }
    // Nothing acked may be lost: stop the queue (senders now fail, so later chunks are not
    // acked), take what is in it, and train it with the partial batch.
    let mut batch = fill.drain();
    batch.extend(close_and_drain(&mut rx, handle));
    if !batch.is_empty() {
        let n = batch.len();
        let wait_ms = wait_started.elapsed().as_secs_f64() * 1e3;
        discarded += train_robust(&mut trainer, batch, wait_ms, state, &publish)?;
        tracing::info!(chunks = n, "trained the drained queue in a final update");
    }
    tracing::info!(
        updates = trainer.learner.updates,
        steps = trainer.learner.env_steps,
        complete,
        "training core stopping; writing the final checkpoint"
    );
    let summary = trainer.finish_in_place()?;
    if complete {
        publish_final(&weights);
    }
    Ok((summary, complete, discarded))
}

/// Closes the queue and takes everything in it, including a chunk whose sender had its slot
/// before the close and puts it in after: that chunk is acked as accepted, so it must be
/// trained. `try_recv` would report such a queue empty and lose it; `recv` returns `None`
/// only once every slot taken before the close is filled or given back.
fn close_and_drain<T>(rx: &mut mpsc::Receiver<T>, handle: &tokio::runtime::Handle) -> Vec<T> {
    rx.close();
    let mut out = Vec::new();
    while let Some(a) = handle.block_on(rx.recv()) {
        out.push(a);
    }
    out
}

/// How long a held chunk (below) waits for the other actors' chunks before it is trained
/// anyway: a local cluster's chunks arrive within milliseconds of each other.
const HOLD_WAIT: Duration = Duration::from_millis(500);

/// Fills one batch from the ingest queue: chunks in arrival order until they hold
/// `target` rollout slots (steps × envs, as inline training's batch). A batch is one rollout
/// of `num_envs` envs: GRPO/TGRPO chunks hold whole episodes whose early ends leave slots
/// invalid, and counting valid steps made every such batch wait for a third chunk.
///
/// With lockstep actors (each runs a share of the envs and counts updates, so its chunk j is
/// meant for update j) a batch also takes at most one chunk per session: a second chunk from
/// an actor whose chunk is already in the batch is held for the next one, so one actor's
/// chunk cannot overtake another's and shift every later update by one. If nothing arrives for
/// [`HOLD_WAIT`] while a chunk is held (a dead or slow peer) the held chunks are let in, and
/// holding stays off until a batch again holds more than one session.
struct BatchFill {
    target: usize,
    per_session: bool,
    holding_on: bool,
    batch: Vec<Admitted>,
    slots: usize,
    held: std::collections::VecDeque<Admitted>,
}

impl BatchFill {
    fn new(target: usize, per_session: bool) -> Self {
        Self {
            target,
            per_session,
            holding_on: per_session,
            batch: Vec::new(),
            slots: 0,
            held: Default::default(),
        }
    }

    fn full(&self) -> bool {
        self.slots >= self.target
    }

    fn is_empty(&self) -> bool {
        self.batch.is_empty()
    }

    fn holding(&self) -> bool {
        !self.held.is_empty()
    }

    fn offer(&mut self, a: Admitted) {
        if self.holding_on && self.batch.iter().any(|b| b.session == a.session) {
            self.held.push_back(a);
        } else {
            self.push(a);
        }
    }

    fn push(&mut self, a: Admitted) {
        self.slots += a.traj.steps * a.traj.envs;
        self.batch.push(a);
    }

    /// The peers of the held chunks are silent: train what is held.
    fn release(&mut self) {
        self.holding_on = false;
        while !self.full() {
            let Some(a) = self.held.pop_front() else {
                break;
            };
            self.push(a);
        }
    }

    /// Takes the full batch and starts the next one with the held chunks (one per session).
    ///
    /// The batch is in actor order, not arrival order (a stable sort, so one actor's chunks
    /// keep theirs): which of two lockstep actors' chunks lands first is a matter of
    /// scheduling, and it decides the batch's row order and so every minibatch.
    fn take(&mut self) -> Vec<Admitted> {
        let mut batch = std::mem::take(&mut self.batch);
        batch.sort_by(|a, b| a.traj.actor_id.cmp(&b.traj.actor_id));
        self.slots = 0;
        let several = batch.iter().any(|a| a.session != batch[0].session);
        if self.per_session && several {
            self.holding_on = true;
        }
        for a in std::mem::take(&mut self.held) {
            if self.full() {
                self.held.push_back(a);
            } else {
                self.offer(a);
            }
        }
        batch
    }

    /// Everything not yet trained: the partial batch and the held chunks.
    fn drain(&mut self) -> Vec<Admitted> {
        self.slots = 0;
        let mut all = std::mem::take(&mut self.batch);
        all.extend(self.held.drain(..));
        all.sort_by(|a, b| a.traj.actor_id.cmp(&b.traj.actor_id));
        all
    }
}

/// A session's name in the ledger and in logs: a hash of its token (a credential, never
/// written down). The actor logs its acks under the same name.
fn session_tag(token: &str) -> String {
    format!("{:016x}", boxpush_policy::nets::name_hash(token))
}

/// One update that no chunk can make fail: if the update is refused as non-finite, every
/// chunk is probed on its own, the ones that are non-finite alone are dropped (their
/// sessions get a strike), and the update is redone with the rest once. Returns the env steps
/// dropped.
fn train_robust(
    trainer: &mut Trainer,
    batch: Vec<Admitted>,
    wait_ms: f64,
    state: &LearnerState,
    publish: &dyn Fn(&Learner) -> boxpush_learner::Result<()>,
) -> Result<u64> {
    let entry = |a: &Admitted| LedgerEntry {
        actor: a.traj.actor_id.clone(),
        session: session_tag(&a.session),
        chunk: a.chunk_id,
        steps: a.traj.env_steps() as u64,
    };
    let ledger: Vec<LedgerEntry> = batch.iter().map(entry).collect();
    let (sessions, trajs): (Vec<String>, Vec<Trajectory>) =
        batch.into_iter().map(|a| (a.session, a.traj)).unzip();
    let stats = trainer.step_then(&trajs, &ledger, wait_ms, publish)?;
    if stats.refused.is_none() {
        return Ok(0);
    }
    let mut keep = Vec::new();
    let mut keep_ledger = Vec::new();
    let mut dropped = 0u64;
    for ((session, traj), e) in sessions.iter().zip(trajs).zip(ledger) {
        if trainer.learner.probe(&traj)? {
            keep.push(traj);
            keep_ledger.push(e);
        } else {
            dropped += traj.env_steps() as u64;
            if let Some((actor, strikes)) = state.strike(session) {
                tracing::warn!(
                    actor = %actor,
                    strikes,
                    "a chunk from this actor made the update non-finite; dropped it"
                );
            }
        }
    }
    if dropped == 0 {
        tracing::warn!("update was non-finite but no chunk is on its own; batch skipped");
        return Ok(keep.iter().map(|t| t.env_steps() as u64).sum());
    }
    if !keep.is_empty() {
        let stats = trainer.step_then(&keep, &keep_ledger, wait_ms, publish)?;
        if stats.refused.is_some() {
            tracing::warn!("update without the bad chunks still non-finite; batch skipped");
            dropped += keep.iter().map(|t| t.env_steps() as u64).sum::<u64>();
        }
    }
    Ok(dropped)
}

/// Runs the `Policy` service alone from a checkpoint (`boxpush serve`) until `shutdown`;
/// `act.max_batch = 1` disables server-side batching (for benchmarks).
pub async fn serve_checkpoint(
    path: &Path,
    net: ServeOptions,
    act: ActLimits,
    shutdown: CancellationToken,
) -> Result<()> {
    let path = boxpush_learner::checkpoint::resolve(path)?;
    let (meta, _) = boxpush_learner::checkpoint::load(&path)?;
    let scenario = boxpush_sim::scenarios::build(&meta.config.scenario, meta.config.env.clone())
        .map_err(boxpush_policy::PolicyError::from)?;
    let bytes = std::fs::read(&path).map_err(|source| ServerError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let (_wtx, wrx) = watch::channel(Arc::new(Published {
        version: meta.version,
        bytes: Bytes::from(bytes),
        complete: false,
        stage: meta.stage as u32,
    }));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let policy = PolicySvc::new(PolicyState::new(
        &meta.config,
        scenario.spec().clone(),
        wrx,
        name,
        act,
    )?);
    serve(&net, None, policy, shutdown).await
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(session: &str, id: u64) -> Admitted {
        Admitted {
            session: session.into(),
            chunk_id: id,
            traj: Trajectory {
                actor_id: session.into(),
                steps: 64,
                envs: 16,
                policy_version: id,
                ..Default::default()
            },
        }
    }

    fn ids(batch: &[Admitted]) -> Vec<(String, u64)> {
        batch
            .iter()
            .map(|a| (a.session.clone(), a.traj.policy_version))
            .collect()
    }

    /// A chunk whose sender took its slot before the close and puts it in after (acked as
    /// accepted once it is in) is drained, not lost; a sender still waiting for a slot fails.
    #[test]
    fn the_drain_takes_a_chunk_sent_through_a_slot_taken_before_the_close()
    -> std::result::Result<(), Box<dyn std::error::Error>> {
        let rt = tokio::runtime::Runtime::new()?;
        let (tx, mut rx) = mpsc::channel::<u64>(2);
        rt.block_on(tx.send(1))?;
        let slot = rt.block_on(tx.clone().reserve_owned())?;
        let late = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(200));
            drop(slot.send(2));
        });
        let waiting = rt.spawn({
            let tx = tx.clone();
            async move { tx.send(3).await }
        });
        let drained = close_and_drain(&mut rx, rt.handle());
        late.join().map_err(|_| "the late sender panicked")?;
        assert_eq!(drained, [1, 2]);
        assert!(rt.block_on(waiting)?.is_err(), "no slot after the close");
        assert!(tx.try_send(4).is_err());
        Ok(())
    }

    #[test]
    fn a_lockstep_batch_takes_one_chunk_per_actor() {
        let mut f = BatchFill::new(2 * 64 * 16, true);
        // Actor a's next chunk arrives before actor b's first: it waits for the next batch.
        f.offer(chunk("a", 0));
        f.offer(chunk("a", 1));
        assert!(!f.full());
        f.offer(chunk("b", 0));
        assert!(f.full());
        assert_eq!(ids(&f.take()), [("a".into(), 0), ("b".into(), 0)]);
        assert!(!f.full() && !f.is_empty());
        f.offer(chunk("b", 1));
        assert_eq!(ids(&f.take()), [("a".into(), 1), ("b".into(), 1)]);
        assert!(f.is_empty() && !f.holding());
        // Whichever arrives first, the batch is in actor order.
        f.offer(chunk("b", 2));
        f.offer(chunk("a", 2));
        assert_eq!(ids(&f.take()), [("a".into(), 2), ("b".into(), 2)]);
    }

    #[test]
    fn a_silent_peer_stops_the_holding() {
        let mut f = BatchFill::new(2 * 64 * 16, true);
        f.offer(chunk("a", 0));
        f.offer(chunk("a", 1));
        assert!(f.holding());
        // b is dead: after HOLD_WAIT the core releases what is held.
        f.release();
        assert!(f.full());
        assert_eq!(ids(&f.take()), [("a".into(), 0), ("a".into(), 1)]);
        // A one-session batch leaves holding off: a's chunks fill batches without waiting.
        f.offer(chunk("a", 2));
        f.offer(chunk("a", 3));
        assert!(f.full() && !f.holding());
        f.take();
        // b is back: once a batch holds both again, holding is on again.
        f.offer(chunk("b", 4));
        f.offer(chunk("a", 4));
        f.take();
        f.offer(chunk("a", 5));
        f.offer(chunk("a", 6));
        assert!(f.holding());
    }

    #[test]
    fn without_lockstep_an_actors_chunks_keep_arrival_order_and_drain_keeps_everything() {
        let mut f = BatchFill::new(4 * 64 * 16, false);
        f.offer(chunk("b", 0));
        f.offer(chunk("a", 0));
        f.offer(chunk("a", 1));
        assert!(!f.holding());
        let mut g = BatchFill::new(2 * 64 * 16, true);
        g.offer(chunk("a", 0));
        g.offer(chunk("a", 1));
        g.offer(chunk("a", 2));
        assert_eq!(
            g.drain().len(),
            3,
            "partial batch and held chunks are all trained"
        );
        assert_eq!(
            ids(&f.drain()),
            [("a".into(), 0), ("a".into(), 1), ("b".into(), 0)]
        );
    }
}
