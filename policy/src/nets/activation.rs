//! A fast, differentiable `tanh`.
//!
//! candle's CPU `tanh` calls glibc's scalar `tanhf` (through `expm1f`), which dominated a PPO
//! training step's profile for this project's small networks. This op evaluates the
//! same rational approximation Eigen (and so TensorFlow) uses for f32 `tanh`
//! (`generic_fast_tanh_float`: a 13/6-degree odd/even polynomial ratio on [-7.9, 7.9]), which
//! is accurate to a few ulp and compiles to straight-line FMA code. The backward pass reuses the
//! forward result: d tanh(x)/dx = 1 − tanh(x)².

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};

/// Eigen's f32 rational tanh.
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619_3e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_672e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_6e-3;
    const B4: f32 = 1.185_347_1e-4;
    const B6: f32 = 1.198_258_4e-6;
    // Branch-free (a select at the end), so loops over slices vectorise.
    let tiny = x.abs() < 4e-4;
    let x0 = x;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = x2 * A13 + A11;
    p = p * x2 + A9;
    p = p * x2 + A7;
    p = p * x2 + A5;
    p = p * x2 + A3;
    p = p * x2 + A1;
    p *= x;
    let mut q = x2 * B6 + B4;
    q = q * x2 + B2;
    q = q * x2 + B0;
    if tiny { x0 } else { p / q }
}

/// `dy ⊙ (1 − y²)`: the gradient of `tanh` from its output `y`, in one pass.
pub(crate) struct TanhGrad;

impl candle_core::CustomOp2 for TanhGrad {
    fn name(&self) -> &'static str {
        "tanh-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(g), CpuStorage::F32(y)) = (s1, s2) else {
            candle_core::bail!("tanh-grad: f32 only");
        };
        let (Some((a, b)), Some((c, d))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            candle_core::bail!("tanh-grad: non-contiguous input");
        };
        let (g, y) = (&g[a..b], &y[c..d]);
        if g.len() != y.len() {
            candle_core::bail!("tanh-grad: {} vs {} elements", g.len(), y.len());
        }
        Ok((
            CpuStorage::F32(super::kernels::tanh_grad(g, y)),
            l1.shape().clone(),
        ))
    }
}

/// `grad ⊙ (1 − y²)` for `y = tanh(x)` (one fused pass for contiguous f32 on the CPU).
pub(crate) fn tanh_grad(grad: &Tensor, y: &Tensor) -> candle_core::Result<Tensor> {
    if grad.device().is_cpu() && grad.dtype() == candle_core::DType::F32 {
        grad.contiguous()?
            .apply_op2_no_bwd(&y.contiguous()?, &TanhGrad)
    } else {
        grad.mul(&y.sqr()?.affine(-1.0, 1.0)?)
    }
}

struct FastTanh;

impl CustomOp1 for FastTanh {
    fn name(&self) -> &'static str {
        "fast-tanh"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        use candle_core::cpu_backend::unary_map;
        let out = match storage {
            CpuStorage::F32(v) => CpuStorage::F32(match layout.contiguous_offsets() {
                Some((a, b)) => super::kernels::tanh(&v[a..b]),
                None => unary_map(v, layout, tanh_f32),
            }),
            CpuStorage::F64(v) => CpuStorage::F64(unary_map(v, layout, f64::tanh)),
            other => candle_core::bail!("fast-tanh: unsupported dtype {:?}", other.dtype()),
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(tanh_grad(grad_res, res)?))
    }
}

/// `tanh(x)`, fast on the CPU; falls back to candle's own op on other devices.
pub fn tanh(x: &Tensor) -> candle_core::Result<Tensor> {
    if x.device().is_cpu() {
        x.apply_op1(FastTanh)
    } else {
        x.tanh()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn matches_libm_to_a_few_ulp() {
        let mut worst = 0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 5e-5;
            let err = (tanh_f32(x) as f64 - (x as f64).tanh()).abs();
            worst = worst.max(err);
        }
        for x in [-50.0f32, -9.0, 9.0, 50.0] {
            assert!((tanh_f32(x) as f64 - (x as f64).tanh()).abs() < 1e-6);
        }
        assert!(worst < 1e-6, "max abs error {worst}");
    }

    #[test]
    fn gradient_is_one_minus_tanh_squared() {
        let x = Var::new(&[-2.0f32, -0.3, 0.0, 0.7, 3.0], &Device::Cpu).unwrap();
        let y = tanh(x.as_tensor()).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let got = g.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for (xi, gi) in [-2.0f32, -0.3, 0.0, 0.7, 3.0].iter().zip(got) {
            let want = 1.0 - xi.tanh().powi(2);
            assert!((gi - want).abs() < 1e-6, "{xi}: {gi} vs {want}");
        }
        // Strided input (a transpose) goes through the layout-aware path.
        let m = Tensor::new(&[[0.1f32, 0.2], [0.3, 0.4]], &Device::Cpu)
            .unwrap()
            .t()
            .unwrap();
        let want = m
            .tanh()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let got = tanh(&m)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (a, b) in want.iter().zip(got) {
            assert!((a - b).abs() < 1e-6);
        }
    }
}
