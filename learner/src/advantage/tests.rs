//! The advantage estimators and running statistics against hand-computed and numpy values.
#![allow(clippy::unwrap_used)]
use super::*;

fn close(got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (f64::from(*g) - w).abs() <= tol,
            "index {i}: got {g}, want {w}"
        );
    }
}

/// T = 4, E = 2, γ = 0.9, λ = 0.8 (γλ = 0.72). Env 0 is truncated at t = 2 (bootstraps from
/// V(final obs) = 0.9, but the A recursion is cut); env 1 terminates at t = 1 (no bootstrap:
/// its next value 0.7 must be ignored).
///
/// env 0 (v = .5 .4 .3 .2, next_v = .4 .3 .9 .6, r = 1 0 2 1):
///   δ3 = 1 + .9·.6 − .2 = 1.34              A3 = 1.34
///   δ2 = 2 + .9·.9 − .3 = 2.51 (trunc)      A2 = 2.51
///   δ1 = 0 + .9·.3 − .4 = −0.13             A1 = −0.13 + .72·2.51 = 1.6772
///   δ0 = 1 + .9·.4 − .5 = 0.86              A0 = 0.86 + .72·1.6772 = 2.067584
/// env 1 (v = 1 .8 .6 .5, next_v = .8 .7 .5 .1, r = 0 1 0 3):
///   δ3 = 3 + .9·.1 − .5 = 2.59              A3 = 2.59
///   δ2 = 0 + .9·.5 − .6 = −0.15             A2 = −0.15 + .72·2.59 = 1.7148
///   δ1 = 1 + 0 − .8 = 0.2 (term)            A1 = 0.2
///   δ0 = 0 + .9·.8 − 1 = −0.28              A0 = −0.28 + .72·0.2 = −0.136
/// returns = A + V.
#[test]
fn gae_hand_computed_with_termination_and_truncation() {
    let rewards = [1.0, 0.0, 0.0, 1.0, 2.0, 0.0, 1.0, 3.0];
    let values = [0.5, 1.0, 0.4, 0.8, 0.3, 0.6, 0.2, 0.5];
    let next_values = [0.4, 0.8, 0.3, 0.7, 0.9, 0.5, 0.6, 0.1];
    let term = [false, false, false, true, false, false, false, false];
    let trunc = [false, false, false, false, true, false, false, false];
    let (adv, ret) = gae(
        &rewards,
        &values,
        &next_values,
        &term,
        &trunc,
        0.9,
        0.8,
        4,
        2,
    )
    .unwrap();
    close(
        &adv,
        &[2.067584, -0.136, 1.6772, 0.2, 2.51, 1.7148, 1.34, 2.59],
        1e-6,
    );
    close(
        &ret,
        &[2.567584, 0.864, 2.0772, 1.0, 2.81, 2.3148, 1.54, 3.09],
        1e-6,
    );
    assert!(
        gae(
            &rewards,
            &values,
            &next_values,
            &term,
            &trunc[..7],
            0.9,
            0.8,
            4,
            2
        )
        .is_err()
    );
}

#[test]
fn grpo_to_go_by_hand() {
    // γ = 1: returns-to-go [3, 2] and [1, 0] and [2]; at t = 0 the group is {3, 1, 2}
    // (mean 2, population std sqrt(2/3)); at t = 1 it is {2, 0} (mean 1, std 1); the third
    // episode has ended.
    let a = group_to_go(&[vec![1.0, 2.0], vec![1.0, 0.0], vec![2.0]], 1.0);
    let s = (2.0f64 / 3.0).sqrt();
    assert!((f64::from(a[0][0]) - 1.0 / s).abs() < 1e-6, "{a:?}");
    assert!((f64::from(a[1][0]) + 1.0 / s).abs() < 1e-6, "{a:?}");
    assert!(a[2][0].abs() < 1e-6, "{a:?}");
    assert_eq!((a[0][1], a[1][1]), (1.0, -1.0));
    // γ = 0.5 discounts: to-go of [0, 2] is [1, 2]; of [0, 0] is [0, 0].
    let b = group_to_go(&[vec![0.0, 2.0], vec![0.0, 0.0]], 0.5);
    assert_eq!(b, vec![vec![1.0, 1.0], vec![-1.0, -1.0]]);
    // A group whose members all scored the same carries no signal.
    assert_eq!(
        group_to_go(&[vec![1.0], vec![1.0]], 1.0),
        vec![vec![0.0], vec![0.0]]
    );
}

#[test]
fn grpo_group_relative_with_zero_variance_guard() {
    // mean 2.5, population std sqrt(1.25) = 1.118034
    close(
        &group_relative(&[1.0, 2.0, 3.0, 4.0]),
        &[
            -1.3416407864998738,
            -0.4472135954999579,
            0.4472135954999579,
            1.3416407864998738,
        ],
        1e-6,
    );
    assert_eq!(group_relative(&[2.0, 2.0, 2.0]), vec![0.0; 3]);
    assert_eq!(group_relative(&[7.0]), vec![0.0]);
    assert!(group_relative(&[]).is_empty());
}

/// Group of three ragged episodes: [1 2 3], [3 2], [2 2 0 5].
/// t0: {1, 3, 2} mean 2, std sqrt(2/3) → −1.224745, 1.224745, 0
/// t1: {2, 2, 2} zero variance → 0, 0, 0
/// t2: {3, 0} (episode 1 ended) mean 1.5, std 1.5 → 1, −1
/// t3: {5} alone → 0
/// Returns 6, 5, 9: mean 20/3, std 1.699673 → T = −0.392232, −0.980581, 1.372813.
///
/// Step-to-go (γ = 1): all nine rewards have mean 20/9 and std 1.314684; normalised, they
/// are summed from the end of each episode and divided by the pooled std of those sums.
/// Fused with α₁ = 0.5, α₂ = 1: A = 0.5·S + T (numpy reproduces all numbers below).
#[test]
fn tgrpo_step_and_trajectory_advantages() {
    let eps = vec![
        vec![1.0, 2.0, 3.0],
        vec![3.0, 2.0],
        vec![2.0, 2.0, 0.0, 5.0],
    ];
    let s = step_to_go(&eps, 1.0);
    close(
        &s[0],
        &[-0.7388254006660927, 0.6156878338884103, 0.8619629674437745],
        1e-6,
    );
    close(&s[1], &[0.6156878338884103, -0.2462751335553643], 1e-6);
    close(
        &s[2],
        &[
            0.12313756677768184,
            0.36941270033304613,
            0.6156878338884103,
            3.0784391694420523,
        ],
        1e-6,
    );
    let d = step_to_go(&eps, 0.9);
    close(
        &d[2],
        &[
            -0.20723032327583776,
            0.029187369475469953,
            0.29187369475470076,
            2.9187369475470084,
        ],
        1e-6,
    );
    assert!(
        step_to_go(&[vec![1.0, 1.0], vec![1.0]], 0.9)
            .iter()
            .flatten()
            .all(|x| *x == 0.0)
    );
    let a = tgrpo(&eps, 0.5, 1.0, 1.0, TgrpoStep::ToGo);
    close(
        &a[0],
        &[
            -0.7616449706094146,
            -0.0843883533321631,
            0.038749213445519015,
        ],
        1e-6,
    );
    close(&a[1], &[-0.6727367587467152, -1.1037182424686025], 1e-6);
    close(
        &a[2],
        &[
            1.434381729356129,
            1.5575192961338111,
            1.680656862911493,
            2.912032530688314,
        ],
        1e-6,
    );
    assert_eq!(fuse(2.0, 3.0, 0.5, 2.0), 7.0);
    // `group` step term, by hand (γ = 1): returns-to-go [3, 2] and [1, 0] z-score to
    // [1, 1] and [−1, −1] step by step; returns 3 and 1 to T = [1, −1]; with α₁ = 0.5,
    // α₂ = 2: [2.5, 2.5] and [−2.5, −2.5]. A third, shorter episode [4] (to-go 4) joins
    // step 0 only: to-go {3, 1, 4} → mean 8/3, pop std √(14/9); returns {3, 1, 4} too.
    let g = tgrpo(
        &[vec![1.0, 2.0], vec![1.0, 0.0]],
        0.5,
        2.0,
        1.0,
        TgrpoStep::Group,
    );
    close(&g[0], &[2.5, 2.5], 1e-6);
    close(&g[1], &[-2.5, -2.5], 1e-6);
    let g = tgrpo(
        &[vec![1.0, 2.0], vec![1.0, 0.0], vec![4.0]],
        0.5,
        2.0,
        1.0,
        TgrpoStep::Group,
    );
    let (m, sd) = (8.0 / 3.0, (14.0f64 / 9.0).sqrt());
    let z = |x: f64| (x - m) / sd;
    close(&g[0], &[2.5 * z(3.0), 0.5 + 2.0 * z(3.0)], 1e-6);
    close(&g[1], &[2.5 * z(1.0), -0.5 + 2.0 * z(1.0)], 1e-6);
    close(&g[2], &[2.5 * z(4.0)], 1e-6);
}

/// T = 6, decisions at 0, 2 and 5, an episode ending at step 3, γ = 0.9, λ = 0.5:
/// rewards [1, 2, 3, 4, 5, 6], values at the decisions [0.5, 1.0, 2.0], last value 10.
/// Option 2 (step 5, to T): G = 6, δ = 6 + 0.9·10 − 2 = 13, A = 13.
/// Option 1 (steps 2–3, ends with its episode at 3): G = 3 + 0.9·4 = 6.6, δ = 6.6 − 1 =
/// 5.6, not chained: A = 5.6.
/// Option 0 (steps 0–1, then decision 1): G = 1 + 0.9·2 = 2.8, τ = 2,
/// δ = 2.8 + 0.81·1 − 0.5 = 3.11, A = 3.11 + 0.45²·5.6 = 4.244.
#[test]
fn semi_mdp_gae_hand_computed() {
    let r = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let done = [false, false, false, true, false, false];
    let (a, ret) = semi_mdp_gae(&r, &done, &[0, 2, 5], &[0.5, 1.0, 2.0], 10.0, 0.9, 0.5).unwrap();
    close(&a, &[4.244, 5.6, 13.0], 1e-5);
    close(&ret, &[4.744, 6.6, 15.0], 1e-5);
    // With λ = 1 and one decision per step and no episode end this is GAE(γ, 1).
    let (a1, _) = semi_mdp_gae(
        &[1.0, 1.0],
        &[false, false],
        &[0, 1],
        &[0.0, 0.0],
        0.0,
        0.5,
        1.0,
    )
    .unwrap();
    close(&a1, &[1.5, 1.0], 1e-6);
    assert!(semi_mdp_gae(&r, &done, &[2, 1], &[0.0, 0.0], 0.0, 0.9, 0.5).is_err());
    assert!(semi_mdp_gae(&r, &done, &[6], &[0.0], 0.0, 0.9, 0.5).is_err());
}

#[test]
fn running_mean_std_parallel_update_and_round_trip() {
    let a: Vec<f32> = (0..10).map(|i| (i as f32) * 0.7 - 2.0).collect(); // 5 rows × 2
    let b: Vec<f32> = (0..6).map(|i| (i as f32).sin() * 3.0 + 1.0).collect(); // 3 rows × 2
    let mut split = RunningMeanStd::new(2);
    split.update(&a).unwrap();
    split.update(&b).unwrap();
    let mut joint = RunningMeanStd::new(2);
    joint.update(&[a.clone(), b.clone()].concat()).unwrap();
    for k in 0..2 {
        assert!((split.mean()[k] - joint.mean()[k]).abs() < 1e-12);
        assert!((split.var()[k] - joint.var()[k]).abs() < 1e-12);
        // Against the plain statistics of the 8 rows (the 1e-4 prior is negligible).
        let col: Vec<f64> = [a.clone(), b.clone()]
            .concat()
            .iter()
            .skip(k)
            .step_by(2)
            .map(|&v| f64::from(v))
            .collect();
        let m = col.iter().sum::<f64>() / 8.0;
        let var = col.iter().map(|v| (v - m).powi(2)).sum::<f64>() / 8.0;
        assert!(
            (joint.mean()[k] - m).abs() < 1e-4,
            "{} vs {m}",
            joint.mean()[k]
        );
        assert!(
            (joint.var()[k] - var).abs() < 1e-3,
            "{} vs {var}",
            joint.var()[k]
        );
    }
    let mut x = b.clone();
    joint.normalize(&mut x).unwrap();
    joint.denormalize(&mut x).unwrap();
    close(
        &x,
        &b.iter().map(|&v| f64::from(v)).collect::<Vec<_>>(),
        1e-5,
    );
    assert!(joint.update(&[1.0, 2.0, 3.0]).is_err());

    let v = joint.to_vec();
    assert_eq!(v.len(), 2 + 4 * 2);
    let back = RunningMeanStd::from_vec(&v).unwrap();
    assert!((back.count() - joint.count()).abs() <= 1e-13 * joint.count());
    for k in 0..2 {
        assert!((back.mean()[k] - joint.mean()[k]).abs() <= 1e-13 * joint.mean()[k].abs());
        assert!((back.var()[k] - joint.var()[k]).abs() <= 1e-13 * joint.var()[k]);
    }
    assert!(RunningMeanStd::from_vec(&v[..5]).is_err());
    let json = serde_json::to_string(&joint).unwrap();
    let back: RunningMeanStd = serde_json::from_str(&json).unwrap();
    assert!((back.mean()[1] - joint.mean()[1]).abs() < 1e-12);
}
