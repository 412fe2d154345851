//! The training driver. Rollout workers (`boxpush_policy::rollout`) and the learner talk
//! through two small traits, a `TrajectorySink` and a `WeightSource`; inline training connects
//! them with an in-process `LocalLink`, and the distributed system swaps in gRPC without
//! touching the loop.

use std::collections::VecDeque;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use serde_json::json;

use boxpush_sim::{EpisodeStats, Scenario, Trajectory};

use crate::checkpoint;
use crate::config::TrainConfig;
use crate::error::{LearnerError, Result};
use crate::ppo::{Learner, PhaseTimes};
use crate::records::RunDir;
use boxpush_policy::model::NetSpec;
pub use boxpush_policy::rollout::{LocalLink, TrajectorySink, WeightSource, Worker};

/// Options of a training run that are not hyperparameters.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Run folder (records and checkpoints); none keeps nothing on disk.
    pub run_dir: Option<PathBuf>,
    /// Continue from the latest checkpoint in `run_dir`.
    pub resume: bool,
    /// Stop after this many updates in this process (tests, benchmarks).
    pub max_updates: Option<u64>,
    /// No progress output.
    pub quiet: bool,
}

/// Sliding window of recent training episodes.
#[derive(Default)]
pub struct EpisodeWindow {
    eps: VecDeque<EpisodeStats>,
    cap: usize,
    /// Episodes seen in total.
    pub total: u64,
}

impl EpisodeWindow {
    /// A window of `cap` episodes.
    pub fn new(cap: usize) -> Self {
        Self {
            eps: VecDeque::new(),
            cap: cap.max(1),
            total: 0,
        }
    }

    /// Adds finished episodes.
    pub fn extend(&mut self, eps: impl IntoIterator<Item = EpisodeStats>) {
        for e in eps {
            self.total += 1;
            self.eps.push_back(e);
            if self.eps.len() > self.cap {
                self.eps.pop_front();
            }
        }
    }

    /// Means over the window.
    pub fn summary(&self) -> boxpush_sim::Summary {
        let v: Vec<EpisodeStats> = self.eps.iter().copied().collect();
        boxpush_sim::summarize(&v)
    }

    /// Number of episodes in the window.
    pub fn len(&self) -> usize {
        self.eps.len()
    }

    /// Whether the window is empty.
    pub fn is_empty(&self) -> bool {
        self.eps.is_empty()
    }
}

/// What a finished run reports.
#[derive(Clone, Debug, Serialize)]
pub struct TrainSummary {
    /// Updates applied (total, including resumed ones).
    pub updates: u64,
    /// Env steps consumed.
    pub env_steps: u64,
    /// Success rate over the last `stats_window` training episodes.
    pub success_rate: f32,
    /// Mean return over the window.
    pub mean_return: f32,
    /// Boxes delivered over the window.
    pub boxes_delivered_frac: f32,
    /// Wall time of this process's training loop.
    pub wall_s: f64,
    /// Env steps per second of this process.
    pub sps: f64,
    /// Last checkpoint written.
    pub checkpoint: Option<PathBuf>,
    /// Updates refused for non-finite values.
    pub refused_updates: u64,
}

/// One metrics.jsonl row.
pub fn metrics_row(
    learner: &Learner,
    window: &EpisodeWindow,
    stats: &crate::ppo::UpdateStats,
    sps: f64,
) -> serde_json::Value {
    let w = window.summary();
    let (ret, success, boxes, len, comps) = (
        w.mean_return,
        w.success_rate,
        w.boxes_delivered_frac,
        w.mean_episode_steps,
        w.components,
    );
    let high = stats.high.clone().unwrap_or_default();
    let mut row = json!({
        "high/decisions": high.decisions,
        "high/entropy": high.entropy,
        "high/policy_loss": high.policy_loss,
        "high/value_loss": high.value_loss,
        "high/approx_kl": high.approx_kl,
        "high/clipfrac": high.clipfrac,
        "high/option_len": high.option_len,
        "high/none_frac": high.none_frac,
        "update": learner.updates,
        "global_step": learner.env_steps,
        "episodes": window.total,
        "policy_version": learner.version,
        "charts/SPS": sps,
        "charts/episodic_return": ret,
        "charts/success_rate": success,
        "charts/boxes_delivered": boxes,
        "charts/large_delivered": w.large_delivered_frac,
        "charts/small_delivered": w.small_delivered_frac,
        "charts/episodic_length": len,
        "charts/learning_rate": stats.learning_rate,
        "curriculum/stage": learner.stage,
        "reward/dist": comps[0],
        "reward/coop": comps[1],
        "reward/goal": comps[2],
        "reward/explore": comps[3],
        "reward/approach": comps[4],
        "reward/time": comps[5],
        "losses/policy_loss": stats.policy_loss,
        "losses/value_loss": stats.value_loss,
        "losses/entropy": stats.entropy,
        "losses/approx_kl": stats.approx_kl,
        "losses/old_approx_kl": stats.old_approx_kl,
        "losses/clipfrac": stats.clipfrac,
        "losses/explained_variance": stats.explained_variance,
        "losses/kl_ref": stats.kl_ref,
        "losses/grad_norm": stats.grad_norm,
        "losses/is_weight": stats.is_weight_mean,
        "losses/is_clipfrac": stats.is_clipfrac,
        "charts/policy_lag_mean": stats.policy_lag_mean,
        "charts/policy_lag_max": stats.policy_lag_max,
        "refused": stats.refused,
    });
    // Beside the rest: one more key in the macro above passes serde_json's recursion limit.
    row["high/forced_frac"] = json!(high.forced_frac);
    row["high/teacher_coef"] = json!(high.teacher_coef);
    row["high/teacher_ce"] = json!(high.teacher_ce);
    row["high/teacher_agree"] = json!(high.teacher_agree);
    row["high/learning_rate"] = json!(high.learning_rate);
    row
}

/// A progress display: a bar on a terminal, plain lines otherwise.
pub struct Progress {
    bar: Option<ProgressBar>,
    quiet: bool,
    last_line: Instant,
}

impl Progress {
    /// For a run of `total` env steps.
    pub fn new(total: u64, quiet: bool) -> Self {
        let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let b = ProgressBar::new(total);
            b.set_style(
                ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:30}] {human_pos}/{human_len} steps {msg}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            b
        });
        Self {
            bar,
            quiet,
            last_line: Instant::now(),
        }
    }

    /// Reports progress.
    pub fn update(&mut self, steps: u64, sps: f64, w: &boxpush_sim::Summary, update: u64) {
        let msg = format!(
            "SPS {sps:.0} boxes {:.2} success {:.2} return {:.1}",
            w.boxes_delivered_frac, w.success_rate, w.mean_return
        );
        if let Some(b) = &self.bar {
            b.set_position(steps);
            b.set_message(msg);
        } else if !self.quiet && self.last_line.elapsed().as_secs_f32() >= 5.0 {
            self.last_line = Instant::now();
            eprintln!("update {update} steps {steps} {msg}");
        }
    }

    /// Ends the display.
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}

/// Builds the scenario and network spec for a config.
pub fn scenario_for(cfg: &TrainConfig) -> Result<(Arc<dyn Scenario>, NetSpec)> {
    Ok(cfg.rollout().scenario()?)
}

/// The config a resumed run trains with: the run's own (from its latest checkpoint) with the
/// safe `overrides` applied; `flags` are the CLI's choices, which must match. `None` when
/// `run_dir` has no checkpoint yet (a resume of a run that never checkpointed starts from
/// scratch).
pub fn resume_config(
    run_dir: &std::path::Path,
    flags: crate::config::ResumeFlags<'_>,
    overrides: &[String],
) -> Result<Option<TrainConfig>> {
    let Ok(path) = checkpoint::resolve(run_dir) else {
        return Ok(None);
    };
    let (meta, _) = checkpoint::load(&path)?;
    Ok(Some(TrainConfig::resume_from(
        &meta.config,
        flags,
        overrides,
    )?))
}

/// Makes a learner, resuming from the run folder's latest checkpoint when asked.
pub fn make_learner(cfg: &TrainConfig, opts: &RunOptions) -> Result<(Learner, u64)> {
    let (_, spec) = scenario_for(cfg)?;
    if let (true, Some(dir)) = (opts.resume, &opts.run_dir)
        && let Ok(path) = checkpoint::resolve(dir)
    {
        let (learner, meta) = checkpoint::restore(&path, spec, Some(cfg.clone()))?;
        tracing::info!(path = %path.display(), updates = meta.updates, "resumed");
        return Ok((learner, meta.episodes));
    }
    let mut learner = Learner::new(cfg.clone(), spec)?;
    if !cfg.run.init_from.is_empty() {
        warm_start(&mut learner, std::path::Path::new(&cfg.run.init_from))?;
    }
    Ok((learner, 0))
}

/// Warm-starts `learner` from another run's checkpoint (`train --init-from`): every tensor
/// with the same name and shape is copied (actor, critic, observation statistics); the rest
/// keeps its fresh initialisation, and the optimiser and counters start afresh. With the
/// entity encoder every network tensor matches across scenarios with different numbers of
/// boxes and robots; a flat MLP's input layer does not.
pub fn warm_start(learner: &mut Learner, path: &std::path::Path) -> Result<()> {
    let path = checkpoint::resolve(path)?;
    let (meta, tensors) = checkpoint::load(&path)?;
    let (mut copied, mut skipped) = (0usize, Vec::new());
    for (name, var) in boxpush_policy::model::named_vars(&learner.model.varmap, "") {
        if boxpush_policy::model::is_buffer(&name) {
            continue;
        }
        match tensors.get(&name) {
            Some(t) if t.dims() == var.dims() => {
                var.set(t)?;
                copied += 1;
            }
            _ => skipped.push(name),
        }
    }
    if copied == 0 {
        return Err(LearnerError::NothingToWarmStart {
            path: path.display().to_string(),
        });
    }
    if let (Some(st), Some(saved)) = (learner.obs_stats.as_mut(), meta.obs_stats.as_ref())
        && st.mean.len() == saved.mean.len()
    {
        *st = saved.clone();
    }
    if let (Some(v), Some(saved)) = (learner.value_rms.as_mut(), meta.value_rms.as_ref()) {
        *v = saved.clone();
    }
    if let (Some(r), Some(saved)) = (learner.ret_rms.as_mut(), meta.ret_rms.as_ref()) {
        *r = saved.clone();
    }
    learner.write_obs_norm()?;
    learner.refresh_reference()?;
    tracing::info!(
        from = %path.display(),
        copied,
        fresh = skipped.len(),
        "warm start: copied matching tensors"
    );
    if !skipped.is_empty() {
        tracing::debug!(?skipped, "warm start: tensors left at their initialisation");
    }
    Ok(())
}

/// The learner side of a run, shared by inline training and the learner process: checks
/// chunks, updates, writes records and checkpoints.
pub struct Trainer {
    /// The learner.
    pub learner: Learner,
    /// Recent episodes.
    pub window: EpisodeWindow,
    records: Option<RunDir>,
    start: Instant,
    start_steps: u64,
    /// When the first update of this process ended, and the env steps then: steady-state
    /// SPS counts from here, so that process start-up, connecting actors and the first
    /// (warm-up) update weigh the same on the inline and the distributed path.
    steady_from: Option<(Instant, u64)>,
    /// Wall seconds the run had trained before this process (resume).
    wall_offset: f64,
    /// Last checkpoint written.
    pub last_checkpoint: Option<PathBuf>,
    /// Updates refused for non-finite values.
    pub refused: u64,
    progress: Progress,
    observer: Option<Observer>,
}

/// Updates between the curriculum's evals of the current stage.
pub const CURRICULUM_EVERY: u64 = 10;
/// Deterministic episodes of a curriculum eval.
pub const CURRICULUM_EPISODES: usize = 32;

/// A callback on every update ([`Trainer::observe`]).
type Observer = Box<dyn FnMut(&UpdateReport<'_>) + Send>;

/// What one update did, handed to the [`Trainer::observe`] callback (the learner process
/// records it as Prometheus series).
#[derive(Debug)]
pub struct UpdateReport<'a> {
    /// Env steps trained on so far.
    pub env_steps: u64,
    /// Updates applied so far.
    pub updates: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Version of the weights after the update.
    pub version: u64,
    /// Whether this update was refused (non-finite).
    pub refused: bool,
    /// Env steps per second of this process.
    pub sps: f64,
    /// Episode statistics over the stats window.
    pub window: &'a boxpush_sim::Summary,
    /// The update's phase times.
    pub times: &'a PhaseTimes,
    /// Collecting (or waiting for) the batch, milliseconds.
    pub rollout_ms: f64,
    /// The whole update, milliseconds.
    pub update_ms: f64,
    /// Policy lag of every trained chunk, in versions.
    pub lags: &'a [u64],
}

impl Trainer {
    /// Builds (or resumes) the learner and opens the run folder.
    pub fn new(cfg: &TrainConfig, opts: &RunOptions) -> Result<Self> {
        let (learner, episodes) = make_learner(cfg, opts)?;
        // A resume keeps the records up to its checkpoint (none at all when the run never
        // checkpointed: it starts over), so no update is counted twice.
        let resumed_at = opts.resume.then_some(learner.updates);
        let records = match &opts.run_dir {
            Some(d) => Some(RunDir::open(d, &learner.cfg, resumed_at)?),
            None => None,
        };
        let mut window = EpisodeWindow::new(learner.cfg.run.stats_window);
        window.total = episodes;
        let wall_offset = records.as_ref().map_or(0.0, RunDir::last_wall_s);
        Ok(Self {
            wall_offset,
            progress: Progress::new(learner.cfg.run.total_timesteps, opts.quiet),
            start_steps: learner.env_steps,
            learner,
            window,
            records,
            start: Instant::now(),
            steady_from: None,
            last_checkpoint: None,
            refused: 0,
            observer: None,
        })
    }

    /// Calls `f` after every update (applied or refused) with what it did.
    pub fn observe(&mut self, f: impl FnMut(&UpdateReport<'_>) + Send + 'static) {
        self.observer = Some(Box::new(f));
    }

    /// Whether the step budget (or the wall-time budget, when one is set) is used up.
    pub fn done(&self) -> bool {
        let wall = self.learner.cfg.run.max_wall_secs;
        self.learner.env_steps >= self.learner.cfg.run.total_timesteps
            || (wall > 0.0 && self.wall_s() >= wall)
    }

    /// Wall seconds this run has trained, across resumes.
    pub fn wall_s(&self) -> f64 {
        self.wall_offset + self.start.elapsed().as_secs_f64()
    }

    /// Env steps per second of the training loop: since this process's first update ended
    /// (before that, since it started training).
    pub fn sps(&self) -> f64 {
        let (t, s) = match self.steady_from {
            Some((t, s)) if self.learner.env_steps > s => (t, s),
            _ => (self.start, self.start_steps),
        };
        (self.learner.env_steps - s) as f64 / t.elapsed().as_secs_f64().max(1e-9)
    }

    /// One update on `batch`; `rollout_ms` is how long collecting it took (for timings.jsonl).
    /// The batch's episodes count toward the statistics only if the update is applied.
    pub fn step(
        &mut self,
        batch: Vec<Trajectory>,
        rollout_ms: f64,
    ) -> Result<crate::ppo::UpdateStats> {
        self.step_then(&batch, &[], rollout_ms, |_| Ok(()))
    }

    /// [`Trainer::step`], calling `applied` with the learner as soon as an update is applied
    /// and before the run's bookkeeping (progress, telemetry, metrics rows, checkpoints): a
    /// server publishes the new weights there, so lockstep actors collect while it writes.
    /// `ledger` names the batch's chunks (empty inline): an applied update records them in
    /// `ledger.jsonl` before its checkpoint.
    pub fn step_then(
        &mut self,
        batch: &[Trajectory],
        ledger: &[crate::records::LedgerEntry],
        rollout_ms: f64,
        mut applied: impl FnMut(&Learner) -> Result<()>,
    ) -> Result<crate::ppo::UpdateStats> {
        let version = self.learner.version;
        let ok = batch;
        let wall = self.learner.cfg.run.max_wall_secs;
        if wall > 0.0 {
            self.learner.wall_frac = (self.wall_s() / wall).min(1.0);
        }
        let t1 = Instant::now();
        let (stats, times) = self.learner.update(ok)?;
        let update_ms = t1.elapsed().as_secs_f64() * 1e3;
        if stats.refused.is_some() {
            self.refused += 1;
        } else {
            for t in ok {
                self.window.extend(t.episodes.iter().copied());
            }
            self.maybe_advance_stage()?;
            applied(&self.learner)?;
        }
        let sps = self.sps();
        if self.steady_from.is_none() && stats.refused.is_none() {
            self.steady_from = Some((Instant::now(), self.learner.env_steps));
        }
        let w = self.window.summary();
        let l = &self.learner;
        self.progress.update(l.env_steps, sps, &w, l.updates);
        let lags: Vec<u64> = ok
            .iter()
            .map(|t| version.saturating_sub(t.policy_version))
            .collect();
        if let Some(observe) = self.observer.as_mut() {
            observe(&UpdateReport {
                env_steps: l.env_steps,
                updates: l.updates,
                episodes: self.window.total,
                version: l.version,
                refused: stats.refused.is_some(),
                sps,
                window: &w,
                times: &times,
                rollout_ms,
                update_ms,
                lags: &lags,
            });
        }
        if let Some(r) = self.records.as_mut() {
            if stats.refused.is_none() && !ledger.is_empty() {
                r.ledger(l.updates, ledger)?;
            }
            let mut row = metrics_row(l, &self.window, &stats, sps);
            row["time/wall_s"] = json!(self.wall_offset + self.start.elapsed().as_secs_f64());
            r.metrics(&row)?;
            r.timings(&json!({
                "update": l.updates,
                "rollout": rollout_ms,
                "update_total": update_ms,
                "advantages": times.advantages,
                "forward": times.forward,
                "backward": times.backward,
                "optimizer_step": times.optimizer_step,
                "ref_forward": times.ref_forward,
            }))?;
            let every = l.cfg.run.checkpoint_interval;
            if stats.refused.is_none() && every > 0 && l.updates.is_multiple_of(every) {
                match checkpoint::save(&r.checkpoints(), l, self.window.total) {
                    Ok(p) => self.last_checkpoint = Some(p),
                    // A full disk must not kill the run: keep training, say so.
                    Err(e) => tracing::error!(error = %e, "checkpoint failed; training continues"),
                }
            }
        }
        Ok(stats)
    }

    /// Moves to the next curriculum stage once the learner's own measurement of the current
    /// policy on it reaches its `advance_at`: a deterministic eval of [`CURRICULUM_EPISODES`]
    /// episodes of the stage's scenario every [`CURRICULUM_EVERY`] updates. The episode
    /// summaries in chunks are peer-reported, so they feed the statistics, never this decision.
    fn maybe_advance_stage(&mut self) -> Result<()> {
        let cfg = &self.learner.cfg;
        let Some(st) = cfg.curriculum.get(self.learner.stage) else {
            return Ok(());
        };
        if !self.learner.updates.is_multiple_of(CURRICULUM_EVERY) {
            return Ok(());
        }
        let w = crate::eval::evaluate_weights(
            cfg,
            self.learner.stage,
            &self.learner.actor_weights()?,
            CURRICULUM_EPISODES,
            self.learner.updates,
        )?;
        tracing::debug!(stage = %st.name, boxes = w.boxes_delivered_frac, "curriculum eval");
        if w.boxes_delivered_frac >= st.advance_at {
            let next = cfg
                .curriculum
                .get(self.learner.stage + 1)
                .map_or("the run's own scenario config", |n| n.name.as_str());
            tracing::info!(
                stage = %st.name,
                boxes = w.boxes_delivered_frac,
                steps = self.learner.env_steps,
                next,
                "curriculum stage passed"
            );
            self.learner.stage += 1;
            let total = self.window.total;
            self.window = EpisodeWindow::new(cfg.run.stats_window);
            self.window.total = total;
        }
        Ok(())
    }

    /// Writes a final checkpoint (if there is a run folder).
    pub fn checkpoint(&mut self) -> Result<Option<PathBuf>> {
        if let Some(r) = self.records.as_ref() {
            self.last_checkpoint = Some(checkpoint::save(
                &r.checkpoints(),
                &self.learner,
                self.window.total,
            )?);
        }
        Ok(self.last_checkpoint.clone())
    }

    /// Final checkpoint and summary.
    pub fn finish(mut self) -> Result<TrainSummary> {
        self.finish_in_place()
    }

    /// Final checkpoint and summary, keeping the trainer (the learner process still serves
    /// its weights afterwards).
    pub fn finish_in_place(&mut self) -> Result<TrainSummary> {
        self.progress.finish();
        let checkpoint = self.checkpoint()?;
        let w = self.window.summary();
        let (mean_return, success_rate, boxes_delivered_frac) =
            (w.mean_return, w.success_rate, w.boxes_delivered_frac);
        Ok(TrainSummary {
            updates: self.learner.updates,
            env_steps: self.learner.env_steps,
            success_rate,
            mean_return,
            boxes_delivered_frac,
            wall_s: self.start.elapsed().as_secs_f64(),
            sps: self.sps(),
            checkpoint,
            refused_updates: self.refused,
        })
    }
}

/// Trains in one process: one worker and the learner over a [`LocalLink`].
pub fn train_inline(cfg: TrainConfig, opts: &RunOptions) -> Result<TrainSummary> {
    let mut trainer = Trainer::new(&cfg, opts)?;
    let cfg = trainer.learner.cfg.clone();
    let worker_at = |stage: usize, index: u64| -> Result<Worker> {
        let rc = cfg.rollout_at(stage)?;
        let (scenario, _) = rc.scenario()?;
        Ok(Worker::new(&rc, scenario, index, "inline")?)
    };
    let mut worker = worker_at(trainer.learner.stage, trainer.learner.updates)?;
    let mut link = LocalLink::default();
    link.publish(trainer.learner.version, trainer.learner.actor_weights()?);
    let mut done_here = 0u64;
    while !trainer.done() && opts.max_updates.is_none_or(|m| done_here < m) {
        if worker.stage as usize != trainer.learner.stage.min(cfg.curriculum.len()) {
            worker = worker_at(trainer.learner.stage, trainer.learner.updates)?;
            link.publish(trainer.learner.version, trainer.learner.actor_weights()?);
        }
        let t0 = Instant::now();
        worker.sync(&mut link)?;
        worker.collect_into(&mut link)?;
        let rollout_ms = t0.elapsed().as_secs_f64() * 1e3;
        trainer.step(link.take(), rollout_ms)?;
        done_here += 1;
        link.publish(trainer.learner.version, trainer.learner.actor_weights()?);
    }
    trainer.finish()
}
