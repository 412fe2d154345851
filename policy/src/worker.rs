//! A rollout worker and the two small traits it talks through: a [`TrajectorySink`] for
//! chunks and a [`WeightSource`] for weights. Inline training connects them with an
//! in-process [`LocalLink`]; actor processes plug in gRPC without touching the worker.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use candle_nn::VarMap;

use boxpush_sim::{Scenario, Trajectory};

use crate::agent::{Agent, build_agent};
use crate::config::RolloutConfig;
use crate::error::Result;
use crate::model::import;
use crate::rollout::Collector;

/// Where rollout workers send chunks.
pub trait TrajectorySink {
    /// Hands over one chunk.
    fn submit(&mut self, traj: Trajectory) -> Result<()>;
}

/// Where rollout workers get weights.
pub trait WeightSource {
    /// The newest weights if they changed since the last call: `(version, safetensors bytes)`.
    fn latest(&mut self) -> Result<Option<(u64, Vec<u8>)>>;
}

/// A rollout worker: envs plus a local policy copy.
pub struct Worker {
    collector: Collector,
    varmap: VarMap,
    agent: Agent,
    /// Version of the weights the local policy runs.
    pub version: u64,
    /// Curriculum stage of the envs.
    pub stage: u32,
    steps: usize,
    id: String,
    lockstep: bool,
    lockstep_lag: u64,
}

impl Worker {
    /// Builds a worker for `cfg`; `index` offsets its env seeds so workers never share envs.
    pub fn new(
        cfg: &RolloutConfig,
        scenario: Arc<dyn Scenario>,
        index: u64,
        id: &str,
    ) -> Result<Self> {
        let (varmap, agent) = build_agent(&cfg.arch, scenario.spec(), &cfg.hierarchy)?;
        let seed = cfg
            .seed
            .wrapping_mul(1_000_003)
            .wrapping_add(index * 100_000);
        let mut collector =
            Collector::new(scenario, cfg.num_envs, cfg.group_size, seed, cfg.threads)?;
        collector.stage = cfg.stage;
        Ok(Self {
            collector,
            varmap,
            agent,
            version: 0,
            stage: cfg.stage,
            steps: cfg.steps,
            id: id.to_string(),
            lockstep: cfg.lockstep,
            lockstep_lag: cfg.lockstep_lag,
        })
    }

    /// Whether the run asks actors to wait for the weights each chunk trains.
    pub fn lockstep(&self) -> bool {
        self.lockstep
    }

    /// With lockstep, how many versions a chunk may lag the weights that train it.
    pub fn lockstep_lag(&self) -> u64 {
        self.lockstep_lag
    }

    /// Applies new weights if there are any, then collects and submits one chunk.
    pub fn run_once(
        &mut self,
        weights: &mut dyn WeightSource,
        sink: &mut dyn TrajectorySink,
    ) -> Result<()> {
        self.sync(weights)?;
        self.collect_into(sink)
    }

    /// Collects one chunk with the current local policy and submits it.
    pub fn collect_into(&mut self, sink: &mut dyn TrajectorySink) -> Result<()> {
        let t = self
            .collector
            .collect(&self.agent, self.steps, self.version, &self.id)?;
        sink.submit(t)
    }

    /// Applies new weights if there are any. Bad weights are refused and the old ones kept.
    pub fn sync(&mut self, weights: &mut dyn WeightSource) -> Result<()> {
        if let Some((v, bytes)) = weights.latest()? {
            import(&self.varmap, "", &bytes)?;
            self.version = v;
        }
        Ok(())
    }

    /// See [`Collector::set_stop_flag`].
    pub fn set_stop_flag(&mut self, flag: Arc<AtomicBool>) {
        self.collector.set_stop_flag(flag);
    }

    /// The local policy.
    pub fn agent(&self) -> &Agent {
        &self.agent
    }
}

/// In-process link between a worker and the learner.
#[derive(Default)]
pub struct LocalLink {
    queue: VecDeque<Trajectory>,
    weights: Option<(u64, Vec<u8>)>,
}

impl LocalLink {
    /// Publishes weights for the worker.
    pub fn publish(&mut self, version: u64, bytes: Vec<u8>) {
        self.weights = Some((version, bytes));
    }

    /// Takes every queued chunk.
    pub fn take(&mut self) -> Vec<Trajectory> {
        self.queue.drain(..).collect()
    }
}

impl TrajectorySink for LocalLink {
    fn submit(&mut self, traj: Trajectory) -> Result<()> {
        self.queue.push_back(traj);
        Ok(())
    }
}

impl WeightSource for LocalLink {
    fn latest(&mut self) -> Result<Option<(u64, Vec<u8>)>> {
        Ok(self.weights.take())
    }
}
