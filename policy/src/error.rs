//! The policy crate's error type.
//!
//! One enum so callers can tell apart a bug in tensor plumbing ([`PolicyError::Shape`]), a
//! diverging network ([`PolicyError::NonFinite`]) and a bad config or bad weights
//! ([`PolicyError::Config`]) without parsing strings.

use thiserror::Error;

/// Errors raised by inference and rollout code.
#[derive(Debug, Error)]
pub enum PolicyError {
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

    /// The simulator refused a config or a step.
    #[error("simulator: {0}")]
    Sim(#[from] boxpush_sim::SimError),

    /// A safetensors (de)serialisation failure.
    #[error("safetensors: {0}")]
    Safetensors(#[from] safetensors::SafeTensorError),
}

impl PolicyError {
    /// Shorthand for [`PolicyError::Shape`].
    pub fn shape(what: impl Into<String>, expected: impl ToString, got: impl ToString) -> Self {
        Self::Shape {
            what: what.into(),
            expected: expected.to_string(),
            got: got.to_string(),
        }
    }

    /// Shorthand for [`PolicyError::Config`].
    pub fn config(msg: impl Into<String>) -> Self {
        Self::Config { msg: msg.into() }
    }

    /// Shorthand for [`PolicyError::NonFinite`].
    pub fn non_finite(what: impl Into<String>) -> Self {
        Self::NonFinite { what: what.into() }
    }
}

/// The crate's result alias.
pub type Result<T> = std::result::Result<T, PolicyError>;

/// Fails with [`PolicyError::Shape`] unless `got` has the shape of `want`.
pub fn check_same_shape(
    what: &str,
    want: &candle_core::Tensor,
    got: &candle_core::Tensor,
) -> Result<()> {
    if want.dims() != got.dims() {
        return Err(PolicyError::shape(
            what,
            format!("{:?}", want.dims()),
            format!("{:?}", got.dims()),
        ));
    }
    Ok(())
}
