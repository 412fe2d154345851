//! A whole linear layer, `act(x · W + b)`, as one op with a fast backward pass.
//!
//! In candle, `x · W` then a broadcast `+ b` then `tanh` is three graph nodes, each with its
//! own output buffer, and in the backward pass every node's gradient is accumulated into a
//! freshly zeroed buffer before it is used; candle 0.11 also sums the bias gradient over the
//! batch axis with a per-element index loop (a quarter of a whole PPO update in a profile).
//! This op is one node: the forward pass adds the bias and applies `tanh` in place on the
//! matmul's output, and the backward pass computes `dz = dy ⊙ (1 − y²)`, `dW = xᵀ · dz`,
//! `db = Σ_M dz` (row by row) and `dx = dz · Wᵀ`, the last only when `x` needs a gradient (a
//! first layer's input is data, and candle's matmul would compute it anyway).

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Shape, Tensor};

fn contiguous<'a>(v: &'a [f32], l: &Layout) -> candle_core::Result<&'a [f32]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("linear op: non-contiguous input"),
    }
}

/// `x · W + b` (`tanh` of it when `tanh` is set) for `x` `[G, M, in]`, `W` `[G, in, out]`,
/// `b` `[G, 1, out]`.
struct Linear {
    tanh: bool,
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        if self.tanh { "linear-tanh" } else { "linear" }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (g, m, k) = l1.shape().dims3()?;
        let (g2, k2, n) = l2.shape().dims3()?;
        if g != g2 || k != k2 || l3.shape().dims() != [g, 1, n] {
            candle_core::bail!(
                "{}: {:?} · {:?} + {:?}",
                self.name(),
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let CpuStorage::F32(b) = s3 else {
            candle_core::bail!("{}: f32 only, got {:?}", self.name(), s3.dtype());
        };
        let b = contiguous(b, l3)?;
        let mut out = s1.matmul(s2, (g, m, n, k), l1, l2)?;
        let CpuStorage::F32(z) = &mut out else {
            candle_core::bail!("{}: f32 only, got {:?}", self.name(), s1.dtype());
        };
        for gi in 0..g {
            super::kernels::bias_rows(
                &mut z[gi * m * n..(gi + 1) * m * n],
                &b[gi * n..(gi + 1) * n],
                self.tanh,
            );
        }
        Ok((out, Shape::from((g, m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dz = if self.tanh {
            super::activation::tanh_grad(grad, res)?
        } else {
            grad.contiguous()?
        };
        let db = dz.apply_op1_no_bwd(&RowSum)?;
        let dw = x.transpose(1, 2)?.matmul(&dz)?;
        let dx = if x.track_op() {
            Some(dz.matmul(&w.transpose(1, 2)?)?)
        } else {
            None
        };
        Ok((dx, Some(dw), Some(db)))
    }
}

/// `[G, M, O] → [G, 1, O]`, the sum over `M`, in row order (no gradient: it is only used
/// inside a backward pass).
struct RowSum;

impl CustomOp1 for RowSum {
    fn name(&self) -> &'static str {
        "row-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(v) = s else {
            candle_core::bail!("row-sum: f32 only, got {:?}", s.dtype());
        };
        let (g, m, o) = l.shape().dims3()?;
        let v = contiguous(v, l)?;
        let mut out = vec![0f32; g * o];
        for gi in 0..g {
            super::kernels::row_sum_into(
                &mut out[gi * o..(gi + 1) * o],
                &v[gi * m * o..(gi + 1) * m * o],
            );
        }
        Ok((CpuStorage::F32(out), Shape::from((g, 1, o))))
    }
}

/// `act(x · W + b)` for `x` `[G, M, in]`, `W` `[G, in, out]`, `b` `[G, 1, out]`: one op for
/// contiguous f32 on the CPU, candle's own ops elsewhere.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, tanh: bool) -> candle_core::Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?
            .apply_op3(&w.contiguous()?, &b.contiguous()?, Linear { tanh })
    } else {
        let y = x.matmul(w)?.broadcast_add(b)?;
        if tanh { y.tanh() } else { Ok(y) }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn flat(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    fn close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (p, q) in a.iter().zip(b) {
            assert!((p - q).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }

    /// Output and every gradient match candle's matmul, broadcast add and tanh, for a data
    /// input (no input gradient) and a tracked one.
    #[test]
    fn matches_candle_matmul_add_and_tanh_with_gradients() {
        let x0 = crate::nets::test_randn(&[2, 5, 3], 1.0, 4);
        let w0 = crate::nets::test_randn(&[2, 3, 4], 1.0, 7);
        let b0 = crate::nets::test_randn(&[2, 1, 4], 1.0, 5);
        let up = crate::nets::test_randn(&[2, 5, 4], 1.0, 6);
        for tanh in [false, true] {
            for data in [false, true] {
                let run = |fused: bool| {
                    let (x, w, b) = (
                        Var::from_tensor(&x0).unwrap(),
                        Var::from_tensor(&w0).unwrap(),
                        Var::from_tensor(&b0).unwrap(),
                    );
                    let xin = if data {
                        x.as_tensor().detach()
                    } else {
                        x.as_tensor().clone()
                    };
                    let y = if fused {
                        linear(&xin, w.as_tensor(), b.as_tensor(), tanh).unwrap()
                    } else {
                        let z = xin
                            .matmul(w.as_tensor())
                            .unwrap()
                            .broadcast_add(b.as_tensor())
                            .unwrap();
                        if tanh { z.tanh().unwrap() } else { z }
                    };
                    let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
                    let gx = g.get(x.as_tensor()).map(flat);
                    (
                        flat(&y),
                        gx,
                        flat(g.get(w.as_tensor()).unwrap()),
                        flat(g.get(b.as_tensor()).unwrap()),
                    )
                };
                let (ours, want) = (run(true), run(false));
                close(&ours.0, &want.0);
                close(&ours.2, &want.2);
                close(&ours.3, &want.3);
                match (ours.1, want.1) {
                    (Some(a), Some(b)) => close(&a, &b),
                    (None, None) => assert!(data),
                    other => panic!("input gradient: {other:?} (data {data})"),
                }
            }
        }
    }
}
