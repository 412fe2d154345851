//! The one epoch/minibatch loop, and the low-level policy's objective.
//!
//! [`run_epochs`] is what every PPO update does, whatever is being trained: shuffle the rows
//! (a stream seeded by the run seed and the update number, so a resumed run shuffles as the
//! original would), cut them into `num_minibatches` minibatches, get each one's gradient from
//! an [`Objective`], refuse the update on a non-finite loss or gradient, clip the global
//! gradient norm (cleanrl's `max_grad_norm`), step the optimiser, and stop the epochs early
//! once `approx_kl` passes `target_kl`. The low-level policy ([`PolicyObjective`], here) and
//! the learned high level (`crate::high_level`) are two objectives of this one loop.

use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::PhaseTimes;
use super::batch::Prepared;
use super::pool::Pool;
use crate::config::TrainConfig;
use crate::critic::Model;
use crate::error::Result;
use crate::loss::{clip_grad_norm, clipped_surrogate, value_loss};
use crate::optim::Adam;
use boxpush_policy::model::{Actor, NetSpec};

/// One minibatch's contribution, from an [`Objective`].
pub enum Minibatch {
    /// The gradient of the minibatch's loss, the loss terms the objective reports (summed
    /// over minibatches and averaged by the loop), and the surrogate's `approx_kl`.
    Grads {
        /// Gradient of the combined loss.
        grads: GradStore,
        /// Reported terms, in the objective's own order.
        terms: Vec<f32>,
        /// k3 estimate of KL(π_old ‖ π) over the minibatch (for `target_kl`).
        approx_kl: f32,
    },
    /// The loss was not finite: the update is refused, with this reason.
    Refused(String),
}

/// What the loop trains: the loss and gradient of a minibatch of rows.
pub trait Objective {
    /// Forward and backward over `rows` (indices into the objective's batch), in `epoch`.
    fn minibatch(&self, rows: &[u32], epoch: usize, times: &mut PhaseTimes) -> Result<Minibatch>;
}

/// The loop's settings, from the config (cleanrl's names).
#[derive(Clone, Copy, Debug)]
pub struct Epochs {
    /// Passes over the batch.
    pub update_epochs: usize,
    /// Minibatches per pass.
    pub num_minibatches: usize,
    /// Global gradient-norm clip.
    pub max_grad_norm: f32,
    /// Stop the epochs once a minibatch's `approx_kl` exceeds this (0: never).
    pub target_kl: f32,
    /// Seed of the shuffle.
    pub seed: u64,
    /// One pass over the whole batch as one minibatch, checked but not stepped (a probe).
    pub dry: bool,
}

/// What the loop did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpochsOut {
    /// The objective's terms, averaged over the minibatches stepped.
    pub terms: Vec<f32>,
    /// Pre-clip gradient norm, averaged likewise.
    pub grad_norm: f32,
    /// `approx_kl`, averaged likewise.
    pub approx_kl: f32,
    /// Epochs begun (`target_kl` may stop early).
    pub epochs: usize,
    /// Minibatches stepped.
    pub steps: usize,
    /// Set when the update was refused; the caller restores the weights.
    pub refused: Option<String>,
}

/// Runs the epochs over `rows` (the valid rows of a batch) and steps `opt` on `vars`.
/// `after_step` runs after every optimiser step (the log-std projection).
pub fn run_epochs(
    obj: &dyn Objective,
    rows: &[u32],
    vars: &[Var],
    opt: &mut Adam,
    e: &Epochs,
    times: &mut PhaseTimes,
    mut after_step: impl FnMut() -> Result<()>,
) -> Result<EpochsOut> {
    let mut out = EpochsOut::default();
    if rows.is_empty() {
        out.refused = Some("empty batch".into());
        return Ok(out);
    }
    let mb_size = if e.dry {
        rows.len()
    } else {
        rows.len().div_ceil(e.num_minibatches).max(1)
    };
    let epochs = if e.dry { 1 } else { e.update_epochs };
    let mut order = rows.to_vec();
    let mut rng = ChaCha8Rng::seed_from_u64(e.seed);
    let mut sums: Vec<f32> = Vec::new();
    let (mut grad_norm, mut approx_kl, mut count) = (0f32, 0f32, 0f32);
    'epochs: for epoch in 0..epochs {
        order.shuffle(&mut rng);
        out.epochs = epoch + 1;
        for mb in order.chunks(mb_size) {
            let (mut grads, terms, kl) = match obj.minibatch(mb, epoch, times)? {
                Minibatch::Grads {
                    grads,
                    terms,
                    approx_kl,
                } => (grads, terms, approx_kl),
                Minibatch::Refused(why) => {
                    out.refused = Some(why);
                    return Ok(out);
                }
            };
            let t0 = Instant::now();
            let norm = match clip_grad_norm(vars, &mut grads, e.max_grad_norm) {
                Ok(nm) => nm,
                Err(err) => match err.non_finite_what() {
                    Some(what) => {
                        out.refused = Some(format!("non-finite gradient: {what}"));
                        return Ok(out);
                    }
                    None => return Err(err),
                },
            };
            if e.dry {
                return Ok(out);
            }
            opt.step(&grads)?;
            after_step()?;
            times.optimizer_step += super::ms(t0);
            if sums.is_empty() {
                sums = vec![0.0; terms.len()];
            }
            for (s, t) in sums.iter_mut().zip(&terms) {
                *s += t;
            }
            approx_kl += kl;
            grad_norm += norm;
            count += 1.0;
            if e.target_kl > 0.0 && kl > e.target_kl {
                break 'epochs;
            }
        }
    }
    let c = count.max(1.0);
    out.terms = sums.into_iter().map(|s| s / c).collect();
    out.grad_norm = grad_norm / c;
    out.approx_kl = approx_kl / c;
    out.steps = count as usize;
    Ok(out)
}

/// cleanrl's per-minibatch advantage normalisation, `(A − mean) / (std + 1e-8)`, with the
/// minibatch's statistics. The std is the *population* std (divided by n), where cleanrl's
/// `torch.std` divides by n − 1: at this loop's minibatch sizes (hundreds of rows and more)
/// the two differ by well under 0.1 %, and every recorded run used this form. Returns the
/// mean and std (`None` for a single value, which has no spread).
pub fn advantage_moments(adv: &Tensor) -> Result<Option<(f32, f32)>> {
    if adv.elem_count() <= 1 {
        return Ok(None);
    }
    let adv = adv.flatten_all()?;
    let mean = adv.mean_all()?.to_scalar::<f32>()?;
    let std = adv
        .affine(1.0, -f64::from(mean))?
        .sqr()?
        .mean_all()?
        .sqrt()?
        .to_scalar::<f32>()?;
    Ok(Some((mean, std)))
}

/// `(x − mean) / (std + 1e-8)` as one affine map.
pub fn normalize_with(x: &Tensor, (mean, std): (f32, f32)) -> Result<Tensor> {
    let d = f64::from(std) + 1e-8;
    Ok(x.affine(1.0 / d, -f64::from(mean) / d)?)
}

/// The low-level policy's PPO loss over a prepared batch: clipped surrogate (decoupled PPO's
/// weights on lagged rows), entropy bonus, value loss, and KL to a reference policy, each
/// minibatch computed in data-parallel shards whose gradients are summed in shard order.
pub(super) struct PolicyObjective<'a> {
    pub cfg: &'a TrainConfig,
    pub spec: &'a NetSpec,
    pub model: &'a Model,
    pub reference: Option<&'a Actor>,
    pub vars: &'a [Var],
    pub pool: &'a Pool,
    pub data: &'a Prepared,
}

/// What one shard of a minibatch contributes: its share of the loss terms (combined loss,
/// policy, value, entropy, KL to the reference) and of the diagnostics, and its gradient.
struct ShardOut {
    scalars: [f32; 5],
    approx_kl: f32,
    old_approx_kl: f32,
    clipfrac: f32,
    grads: GradStore,
    forward_ms: f64,
    ref_forward_ms: f64,
    backward_ms: f64,
}

impl Objective for PolicyObjective<'_> {
    fn minibatch(&self, mb: &[u32], epoch: usize, times: &mut PhaseTimes) -> Result<Minibatch> {
        let m = mb.len();
        let n = self.spec.agents;
        // cleanrl normalises advantages per minibatch: the statistics are the whole
        // minibatch's, whichever shard a row is computed in.
        let adv_norm = if self.cfg.ppo.norm_adv && m * n > 1 {
            let ids = Tensor::from_slice(mb, m, &Device::Cpu)?;
            advantage_moments(&self.data.adv.index_select(&ids, 0)?)?
        } else {
            None
        };
        // Data-parallel shards: each computes its rows' share of the loss (every term is a
        // mean over rows, so the shares add up to the minibatch's loss) and its gradient, on
        // its own thread; the gradients are summed in shard order, so the result does not
        // depend on the thread count.
        let parts = self.pool.shards(mb, n);
        let outs: Vec<ShardOut> = self.pool.map(&parts, |p| self.shard(p, m, adv_norm))?;
        let mut grads: Option<GradStore> = None;
        let mut scalars = [0f32; 5];
        let (mut approx_kl, mut old_approx_kl, mut clipfrac) = (0f32, 0f32, 0f32);
        for (k, o) in outs.into_iter().enumerate() {
            if k == 0 {
                times.forward += o.forward_ms;
                times.ref_forward += o.ref_forward_ms;
                times.backward += o.backward_ms;
            }
            for (a, b) in scalars.iter_mut().zip(o.scalars) {
                *a += b;
            }
            approx_kl += o.approx_kl;
            old_approx_kl += o.old_approx_kl;
            clipfrac += o.clipfrac;
            if scalars.iter().any(|x| !x.is_finite()) {
                return Ok(Minibatch::Refused(format!(
                    "non-finite loss {scalars:?} in epoch {epoch}"
                )));
            }
            grads = Some(match grads {
                None => o.grads,
                Some(mut acc) => {
                    for v in self.vars {
                        if let Some(b) = o.grads.get(v.as_tensor()) {
                            let sum = match acc.remove(v.as_tensor()) {
                                Some(a) => (a + b)?,
                                None => b.clone(),
                            };
                            acc.insert(v.as_tensor(), sum);
                        }
                    }
                    acc
                }
            });
        }
        let Some(grads) = grads else {
            return Ok(Minibatch::Refused("empty minibatch".into()));
        };
        // The order `Learner::optimise` reads them in.
        Ok(Minibatch::Grads {
            grads,
            terms: vec![
                scalars[1],
                scalars[2],
                scalars[3],
                scalars[4],
                old_approx_kl,
                clipfrac,
            ],
            approx_kl,
        })
    }
}

impl PolicyObjective<'_> {
    /// One shard of a minibatch: its rows' share (`rows / minibatch_rows`) of the combined
    /// loss, and that share's gradient. `adv_norm` is the whole minibatch's advantage mean
    /// and standard deviation.
    fn shard(
        &self,
        rows: &[u32],
        minibatch_rows: usize,
        adv_norm: Option<(f32, f32)>,
    ) -> Result<ShardOut> {
        let (cfg, d) = (&self.cfg.ppo, self.data);
        let (n, od, sd, ad) = (
            self.spec.agents,
            self.spec.obs_dim,
            self.spec.state_dim,
            self.spec.action_dim,
        );
        let dev = Device::Cpu;
        let m = rows.len();
        let share = m as f64 / minibatch_rows.max(1) as f64;
        let ids = Tensor::from_slice(rows, m, &dev)?;
        let t0 = Instant::now();
        let obs = d.obs.index_select(&ids, 0)?.reshape(m * n * od)?;
        let state = d.state.index_select(&ids, 0)?.reshape(m * sd)?;
        let actions = d.actions.index_select(&ids, 0)?.reshape((m * n, ad))?;
        let old_logp = d.logp.index_select(&ids, 0)?.reshape(m * n)?;
        let weight = match &d.weight {
            Some(w) => Some(w.index_select(&ids, 0)?.reshape(m * n)?),
            None => None,
        };
        let mut adv = d.adv.index_select(&ids, 0)?.reshape(m * n)?;
        if let Some(stats) = adv_norm {
            adv = normalize_with(&adv, stats)?;
        }
        let actor = &self.model.actor;
        let inputs = actor.inputs(&obs)?;
        let dist = actor.dist(&inputs)?;
        let new_logp = dist.log_prob(&actions)?;
        let entropy = dist.entropy()?.mean_all()?;
        let sur = clipped_surrogate(&new_logp, &old_logp, &adv, cfg.clip_coef, weight.as_ref())?;
        let mut loss = (&sur.loss - (entropy.clone() * cfg.ent_coef as f64)?)?;
        let mut vloss = Tensor::new(0f32, &dev)?;
        if let Some(critic) = &self.model.critic {
            let new_v = critic.values(&obs, &state)?.reshape(m * n)?;
            let old_v = d.old_v.index_select(&ids, 0)?.reshape(m * n)?;
            let targets = d.targets.index_select(&ids, 0)?.reshape(m * n)?;
            vloss = value_loss(
                &new_v,
                &old_v,
                &targets,
                cfg.clip_vloss.then_some(cfg.clip_coef),
                (cfg.huber_delta > 0.0).then_some(cfg.huber_delta),
            )?;
            loss = (loss + (&vloss * cfg.vf_coef as f64)?)?;
        }
        let forward_ms = super::ms(t0);
        let mut kl_ref = Tensor::new(0f32, &dev)?;
        let mut ref_forward_ms = 0.0;
        if let Some(reference) = self.reference {
            let t1 = Instant::now();
            let rd = reference.dist(&reference.inputs(&obs)?)?;
            ref_forward_ms = super::ms(t1);
            kl_ref = dist.kl(&rd)?.mean_all()?;
            loss = (loss + (&kl_ref * cfg.kl_coef as f64)?)?;
        }
        let t2 = Instant::now();
        let loss = (loss * share)?;
        let scalars =
            Tensor::stack(&[&loss, &sur.loss, &vloss, &entropy, &kl_ref], 0)?.to_vec1::<f32>()?;
        let mut out = ShardOut {
            scalars: [0.0; 5],
            approx_kl: sur.approx_kl * share as f32,
            old_approx_kl: sur.old_approx_kl * share as f32,
            clipfrac: sur.clipfrac * share as f32,
            grads: GradStore::default(),
            forward_ms,
            ref_forward_ms,
            backward_ms: 0.0,
        };
        // The loss is already this shard's share; the reported terms are scaled here.
        out.scalars[0] = scalars[0];
        for (o, x) in out.scalars.iter_mut().zip(&scalars).skip(1) {
            *o = x * share as f32;
        }
        if out.scalars.iter().any(|x| !x.is_finite()) {
            return Ok(out);
        }
        out.grads = loss.backward()?;
        out.backward_ms = super::ms(t2);
        Ok(out)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use std::cell::RefCell;

    use super::*;
    use crate::optim::AdamConfig;

    /// A linear loss `Σ_i w_i · g_i` (gradient `g`, whatever the minibatch) that records the
    /// minibatches it is asked for and reports a fixed `approx_kl`.
    struct Linear<'a> {
        w: &'a Var,
        g: Vec<f32>,
        kl: f32,
        seen: RefCell<Vec<(usize, Vec<u32>)>>,
    }

    impl Objective for Linear<'_> {
        fn minibatch(&self, rows: &[u32], epoch: usize, _: &mut PhaseTimes) -> Result<Minibatch> {
            self.seen.borrow_mut().push((epoch, rows.to_vec()));
            let g = Tensor::new(self.g.as_slice(), &Device::Cpu)?;
            let loss = (self.w.as_tensor() * g)?.sum_all()?;
            Ok(Minibatch::Grads {
                grads: loss.backward()?,
                terms: vec![rows.len() as f32],
                approx_kl: self.kl,
            })
        }
    }

    fn setup(g: &[f32], kl: f32) -> (Var, Adam, Vec<f32>, f32) {
        let w = Var::new(vec![0f32; g.len()].as_slice(), &Device::Cpu).unwrap();
        let opt = Adam::new(
            vec![("w".into(), w.clone())],
            AdamConfig {
                lr: 1.0,
                ..AdamConfig::default()
            },
        )
        .unwrap();
        (w, opt, g.to_vec(), kl)
    }

    fn epochs(update_epochs: usize, target_kl: f32) -> Epochs {
        Epochs {
            update_epochs,
            num_minibatches: 3,
            max_grad_norm: 1.0,
            target_kl,
            seed: 42,
            dry: false,
        }
    }

    /// 10 rows in 3 minibatches: sizes 4, 4, 2 (cleanrl's `batch_size // num_minibatches`,
    /// rounded up so no row is dropped), every row once per epoch, in an order that is a
    /// function of the seed alone (ChaCha8 shuffles of the previous epoch's order).
    #[test]
    fn every_epoch_visits_each_row_once_in_the_seeds_order() {
        let (w, mut opt, g, kl) = setup(&[1.0], 0.0);
        let obj = Linear {
            w: &w,
            g,
            kl,
            seen: RefCell::new(Vec::new()),
        };
        let rows: Vec<u32> = (0..10).collect();
        let mut t = PhaseTimes::default();
        let vars = [w.clone()];
        let out = run_epochs(
            &obj,
            &rows,
            &vars,
            &mut opt,
            &epochs(2, 0.0),
            &mut t,
            || Ok(()),
        )
        .unwrap();
        assert_eq!((out.epochs, out.steps), (2, 6));
        // The reported term (minibatch size) is averaged over minibatches: (4+4+2)·2/6.
        assert!((out.terms[0] - 20.0 / 6.0).abs() < 1e-6);
        let seen = obj.seen.into_inner();
        let sizes: Vec<usize> = seen.iter().map(|(_, r)| r.len()).collect();
        assert_eq!(sizes, [4, 4, 2, 4, 4, 2]);
        let mut order = rows.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        for epoch in 0..2 {
            order.shuffle(&mut rng);
            let got: Vec<u32> = seen
                .iter()
                .filter(|(e, _)| *e == epoch)
                .flat_map(|(_, r)| r.clone())
                .collect();
            assert_eq!(got, order, "epoch {epoch}");
        }
        assert_ne!(order, rows, "the shuffle moved something");
    }

    /// cleanrl's `target_kl`: the epochs stop after the first minibatch whose approx_kl passes
    /// it (that minibatch's step is taken); below it every minibatch runs.
    #[test]
    fn approx_kl_past_target_kl_stops_the_epochs() {
        let rows: Vec<u32> = (0..9).collect();
        for (kl, target, steps) in [(0.05, 0.01, 1), (0.005, 0.01, 12), (0.05, 0.0, 12)] {
            let (w, mut opt, g, kl) = setup(&[1.0], kl);
            let obj = Linear {
                w: &w,
                g,
                kl,
                seen: RefCell::new(Vec::new()),
            };
            let mut t = PhaseTimes::default();
            let out = run_epochs(
                &obj,
                &rows,
                std::slice::from_ref(&w),
                &mut opt,
                &epochs(4, target),
                &mut t,
                || Ok(()),
            )
            .unwrap();
            assert_eq!(out.steps, steps, "kl {kl} target {target}");
            assert_eq!(out.epochs, if steps == 1 { 1 } else { 4 });
            assert!((out.approx_kl - kl).abs() < 1e-7);
        }
    }

    /// The global gradient norm is clipped to `max_grad_norm` before the step. Gradient
    /// (3, 4): norm 5 (reported), clipped to (0.6, 0.8). Adam's first step with lr 1 is
    /// −g / (|g| + 1e-5) per element: (−0.6 / 0.60001, −0.8 / 0.80001), by hand, where the
    /// unclipped gradient would give (−3 / 3.00001, −4 / 4.00001).
    #[test]
    fn the_gradient_is_clipped_before_the_step_and_its_norm_reported() {
        let (w, mut opt, g, kl) = setup(&[3.0, 4.0], 0.0);
        let obj = Linear {
            w: &w,
            g,
            kl,
            seen: RefCell::new(Vec::new()),
        };
        let mut t = PhaseTimes::default();
        let mut e = epochs(1, 0.0);
        e.num_minibatches = 1;
        let out = run_epochs(
            &obj,
            &[0],
            std::slice::from_ref(&w),
            &mut opt,
            &e,
            &mut t,
            || Ok(()),
        )
        .unwrap();
        assert!((out.grad_norm - 5.0).abs() < 1e-6, "{}", out.grad_norm);
        let got = w.as_tensor().to_vec1::<f32>().unwrap();
        let want = [-0.6f32 / 0.600_01, -0.8 / 0.800_01];
        for (a, b) in got.iter().zip(want) {
            // Adam computes in f32: a few ulp of rounding.
            assert!((a - b).abs() < 1e-6, "{got:?} vs {want:?}");
        }
        assert!(
            (got[0] - (-3.0f32 / 3.000_01)).abs() > 5e-6,
            "clipping had no effect"
        );
    }

    /// A non-finite gradient refuses the update before any step; a dry run checks without
    /// stepping.
    #[test]
    fn a_non_finite_gradient_refuses_and_a_dry_run_never_steps() {
        let (w, mut opt, _, _) = setup(&[1.0], 0.0);
        let obj = Linear {
            w: &w,
            g: vec![f32::NAN],
            kl: 0.0,
            seen: RefCell::new(Vec::new()),
        };
        let mut t = PhaseTimes::default();
        let rows: Vec<u32> = (0..4).collect();
        let out = run_epochs(
            &obj,
            &rows,
            std::slice::from_ref(&w),
            &mut opt,
            &epochs(2, 0.0),
            &mut t,
            || Ok(()),
        )
        .unwrap();
        assert!(out.refused.unwrap().contains("non-finite gradient"));
        assert_eq!(w.as_tensor().to_vec1::<f32>().unwrap(), [0.0]);
        let fine = fine_obj(&w);
        let mut e = epochs(2, 0.0);
        e.dry = true;
        let out = run_epochs(
            &fine,
            &rows,
            std::slice::from_ref(&w),
            &mut opt,
            &e,
            &mut t,
            || Ok(()),
        )
        .unwrap();
        assert!(out.refused.is_none());
        assert_eq!(fine.seen.into_inner().len(), 1, "one pass, one minibatch");
        assert_eq!(w.as_tensor().to_vec1::<f32>().unwrap(), [0.0]);
        let empty = run_epochs(
            &fine_obj(&w),
            &[],
            std::slice::from_ref(&w),
            &mut opt,
            &epochs(1, 0.0),
            &mut t,
            || Ok(()),
        )
        .unwrap();
        assert_eq!(empty.refused.as_deref(), Some("empty batch"));
    }

    fn fine_obj(w: &Var) -> Linear<'_> {
        Linear {
            w,
            g: vec![1.0],
            kl: 0.0,
            seen: RefCell::new(Vec::new()),
        }
    }

    /// The advantage normalisation's statistics are numpy's `mean()` and `std(ddof=0)`:
    /// x = [1, 2, 3, 4]: mean 2.5, std sqrt(1.25) = 1.118033988749895, so
    /// (x − 2.5) / (1.118034 + 1e-8) = [−1.3416408, −0.4472136, 0.4472136, 1.3416408].
    #[test]
    fn advantages_are_normalised_by_the_population_std() {
        let x = Tensor::new(&[1.0f32, 2.0, 3.0, 4.0], &Device::Cpu).unwrap();
        let (mean, std) = advantage_moments(&x).unwrap().unwrap();
        assert!(
            (mean - 2.5).abs() < 1e-7 && (std - 1.118_034).abs() < 1e-6,
            "{std}"
        );
        let y = normalize_with(&x, (mean, std))
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let want = [-1.341_640_8f32, -0.447_213_6, 0.447_213_6, 1.341_640_8];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{y:?}");
        }
        let one = Tensor::new(&[5.0f32], &Device::Cpu).unwrap();
        assert!(advantage_moments(&one).unwrap().is_none());
    }
}
