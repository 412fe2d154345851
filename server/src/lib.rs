//! boxpush-server: the learner process around the training core, and `boxpush serve`.
//!
//! Training itself is `boxpush-learner`; this crate puts it on the network. Module map, in
//! the order a chunk travels:
//!
//! - [`transport`]: listening, TLS (optionally mutual), the bearer token, HTTP/2 settings,
//!   `grpc.health.v1` and server reflection.
//! - [`inflight`]: the memory budgets of messages still arriving (per connection, in total).
//! - [`learner_service`]: the `Learner` gRPC service (`Register`, `PushTrajectories`,
//!   `WatchWeights`), thin handlers over the modules below.
//! - [`sessions`]: actor sessions, their high-water marks and strikes.
//! - [`admission`]: every rule a chunk must pass, checked once, with a typed
//!   [`admission::RejectReason`].
//! - [`lifecycle`]: the training core (batches from the admitted queue, robust updates),
//!   publishing weights, the end of the run, resume and shutdown.
//! - [`weights`]: one shared copy of each weights version for every watcher, and the version
//!   high-water mark.
//! - [`policy_service`]: the `Policy` gRPC service (`Act` with server-side batching,
//!   `ActStream`, `GetPolicyInfo`).
//! - [`metrics`]: the learner's Prometheus series and the `/metrics` exporter.
//! - [`cluster`]: `train --actors N`, a learner and N actor processes on loopback.
//! - [`error`]: the crate's error type, [`ServerError`].

pub mod admission;
pub mod cluster;
pub mod error;
pub mod inflight;
pub mod learner_service;
pub mod lifecycle;
pub mod metrics;
pub mod policy_service;
pub mod sessions;
pub mod transport;
pub mod weights;

pub use error::{Result, ServerError};
pub use learner_service::Limits;
pub use lifecycle::{LearnerOptions, LearnerSummary, run_learner, serve_checkpoint};
pub use policy_service::{ActLimits, DEFAULT_MAX_BATCH};
pub use transport::{ServeOptions, TransportLimits, shutdown_signal};

/// A gRPC INTERNAL status for a failure on the server's own side.
fn internal(e: impl std::fmt::Display) -> tonic::Status {
    tonic::Status::internal(e.to_string())
}
