//! The actor, the [`Trunk`] it shares with the learner's critic, and moving weights around.
//!
//! A [`Trunk`] maps per-robot observations `[B, N, obs] → [B, N, out]`: an optional entity
//! encoder ([`crate::nets::entity`]), then an MLP, optionally with the graph layer between an
//! encoder and a linear head (GPPO/HetGPPO), with shared (`G = 1`) or per-robot (`G = N`)
//! parameters. The actor's head parameterises the action distribution; the learner builds its
//! critic from the same trunk with a one-value head.
//!
//! Observations are normalised inside the model with statistics that are part of the actor's
//! variables ([`crate::obs_norm`]), so whoever has the weights acts exactly as training did.
//!
//! Variables live in a `VarMap` under `actor.*` (and, in the learner, `critic.*`); only
//! `actor.*` travels to rollout workers (as safetensors bytes), which is all they need to act.

use std::collections::HashMap;

use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::Rng;
use serde::{Deserialize, Serialize};

use boxpush_sim::EnvSpec;
use boxpush_sim::scenario::ObsStructure;

use crate::dist::{ActionDist, DistKind};
use crate::error::{PolicyError, Result};
use crate::nets::entity::{EntityEncoder, EntityEncoderConfig};
use crate::nets::{DTYPE, GraphLayer, GraphLayerConfig, Mlp, MlpConfig};

/// Names of the observation-normalisation tensors, under the actor prefix. They are variables
/// so they travel with the weights, but are never trained.
pub const OBS_NORM_MEAN: &str = "obs_norm.mean";
/// See [`OBS_NORM_MEAN`].
pub const OBS_NORM_INV_STD: &str = "obs_norm.inv_std";

/// Whether a variable name is an untrained buffer (observation statistics).
pub fn is_buffer(name: &str) -> bool {
    name.contains(".obs_norm.")
}

/// What the networks need to know about the environment.
#[derive(Clone, Debug, PartialEq)]
pub struct NetSpec {
    /// Robots per env.
    pub agents: usize,
    /// Per-robot observation length (the network's input, after any hierarchy layer).
    pub obs_dim: usize,
    /// Global state length.
    pub state_dim: usize,
    /// Per-robot action length.
    pub action_dim: usize,
    /// Action bounds (the same for every robot).
    pub low: Vec<f32>,
    /// Action bounds (the same for every robot).
    pub high: Vec<f32>,
    /// Offset of the robot's own position in its observation (graph edge features).
    pub pos_offset: usize,
    /// Offset of the robot's own velocity in its observation.
    pub vel_offset: usize,
    /// Own block and entity tokens of the observation.
    pub structure: ObsStructure,
}

impl NetSpec {
    /// Derives the network spec from a scenario's spec.
    pub fn from_env(spec: &EnvSpec) -> Result<Self> {
        let a = spec.action_dim;
        let low = spec.action_low[..a].to_vec();
        let high = spec.action_high[..a].to_vec();
        for i in 1..spec.agents {
            if spec.action_low[i * a..(i + 1) * a] != low[..]
                || spec.action_high[i * a..(i + 1) * a] != high[..]
            {
                return Err(PolicyError::UnsupportedScenario {
                    reason: "robots with different action bounds are not supported by the shared action head".into(),
                });
            }
        }
        let find = |name: &str| {
            spec.obs_layout
                .iter()
                .find(|s| s.name == name)
                .map(|s| s.offset)
                .ok_or_else(|| PolicyError::MissingBlock { name: name.into() })
        };
        Ok(Self {
            agents: spec.agents,
            obs_dim: spec.obs_dim,
            state_dim: spec.state_dim,
            action_dim: a,
            low,
            high,
            pos_offset: find("self.pos")?,
            vel_offset: find("self.vel")?,
            structure: spec.obs_structure.clone(),
        })
    }
}

/// How per-robot observations enter the network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Encoder {
    /// The flat observation straight into the MLP.
    Mlp,
    /// Attention pooling over box and robot tokens ([`crate::nets::entity`]).
    Entity,
}

/// Architecture choices shared by actor and critic.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Arch {
    /// Graph message-passing layer between encoder and head (GPPO/HetGPPO).
    pub graph: bool,
    /// One parameter set per robot instead of one shared set (HetGPPO).
    pub per_robot: bool,
    /// Observation encoder.
    pub encoder: Encoder,
    /// Embedding width of the entity encoder.
    pub embed_dim: usize,
    /// Normalise observations with running statistics carried in the weights.
    pub obs_norm: bool,
    /// Hidden widths.
    pub hidden: Vec<usize>,
    /// Append a one-hot robot id (shared parameters only).
    pub agent_id: bool,
    /// Graph embedding width.
    pub gnn_dim: usize,
    /// Communication radius (None = all connected).
    pub comm_radius: Option<f32>,
    /// Action distribution.
    pub dist: DistKind,
    /// Initial log-std (Normal).
    pub init_log_std: f32,
    /// Cap on the Normal's log-std in every use (sampling, log-probs, entropy). The default,
    /// 20, never binds.
    #[serde(default = "default_max_log_std")]
    pub max_log_std: f32,
    /// Initialisation seed.
    pub seed: u64,
}

/// [`Arch::max_log_std`]'s default: a cap that never binds (σ ≤ e²⁰).
pub fn default_max_log_std() -> f32 {
    20.0
}

impl Arch {
    /// Parameter groups for `agents` robots: 1 (shared) or one per robot.
    pub fn groups(&self, agents: usize) -> usize {
        if self.per_robot { agents } else { 1 }
    }

    /// Whether inputs get a one-hot robot id (only meaningful with shared parameters).
    pub fn uses_agent_id(&self, agents: usize) -> bool {
        self.agent_id && !self.per_robot && agents > 1
    }
}

/// Reshapes `[B, N, F]` into the grouped layout `[G, M, F]`.
fn to_groups(x: &Tensor, groups: usize) -> Result<Tensor> {
    let (b, n, f) = x.dims3()?;
    Ok(if groups == 1 {
        x.reshape((1, b * n, f))?
    } else {
        x.transpose(0, 1)?.contiguous()?
    })
}

/// Inverse of [`to_groups`].
fn from_groups(y: &Tensor, groups: usize, b: usize, n: usize) -> Result<Tensor> {
    let f = y.dim(D::Minus1)?;
    Ok(if groups == 1 {
        y.reshape((b, n, f))?
    } else {
        y.transpose(0, 1)?.contiguous()?
    })
}

/// Encoder, MLP (optionally encoder MLP → graph layer → head) over per-robot inputs.
pub struct Trunk {
    pub(crate) groups: usize,
    pub(crate) encoder: Option<EntityEncoder>,
    pub(crate) mlp: Mlp,
    pub(crate) graph: Option<(GraphLayer, Mlp)>,
    pub(crate) comm_radius: Option<f32>,
}

impl Trunk {
    /// Builds (or fetches) the trunk's variables under `vb`. It reads observations of `spec`
    /// plus `extra` more per-robot features (a robot id, the global state) that bypass the
    /// encoder; `out_gain` is the orthogonal gain of the last layer (0.01 for a policy head,
    /// 1 for a value head, as cleanrl).
    pub fn new(
        vb: VarBuilder,
        arch: &Arch,
        spec: &NetSpec,
        extra: usize,
        out_dim: usize,
        out_gain: f64,
    ) -> Result<Self> {
        let groups = arch.groups(spec.agents);
        let (encoder, enc_out) = match arch.encoder {
            Encoder::Mlp => (None, spec.obs_dim),
            Encoder::Entity => {
                let e = EntityEncoder::new(
                    vb.pp("entity"),
                    &EntityEncoderConfig {
                        groups,
                        obs: spec.structure.clone(),
                        obs_dim: spec.obs_dim,
                        embed: arch.embed_dim,
                        seed: arch.seed,
                    },
                )?;
                let w = e.out_dim();
                (Some(e), w)
            }
        };
        let in_dim = enc_out + extra;
        if arch.graph {
            let g = arch.gnn_dim;
            let enc = Mlp::new(
                vb.pp("enc"),
                &MlpConfig::new(groups, in_dim, arch.hidden.clone(), g).with_seed(arch.seed),
            )?;
            let graph = GraphLayer::new(
                vb.pp("gnn"),
                &GraphLayerConfig {
                    groups,
                    embed_dim: g,
                    msg_hidden: vec![g],
                    msg_dim: g,
                    out_dim: g,
                    seed: arch.seed,
                },
            )?;
            let head = Mlp::new(
                vb.pp("head"),
                &MlpConfig::new(groups, 2 * g, vec![], out_dim)
                    .with_out_gain(out_gain)
                    .with_seed(arch.seed),
            )?;
            Ok(Self {
                groups,
                encoder,
                mlp: enc,
                graph: Some((graph, head)),
                comm_radius: arch.comm_radius,
            })
        } else {
            let mlp = Mlp::new(
                vb.pp("mlp"),
                &MlpConfig::new(groups, in_dim, arch.hidden.clone(), out_dim)
                    .with_out_gain(out_gain)
                    .with_seed(arch.seed),
            )?;
            Ok(Self {
                groups,
                encoder,
                mlp,
                graph: None,
                comm_radius: None,
            })
        }
    }

    /// `x` `[B, N, obs]` (normalised), `extra` `[B, N, e]`, `pos`/`vel` `[B, N, 2]` (graph
    /// only) → `[B, N, out]`.
    pub fn forward(
        &self,
        x: &Tensor,
        extra: Option<&Tensor>,
        pos: &Tensor,
        vel: &Tensor,
    ) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        let mut xg = to_groups(x, self.groups)?;
        if let Some(e) = &self.encoder {
            xg = e.forward(&xg)?;
        }
        if let Some(extra) = extra {
            xg = Tensor::cat(&[&xg, &to_groups(extra, self.groups)?], 2)?;
        }
        let y = self.mlp.forward(&xg)?;
        let y = from_groups(&y, self.groups, b, n)?;
        match &self.graph {
            None => Ok(y),
            Some((graph, head)) => {
                let h = crate::nets::activation::tanh(&y)?;
                let m = graph.forward(&h, pos, vel, self.comm_radius)?;
                let z = Tensor::cat(&[&h, &m], D::Minus1)?;
                let out = head.forward(&to_groups(&z, self.groups)?)?;
                from_groups(&out, self.groups, b, n)
            }
        }
    }
}

/// The observation-normalisation affine map, `(x − mean) · inv_std` clipped to ±10, with
/// tensors shared with the `VarMap` (updated in place by the learner).
#[derive(Clone, Debug)]
pub struct ObsNorm {
    pub(crate) mean: Tensor,
    pub(crate) inv_std: Tensor,
}

impl ObsNorm {
    /// Fetches (or creates as the identity) the statistics under `vb`. The tensors are
    /// detached views of the variables' storage: updates to the variables show through, but
    /// autograd never differentiates through them (they are statistics, not parameters, and
    /// their gradient would be a batch-axis reduction on every step).
    pub fn new(vb: &VarBuilder, obs_dim: usize) -> Result<Self> {
        Ok(Self {
            mean: vb
                .get_with_hints(obs_dim, OBS_NORM_MEAN, candle_nn::Init::Const(0.0))?
                .detach(),
            inv_std: vb
                .get_with_hints(obs_dim, OBS_NORM_INV_STD, candle_nn::Init::Const(1.0))?
                .detach(),
        })
    }

    /// Normalises `[B, N, obs]` (one pass on the CPU; no gradient flows through it: the
    /// observations are data and the statistics are not parameters).
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let clip = crate::obs_norm::CLIP;
        if x.device().is_cpu() && x.dtype() == DType::F32 {
            return Ok(x.detach().contiguous()?.apply_op3_no_bwd(
                &self.mean,
                &self.inv_std,
                &NormalizeOp { clip: clip as f32 },
            )?);
        }
        Ok(x.broadcast_sub(&self.mean)?
            .broadcast_mul(&self.inv_std)?
            .clamp(-clip, clip)?)
    }
}

/// `clamp((x − mean) · inv_std, −clip, clip)` over the last axis of a contiguous f32 tensor.
struct NormalizeOp {
    clip: f32,
}

impl candle_core::CustomOp3 for NormalizeOp {
    fn name(&self) -> &'static str {
        "obs-normalize"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use candle_core::CpuStorage::F32;
        let (F32(x), F32(m), F32(inv)) = (s1, s2, s3) else {
            candle_core::bail!("obs-normalize: f32 only");
        };
        let (Some((a, b)), Some((c, d)), Some((e, f))) = (
            l1.contiguous_offsets(),
            l2.contiguous_offsets(),
            l3.contiguous_offsets(),
        ) else {
            candle_core::bail!("obs-normalize: non-contiguous input");
        };
        let (x, m, inv) = (&x[a..b], &m[c..d], &inv[e..f]);
        let k = m.len();
        if k == 0 || inv.len() != k || x.len() % k != 0 || l1.dims().last() != Some(&k) {
            candle_core::bail!("obs-normalize: {:?} against statistics of {k}", l1.dims());
        }
        let out = crate::nets::kernels::normalize_rows(x, m, inv, self.clip);
        Ok((F32(out), l1.shape().clone()))
    }
}

/// Per-robot inputs shared by actor and critic: the normalised observation, the robot id
/// (if used) and the raw graph features.
pub struct Inputs {
    /// `[B, N, obs_dim]`, normalised.
    pub x: Tensor,
    /// `[B, N, N]` one-hot robot ids, if the architecture uses them.
    pub id: Option<Tensor>,
    /// `[B, N, 2]` (raw: the graph layer's edge features are geometric).
    pub pos: Tensor,
    /// `[B, N, 2]`.
    pub vel: Tensor,
}

impl Inputs {
    /// Builds inputs from flat observations `[B·N·obs_dim]`.
    pub fn new(
        obs: &Tensor,
        spec: &NetSpec,
        agent_id: bool,
        norm: Option<&ObsNorm>,
    ) -> Result<Self> {
        let n = spec.agents;
        let obs = obs.reshape(((), n, spec.obs_dim))?;
        let b = obs.dim(0)?;
        let pos = obs.narrow(2, spec.pos_offset, 2)?;
        let vel = obs.narrow(2, spec.vel_offset, 2)?;
        let id = if agent_id {
            Some(
                Tensor::eye(n, DTYPE, obs.device())?
                    .unsqueeze(0)?
                    .broadcast_as((b, n, n))?
                    .contiguous()?,
            )
        } else {
            None
        };
        let x = match norm {
            Some(nm) => nm.apply(&obs)?,
            None => obs,
        };
        Ok(Self { x, id, pos, vel })
    }
}

/// The policy.
pub struct Actor {
    pub(crate) trunk: Trunk,
    pub(crate) log_std: Option<Tensor>,
    pub(crate) max_log_std: f32,
    pub(crate) dist: DistKind,
    low: Tensor,
    high: Tensor,
    pub(crate) spec: NetSpec,
    pub(crate) agent_id: bool,
    pub(crate) norm: Option<ObsNorm>,
}

impl Actor {
    /// Builds (or fetches) the actor's variables under `vb` (prefix `actor`).
    pub fn new(vb: VarBuilder, arch: &Arch, spec: &NetSpec) -> Result<Self> {
        let agent_id = arch.uses_agent_id(spec.agents);
        let extra = if agent_id { spec.agents } else { 0 };
        let head = arch.dist.head_dim(spec.action_dim, false);
        let (head, log_std) = match arch.dist {
            // State-independent log-std parameter (cleanrl), so the head outputs the mean only.
            DistKind::Normal => (
                spec.action_dim,
                Some(vb.get_with_hints(
                    spec.action_dim,
                    "log_std",
                    candle_nn::Init::Const(arch.init_log_std as f64),
                )?),
            ),
            DistKind::Beta => (head, None),
        };
        let norm = if arch.obs_norm {
            Some(ObsNorm::new(&vb, spec.obs_dim)?)
        } else {
            None
        };
        // Gain 0.01 on the policy head keeps the initial policy near its centre (cleanrl).
        let trunk = Trunk::new(vb, arch, spec, extra, head, 0.01)?;
        let dev = Device::Cpu;
        Ok(Self {
            trunk,
            log_std,
            max_log_std: arch.max_log_std,
            dist: arch.dist,
            low: Tensor::new(spec.low.as_slice(), &dev)?,
            high: Tensor::new(spec.high.as_slice(), &dev)?,
            spec: spec.clone(),
            agent_id,
            norm,
        })
    }

    /// The observation normaliser (shared with the critic), if the architecture has one.
    pub fn obs_norm(&self) -> Option<&ObsNorm> {
        self.norm.as_ref()
    }

    /// Inputs for this actor from flat observations.
    pub fn inputs(&self, obs: &Tensor) -> Result<Inputs> {
        Inputs::new(obs, &self.spec, self.agent_id, self.norm.as_ref())
    }

    /// The action distribution for `[B·N]` robots, rows in env-major, robot-minor order.
    pub fn dist(&self, inp: &Inputs) -> Result<ActionDist> {
        let (head, log_std) = self.head(inp)?;
        ActionDist::from_head(self.dist, &head, log_std.as_ref(), &self.low, &self.high)
    }

    /// The policy head's output `[B·N, head_dim]` and the (capped) log-std parameter, if any.
    fn head(&self, inp: &Inputs) -> Result<(Tensor, Option<Tensor>)> {
        let head = self
            .trunk
            .forward(&inp.x, inp.id.as_ref(), &inp.pos, &inp.vel)?;
        let (b, n, f) = head.dims3()?;
        let head = head.reshape((b * n, f))?;
        let log_std = match &self.log_std {
            Some(ls) => Some(capped_log_std(ls, self.max_log_std)?),
            None => None,
        };
        Ok((head, log_std))
    }

    /// Acts on flat observations `[B·N·obs_dim]`: returns actions `[B·N·A]` and their
    /// log-probs `[B·N]` (sampled from `rng`, or the mode when `deterministic`).
    pub fn act(
        &self,
        obs: &[f32],
        rng: &mut impl Rng,
        deterministic: bool,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let rows = obs.len() / self.spec.obs_dim;
        let t = Tensor::from_slice(obs, rows * self.spec.obs_dim, &Device::Cpu)?;
        let (head, log_std) = self.head(&self.inputs(&t)?)?;
        ActionDist::act_from_head(
            self.dist,
            &head,
            log_std.as_ref(),
            &self.low,
            &self.high,
            rng,
            deterministic,
        )
    }

    /// The action distribution's parameters for flat observations `[B·N·obs_dim]`: a
    /// Normal's mean and (capped) log-std, or a Beta's α and β, each `[B·N·A]` row-major
    /// (what an exported policy's graph outputs beside the action).
    pub fn dist_params(&self, obs: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let t = Tensor::from_slice(obs, obs.len(), &Device::Cpu)?;
        let flat = |t: &Tensor| -> Result<Vec<f32>> {
            Ok(t.contiguous()?.flatten_all()?.to_vec1::<f32>()?)
        };
        match self.dist(&self.inputs(&t)?)? {
            ActionDist::Normal(d) => Ok((flat(d.mean())?, flat(d.log_std())?)),
            ActionDist::Beta(d) => Ok((flat(d.alpha())?, flat(d.beta())?)),
            ActionDist::Categorical(_) => Err(PolicyError::FamilyMismatch {
                op: "the actor's distribution parameters",
                left: self.dist.to_string(),
                right: "categorical".into(),
            }),
        }
    }

    /// The spec the actor was built for.
    pub fn spec(&self) -> &NetSpec {
        &self.spec
    }

    /// A bound, per action dimension, on |mean| of this Normal policy over every possible
    /// observation, read off its weights: the head is a linear layer over `tanh` features
    /// (each in [−1, 1]), so `|mean_d| ≤ max_g (|b_gd| + Σ_j |W_gjd|)`. `None` for a Beta
    /// policy or a head without a `tanh` layer before it. Admission bounds a Normal chunk's
    /// actions by it, however far the mean has drifted past the action box.
    pub fn mean_bound(&self) -> Result<Option<Vec<f32>>> {
        if self.dist != DistKind::Normal {
            return Ok(None);
        }
        let head = match &self.trunk.graph {
            Some((_, head)) => head.layers().last(),
            None if self.trunk.mlp.layers().len() >= 2 => self.trunk.mlp.layers().last(),
            None => None,
        };
        let Some(l) = head else { return Ok(None) };
        // weight [G, in, out], bias [G, 1, out] → per group Σ_j |W| + |b|, then the max over G.
        let per_group = (l.weight().abs()?.sum_keepdim(1)? + l.bias().abs()?)?;
        let bound = per_group.max(0)?.squeeze(0)?.to_dtype(DType::F32)?;
        Ok(Some(bound.to_vec1()?))
    }
}

/// The Normal's log-std as the policy uses it: the parameter, capped at `max` (a cap at or
/// above every entry returns the parameter itself, so the default changes no bit).
pub fn capped_log_std(log_std: &Tensor, max: f32) -> Result<Tensor> {
    Ok(log_std.minimum(max as f64)?)
}

/// Variable prefix of the learned high level's policy (next to `actor.*`, travelling with it).
pub const HL_ACTOR: &str = "hl.actor";

/// The network spec of the learned high level: per robot, the high-level observation in, one
/// categorical choice out (a box, or none).
pub fn high_level_spec(h: &crate::hierarchy::Hierarchy) -> NetSpec {
    let d = h.hl_dim();
    NetSpec {
        agents: h.agents(),
        obs_dim: d,
        state_dim: 0,
        action_dim: 1,
        low: vec![0.0],
        high: vec![(h.hl_choices() - 1) as f32],
        pos_offset: 0,
        vel_offset: 2,
        structure: ObsStructure {
            own: d,
            own_flags: vec![],
            entities: vec![],
            tail: 0,
            tail_flags: vec![],
        },
    }
}

/// The architecture of the learned high level (and its critic): a shared MLP with the run's
/// hidden widths; no graph, no entity encoder, no observation statistics (its features are
/// already metres and flags).
pub fn high_level_arch(base: &Arch) -> Arch {
    Arch {
        graph: false,
        per_robot: false,
        encoder: Encoder::Mlp,
        obs_norm: false,
        agent_id: false,
        comm_radius: None,
        ..base.clone()
    }
}

/// The learned high level's policy: a categorical over each robot's choices, with boxes that
/// are not choosable (unseen or delivered) masked out; "none" is always allowed.
pub struct HighLevelActor {
    pub(crate) trunk: Trunk,
    pub(crate) spec: NetSpec,
    /// Where each choice but "none" is read from ([`crate::hierarchy::Hierarchy::hl_choice_offsets`]).
    choices: Vec<crate::hierarchy::ChoiceOffsets>,
    /// The scripted level's cost added to the logits (`hierarchy.prior`).
    pub(crate) prior: Option<crate::hierarchy::Prior>,
}

impl HighLevelActor {
    /// Builds (or fetches) the variables under `vb` (prefix [`HL_ACTOR`]).
    pub fn new(vb: VarBuilder, base: &Arch, h: &crate::hierarchy::Hierarchy) -> Result<Self> {
        let spec = high_level_spec(h);
        let trunk = Trunk::new(vb, &high_level_arch(base), &spec, 0, h.hl_choices(), 0.01)?;
        Ok(Self {
            trunk,
            spec,
            choices: (0..h.hl_choices() - 1)
                .map(|c| h.hl_choice_offsets(c))
                .collect(),
            prior: crate::hierarchy::Prior::of(h.config()),
        })
    }

    /// The columns `at(choice)` of flat observations `[rows, hl_dim]` → `[rows, choices − 1]`.
    fn columns(
        &self,
        flat: &Tensor,
        at: impl Fn(&crate::hierarchy::ChoiceOffsets) -> usize,
    ) -> Result<Tensor> {
        let idx: Vec<u32> = self.choices.iter().map(|c| at(c) as u32).collect();
        let idx = Tensor::from_vec(idx, self.choices.len(), flat.device())?;
        Ok(flat.index_select(&idx, 1)?)
    }

    /// `−prior.weight` × the scripted cost of every choice for flat observations `[rows,
    /// hl_dim]` → `[rows, choices]` ([`crate::hierarchy::Prior::cost_via`], "none" last).
    fn prior_logits(&self, flat: &Tensor) -> Result<Option<Tensor>> {
        use crate::hierarchy::hl_field::*;
        let Some(p) = self.prior else {
            return Ok(None);
        };
        let col = |f: usize| self.columns(flat, |c| c.base + f);
        let (rx, ry, large) = (col(REL_X)?, col(REL_Y)?, col(LARGE)?);
        let to_goal = self.columns(flat, |c| c.to_goal)?;
        let blocked = self.columns(flat, |c| c.blocked)?;
        let dist = (rx.sqr()? + ry.sqr()?)?.sqrt()?;
        let share = large.affine(-0.5, 1.0)?;
        let cost = (dist
            + (to_goal * share)?.affine(f64::from(p.goal_weight), 0.0)?
            + col(MINE)?.affine(-f64::from(p.keep_bonus), 0.0)?
            + blocked.affine(f64::from(p.blocked_penalty), 0.0)?
            + large.affine(f64::from(p.large_penalty), 0.0)?)?;
        // `Prior::none_cost`: the margin above the costliest choice, or above 0.
        let none = cost
            .max_keepdim(1)?
            .relu()?
            .affine(1.0, f64::from(crate::hierarchy::Prior::NONE_MARGIN))?;
        let cost = Tensor::cat(&[&cost, &none], 1)?;
        Ok(Some(cost.affine(-f64::from(p.weight), 0.0)?))
    }

    /// The choice distribution for flat observations `[B·N·hl_dim]` → `[B·N]` rows.
    pub fn dist(&self, obs: &Tensor) -> Result<ActionDist> {
        let n = self.spec.agents;
        let x = obs.reshape(((), n, self.spec.obs_dim))?;
        let (b, _, _) = x.dims3()?;
        let pos = x.narrow(2, 0, 2)?;
        let logits = self.trunk.forward(&x, None, &pos, &pos)?;
        let rows = b * n;
        let logits = logits.reshape((rows, self.choices.len() + 1))?;
        let flat = x.reshape((rows, self.spec.obs_dim))?;
        let logits = match self.prior_logits(&flat)? {
            Some(p) => (logits + p)?,
            None => logits,
        };
        let mask = Tensor::cat(
            &[
                &self.columns(&flat, |c| c.mask)?,
                &Tensor::ones((rows, 1), DTYPE, obs.device())?,
            ],
            1,
        )?
        .ge(0.5)?
        .to_dtype(DTYPE)?;
        Ok(ActionDist::Categorical(crate::dist::Categorical::new(
            &logits,
            Some(&mask),
        )?))
    }

    /// Chooses for flat observations: choices `[B·N]` (the index, as f32) and log-probs.
    pub fn act(
        &self,
        obs: &[f32],
        rng: &mut impl Rng,
        deterministic: bool,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let t = Tensor::from_slice(obs, obs.len(), &Device::Cpu)?;
        self.dist(&t)?.act(rng, deterministic)
    }

    /// Every choice's log-probability for flat observations: `[B·N, choices]`, row-major
    /// (a masked choice gets about −1e9).
    pub fn log_probs(&self, obs: &[f32]) -> Result<Vec<f32>> {
        let t = Tensor::from_slice(obs, obs.len(), &Device::Cpu)?;
        match self.dist(&t)? {
            ActionDist::Categorical(c) => Ok(c.log_probs().flatten_all()?.to_vec1()?),
            other => Err(PolicyError::FamilyMismatch {
                op: "the high level's choices",
                left: "categorical".into(),
                right: other
                    .kind()
                    .map_or_else(|| "categorical".to_string(), |k| k.to_string()),
            }),
        }
    }

    /// Its network spec.
    pub fn spec(&self) -> &NetSpec {
        &self.spec
    }
}

/// Builds a freshly initialised actor in its own `VarMap` (what a rollout worker or a policy
/// server needs before it loads weights).
pub fn actor_only(arch: &Arch, spec: &NetSpec) -> Result<(VarMap, Actor)> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let actor = Actor::new(vb.pp("actor"), arch, spec)?;
    Ok((varmap, actor))
}

/// Variables of `varmap` whose names start with `prefix`, sorted by name.
pub fn named_vars(varmap: &VarMap, prefix: &str) -> Vec<(String, Var)> {
    let data = varmap.data().lock().unwrap_or_else(|p| p.into_inner());
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Serialises the variables under `prefix` to safetensors bytes.
pub fn export(varmap: &VarMap, prefix: &str) -> Result<Vec<u8>> {
    let vars = named_vars(varmap, prefix);
    let tensors: Vec<(String, Tensor)> = vars
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    Ok(safetensors::tensor::serialize(tensors, None)?)
}

/// Loads safetensors bytes into the matching variables of `varmap`. Every variable under
/// `prefix` must be present with the same shape, and every value finite; otherwise nothing is
/// changed (the weights are validated before the first one is written).
pub fn import(varmap: &VarMap, prefix: &str, bytes: &[u8]) -> Result<()> {
    let tensors: HashMap<String, Tensor> =
        candle_core::safetensors::load_buffer(bytes, &Device::Cpu)?;
    let vars = named_vars(varmap, prefix);
    for (name, var) in &vars {
        let t = tensors
            .get(name)
            .ok_or_else(|| PolicyError::MissingWeights { name: name.clone() })?;
        if t.dims() != var.dims() {
            return Err(PolicyError::shape(
                format!("weights `{name}`"),
                format!("{:?}", var.dims()),
                format!("{:?}", t.dims()),
            ));
        }
        let finite = t
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .all(|x| x.is_finite());
        if !finite {
            return Err(PolicyError::NonFinite {
                what: format!("weights `{name}`"),
            });
        }
    }
    for (name, var) in &vars {
        if let Some(t) = tensors.get(name) {
            var.set(&t.to_dtype(var.dtype())?)?;
        }
    }
    Ok(())
}

/// Copies of the current values of `vars` (for rollback after a refused update).
pub fn snapshot(vars: &[(String, Var)]) -> Result<Vec<Tensor>> {
    vars.iter()
        .map(|(_, v)| Ok(v.as_tensor().copy()?))
        .collect()
}

/// Restores values taken by [`snapshot`].
pub fn restore(vars: &[(String, Var)], snap: &[Tensor]) -> Result<()> {
    for ((_, v), s) in vars.iter().zip(snap) {
        v.set(s)?;
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The fused normalisation is `clamp((x − mean) · inv_std, ±CLIP)` per feature, as the
    /// composed broadcast ops compute it (hand values, including both clips).
    #[test]
    fn fused_obs_normalisation_matches_the_composed_form() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DTYPE, &dev);
        let norm = ObsNorm::new(&vb, 3).unwrap();
        {
            let data = vm.data().lock().unwrap();
            data[OBS_NORM_MEAN]
                .set(&Tensor::new(&[1.0f32, -2.0, 0.5], &dev).unwrap())
                .unwrap();
            data[OBS_NORM_INV_STD]
                .set(&Tensor::new(&[0.5f32, 4.0, 100.0], &dev).unwrap())
                .unwrap();
        }
        let x = Tensor::new(&[[[3.0f32, -1.0, 0.4]], [[-1.0, 2.0, 0.6]]], &dev).unwrap();
        let got = norm.apply(&x).unwrap();
        assert_eq!(got.dims(), [2, 1, 3]);
        let got = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let want = [1.0f32, 4.0, -10.0, -1.0, 10.0, 10.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{got:?} vs {want:?}");
        }
        let composed = x
            .broadcast_sub(&norm.mean)
            .unwrap()
            .broadcast_mul(&norm.inv_std)
            .unwrap()
            .clamp(-obs_norm_clip(), obs_norm_clip())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(got, composed);
    }

    fn obs_norm_clip() -> f64 {
        crate::obs_norm::CLIP
    }
}
