//! boxpush-actor: the rollout actor process.
//!
//! - [`client`]: connecting to the learner (TLS, bearer token) and capped exponential backoff.
//! - [`worker`]: the actor loop: register, watch weights, collect chunks with the shared
//!   rollout code, stream them with bounded buffering, reconnect on failure, flush on SIGTERM.

pub mod client;
pub mod worker;

/// Errors of the actor process.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The learner refused us for good (e.g. protocol mismatch): retrying cannot help.
    #[error("learner refused the actor: {msg}")]
    Fatal { msg: String },
    /// Anything that a reconnect may fix.
    #[error("{msg}")]
    Transient { msg: String },
}

impl From<tonic::Status> for ActorError {
    fn from(s: tonic::Status) -> Self {
        match s.code() {
            tonic::Code::FailedPrecondition
            | tonic::Code::Unauthenticated
            | tonic::Code::PermissionDenied => Self::Fatal {
                msg: format!("{:?}: {}", s.code(), s.message()),
            },
            _ => Self::Transient {
                msg: format!("{:?}: {}", s.code(), s.message()),
            },
        }
    }
}

impl From<tonic::transport::Error> for ActorError {
    fn from(e: tonic::transport::Error) -> Self {
        // tonic's Display is just "transport error"; the source chain says what happened.
        let mut msg = format!("transport: {e}");
        let mut src = std::error::Error::source(&e);
        while let Some(s) = src {
            msg.push_str(&format!(": {s}"));
            src = s.source();
        }
        Self::Transient { msg }
    }
}

impl From<boxpush_policy::PolicyError> for ActorError {
    fn from(e: boxpush_policy::PolicyError) -> Self {
        Self::Fatal { msg: e.to_string() }
    }
}
