//! boxpush-learner: the PPO-family learning core, written on candle.
//!
//! Module map (everything is f32 and device-agnostic: functions take the device from their
//! inputs, so the same code runs on `Device::Cpu` today and on an accelerator later):
//!
//! - [`error`]: the crate's error enum [`LearnerError`] and [`Result`] alias.
//! - [`special`]: `lgamma`, `digamma` and `softplus` composed from differentiable candle ops
//!   (candle 0.11 has no such kernels, and the Beta policy needs their gradients).
//! - [`dist`]: action distributions (diagonal Gaussian, scaled Beta) with log-prob, entropy,
//!   KL, mode and seeded host-side sampling.
//! - [`advantage`]: host-side GAE, advantage normalisation, GRPO/TGRPO group-relative
//!   advantages and a running mean/std for value normalisation.
//! - [`loss`]: PPO clipped surrogate, (clipped / Huber) value loss, global gradient-norm
//!   clipping and explained variance.
//! - [`optim`]: Adam with checkpointable state (candle-nn's AdamW hides its moments).
//! - [`nets`]: grouped (shared or per-robot) linear layers, MLPs and the GPPO/HetGPPO graph
//!   layer.
//! - [`model`]: actor and critic built from those layers; weight export/import.
//! - [`algo`]: the six algorithms as presets of the core's parts.
//! - [`config`]: the training config (cleanrl names), TOML and `--set` resolution.
//! - [`rollout`]: the rollout collector shared by inline training and actor processes.
//! - [`ppo`]: the one update loop.
//! - [`checkpoint`]: safetensors checkpoints with optimiser state and counters.
//! - [`records`]: run folders (config.json, metrics.jsonl, timings.jsonl).
//! - [`train`]: the training driver over a trajectory sink and a weight source.
//! - [`eval`]: evaluation of a checkpoint.
//! - [`service`]: the learner process's gRPC services (Learner, Policy, health, reflection).

pub mod advantage;
pub mod algo;
pub mod checkpoint;
pub mod config;
pub mod dist;
pub mod error;
pub mod eval;
pub mod loss;
pub mod model;
pub mod nets;
pub mod optim;
pub mod ppo;
pub mod records;
pub mod rollout;
pub mod service;
pub mod special;
pub mod train;

pub use error::{LearnerError, Result};
