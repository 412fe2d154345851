//! The server crate's error type: what can stop the learner process, `serve`, the metrics
//! exporter or a local cluster. Training errors arrive wrapped as [`ServerError::Learner`];
//! everything a peer sends is answered with a gRPC status instead and never becomes one.

use thiserror::Error;

/// Errors of the learner process and the services around it.
#[derive(Debug, Error)]
pub enum ServerError {
    /// Training failed (config, checkpoint, tensors).
    #[error(transparent)]
    Learner(#[from] boxpush_learner::LearnerError),

    /// The policy could not be built from a config or checkpoint.
    #[error(transparent)]
    Policy(#[from] boxpush_policy::PolicyError),

    /// An address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Listen {
        addr: String,
        #[source]
        source: std::io::Error,
    },

    /// The TLS settings were refused (a key that does not match, a bad PEM).
    #[error("tls: {reason}")]
    Tls { reason: String },

    /// `--tls-client-ca` without a server certificate.
    #[error("--tls-client-ca needs --tls-cert and --tls-key: mutual TLS is TLS first")]
    ClientCaWithoutTls,

    /// The gRPC server stopped with an error.
    #[error("grpc server: {reason}")]
    Serve { reason: String },

    /// Server reflection could not be built from the descriptor sets.
    #[error("server reflection: {reason}")]
    Reflection { reason: String },

    /// The Prometheus exporter could not be set up.
    #[error("metrics: {what}: {reason}")]
    Metrics { what: String, reason: String },

    /// A task of the process panicked or was cancelled.
    #[error("{task} task failed: {reason}")]
    Task { task: &'static str, reason: String },

    /// A file or folder of the run could not be read or written.
    #[error("i/o error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },

    /// A child process of a local cluster could not be started or exited with an error.
    #[error("{process}: {reason}")]
    Child { process: String, reason: String },
}

/// The crate's result alias.
pub type Result<T> = std::result::Result<T, ServerError>;
