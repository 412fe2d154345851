//! Entity encoder: a deep-sets embedding of a robot's box and robot tokens.
//!
//! A flat MLP over `[own | box 0 | box 1 | …]` learns a separate function for every token
//! slot and has to be rebuilt when the number of boxes or robots changes. Deep sets (Zaheer et
//! al. 2017) embed every token with one shared layer and pool the set, the "entity" encoders
//! of multi-agent policies (e.g. Iqbal & Sha 2019 pool with attention).
//!
//! For each entity kind `k` in [`KINDS`]: `e_j = tanh(W_k token_j + b_k)` and
//! `pool_k = Σ_j m_j e_j / max(1, Σ_j m_j)` over the visible tokens (`m_j` = the token's
//! visibility mask); zeros when the observation has no block of that kind. The output is
//! `[h_own | pool_box | pool_robot]` with `h_own = ψ([own features | tail])` (the tail is the
//! box assignment's target block when a hierarchy is on). Its width depends only on `d`, so
//! the same weights run on scenarios with any number of boxes and robots, which is what
//! curriculum warm starts need.
//!
//! Pooling is written as a masked product followed by one matrix multiply with a constant
//! block-identity matrix, not as tensor reductions over the token axis: candle 0.11 reduces
//! over a non-last axis (and backpropagates broadcasts) with a per-element index loop, which
//! made an attention-pooling version of this encoder 13× slower per step than the flat MLP.

use boxpush_sim::scenario::ObsStructure;
use candle_core::{D, Tensor};
use candle_nn::VarBuilder;

use super::linear::{GroupedLinear, GroupedLinearConfig};
use super::mlp::{Mlp, MlpConfig};
use crate::error::{PolicyError, Result};

/// Entity kinds the encoder pools, in output order. A kind missing from a scenario's
/// observation contributes zeros, so the output width is the same for every scenario.
pub const KINDS: [&str; 2] = ["box", "robot"];

/// Shape of an [`EntityEncoder`].
#[derive(Clone, Debug, PartialEq)]
pub struct EntityEncoderConfig {
    /// Parameter groups (1 shared, N per robot).
    pub groups: usize,
    /// The observation it reads.
    pub obs: ObsStructure,
    /// Observation length (`obs.len()`).
    pub obs_dim: usize,
    /// Embedding width `d`.
    pub embed: usize,
    /// Initialisation seed.
    pub seed: u64,
}

pub(crate) struct KindEncoder {
    pub(crate) offset: usize,
    pub(crate) count: usize,
    pub(crate) width: usize,
    pub(crate) mask: usize,
    pub(crate) token: GroupedLinear,
    /// `[K, K·d]`: repeats a token's mask over its `d` embedding features.
    spread: Tensor,
    /// `[K·d, d]`: stacked identities, summing the `K` embeddings.
    gather: Tensor,
}

/// Own-feature MLP plus one attention pool per entity kind.
pub struct EntityEncoder {
    pub(crate) own: Mlp,
    pub(crate) kinds: Vec<Option<KindEncoder>>,
    pub(crate) cfg: EntityEncoderConfig,
}

impl EntityEncoder {
    /// Builds (or fetches) the encoder's variables under `vb`.
    pub fn new(vb: VarBuilder, cfg: &EntityEncoderConfig) -> Result<Self> {
        if cfg.obs.len() != cfg.obs_dim {
            return Err(PolicyError::shape(
                "entity encoder observation",
                format!("{} floats", cfg.obs.len()),
                format!("{} floats", cfg.obs_dim),
            ));
        }
        let (g, d) = (cfg.groups, cfg.embed);
        let own_in = cfg.obs.own + cfg.obs.tail;
        let own = Mlp::new(
            vb.pp("own"),
            &MlpConfig::new(g, own_in, vec![d], d).with_seed(cfg.seed),
        )?;
        let mut kinds = Vec::new();
        for kind in KINDS {
            let Some(block) = cfg.obs.block(kind) else {
                kinds.push(None);
                continue;
            };
            let k = block.count;
            let dev = candle_core::Device::Cpu;
            let mut spread = vec![0f32; k * k * d];
            let mut gather = vec![0f32; k * d * d];
            for j in 0..k {
                for f in 0..d {
                    spread[j * k * d + j * d + f] = 1.0;
                    gather[(j * d + f) * d + f] = 1.0;
                }
            }
            kinds.push(Some(KindEncoder {
                offset: block.offset,
                count: k,
                width: block.width,
                mask: block.mask,
                token: GroupedLinear::new(
                    vb.pp(kind).pp("token"),
                    GroupedLinearConfig {
                        groups: g,
                        in_dim: block.width,
                        out_dim: d,
                        gain: std::f64::consts::SQRT_2,
                        seed: cfg.seed,
                    },
                )?,
                spread: Tensor::from_vec(spread, (k, k * d), &dev)?,
                gather: Tensor::from_vec(gather, (k * d, d), &dev)?,
            }));
        }
        Ok(Self {
            own,
            kinds,
            cfg: cfg.clone(),
        })
    }

    /// Output width: `d · (1 + KINDS.len())`.
    pub fn out_dim(&self) -> usize {
        self.cfg.embed * (1 + KINDS.len())
    }

    /// `x` `[G, M, obs_dim]` (grouped layout, normalised) → `[G, M, out_dim]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (g, m, od) = x.dims3()?;
        if od != self.cfg.obs_dim {
            return Err(PolicyError::shape(
                "entity encoder input",
                format!("[G, M, {}]", self.cfg.obs_dim),
                format!("{:?}", x.dims()),
            ));
        }
        let s = &self.cfg.obs;
        let own_x = if s.tail > 0 {
            Tensor::cat(
                &[&x.narrow(2, 0, s.own)?, &x.narrow(2, od - s.tail, s.tail)?],
                2,
            )?
        } else {
            x.narrow(2, 0, s.own)?
        };
        let h_own = super::activation::tanh(&self.own.forward(&own_x)?)?; // [G, M, d]
        let d = self.cfg.embed;
        let mut parts = vec![h_own.clone()];
        for k in &self.kinds {
            let Some(k) = k else {
                parts.push(Tensor::zeros((g, m, d), x.dtype(), x.device())?);
                continue;
            };
            let tokens = x
                .narrow(2, k.offset, k.count * k.width)?
                .contiguous()?
                .reshape((g, m * k.count, k.width))?;
            // The mask is data (no gradient): [G, M, K] of 0/1.
            let mask = tokens
                .narrow(2, k.mask, 1)?
                .reshape((g, m, k.count))?
                .ge(0.5)?
                .to_dtype(x.dtype())?
                .detach();
            let e = k.token.forward_tanh(&tokens)?; // [G, M·K, d]
            let e = e.reshape((g, m, k.count * d))?;
            let spread = mask.broadcast_matmul(&k.spread)?; // [G, M, K·d]
            let summed = (e * spread)?.broadcast_matmul(&k.gather)?; // [G, M, d]
            let count = mask.sum_keepdim(D::Minus1)?.clamp(1.0, f64::INFINITY)?;
            parts.push(summed.broadcast_div(&count)?);
        }
        Ok(Tensor::cat(&parts, 2)?)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::nets::DTYPE;
    use boxpush_sim::scenario::EntityBlock;
    use candle_core::Device;
    use candle_nn::VarMap;

    fn structure(boxes: usize) -> ObsStructure {
        ObsStructure {
            own: 3,
            own_flags: vec![],
            entities: vec![EntityBlock {
                kind: "box".into(),
                offset: 3,
                count: boxes,
                width: 3,
                mask: 2,
                flags: vec![2],
                features: vec!["x".into(), "y".into(), "visible".into()],
            }],
            tail: 0,
            tail_flags: vec![],
        }
    }

    fn encoder(vm: &VarMap, boxes: usize) -> EntityEncoder {
        let vb = VarBuilder::from_varmap(vm, DTYPE, &Device::Cpu);
        EntityEncoder::new(
            vb.pp("enc"),
            &EntityEncoderConfig {
                groups: 1,
                obs: structure(boxes),
                obs_dim: 3 + 3 * boxes,
                embed: 8,
                seed: 3,
            },
        )
        .unwrap()
    }

    fn run(e: &EntityEncoder, row: &[f32]) -> Vec<f32> {
        let x = Tensor::from_slice(row, (1, 1, row.len()), &Device::Cpu).unwrap();
        e.forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn permutation_invariant_masked_and_count_independent() {
        let vm = VarMap::new();
        let e3 = encoder(&vm, 3);
        let own = [0.2, -0.1, 0.5];
        let (a, b, hidden) = ([0.3, 0.7, 1.0], [-0.4, 0.2, 1.0], [9.0, 9.0, 0.0]);
        let cat = |toks: &[[f32; 3]]| -> Vec<f32> {
            own.iter()
                .copied()
                .chain(toks.iter().flatten().copied())
                .collect()
        };
        let ab = run(&e3, &cat(&[a, b, hidden]));
        let ba = run(&e3, &cat(&[hidden, b, a]));
        for (x, y) in ab.iter().zip(&ba) {
            assert!(
                (x - y).abs() < 1e-5,
                "order changed the output: {ab:?} vs {ba:?}"
            );
        }
        assert_eq!(ab.len(), 8 * 3);
        // The robot kind is absent: its pool is zero.
        assert!(ab[16..].iter().all(|v| *v == 0.0));
        // The same weights (same VarMap) on a scenario with two boxes give the same output
        // for the same visible set: hidden tokens contribute nothing.
        let e2 = encoder(&vm, 2);
        let two = run(&e2, &cat(&[b, a]));
        for (x, y) in ab.iter().zip(&two) {
            assert!((x - y).abs() < 1e-5, "{ab:?} vs {two:?}");
        }
        // Nothing visible: the box pool is zero.
        let none = run(&e3, &cat(&[hidden, hidden, hidden]));
        assert!(none[8..16].iter().all(|v| *v == 0.0), "{none:?}");
    }

    #[test]
    fn gradients_reach_every_parameter() {
        let vm = VarMap::new();
        let e = encoder(&vm, 2);
        let row = [0.2f32, -0.1, 0.5, 0.3, 0.7, 1.0, -0.4, 0.2, 1.0];
        let x = Tensor::from_slice(&row, (1, 1, 9), &Device::Cpu).unwrap();
        let loss = e.forward(&x).unwrap().sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in vm.data().lock().unwrap().iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no grad for {name}"));
            let n = g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(n.is_finite(), "{name}");
            if !name.contains("bias") {
                assert!(n > 0.0, "zero gradient for {name}");
            }
        }
    }
}
