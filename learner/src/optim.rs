//! Adam with checkpointable state.
//!
//! candle-nn's `AdamW` keeps its moment estimates private, so a run could not be saved and
//! resumed *exactly* (the first steps after a resume would use fresh moments and a reset bias
//! correction). This Adam exposes its state as named tensors that go into the same
//! safetensors file as the parameters.
//!
//! Update (Kingma & Ba 2015, Algorithm 1; PyTorch `torch.optim.Adam` without weight decay),
//! at step `t` for each parameter θ with gradient g:
//! `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
//! `θ ← θ − lr · (m / (1−β₁ᵗ)) / (sqrt(v / (1−β₂ᵗ)) + ε)`.
//! ε defaults to 1e-5 as in cleanrl's PPO (`optim.Adam(..., eps=1e-5)`, one of the "37
//! implementation details"), not PyTorch's 1e-8.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};

use crate::error::{LearnerError, Result};

/// Adam hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    /// cleanrl `ppo_continuous_action.py`: lr 3e-4, eps 1e-5; PyTorch betas (0.9, 0.999).
    fn default() -> Self {
        Self {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
        }
    }
}

/// Key of the step counter in [`Adam::state`].
pub const STEP_KEY: &str = "adam.step";

fn m_key(name: &str) -> String {
    format!("adam.m.{name}")
}

fn v_key(name: &str) -> String {
    format!("adam.v.{name}")
}

/// Adam over a named list of variables.
#[derive(Debug)]
pub struct Adam {
    params: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
    cfg: AdamConfig,
}

impl Adam {
    /// Creates the optimiser with zero moments. Names must be unique (they key the state);
    /// pass e.g. `varmap.data().lock()` entries sorted by name.
    pub fn new(params: Vec<(String, Var)>, cfg: AdamConfig) -> Result<Self> {
        let mut seen = std::collections::HashSet::new();
        for (name, _) in &params {
            if !seen.insert(name.as_str()) {
                return Err(LearnerError::optimizer(format!(
                    "duplicate parameter name {name:?}"
                )));
            }
        }
        if !(cfg.lr >= 0.0 && (0.0..1.0).contains(&cfg.beta1) && (0.0..1.0).contains(&cfg.beta2))
            || cfg.eps <= 0.0
        {
            return Err(LearnerError::optimizer(format!(
                "invalid Adam config {cfg:?}"
            )));
        }
        let m = params
            .iter()
            .map(|(_, p)| p.as_tensor().zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Self {
            params,
            m,
            v,
            step: 0,
            cfg,
        })
    }

    /// The optimised variables, with their names.
    pub fn params(&self) -> &[(String, Var)] {
        &self.params
    }

    /// Current learning rate.
    pub fn lr(&self) -> f64 {
        self.cfg.lr
    }

    /// Sets the learning rate (cleanrl anneals it linearly per update).
    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// The hyper-parameters.
    pub fn config(&self) -> AdamConfig {
        self.cfg
    }

    /// Steps taken so far (the `t` of the bias correction).
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// One Adam step from `grads`. A variable without a gradient keeps its parameter and
    /// moments unchanged (PyTorch skips params whose `.grad` is None); the step counter is
    /// global, so in that case its bias correction differs from PyTorch's per-parameter count —
    /// irrelevant for PPO, where every parameter gets a gradient every step.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let t = self.step as f64;
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
        } = self.cfg;
        let bc1 = 1.0 - beta1.powf(t);
        let bc2 = 1.0 - beta2.powf(t);
        for ((_, p), (m, v)) in self
            .params
            .iter()
            .zip(self.m.iter_mut().zip(self.v.iter_mut()))
        {
            let Some(g) = grads.get(p.as_tensor()) else {
                continue;
            };
            let g = g.detach();
            if p.dtype() == DType::F32 && p.device().is_cpu() {
                // One pass over plain slices: the same f32 arithmetic as the tensor ops below,
                // without their dozen allocations per parameter (≈ 1 ms of every update).
                let f = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
                let (mut pv, gv, mut mv, mut vv) = (f(p.as_tensor())?, f(&g)?, f(m)?, f(v)?);
                let (b1, b2) = (beta1 as f32, beta2 as f32);
                let (c1, c2) = ((1.0 - beta1) as f32, (1.0 - beta2) as f32);
                let (ibc1, ibc2) = ((1.0 / bc1) as f32, (1.0 / bc2) as f32);
                let (lr, eps) = (lr as f32, eps as f32);
                for (((p, g), m), v) in pv.iter_mut().zip(&gv).zip(&mut mv).zip(&mut vv) {
                    *m = *m * b1 + g * c1;
                    *v = *v * b2 + (g * g) * c2;
                    *p -= (*m * ibc1) / ((*v * ibc2).sqrt() + eps) * lr;
                }
                let (shape, dev) = (p.shape().clone(), p.device().clone());
                p.set(&Tensor::from_vec(pv, shape.clone(), &dev)?)?;
                *m = Tensor::from_vec(mv, shape.clone(), &dev)?;
                *v = Tensor::from_vec(vv, shape, &dev)?;
                continue;
            }
            let next_m = ((&*m * beta1)? + (&g * (1.0 - beta1))?)?;
            let next_v = ((&*v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&next_m / bc1)?;
            let denom = ((&next_v / bc2)?.sqrt()? + eps)?;
            let update = ((m_hat / denom)? * lr)?;
            p.set(&(p.as_tensor().detach() - update)?)?;
            *m = next_m;
            *v = next_v;
        }
        Ok(())
    }

    /// The optimiser state as named tensors: `adam.m.<name>`, `adam.v.<name>` per parameter
    /// and `adam.step` (`[1]`, i64). Hyper-parameters are not included: the trainer's config
    /// and schedule own them.
    pub fn state(&self) -> Result<Vec<(String, Tensor)>> {
        let dev = match self.params.first() {
            Some((_, p)) => p.device().clone(),
            None => candle_core::Device::Cpu,
        };
        let mut out = Vec::with_capacity(2 * self.params.len() + 1);
        for ((name, _), (m, v)) in self.params.iter().zip(self.m.iter().zip(&self.v)) {
            out.push((m_key(name), m.clone()));
            out.push((v_key(name), v.clone()));
        }
        let step = i64::try_from(self.step)
            .map_err(|_| LearnerError::optimizer("Adam step count overflows i64"))?;
        out.push((STEP_KEY.to_string(), Tensor::new(&[step], &dev)?));
        Ok(out)
    }

    /// Restores a state produced by [`state`](Self::state) (e.g. read back from safetensors),
    /// for an optimiser over the same parameter names and shapes. Keys not starting with
    /// `adam.` are ignored, so a checkpoint may hold parameters and optimiser state together.
    pub fn load_state<'a, I>(&mut self, state: I) -> Result<()>
    where
        I: IntoIterator<Item = (&'a String, &'a Tensor)>,
    {
        let map: HashMap<&str, &Tensor> = state
            .into_iter()
            .filter(|(k, _)| k.starts_with("adam."))
            .map(|(k, t)| (k.as_str(), t))
            .collect();
        let missing = |key: &str| LearnerError::optimizer(format!("optimizer state lacks {key:?}"));
        let step = map.get(STEP_KEY).ok_or_else(|| missing(STEP_KEY))?;
        let step = step.flatten_all()?.to_dtype(DType::I64)?.to_vec1::<i64>()?;
        let step = match step.as_slice() {
            [s] if *s >= 0 => *s as u64,
            other => {
                return Err(LearnerError::shape(
                    STEP_KEY,
                    "one non-negative value",
                    format!("{other:?}"),
                ));
            }
        };
        let mut m = Vec::with_capacity(self.params.len());
        let mut v = Vec::with_capacity(self.params.len());
        for (name, p) in &self.params {
            for (key, dst) in [(m_key(name), &mut m), (v_key(name), &mut v)] {
                let t = map.get(key.as_str()).ok_or_else(|| missing(&key))?;
                if t.dims() != p.dims() {
                    return Err(LearnerError::shape(
                        key,
                        format!("{:?}", p.dims()),
                        format!("{:?}", t.dims()),
                    ));
                }
                dst.push(t.to_device(p.device())?.to_dtype(p.dtype())?.detach());
            }
        }
        let known = 2 * self.params.len() + 1;
        if map.len() != known {
            return Err(LearnerError::optimizer(format!(
                "optimizer state has {} adam.* entries, expected {known} for these parameters",
                map.len()
            )));
        }
        self.m = m;
        self.v = v;
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn quad_grads(vars: &[&Var]) -> GradStore {
        // loss = Σ θ², grad = 2θ
        let mut loss = vars[0].as_tensor().sqr().unwrap().sum_all().unwrap();
        for v in &vars[1..] {
            loss = (loss + v.as_tensor().sqr().unwrap().sum_all().unwrap()).unwrap();
        }
        loss.backward().unwrap()
    }

    /// python3: th, m, v = 1.0, 0, 0; lr, b1, b2, eps = 0.1, 0.9, 0.999, 1e-5
    /// for t in (1, 2): g = 2*th; m = b1*m + (1-b1)*g; v = b2*v + (1-b2)*g*g
    ///     th -= lr * (m/(1-b1**t)) / (math.sqrt(v/(1-b2**t)) + eps)
    /// -> t=1: th = 0.9000004999975, t=2: th = 0.8004132482111623
    #[test]
    fn two_steps_match_hand_computation() {
        let theta = Var::new(&[1.0f32], &Device::Cpu).unwrap();
        let cfg = AdamConfig {
            lr: 0.1,
            ..AdamConfig::default()
        };
        let mut opt = Adam::new(vec![("theta".into(), theta.clone())], cfg).unwrap();
        opt.step(&quad_grads(&[&theta])).unwrap();
        let t1 = theta.as_tensor().to_vec1::<f32>().unwrap()[0];
        assert!((f64::from(t1) - 0.9000004999975).abs() < 1e-6, "{t1}");
        opt.step(&quad_grads(&[&theta])).unwrap();
        let t2 = theta.as_tensor().to_vec1::<f32>().unwrap()[0];
        assert!((f64::from(t2) - 0.8004132482111623).abs() < 1e-6, "{t2}");
        assert_eq!(opt.step_count(), 2);
        opt.set_lr(0.05);
        assert_eq!(opt.lr(), 0.05);
    }

    /// The fused f32 pass agrees with the tensor-op form (taken for f64 parameters).
    #[test]
    fn fused_f32_step_matches_the_tensor_ops() {
        let dev = Device::Cpu;
        let init = [[1.0f64, -2.0, 0.0], [0.5, 3.0, -1e-3]];
        let a32 = Var::new(&init, &dev).unwrap();
        let a32 = Var::from_tensor(&a32.as_tensor().to_dtype(DType::F32).unwrap()).unwrap();
        let a64 = Var::new(&init, &dev).unwrap();
        let cfg = AdamConfig {
            lr: 0.05,
            ..AdamConfig::default()
        };
        let mut o32 = Adam::new(vec![("a".into(), a32.clone())], cfg).unwrap();
        let mut o64 = Adam::new(vec![("a".into(), a64.clone())], cfg).unwrap();
        for _ in 0..5 {
            o32.step(&quad_grads(&[&a32])).unwrap();
            o64.step(&quad_grads(&[&a64])).unwrap();
        }
        let x = a32.as_tensor().to_vec2::<f32>().unwrap();
        let y = a64.as_tensor().to_vec2::<f64>().unwrap();
        for (r, q) in x.iter().flatten().zip(y.iter().flatten()) {
            assert!((f64::from(*r) - q).abs() < 1e-5, "{r} vs {q}");
        }
    }

    #[test]
    fn state_round_trip_continues_identically() {
        let dev = Device::Cpu;
        let a = Var::new(&[[1.0f32, -2.0], [0.5, 3.0]], &dev).unwrap();
        let b = Var::new(&[0.25f32, -0.75, 2.0], &dev).unwrap();
        let named =
            |a: &Var, b: &Var| vec![("w".to_string(), a.clone()), ("b".to_string(), b.clone())];
        let mut opt = Adam::new(named(&a, &b), AdamConfig::default()).unwrap();
        for _ in 0..3 {
            opt.step(&quad_grads(&[&a, &b])).unwrap();
        }
        // Through safetensors bytes, as a checkpoint would.
        let state = opt.state().unwrap();
        let bytes =
            safetensors::tensor::serialize(state.iter().map(|(k, t)| (k.as_str(), t)), None)
                .unwrap();
        let loaded = candle_core::safetensors::load_buffer(&bytes, &dev).unwrap();

        let a2 = Var::from_tensor(&a.as_tensor().copy().unwrap()).unwrap();
        let b2 = Var::from_tensor(&b.as_tensor().copy().unwrap()).unwrap();
        let mut opt2 = Adam::new(named(&a2, &b2), AdamConfig::default()).unwrap();
        opt2.load_state(&loaded).unwrap();
        assert_eq!(opt2.step_count(), 3);
        for _ in 0..2 {
            opt.step(&quad_grads(&[&a, &b])).unwrap();
            opt2.step(&quad_grads(&[&a2, &b2])).unwrap();
        }
        assert_eq!(
            a.as_tensor().to_vec2::<f32>().unwrap(),
            a2.as_tensor().to_vec2::<f32>().unwrap()
        );
        assert_eq!(
            b.as_tensor().to_vec1::<f32>().unwrap(),
            b2.as_tensor().to_vec1::<f32>().unwrap()
        );

        // A fresh optimiser would diverge from the resumed one (the state matters).
        let a3 = Var::from_tensor(&a.as_tensor().copy().unwrap()).unwrap();
        let b3 = Var::from_tensor(&b.as_tensor().copy().unwrap()).unwrap();
        let mut opt3 = Adam::new(named(&a3, &b3), AdamConfig::default()).unwrap();
        opt.step(&quad_grads(&[&a, &b])).unwrap();
        opt3.step(&quad_grads(&[&a3, &b3])).unwrap();
        assert_ne!(
            a.as_tensor().to_vec2::<f32>().unwrap(),
            a3.as_tensor().to_vec2::<f32>().unwrap()
        );

        // Missing or mismatched entries are rejected.
        let mut partial = loaded.clone();
        partial.remove("adam.v.b");
        assert!(opt2.load_state(&partial).is_err());
        let mut wrong = loaded;
        wrong.insert(
            "adam.m.w".into(),
            Tensor::zeros(3, DType::F32, &dev).unwrap(),
        );
        assert!(opt2.load_state(&wrong).is_err());
        assert!(
            Adam::new(
                vec![("x".into(), a.clone()), ("x".into(), b)],
                AdamConfig::default()
            )
            .is_err()
        );
    }
}
