//! The learner process's gRPC server, split along its seams:
//!
//! - [`policy`]: the `Policy` service (act with server-side batching, policy info).
//! - [`ingest`]: the `Learner` service — actor sessions, trajectory validation and ingest,
//!   weight broadcast — and the limits on what peers may make the learner hold.
//! - [`transport`]: bearer-token auth, TLS (optionally mutual), TCP_NODELAY, health and
//!   reflection (v1 and v1alpha).
//! - [`lifecycle`]: the training core, publishing weights, the end of a run, resume and
//!   shutdown.

pub mod ingest;
pub mod lifecycle;
pub mod policy;
pub mod transport;

use std::sync::Arc;

pub use ingest::Limits;
pub use lifecycle::{LearnerOptions, LearnerSummary, run_learner, serve_checkpoint};
pub use policy::DEFAULT_MAX_BATCH;
pub use transport::{ServeOptions, shutdown_signal};

/// What the learner publishes after every update: the weights and whether the run is over.
#[derive(Debug)]
pub struct Published {
    /// Weight version, strictly increasing over the run (across restarts).
    pub version: u64,
    /// Safetensors bytes of the actor's variables.
    pub bytes: Vec<u8>,
    /// The run has reached its budget; these are the final weights.
    pub complete: bool,
    /// Curriculum stage the weights train.
    pub stage: u32,
}

/// The current weights, shared by every stream and the policy service.
pub type WeightsMsg = Arc<Published>;

fn internal(e: impl std::fmt::Display) -> tonic::Status {
    tonic::Status::internal(e.to_string())
}
