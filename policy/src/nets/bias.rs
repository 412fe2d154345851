//! Bias addition (optionally fused with `tanh`) with a fast bias gradient.
//!
//! `y = x + b` with `x` `[G, M, O]` and `b` `[G, 1, O]` is a broadcast add in candle, whose
//! gradient for `b` is a sum over the batch axis `M`; candle 0.11 computes that with a
//! per-element index loop (a quarter of a whole PPO update in a profile). The first fix was to
//! ride the bias in the matmul as an extra input column of ones, which costs a copy of every
//! layer's input and weights in both passes. These ops instead add the bias in one pass over
//! contiguous memory and sum the gradient row by row; the `tanh` variant also saves the
//! separate activation op: `y = tanh(x + b)`, `dx = dy ⊙ (1 − y²)`, `db = Σ_M dx`.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor};

use super::activation::tanh_f32;

fn dims3(l: &Layout) -> candle_core::Result<(usize, usize, usize)> {
    l.shape().dims3()
}

fn contiguous<'a>(v: &'a [f32], l: &Layout) -> candle_core::Result<&'a [f32]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("bias op: non-contiguous input"),
    }
}

/// `x + b` (`tanh` of it when `tanh` is set).
struct Bias {
    tanh: bool,
}

impl CustomOp2 for Bias {
    fn name(&self) -> &'static str {
        if self.tanh { "bias-tanh" } else { "bias-add" }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), CpuStorage::F32(b)) = (s1, s2) else {
            candle_core::bail!("{}: f32 only, got {:?}", self.name(), s1.dtype());
        };
        let (g, m, o) = dims3(l1)?;
        if l2.shape().dims() != [g, 1, o] {
            candle_core::bail!(
                "{}: bias {:?} for input {:?}",
                self.name(),
                l2.shape(),
                l1.shape()
            );
        }
        let (x, b) = (contiguous(x, l1)?, contiguous(b, l2)?);
        let mut out = vec![0f32; x.len()];
        for gi in 0..g {
            let bias = &b[gi * o..(gi + 1) * o];
            let span = gi * m * o..(gi + 1) * m * o;
            for (dst, row) in out[span.clone()]
                .chunks_exact_mut(o)
                .zip(x[span].chunks_exact(o))
            {
                if self.tanh {
                    for ((y, a), c) in dst.iter_mut().zip(row).zip(bias) {
                        *y = tanh_f32(a + c);
                    }
                } else {
                    for ((y, a), c) in dst.iter_mut().zip(row).zip(bias) {
                        *y = a + c;
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = if self.tanh {
            super::activation::tanh_grad(grad, res)?
        } else {
            grad.clone()
        };
        let db = dx.contiguous()?.apply_op1_no_bwd(&RowSum)?;
        Ok((Some(dx), Some(db)))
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
        let (g, m, o) = dims3(l)?;
        let v = contiguous(v, l)?;
        let mut out = vec![0f32; g * o];
        for gi in 0..g {
            let acc = &mut out[gi * o..(gi + 1) * o];
            for row in v[gi * m * o..(gi + 1) * m * o].chunks_exact(o) {
                for (a, x) in acc.iter_mut().zip(row) {
                    *a += x;
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((g, 1, o))))
    }
}

fn apply(x: &Tensor, b: &Tensor, tanh: bool) -> candle_core::Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op2(&b.contiguous()?, Bias { tanh })
    } else {
        let y = x.broadcast_add(b)?;
        if tanh { y.tanh() } else { Ok(y) }
    }
}

/// `x + b` for `x` `[G, M, O]`, `b` `[G, 1, O]`.
pub fn bias_add(x: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    apply(x, b, false)
}

/// `tanh(x + b)` for `x` `[G, M, O]`, `b` `[G, 1, O]`.
pub fn bias_tanh(x: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    apply(x, b, true)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn matches_broadcast_add_and_tanh_with_gradients() {
        let dev = Device::Cpu;
        let x0 = crate::nets::test_randn(&[2, 5, 3], 1.0, 4);
        let b0 = crate::nets::test_randn(&[2, 1, 3], 1.0, 5);
        for tanh in [false, true] {
            let (x, b) = (
                Var::from_tensor(&x0).unwrap(),
                Var::from_tensor(&b0).unwrap(),
            );
            let w = crate::nets::test_randn(&[2, 5, 3], 1.0, 6);
            let ours = if tanh {
                bias_tanh(x.as_tensor(), b.as_tensor()).unwrap()
            } else {
                bias_add(x.as_tensor(), b.as_tensor()).unwrap()
            };
            let g = (&ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let (gx, gb) = (
                g.get(x.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
                g.get(b.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
            );
            let (x2, b2) = (
                Var::from_tensor(&x0).unwrap(),
                Var::from_tensor(&b0).unwrap(),
            );
            let mut reference = x2.as_tensor().broadcast_add(b2.as_tensor()).unwrap();
            if tanh {
                reference = reference.tanh().unwrap();
            }
            let g2 = (&reference * &w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let close = |a: &[f32], b: &[f32]| {
                assert_eq!(a.len(), b.len());
                for (p, q) in a.iter().zip(b) {
                    assert!((p - q).abs() < 1e-5, "{a:?} vs {b:?}");
                }
            };
            close(
                &ours.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                &reference.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            );
            close(
                &gx,
                &g2.get(x2.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
            );
            close(
                &gb,
                &g2.get(b2.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
            );
        }
        let _ = dev;
    }
}
