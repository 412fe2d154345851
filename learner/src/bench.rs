//! `boxpush bench update`: the PPO update alone, on synthetic data of given shapes, so the
//! update core can be timed against PyTorch's (bench/peers/torch_update.py runs the same
//! update: 2-layer tanh MLP actor and critic, state-independent log-std Normal or Beta head,
//! clipped surrogate + value loss + entropy, Adam, global grad-norm clip 0.5).

use std::time::Instant;

use boxpush_sim::Trajectory;
use boxpush_sim::scenario::ObsStructure;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::TrainConfig;
use crate::error::Result;
use crate::ppo::Learner;
use boxpush_policy::dist::DistKind;
use boxpush_policy::model::NetSpec;

/// Shapes of a `bench update`.
#[derive(Clone, Debug)]
pub struct UpdateBench {
    /// `ippo`, `mappo`, … (the critic and advantage parts matter).
    pub algo: crate::algo::Algo,
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub act_dim: usize,
    /// Samples per update.
    pub batch: usize,
    /// Samples per minibatch.
    pub minibatch: usize,
    /// Epochs per update.
    pub epochs: usize,
    /// Hidden width (two layers).
    pub hidden: usize,
    /// Action distribution.
    pub dist: DistKind,
    /// Timed updates (after one warm-up).
    pub repeats: usize,
}

/// What `bench update --json` prints.
#[derive(Clone, Debug, Serialize)]
pub struct UpdateBenchReport {
    /// Algorithm.
    pub algo: String,
    /// Distribution.
    pub dist: String,
    /// Shapes.
    pub obs_dim: usize,
    /// Shapes.
    pub act_dim: usize,
    /// Shapes.
    pub batch: usize,
    /// Shapes.
    pub minibatch: usize,
    /// Shapes.
    pub epochs: usize,
    /// Shapes.
    pub hidden: usize,
    /// Gradient steps per update.
    pub gradient_steps: usize,
    /// Mean wall time of one update (advantages + all epochs), milliseconds.
    pub ms_per_update: f64,
    /// Fastest of the timed updates.
    pub ms_min: f64,
    /// Timed updates.
    pub repeats: usize,
}

/// Runs the benchmark.
pub fn bench_update(b: &UpdateBench) -> Result<UpdateBenchReport> {
    let mut cfg = TrainConfig::resolve(
        Some("push-one"),
        Some(b.algo),
        None,
        &[
            format!("model.hidden=[{0},{0}]", b.hidden),
            format!("ppo.update_epochs={}", b.epochs),
            format!(
                "ppo.num_minibatches={}",
                (b.batch / b.minibatch.max(1)).max(1)
            ),
            format!("model.dist={}", b.dist),
            "model.obs_norm=false".into(),
            "ppo.reward_scale=false".into(),
            "ppo.decoupled=false".into(),
        ],
    )?;
    cfg.rollout.num_envs = 1;
    cfg.rollout.num_steps = b.batch;
    let spec = NetSpec {
        agents: 1,
        obs_dim: b.obs_dim,
        state_dim: b.obs_dim,
        action_dim: b.act_dim,
        low: vec![-1.0; b.act_dim],
        high: vec![1.0; b.act_dim],
        pos_offset: 0,
        vel_offset: 2.min(b.obs_dim.saturating_sub(2)),
        structure: ObsStructure {
            own: b.obs_dim,
            own_flags: vec![],
            entities: vec![],
            tail: 0,
            tail_flags: vec![],
        },
    };
    let mut learner = Learner::new(cfg.clone(), spec)?;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut chunk = || -> Trajectory {
        let n = b.batch;
        let g = |rng: &mut ChaCha8Rng, k: usize, s: f32| -> Vec<f32> {
            (0..k).map(|_| rng.random_range(-s..s)).collect()
        };
        let actions = match b.dist {
            DistKind::Normal => g(&mut rng, n * b.act_dim, 1.0),
            DistKind::Beta => g(&mut rng, n * b.act_dim, 0.99),
        };
        Trajectory {
            steps: n,
            envs: 1,
            agents: 1,
            obs_dim: b.obs_dim,
            state_dim: b.obs_dim,
            action_dim: b.act_dim,
            obs: g(&mut rng, n * b.obs_dim, 1.0),
            state: g(&mut rng, n * b.obs_dim, 1.0),
            actions,
            logp: vec![-1.5; n],
            rewards: g(&mut rng, n, 1.0),
            agent_rewards: Vec::new(),
            terminated: (0..n).map(|i| i % 200 == 199).collect(),
            truncated: vec![false; n],
            valid: vec![true; n],
            bootstrap: Vec::new(),
            last_obs: g(&mut rng, b.obs_dim, 1.0),
            last_state: g(&mut rng, b.obs_dim, 1.0),
            group_size: 1,
            policy_version: 0,
            stage: 0,
            actor_id: "bench".into(),
            episodes: Vec::new(),
            high: Default::default(),
        }
    };
    let warm = chunk();
    learner.update(std::slice::from_ref(&warm))?;
    let mut times = Vec::new();
    for _ in 0..b.repeats.max(1) {
        let c = chunk();
        let t = Instant::now();
        let (stats, _) = learner.update(std::slice::from_ref(&c))?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        if let Some(r) = stats.refused {
            return Err(crate::error::LearnerError::non_finite(r));
        }
    }
    let mb = (b.batch / b.minibatch.max(1)).max(1);
    Ok(UpdateBenchReport {
        algo: b.algo.to_string(),
        dist: b.dist.to_string(),
        obs_dim: b.obs_dim,
        act_dim: b.act_dim,
        batch: b.batch,
        minibatch: b.minibatch,
        epochs: b.epochs,
        hidden: b.hidden,
        gradient_steps: mb * b.epochs,
        ms_per_update: times.iter().sum::<f64>() / times.len() as f64,
        ms_min: times.iter().copied().fold(f64::INFINITY, f64::min),
        repeats: times.len(),
    })
}
