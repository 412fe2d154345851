//! The networks as ONNX nodes: grouped linear layers, MLPs, the entity encoder, the graph
//! layer, the trunk, observation normalisation and the distribution heads, each written to
//! compute what its candle counterpart computes, in the same order where the order changes
//! the bits (the Beta's `1 + softplus` in f64, the mode's branch, the affine map to the
//! bounds).
//!
//! Values are laid out `[B, N, ...]` (batch, robot, features). Parameters with one set per
//! robot (`G = N`) multiply through `MatMul`'s broadcasting over the robot axis, so no
//! transposes are needed.

use candle_core::{DType, Tensor};

use super::graph::{Builder, TO_F32, TO_F64};
use crate::dist::DistKind;
use crate::error::Result;
use crate::model::{Actor, ObsNorm, Trunk};
use crate::nets::entity::EntityEncoder;
use crate::nets::{GraphLayer, GroupedLinear, Mlp};

/// A tensor's values, row-major.
pub(crate) fn host(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?)
}

/// `x` `[B, N, in]` (`rank` 3) or `[B, N, M, in]` (`rank` 4) → the same with `out`, plus
/// `tanh` when asked (the fused op's activation).
fn linear(b: &mut Builder, l: &GroupedLinear, x: &str, rank: usize, tanh: bool) -> Result<String> {
    let c = *l.config();
    let (g, i, o) = (c.groups, c.in_dim, c.out_dim);
    let (w, bias) = (host(l.weight())?, host(l.bias())?);
    let y = if g == 1 {
        // Weights are `[in, out]` (x · W), not torch's `[out, in]`.
        let w = b.f32s("weight", &[i, o], &w);
        let bb = b.f32s("bias", &[o], &bias);
        let m = b.matmul(x, &w);
        b.add(&m, &bb)
    } else {
        // `[B, N, M, in] · [N, in, out]`: MatMul broadcasts the batch axes `[B, N]` against
        // `[N]`, so robot n's rows meet robot n's weights.
        let w = b.f32s("weight", &[g, i, o], &w);
        let bb = b.f32s("bias", &[g, 1, o], &bias);
        if rank == 3 {
            let x4 = b.unsqueeze(x, &[2]);
            let m = b.matmul(&x4, &w);
            let y = b.add(&m, &bb);
            b.squeeze(&y, &[2])
        } else {
            let m = b.matmul(x, &w);
            b.add(&m, &bb)
        }
    };
    Ok(if tanh { b.unary("Tanh", &y) } else { y })
}

/// `Linear → tanh → … → Linear`.
fn mlp(b: &mut Builder, m: &Mlp, x: &str, rank: usize) -> Result<String> {
    let layers = m.layers();
    let mut h = x.to_string();
    for (k, l) in layers.iter().enumerate() {
        h = linear(b, l, &h, rank, k + 1 < layers.len())?;
    }
    Ok(h)
}

/// The entity encoder on `x` `[B, N, obs_dim]` (normalised) → `[B, N, d · 3]`.
fn entity(b: &mut Builder, e: &EntityEncoder, x: &str) -> Result<String> {
    let s = &e.cfg.obs;
    let od = e.cfg.obs_dim;
    let own = b.slice(x, 2, 0, s.own);
    let own = if s.tail > 0 {
        let tail = b.slice(x, 2, od - s.tail, od);
        b.concat(&[&own, &tail], 2)
    } else {
        own
    };
    let h_own = mlp(b, &e.own, &own, 3)?;
    let h_own = b.unary("Tanh", &h_own);
    let mut parts = vec![h_own.clone()];
    for k in &e.kinds {
        let Some(k) = k else {
            // A kind the observation lacks pools to zeros.
            parts.push(b.mul_scalar(&h_own, 0.0));
            continue;
        };
        let tokens = b.slice(x, 2, k.offset, k.offset + k.count * k.width);
        let tokens = b.reshape(&tokens, &[0, 0, k.count as i64, k.width as i64]);
        let m = b.pick(&tokens, 3, k.mask);
        let half = b.scalar(0.5);
        let m = b.cmp("GreaterOrEqual", &m, &half);
        let m = b.as_f32(&m); // [B, N, K, 1]
        let emb = linear(b, &k.token, &tokens, 4, true)?; // [B, N, K, d]
        let masked = b.mul(&emb, &m);
        let summed = b.reduce_sum(&masked, &[2], false); // [B, N, d]
        let count = b.reduce_sum(&m, &[2], false); // [B, N, 1]
        let one = b.scalar(1.0);
        let count = b.op("Max", &[&count, &one], vec![]);
        parts.push(b.div(&summed, &count));
    }
    let refs: Vec<&str> = parts.iter().map(String::as_str).collect();
    Ok(b.concat(&refs, 2))
}

/// Zeros `[B, N, k]` shaped after `like` `[B, N, ...]` (finite values).
pub(crate) fn zeros_like_bn(b: &mut Builder, like: &str, rank: usize, k: usize) -> String {
    let axes: Vec<i64> = (2..rank as i64).collect();
    let mut z = like.to_string();
    if !axes.is_empty() {
        z = b.reduce_sum(&z, &axes, false);
    }
    let z = b.unsqueeze(&z, &[2]); // [B, N, 1]
    let z = b.mul_scalar(&z, 0.0);
    let zeros = b.f32s("zeros", &[k], &vec![0.0; k]);
    b.add(&z, &zeros)
}

/// One round of message passing on `h` `[B, N, d]` with raw `pos`, `vel` `[B, N, 2]`.
fn graph_layer(
    b: &mut Builder,
    gl: &GraphLayer,
    h: &str,
    pos: &str,
    vel: &str,
    radius: Option<f32>,
    n: usize,
) -> Result<String> {
    let cfg = gl.config();
    let d = cfg.embed_dim;
    let agg = if n > 1 {
        // The N·(N−1) edges, receiver major, sender j ≠ i: the candle layer's order.
        let (recv, send): (Vec<i64>, Vec<i64>) = (0..n as i64)
            .flat_map(|i| (0..n as i64).filter(move |&j| j != i).map(move |j| (i, j)))
            .unzip();
        let e = recv.len();
        let rel = |b: &mut Builder, x: &str| {
            let xs = b.gather_const(x, &send, &[e], 1);
            let xr = b.gather_const(x, &recv, &[e], 1);
            b.sub(&xs, &xr)
        };
        let dp = rel(b, pos);
        let dv = rel(b, vel);
        let sq = b.square(&dp);
        let dist = b.reduce_sum(&sq, &[2], true);
        let dist = b.unary("Sqrt", &dist); // [B, E, 1]
        let hj = b.gather_const(h, &send, &[e], 1);
        let msg_in = b.concat(&[&hj, &dp, &dist, &dv], 2);
        let msg_in = b.reshape(
            &msg_in,
            &[
                -1,
                n as i64,
                (n - 1) as i64,
                (d + crate::nets::gnn::EDGE_DIM) as i64,
            ],
        );
        let mut m = mlp(b, gl.msg(), &msg_in, 4)?; // [B, N, N−1, k]
        if let Some(r) = radius {
            let rr = b.scalar(r);
            let near = b.cmp("LessOrEqual", &dist, &rr);
            let near = b.as_f32(&near);
            let near = b.reshape(&near, &[-1, n as i64, (n - 1) as i64, 1]);
            m = b.mul(&m, &near);
        }
        b.reduce_sum(&m, &[2], false)
    } else {
        zeros_like_bn(b, h, 3, cfg.msg_dim)
    };
    let upd_in = b.concat(&[h, &agg], 2);
    linear(b, gl.upd(), &upd_in, 3, true)
}

/// The trunk on normalised `x` `[B, N, obs]`, with `extra` features and raw `pos`, `vel`.
pub(crate) fn trunk(
    b: &mut Builder,
    t: &Trunk,
    x: &str,
    extra: Option<&str>,
    pos: &str,
    vel: &str,
    n: usize,
) -> Result<String> {
    let mut xg = match &t.encoder {
        Some(e) => entity(b, e, x)?,
        None => x.to_string(),
    };
    if let Some(extra) = extra {
        xg = b.concat(&[&xg, extra], 2);
    }
    let y = mlp(b, &t.mlp, &xg, 3)?;
    match &t.graph {
        None => Ok(y),
        Some((graph, head)) => {
            let h = b.unary("Tanh", &y);
            let m = graph_layer(b, graph, &h, pos, vel, t.comm_radius, n)?;
            let z = b.concat(&[&h, &m], 2);
            mlp(b, head, &z, 3)
        }
    }
}

/// `clamp((x − mean) · inv_std, ±CLIP)`.
fn normalise(b: &mut Builder, norm: &ObsNorm, x: &str, dim: usize) -> Result<String> {
    let mean = b.f32s("obs_norm_mean", &[dim], &host(&norm.mean)?);
    let inv = b.f32s("obs_norm_inv_std", &[dim], &host(&norm.inv_std)?);
    let c = b.sub(x, &mean);
    let s = b.mul(&c, &inv);
    let clip = crate::obs_norm::CLIP as f32;
    Ok(b.clip(&s, -clip, clip))
}

/// The distribution's parameters and the deterministic action.
pub(crate) struct Head {
    /// `("mean", "log_std")` or `("alpha", "beta")` with their values `[B, N, A]`.
    pub params: [(&'static str, String); 2],
    /// `[B, N, A]`, as `Policy.Act` returns it.
    pub action: String,
}

/// The actor on its input `x` `[B, N, obs_dim]` (the scenario's observation, or the low
/// level's egocentric one).
pub(crate) fn actor(b: &mut Builder, a: &Actor, x: &str) -> Result<Head> {
    let spec = &a.spec;
    let n = spec.agents;
    let pos = b.slice(x, 2, spec.pos_offset, spec.pos_offset + 2);
    let vel = b.slice(x, 2, spec.vel_offset, spec.vel_offset + 2);
    let extra = if a.agent_id {
        // A one-hot robot id per row: zeros shaped [B, N, 1] plus the identity [N, N].
        let z = zeros_like_bn(b, &pos, 3, 1);
        let mut eye = vec![0f32; n * n];
        for i in 0..n {
            eye[i * n + i] = 1.0;
        }
        let eye = b.f32s("agent_id", &[n, n], &eye);
        Some(b.add(&z, &eye))
    } else {
        None
    };
    let xn = match &a.norm {
        Some(norm) => normalise(b, norm, x, spec.obs_dim)?,
        None => x.to_string(),
    };
    b.scope("trunk");
    let head = trunk(b, &a.trunk, &xn, extra.as_deref(), &pos, &vel, n)?;
    b.scope("head");
    let ad = spec.action_dim;
    match a.dist {
        DistKind::Normal => {
            let ls = a
                .log_std
                .as_ref()
                .map(host)
                .transpose()?
                .unwrap_or_default();
            // The policy's cap, applied here once: a constant of the graph.
            let capped: Vec<f32> = ls.iter().map(|&v| v.min(a.max_log_std)).collect();
            let ls = b.f32s("log_std", &[ad], &capped);
            let zero = b.mul_scalar(&head, 0.0);
            let log_std = b.add(&zero, &ls);
            Ok(Head {
                params: [("mean", head.clone()), ("log_std", log_std)],
                // The mode is the mean, unclipped: the environment clips.
                action: head,
            })
        }
        DistKind::Beta => {
            let ha = b.slice(&head, 2, 0, ad);
            let hb = b.slice(&head, 2, ad, 2 * ad);
            let alpha = one_plus_softplus(b, &ha);
            let beta = one_plus_softplus(b, &hb);
            let apb = b.add(&alpha, &beta);
            let denom = b.add_scalar(&apb, -2.0);
            let eps = b.scalar(1e-6_f64 as f32);
            let ok = b.cmp("GreaterOrEqual", &denom, &eps);
            let am1 = b.add_scalar(&alpha, -1.0);
            let mode = b.div(&am1, &denom);
            let mean = b.div(&alpha, &apb);
            let x01 = b.where_(&ok, &mode, &mean);
            let scale: Vec<f32> = spec
                .high
                .iter()
                .zip(&spec.low)
                .map(|(h, l)| h - l)
                .collect();
            let scale = b.f32s("action_scale", &[ad], &scale);
            let low = b.f32s("action_low", &[ad], &spec.low);
            let scaled = b.mul(&x01, &scale);
            let action = b.add(&scaled, &low);
            Ok(Head {
                params: [("alpha", alpha), ("beta", beta)],
                action,
            })
        }
    }
}

/// `1 + softplus(h)` computed in f64 and rounded to f32, as the host path does
/// (`1 + max(h, 0) + ln(1 + exp(−|h|))`).
fn one_plus_softplus(b: &mut Builder, h: &str) -> String {
    let h = b.cast(h, TO_F64);
    let r = b.unary("Relu", &h);
    let a = b.unary("Abs", &h);
    let na = b.unary("Neg", &a);
    let e = b.unary("Exp", &na);
    let one = b.scalar_f64(1.0);
    let e1 = b.add(&e, &one);
    let l = b.unary("Log", &e1);
    let s = b.add(&one, &r);
    let s = b.add(&s, &l);
    b.cast(&s, TO_F32)
}
