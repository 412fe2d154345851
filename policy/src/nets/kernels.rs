//! The elementwise loops of the custom ops, compiled once per x86 vector width.
//!
//! The release build targets baseline x86-64 (SSE2, 4 lanes), which a static binary for any
//! x86-64 machine needs. These loops are the hot part of the networks outside the matmuls
//! (the bias-`tanh` pass runs over every hidden activation, forward and backward), so each is
//! also compiled for AVX2 and AVX-512 and the widest the CPU has is picked at run time
//! (`multiversion`). The maths is the same in every version: plain multiplies and adds in the
//! same order, no fused multiply-add, so every version gives bit-identical results.

use multiversion::multiversion;

use super::activation::tanh_f32;

/// `z[r] += bias` (then `tanh` of it) in place, for each row `r` of `bias.len()` values.
#[multiversion(targets = "simd")]
pub fn bias_rows(z: &mut [f32], bias: &[f32], tanh: bool) {
    let o = bias.len();
    if tanh {
        for row in z.chunks_exact_mut(o) {
            for (y, c) in row.iter_mut().zip(bias) {
                *y = tanh_f32(*y + c);
            }
        }
    } else {
        for row in z.chunks_exact_mut(o) {
            for (y, c) in row.iter_mut().zip(bias) {
                *y += c;
            }
        }
    }
}

/// `acc += Σ_r v[r]` over the rows of `acc.len()` values, in row order.
#[multiversion(targets = "simd")]
pub fn row_sum_into(acc: &mut [f32], v: &[f32]) {
    for row in v.chunks_exact(acc.len()) {
        for (a, x) in acc.iter_mut().zip(row) {
            *a += x;
        }
    }
}

/// `g ⊙ (1 − y²)`, as a new vector (`g` and `y` have the same length). Collecting an exact-size
/// iterator writes each slot once: no zero-fill first (candle's own ops zero-fill their
/// outputs).
#[multiversion(targets = "simd")]
pub fn tanh_grad(g: &[f32], y: &[f32]) -> Vec<f32> {
    assert_eq!(g.len(), y.len(), "tanh-grad lengths");
    g.iter().zip(y).map(|(g, y)| g * (1.0 - y * y)).collect()
}

/// `tanh(x)`, as a new vector.
#[multiversion(targets = "simd")]
pub fn tanh(x: &[f32]) -> Vec<f32> {
    x.iter().map(|x| tanh_f32(*x)).collect()
}

/// `clamp((x[r] − mean) · inv_std, −clip, clip)` for each row `r` of `mean.len()` values, as a
/// new vector (`x` holds whole rows), written into unfilled memory: rows have no exact-size
/// iterator to collect.
#[multiversion(targets = "simd")]
#[allow(unsafe_code)]
pub fn normalize_rows(x: &[f32], mean: &[f32], inv_std: &[f32], clip: f32) -> Vec<f32> {
    let k = mean.len();
    assert!(
        k > 0 && x.len().is_multiple_of(k) && inv_std.len() == k,
        "normalize shapes"
    );
    let mut out = Vec::with_capacity(x.len());
    let slots = &mut out.spare_capacity_mut()[..x.len()];
    for (dst, row) in slots.chunks_exact_mut(k).zip(x.chunks_exact(k)) {
        for (((y, v), mu), s) in dst.iter_mut().zip(row).zip(mean).zip(inv_std) {
            y.write(((v - mu) * s).clamp(-clip, clip));
        }
    }
    // SAFETY: `x.len()` is a multiple of `k` (asserted), so the rows of `k` slots cover all
    // `x.len()` of them, and each row's zip writes all `k` (`row`, `mean` and `inv_std` each
    // have `k` values).
    unsafe { out.set_len(x.len()) };
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Every version the CPU can run gives the scalar loop's exact bits.
    #[test]
    fn dispatched_kernels_match_the_plain_loops_bit_for_bit() {
        let n = 7 * 67; // rows of 67: a width no vector length divides
        let x: Vec<f32> = (0..n)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.173)
            .collect();
        let b: Vec<f32> = (0..67).map(|i| (i as f32 - 30.0) * 0.05).collect();
        for tanh in [false, true] {
            let mut got = x.clone();
            bias_rows(&mut got, &b, tanh);
            for (i, g) in got.iter().enumerate() {
                let z = x[i] + b[i % 67];
                let want = if tanh { tanh_f32(z) } else { z };
                assert_eq!(g.to_bits(), want.to_bits(), "tanh {tanh}, element {i}");
            }
        }
        let mut acc = vec![1f32; 67];
        row_sum_into(&mut acc, &x);
        for (j, a) in acc.iter().enumerate() {
            let mut want = 1f32;
            for r in 0..7 {
                want += x[r * 67 + j];
            }
            assert_eq!(a.to_bits(), want.to_bits());
        }
        let out = tanh_grad(&x, &b.repeat(7));
        for i in 0..n {
            let y = b[i % 67];
            assert_eq!(out[i].to_bits(), (x[i] * (1.0 - y * y)).to_bits());
        }
        let out = tanh(&x);
        for i in 0..n {
            assert_eq!(out[i].to_bits(), tanh_f32(x[i]).to_bits());
        }
        let inv: Vec<f32> = b.iter().map(|v| 1.0 + v.abs()).collect();
        let out = normalize_rows(&x, &b, &inv, 5.0);
        for i in 0..n {
            let want = ((x[i] - b[i % 67]) * inv[i % 67]).clamp(-5.0, 5.0);
            assert_eq!(out[i].to_bits(), want.to_bits());
        }
    }
}
