//! Graph message-passing layer for GPPO / HetGPPO.
//!
//! Bettini, Shankar & Prorok 2023, "Heterogeneous multi-robot reinforcement learning"
//! (HetGPPO): each robot is a node; robots within communication range exchange messages
//! computed from the sender's embedding and *relative* edge features, aggregate them by sum,
//! and update their own embedding. With one shared parameter set this is GPPO; with one set
//! per (receiving) robot it is the heterogeneous variant, which lets robots specialise while
//! still communicating.
//!
//! Only relative quantities enter the messages (`p_j − p_i`, `|p_j − p_i|`, `v_j − v_i`), so
//! the layer is invariant to translating the whole scene, which is what lets a policy trained
//! in one part of the arena generalise to another.

use candle_core::{D, Tensor};
use candle_nn::VarBuilder;

use super::linear::{GroupedLinear, GroupedLinearConfig};
use super::mlp::{Mlp, MlpConfig};
use crate::error::{PolicyError, Result};

/// Number of edge features: `p_j − p_i` (2), `|p_j − p_i|` (1), `v_j − v_i` (2).
pub const EDGE_DIM: usize = 5;

/// Architecture of a [`GraphLayer`].
#[derive(Debug, Clone, PartialEq)]
pub struct GraphLayerConfig {
    /// 1 = parameters shared by all robots (GPPO; any number of robots at forward time);
    /// N = one parameter set per receiving robot (HetGPPO; forward needs exactly N robots).
    pub groups: usize,
    /// Width `d` of the input node embeddings `h`.
    pub embed_dim: usize,
    /// Hidden widths of the message MLP.
    pub msg_hidden: Vec<usize>,
    /// Width of each message.
    pub msg_dim: usize,
    /// Width of the output embedding.
    pub out_dim: usize,
    pub seed: u64,
}

/// One round of message passing:
/// `m_ij = MLP_msg([h_j, p_j − p_i, |p_j − p_i|, v_j − v_i])`,
/// `agg_i = Σ_{j ≠ i, |p_j − p_i| ≤ r} m_ij` (zeros when robot `i` has no neighbour),
/// `h'_i = tanh(W_upd [h_i, agg_i] + b)`.
///
/// Sum aggregation (not mean) keeps the number of neighbours visible to the receiver, as in
/// HetGPPO. Parameters are indexed by the *receiving* robot `i` when `groups = N`. Variables:
/// `<prefix>.msg.l*.{weight,bias}` and `<prefix>.upd.{weight,bias}`.
#[derive(Debug, Clone)]
pub struct GraphLayer {
    msg: Mlp,
    upd: GroupedLinear,
    cfg: GraphLayerConfig,
}

impl GraphLayer {
    /// Builds (or fetches) the layer's variables under `vb`.
    pub fn new(vb: VarBuilder, cfg: &GraphLayerConfig) -> Result<Self> {
        let msg_cfg = MlpConfig {
            groups: cfg.groups,
            in_dim: cfg.embed_dim + EDGE_DIM,
            hidden: cfg.msg_hidden.clone(),
            out_dim: cfg.msg_dim,
            hidden_gain: std::f64::consts::SQRT_2,
            out_gain: 1.0,
            seed: cfg.seed,
        };
        let msg = Mlp::new(vb.pp("msg"), &msg_cfg)?;
        let upd = GroupedLinear::new(
            vb.pp("upd"),
            GroupedLinearConfig {
                groups: cfg.groups,
                in_dim: cfg.embed_dim + cfg.msg_dim,
                out_dim: cfg.out_dim,
                gain: std::f64::consts::SQRT_2,
                seed: cfg.seed,
            },
        )?;
        Ok(Self {
            msg,
            upd,
            cfg: cfg.clone(),
        })
    }

    /// The message MLP.
    pub fn msg(&self) -> &Mlp {
        &self.msg
    }

    /// The update layer `W_upd`.
    pub fn upd(&self) -> &GroupedLinear {
        &self.upd
    }

    /// The configuration.
    pub fn config(&self) -> &GraphLayerConfig {
        &self.cfg
    }

    /// Applies a grouped layer to `[B, N, ..., f]` data whose group index is the robot axis
    /// (dim 1): for `G = 1` robots are folded into the batch, for `G = N` the robot axis is
    /// moved to the front so group `g` sees robot `g`'s rows.
    fn grouped<F>(&self, x: &Tensor, f: F) -> Result<Tensor>
    where
        F: Fn(&Tensor) -> Result<Tensor>,
    {
        let dims = x.dims().to_vec();
        let feat = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        if self.cfg.groups == 1 {
            let y = f(&x.reshape((1, rows, feat))?)?;
            let mut out_dims = dims;
            let last = out_dims.len() - 1;
            out_dims[last] = y.dim(D::Minus1)?;
            return Ok(y.reshape(out_dims)?);
        }
        let n = dims[1];
        let xt = x.transpose(0, 1)?.contiguous()?; // [N, B, ..., f]
        let y = f(&xt.reshape((n, rows / n, feat))?)?;
        let mut t_dims: Vec<usize> = xt.dims().to_vec();
        let last = t_dims.len() - 1;
        t_dims[last] = y.dim(D::Minus1)?;
        Ok(y.reshape(t_dims)?.transpose(0, 1)?.contiguous()?)
    }

    /// `h` `[B, N, d]`, `pos` `[B, N, 2]`, `vel` `[B, N, 2]` → `[B, N, out]`.
    ///
    /// `comm_radius = None` connects every pair of distinct robots; `Some(r)` keeps edges with
    /// `|p_j − p_i| ≤ r`. Positions and velocities are treated as data (gradients flow to
    /// the parameters and to `h`, which may come from a learnt encoder).
    pub fn forward(
        &self,
        h: &Tensor,
        pos: &Tensor,
        vel: &Tensor,
        comm_radius: Option<f32>,
    ) -> Result<Tensor> {
        let (b, n, d) = h.dims3()?;
        if d != self.cfg.embed_dim || (self.cfg.groups != 1 && n != self.cfg.groups) {
            return Err(PolicyError::shape(
                "graph layer embeddings",
                format!(
                    "[B, {}, {}]",
                    if self.cfg.groups == 1 {
                        "N".to_string()
                    } else {
                        self.cfg.groups.to_string()
                    },
                    self.cfg.embed_dim
                ),
                format!("{:?}", h.dims()),
            ));
        }
        for (what, t) in [
            ("graph layer positions", pos),
            ("graph layer velocities", vel),
        ] {
            if t.dims() != [b, n, 2] {
                return Err(PolicyError::shape(
                    what,
                    format!("[{b}, {n}, 2]"),
                    format!("{:?}", t.dims()),
                ));
            }
        }
        // index_select needs contiguous inputs (positions and velocities are usually views of
        // the observation).
        let (pos, vel) = (pos.detach().contiguous()?, vel.detach().contiguous()?);
        let dev = h.device();
        let agg = if n > 1 {
            // The N·(N−1) edges (i, j), receiver i major, sender j ≠ i: a robot sends no
            // message to itself, so the diagonal pairs are not computed (half the message
            // MLP's rows for two robots, a quarter for four).
            let (recv, send): (Vec<u32>, Vec<u32>) = (0..n as u32)
                .flat_map(|i| (0..n as u32).filter(move |&j| j != i).map(move |j| (i, j)))
                .unzip();
            let e = recv.len();
            let recv = Tensor::from_vec(recv, e, dev)?;
            let send = Tensor::from_vec(send, e, dev)?;
            // x_j − x_i per edge, `[B, E, 2]`.
            let rel = |x: &Tensor| -> Result<Tensor> {
                Ok((x.index_select(&send, 1)? - x.index_select(&recv, 1)?)?)
            };
            let dp = rel(&pos)?;
            let dv = rel(&vel)?;
            let dist = dp.sqr()?.sum_keepdim(2)?.sqrt()?; // [B, E, 1]
            let hj = h.contiguous()?.index_select(&send, 1)?; // [B, E, d]
            let msg_in =
                Tensor::cat(&[&hj, &dp, &dist, &dv], 2)?.reshape((b, n, n - 1, d + EDGE_DIM))?;
            let mut m = self.grouped(&msg_in, |x| self.msg.forward(x))?; // [B, N, N−1, msg]
            if let Some(r) = comm_radius {
                let near = dist.le(f64::from(r))?.to_dtype(h.dtype())?;
                m = m.broadcast_mul(&near.reshape((b, n, n - 1, 1))?)?;
            }
            let k = self.cfg.msg_dim;
            // Σ over the senders, in sender order (candle's own order, in one pass).
            super::linear_op::row_sum(&m.reshape((b * n, n - 1, k))?)?.reshape((b, n, k))?
        } else {
            Tensor::zeros((b, n, self.cfg.msg_dim), h.dtype(), dev)?
        };
        let upd_in = Tensor::cat(&[h, &agg], 2)?;
        Ok(super::activation::tanh(
            &self.grouped(&upd_in, |x| self.upd.forward(x))?,
        )?)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::nets::DTYPE;
    use candle_core::{Device, Var};
    use candle_nn::VarMap;

    fn cfg(groups: usize) -> GraphLayerConfig {
        GraphLayerConfig {
            groups,
            embed_dim: 4,
            msg_hidden: vec![8],
            msg_dim: 6,
            out_dim: 5,
            seed: 11,
        }
    }

    fn inputs(b: usize, n: usize) -> (Tensor, Tensor, Tensor) {
        (
            crate::nets::test_randn(&[b, n, 4], 1.0, 1),
            crate::nets::test_randn(&[b, n, 2], 2.0, 2),
            crate::nets::test_randn(&[b, n, 2], 1.0, 3),
        )
    }

    use crate::nets::test_max_abs_diff as max_abs_diff;

    fn layer(groups: usize) -> (VarMap, GraphLayer) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DTYPE, &Device::Cpu);
        let l = GraphLayer::new(vb.pp("gnn"), &cfg(groups)).unwrap();
        (vm, l)
    }

    #[test]
    fn shapes_shared_and_per_robot() {
        let (_, shared) = layer(1);
        for n in [1, 3, 5] {
            let (h, p, v) = inputs(2, n);
            assert_eq!(shared.forward(&h, &p, &v, None).unwrap().dims(), [2, n, 5]);
            assert_eq!(
                shared.forward(&h, &p, &v, Some(1.0)).unwrap().dims(),
                [2, n, 5]
            );
        }
        let (vm, het) = layer(3);
        assert_eq!(
            vm.data().lock().unwrap()["gnn.upd.weight"].dims(),
            [3, 10, 5]
        );
        assert_eq!(
            vm.data().lock().unwrap()["gnn.msg.l0.weight"].dims(),
            [3, 9, 8]
        );
        let (h, p, v) = inputs(2, 3);
        assert_eq!(
            het.forward(&h, &p, &v, Some(2.0)).unwrap().dims(),
            [2, 3, 5]
        );
        let (h, p, v) = inputs(2, 4);
        assert!(het.forward(&h, &p, &v, None).is_err());
        let (_, one) = layer(1);
        let (h, p, v) = inputs(3, 1);
        assert!(
            one.forward(&h, &p, &v, None)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .all(|x| x.is_finite())
        );
    }

    #[test]
    fn translation_invariant() {
        for groups in [1, 3] {
            let (_, l) = layer(groups);
            let (h, p, v) = inputs(4, 3);
            let shifted = (&p + 13.25).unwrap();
            for r in [None, Some(3.0)] {
                let a = l.forward(&h, &p, &v, r).unwrap();
                let b = l.forward(&h, &shifted, &v, r).unwrap();
                assert!(max_abs_diff(&a, &b) < 1e-5, "groups {groups} radius {r:?}");
            }
        }
    }

    #[test]
    fn isolated_robot_gets_update_of_zero_aggregate() {
        for groups in [1, 3] {
            let (_, l) = layer(groups);
            let (h, p, v) = inputs(2, 3);
            let out = l.forward(&h, &p, &v, Some(1e-4)).unwrap();
            let zeros = Tensor::zeros((2, 3, 6), DTYPE, &Device::Cpu).unwrap();
            let upd_in = Tensor::cat(&[&h, &zeros], 2).unwrap();
            let want = l
                .grouped(&upd_in, |x| l.upd().forward(x))
                .unwrap()
                .tanh()
                .unwrap();
            assert!(max_abs_diff(&out, &want) < 1e-6);
            // And with all robots connected, the aggregate is not zero.
            let conn = l.forward(&h, &p, &v, None).unwrap();
            assert!(max_abs_diff(&conn, &want) > 1e-3);
        }
    }

    /// Robot 2 is far away: with a radius that excludes it, robots 0 and 1 see exactly what
    /// they would in a two-robot scene, and robot 2 sees nobody.
    #[test]
    fn radius_masks_far_robots() {
        let dev = Device::Cpu;
        let (_, l) = layer(1);
        let h = crate::nets::test_randn(&[1, 3, 4], 1.0, 4);
        let p = Tensor::new(&[[[0.0f32, 0.0], [0.5, 0.3], [40.0, -30.0]]], &dev).unwrap();
        let v = crate::nets::test_randn(&[1, 3, 2], 1.0, 5);
        let three = l.forward(&h, &p, &v, Some(2.0)).unwrap();
        let two = l
            .forward(
                &h.narrow(1, 0, 2).unwrap(),
                &p.narrow(1, 0, 2).unwrap(),
                &v.narrow(1, 0, 2).unwrap(),
                Some(2.0),
            )
            .unwrap();
        assert!(max_abs_diff(&three.narrow(1, 0, 2).unwrap(), &two) < 1e-6);
        let alone = l
            .forward(
                &h.narrow(1, 2, 1).unwrap(),
                &p.narrow(1, 2, 1).unwrap(),
                &v.narrow(1, 2, 1).unwrap(),
                None,
            )
            .unwrap();
        assert!(max_abs_diff(&three.narrow(1, 2, 1).unwrap(), &alone) < 1e-6);
    }

    /// The layer as first written: the message MLP on all N² pairs, the diagonal masked.
    fn all_pairs(l: &GraphLayer, h: &Tensor, pos: &Tensor, vel: &Tensor, r: Option<f32>) -> Tensor {
        let (b, n, d) = h.dims3().unwrap();
        let rel = |x: &Tensor| {
            x.unsqueeze(1)
                .unwrap()
                .broadcast_sub(&x.unsqueeze(2).unwrap())
        };
        let (dp, dv) = (rel(pos).unwrap(), rel(vel).unwrap());
        let dist = dp.sqr().unwrap().sum_keepdim(3).unwrap().sqrt().unwrap();
        let hj = h.unsqueeze(1).unwrap().broadcast_as((b, n, n, d)).unwrap();
        let msg_in = Tensor::cat(&[&hj, &dp, &dist, &dv], 3).unwrap();
        let m = l.grouped(&msg_in, |x| l.msg().forward(x)).unwrap();
        let eye = Tensor::eye(n, DTYPE, &Device::Cpu).unwrap();
        let mut mask = (1.0 - eye).unwrap().reshape((1, n, n, 1)).unwrap();
        if let Some(r) = r {
            let near = dist.le(f64::from(r)).unwrap().to_dtype(DTYPE).unwrap();
            mask = near.broadcast_mul(&mask).unwrap();
        }
        let agg = m.broadcast_mul(&mask).unwrap().sum(2).unwrap();
        let upd_in = Tensor::cat(&[h, &agg], 2).unwrap();
        let z = l.grouped(&upd_in, |x| l.upd().forward(x)).unwrap();
        crate::nets::activation::tanh(&z).unwrap()
    }

    /// Leaving the diagonal pairs out changes nothing: the all-pairs form's outputs bit for
    /// bit, and its gradients (parameters and embeddings) to rounding, for shared and
    /// per-robot parameters, with and without a radius, for one to five robots.
    #[test]
    fn edges_only_match_the_all_pairs_form() {
        for (groups, sizes) in [(1, &[1usize, 2, 3, 5][..]), (3, &[3][..])] {
            let (vm, l) = layer(groups);
            for &n in sizes {
                for r in [None, Some(2.5)] {
                    let (h, p, v) = inputs(6, n);
                    let h = Var::from_tensor(&h).unwrap();
                    let got = l.forward(h.as_tensor(), &p, &v, r).unwrap();
                    let want = all_pairs(&l, h.as_tensor(), &p, &v, r);
                    // The same bits: each edge's row goes through the same products.
                    assert_eq!(
                        max_abs_diff(&got, &want),
                        0.0,
                        "groups {groups} n {n} r {r:?}"
                    );
                    // A loss that weighs every output differently.
                    let w = crate::nets::test_randn(&[6, n, 5], 1.0, 9);
                    let grads =
                        |y: &Tensor| y.mul(&w).unwrap().sum_all().unwrap().backward().unwrap();
                    let (g1, g2) = (grads(&got), grads(&want));
                    let data = vm.data().lock().unwrap();
                    let vars = data.values().map(Var::as_tensor).chain([h.as_tensor()]);
                    for t in vars {
                        let b = g2.get(t).unwrap();
                        // A lone robot's message MLP is not in the graph at all: its gradient
                        // is absent, where the all-pairs form gives zeros.
                        let a = g1
                            .get(t)
                            .cloned()
                            .unwrap_or_else(|| b.zeros_like().unwrap());
                        assert!(max_abs_diff(&a, b) < 1e-5, "groups {groups} n {n} r {r:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn gradient_reaches_message_parameters_and_embeddings() {
        for groups in [1, 3] {
            let (vm, l) = layer(groups);
            let (h, p, v) = inputs(2, 3);
            let h = Var::from_tensor(&h).unwrap();
            let out = l.forward(h.as_tensor(), &p, &v, None).unwrap();
            let grads = out.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let data = vm.data().lock().unwrap();
            let mut n_msg = 0;
            for (name, var) in data.iter() {
                let g = grads
                    .get(var.as_tensor())
                    .unwrap_or_else(|| panic!("no grad for {name}"));
                let norm = g
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(norm.is_finite() && norm > 0.0, "{name}: {norm}");
                n_msg += usize::from(name.starts_with("gnn.msg."));
            }
            assert_eq!(n_msg, 4);
            assert!(grads.get(h.as_tensor()).is_some());
        }
    }
}
