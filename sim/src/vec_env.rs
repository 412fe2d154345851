//! `VecEnv`: B independent envs in one process, stepped in a tight loop.
//!
//! Buffers are flat and time-step-major friendly: `obs` is `[B, N, obs_dim]`, `state` is
//! `[B, state_dim]`, rewards `[B]` (team) and `[B, N]` (per agent). `terminated` and `truncated`
//! are separate flags. When an env finishes, its last observation is copied to `final_obs` /
//! `final_state` (what a learner bootstraps from at truncation) and the env auto-resets, so `obs`
//! already holds the next episode's first observation.
//!
//! Seeding: env i draws its start states from its own ChaCha8 stream seeded with `seed + i`.
//! Group reset (`group_size = G > 1`): envs `[gG, (g+1)G)` form a group that starts every episode
//! from the same state, drawn from the group leader's stream. A member whose episode ends waits
//! (inactive, zero reward, not stepped) until the whole group has ended; then the group resets
//! together. GRPO and TGRPO need exactly this: G complete episodes from one start state.

use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::error::{Result, SimError};
use crate::scenario::{EnvSpec, Info, NUM_COMPONENTS, Scenario};
use crate::world::{ENVS_PER_WORLD, FNV_OFFSET, Shard, World, fnv};

/// How a `VecEnv` is laid out.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct VecEnvConfig {
    /// Number of envs B.
    pub num_envs: usize,
    /// Base seed; env i uses `seed + i`.
    pub seed: u64,
    /// 1 for independent envs; G > 1 for group reset (B must be a multiple of G).
    pub group_size: usize,
    /// Worker threads for stepping (1 = the calling thread only).
    pub threads: usize,
}

impl Default for VecEnvConfig {
    fn default() -> Self {
        Self {
            num_envs: 1,
            seed: 0,
            group_size: 1,
            threads: 1,
        }
    }
}

/// Summary of one finished episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeStats {
    /// Env index.
    pub env: usize,
    /// Group index (`env / group_size`).
    pub group: usize,
    /// Undiscounted team return.
    pub ret: f32,
    /// Steps taken.
    pub length: u32,
    /// All boxes delivered (terminated, not truncated).
    pub success: bool,
    /// Fraction of boxes delivered.
    pub delivered_frac: f32,
    /// Fraction of the large boxes delivered (NaN-free: 0 when there are none).
    #[serde(default)]
    pub large_frac: f32,
    /// Fraction of the small boxes delivered (0 when there are none).
    #[serde(default)]
    pub small_frac: f32,
    /// Return per reward component.
    pub components: [f32; NUM_COMPONENTS],
    /// Step of the episode's last delivery (0: none).
    #[serde(default)]
    pub last_delivery: u32,
    /// `delivery_steps[k]`: the step of the episode's (k+1)-th delivery (0: none), for the
    /// first [`TRACKED_DELIVERIES`].
    #[serde(default)]
    pub delivery_steps: [u32; TRACKED_DELIVERIES],
    /// Boxes left undelivered at the end.
    #[serde(default)]
    pub boxes_left: u32,
    /// Of them, those pinned against an arena wall ([`World::walls_pinning`]).
    #[serde(default)]
    pub left_on_wall: u32,
    /// Of them, those pinned in a corner (by two walls).
    #[serde(default)]
    pub left_in_corner: u32,
}

/// How many deliveries per episode [`EpisodeStats::delivery_steps`] times.
pub const TRACKED_DELIVERIES: usize = 16;

struct Slot {
    world: World,
    rng: ChaCha8Rng,
    prev_dist: Vec<f32>,
    ret: f32,
    comps: [f32; NUM_COMPONENTS],
    hash: u64,
    active: bool,
    held: bool,
    /// Boxes delivered so far, and the step of the last delivery.
    delivered: usize,
    last_delivery: u32,
    delivery_steps: [u32; TRACKED_DELIVERIES],
}

/// Envs `[k·K, (k+1)·K)` and the rapier world they share (K = envs per world).
struct Block {
    shard: Shard,
    slots: Vec<Slot>,
}

/// Per-env output buffers for one step, borrowed disjointly so envs can step on threads.
struct Out<'a> {
    obs: &'a mut [f32],
    state: &'a mut [f32],
    reward: &'a mut f32,
    agent_reward: &'a mut [f32],
    agent_task: &'a mut [f32],
    components: &'a mut [f32; NUM_COMPONENTS],
    terminated: &'a mut bool,
    truncated: &'a mut bool,
    final_obs: &'a mut [f32],
    final_state: &'a mut [f32],
}

/// One env's clipped actions, output buffers and `was_active` flag for a step.
type EnvIo<'a> = (&'a [f32], Out<'a>, &'a mut bool);

/// B envs of one scenario.
pub struct VecEnv {
    scenario: Arc<dyn Scenario>,
    cfg: VecEnvConfig,
    blocks: Vec<Block>,
    per_world: usize,
    clipped: Vec<f32>,
    /// Observations `[B, N, obs_dim]`.
    pub obs: Vec<f32>,
    /// Global states `[B, state_dim]`.
    pub state: Vec<f32>,
    /// Team reward of the last step `[B]`.
    pub reward: Vec<f32>,
    /// Per-agent rewards `[B, N]`.
    pub agent_reward: Vec<f32>,
    /// Each agent's share of the task reward `[B, N]` (its target box's task terms and the
    /// time cost; [`Scenario::reward`]).
    pub agent_task: Vec<f32>,
    /// Reward components of the last step `[B]`.
    pub components: Vec<[f32; NUM_COMPONENTS]>,
    /// Episode ended because the task was done.
    pub terminated: Vec<bool>,
    /// Episode ended at the step limit.
    pub truncated: Vec<bool>,
    /// Last observation of an episode that just ended (valid where terminated or truncated).
    pub final_obs: Vec<f32>,
    /// Last global state of an episode that just ended.
    pub final_state: Vec<f32>,
    /// Whether each env took part in the last step (always true without group reset).
    pub was_active: Vec<bool>,
    finished: Vec<EpisodeStats>,
}

impl VecEnv {
    /// Builds B envs and resets them all; envs share rapier worlds [`ENVS_PER_WORLD`] at a time.
    pub fn new(scenario: Arc<dyn Scenario>, cfg: VecEnvConfig) -> Result<Self> {
        Self::with_envs_per_world(scenario, cfg, ENVS_PER_WORLD)
    }

    /// [`VecEnv::new`] with `k` envs per rapier world (1: a world per env). Env i always sits in
    /// place `i % k` of world `i / k`, so its trajectory depends on its seed and `k`, never on
    /// the batch size or the thread count. Benchmarks vary `k`; everything else uses the
    /// default.
    pub fn with_envs_per_world(
        scenario: Arc<dyn Scenario>,
        cfg: VecEnvConfig,
        k: usize,
    ) -> Result<Self> {
        if k == 0 {
            return Err(SimError::InvalidValue {
                key: "envs_per_world".into(),
                reason: "must be at least 1".into(),
            });
        }
        if cfg.num_envs == 0 {
            return Err(SimError::InvalidValue {
                key: "num_envs".into(),
                reason: "must be at least 1".into(),
            });
        }
        if cfg.group_size == 0 || !cfg.num_envs.is_multiple_of(cfg.group_size) {
            return Err(SimError::InvalidValue {
                key: "group_size".into(),
                reason: format!(
                    "num_envs ({}) must be a positive multiple of group_size ({})",
                    cfg.num_envs, cfg.group_size
                ),
            });
        }
        let spec = scenario.spec().clone();
        let (b, n) = (cfg.num_envs, spec.agents);
        let mut blocks: Vec<Block> = Vec::with_capacity(b.div_ceil(k));
        for i in 0..b {
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(i as u64));
            if i % k == 0 {
                blocks.push(Block {
                    shard: Shard::new(scenario.config(), k),
                    slots: Vec::with_capacity(k.min(b - i)),
                });
            }
            let Some(block) = blocks.last_mut() else {
                unreachable!("a block was pushed for env 0");
            };
            let layout = scenario.sample_layout(&mut rng);
            let world = block.shard.insert(scenario.config(), &layout);
            block.slots.push(Slot {
                world,
                rng,
                prev_dist: vec![0.0; scenario.memory_len()],
                ret: 0.0,
                comps: [0.0; NUM_COMPONENTS],
                hash: FNV_OFFSET,
                active: true,
                held: false,
                delivered: 0,
                last_delivery: 0,
                delivery_steps: [0; TRACKED_DELIVERIES],
            });
        }
        let mut v = Self {
            scenario,
            clipped: vec![0.0; b * n * spec.action_dim],
            obs: vec![0.0; b * n * spec.obs_dim],
            state: vec![0.0; b * spec.state_dim],
            reward: vec![0.0; b],
            agent_reward: vec![0.0; b * n],
            agent_task: vec![0.0; b * n],
            components: vec![[0.0; NUM_COMPONENTS]; b],
            terminated: vec![false; b],
            truncated: vec![false; b],
            final_obs: vec![0.0; b * n * spec.obs_dim],
            final_state: vec![0.0; b * spec.state_dim],
            was_active: vec![true; b],
            finished: Vec::new(),
            blocks,
            per_world: k,
            cfg,
        };
        if v.cfg.group_size > 1 {
            for g in 0..v.num_groups() {
                v.reset_group(g);
            }
        }
        for i in 0..b {
            v.after_reset(i);
        }
        Ok(v)
    }

    /// The scenario's spec.
    pub fn spec(&self) -> &EnvSpec {
        self.scenario.spec()
    }

    /// The scenario.
    pub fn scenario(&self) -> &Arc<dyn Scenario> {
        &self.scenario
    }

    /// Number of envs.
    pub fn num_envs(&self) -> usize {
        self.cfg.num_envs
    }

    /// Number of groups (`num_envs / group_size`).
    pub fn num_groups(&self) -> usize {
        self.cfg.num_envs / self.cfg.group_size
    }

    /// Layout config.
    pub fn config(&self) -> &VecEnvConfig {
        &self.cfg
    }

    fn slot(&self, i: usize) -> &Slot {
        &self.blocks[i / self.per_world].slots[i % self.per_world]
    }

    fn slot_mut(&mut self, i: usize) -> &mut Slot {
        &mut self.blocks[i / self.per_world].slots[i % self.per_world]
    }

    /// Envs per rapier world.
    pub fn envs_per_world(&self) -> usize {
        self.per_world
    }

    /// World of env `i` (read-only: scripted policies and renderers look at it).
    pub fn world(&self, i: usize) -> &World {
        &self.slot(i).world
    }

    /// Fingerprint of env `i`'s trajectory so far (what [`VecEnv::state_hash`] combines).
    pub fn env_hash(&self, i: usize) -> u64 {
        self.slot(i).hash
    }

    /// Progress of env `i`.
    pub fn info(&self, i: usize) -> Info {
        self.scenario.info(&self.slot(i).world)
    }

    /// Whether env `i` will be stepped (false while it waits for its group).
    pub fn active(&self, i: usize) -> bool {
        self.slot(i).active
    }

    /// Holds env `i`: it is not stepped (and reports `was_active = false`) until released.
    /// Group rollouts use this to stop a group after one episode per chunk.
    pub fn set_held(&mut self, i: usize, held: bool) {
        self.slot_mut(i).held = held;
    }

    /// Takes the episodes finished since the last call, in the order they finished.
    pub fn drain_episodes(&mut self) -> Vec<EpisodeStats> {
        std::mem::take(&mut self.finished)
    }

    /// Combined fingerprint of every env's trajectory so far (positions, velocities, contacts and
    /// rewards at every step, in env order).
    pub fn state_hash(&self) -> u64 {
        let mut h = FNV_OFFSET;
        for s in self.blocks.iter().flat_map(|b| &b.slots) {
            fnv(&mut h, s.hash);
        }
        h
    }

    fn reset_group(&mut self, g: usize) {
        let gs = self.cfg.group_size;
        let leader = g * gs;
        let scenario = Arc::clone(&self.scenario);
        let layout = scenario.sample_layout(&mut self.slot_mut(leader).rng);
        for i in leader..leader + gs {
            self.relayout(i, &layout);
            self.slot_mut(i).active = true;
        }
    }

    /// Puts env `i` back to the start state `layout`.
    fn relayout(&mut self, i: usize, layout: &crate::world::Layout) {
        let k = self.per_world;
        let block = &mut self.blocks[i / k];
        block.shard.relayout(&mut block.slots[i % k].world, layout);
    }

    /// Sets the box each robot of env `i` is assigned to (a high-level layer's decision). It
    /// shapes the robots' rewards (approach, explore, `target` credit), never the physics.
    /// Cleared at every reset.
    pub fn set_targets(&mut self, i: usize, targets: &[Option<usize>]) {
        let w = &mut self.slot_mut(i).world;
        for (t, v) in w.targets.iter_mut().zip(targets) {
            *t = *v;
        }
    }

    /// Sets the route each box of env `i` is pushed along (a learned high level's choice of
    /// waypoint, `World::routes`; a box beyond `via`, route 0). R_dist is the decrease of the
    /// chosen route's length, so a change of route pays the change in length at the next step
    /// (the shaping stays a potential: re-based, a detour's progress would be paid and the
    /// way back free). Cleared at every reset.
    pub fn set_routes(&mut self, i: usize, via: &[u8]) {
        let w = &mut self.slot_mut(i).world;
        for (b, r) in w.routes.iter_mut().enumerate() {
            *r = via.get(b).copied().unwrap_or(0);
        }
    }

    /// Refreshes bookkeeping and observations of env `i` after its world was rebuilt.
    fn after_reset(&mut self, i: usize) {
        let spec = self.scenario.spec();
        let (n, od, sd) = (spec.agents, spec.obs_dim, spec.state_dim);
        let k = self.per_world;
        let s = &mut self.blocks[i / k].slots[i % k];
        self.scenario.init_memory(&s.world, &mut s.prev_dist);
        s.ret = 0.0;
        s.comps = [0.0; NUM_COMPONENTS];
        s.delivered = 0;
        s.last_delivery = 0;
        s.delivery_steps = [0; TRACKED_DELIVERIES];
        for a in 0..n {
            let at = (i * n + a) * od;
            self.scenario
                .observe(&s.world, a, &mut self.obs[at..at + od]);
        }
        self.scenario
            .global_state(&s.world, &mut self.state[i * sd..(i + 1) * sd]);
    }

    /// Steps every active env with `actions` (`[B, N, action_dim]`). Out-of-range values are
    /// clipped to the declared bounds; a non-finite value rejects the whole call before any env
    /// moves, so no state is corrupted.
    pub fn step(&mut self, actions: &[f32]) -> Result<()> {
        let spec = self.scenario.spec().clone();
        let (b, n, ad) = (self.cfg.num_envs, spec.agents, spec.action_dim);
        if actions.len() != b * n * ad {
            return Err(SimError::ActionShape {
                got: actions.len(),
                expected: b * n * ad,
                agents: b * n,
                dim: ad,
            });
        }
        for (k, &a) in actions.iter().enumerate() {
            if !a.is_finite() {
                return Err(SimError::NonFiniteAction {
                    agent: k / ad,
                    dim: k % ad,
                    value: a,
                });
            }
            let j = k % (n * ad);
            self.clipped[k] = a.clamp(spec.action_low[j], spec.action_high[j]);
        }
        let threads = self.cfg.threads.clamp(1, b);
        let (od, sd) = (spec.obs_dim, spec.state_dim);
        let scenario = &*self.scenario;
        // Disjoint per-env views of every buffer.
        let outs = self
            .obs
            .chunks_mut(n * od)
            .zip(self.state.chunks_mut(sd))
            .zip(self.reward.iter_mut())
            .zip(
                self.agent_reward
                    .chunks_mut(n)
                    .zip(self.agent_task.chunks_mut(n)),
            )
            .zip(self.components.iter_mut())
            .zip(self.terminated.iter_mut())
            .zip(self.truncated.iter_mut())
            .zip(self.final_obs.chunks_mut(n * od))
            .zip(self.final_state.chunks_mut(sd))
            .map(
                |(
                    (
                        (
                            (
                                ((((obs, state), reward), (agent_reward, agent_task)), components),
                                terminated,
                            ),
                            truncated,
                        ),
                        final_obs,
                    ),
                    final_state,
                )| Out {
                    obs,
                    state,
                    reward,
                    agent_reward,
                    agent_task,
                    components,
                    terminated,
                    truncated,
                    final_obs,
                    final_state,
                },
            );
        let k = self.per_world;
        let mut per_env = self
            .clipped
            .chunks(n * ad)
            .zip(outs)
            .zip(self.was_active.iter_mut())
            .map(|((a, o), w)| (a, o, w));
        let mut work: Vec<(&mut Block, Vec<EnvIo>)> = self
            .blocks
            .iter_mut()
            .map(|bl| {
                let envs = per_env.by_ref().take(bl.slots.len()).collect();
                (bl, envs)
            })
            .collect();
        let mut results: Vec<Option<EpisodeStats>> = vec![None; b];
        let gs = self.cfg.group_size;
        let threads = threads.min(work.len());
        if threads == 1 {
            for (c, ((bl, envs), r)) in work.iter_mut().zip(results.chunks_mut(k)).enumerate() {
                step_block(scenario, c * k, bl, envs, r, gs);
            }
        } else {
            let per = work.len().div_ceil(threads);
            std::thread::scope(|sc| {
                for (t, (wchunk, rchunk)) in work
                    .chunks_mut(per)
                    .zip(results.chunks_mut(per * k))
                    .enumerate()
                {
                    sc.spawn(move || {
                        for (c, ((bl, envs), r)) in
                            wchunk.iter_mut().zip(rchunk.chunks_mut(k)).enumerate()
                        {
                            step_block(scenario, (t * per + c) * k, bl, envs, r, gs);
                        }
                    });
                }
            });
        }
        drop(work);
        // Resets happen after the parallel part so RNG use stays in env order.
        for (i, r) in results.into_iter().enumerate() {
            if let Some(ep) = r {
                self.finished.push(ep);
                if self.cfg.group_size == 1 {
                    let scenario = Arc::clone(&self.scenario);
                    let layout = scenario.sample_layout(&mut self.slot_mut(i).rng);
                    self.relayout(i, &layout);
                    self.after_reset(i);
                }
            }
        }
        if self.cfg.group_size > 1 {
            let gs = self.cfg.group_size;
            for g in 0..self.num_groups() {
                if (g * gs..(g + 1) * gs).all(|i| !self.slot(i).active) {
                    self.reset_group(g);
                    for i in g * gs..(g + 1) * gs {
                        self.after_reset(i);
                    }
                }
            }
        }
        Ok(())
    }
}

/// Steps the envs of one block (env indices from `first`): the physics of all of them at once,
/// then each env's rewards and observations. Envs that wait or are held get no forces and keep
/// their state (their robots are at rest at a start state, or their episode is over).
fn step_block(
    scenario: &dyn Scenario,
    first: usize,
    bl: &mut Block,
    envs: &mut [EnvIo],
    results: &mut [Option<EpisodeStats>],
    group_size: usize,
) {
    for (s, (_, _, w)) in bl.slots.iter().zip(envs.iter_mut()) {
        **w = s.active && !s.held;
    }
    for _ in 0..bl.shard.substeps() {
        for (s, (a, _, w)) in bl.slots.iter_mut().zip(envs.iter()) {
            bl.shard.apply(&mut s.world, w.then_some(*a));
        }
        bl.shard.step_physics();
        for (s, (_, _, w)) in bl.slots.iter().zip(envs.iter()) {
            if **w {
                bl.shard.limit_speed(&s.world);
            }
        }
    }
    for (j, ((s, (_, o, w)), r)) in bl
        .slots
        .iter_mut()
        .zip(envs.iter_mut())
        .zip(results.iter_mut())
        .enumerate()
    {
        *o.terminated = false;
        *o.truncated = false;
        if !**w {
            *o.reward = 0.0;
            o.agent_reward.fill(0.0);
            o.agent_task.fill(0.0);
            *o.components = [0.0; NUM_COMPONENTS];
            continue;
        }
        bl.shard.finish_step(&mut s.world);
        *r = finish_one(scenario, first + j, s, o, group_size);
    }
}

/// Rewards, observations and episode end of env `i`, whose physics just stepped; returns the
/// episode summary if it just ended.
fn finish_one(
    scenario: &dyn Scenario,
    i: usize,
    s: &mut Slot,
    o: &mut Out,
    group_size: usize,
) -> Option<EpisodeStats> {
    let spec = scenario.spec();
    let (n, od, sd) = (spec.agents, spec.obs_dim, spec.state_dim);
    let r = scenario.reward(&mut s.world, &mut s.prev_dist, o.agent_reward, o.agent_task);
    *o.reward = r.team;
    *o.components = r.components;
    s.ret += r.team;
    for (c, v) in s.comps.iter_mut().zip(r.components) {
        *c += v;
    }
    let delivered = s.world.boxes.iter().filter(|b| b.delivered).count();
    if delivered > s.delivered {
        for k in s.delivered..delivered.min(TRACKED_DELIVERIES) {
            s.delivery_steps[k] = s.world.t;
        }
        s.delivered = delivered;
        s.last_delivery = s.world.t;
    }
    s.world.hash_into(&mut s.hash);
    fnv(&mut s.hash, r.team.to_bits() as u64);
    for a in 0..n {
        scenario.observe(&s.world, a, &mut o.obs[a * od..(a + 1) * od]);
    }
    scenario.global_state(&s.world, &mut o.state[..sd]);
    let term = scenario.terminated(&s.world);
    let trunc = !term && s.world.t >= spec.max_steps;
    *o.terminated = term;
    *o.truncated = trunc;
    if !(term || trunc) {
        return None;
    }
    o.final_obs.copy_from_slice(o.obs);
    o.final_state.copy_from_slice(o.state);
    let info = scenario.info(&s.world);
    if group_size > 1 {
        s.active = false;
    }
    Some(EpisodeStats {
        env: i,
        group: i / group_size,
        ret: s.ret,
        length: s.world.t,
        success: term,
        delivered_frac: info.delivered as f32 / info.boxes.max(1) as f32,
        large_frac: info.delivered_large as f32 / info.large.max(1) as f32,
        small_frac: (info.delivered - info.delivered_large) as f32
            / (info.boxes - info.large).max(1) as f32,
        components: s.comps,
        last_delivery: s.last_delivery,
        delivery_steps: s.delivery_steps,
        boxes_left: (info.boxes - info.delivered) as u32,
        left_on_wall: info.left_on_wall as u32,
        left_in_corner: info.left_in_corner as u32,
    })
}

/// Means over a set of finished episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Summary {
    /// Mean undiscounted team return.
    pub mean_return: f32,
    /// Fraction of episodes that delivered every box.
    pub success_rate: f32,
    /// Mean fraction of boxes delivered.
    pub boxes_delivered_frac: f32,
    /// Mean fraction of large boxes delivered.
    pub large_delivered_frac: f32,
    /// Mean fraction of small boxes delivered.
    pub small_delivered_frac: f32,
    /// Mean episode length.
    pub mean_episode_steps: f32,
    /// Mean return per reward component (see `REWARD_COMPONENTS`).
    pub components: [f32; NUM_COMPONENTS],
    /// What the episodes that did not deliver every box have in common.
    pub unfinished: Unfinished,
    /// When the first, second, ... delivery of an episode came.
    pub delivery_times: DeliveryTimes,
}

/// Per delivery rank k (the episode's k-th box, whichever it was): the fraction of episodes
/// that delivered at least k boxes, and the mean step of their k-th delivery. A time limit that
/// binds shows as late last ranks; a team that gets stuck, as ranks that stop being reached
/// long before the end. Serialised as a list, one entry per rank reached by some episode.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DeliveryTimes {
    /// Fraction of episodes with at least k+1 deliveries.
    pub reached: [f32; TRACKED_DELIVERIES],
    /// Mean step of the (k+1)-th delivery over those episodes (0 when none).
    pub mean_step: [f32; TRACKED_DELIVERIES],
}

impl Serialize for DeliveryTimes {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> std::result::Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct Rank {
            k: usize,
            episodes_frac: f32,
            mean_step: f32,
        }
        let ranks: Vec<Rank> = (0..TRACKED_DELIVERIES)
            .filter(|&k| self.reached[k] > 0.0)
            .map(|k| Rank {
                k: k + 1,
                episodes_frac: self.reached[k],
                mean_step: self.mean_step[k],
            })
            .collect();
        ranks.serialize(ser)
    }
}

fn delivery_times(eps: &[EpisodeStats]) -> DeliveryTimes {
    let mut t = DeliveryTimes::default();
    let k = eps.len().max(1) as f32;
    for r in 0..TRACKED_DELIVERIES {
        let steps: Vec<f32> = eps
            .iter()
            .map(|e| e.delivery_steps[r])
            .filter(|&s| s > 0)
            .map(|s| s as f32)
            .collect();
        t.reached[r] = steps.len() as f32 / k;
        t.mean_step[r] = steps.iter().sum::<f32>() / steps.len().max(1) as f32;
    }
    t
}

/// The episodes that ran out of time before delivering every box: how far they got, and
/// whether they were still delivering when time ran out (the time limit binds) or had
/// stopped long before (stuck: a box against a wall, a pair that broke up, ...).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Unfinished {
    /// How many episodes.
    pub episodes: usize,
    /// Mean fraction of their boxes left undelivered.
    pub boxes_left_frac: f32,
    /// Mean step of their last delivery (0 for an episode with none).
    pub last_delivery_step: f32,
    /// Fraction of them whose last delivery came in the final quarter of the episode.
    pub delivering_at_the_end: f32,
    /// Of the boxes they left, the fraction that ended pinned against an arena wall (no robot
    /// fits between box and wall to push it off; [`World::walls_pinning`]).
    pub left_on_wall_frac: f32,
    /// Of the boxes they left, the fraction that ended pinned in a corner (immovable).
    pub left_in_corner_frac: f32,
    /// The fraction of them that left at least one box pinned against a wall.
    pub with_a_pinned_box: f32,
}

/// Summarises finished episodes.
pub fn summarize(eps: &[EpisodeStats]) -> Summary {
    let k = eps.len().max(1) as f32;
    let mut comps = [0.0; NUM_COMPONENTS];
    for e in eps {
        for (c, v) in comps.iter_mut().zip(e.components) {
            *c += v / k;
        }
    }
    let mean = |f: fn(&EpisodeStats) -> f32| eps.iter().map(f).sum::<f32>() / k;
    Summary {
        mean_return: mean(|e| e.ret),
        success_rate: eps.iter().filter(|e| e.success).count() as f32 / k,
        boxes_delivered_frac: mean(|e| e.delivered_frac),
        large_delivered_frac: mean(|e| e.large_frac),
        small_delivered_frac: mean(|e| e.small_frac),
        mean_episode_steps: mean(|e| e.length as f32),
        components: comps,
        unfinished: unfinished(eps),
        delivery_times: delivery_times(eps),
    }
}

fn unfinished(eps: &[EpisodeStats]) -> Unfinished {
    let un: Vec<&EpisodeStats> = eps.iter().filter(|e| !e.success).collect();
    let k = un.len().max(1) as f32;
    let left = un.iter().map(|e| e.boxes_left).sum::<u32>().max(1) as f32;
    let share = |f: fn(&EpisodeStats) -> u32| un.iter().map(|e| f(e)).sum::<u32>() as f32 / left;
    Unfinished {
        episodes: un.len(),
        boxes_left_frac: un.iter().map(|e| 1.0 - e.delivered_frac).sum::<f32>() / k,
        last_delivery_step: un.iter().map(|e| e.last_delivery as f32).sum::<f32>() / k,
        delivering_at_the_end: un
            .iter()
            .filter(|e| e.last_delivery > 0 && 4 * e.last_delivery >= 3 * e.length)
            .count() as f32
            / k,
        left_on_wall_frac: share(|e| e.left_on_wall),
        left_in_corner_frac: share(|e| e.left_in_corner),
        with_a_pinned_box: un.iter().filter(|e| e.left_on_wall > 0).count() as f32 / k,
    }
}
