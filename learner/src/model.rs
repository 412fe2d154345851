//! The learner's model: the policy crate's [`Actor`] plus a critic built from the same
//! [`Trunk`], in one `VarMap` under `actor.*` and `critic.*`.
//!
//! The critic is training-only, so it lives here and never travels to actors.

use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

pub use boxpush_policy::model::{
    Actor, Arch, Inputs, NetSpec, Trunk, actor_only, export, import, named_vars, restore, snapshot,
};

use crate::algo::CriticKind;
use crate::error::Result;

/// The value function: one value per robot.
pub struct Critic {
    trunk: Trunk,
    kind: CriticKind,
    spec: NetSpec,
    agent_id: bool,
}

impl Critic {
    /// Builds the critic (`None` for critic-less algorithms).
    pub fn new(
        vb: VarBuilder,
        arch: &Arch,
        kind: CriticKind,
        spec: &NetSpec,
    ) -> Result<Option<Self>> {
        let agent_id = arch.uses_agent_id(spec.agents);
        let id = if agent_id { spec.agents } else { 0 };
        let in_dim = match kind {
            CriticKind::None => return Ok(None),
            CriticKind::Local | CriticKind::Graph => spec.obs_dim + id,
            // MAPPO's agent-specific global state: everything plus the robot's own view.
            CriticKind::Centralized => spec.state_dim + spec.obs_dim + id,
        };
        let trunk = Trunk::new(vb, arch, spec.agents, in_dim, 1, 1.0)?;
        Ok(Some(Self {
            trunk,
            kind,
            spec: spec.clone(),
            agent_id,
        }))
    }

    /// Values `[B, N]` from flat observations `[B·N·obs_dim]` and states `[B·state_dim]`.
    pub fn values(&self, obs: &Tensor, state: &Tensor) -> Result<Tensor> {
        let inp = Inputs::new(obs, &self.spec, self.agent_id)?;
        let x = match self.kind {
            CriticKind::Centralized => {
                let (b, n, _) = inp.x.dims3()?;
                let s = state.reshape((b, 1, self.spec.state_dim))?.broadcast_as((
                    b,
                    n,
                    self.spec.state_dim,
                ))?;
                Tensor::cat(&[&s, &inp.x], D::Minus1)?
            }
            _ => inp.x.clone(),
        };
        let v = self.trunk.forward(&x, &inp.pos, &inp.vel)?;
        Ok(v.squeeze(D::Minus1)?)
    }
}

/// Actor, critic and their variables.
pub struct Model {
    /// All variables (`actor.*`, `critic.*`).
    pub varmap: VarMap,
    /// Policy.
    pub actor: Actor,
    /// Value function, if the algorithm has one.
    pub critic: Option<Critic>,
}

impl Model {
    /// Builds a freshly initialised model.
    pub fn new(arch: &Arch, critic: CriticKind, spec: &NetSpec) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let actor = Actor::new(vb.pp("actor"), arch, spec)?;
        let critic = Critic::new(vb.pp("critic"), arch, critic, spec)?;
        Ok(Self {
            varmap,
            actor,
            critic,
        })
    }

    /// Trainable variables, sorted by name (a stable order for the optimiser and checkpoints).
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        named_vars(&self.varmap, "")
    }
}
