//! The learner crate's error type: one variant per cause, with named fields, so the CLI
//! prints one helpful line and callers (the learner process, tests) match on the cause.
//!
//! Tensor, shape, weight-file and simulator failures are the inference crate's own and arrive
//! as [`LearnerError::Policy`]; this enum adds what only training has: configs, checkpoints,
//! the optimiser and diverging updates.

use thiserror::Error;

/// Errors raised by training.
#[derive(Debug, Error)]
pub enum LearnerError {
    /// A tensor, shape, weights or simulator failure from the inference side.
    #[error(transparent)]
    Policy(#[from] boxpush_policy::PolicyError),

    /// A config key that does not exist.
    #[error("unknown config key `{key}`; valid keys: {valid}")]
    UnknownKey { key: String, valid: String },

    /// A config value of the wrong type, or a `--set` without `=`.
    #[error("bad value for `{key}`: {reason}")]
    BadValue { key: String, reason: String },

    /// A config value of the right type outside what can train.
    #[error("`{key}`: {reason}")]
    InvalidValue { key: &'static str, reason: String },

    /// A config file that is not valid TOML or JSON.
    #[error("config file {path}: {reason}")]
    ConfigFile { path: String, reason: String },

    /// An algorithm name that is not one of the presets.
    #[error("unknown algorithm `{name}`; valid algorithms: {valid}")]
    UnknownAlgo { name: String, valid: String },

    /// A curriculum stage that cannot be built or changes what the network sees.
    #[error("curriculum stage `{stage}`: {reason}")]
    Stage { stage: String, reason: String },

    /// A flag that contradicts the run being resumed.
    #[error(
        "--{key} {want} conflicts with the run being resumed, which trains {key} = {have}: its checkpoint has the shapes of {have}; start a new run (another --run-dir) to change it"
    )]
    ResumeConflict {
        key: &'static str,
        have: String,
        want: String,
    },

    /// An override that would change the network of a run being resumed.
    #[error(
        "`{key}` cannot change when a run resumes (it changes the network or what it sees); keys that can: {safe}"
    )]
    ResumeUnsafe { key: String, safe: String },

    /// No checkpoint where one was expected.
    #[error("no checkpoint found in {dir}")]
    NoCheckpoint { dir: String },

    /// A checkpoint that lacks a tensor the model needs.
    #[error("checkpoint {path} is missing `{tensor}`")]
    MissingTensor { path: String, tensor: String },

    /// A checkpoint whose shapes are not the scenario's.
    #[error(
        "checkpoint {path} was trained for agents={agents} obs_dim={obs_dim} state_dim={state_dim}, but the scenario has agents={want_agents} obs_dim={want_obs} state_dim={want_state}"
    )]
    Incompatible {
        path: String,
        agents: usize,
        obs_dim: usize,
        state_dim: usize,
        want_agents: usize,
        want_obs: usize,
        want_state: usize,
    },

    /// `--init-from` found no tensor of the right name and shape.
    #[error(
        "--init-from {path}: no tensor matches this run's network (different algorithm, sizes or encoder?)"
    )]
    NothingToWarmStart { path: String },

    /// Optimiser settings or state that cannot be used.
    #[error("optimizer: {reason}")]
    Optimizer { reason: String },

    /// Too many updates in a row were refused as non-finite (inline training stops).
    #[error("{count} consecutive updates were refused (last: {last}); stopping")]
    Diverged { count: u32, last: String },

    /// The update's worker threads could not be started.
    #[error("starting the update threads: {reason}")]
    Threads { reason: String },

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
}

impl From<candle_core::Error> for LearnerError {
    fn from(e: candle_core::Error) -> Self {
        Self::Policy(e.into())
    }
}

impl From<safetensors::SafeTensorError> for LearnerError {
    fn from(e: safetensors::SafeTensorError) -> Self {
        Self::Policy(e.into())
    }
}

impl From<boxpush_sim::SimError> for LearnerError {
    fn from(e: boxpush_sim::SimError) -> Self {
        Self::Policy(e.into())
    }
}

impl LearnerError {
    /// Shorthand for a shape mismatch (the inference crate's [`boxpush_policy::PolicyError::Shape`]).
    pub fn shape(what: impl Into<String>, expected: impl ToString, got: impl ToString) -> Self {
        Self::Policy(boxpush_policy::PolicyError::shape(what, expected, got))
    }

    /// Shorthand for a non-finite value (the inference crate's
    /// [`boxpush_policy::PolicyError::NonFinite`]).
    pub fn non_finite(what: impl Into<String>) -> Self {
        Self::Policy(boxpush_policy::PolicyError::non_finite(what))
    }

    /// The description of a non-finite value, if that is what this error is.
    pub fn non_finite_what(&self) -> Option<&str> {
        match self {
            Self::Policy(boxpush_policy::PolicyError::NonFinite { what }) => Some(what),
            _ => None,
        }
    }

    /// Shorthand for [`LearnerError::Optimizer`].
    pub fn optimizer(reason: impl Into<String>) -> Self {
        Self::Optimizer {
            reason: reason.into(),
        }
    }

    /// Shorthand for [`LearnerError::InvalidValue`].
    pub fn invalid(key: &'static str, reason: impl Into<String>) -> Self {
        Self::InvalidValue {
            key,
            reason: reason.into(),
        }
    }
}

/// The crate's result alias.
pub type Result<T> = std::result::Result<T, LearnerError>;

/// Fails with a shape error unless `got` has the shape of `want`.
pub(crate) fn check_same_shape(
    what: &str,
    want: &candle_core::Tensor,
    got: &candle_core::Tensor,
) -> Result<()> {
    Ok(boxpush_policy::error::check_same_shape(what, want, got)?)
}
