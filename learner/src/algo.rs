//! The six algorithms as presets of the one PPO core.
//!
//! An algorithm is a choice of three parts, not a loss of its own:
//! the policy network (MLP or graph; shared or per-robot parameters), the critic (none, local,
//! centralized, graph) and the advantage estimator (GAE, group-relative, trajectory+step fusion),
//! plus whether a KL term to a reference policy is added. `ppo.rs` runs them all.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::LearnerError;

/// Algorithm names accepted by `--algo`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    /// Independent PPO: each robot's critic sees only its own observation (de Witt et al. 2020).
    Ippo,
    /// MAPPO: centralized, agent-specific critic over global state + own features (Yu et al. 2022).
    Mappo,
    /// GPPO: graph message passing in actor and critic, shared parameters (Bettini et al. 2023).
    Gppo,
    /// HetGPPO: the same graph layers with per-robot parameters (Bettini et al. 2023).
    Hetgppo,
    /// GRPO: critic-less, group-relative episode advantages, KL to a reference (Shao et al.
    /// 2024, "DeepSeekMath").
    Grpo,
    /// TGRPO: fused step- and trajectory-level group advantages, KL to a reference
    /// ("Trajectory-wise Group Relative Policy Optimization").
    Tgrpo,
}

/// All algorithms in display order.
pub const ALL_ALGOS: [Algo; 6] = [
    Algo::Ippo,
    Algo::Mappo,
    Algo::Gppo,
    Algo::Hetgppo,
    Algo::Grpo,
    Algo::Tgrpo,
];

/// Which critic an algorithm trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CriticKind {
    /// No critic (advantages come from groups of episodes).
    None,
    /// Per-robot critic on the robot's own observation.
    Local,
    /// Per-robot critic on the global state plus the robot's own observation.
    Centralized,
    /// Critic with the graph layer over all robots' observations.
    Graph,
}

/// How advantages are estimated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdvantageKind {
    /// GAE(γ, λ) on the critic.
    Gae,
    /// (R_i − mean_G R) / std_G R, given to every step of episode i.
    GroupRelative,
    /// α1·S_{i,t} + α2·T_i.
    TrajectoryStep,
}

/// The parts an algorithm plugs into the core.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Parts {
    /// Graph layer in the policy (and the critic, if any).
    pub graph: bool,
    /// Per-robot (unshared) parameters.
    pub per_robot: bool,
    /// Critic.
    pub critic: CriticKind,
    /// Advantage estimator.
    pub advantage: AdvantageKind,
    /// Whether envs run in groups with identical start states.
    pub grouped: bool,
}

impl Algo {
    /// The parts of this algorithm.
    pub fn parts(self) -> Parts {
        let base = Parts {
            graph: false,
            per_robot: false,
            critic: CriticKind::Local,
            advantage: AdvantageKind::Gae,
            grouped: false,
        };
        match self {
            Self::Ippo => base,
            Self::Mappo => Parts {
                critic: CriticKind::Centralized,
                ..base
            },
            Self::Gppo => Parts {
                graph: true,
                critic: CriticKind::Graph,
                ..base
            },
            Self::Hetgppo => Parts {
                graph: true,
                per_robot: true,
                critic: CriticKind::Graph,
                ..base
            },
            Self::Grpo => Parts {
                critic: CriticKind::None,
                advantage: AdvantageKind::GroupRelative,
                grouped: true,
                ..base
            },
            Self::Tgrpo => Parts {
                critic: CriticKind::None,
                advantage: AdvantageKind::TrajectoryStep,
                grouped: true,
                ..base
            },
        }
    }

    /// Command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Ippo => "ippo",
            Self::Mappo => "mappo",
            Self::Gppo => "gppo",
            Self::Hetgppo => "hetgppo",
            Self::Grpo => "grpo",
            Self::Tgrpo => "tgrpo",
        }
    }
}

impl fmt::Display for Algo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Algo {
    type Err = LearnerError;
    fn from_str(s: &str) -> Result<Self, LearnerError> {
        ALL_ALGOS
            .iter()
            .copied()
            .find(|a| a.name() == s)
            .ok_or_else(|| LearnerError::UnknownAlgo {
                name: s.to_string(),
                valid: ALL_ALGOS.map(|a| a.name()).join(", "),
            })
    }
}
