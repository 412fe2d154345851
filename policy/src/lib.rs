//! boxpush-policy: everything needed to *run* a policy, nothing needed to train one.
//!
//! Actor processes and policy servers link this crate (with `sim`), never the learner. Module
//! map (everything is f32 and device-agnostic: functions take the device from their inputs):
//!
//! - [`error`]: the crate's error enum [`PolicyError`] and [`Result`] alias.
//! - [`special`]: `lgamma`, `digamma` and `softplus` composed from differentiable candle ops
//!   (candle 0.11 has no such kernels, and the Beta policy needs their gradients).
//! - [`dist`]: action distributions (diagonal Gaussian, scaled Beta) with log-prob, entropy,
//!   KL, mode and seeded host-side sampling.
//! - [`nets`]: grouped (shared or per-robot) linear layers, MLPs and the GPPO/HetGPPO graph
//!   layer.
//! - [`model`]: the actor, the trunk the learner's critic reuses, weight export/import.
//! - [`obs_norm`]: observation statistics that travel with the weights.
//! - [`hierarchy`]: the box-assignment layer (who pushes which box) and its target block.
//! - [`agent`]: the whole policy (assignment layer + actor): observations in, actions out.
//! - `export` (feature `onnx`): the acting path as ONNX graphs, for `boxpush export`.
//! - [`rollout`]: [`RolloutConfig`] (the actor's view of a run), the rollout collector and
//!   the rollout worker shared by inline training and actor processes.

pub mod agent;
pub mod dist;
pub mod error;
#[cfg(feature = "onnx")]
pub mod export;
pub mod hierarchy;
pub mod model;
pub mod nets;
pub mod obs_norm;
pub mod rollout;
pub mod special;

pub use error::{PolicyError, Result};
pub use rollout::RolloutConfig;
