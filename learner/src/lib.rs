//! boxpush-learner: the PPO-family learning core, written on candle.
//!
//! Inference (networks, distributions, the actor, the rollout worker) lives in
//! `boxpush-policy`, which actors link instead of this crate; it is re-exported here as
//! [`nets`], [`dist`], [`special`] and [`rollout`] for convenience. Module map:
//!
//! - [`error`]: the crate's error enum [`LearnerError`] and [`Result`] alias.
//! - [`advantage`]: host-side GAE, advantage normalisation, GRPO/TGRPO group-relative
//!   advantages and a running mean/std for value normalisation.
//! - [`loss`]: PPO clipped surrogate, (clipped / Huber) value loss, global gradient-norm
//!   clipping and explained variance.
//! - [`optim`]: Adam with checkpointable state (candle-nn's AdamW hides its moments).
//! - [`model`]: the critic, built from the policy crate's trunk, and the actor+critic model.
//! - [`algo`]: the six algorithms as presets of the core's parts.
//! - [`config`]: the training config (cleanrl names), TOML and `--set` resolution.
//! - [`ppo`]: the one update loop.
//! - [`high`]: the learned high level of the hierarchy (semi-MDP PPO on box choices).
//! - [`checkpoint`]: safetensors checkpoints with optimiser state and counters.
//! - [`records`]: run folders (config.json, metrics.jsonl, timings.jsonl).
//! - [`train`]: the training driver over a trajectory sink and a weight source.
//! - [`eval`]: evaluation of a checkpoint.
//! - [`bench`]: the PPO update alone on synthetic data (`boxpush bench update`).
//! - [`telemetry`]: the learner's Prometheus series (`metrics` facade).
//! - [`server`]: the learner process's gRPC server (Policy, Learner ingest, transport, lifecycle).

pub mod advantage;
pub mod algo;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod eval;
pub mod high;
pub mod loss;
pub mod model;
pub mod optim;
pub mod ppo;
pub mod records;
pub mod server;
pub mod telemetry;
pub mod train;

pub use boxpush_policy::{dist, nets, rollout, special};

pub use error::{LearnerError, Result};
