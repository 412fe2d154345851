//! The learner's error type.
//!
//! One enum for the whole crate so the training loop can tell apart a bug in tensor plumbing
//! ([`LearnerError::Shape`]), a diverging run ([`LearnerError::NonFinite`]) and a bad config
//! ([`LearnerError::Config`]) without parsing strings.

use thiserror::Error;

/// Errors raised by the learner.
#[derive(Debug, Error)]
pub enum LearnerError {
    /// An error from a candle tensor operation.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),

    /// Inputs whose shapes (or lengths) do not agree.
    #[error("shape mismatch for {what}: expected {expected}, got {got}")]
    Shape {
        what: String,
        expected: String,
        got: String,
    },

    /// A NaN or infinity where a finite value is required (e.g. a diverged gradient norm).
    #[error("non-finite value in {what}")]
    NonFinite { what: String },

    /// An invalid configuration value or name.
    #[error("invalid configuration: {msg}")]
    Config { msg: String },

    /// An I/O failure, with the path it concerned.
    #[error("i/o error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },

    /// A (de)serialisation failure of JSON metadata.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),

    /// A safetensors (de)serialisation failure.
    #[error("safetensors: {0}")]
    Safetensors(#[from] safetensors::SafeTensorError),

    /// An error from the inference side (networks, distributions, weights, rollouts).
    #[error(transparent)]
    Policy(#[from] boxpush_policy::PolicyError),
}

impl LearnerError {
    /// Shorthand for [`LearnerError::Shape`].
    pub fn shape(what: impl Into<String>, expected: impl ToString, got: impl ToString) -> Self {
        Self::Shape {
            what: what.into(),
            expected: expected.to_string(),
            got: got.to_string(),
        }
    }

    /// Shorthand for [`LearnerError::Config`].
    pub fn config(msg: impl Into<String>) -> Self {
        Self::Config { msg: msg.into() }
    }

    /// Shorthand for [`LearnerError::NonFinite`].
    pub fn non_finite(what: impl Into<String>) -> Self {
        Self::NonFinite { what: what.into() }
    }
}

/// The crate's result alias.
pub type Result<T> = std::result::Result<T, LearnerError>;

/// Fails with [`LearnerError::Shape`] unless `got` has the shape of `want`.
pub(crate) fn check_same_shape(
    what: &str,
    want: &candle_core::Tensor,
    got: &candle_core::Tensor,
) -> Result<()> {
    Ok(boxpush_policy::error::check_same_shape(what, want, got)?)
}
