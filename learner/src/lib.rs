//! boxpush-learner: training, written on candle, with no network code.
//!
//! Inference (networks, distributions, the actor, the rollout worker) is `boxpush-policy`,
//! which actors link instead of this crate; the learner process's gRPC service is
//! `boxpush-server`. Module map:
//!
//! - [`config`]: the training config, nested by concern, resolved once from the presets
//!   (`learner/presets/*.toml`), a TOML file and `--set section.key=value`.
//! - [`algo`]: the six algorithms as presets of the core's parts.
//! - [`advantage`]: GAE, group-relative and TGRPO advantages behind one trait, semi-MDP GAE
//!   and running statistics.
//! - [`loss`]: the clipped surrogate, the (clipped / Huber) value loss, global gradient-norm
//!   clipping and explained variance.
//! - [`optim`]: Adam with checkpointable state.
//! - [`critic`]: the critic, and the actor+critic model that is trained.
//! - [`ppo`]: the update: batch assembly, the one epoch/minibatch loop, the worker pool.
//! - [`high_level`]: the learned high level of the hierarchy, trained by the same loop.
//! - [`train`]: the training driver ([`train::Trainer`]) and inline training.
//! - [`checkpoint`]: safetensors checkpoints with optimiser state and counters.
//! - [`records`]: run folders (config.json, metrics.jsonl, timings.jsonl, ledger.jsonl).
//! - [`private`]: files only their owner can read (0600, written atomically) and run
//!   folders (0700).
//! - [`eval`]: deterministic or sampled evaluation of a checkpoint.
//! - [`bench`]: the update alone on synthetic data (`boxpush bench update`).
//! - [`error`]: the crate's error type, [`LearnerError`].

pub mod advantage;
pub mod algo;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod critic;
pub mod error;
pub mod eval;
pub mod high_level;
pub mod loss;
pub mod optim;
pub mod ppo;
pub mod private;
pub mod records;
pub mod train;

pub use boxpush_policy::nets;

pub use error::{LearnerError, Result};
