//! The `Policy` service: act with the current (or a checkpoint's) policy, and describe it.
//!
//! Concurrent `Act` calls that arrive together share one forward pass (server-side batching
//! on a blocking worker thread); the worker rebuilds its local policy whenever the published
//! weights change. A hierarchical policy is served as one policy: raw observations in, actions
//! out, with each env's box assignment returned as a `Plan` the client may send back.

use std::sync::{Arc, Mutex};

use boxpush_proto::MAX_MESSAGE_BYTES;
use boxpush_proto::pb;
use boxpush_sim::EnvSpec;
use candle_nn::VarMap;
use prost::Message as _;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::{mpsc, oneshot, watch};
use tonic::{Request, Response, Status};

use boxpush_policy::agent::{Agent, build_agent, low_level_spec};
use boxpush_policy::hierarchy::{HierarchyKind, Plan};

use super::{WeightsMsg, internal};
use crate::config::TrainConfig;
use crate::error::Result;
use crate::model::{Arch, NetSpec, import};

/// Requests one `Act` forward pass may combine.
pub const DEFAULT_MAX_BATCH: usize = 256;

/// Serves the policy from fixed or changing weights.
pub struct PolicyState {
    env: EnvSpec,
    arch: Arch,
    spec: NetSpec,
    cfg: TrainConfig,
    weights: watch::Receiver<WeightsMsg>,
    checkpoint: String,
    cache: Mutex<Option<(u64, VarMap, Agent)>>,
    batcher: mpsc::Sender<ActJob>,
    max_batch: usize,
}

/// What one forward pass answers for a job: actions, log-probs, plans and the policy version.
type ActOut = (Vec<f32>, Vec<f32>, Vec<Plan>, u64);
/// Actions, log-probs, plans and the policy version that produced them.
type ActResult = std::result::Result<ActOut, Status>;

struct ActJob {
    obs: Vec<f32>,
    plans: Vec<Plan>,
    deterministic: bool,
    seed: u64,
    reply: oneshot::Sender<ActResult>,
}

impl PolicyState {
    /// Builds the policy state and starts its batching worker.
    pub fn new(
        cfg: &TrainConfig,
        env: EnvSpec,
        weights: watch::Receiver<WeightsMsg>,
        checkpoint: String,
        max_batch: usize,
    ) -> Result<Arc<Self>> {
        let spec = low_level_spec(&env, &cfg.hierarchy)?;
        let (tx, rx) = mpsc::channel(1024);
        let state = Arc::new(Self {
            env,
            arch: cfg.arch(),
            spec,
            cfg: cfg.clone(),
            weights,
            checkpoint,
            cache: Mutex::new(None),
            batcher: tx,
            max_batch: max_batch.max(1),
        });
        // The worker holds a weak reference: when the server drops the state, the channel closes
        // and the worker ends (a strong one would keep itself alive and block runtime shutdown).
        let weak = Arc::downgrade(&state);
        tokio::task::spawn_blocking(move || Self::batch_loop(weak, rx));
        Ok(state)
    }

    /// Server-side batching: concurrent `Act` calls that arrive together share one forward pass
    /// (requests of the same mode are concatenated along the env axis).
    fn batch_loop(this: std::sync::Weak<Self>, mut rx: mpsc::Receiver<ActJob>) {
        while let Some(first) = rx.blocking_recv() {
            let Some(this) = this.upgrade() else { return };
            let mut jobs = vec![first];
            while jobs.len() < this.max_batch {
                match rx.try_recv() {
                    Ok(j) => jobs.push(j),
                    Err(_) => break,
                }
            }
            for deterministic in [true, false] {
                let group: Vec<ActJob> = jobs
                    .extract_if(.., |j| j.deterministic == deterministic)
                    .collect();
                if group.is_empty() {
                    continue;
                }
                let obs: Vec<f32> = group.iter().flat_map(|j| j.obs.iter().copied()).collect();
                let mut plans: Vec<Plan> =
                    group.iter().flat_map(|j| j.plans.iter().cloned()).collect();
                let seed = group[0].seed;
                let result = this.forward(&obs, &mut plans, deterministic, seed);
                let per_row = this.env.agents * this.env.obs_dim;
                let (ad, n) = (this.spec.action_dim, this.spec.agents);
                let mut offset = 0;
                for j in group {
                    let envs = j.obs.len() / per_row;
                    let out = match &result {
                        Ok((a, lp, v)) => Ok((
                            a[offset * n * ad..(offset + envs) * n * ad].to_vec(),
                            lp[offset * n..(offset + envs) * n].to_vec(),
                            plans[offset..offset + envs].to_vec(),
                            *v,
                        )),
                        Err(e) => Err(e.clone()),
                    };
                    offset += envs;
                    let _ = j.reply.send(out);
                }
            }
        }
    }

    fn forward(
        &self,
        obs: &[f32],
        plans: &mut [Plan],
        deterministic: bool,
        seed: u64,
    ) -> std::result::Result<(Vec<f32>, Vec<f32>, u64), Status> {
        let w = self.weights.borrow().clone();
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        if cache.as_ref().is_none_or(|(v, ..)| *v != w.version) {
            let (vm, agent) =
                build_agent(&self.arch, &self.env, &self.cfg.hierarchy).map_err(internal)?;
            import(&vm, "", &w.bytes).map_err(internal)?;
            *cache = Some((w.version, vm, agent));
        }
        let Some((v, _, agent)) = cache.as_ref() else {
            return Err(Status::unavailable("no policy loaded"));
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (st, _) = agent
            .act(obs, plans, &mut rng, deterministic)
            .map_err(internal)?;
        Ok((st.actions, st.logp, *v))
    }

    fn layout(&self) -> String {
        let segs: Vec<String> = self
            .env
            .obs_layout
            .iter()
            .map(|s| format!("{}[{}]", s.name, s.len))
            .collect();
        format!(
            "[num_envs, agents={}, obs_dim={}] with obs = {}",
            self.env.agents,
            self.env.obs_dim,
            segs.join(" ")
        )
    }
}

/// gRPC `Policy` service.
#[derive(Clone)]
pub struct PolicySvc {
    state: Arc<PolicyState>,
}

impl PolicySvc {
    /// The service over `state`.
    pub fn new(state: Arc<PolicyState>) -> Self {
        Self { state }
    }
}

#[tonic::async_trait]
impl pb::policy_server::Policy for PolicySvc {
    async fn act(
        &self,
        req: Request<pb::ActRequest>,
    ) -> std::result::Result<Response<pb::ActResponse>, Status> {
        let size = req.get_ref().encoded_len();
        if size > MAX_MESSAGE_BYTES {
            return Err(Status::resource_exhausted(format!(
                "request is {size} bytes; the limit is {MAX_MESSAGE_BYTES}"
            )));
        }
        let r = req.into_inner();
        let s = &self.state;
        let per_env = s.env.agents * s.env.obs_dim;
        if r.num_envs == 0 || r.obs.len() != r.num_envs as usize * per_env {
            return Err(Status::invalid_argument(format!(
                "obs has {} floats for num_envs={}; expected num_envs × {} floats, layout {}",
                r.obs.len(),
                r.num_envs,
                per_env,
                s.layout()
            )));
        }
        if let Some(i) = r.obs.iter().position(|x| !x.is_finite()) {
            return Err(Status::invalid_argument(format!("obs[{i}] is not finite")));
        }
        let envs = r.num_envs as usize;
        let plans: Vec<Plan> = if r.plans.is_empty() {
            vec![Plan::default(); envs]
        } else if r.plans.len() == envs {
            r.plans.into_iter().map(plan_from_pb).collect()
        } else {
            return Err(Status::invalid_argument(format!(
                "plans has {} entries for num_envs={envs}; send none or one per env",
                r.plans.len()
            )));
        };
        let (tx, rx) = oneshot::channel();
        s.batcher
            .send(ActJob {
                obs: r.obs,
                plans,
                deterministic: r.deterministic,
                seed: r.seed,
                reply: tx,
            })
            .await
            .map_err(|_| Status::unavailable("policy worker stopped"))?;
        let (actions, logp, plans, policy_version) = rx
            .await
            .map_err(|_| Status::unavailable("policy worker stopped"))??;
        let hierarchical = s.cfg.hierarchy.kind != HierarchyKind::None;
        Ok(Response::new(pb::ActResponse {
            actions,
            logp,
            policy_version,
            plans: if hierarchical {
                plans.into_iter().map(plan_to_pb).collect()
            } else {
                Vec::new()
            },
        }))
    }

    async fn get_policy_info(
        &self,
        _req: Request<pb::PolicyInfoRequest>,
    ) -> std::result::Result<Response<pb::PolicyInfo>, Status> {
        let s = &self.state;
        let a = s.env.action_dim;
        Ok(Response::new(pb::PolicyInfo {
            scenario: s.env.scenario.clone(),
            algo: s.cfg.algo.to_string(),
            dist: s.cfg.dist.to_string(),
            agents: s.env.agents as u32,
            obs_dim: s.env.obs_dim as u32,
            action_dim: a as u32,
            action_low: s.env.action_low[..a].to_vec(),
            action_high: s.env.action_high[..a].to_vec(),
            obs_layout: s
                .env
                .obs_layout
                .iter()
                .map(|g| pb::Segment {
                    name: g.name.clone(),
                    offset: g.offset as u32,
                    len: g.len as u32,
                })
                .collect(),
            policy_version: s.weights.borrow().version,
            checkpoint: s.checkpoint.clone(),
            hierarchy: s.cfg.hierarchy.kind.to_string(),
        }))
    }
}

fn plan_from_pb(p: pb::Plan) -> Plan {
    Plan {
        assignment: p.assignment,
        age: p.age,
        delivered: p.delivered,
    }
}

fn plan_to_pb(p: Plan) -> pb::Plan {
    pb::Plan {
        assignment: p.assignment,
        age: p.age,
        delivered: p.delivered,
    }
}
