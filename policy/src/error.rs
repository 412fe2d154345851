//! The inference crate's error type: one variant per cause, with named fields. It is also the
//! home of the tensor, shape, weights and simulator failures that training shares (the
//! learner wraps this enum rather than repeating its variants).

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

    /// A NaN or infinity where a finite value is required.
    #[error("non-finite value in {what}")]
    NonFinite { what: String },

    /// A name that is not one of a closed set of choices.
    #[error("unknown {what} `{name}`; valid: {valid}")]
    UnknownChoice {
        what: &'static str,
        name: String,
        valid: String,
    },

    /// The scenario's observation lacks a block the network or the hierarchy reads.
    #[error("the observation has no `{name}` block")]
    MissingBlock { name: String },

    /// A scenario this network or hierarchy cannot serve.
    #[error("unsupported scenario: {reason}")]
    UnsupportedScenario { reason: String },

    /// Two distributions (or a distribution and a parameter) of different families.
    #[error("{op}: {left} and {right} are different families")]
    FamilyMismatch {
        op: &'static str,
        left: String,
        right: String,
    },

    /// A layer that cannot be built (zero width, no groups).
    #[error("cannot build layer: {reason}")]
    Layer { reason: String },

    /// Weights that lack a tensor the policy needs.
    #[error("weights are missing `{name}`")]
    MissingWeights { name: String },

    /// A learned high level without its policy, or a high-level policy without a learned level.
    #[error("{reason}")]
    HighLevel { reason: &'static str },

    /// A hierarchy setting that cannot run.
    #[error("`{key}`: {reason}")]
    InvalidSetting { key: &'static str, reason: String },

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
