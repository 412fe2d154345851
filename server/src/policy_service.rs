//! The `Policy` service: act with the current (or a checkpoint's) policy, and describe it.
//!
//! Concurrent `Act` calls that arrive together share one forward pass (server-side batching).
//! There is no batching thread: a call queues its job, and whichever call finds no forward
//! running leads the next one on its own tokio worker, answers every queued job in it, then
//! hands the lead to a waiting call. A request therefore crosses no thread unless another
//! call's forward answers it (the earlier design, a blocking worker fed by a channel, paid two
//! thread hand-offs per batch and kept a fifth thread busy on 2 cores). The policy is rebuilt
//! whenever the published weights change. A hierarchical policy is served as one policy: raw
//! observations in, actions out, with each env's box assignment returned as a `Plan` the
//! client may send back.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use boxpush_proto::MAX_MESSAGE_BYTES;
use boxpush_proto::pb;
use boxpush_sim::EnvSpec;
use prost::Message as _;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::{Notify, oneshot, watch};
use tonic::{Request, Response, Status};

use boxpush_policy::agent::{Agent, build_agent, low_level_spec};
use boxpush_policy::hierarchy::{Hierarchy, HierarchyKind, Plan};

use boxpush_learner::config::TrainConfig;
use boxpush_policy::model::{Arch, NetSpec, import};

use crate::internal;
use crate::weights::WeightsMsg;

/// Requests one `Act` forward pass may combine.
pub const DEFAULT_MAX_BATCH: usize = 256;

/// What an `Act` caller may ask of the policy service.
#[derive(Clone, Debug)]
pub struct ActLimits {
    /// Requests one forward pass may combine (1 disables batching).
    pub max_batch: usize,
    /// Requests waiting for a forward at most; one more is answered RESOURCE_EXHAUSTED.
    pub max_queue: usize,
    /// Envs one request may carry.
    pub max_envs: usize,
    /// |observation| entries beyond this are refused (they reach the assignment solver).
    pub max_abs_obs: f32,
}

impl Default for ActLimits {
    fn default() -> Self {
        Self {
            max_batch: DEFAULT_MAX_BATCH,
            max_queue: 4096,
            max_envs: 4096,
            max_abs_obs: 1e3,
        }
    }
}

/// Serves the policy from fixed or changing weights.
pub struct PolicyState {
    env: EnvSpec,
    arch: Arch,
    spec: NetSpec,
    cfg: TrainConfig,
    weights: watch::Receiver<WeightsMsg>,
    checkpoint: String,
    cache: Mutex<Option<(u64, Arc<Agent>)>>,
    queue: Mutex<Vec<ActJob>>,
    leading: AtomicBool,
    turn: Notify,
    limits: ActLimits,
    /// Candidate routes per box of the served high level (what a plan's `via` may hold).
    routes: usize,
}

/// The lead of the batched forward, given back when dropped, however the leading call ends
/// (a panic, a cancelled call), so the queue is never stranded.
struct Lead<'a>(&'a PolicyState);

impl Drop for Lead<'_> {
    fn drop(&mut self) {
        self.0.leading.store(false, Ordering::SeqCst);
        if !self.0.lock_queue().is_empty() {
            self.0.turn.notify_one();
        }
    }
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
    /// Builds the policy state (`limits.max_batch = 1` disables batching: every call runs its
    /// own forward, concurrently with the others). `checkpoint` names what is served in
    /// `GetPolicyInfo` (a file name, never a server path).
    pub fn new(
        cfg: &TrainConfig,
        env: EnvSpec,
        weights: watch::Receiver<WeightsMsg>,
        checkpoint: String,
        limits: ActLimits,
    ) -> boxpush_policy::Result<Arc<Self>> {
        let spec = low_level_spec(&env, &cfg.hierarchy)?;
        let routes = Hierarchy::new(&cfg.hierarchy, &env)?.map_or(1, |h| h.routes());
        Ok(Arc::new(Self {
            env,
            arch: cfg.arch(),
            spec,
            cfg: cfg.clone(),
            weights,
            checkpoint,
            cache: Mutex::new(None),
            queue: Mutex::new(Vec::new()),
            leading: AtomicBool::new(false),
            turn: Notify::new(),
            limits: ActLimits {
                max_batch: limits.max_batch.max(1),
                ..limits
            },
            routes,
        }))
    }

    /// Answers one validated request: alone when batching is off, otherwise in whichever
    /// batched forward takes its job first (possibly one this call leads).
    ///
    /// Forwards run on tokio's blocking pool, never on the async workers that the learner's
    /// ingest and the other RPCs share.
    async fn act(
        self: &Arc<Self>,
        obs: Vec<f32>,
        plans: Vec<Plan>,
        deterministic: bool,
        seed: u64,
    ) -> ActResult {
        if self.limits.max_batch == 1 {
            let me = self.clone();
            return tokio::task::spawn_blocking(move || {
                let mut plans = plans;
                let (a, lp, v) = me.forward(&obs, &mut plans, deterministic, seed)?;
                Ok((a, lp, plans, v))
            })
            .await
            .map_err(|_| Status::unavailable("policy forward was dropped"))?;
        }
        let (tx, mut rx) = oneshot::channel();
        {
            let mut q = self.lock_queue();
            if q.len() >= self.limits.max_queue {
                return Err(Status::resource_exhausted(format!(
                    "{} Act requests are waiting for a forward; try again",
                    q.len()
                )));
            }
            q.push(ActJob {
                obs,
                plans,
                deterministic,
                seed,
                reply: tx,
            });
        }
        loop {
            // SeqCst pairs this swap with the leader's release (the `Lead` guard): either this
            // call sees the lead free, or the leader sees this call's job and passes the lead
            // on.
            if !self.leading.swap(true, Ordering::SeqCst) {
                let guard = Lead(self);
                let me = self.clone();
                let _ = tokio::task::spawn_blocking(move || me.lead()).await;
                drop(guard);
            }
            tokio::select! {
                biased;
                r = &mut rx => {
                    // A waiter woken for the lead that returns instead would strand the queue
                    // (tokio forwards an unconsumed `notify_one`, but not one already taken).
                    if !self.lock_queue().is_empty() && !self.leading.load(Ordering::SeqCst) {
                        self.turn.notify_one();
                    }
                    return r.map_err(|_| Status::unavailable("policy forward was dropped"))?;
                }
                _ = self.turn.notified() => {}
            }
        }
    }

    fn lock_queue(&self) -> std::sync::MutexGuard<'_, Vec<ActJob>> {
        self.queue.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// One batched forward over the queued jobs (at most `max_batch` of them), answering each.
    fn lead(&self) {
        let mut jobs = {
            let mut q = self.lock_queue();
            let n = q.len().min(self.limits.max_batch);
            q.drain(..n).collect::<Vec<_>>()
        };
        if jobs.is_empty() {
            return;
        }
        let per_row = self.env.agents * self.env.obs_dim;
        let (ad, n) = (self.spec.action_dim, self.spec.agents);
        for deterministic in [true, false] {
            let group: Vec<ActJob> = jobs
                .extract_if(.., |j| j.deterministic == deterministic)
                .collect();
            if group.is_empty() {
                continue;
            }
            let (obs, mut plans) = if group.len() == 1 {
                (group[0].obs.clone(), group[0].plans.clone())
            } else {
                (
                    group.iter().flat_map(|j| j.obs.iter().copied()).collect(),
                    group.iter().flat_map(|j| j.plans.iter().cloned()).collect(),
                )
            };
            let seed = group[0].seed;
            let result = self.forward(&obs, &mut plans, deterministic, seed);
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

    /// The policy for the published weights (rebuilt when they change).
    fn agent(&self) -> std::result::Result<(u64, Arc<Agent>), Status> {
        let w = self.weights.borrow().clone();
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        match cache.as_ref() {
            Some((v, agent)) if *v == w.version => Ok((*v, agent.clone())),
            _ => {
                let (vm, agent) =
                    build_agent(&self.arch, &self.env, &self.cfg.hierarchy).map_err(internal)?;
                import(&vm, "", &w.bytes).map_err(internal)?;
                let agent = Arc::new(agent);
                *cache = Some((w.version, agent.clone()));
                Ok((w.version, agent))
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
        let (v, agent) = self.agent()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (st, _) = agent
            .act(obs, plans, &mut rng, deterministic)
            .map_err(internal)?;
        Ok((st.actions, st.logp, v))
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

    /// One `Act` request, validated and answered (shared by `Act` and `ActStream`).
    async fn answer(&self, r: pb::ActRequest) -> std::result::Result<pb::ActResponse, Status> {
        let lim = &self.state.limits;
        if r.num_envs as usize > lim.max_envs {
            return Err(Status::resource_exhausted(format!(
                "num_envs = {} exceeds the limit of {}",
                r.num_envs, lim.max_envs
            )));
        }
        let size = r.encoded_len();
        if size > MAX_MESSAGE_BYTES {
            return Err(Status::resource_exhausted(format!(
                "request is {size} bytes; the limit is {MAX_MESSAGE_BYTES}"
            )));
        }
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
        if let Some(i) = r.obs.iter().position(|x| x.abs() > lim.max_abs_obs) {
            return Err(Status::invalid_argument(format!(
                "obs[{i}] = {} exceeds ±{}: no observation of this scenario is that large",
                r.obs[i], lim.max_abs_obs
            )));
        }
        let boxes = s.env.boxes as i32;
        if let Some(p) = r.plans.iter().find(|p| {
            !(p.assignment.is_empty() || p.assignment.len() == s.env.agents)
                || p.assignment.iter().any(|&b| b < -1 || b >= boxes)
        }) {
            return Err(Status::invalid_argument(format!(
                "a plan's assignment {:?} is not one box index (or -1) per robot ({} robots, {} boxes)",
                &p.assignment[..p.assignment.len().min(8)],
                s.env.agents,
                boxes
            )));
        }
        let routes = s.routes as u32;
        if let Some(p) = r.plans.iter().find(|p| {
            !(p.via.is_empty() || p.via.len() == s.env.boxes) || p.via.iter().any(|&k| k >= routes)
        }) {
            return Err(Status::invalid_argument(format!(
                "a plan's via {:?} is not one route index below {routes} per box ({} boxes)",
                &p.via[..p.via.len().min(8)],
                s.env.boxes
            )));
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
        let (actions, logp, plans, policy_version) =
            s.act(r.obs, plans, r.deterministic, r.seed).await?;
        let hierarchical = s.cfg.hierarchy.kind != HierarchyKind::None;
        Ok(pb::ActResponse {
            actions,
            logp,
            policy_version,
            plans: if hierarchical {
                plans.into_iter().map(plan_to_pb).collect()
            } else {
                Vec::new()
            },
        })
    }
}

/// `ActStream`'s responses: each request answered in turn, on the stream's own task (no task
/// or channel per stream); the first bad request ends the stream with its status.
type ActResponses = std::pin::Pin<
    Box<dyn tokio_stream::Stream<Item = std::result::Result<pb::ActResponse, Status>> + Send>,
>;

#[tonic::async_trait]
impl pb::policy_server::Policy for PolicySvc {
    async fn act(
        &self,
        req: Request<pb::ActRequest>,
    ) -> std::result::Result<Response<pb::ActResponse>, Status> {
        self.answer(req.into_inner()).await.map(Response::new)
    }

    type ActStreamStream = ActResponses;

    async fn act_stream(
        &self,
        req: Request<tonic::Streaming<pb::ActRequest>>,
    ) -> std::result::Result<Response<ActResponses>, Status> {
        let svc = self.clone();
        let responses = futures_util::stream::unfold(Some(req.into_inner()), move |inbound| {
            let svc = svc.clone();
            async move {
                let mut inbound = inbound?;
                let r = match inbound.message().await {
                    Ok(Some(r)) => r,
                    Ok(None) => return None,
                    Err(e) => return Some((Err(e), None)),
                };
                match svc.answer(r).await {
                    Ok(a) => Some((Ok(a), Some(inbound))),
                    Err(e) => Some((Err(e), None)),
                }
            }
        });
        Ok(Response::new(Box::pin(responses)))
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
            dist: s.cfg.model.dist.to_string(),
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
            joint: s.cfg.hierarchy.joint(),
        }))
    }
}

fn plan_from_pb(p: pb::Plan) -> Plan {
    Plan {
        assignment: p.assignment,
        age: p.age,
        delivered: p.delivered,
        via: p.via.into_iter().map(|k| k as u8).collect(),
    }
}

fn plan_to_pb(p: Plan) -> pb::Plan {
    pb::Plan {
        assignment: p.assignment,
        age: p.age,
        delivered: p.delivered,
        via: p.via.into_iter().map(u32::from).collect(),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::weights::Published;
    use boxpush_learner::ppo::Learner;
    use boxpush_learner::train::scenario_for;
    use pb::policy_server::Policy as _;
    use std::time::Duration;

    /// A warehouse policy (scripted hierarchy, so every call also plans) served with the given
    /// batching, and raw observations of `envs` different envs.
    fn served(max_batch: usize, envs: usize) -> (PolicySvc, Vec<Vec<f32>>) {
        served_with(max_batch, envs, &[])
    }

    /// [`served`] with config overrides (`key=value`).
    fn served_with(max_batch: usize, envs: usize, sets: &[&str]) -> (PolicySvc, Vec<Vec<f32>>) {
        served_on("warehouse", max_batch, envs, sets)
    }

    /// [`served_with`] on another scenario.
    fn served_on(
        scenario: &str,
        max_batch: usize,
        envs: usize,
        sets: &[&str],
    ) -> (PolicySvc, Vec<Vec<f32>>) {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        let cfg = TrainConfig::resolve(Some(scenario), None, None, &sets).unwrap();
        let (sc, spec) = scenario_for(&cfg).unwrap();
        let learner = Learner::new(cfg.clone(), spec).unwrap();
        let (_tx, rx) = watch::channel(Arc::new(Published {
            version: 7,
            bytes: learner.actor_weights().unwrap().into(),
            complete: false,
            stage: 0,
        }));
        let env_spec = sc.spec().clone();
        let per_env = env_spec.agents * env_spec.obs_dim;
        let venv = boxpush_sim::VecEnv::new(
            sc,
            boxpush_sim::VecEnvConfig {
                num_envs: envs,
                seed: 3,
                group_size: 1,
                threads: 1,
            },
        )
        .unwrap();
        let obs = venv.obs.chunks(per_env).map(<[f32]>::to_vec).collect();
        let limits = ActLimits {
            max_batch,
            ..ActLimits::default()
        };
        let state = PolicyState::new(&cfg, env_spec, rx, "test".into(), limits).unwrap();
        (PolicySvc::new(state), obs)
    }

    async fn act_all(svc: &PolicySvc, obs: &[Vec<f32>], rounds: usize) -> Vec<Vec<f32>> {
        let mut last = Vec::new();
        for _ in 0..rounds {
            let calls: Vec<_> = obs
                .iter()
                .map(|o| {
                    let (svc, o) = (svc.clone(), o.clone());
                    tokio::spawn(async move {
                        let r = svc
                            .act(Request::new(pb::ActRequest {
                                obs: o,
                                num_envs: 1,
                                deterministic: true,
                                seed: 0,
                                plans: vec![],
                            }))
                            .await
                            .unwrap()
                            .into_inner();
                        assert_eq!(r.policy_version, 7);
                        r.actions
                    })
                })
                .collect();
            last = Vec::with_capacity(calls.len());
            for c in calls {
                last.push(c.await.unwrap());
            }
        }
        last
    }

    /// Concurrent calls that share forwards get what each would get alone, and none is left
    /// waiting (a lost hand-off of the lead would hang a round: the timeout catches it).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn batched_calls_answer_as_unbatched_ones_and_none_is_stranded() {
        let (alone, obs) = served(1, 48);
        let (batched, _) = served(DEFAULT_MAX_BATCH, 48);
        let (pairs, _) = served(2, 48);
        let want = act_all(&alone, &obs, 1).await;
        for svc in [&batched, &pairs] {
            let got = tokio::time::timeout(Duration::from_secs(120), act_all(svc, &obs, 30))
                .await
                .expect("a call was left waiting for a forward");
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                assert_eq!(g.len(), w.len());
                for (a, b) in g.iter().zip(w) {
                    assert!((a - b).abs() < 1e-5, "{a} vs {b}");
                }
            }
        }
        // Different envs act differently (the comparison above is not vacuous).
        assert!(want.iter().any(|w| w != &want[0]));
    }

    /// `GetPolicyInfo` names the high level and says whether a learned one decides jointly.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn policy_info_names_the_high_level_and_its_joint_form() {
        for (sets, level, joint) in [
            (&[][..], "scripted", false),
            // A learned level decides jointly unless told otherwise.
            (&["hierarchy.kind=learned"][..], "learned", true),
            (
                &["hierarchy.kind=learned", "hierarchy.joint=false"][..],
                "learned",
                false,
            ),
        ] {
            let (svc, _) = served_with(1, 1, sets);
            let info = svc
                .get_policy_info(Request::new(pb::PolicyInfoRequest {}))
                .await
                .unwrap()
                .into_inner();
            assert_eq!(
                (info.hierarchy.as_str(), info.joint),
                (level, joint),
                "{sets:?}"
            );
            assert_eq!((info.scenario.as_str(), info.agents), ("warehouse", 4));
        }
    }

    /// A learned level that chooses waypoints hands each box's route back in the plan, takes
    /// it again on the next call, and refuses a route it does not have; choosing boxes only
    /// (the default), its plans carry no routes.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn plans_carry_each_boxs_route_and_a_bad_route_is_refused() {
        let act = |svc: PolicySvc, obs: Vec<f32>, plans: Vec<pb::Plan>| async move {
            svc.act(Request::new(pb::ActRequest {
                obs,
                num_envs: 1,
                deterministic: true,
                seed: 0,
                plans,
            }))
            .await
        };
        let (svc, obs) = served_on(
            "warehouse-clutter",
            1,
            1,
            &["hierarchy.kind=learned", "hierarchy.choose_waypoints=true"],
        );
        let r = act(svc.clone(), obs[0].clone(), vec![]).await.unwrap();
        let plan = r.into_inner().plans.remove(0);
        assert_eq!(plan.via.len(), 6, "one route per box: {plan:?}");
        assert!(plan.via.iter().all(|&k| k < 2), "{plan:?}");
        let again = act(svc.clone(), obs[0].clone(), vec![plan.clone()]).await;
        assert_eq!(again.unwrap().into_inner().plans[0].via.len(), 6);
        for via in [vec![2; 6], vec![0; 5]] {
            let bad = pb::Plan {
                via,
                ..plan.clone()
            };
            let e = act(svc.clone(), obs[0].clone(), vec![bad])
                .await
                .unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
            assert!(e.message().contains("via"), "{e}");
        }
        let (boxes_only, obs) = served_on("warehouse-clutter", 1, 1, &["hierarchy.kind=learned"]);
        let r = act(boxes_only, obs[0].clone(), vec![]).await.unwrap();
        assert!(r.into_inner().plans[0].via.is_empty());
    }
}
