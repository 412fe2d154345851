//! Publishing weights: one shared copy per version, sent to every `WatchWeights` stream, and
//! the version high-water mark that keeps version numbers unique across learner restarts.

use std::path::Path;
use std::pin::Pin;
use std::sync::Arc;

use boxpush_proto::pb;
use prost::bytes::Bytes;
use tokio::sync::{mpsc, watch};
use tokio_stream::Stream;
use tokio_util::sync::CancellationToken;
use tonic::Status;

/// What the learner publishes after every update: the weights and whether the run is over.
#[derive(Debug)]
pub struct Published {
    /// Weight version, strictly increasing over the run (across restarts).
    pub version: u64,
    /// Safetensors bytes of the actor's variables: one buffer per version, shared (not
    /// copied) by every watcher's message and the policy service.
    pub bytes: Bytes,
    /// The run has reached its budget; these are the final weights.
    pub complete: bool,
    /// Curriculum stage the weights train.
    pub stage: u32,
}

/// The current weights, shared by every stream and the policy service.
pub type WeightsMsg = Arc<Published>;

/// Marks the published weights as the run's last, so every stream tells its actor.
pub fn publish_final(weights: &watch::Sender<WeightsMsg>) {
    weights.send_modify(|w| {
        *w = Arc::new(Published {
            version: w.version,
            bytes: w.bytes.clone(),
            complete: true,
            stage: w.stage,
        })
    });
}

/// A stream of responses of a server-streaming RPC.
pub type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

/// `WatchWeights`: the current version at once (unless `after` is past it), then every newer
/// one, ending after the run's final weights or when the learner stops.
///
/// The stream also ends when `end` is cancelled (a newer watcher of the same session took
/// its place) or its caller goes away; `hold` lives as long as the stream's task (the slots
/// that count the stream).
pub fn watch(
    mut rx: watch::Receiver<WeightsMsg>,
    after: u64,
    end: CancellationToken,
    stop: CancellationToken,
    hold: Box<dyn std::any::Any + Send>,
) -> BoxStream<pb::Weights> {
    let (tx, out) = mpsc::channel(4);
    tokio::spawn(async move {
        let _hold = hold;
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
                _ = tx.closed() => return,
                _ = end.cancelled() => {
                    let _ = tx.send(Err(Status::cancelled("a newer weights stream of this session replaced this one"))).await;
                    return;
                }
                _ = stop.cancelled() => {
                    let _ = tx.send(Err(Status::unavailable("learner is shutting down"))).await;
                    return;
                }
            }
        }
    });
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(out))
}

const HWM_FILE: &str = "version_hwm";

/// The highest weights version this run folder has published (0 for none).
pub fn read_hwm(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join(HWM_FILE))
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(0)
}

/// Records `version` as published (atomically: written beside, then renamed). A failure is
/// logged, not fatal: the worst outcome is a resumed learner reusing a version number.
pub fn write_hwm(dir: &Path, version: u64) {
    let r = boxpush_learner::private::write(&dir.join(HWM_FILE), version.to_string().as_bytes());
    if let Err(e) = r {
        tracing::warn!(error = %e, dir = %dir.display(), "could not record the weight version high-water mark");
    }
}
