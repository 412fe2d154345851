//! Grouped multi-layer perceptron.

use candle_nn::VarBuilder;

use super::linear::{GroupedLinear, GroupedLinearConfig};
use crate::error::Result;
use candle_core::Tensor;

/// Architecture of an [`Mlp`].
#[derive(Debug, Clone, PartialEq)]
pub struct MlpConfig {
    /// Parameter groups: 1 = shared, N = per robot (see [`crate::nets`]).
    pub groups: usize,
    pub in_dim: usize,
    /// Hidden widths; empty means a single linear layer.
    pub hidden: Vec<usize>,
    pub out_dim: usize,
    /// Orthogonal gain of the hidden layers (cleanrl: √2).
    pub hidden_gain: f64,
    /// Orthogonal gain of the output layer (cleanrl: 0.01 for the actor mean so the initial
    /// policy is near-uniform around 0 and does not saturate, 1.0 for the critic).
    pub out_gain: f64,
    pub seed: u64,
}

impl MlpConfig {
    /// cleanrl defaults: hidden gain √2, output gain 1, seed 0.
    pub fn new(groups: usize, in_dim: usize, hidden: Vec<usize>, out_dim: usize) -> Self {
        Self {
            groups,
            in_dim,
            hidden,
            out_dim,
            hidden_gain: std::f64::consts::SQRT_2,
            out_gain: 1.0,
            seed: 0,
        }
    }

    /// Sets the output-layer gain.
    pub fn with_out_gain(mut self, gain: f64) -> Self {
        self.out_gain = gain;
        self
    }

    /// Sets the seed.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
}

/// `Linear → tanh → … → Linear` on `[G, M, in]` (or `[M, in]` when `G = 1`), as cleanrl's
/// `ppo_continuous_action.py` actor and critic (tanh, not ReLU: bounded activations keep the
/// small-network PPO baselines stable). Layers are named `l0`, `l1`, … under the builder's
/// prefix; no activation after the last layer.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<GroupedLinear>,
}

impl Mlp {
    /// Builds (or fetches) the layers under `vb`.
    pub fn new(vb: VarBuilder, cfg: &MlpConfig) -> Result<Self> {
        let dims: Vec<usize> = std::iter::once(cfg.in_dim)
            .chain(cfg.hidden.iter().copied())
            .chain(std::iter::once(cfg.out_dim))
            .collect();
        let n = dims.len() - 1;
        let layers = (0..n)
            .map(|i| {
                let lc = GroupedLinearConfig {
                    groups: cfg.groups,
                    in_dim: dims[i],
                    out_dim: dims[i + 1],
                    gain: if i + 1 == n {
                        cfg.out_gain
                    } else {
                        cfg.hidden_gain
                    },
                    seed: cfg.seed,
                };
                GroupedLinear::new(vb.pp(format!("l{i}")), lc)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    /// Forward pass, tanh between layers (fused with each hidden layer's bias).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = if i + 1 < self.layers.len() {
                l.forward_tanh(&h)?
            } else {
                l.forward(&h)?
            };
        }
        Ok(h)
    }

    /// The layers, input first.
    pub fn layers(&self) -> &[GroupedLinear] {
        &self.layers
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::nets::DTYPE;
    use candle_core::Device;
    use candle_nn::VarMap;

    #[test]
    fn shapes_names_gains_and_manual_forward() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DTYPE, &dev);
        let cfg = MlpConfig::new(2, 6, vec![8, 8], 3)
            .with_out_gain(0.01)
            .with_seed(5);
        let mlp = Mlp::new(vb.pp("actor"), &cfg).unwrap();
        let mut names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        names.sort();
        assert_eq!(
            names,
            [
                "actor.l0.bias",
                "actor.l0.weight",
                "actor.l1.bias",
                "actor.l1.weight",
                "actor.l2.bias",
                "actor.l2.weight"
            ]
        );
        // The output layer's columns have norm 0.01 (tall 8×3 orthogonal times the gain).
        let w = mlp.layers()[2].weight().get(0).unwrap();
        let col_norms = w
            .sqr()
            .unwrap()
            .sum(0)
            .unwrap()
            .sqrt()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            col_norms.iter().all(|n| (n - 0.01).abs() < 1e-6),
            "{col_norms:?}"
        );

        let x = crate::nets::test_randn(&[2, 4, 6], 1.0, 1);
        let y = mlp.forward(&x).unwrap();
        assert_eq!(y.dims(), [2, 4, 3]);
        let l = mlp.layers();
        let manual = l[2]
            .forward(
                &l[1]
                    .forward(&l[0].forward(&x).unwrap().tanh().unwrap())
                    .unwrap()
                    .tanh()
                    .unwrap(),
            )
            .unwrap();
        let d = (y - manual)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        // The MLP uses the rational fast tanh (a few ulp from libm's).
        assert!(d < 1e-6, "{d}");

        let single = Mlp::new(vb.pp("critic"), &MlpConfig::new(1, 6, vec![], 1)).unwrap();
        assert_eq!(single.layers().len(), 1);
        assert_eq!(
            single
                .forward(&Tensor::zeros((9, 6), DTYPE, &dev).unwrap())
                .unwrap()
                .dims(),
            [9, 1]
        );
    }
}
