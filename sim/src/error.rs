//! Errors of the simulator. Every variant names what was wrong and, where there is a
//! closed set of choices, lists them, so a CLI can print the error as one helpful line.

/// Everything that can go wrong when building or stepping an environment.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A scenario name that is not in the registry.
    #[error("unknown scenario `{name}`; valid scenarios: {valid}")]
    UnknownScenario { name: String, valid: String },
    /// A policy name that is not one of the scripted baselines.
    #[error("unknown policy `{name}`; valid policies: {valid}")]
    UnknownPolicy { name: String, valid: String },
    /// A `--set key=value` whose key is not a config field.
    #[error("unknown config key `{key}`; valid keys at this level: {valid}")]
    UnknownKey { key: String, valid: String },
    /// A `--set key=value` whose value does not parse into the field's type.
    #[error("bad value for `{key}`: {msg}")]
    BadValue { key: String, msg: String },
    /// A `--set` argument without `=`.
    #[error("malformed override `{arg}`: expected key=value")]
    MalformedOverride { arg: String },
    /// A config value that parses but describes an impossible world.
    #[error("invalid scenario config `{key}`: {reason}")]
    InvalidValue { key: String, reason: String },
    /// No start state can be drawn: the objects do not fit the arena.
    #[error(
        "could not place {boxes} boxes and {agents} robots (with goals at least min_goal_distance={min_goal_distance} from their boxes) in a {width}x{height} arena; use fewer or smaller objects or a larger arena"
    )]
    Unplaceable {
        boxes: usize,
        agents: usize,
        min_goal_distance: f32,
        width: f32,
        height: f32,
    },
    /// An action vector of the wrong length.
    #[error("action has {got} values, expected {expected} ({agents} agents x {dim} dims)")]
    ActionShape {
        got: usize,
        expected: usize,
        agents: usize,
        dim: usize,
    },
    /// A NaN or infinite action; the env refuses the whole step and its state is unchanged.
    #[error(
        "non-finite action value {value} for agent {agent}, dim {dim}; env state left unchanged"
    )]
    NonFiniteAction {
        agent: usize,
        dim: usize,
        value: f32,
    },
    /// A render to a file type that is not .svg or .gif.
    #[error("unsupported render output `{ext}`; use .svg or .gif")]
    RenderFormat { ext: String },
    /// The GIF encoder failed.
    #[error("gif: {reason}")]
    Gif { reason: String },
    /// I/O while writing a render.
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

/// Shorthand used throughout the crate.
pub type Result<T> = std::result::Result<T, SimError>;
