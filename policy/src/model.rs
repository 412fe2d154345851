//! The actor, the [`Trunk`] it shares with the learner's critic, and moving weights around.
//!
//! A [`Trunk`] is an MLP over per-robot inputs `[B, N, in] → [B, N, out]`, optionally with the
//! graph layer between an encoder and a linear head (GPPO/HetGPPO), with shared (`G = 1`) or
//! per-robot (`G = N`) parameters. The actor's head parameterises the action distribution; the
//! learner builds its critic from the same trunk with a one-value head.
//!
//! Variables live in a `VarMap` under `actor.*` (and, in the learner, `critic.*`); only
//! `actor.*` travels to rollout workers (as safetensors bytes), which is all they need to act.

use std::collections::HashMap;

use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::Rng;

use boxpush_sim::EnvSpec;

use crate::dist::{ActionDist, DistKind};
use crate::error::{PolicyError, Result};
use crate::nets::{DTYPE, GraphLayer, GraphLayerConfig, Mlp, MlpConfig};

/// What the networks need to know about the environment.
#[derive(Clone, Debug, PartialEq)]
pub struct NetSpec {
    /// Robots per env.
    pub agents: usize,
    /// Per-robot observation length.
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
                return Err(PolicyError::config(
                    "robots with different action bounds are not supported by the shared action head",
                ));
            }
        }
        let find = |name: &str| {
            spec.obs_layout
                .iter()
                .find(|s| s.name == name)
                .map(|s| s.offset)
                .ok_or_else(|| PolicyError::config(format!("observation has no `{name}` block")))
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
        })
    }
}

/// Architecture choices shared by actor and critic.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Arch {
    /// Graph message-passing layer between encoder and head (GPPO/HetGPPO).
    pub graph: bool,
    /// One parameter set per robot instead of one shared set (HetGPPO).
    pub per_robot: bool,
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
    /// Initialisation seed.
    pub seed: u64,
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

/// An MLP (optionally encoder → graph layer → head) over per-robot inputs.
pub struct Trunk {
    groups: usize,
    mlp: Mlp,
    graph: Option<(GraphLayer, Mlp)>,
    comm_radius: Option<f32>,
}

impl Trunk {
    /// Builds (or fetches) the trunk's variables under `vb`; `out_gain` is the orthogonal gain
    /// of the last layer (0.01 for a policy head, 1 for a value head, as cleanrl).
    pub fn new(
        vb: VarBuilder,
        arch: &Arch,
        agents: usize,
        in_dim: usize,
        out_dim: usize,
        out_gain: f64,
    ) -> Result<Self> {
        let groups = arch.groups(agents);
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
                mlp,
                graph: None,
                comm_radius: None,
            })
        }
    }

    /// `x` `[B, N, in]`, `pos`/`vel` `[B, N, 2]` (graph only) → `[B, N, out]`.
    pub fn forward(&self, x: &Tensor, pos: &Tensor, vel: &Tensor) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        let y = self.mlp.forward(&to_groups(x, self.groups)?)?;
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

/// Per-robot inputs shared by actor and critic: observation (plus robot id) and graph features.
pub struct Inputs {
    /// `[B, N, obs_dim (+N)]`.
    pub x: Tensor,
    /// `[B, N, 2]`.
    pub pos: Tensor,
    /// `[B, N, 2]`.
    pub vel: Tensor,
}

impl Inputs {
    /// Builds inputs from flat observations `[B·N·obs_dim]`.
    pub fn new(obs: &Tensor, spec: &NetSpec, agent_id: bool) -> Result<Self> {
        let n = spec.agents;
        let obs = obs.reshape(((), n, spec.obs_dim))?;
        let b = obs.dim(0)?;
        let pos = obs.narrow(2, spec.pos_offset, 2)?;
        let vel = obs.narrow(2, spec.vel_offset, 2)?;
        let x = if agent_id {
            let eye = Tensor::eye(n, DTYPE, obs.device())?
                .unsqueeze(0)?
                .broadcast_as((b, n, n))?;
            Tensor::cat(&[&obs, &eye], D::Minus1)?
        } else {
            obs
        };
        Ok(Self { x, pos, vel })
    }
}

/// The policy.
pub struct Actor {
    trunk: Trunk,
    log_std: Option<Tensor>,
    dist: DistKind,
    low: Tensor,
    high: Tensor,
    spec: NetSpec,
    agent_id: bool,
}

impl Actor {
    /// Builds (or fetches) the actor's variables under `vb` (prefix `actor`).
    pub fn new(vb: VarBuilder, arch: &Arch, spec: &NetSpec) -> Result<Self> {
        let agent_id = arch.uses_agent_id(spec.agents);
        let in_dim = spec.obs_dim + if agent_id { spec.agents } else { 0 };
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
        // Gain 0.01 on the policy head keeps the initial policy near its centre (cleanrl).
        let trunk = Trunk::new(vb, arch, spec.agents, in_dim, head, 0.01)?;
        let dev = Device::Cpu;
        Ok(Self {
            trunk,
            log_std,
            dist: arch.dist,
            low: Tensor::new(spec.low.as_slice(), &dev)?,
            high: Tensor::new(spec.high.as_slice(), &dev)?,
            spec: spec.clone(),
            agent_id,
        })
    }

    /// Inputs for this actor from flat observations.
    pub fn inputs(&self, obs: &Tensor) -> Result<Inputs> {
        Inputs::new(obs, &self.spec, self.agent_id)
    }

    /// The action distribution for `[B·N]` robots, rows in env-major, robot-minor order.
    pub fn dist(&self, inp: &Inputs) -> Result<ActionDist> {
        let head = self.trunk.forward(&inp.x, &inp.pos, &inp.vel)?;
        let (b, n, f) = head.dims3()?;
        let head = head.reshape((b * n, f))?;
        ActionDist::from_head(
            self.dist,
            &head,
            self.log_std.as_ref(),
            &self.low,
            &self.high,
        )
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
        let d = self.dist(&self.inputs(&t)?)?;
        let a = if deterministic {
            d.mode()?
        } else {
            d.sample(rng)?
        };
        let logp = d.log_prob(&a)?;
        Ok((a.flatten_all()?.to_vec1()?, logp.to_vec1()?))
    }

    /// The spec the actor was built for.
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
    safetensors::tensor::serialize(tensors, None)
        .map_err(|e| PolicyError::config(format!("safetensors: {e}")))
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
            .ok_or_else(|| PolicyError::config(format!("weights are missing `{name}`")))?;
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
