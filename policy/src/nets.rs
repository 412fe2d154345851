//! Policy and critic networks.
//!
//! All layers are *grouped*: a parameter tensor has a leading group axis `G`, and inputs are
//! `[G, M, in]`. `G = 1` shares one parameter set across all robots (MAPPO-style parameter
//! sharing; the caller folds robots into the batch, `[N·B, in] → [1, N·B, in]`); `G = N` gives
//! each robot its own parameters (agent-major input `[N, B, in]`, as in HetGPPO's
//! heterogeneous agents) while still running as one batched matmul instead of `N` small ones.
//!
//! - [`linear`]: [`GroupedLinear`], orthogonal init (cleanrl's `layer_init`).
//! - [`mlp`]: [`Mlp`], tanh hidden activations.
//! - [`gnn`]: [`GraphLayer`], the GPPO/HetGPPO message-passing layer.
//! - [`entity`]: [`entity::EntityEncoder`], attention pooling over box and robot tokens.
//! - [`activation`]: a fast differentiable `tanh` (glibc's `tanhf` dominated training time).
//! - [`kernels`]: the custom ops' elementwise loops, dispatched to the CPU's widest SIMD.
//!
//! Parameter initialisation is seeded from `(seed, full parameter name)`, so a model's initial
//! weights do not depend on the order its layers are built in, and names are stable for
//! safetensors save/load.

pub mod activation;
pub mod entity;
pub mod gnn;
pub mod kernels;
pub mod linear;
pub mod linear_op;
pub mod mlp;

pub use gnn::{GraphLayer, GraphLayerConfig};
pub use linear::{GroupedLinear, GroupedLinearConfig};
pub use mlp::{Mlp, MlpConfig};

/// The dtype every learner network uses.
pub const DTYPE: candle_core::DType = candle_core::DType::F32;

/// SplitMix64 finaliser: a well-mixed 64-bit hash of `x`.
fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Derives an independent RNG seed for sub-stream `stream` of `seed`.
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    splitmix64(seed ^ splitmix64(stream))
}

/// A stable (FNV-1a) hash of a name: std's `DefaultHasher` may change between Rust releases,
/// which would silently change every initialisation.
pub fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3)
    })
}

/// Seeded standard-normal test inputs (candle's own `randn` cannot be seeded on the CPU).
#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) fn test_randn(dims: &[usize], std: f32, seed: u64) -> candle_core::Tensor {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n: usize = dims.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| std * rng.sample::<f32, _>(rand_distr::StandardNormal))
        .collect();
    candle_core::Tensor::from_vec(v, dims.to_vec(), &candle_core::Device::Cpu).unwrap()
}

/// Largest absolute elementwise difference of two tensors of one shape (tests).
#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) fn test_max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}
