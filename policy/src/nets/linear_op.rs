//! A whole linear layer, `act(x · W + b)`, as one op with a fast backward pass.
//!
//! In candle, `x · W` then a broadcast `+ b` then `tanh` is three graph nodes, each with its
//! own output buffer, and in the backward pass every node's gradient is accumulated into a
//! freshly zeroed buffer before it is used; candle 0.11 also sums the bias gradient over the
//! batch axis with a per-element index loop, slow enough to dominate a small network's update.
//! This op is one node: the forward pass adds the bias and applies `tanh` in place on the
//! matmul's output, and the backward pass computes `dz = dy ⊙ (1 − y²)`, `dW = xᵀ · dz`,
//! `db = Σ_M dz` (row by row) and `dx = dz · Wᵀ`, the last only when `x` needs a gradient (a
//! first layer's input is data, and candle's matmul would compute it anyway).
//!
//! All three products go through [`matmul`]: the same gemm call that candle's CPU matmul
//! makes, with the same strides and threads (so the same bits), into an output buffer that
//! is not zero-filled first. gemm writes every element of a destination it is told not to
//! read; candle zero-fills it anyway, a memset per product that shows in profiles.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};

fn contiguous<'a>(v: &'a [f32], l: &Layout) -> candle_core::Result<&'a [f32]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("linear op: non-contiguous input"),
    }
}

/// `lhs · rhs` for `lhs` `[G, M, K]` and `rhs` `[G, K, N]` with any strides (a transposed
/// view included) into a new contiguous `[G, M, N]`, exactly as candle 0.11's CPU matmul calls
/// gemm (per group, `alpha = 0`, `beta = 1`, rayon threads when candle would use them), but
/// without zero-filling the output first.
#[allow(unsafe_code)]
fn matmul(
    lhs: &[f32],
    ll: &Layout,
    rhs: &[f32],
    rl: &Layout,
) -> candle_core::Result<(Vec<f32>, Shape)> {
    let (g, m, k) = ll.shape().dims3()?;
    let (g2, k2, n) = rl.shape().dims3()?;
    if g != g2 || k != k2 {
        candle_core::bail!("matmul: {:?} · {:?}", ll.shape(), rl.shape());
    }
    let (ls, rs) = (ll.stride(), rl.stride());
    // The last element each operand's strides reach, so every read below is in bounds.
    let reach = |dims: [usize; 3], st: &[usize], start: usize| {
        start
            + dims
                .iter()
                .zip(st)
                .map(|(d, s)| d.saturating_sub(1) * s)
                .sum::<usize>()
    };
    if g * m * k > 0 && reach([g, m, k], ls, ll.start_offset()) >= lhs.len()
        || g * k * n > 0 && reach([g, k, n], rs, rl.start_offset()) >= rhs.len()
    {
        candle_core::bail!("matmul: a layout reaches past its storage");
    }
    // candle's thread count, read once: candle's own matmul reads `RAYON_NUM_THREADS` from the
    // environment on every call (a lock and a scan of the environment), and the process sets
    // it once at start-up.
    static THREADS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let parallelism = match *THREADS.get_or_init(candle_core::utils::get_num_threads) {
        t if t > 1 => gemm::Parallelism::Rayon(t),
        _ => gemm::Parallelism::None,
    };
    let len = g * m * n;
    let mut out: Vec<f32> = Vec::with_capacity(len);
    let dst = out.spare_capacity_mut().as_mut_ptr().cast::<f32>();
    for gi in 0..g {
        // SAFETY: the operands' strided extents were checked against their storage above;
        // group `gi` writes its own `m × n` block of the `len` reserved slots. With
        // `read_dst = false` gemm never reads the destination, and when `k = 0` it writes
        // zeros, so every slot is written.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                dst.add(gi * m * n),
                1,
                n as isize,
                false,
                lhs.as_ptr().add(ll.start_offset() + gi * ls[0]),
                ls[2] as isize,
                ls[1] as isize,
                rhs.as_ptr().add(rl.start_offset() + gi * rs[0]),
                rs[2] as isize,
                rs[1] as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                parallelism,
            );
        }
    }
    // SAFETY: every one of the `len` slots was written above.
    unsafe { out.set_len(len) };
    Ok((out, Shape::from((g, m, n))))
}

fn f32s<'a>(s: &'a CpuStorage, what: &str) -> candle_core::Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => Ok(v),
        other => candle_core::bail!("{what}: f32 only, got {:?}", other.dtype()),
    }
}

/// [`matmul`] as a graph op without a gradient (it is only used inside a backward pass).
struct MatMul;

impl CustomOp2 for MatMul {
    fn name(&self) -> &'static str {
        "matmul-unfilled"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (v, shape) = matmul(f32s(s1, "matmul")?, l1, f32s(s2, "matmul")?, l2)?;
        Ok((CpuStorage::F32(v), shape))
    }
}

/// `a · b` for 3-D f32 tensors on the CPU, strided views included.
fn matmul_no_grad(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    a.apply_op2_no_bwd(b, &MatMul)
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
        let b = contiguous(f32s(s3, self.name())?, l3)?;
        let (mut z, shape) = matmul(f32s(s1, self.name())?, l1, f32s(s2, self.name())?, l2)?;
        for gi in 0..g {
            super::kernels::bias_rows(
                &mut z[gi * m * n..(gi + 1) * m * n],
                &b[gi * n..(gi + 1) * n],
                self.tanh,
            );
        }
        Ok((CpuStorage::F32(z), shape))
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
        let dw = matmul_no_grad(&x.transpose(1, 2)?, &dz)?;
        let dx = if x.track_op() {
            Some(matmul_no_grad(&dz, &w.transpose(1, 2)?)?)
        } else {
            None
        };
        Ok((dx, Some(dw), Some(db)))
    }
}

/// `[G, M, O] → [G, 1, O]`, the sum over `M`, in row order from zero: the order of candle's own
/// reduction over a middle axis, so the same bits, without its per-element index arithmetic.
/// Its gradient broadcasts the output's back over `M`.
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

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.broadcast_as(arg.shape())?.contiguous()?))
    }
}

/// `[G, M, O] → [G, 1, O]`, the sum over the middle axis (one op for f32 on the CPU, candle's
/// `sum_keepdim` elsewhere), differentiable.
pub fn row_sum(x: &Tensor) -> candle_core::Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(RowSum)
    } else {
        x.sum_keepdim(1)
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

    /// `row_sum` gives candle's `sum_keepdim(1)` bit for bit, and its gradient is the output's
    /// broadcast back over the summed axis.
    #[test]
    fn row_sum_gives_candles_bits_and_broadcasts_its_gradient() {
        for (g, m, o) in [(1, 1, 1), (3, 7, 5), (40, 3, 32)] {
            let x = Var::from_tensor(&crate::nets::test_randn(&[g, m, o], 3.0, 5)).unwrap();
            let got = row_sum(x.as_tensor()).unwrap();
            let want = x.as_tensor().sum_keepdim(1).unwrap();
            assert_eq!(got.dims(), [g, 1, o]);
            let bits = |t: &Tensor| flat(t).iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want));
            let w = crate::nets::test_randn(&[g, 1, o], 1.0, 6);
            let grad = |y: &Tensor| {
                let gs = y.mul(&w).unwrap().sum_all().unwrap().backward().unwrap();
                flat(gs.get(x.as_tensor()).unwrap())
            };
            let gw = flat(&w.broadcast_as((g, m, o)).unwrap().contiguous().unwrap());
            assert_eq!(grad(&got), gw);
            assert_eq!(grad(&want), gw);
        }
    }

    /// The unfilled matmul gives candle's exact bits, for plain and transposed operands and
    /// for a larger shape that takes gemm's blocked path.
    #[test]
    fn matmul_gives_candles_bits_for_plain_and_transposed_views() {
        for (g, m, k, n) in [(2, 5, 3, 4), (1, 300, 67, 70), (3, 1, 1, 1)] {
            let a = crate::nets::test_randn(&[g, m, k], 1.0, 11);
            let b = crate::nets::test_randn(&[g, k, n], 1.0, 12);
            let at = crate::nets::test_randn(&[g, k, m], 1.0, 13);
            let bt = crate::nets::test_randn(&[g, n, k], 1.0, 14);
            let cases = [
                (a.clone(), b.clone()),
                (at.transpose(1, 2).unwrap(), b.clone()),
                (a.clone(), bt.transpose(1, 2).unwrap()),
                (at.transpose(1, 2).unwrap(), bt.transpose(1, 2).unwrap()),
            ];
            for (x, y) in cases {
                let ours = flat(&matmul_no_grad(&x, &y).unwrap());
                let want = flat(&x.matmul(&y).unwrap());
                let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&ours), bits(&want), "{g}x{m}x{k}x{n}");
            }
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
