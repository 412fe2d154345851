//! The critic, and the model the learner trains: the policy crate's [`Actor`] plus a critic
//! built from the same [`Trunk`], in one `VarMap` under `actor.*` and `critic.*`.
//!
//! The critic is training-only, so it lives here and never travels to actors.

use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use boxpush_policy::model::{Actor, Arch, Inputs, NetSpec, ObsNorm, Trunk, is_buffer, named_vars};

use crate::algo::CriticKind;
use crate::error::Result;

/// The value function: one value per robot.
pub struct Critic {
    trunk: Trunk,
    kind: CriticKind,
    spec: NetSpec,
    agent_id: bool,
    norm: Option<ObsNorm>,
}

impl Critic {
    /// Builds the critic (`None` for critic-less algorithms). It reads observations through
    /// the actor's normaliser `norm`.
    pub fn new(
        vb: VarBuilder,
        arch: &Arch,
        kind: CriticKind,
        spec: &NetSpec,
        norm: Option<ObsNorm>,
    ) -> Result<Option<Self>> {
        let agent_id = arch.uses_agent_id(spec.agents);
        let id = if agent_id { spec.agents } else { 0 };
        let extra = match kind {
            CriticKind::None => return Ok(None),
            CriticKind::Local | CriticKind::Graph => id,
            // MAPPO's agent-specific global state: everything plus the robot's own view.
            CriticKind::Centralized => spec.state_dim + id,
        };
        let trunk = Trunk::new(vb, arch, spec, extra, 1, 1.0)?;
        Ok(Some(Self {
            trunk,
            kind,
            spec: spec.clone(),
            agent_id,
            norm,
        }))
    }

    /// Values `[B, N]` from flat observations `[B·N·obs_dim]` and states `[B·state_dim]`.
    pub fn values(&self, obs: &Tensor, state: &Tensor) -> Result<Tensor> {
        let inp = Inputs::new(obs, &self.spec, self.agent_id, self.norm.as_ref())?;
        let (b, n, _) = inp.x.dims3()?;
        let mut extra: Vec<Tensor> = Vec::new();
        if self.kind == CriticKind::Centralized {
            let sd = self.spec.state_dim;
            extra.push(state.reshape((b, 1, sd))?.broadcast_as((b, n, sd))?);
        }
        if let Some(id) = &inp.id {
            extra.push(id.clone());
        }
        let extra = match extra.len() {
            0 => None,
            _ => Some(Tensor::cat(&extra, D::Minus1)?),
        };
        let v = self
            .trunk
            .forward(&inp.x, extra.as_ref(), &inp.pos, &inp.vel)?;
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
        let critic = Critic::new(
            vb.pp("critic"),
            arch,
            critic,
            spec,
            actor.obs_norm().cloned(),
        )?;
        Ok(Self {
            varmap,
            actor,
            critic,
        })
    }

    /// Trainable variables, sorted by name (a stable order for the optimiser and checkpoints);
    /// the observation statistics are buffers, not parameters, and are left out.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        named_vars(&self.varmap, "")
            .into_iter()
            .filter(|(k, _)| !is_buffer(k))
            .collect()
    }
}
