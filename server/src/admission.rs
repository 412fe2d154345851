//! Admission: every rule a trajectory chunk from the wire must pass before it may reach the
//! training queue, checked once, in one place, with a typed [`RejectReason`].
//!
//! The order is cheapest first, so a hostile peer pays for the work it causes:
//! 1. the run and the session ([`Gate::admit`]): run complete, unknown session, struck
//!    session, duplicate chunk id (the high-water mark is checked and advanced under one
//!    lock, so two streams of one session cannot both get an id in);
//! 2. the chunk's structure ([`structure`]): every array's length against the chunk's own
//!    dims, every float finite, the high-level decisions and bootstrap entries in range;
//! 3. the run's shape ([`ChunkRules::shape`]): dims, grouping and the arrays this run
//!    trains on (the high level's task reward, the teacher's choices);
//! 4. the policy version: not newer than the learner's, at most `max_policy_lag` older;
//! 5. value bounds ([`ChunkBounds`]): what a behaviour policy on this scenario can produce.
//!
//! A chunk that passes is safe to train on; the training core does not check it again.
//! Inline training feeds the update from its own rollout worker and skips admission.

use std::collections::VecDeque;
use std::sync::Mutex;

use boxpush_learner::config::TrainConfig;
use boxpush_policy::dist::DistKind;
use boxpush_policy::hierarchy::{HierarchyKind, HighReward, hl_field, hl_per_box, hl_routes};
use boxpush_policy::model::NetSpec;
use boxpush_proto::pb;
use boxpush_sim::Trajectory;

use crate::sessions::Sessions;

/// Why a chunk was refused: what the peer should do about it, not prose.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RejectReason {
    /// The run has reached its budget; nothing will be trained again.
    RunComplete,
    /// The session is not known (expired, or the learner restarted): register again.
    UnknownSession,
    /// The session's chunks made updates non-finite `max_strikes` times.
    Struck,
    /// A chunk id at or below the session's high-water mark.
    Duplicate,
    /// Lengths that disagree with the chunk's own dims, or non-finite values.
    Malformed,
    /// Dims, grouping or required arrays that are not this run's.
    Shape,
    /// A chunk of another curriculum stage.
    Stage,
    /// A policy version newer than the learner's.
    FutureVersion,
    /// A policy version more than `max_policy_lag` behind.
    Stale,
    /// Values no behaviour policy on this scenario produces.
    Bounds,
    /// The learner is shutting down.
    ShuttingDown,
}

impl RejectReason {
    /// Every reason, in wire order.
    pub const ALL: [RejectReason; 11] = [
        Self::RunComplete,
        Self::UnknownSession,
        Self::Struck,
        Self::Duplicate,
        Self::Malformed,
        Self::Shape,
        Self::Stage,
        Self::FutureVersion,
        Self::Stale,
        Self::Bounds,
        Self::ShuttingDown,
    ];

    /// The `reason` label of `boxpush_chunks_rejected_total`.
    pub fn label(self) -> &'static str {
        match self {
            Self::RunComplete => "run_complete",
            Self::UnknownSession => "unknown_session",
            Self::Struck => "struck",
            Self::Duplicate => "duplicate",
            Self::Malformed => "malformed",
            Self::Shape => "shape",
            Self::Stage => "stage",
            Self::FutureVersion => "future_version",
            Self::Stale => "stale",
            Self::Bounds => "bounds",
            Self::ShuttingDown => "shutting_down",
        }
    }

    /// The value on the wire (`PushAck.reject`).
    pub fn wire(self) -> pb::RejectReason {
        match self {
            Self::RunComplete => pb::RejectReason::RunComplete,
            Self::UnknownSession => pb::RejectReason::UnknownSession,
            Self::Struck => pb::RejectReason::Struck,
            Self::Duplicate => pb::RejectReason::Duplicate,
            Self::Malformed => pb::RejectReason::Malformed,
            Self::Shape => pb::RejectReason::Shape,
            Self::Stage => pb::RejectReason::Stage,
            Self::FutureVersion => pb::RejectReason::FutureVersion,
            Self::Stale => pb::RejectReason::Stale,
            Self::Bounds => pb::RejectReason::Bounds,
            Self::ShuttingDown => pb::RejectReason::ShuttingDown,
        }
    }
}

/// A refused chunk: the typed reason and a sentence for people (logs, the ack's `reason`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rejection {
    /// What the peer should act on.
    pub reason: RejectReason,
    /// What exactly was wrong.
    pub message: String,
}

impl Rejection {
    fn new(reason: RejectReason, message: impl Into<String>) -> Self {
        Self {
            reason,
            message: message.into(),
        }
    }
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({})", self.message, self.reason.label())
    }
}

/// Value bounds a chunk must respect: what a behaviour policy on this scenario can produce,
/// with generous margins. A chunk outside them cannot be honest data and would only poison
/// the update (huge but finite rewards or observations make losses overflow).
#[derive(Clone, Debug, PartialEq)]
pub struct ChunkBounds {
    /// |team and per-robot reward| per step.
    pub max_abs_reward: f32,
    /// |observation| and |state| entries.
    pub max_abs_obs: f32,
    /// Behaviour log-probs must lie in `[min_logp, max_logp] × action_dim` (a density can
    /// exceed 1, but not by e^20 per dimension for any policy this learner trains).
    pub min_logp: f32,
    /// See `min_logp`.
    pub max_logp: f32,
    /// Normal actions are sampled unbounded and clipped by the env, and the policy's mean may
    /// drift past the box. An action of dimension d may lie up to `action_sigmas × σ_d` past
    /// `[−M_d, M_d]`, where σ is the std of the policy version that produced the chunk and
    /// `M_d` the larger of the box widened by `action_slack` and that version's bound on its
    /// mean over every observation ([`ActionEnvelope`]). Beta actions must stay inside the box
    /// (up to 1e-3).
    pub action_slack: f32,
    /// See `action_slack`: 8 stds, so an honest sample is refused with probability about
    /// 1e-15 per dimension.
    pub action_sigmas: f32,
}

impl Default for ChunkBounds {
    fn default() -> Self {
        Self {
            max_abs_reward: 1e3,
            max_abs_obs: 1e3,
            min_logp: -1e3,
            max_logp: 20.0,
            action_slack: 10.0,
            action_sigmas: 8.0,
        }
    }
}

/// What a Normal policy version can sample, for bounding its chunks' actions: its std and a
/// bound on its mean over every observation, per action dimension (both computed by the
/// learner from its own weights, never taken from a peer).
#[derive(Clone, Debug, PartialEq)]
pub struct ActionEnvelope {
    /// The policy's state-independent std.
    pub std: Vec<f32>,
    /// A bound on |mean| (`Actor::mean_bound`); empty when the network gives none.
    pub mean_bound: Vec<f32>,
}

impl ActionEnvelope {
    fn std(&self, d: usize) -> f32 {
        self.std.get(d).copied().unwrap_or(0.0)
    }

    fn mean_bound(&self, d: usize) -> f32 {
        self.mean_bound.get(d).copied().unwrap_or(0.0)
    }

    /// The wider of two envelopes, entry by entry.
    fn widest(self, other: &Self) -> Self {
        let max = |a: &[f32], b: &[f32]| -> Vec<f32> {
            (0..a.len().max(b.len()))
                .map(|i| {
                    let x = a.get(i).copied().unwrap_or(0.0);
                    x.max(b.get(i).copied().unwrap_or(0.0))
                })
                .collect()
        };
        Self {
            std: max(&self.std, &other.std),
            mean_bound: max(&self.mean_bound, &other.mean_bound),
        }
    }
}

/// Index of the first value of `v` for which `bad` holds. Chunks are megabytes of floats: an
/// early-exit scan runs one element at a time, so this scans blocks with a branch-free fold
/// (which vectorises) and looks for the index only inside a block that holds one.
pub fn first_where(v: &[f32], bad: impl Fn(f32) -> bool + Copy) -> Option<usize> {
    const BLOCK: usize = 512;
    for (b, block) in v.chunks(BLOCK).enumerate() {
        if block.iter().fold(false, |acc, &x| acc | bad(x)) {
            return block.iter().position(|&x| bad(x)).map(|i| b * BLOCK + i);
        }
    }
    None
}

/// The chunk's internal consistency: every array's length against the chunk's own dims, every
/// float finite, decisions and bootstrap entries inside the chunk. Everything after this may
/// index the arrays by the dims.
fn structure(t: &Trajectory) -> Result<(), String> {
    let (steps, e, n) = (t.steps, t.envs, t.agents);
    let checks = [
        ("obs", t.obs.len(), steps * e * n * t.obs_dim),
        ("state", t.state.len(), steps * e * t.state_dim),
        ("actions", t.actions.len(), steps * e * n * t.action_dim),
        ("logp", t.logp.len(), steps * e * n),
        ("rewards", t.rewards.len(), steps * e),
        ("terminated", t.terminated.len(), steps * e),
        ("truncated", t.truncated.len(), steps * e),
        ("valid", t.valid.len(), steps * e),
        ("last_obs", t.last_obs.len(), e * n * t.obs_dim),
        ("last_state", t.last_state.len(), e * t.state_dim),
    ];
    if !t.agent_rewards.is_empty() && t.agent_rewards.len() != steps * e * n {
        return Err(format!(
            "agent_rewards has {} values, expected {} (or none)",
            t.agent_rewards.len(),
            steps * e * n
        ));
    }
    for (name, got, want) in checks {
        if got != want {
            return Err(format!("{name} has {got} values, expected {want}"));
        }
    }
    if steps == 0 || e == 0 || n == 0 {
        return Err("empty trajectory".into());
    }
    if t.group_size == 0 || !e.is_multiple_of(t.group_size) {
        return Err(format!(
            "envs {e} is not a multiple of group_size {}",
            t.group_size
        ));
    }
    let floats: [(&str, &[f32]); 8] = [
        ("obs", &t.obs),
        ("state", &t.state),
        ("actions", &t.actions),
        ("logp", &t.logp),
        ("rewards", &t.rewards),
        ("agent_rewards", &t.agent_rewards),
        ("last_obs", &t.last_obs),
        ("last_state", &t.last_state),
    ];
    for (name, v) in floats {
        if let Some(i) = first_where(v, |x| !x.is_finite()) {
            return Err(format!("{name}[{i}] is not finite ({})", v[i]));
        }
    }
    let h = &t.high;
    if h.dim > 0 || !h.rows.is_empty() {
        let d = h.rows.len();
        let hl = [
            ("high.obs", h.obs.len(), d * n * h.dim),
            ("high.actions", h.actions.len(), d * n),
            ("high.logp", h.logp.len(), d * n),
            ("high.last_obs", h.last_obs.len(), e * n * h.dim),
        ];
        for (name, got, want) in hl {
            if got != want {
                return Err(format!("{name} has {got} values, expected {want}"));
            }
        }
        // Optional arrays: empty, or their full shape.
        for (name, got, want) in [
            ("high.rewards", h.rewards.len(), steps * e),
            ("high.robot_rewards", h.robot_rewards.len(), steps * e * n),
            ("high.forced", h.forced.len(), d * n),
            ("high.teacher", h.teacher.len(), d * n),
        ] {
            if got != 0 && got != want {
                return Err(format!("{name} has {got} values, expected 0 or {want}"));
            }
        }
        if h.rows.windows(2).any(|w| w[0] >= w[1])
            || h.rows.last().is_some_and(|r| *r as usize >= steps * e)
        {
            return Err("high.rows must increase and lie within the chunk".into());
        }
        for (name, v) in [
            ("high.obs", &h.obs),
            ("high.actions", &h.actions),
            ("high.logp", &h.logp),
            ("high.last_obs", &h.last_obs),
            ("high.rewards", &h.rewards),
            ("high.robot_rewards", &h.robot_rewards),
            ("high.teacher", &h.teacher),
        ] {
            if let Some(i) = first_where(v, |x| !x.is_finite()) {
                return Err(format!("{name}[{i}] is not finite"));
            }
        }
    }
    for b in &t.bootstrap {
        if b.t as usize >= steps || b.env as usize >= e {
            return Err(format!(
                "bootstrap at t={} env={} is out of range",
                b.t, b.env
            ));
        }
        if b.obs.len() != n * t.obs_dim || b.state.len() != t.state_dim {
            return Err("bootstrap has the wrong shape".into());
        }
        if b.obs.iter().chain(&b.state).any(|x| !x.is_finite()) {
            return Err("bootstrap is not finite".into());
        }
        if !t.truncated[b.t as usize * e + b.env as usize] {
            return Err(format!(
                "bootstrap at t={} env={} is not a truncated step",
                b.t, b.env
            ));
        }
    }
    Ok(())
}

/// What a run requires of every chunk's content: its network spec, the parts of its config
/// that decide which arrays it trains on, and the value bounds.
#[derive(Clone, Debug)]
pub struct ChunkRules {
    spec: NetSpec,
    scenario: String,
    hierarchy: HierarchyKind,
    high_reward: HighReward,
    teacher: bool,
    grouped: bool,
    group_size: usize,
    dist: DistKind,
    boxes: usize,
    /// Candidate routes per box among a learned level's choices.
    routes: usize,
    bounds: ChunkBounds,
}

impl ChunkRules {
    /// The rules of the run `cfg` with network spec `spec`.
    pub fn new(cfg: &TrainConfig, spec: NetSpec, bounds: ChunkBounds) -> Self {
        Self {
            spec,
            scenario: cfg.scenario.clone(),
            hierarchy: cfg.hierarchy.kind,
            high_reward: cfg.hierarchy.high_reward,
            teacher: cfg.hierarchy.teacher_weight() > 0.0,
            grouped: cfg.algo.parts().grouped,
            group_size: cfg.rollout.group_size,
            dist: cfg.model.dist,
            boxes: cfg.env.small_boxes + cfg.env.large_boxes,
            routes: hl_routes(&cfg.hierarchy, cfg.env.shelves.count > 0),
            bounds,
        }
    }

    /// Every content rule, in one pass: structure, the run's shape and the value bounds.
    /// `envelope` describes the Normal policy version that produced the chunk (`None` when
    /// unknown or for a Beta policy: the box and its fixed slack alone apply).
    pub fn check(
        &self,
        t: &Trajectory,
        envelope: Option<&ActionEnvelope>,
    ) -> Result<(), Rejection> {
        structure(t).map_err(|m| Rejection::new(RejectReason::Malformed, m))?;
        self.shape(t)
            .map_err(|m| Rejection::new(RejectReason::Shape, m))?;
        self.bounds(t, envelope)
            .map_err(|m| Rejection::new(RejectReason::Bounds, m))
    }

    /// The chunk against the run: dims, grouping, and the arrays this run trains on.
    fn shape(&self, t: &Trajectory) -> Result<(), String> {
        let s = &self.spec;
        if t.agents != s.agents
            || t.obs_dim != s.obs_dim
            || t.state_dim != s.state_dim
            || t.action_dim != s.action_dim
        {
            return Err(format!(
                "shape mismatch: chunk has agents={} obs_dim={} state_dim={} action_dim={}, the run expects {} {} {} {} (scenario `{}`, hierarchy {})",
                t.agents,
                t.obs_dim,
                t.state_dim,
                t.action_dim,
                s.agents,
                s.obs_dim,
                s.state_dim,
                s.action_dim,
                self.scenario,
                self.hierarchy
            ));
        }
        if self.grouped && t.group_size != self.group_size {
            return Err(format!(
                "group_size {} but the learner uses {}",
                t.group_size, self.group_size
            ));
        }
        let decisions = !t.high.rows.is_empty();
        let learned = self.hierarchy == HierarchyKind::Learned && decisions;
        if learned && self.high_reward == HighReward::Task && t.high.rewards.is_empty() {
            return Err(
                "high.rewards is empty: this run trains its high level on the task reward \
                 (hierarchy.high_reward = task), which every chunk with high-level decisions must \
                 carry (an actor built before the task reward sends none)"
                    .into(),
            );
        }
        if learned && self.high_reward == HighReward::Target && t.high.robot_rewards.is_empty() {
            return Err(
                "high.robot_rewards is empty: this run pays each robot's high-level choice with \
                 its own share of the task reward (hierarchy.high_reward = target), which every \
                 chunk with high-level decisions must carry (an actor built before it sends none)"
                    .into(),
            );
        }
        if self.teacher && decisions && t.high.teacher.is_empty() {
            return Err(
                "high.teacher is empty: this run trains its high level toward the scripted one \
                 (hierarchy.teacher_coef > 0), which every chunk with high-level decisions must \
                 carry"
                    .into(),
            );
        }
        Ok(())
    }

    /// Values no behaviour policy on this scenario produces.
    fn bounds(&self, t: &Trajectory, envelope: Option<&ActionEnvelope>) -> Result<(), String> {
        let (s, b) = (&self.spec, &self.bounds);
        let over = |name: &str, v: &[f32], lim: f32| -> Result<(), String> {
            match first_where(v, |x| x.abs() > lim) {
                Some(i) => Err(format!("{name}[{i}] = {} exceeds ±{lim}", v[i])),
                None => Ok(()),
            }
        };
        over("rewards", &t.rewards, b.max_abs_reward)?;
        over("agent_rewards", &t.agent_rewards, b.max_abs_reward)?;
        over("obs", &t.obs, b.max_abs_obs)?;
        over("state", &t.state, b.max_abs_obs)?;
        over("last_obs", &t.last_obs, b.max_abs_obs)?;
        over("last_state", &t.last_state, b.max_abs_obs)?;
        for bs in &t.bootstrap {
            over("bootstrap.obs", &bs.obs, b.max_abs_obs)?;
            over("bootstrap.state", &bs.state, b.max_abs_obs)?;
        }
        let a = t.action_dim as f32;
        let (lo, hi) = (b.min_logp * a, b.max_logp * a);
        if let Some(i) = first_where(&t.logp, |x| x < lo || x > hi) {
            return Err(format!(
                "logp[{i}] = {} is outside [{lo}, {hi}]: no {}-dimensional {} policy gives that log-probability",
                t.logp[i], t.action_dim, self.dist
            ));
        }
        // Per dimension, the range an honest sample can take (see `ChunkBounds::action_slack`).
        let range: Vec<(f32, f32)> = (0..s.action_dim)
            .map(|d| match self.dist {
                DistKind::Normal => {
                    let m = envelope.map_or(0.0, |e| e.mean_bound(d));
                    let sd = b.action_sigmas * envelope.map_or(0.0, |e| e.std(d));
                    (
                        (s.low[d] - b.action_slack).min(-m) - sd,
                        (s.high[d] + b.action_slack).max(m) + sd,
                    )
                }
                DistKind::Beta => (s.low[d] - 1e-3, s.high[d] + 1e-3),
            })
            .collect();
        for (k, x) in t.actions.iter().enumerate() {
            let d = k % s.action_dim;
            let (lo, hi) = range[d];
            if *x < lo || *x > hi {
                return Err(format!(
                    "actions[{k}] = {x} is outside [{lo}, {hi}]: the box [{}, {}]{}",
                    s.low[d],
                    s.high[d],
                    match (self.dist, envelope) {
                        (DistKind::Normal, Some(e)) => format!(
                            " widened by {} or to the mean bound {} of policy version {}, plus {} stds of it (std {})",
                            b.action_slack,
                            e.mean_bound(d),
                            t.policy_version,
                            b.action_sigmas,
                            e.std(d)
                        ),
                        (DistKind::Normal, None) => format!(" widened by {}", b.action_slack),
                        (DistKind::Beta, _) => " of a Beta policy".into(),
                    }
                ));
            }
        }
        let h = &t.high;
        over("high.obs", &h.obs, b.max_abs_obs)?;
        over("high.last_obs", &h.last_obs, b.max_abs_obs)?;
        over("high.rewards", &h.rewards, b.max_abs_reward)?;
        over("high.robot_rewards", &h.robot_rewards, b.max_abs_reward)?;
        let (routes, per_box) = (self.routes, hl_per_box(self.routes));
        let choices = (self.boxes * routes + 1) as f32;
        let own = h.dim.saturating_sub(self.boxes * per_box);
        for (name, v) in [("high.actions", &h.actions), ("high.teacher", &h.teacher)] {
            for (i, &x) in v.iter().enumerate() {
                if x < 0.0 || x >= choices || x.fract() != 0.0 {
                    return Err(format!(
                        "{name}[{i}] = {x} is not one of the {choices} choices (a box along one of its {routes} routes, box-major, or the last for none)",
                    ));
                }
                // A box (and route) must be choosable (its flag in the decision's
                // observation): the policy masks the others out, and their log-probability is
                // not a number to train on.
                let c = x as usize;
                let (bx, k) = (c / routes, c % routes);
                let flag = own + bx * per_box + hl_field::route_mask(k);
                if bx < self.boxes && h.obs.get(i * h.dim + flag).is_some_and(|&f| f < 0.5) {
                    return Err(format!(
                        "{name}[{i}] = {x} picks a box or route its decision's observation marks as not choosable"
                    ));
                }
            }
        }
        if let Some(i) = first_where(&h.logp, |x| x > 1e-4 || x < b.min_logp) {
            return Err(format!(
                "high.logp[{i}] = {} is outside [{}, 0]: a categorical choice has probability at most 1",
                h.logp[i], b.min_logp
            ));
        }
        for e in &t.episodes {
            if !e.ret.is_finite()
                || e.ret.abs() > b.max_abs_reward * e.length.max(1) as f32
                || !(0.0..=1.0).contains(&e.delivered_frac)
                || e.components.iter().any(|c| !c.is_finite())
            {
                return Err("an episode summary holds impossible values".into());
            }
        }
        Ok(())
    }
}

/// Where the run stands, as admission sees it.
#[derive(Clone, Copy, Debug)]
pub struct RunState {
    /// Version of the current weights.
    pub version: u64,
    /// Curriculum stage being trained.
    pub stage: u32,
    /// The budget is spent.
    pub complete: bool,
}

/// The learner's door: the session and version rules plus the content rules, and the action
/// envelopes that bound a Normal chunk's actions by the version that made them.
#[derive(Debug)]
pub struct Gate {
    rules: ChunkRules,
    max_policy_lag: u64,
    max_strikes: u32,
    idle_secs: u64,
    /// The Normal policy's envelope per published version, for the versions still within
    /// `max_policy_lag` (oldest first).
    envelopes: Mutex<VecDeque<(u64, ActionEnvelope)>>,
}

impl Gate {
    /// A gate for `rules`; sessions idle for `idle_secs` are named in the unknown-session
    /// message.
    pub fn new(rules: ChunkRules, max_policy_lag: u64, max_strikes: u32, idle_secs: u64) -> Self {
        Self {
            rules,
            max_policy_lag,
            max_strikes,
            idle_secs,
            envelopes: Mutex::new(VecDeque::new()),
        }
    }

    /// Records the envelope of the Normal policy published as `version` (call it for every
    /// published version; versions past `max_policy_lag` are forgotten).
    pub fn note_policy(&self, version: u64, envelope: ActionEnvelope) {
        tracing::debug!(
            version,
            std_max = envelope.std.iter().copied().fold(0.0f32, f32::max),
            mean_bound_max = envelope.mean_bound.iter().copied().fold(0.0f32, f32::max),
            "action envelope"
        );
        let mut q = self.envelopes.lock().unwrap_or_else(|p| p.into_inner());
        q.retain(|(v, _)| *v != version);
        q.push_back((version, envelope));
        while q.len() as u64 > self.max_policy_lag + 1 {
            q.pop_front();
        }
    }

    /// The envelope of policy `version`: its own if recorded, else the widest recorded (a
    /// version from before a restart), else `None` (a Beta policy, or none recorded yet).
    fn envelope(&self, version: u64) -> Option<ActionEnvelope> {
        let q = self.envelopes.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((_, e)) = q.iter().find(|(v, _)| *v == version) {
            return Some(e.clone());
        }
        q.iter()
            .map(|(_, e)| e)
            .cloned()
            .reduce(|a, b| a.widest(&b))
    }

    /// Admits one wire chunk or says why not. `sessions` is locked only for the session rules
    /// (and the high-water mark), never while a chunk is converted or scanned.
    pub fn admit(
        &self,
        chunk: pb::TrajectoryChunk,
        sessions: &Mutex<Sessions>,
        run: RunState,
    ) -> Result<Trajectory, Rejection> {
        use RejectReason as R;
        if run.complete {
            return Err(Rejection::new(R::RunComplete, "the run is complete"));
        }
        let chunk_id = chunk.chunk_id;
        let token = chunk.session.clone();
        {
            let mut all = sessions.lock().unwrap_or_else(|p| p.into_inner());
            let strikes = match all.get_mut(&token) {
                Some(s) => {
                    let actor = s.actor_id.clone();
                    all.record(&actor).strikes
                }
                None => 0,
            };
            let Some(s) = all.get_mut(&token) else {
                return Err(Rejection::new(
                    R::UnknownSession,
                    format!(
                        "unknown actor session `{token}`: call Register first (sessions expire after {} s idle)",
                        self.idle_secs
                    ),
                ));
            };
            if strikes >= self.max_strikes {
                return Err(Rejection::new(
                    R::Struck,
                    format!(
                        "{} is refused: {strikes} of its chunks made updates non-finite",
                        s.actor_id
                    ),
                ));
            }
            if chunk_id < s.next_chunk {
                return Err(Rejection::new(
                    R::Duplicate,
                    format!(
                        "duplicate or out-of-order chunk {chunk_id} from {} (next expected id ≥ {})",
                        s.actor_id, s.next_chunk
                    ),
                ));
            }
            s.next_chunk = chunk_id + 1;
        }
        let t =
            Trajectory::try_from(chunk).map_err(|e| Rejection::new(R::Malformed, e.to_string()))?;
        if t.stage != run.stage {
            return Err(Rejection::new(
                R::Stage,
                format!(
                    "chunk of curriculum stage {} but the run is at stage {}: register again for the stage's config",
                    t.stage, run.stage
                ),
            ));
        }
        if t.policy_version > run.version {
            return Err(Rejection::new(
                R::FutureVersion,
                format!(
                    "policy version {} is newer than the learner's {}",
                    t.policy_version, run.version
                ),
            ));
        }
        let behind = run.version - t.policy_version;
        if behind > self.max_policy_lag {
            return Err(Rejection::new(
                R::Stale,
                format!(
                    "stale: policy version {} is {behind} behind the learner's {} (max_policy_lag = {})",
                    t.policy_version, run.version, self.max_policy_lag
                ),
            ));
        }
        let envelope = self.envelope(t.policy_version);
        self.rules.check(&t, envelope.as_ref())?;
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::first_where;

    #[test]
    fn first_where_finds_the_first_bad_value_across_blocks() {
        let mut v = vec![0.5f32; 2000];
        assert_eq!(first_where(&v, |x| !x.is_finite()), None);
        v[1500] = f32::NAN;
        v[1700] = f32::INFINITY;
        assert_eq!(first_where(&v, |x| !x.is_finite()), Some(1500));
        v[511] = -3.0;
        v[512] = 7.0;
        assert_eq!(first_where(&v, |x| x.abs() > 2.0), Some(511));
        assert_eq!(first_where(&v, |x| x > 2.0), Some(512));
        assert_eq!(first_where(&[], |x| x > 0.0), None);
    }
}
