//! Grouped linear layer with orthogonal initialisation.

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::{derive_seed, name_hash};
use crate::error::{PolicyError, Result};

/// Shape and initialisation of a [`GroupedLinear`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupedLinearConfig {
    /// Parameter groups: 1 = shared by all robots, N = one set per robot.
    pub groups: usize,
    pub in_dim: usize,
    pub out_dim: usize,
    /// Orthogonal-init gain: √2 for tanh/ReLU hidden layers, 0.01 for the policy output,
    /// 1.0 for the value output (cleanrl `layer_init`, Huang et al. 2022 detail #2).
    pub gain: f64,
    /// Base seed; the layer's stream is derived from it and the weight's full name.
    pub seed: u64,
}

/// `y = x · W_g + b_g` for each group `g`: weight `[G, in, out]`, bias `[G, 1, out]`.
///
/// Variables are named `<prefix>.weight` and `<prefix>.bias`. When the `VarBuilder` does not
/// already hold the weight (a fresh `VarMap`), it is initialised orthogonally per group and the
/// bias to zero; when it does (a `VarMap` that already has it, or a `VarBuilder` over loaded
/// safetensors), the stored values are used untouched.
#[derive(Debug, Clone)]
pub struct GroupedLinear {
    weight: Tensor,
    bias: Tensor,
    cfg: GroupedLinearConfig,
}

impl GroupedLinear {
    /// Builds (or fetches) the layer's variables under `vb`.
    pub fn new(vb: VarBuilder, cfg: GroupedLinearConfig) -> Result<Self> {
        if cfg.groups == 0 || cfg.in_dim == 0 || cfg.out_dim == 0 {
            return Err(PolicyError::Layer {
                reason: format!("degenerate linear layer {cfg:?}"),
            });
        }
        let fresh = !vb.contains_tensor("weight");
        let shape = (cfg.groups, cfg.in_dim, cfg.out_dim);
        let weight = vb.get_with_hints(shape, "weight", Init::Const(0.0))?;
        if fresh {
            let stream = name_hash(&format!("{}.weight", vb.prefix()));
            let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(cfg.seed, stream));
            let mut w = Vec::with_capacity(cfg.groups * cfg.in_dim * cfg.out_dim);
            for _ in 0..cfg.groups {
                w.extend(orthogonal(cfg.in_dim, cfg.out_dim, cfg.gain, &mut rng));
            }
            let init = Tensor::from_vec(w, shape, weight.device())?.to_dtype(weight.dtype())?;
            // Writes into the variable's storage in place (the returned tensor shares it).
            weight.slice_set(&init, 0, 0)?;
        }
        let bias = vb.get_with_hints((cfg.groups, 1, cfg.out_dim), "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, cfg })
    }

    /// `[G, M, in] → [G, M, out]` by one batched matmul. For `G = 1` a rank-2 `[M, in]`
    /// input is also accepted and gives `[M, out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, false)
    }

    /// `tanh` of [`GroupedLinear::forward`], with the bias and the activation fused into one
    /// op ([`super::linear_op`]).
    pub fn forward_tanh(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, true)
    }

    fn apply(&self, x: &Tensor, tanh: bool) -> Result<Tensor> {
        let GroupedLinearConfig { groups, in_dim, .. } = self.cfg;
        match x.dims() {
            &[g, _, i] if g == groups && i == in_dim => {
                // One op for matmul, bias and activation (super::linear_op): candle's own three
                // nodes cost a buffer and a zeroed gradient each, its broadcast add sums the
                // bias gradient with a per-element div/mod loop, and its matmul backward
                // computes the gradient of a first layer's input (data) too.
                Ok(super::linear_op::linear(x, &self.weight, &self.bias, tanh)?)
            }
            &[_, i] if groups == 1 && i == in_dim => {
                Ok(self.apply(&x.unsqueeze(0)?, tanh)?.squeeze(0)?)
            }
            other => Err(PolicyError::shape(
                "grouped linear input",
                format!("[{groups}, M, {in_dim}]"),
                format!("{other:?}"),
            )),
        }
    }

    /// Weight `[G, in, out]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Bias `[G, 1, out]`.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// The layer's configuration.
    pub fn config(&self) -> &GroupedLinearConfig {
        &self.cfg
    }
}

/// A `rows × cols` (row-major) semi-orthogonal matrix times `gain`, as
/// `torch.nn.init.orthogonal_`: orthonormal columns if `rows ≥ cols`, orthonormal rows
/// otherwise. Built by modified Gram–Schmidt (applied twice, for f64-level orthogonality) on
/// the columns of a standard Gaussian matrix in its tall orientation; Gram–Schmidt's Q equals
/// the QR factor with a positive-diagonal R, which is the sign convention that makes the
/// result Haar-distributed (PyTorch multiplies Q by sign(diag R) for the same reason).
pub fn orthogonal<R: Rng + ?Sized>(rows: usize, cols: usize, gain: f64, rng: &mut R) -> Vec<f32> {
    let (tall, short) = (rows.max(cols), rows.min(cols));
    // q[c] is column c (length `tall`).
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(short);
    while q.len() < short {
        let mut v: Vec<f64> = (0..tall).map(|_| rng.sample(StandardNormal)).collect();
        for _ in 0..2 {
            for u in &q {
                let dot: f64 = u.iter().zip(&v).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(u).for_each(|(x, a)| *x -= dot * a);
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 1e-8 {
            v.iter_mut().for_each(|x| *x /= norm);
            q.push(v);
        } // else: (probability ~0) a dependent draw; draw again.
    }
    let mut out = vec![0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            // Tall case: W[r][c] = Q[r][c] (column c); wide case: W = Qᵀ, W[r][c] = Q[c][r].
            let val = if rows >= cols { q[c][r] } else { q[r][c] };
            out[r * cols + c] = (gain * val) as f32;
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::nets::DTYPE;
    use candle_core::{D, Device};
    use candle_nn::VarMap;

    fn cfg(groups: usize, in_dim: usize, out_dim: usize, gain: f64) -> GroupedLinearConfig {
        GroupedLinearConfig {
            groups,
            in_dim,
            out_dim,
            gain,
            seed: 3,
        }
    }

    /// The layer's forward is `x · W + b` (the op's gradients: `linear_op::tests`).
    #[test]
    fn forward_is_matmul_plus_bias() {
        let dev = Device::Cpu;
        let x = crate::nets::test_randn(&[2, 7, 3], 1.0, 11);
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DTYPE, &dev);
        let l = GroupedLinear::new(vb.pp("lin"), cfg(2, 3, 4, 1.0)).unwrap();
        vm.data().lock().unwrap()["lin.bias"]
            .set(&crate::nets::test_randn(&[2, 1, 4], 1.0, 12))
            .unwrap();
        let want = x
            .matmul(l.weight())
            .unwrap()
            .broadcast_add(l.bias())
            .unwrap();
        let err = crate::nets::test_max_abs_diff(&l.forward(&x).unwrap(), &want);
        assert!(err < 1e-6, "{err}");
    }

    /// WᵀW (tall) or WWᵀ (wide) must be gain²·I for every group.
    #[test]
    fn orthogonal_init_per_group_and_zero_bias() {
        let dev = Device::Cpu;
        for (i, o) in [(5, 3), (3, 5), (4, 4)] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DTYPE, &dev);
            let gain = 2f64.sqrt();
            let l = GroupedLinear::new(vb.pp("lin"), cfg(2, i, o, gain)).unwrap();
            assert_eq!(l.weight().dims(), [2, i, o]);
            for g in 0..2 {
                let w = l.weight().get(g).unwrap();
                let gram = if i >= o {
                    w.t().unwrap().matmul(&w).unwrap()
                } else {
                    w.matmul(&w.t().unwrap()).unwrap()
                };
                let n = i.min(o);
                let want = (Tensor::eye(n, DTYPE, &dev).unwrap() * (gain * gain)).unwrap();
                let err = (gram - want)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_keepdim(D::Minus1)
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(err < 1e-5, "{i}x{o} group {g}: {err}");
            }
            // Groups get different matrices; the VarMap holds the initialised values.
            let w = l.weight().to_vec3::<f32>().unwrap();
            assert_ne!(w[0], w[1]);
            let stored = vm.data().lock().unwrap()["lin.weight"]
                .as_tensor()
                .to_vec3::<f32>()
                .unwrap();
            assert_eq!(stored, w);
            assert!(
                l.bias()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .iter()
                    .all(|&b| b == 0.0)
            );
        }
    }

    #[test]
    fn init_is_seeded_and_existing_values_are_kept() {
        let dev = Device::Cpu;
        let build = |vm: &VarMap, seed: u64| {
            let vb = VarBuilder::from_varmap(vm, DTYPE, &dev);
            let c = GroupedLinearConfig {
                seed,
                ..cfg(1, 4, 3, 1.0)
            };
            GroupedLinear::new(vb.pp("a"), c)
                .unwrap()
                .weight()
                .to_vec3::<f32>()
                .unwrap()
        };
        let (vm1, vm2, vm3) = (VarMap::new(), VarMap::new(), VarMap::new());
        let w1 = build(&vm1, 1);
        assert_eq!(w1, build(&vm2, 1));
        assert_ne!(w1, build(&vm3, 2));
        // Re-building over a VarMap that already has the weight must not re-initialise it.
        assert_eq!(build(&vm1, 99), w1);
        // A VarBuilder over stored tensors (as after loading safetensors) uses them as is.
        let ts = vm1
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let vb = VarBuilder::from_tensors(ts, DTYPE, &dev);
        let l = GroupedLinear::new(vb.pp("a"), cfg(1, 4, 3, 1.0)).unwrap();
        assert_eq!(l.weight().to_vec3::<f32>().unwrap(), w1);
    }

    #[test]
    fn forward_grouped_and_shared() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DTYPE, &dev);
        let l = GroupedLinear::new(vb.pp("g"), cfg(3, 4, 2, 1.0)).unwrap();
        let x = crate::nets::test_randn(&[3, 5, 4], 1.0, 1);
        let y = l.forward(&x).unwrap();
        assert_eq!(y.dims(), [3, 5, 2]);
        // Group 1 output equals x_1 · W_1 + b_1.
        let y1 = x
            .get(1)
            .unwrap()
            .matmul(&l.weight().get(1).unwrap())
            .unwrap();
        let y1 = y1.broadcast_add(&l.bias().get(1).unwrap()).unwrap();
        let diff = (y.get(1).unwrap() - y1)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
        assert!(
            l.forward(&Tensor::zeros((2, 5, 4), DTYPE, &dev).unwrap())
                .is_err()
        );
        assert!(
            l.forward(&Tensor::zeros((5, 4), DTYPE, &dev).unwrap())
                .is_err()
        );

        let s = GroupedLinear::new(vb.pp("s"), cfg(1, 4, 2, 1.0)).unwrap();
        let x2 = crate::nets::test_randn(&[7, 4], 1.0, 2);
        let a = s.forward(&x2).unwrap();
        let b = s
            .forward(&x2.unsqueeze(0).unwrap())
            .unwrap()
            .squeeze(0)
            .unwrap();
        assert_eq!(a.dims(), [7, 2]);
        assert_eq!(a.to_vec2::<f32>().unwrap(), b.to_vec2::<f32>().unwrap());
    }
}
