//! boxpush-sim: a deterministic 2-D box-pushing world for cooperative multi-robot RL.
//!
//! Pure simulation (no tokio, tonic or candle), so it builds fast and can run anywhere.
//!
//! - [`config`]: the typed [`ScenarioConfig`] and `--set key=value` overrides.
//! - [`world`]: the rapier2d world (walls, disc robots, square boxes, Coulomb floor friction).
//! - [`scenario`]: the [`Scenario`] trait, [`EnvSpec`] and reward breakdown.
//! - [`scenarios`]: the registry of named scenarios and the box-pushing task.
//! - [`vec_env`]: B seeded envs with auto-reset, group reset and optional threads.
//! - [`scripted`]: scripted baselines (`random`, `zero`, `heuristic`), and running one for E
//!   episodes with a report of success and speed.
//! - [`render`]: animated SVG / GIF of one episode.
//! - [`trajectory`]: the time-major rollout record shared by actor, wire and learner.

pub mod config;
pub mod error;
pub mod plan;
pub mod render;
pub mod scenario;
pub mod scenarios;
pub mod scripted;
pub mod trajectory;
pub mod vec_env;
pub mod world;

pub use config::{Drive, ScenarioConfig};
pub use error::{Result, SimError};
pub use scenario::{EnvSpec, Info, REWARD_COMPONENTS, RewardBreakdown, Scenario};
pub use trajectory::{HighLevelSteps, Trajectory};
pub use vec_env::{
    DeliveryTimes, EpisodeStats, Summary, TRACKED_DELIVERIES, Unfinished, VecEnv, VecEnvConfig,
    summarize,
};
