//! Observation normalisation that travels with the weights.
//!
//! Running per-feature statistics (cleanrl's `NormalizeObservation`, MAPPO's input
//! normalisation) are kept by the learner in f64 and shipped to every consumer of the policy as
//! two extra actor tensors, `actor.obs_norm.mean` and `actor.obs_norm.inv_std`: actors, `eval`
//! and `Policy.Act` load them with the weights, so a served policy sees exactly the inputs it
//! was trained on. They are variables of the actor's `VarMap` but never trained (the learner
//! leaves them out of the optimiser).
//!
//! Statistics follow the observation's structure ([`ObsStructure`]): the k-th feature of every
//! token of a block shares one statistic, computed only over tokens whose visibility mask is 1
//! (so zero-padding for unseen boxes does not drag the mean to 0, and a box is normalised the
//! same whatever token it sits in, which keeps entity encoders permutation invariant); 0/1
//! flags are left as they are. Normalised values are clipped to ±[`CLIP`] (cleanrl).

use boxpush_sim::scenario::ObsStructure;
use serde::{Deserialize, Serialize};

use crate::error::{PolicyError, Result};

/// Normalised observations are clipped to `[-CLIP, CLIP]`.
pub const CLIP: f64 = 10.0;
/// Added to the variance before the square root.
pub const EPS: f64 = 1e-8;

/// How each observation feature maps to a statistic.
#[derive(Clone, Debug, PartialEq)]
pub struct NormLayout {
    /// Per observation index: the statistic it uses, or `None` for an unnormalised flag.
    pub slot: Vec<Option<usize>>,
    /// Per observation index: the index of the visibility mask that gates its update.
    pub mask: Vec<Option<usize>>,
    /// Number of statistics.
    pub slots: usize,
}

impl NormLayout {
    /// The layout of an observation of `obs_dim` floats with structure `s`.
    pub fn new(s: &ObsStructure, obs_dim: usize) -> Result<Self> {
        if s.len() != obs_dim {
            return Err(PolicyError::shape(
                "observation structure",
                format!("{obs_dim} floats"),
                format!("a structure of {} floats", s.len()),
            ));
        }
        let mut slot = vec![None; obs_dim];
        let mut mask = vec![None; obs_dim];
        let mut next = 0;
        for (i, sl) in slot.iter_mut().enumerate().take(s.own) {
            if !s.own_flags.contains(&i) {
                *sl = Some(next);
                next += 1;
            }
        }
        for e in &s.entities {
            let base = next;
            for f in 0..e.width {
                if e.flags.contains(&f) {
                    continue;
                }
                for k in 0..e.count {
                    let i = e.offset + k * e.width + f;
                    slot[i] = Some(next);
                    mask[i] = Some(e.offset + k * e.width + e.mask);
                }
                next += 1;
            }
            debug_assert!(next >= base);
        }
        for t in 0..s.tail {
            if !s.tail_flags.contains(&t) {
                slot[obs_dim - s.tail + t] = Some(next);
                next += 1;
            }
        }
        Ok(Self {
            slot,
            mask,
            slots: next,
        })
    }
}

/// A batch's masked per-statistic count, sum and sum of squares (f64), computed apart from
/// the running statistics (on another thread, chunk by chunk) and merged into them later.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Moments {
    n: Vec<f64>,
    sum: Vec<f64>,
    sq: Vec<f64>,
}

impl Moments {
    /// The moments of `rows` (each `layout.slot.len()` floats; shorter rows are skipped).
    pub fn of<'a>(layout: &NormLayout, rows: impl IntoIterator<Item = &'a [f32]>) -> Self {
        let (d, k) = (layout.slot.len(), layout.slots);
        let (mut n, mut sum, mut sq) = (vec![0f64; k], vec![0f64; k], vec![0f64; k]);
        for row in rows.into_iter().filter(|r| r.len() == d) {
            for (i, &x) in row.iter().enumerate() {
                let Some(s) = layout.slot[i] else { continue };
                if let Some(m) = layout.mask[i]
                    && row[m] < 0.5
                {
                    continue;
                }
                let x = f64::from(x);
                n[s] += 1.0;
                sum[s] += x;
                sq[s] += x * x;
            }
        }
        Self { n, sum, sq }
    }
}

/// Running masked mean and variance per statistic (parallel/Chan update in f64, with a
/// per-statistic count because masked features are seen a different number of times).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsStats {
    /// Per-statistic mean.
    pub mean: Vec<f64>,
    /// Per-statistic population variance.
    pub var: Vec<f64>,
    /// Per-statistic sample count (plus a 1e-4 prior, as baselines' RunningMeanStd).
    pub count: Vec<f64>,
}

impl ObsStats {
    /// Fresh statistics: mean 0, variance 1 (the identity until data arrives).
    pub fn new(slots: usize) -> Self {
        Self {
            mean: vec![0.0; slots],
            var: vec![1.0; slots],
            count: vec![1e-4; slots],
        }
    }

    /// Merges a batch of observations (rows of `layout.slot.len()` floats).
    pub fn update(&mut self, layout: &NormLayout, obs: &[f32]) -> Result<()> {
        let d = layout.slot.len();
        if d == 0 || !obs.len().is_multiple_of(d) {
            return Err(PolicyError::shape(
                "observation statistics batch",
                format!("rows of {d} floats"),
                format!("{} floats", obs.len()),
            ));
        }
        self.merge(&Moments::of(layout, obs.chunks(d)))
    }

    /// Merges a batch's [`Moments`] (Chan et al.'s parallel update): merging the moments of
    /// batches one by one gives exactly what [`ObsStats::update`] on each gives.
    pub fn merge(&mut self, m: &Moments) -> Result<()> {
        let k = self.mean.len();
        if m.n.len() != k {
            return Err(PolicyError::shape(
                "observation statistics batch",
                format!("{k} statistics"),
                format!("{}", m.n.len()),
            ));
        }
        for s in 0..k {
            if m.n[s] == 0.0 {
                continue;
            }
            let b_mean = m.sum[s] / m.n[s];
            let b_var = (m.sq[s] / m.n[s] - b_mean * b_mean).max(0.0);
            let tot = self.count[s] + m.n[s];
            let delta = b_mean - self.mean[s];
            let m2 = self.var[s] * self.count[s]
                + b_var * m.n[s]
                + delta * delta * self.count[s] * m.n[s] / tot;
            self.mean[s] += delta * m.n[s] / tot;
            self.var[s] = m2 / tot;
            self.count[s] = tot;
        }
        Ok(())
    }

    /// Per observation index `(mean, 1 / max(std, min_std))` as f32 (identity for flags):
    /// what the actor's `obs_norm` tensors hold. The floor keeps a feature that rarely varies
    /// (a box's velocity or spin before anyone pushes it) from being blown up to ±10 the first
    /// time it does, which destabilised learning on push-one (docs/results.md).
    pub fn affine(&self, layout: &NormLayout, min_std: f64) -> (Vec<f32>, Vec<f32>) {
        layout
            .slot
            .iter()
            .map(|s| match s {
                Some(s) => (
                    self.mean[*s] as f32,
                    (1.0 / (self.var[*s] + EPS).sqrt().max(min_std)) as f32,
                ),
                None => (0.0, 1.0),
            })
            .unzip()
    }

    /// Whether every statistic is finite.
    pub fn is_finite(&self) -> bool {
        self.mean
            .iter()
            .chain(&self.var)
            .chain(&self.count)
            .all(|x| x.is_finite())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use boxpush_sim::scenario::EntityBlock;

    fn structure() -> ObsStructure {
        ObsStructure {
            own: 2,
            own_flags: vec![1],
            entities: vec![EntityBlock {
                kind: "box".into(),
                offset: 2,
                count: 2,
                width: 2,
                mask: 1,
                flags: vec![1],
                features: vec!["x".into(), "visible".into()],
            }],
            tail: 0,
            tail_flags: vec![],
        }
    }

    #[test]
    fn tokens_share_statistics_and_masked_tokens_are_skipped() {
        let s = structure();
        let l = NormLayout::new(&s, 6).unwrap();
        // own[0] → 0, own[1] flag, box x (both tokens) → 1, visible flags → None.
        assert_eq!(l.slot, vec![Some(0), None, Some(1), None, Some(1), None]);
        assert_eq!(l.mask[4], Some(5));
        let mut st = ObsStats::new(l.slots);
        // Rows: own = 1 and 3; token 0 visible with x = 2 and 4; token 1 hidden (x = 0) then
        // visible with x = 6.
        let obs = [1.0, 0.0, 2.0, 1.0, 0.0, 0.0, 3.0, 1.0, 4.0, 1.0, 6.0, 1.0];
        st.update(&l, &obs).unwrap();
        // Hand-computed: own mean 2, var 1; box x over {2, 4, 6}: mean 4, var 8/3 (the 1e-4
        // prior count of the initial (0, 1) moves these by < 1e-3).
        assert!((st.mean[0] - 2.0).abs() < 1e-3, "{:?}", st.mean);
        assert!((st.var[0] - 1.0).abs() < 1e-3, "{:?}", st.var);
        assert!((st.mean[1] - 4.0).abs() < 1e-3, "{:?}", st.mean);
        assert!((st.var[1] - 8.0 / 3.0).abs() < 1e-3, "{:?}", st.var);
        let (m, inv) = st.affine(&l, 0.0);
        assert_eq!((m[1], inv[1]), (0.0, 1.0));
        assert!((inv[4] - (1.0 / (8.0f32 / 3.0).sqrt())).abs() < 1e-3);
        // The std floor caps the gain.
        let (_, floored) = st.affine(&l, 2.0);
        assert_eq!(floored[4], 0.5);
    }

    #[test]
    fn batches_merge_like_one_batch() {
        let s = structure();
        let l = NormLayout::new(&s, 6).unwrap();
        let obs: Vec<f32> = (0..60)
            .map(|i| {
                if i % 6 == 3 || i % 6 == 5 {
                    1.0
                } else {
                    (i as f32 * 0.37).sin()
                }
            })
            .collect();
        let mut one = ObsStats::new(l.slots);
        one.update(&l, &obs).unwrap();
        let mut two = ObsStats::new(l.slots);
        two.update(&l, &obs[..24]).unwrap();
        two.update(&l, &obs[24..]).unwrap();
        for (a, b) in one
            .mean
            .iter()
            .zip(&two.mean)
            .chain(one.var.iter().zip(&two.var))
        {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        assert!(NormLayout::new(&s, 7).is_err());
        // Moments computed apart (another thread, in the learner) and merged in order give
        // the updates' exact bits; a moments vector of the wrong size is refused.
        let mut three = ObsStats::new(l.slots);
        let parts = [
            Moments::of(&l, obs[..24].chunks(6)),
            Moments::of(&l, obs[24..].chunks(6)),
        ];
        for m in &parts {
            three.merge(m).unwrap();
        }
        assert_eq!(three, two);
        assert!(ObsStats::new(l.slots + 1).merge(&parts[0]).is_err());
    }
}
