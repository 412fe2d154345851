//! Tests of the action distributions against hand-computed and reference values, and of the
//! host-side acting path against the tensor path, bit for bit.
#![allow(clippy::unwrap_used)]
use super::*;
use candle_core::{Device, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn close(got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * (1.0 + w.abs()),
            "index {i}: got {g}, want {w}"
        );
    }
}

fn v(t: &Tensor) -> Vec<f64> {
    to_host_f64(t).unwrap()
}

fn mat<const N: usize>(rows: &[[f64; N]], dtype: DType) -> Tensor {
    let flat: Vec<f64> = rows.iter().flatten().copied().collect();
    Tensor::from_vec(flat, (rows.len(), N), &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

fn t2(rows: &[[f64; 2]], dtype: DType) -> Tensor {
    mat(rows, dtype)
}

fn t1(vals: &[f64], dtype: DType) -> Tensor {
    Tensor::new(vals, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// The host path of `act` against the tensor path, bit for bit: Normal with a parameter
/// log-std (capped or not) and with a state-dependent one, Beta, modes and seeded samples,
/// over heads from moderate to saturated (a flat Beta whose mode falls back to its mean,
/// samples clamped at the bounds).
#[test]
fn acting_on_the_host_gives_the_tensor_paths_bits() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let dev = Device::Cpu;
    let mut checked = 0;
    for a_dim in [1usize, 2, 3] {
        let (low, high): (Vec<f32>, Vec<f32>) = (0..a_dim)
            .map(|j| [(-1.0, 1.0), (0.0, 2.5), (-0.3, 0.7)][j])
            .unzip();
        let (low, high) = (
            Tensor::new(low.as_slice(), &dev).unwrap(),
            Tensor::new(high.as_slice(), &dev).unwrap(),
        );
        for spread in [0.5f32, 3.0, 40.0] {
            let m = 29;
            let mut head: Vec<f32> = (0..m * 2 * a_dim)
                .map(|_| rng.random_range(-spread..spread))
                .collect();
            // A flat Beta (α = β = 1 to f32) and a zero head.
            head[..2 * a_dim].fill(-60.0);
            head[2 * a_dim..4 * a_dim].fill(0.0);
            let wide = Tensor::from_vec(head.clone(), (m, 2 * a_dim), &dev).unwrap();
            let narrow = wide.narrow(1, 0, a_dim).unwrap().contiguous().unwrap();
            let ls: Vec<f32> = (0..a_dim).map(|_| rng.random_range(-3.0..1.0)).collect();
            let ls = Tensor::new(ls.as_slice(), &dev).unwrap();
            let capped = crate::model::capped_log_std(&ls, -0.5).unwrap();
            let heads = [
                (DistKind::Normal, &narrow, Some(&ls)),
                (DistKind::Normal, &narrow, Some(&capped)),
                (DistKind::Normal, &wide, None),
                (DistKind::Beta, &wide, None),
            ];
            for (kind, head, log_std) in heads {
                let d = ActionDist::from_head(kind, head, log_std, &low, &high).unwrap();
                for (deterministic, seed) in [(true, 0), (false, 1), (false, 2)] {
                    let rng = || ChaCha8Rng::seed_from_u64(seed);
                    let tensors = d.act_tensors(&mut rng(), deterministic).unwrap();
                    let host = d.act(&mut rng(), deterministic).unwrap();
                    let from_head = ActionDist::act_from_head(
                        kind,
                        head,
                        log_std,
                        &low,
                        &high,
                        &mut rng(),
                        deterministic,
                    )
                    .unwrap();
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    let what = format!("{kind} A={a_dim} spread={spread} det={deterministic}");
                    for (path, got) in [("act", &host), ("act_from_head", &from_head)] {
                        assert_eq!(bits(&got.0), bits(&tensors.0), "{path} actions, {what}");
                        assert_eq!(bits(&got.1), bits(&tensors.1), "{path} log-probs, {what}");
                    }
                    assert_eq!(host.1.len(), m, "{what}");
                    assert!(host.1.iter().all(|l| l.is_finite()), "{what}: {:?}", host.1);
                    checked += 1;
                }
            }
        }
    }
    assert_eq!(checked, 3 * 3 * 4 * 3);
}

/// A Beta sample that lands on a bound (x clamped before the logs) is handled the same way
/// on both paths, and a NaN head is the same clear error.
#[test]
fn acting_on_the_host_matches_at_the_bounds_and_refuses_nan() {
    let dev = Device::Cpu;
    let (low, high) = (t1(&[-1.0], DType::F32), t1(&[1.0], DType::F32));
    // α huge, β = 1: samples crowd at the upper bound.
    let head = Tensor::new(&[[80.0f32, -80.0], [-80.0, 80.0]], &dev).unwrap();
    let d = ActionDist::from_head(DistKind::Beta, &head, None, &low, &high).unwrap();
    for seed in 0..20 {
        let rng = || ChaCha8Rng::seed_from_u64(seed);
        let want = d.act_tensors(&mut rng(), false).unwrap();
        assert_eq!(d.act(&mut rng(), false).unwrap(), want, "seed {seed}");
        let from_head =
            ActionDist::act_from_head(DistKind::Beta, &head, None, &low, &high, &mut rng(), false);
        assert_eq!(from_head.unwrap(), want, "from the head, seed {seed}");
    }
    let nan = Tensor::new(&[[f32::NAN, 0.0]], &dev).unwrap();
    let from_head = ActionDist::act_from_head(
        DistKind::Beta,
        &nan,
        None,
        &low,
        &high,
        &mut ChaCha8Rng::seed_from_u64(0),
        false,
    )
    .unwrap_err()
    .to_string();
    let d = ActionDist::from_head(DistKind::Beta, &nan, None, &low, &high).unwrap();
    let e = d
        .act(&mut ChaCha8Rng::seed_from_u64(0), false)
        .unwrap_err()
        .to_string();
    assert_eq!(from_head, e);
    let t = d
        .act_tensors(&mut ChaCha8Rng::seed_from_u64(0), false)
        .unwrap_err()
        .to_string();
    assert_eq!(e, t);
    assert!(e.contains("beta parameters"), "{e}");
}

#[test]
fn dist_kind_parse_display_serde() {
    assert_eq!("normal".parse::<DistKind>().unwrap(), DistKind::Normal);
    assert_eq!(" Beta ".parse::<DistKind>().unwrap(), DistKind::Beta);
    let err = "gauss".parse::<DistKind>().unwrap_err().to_string();
    assert!(err.contains("normal, beta"), "{err}");
    assert_eq!(DistKind::Beta.to_string(), "beta");
    assert_eq!(
        serde_json::to_string(&DistKind::Normal).unwrap(),
        "\"normal\""
    );
    let k: DistKind = serde_json::from_str("\"beta\"").unwrap();
    assert_eq!(k, DistKind::Beta);
    assert_eq!(DistKind::Normal.head_dim(3, false), 3);
    assert_eq!(DistKind::Normal.head_dim(3, true), 6);
    assert_eq!(DistKind::Beta.head_dim(3, false), 6);
}

// python3 (scipy 1.17.1):
// mean = np.array([[0.5, -1.0], [0.0, 2.0]]); log_std = np.array([-0.5, 0.3])
// a = np.array([[0.1, 0.2], [1.5, 2.5]]); n = stats.norm(mean, np.exp(log_std))
// n.logpdf(a).sum(1) -> [-2.250483990673768, -4.7645455779375245]
// n.entropy().sum(1) -> [2.637877066409345, 2.637877066409345]
#[test]
fn normal_log_prob_entropy_match_scipy() {
    for (dtype, tol) in [(DType::F32, 1e-6), (DType::F64, 1e-12)] {
        let mean = t2(&[[0.5, -1.0], [0.0, 2.0]], dtype);
        let log_std = t1(&[-0.5, 0.3], dtype);
        let a = t2(&[[0.1, 0.2], [1.5, 2.5]], dtype);
        let d = ActionDist::from_head(
            DistKind::Normal,
            &mean,
            Some(&log_std),
            &t1(&[-1.0, -1.0], dtype),
            &t1(&[1.0, 1.0], dtype),
        )
        .unwrap();
        close(
            &v(&d.log_prob(&a).unwrap()),
            &[-2.250483990673768, -4.7645455779375245],
            tol,
        );
        close(
            &v(&d.entropy().unwrap()),
            &[2.637877066409345, 2.637877066409345],
            tol,
        );
        close(&v(&d.mode().unwrap()), &v(&mean), 0.0);
    }
}

// python3 (scipy 1.17.1), KL by quadrature summed over the two dims:
// mp = [0.5, -1.0]; sp = np.exp([-0.5, 0.3]); mq = [0.0, 0.5]; sq = np.exp([0.2, -0.1])
// sum(integrate.quad(lambda x: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)), -np.inf, np.inf,
//     epsabs=1e-13, epsrel=1e-13)[0] for p, q in zip(norm(mp, sp), norm(mq, sq)))
// -> 1.993937054901684
#[test]
fn normal_kl_matches_quadrature() {
    let dt = DType::F64;
    let p = DiagNormal::new(t2(&[[0.5, -1.0]], dt), &t2(&[[-0.5, 0.3]], dt)).unwrap();
    let q = DiagNormal::new(t2(&[[0.0, 0.5]], dt), &t2(&[[0.2, -0.1]], dt)).unwrap();
    close(&v(&p.kl(&q).unwrap()), &[1.993937054901684], 1e-10);
    close(&v(&p.kl(&p).unwrap()), &[0.0], 1e-15);
}

fn beta_fixture(dtype: DType) -> Beta {
    Beta::new(
        t2(&[[2.0, 1.5], [3.0, 1.2]], dtype),
        t2(&[[3.0, 2.5], [1.1, 4.0]], dtype),
        t1(&[-1.0, -1.0], dtype),
        t1(&[2.0, 0.5], dtype),
    )
    .unwrap()
}

// python3 (scipy 1.17.1):
// low = np.array([-1.0, -1.0]); high = np.array([2.0, 0.5])
// al = np.array([[2.0, 1.5], [3.0, 1.2]]); be = np.array([[3.0, 2.5], [1.1, 4.0]])
// act = np.array([[0.3, -0.2], [1.9, -0.8]])
// b = stats.beta(al, be, loc=low, scale=high - low)
// b.logpdf(act).sum(1) -> [-0.8210424177919222, 0.3084738651657051]
// b.entropy().sum(1)   -> [1.0805672995043398, 0.5923960592416924]
// b.mean()             -> [[0.2, -0.4375], [1.1951219512195124, -0.6538461538461539]]
#[test]
fn beta_log_prob_entropy_mean_mode_match_scipy() {
    for (dtype, tol) in [(DType::F32, 2e-6), (DType::F64, 1e-11)] {
        let d = beta_fixture(dtype);
        let a = t2(&[[0.3, -0.2], [1.9, -0.8]], dtype);
        close(
            &v(&d.log_prob(&a).unwrap()),
            &[-0.8210424177919222, 0.3084738651657051],
            tol,
        );
        close(
            &v(&d.entropy().unwrap()),
            &[1.0805672995043398, 0.5923960592416924],
            tol,
        );
        close(
            &v(&d.mean().unwrap()),
            &[0.2, -0.4375, 1.1951219512195124, -0.6538461538461539],
            tol,
        );
        // mode (α−1)/(α+β−2) mapped: (1/3)·3−1 = 0, (0.5/2)·1.5−1 = −0.625,
        // (2/2.1)·3−1 = 1.857142857142857, (0.2/3.2)·1.5−1 = −0.90625.
        close(
            &v(&d.mode().unwrap()),
            &[0.0, -0.625, 1.857142857142857, -0.90625],
            tol,
        );
    }
}

#[test]
fn beta_log_prob_is_finite_at_the_bounds() {
    let d = beta_fixture(DType::F32);
    let a = t2(&[[-1.0, 0.5], [2.0, -1.0]], DType::F32);
    assert!(v(&d.log_prob(&a).unwrap()).iter().all(|x| x.is_finite()));
}

// Beta-Beta KL, scipy has none: quadrature on [0, 1] (the shared affine map to
// [low, high] leaves KL unchanged), python3 (scipy 1.17.1):
// al2 = np.array([[1.5, 2.0], [2.0, 1.3]]); be2 = np.array([[2.0, 2.0], [1.5, 3.0]])
// for m in range(2): sum(integrate.quad(lambda x: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)),
//     0, 1, epsabs=1e-13, epsrel=1e-13, limit=200)[0] for k in range(2)
//     with p = stats.beta(al[m, k], be[m, k]), q = stats.beta(al2[m, k], be2[m, k]))
// -> row 0: 0.20758351030134065, row 1: 0.34730572208393273
#[test]
fn beta_kl_matches_quadrature() {
    let dt = DType::F64;
    let p = ActionDist::Beta(beta_fixture(dt));
    let q = ActionDist::Beta(
        Beta::new(
            t2(&[[1.5, 2.0], [2.0, 1.3]], dt),
            t2(&[[2.0, 2.0], [1.5, 3.0]], dt),
            t1(&[-1.0, -1.0], dt),
            t1(&[2.0, 0.5], dt),
        )
        .unwrap(),
    );
    close(
        &v(&p.kl(&q).unwrap()),
        &[0.20758351030134065, 0.34730572208393273],
        1e-10,
    );
    close(&v(&p.kl(&p).unwrap()), &[0.0, 0.0], 1e-13);
    let n =
        ActionDist::Normal(DiagNormal::new(t2(&[[0.0, 0.0]], dt), &t1(&[0.0, 0.0], dt)).unwrap());
    assert!(p.kl(&n).is_err());
}

/// Central-difference check of autograd through `from_head` (softplus → α, β → lgamma /
/// digamma), all in f64 so the comparison is tight.
/// logits [[0, ln 2, ln 3], [1, 1, 1]] with the last choice of row 1 masked:
/// p = [1/6, 2/6, 3/6], [1/2, 1/2, 0]; H = −Σ p ln p = 1.0114042647, ln 2 = 0.6931471806;
/// log p(a = [2, 0]) = [ln 0.5, ln 0.5]; KL(p ‖ uniform over 3) = ln 3 − H for row 0.
#[test]
fn categorical_hand_computed() {
    let dev = Device::Cpu;
    let logits = Var::new(&[[0.0f32, 2f32.ln(), 3f32.ln()], [1.0, 1.0, 1.0]], &dev).unwrap();
    let mask = Tensor::new(&[[1.0f32, 1.0, 1.0], [1.0, 1.0, 0.0]], &dev).unwrap();
    let d = Categorical::new(logits.as_tensor(), Some(&mask)).unwrap();
    let h = d.entropy().unwrap().to_vec1::<f32>().unwrap();
    assert!(
        (h[0] - 1.011_404_3).abs() < 1e-5 && (h[1] - std::f32::consts::LN_2).abs() < 1e-5,
        "{h:?}"
    );
    let a = Tensor::new(&[[2.0f32], [0.0]], &dev).unwrap();
    let lp = d.log_prob(&a).unwrap().to_vec1::<f32>().unwrap();
    assert!((lp[0] - 0.5f32.ln()).abs() < 1e-5 && (lp[1] - 0.5f32.ln()).abs() < 1e-5);
    let mode = d
        .mode()
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(mode[0] == 2.0 && (mode[1] == 0.0 || mode[1] == 1.0));
    let uniform =
        Categorical::new(&Tensor::zeros((2, 3), DType::F32, &dev).unwrap(), None).unwrap();
    let kl = d.kl(&uniform).unwrap().to_vec1::<f32>().unwrap();
    assert!((kl[0] - (3f32.ln() - 1.011_404_3)).abs() < 1e-5, "{kl:?}");
    // Sampling never picks a masked choice, and follows the probabilities.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut counts = [[0usize; 3]; 2];
    for _ in 0..3000 {
        let s = d
            .sample(&mut rng)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        counts[0][s[0] as usize] += 1;
        counts[1][s[1] as usize] += 1;
    }
    assert_eq!(counts[1][2], 0);
    assert!(
        (counts[0][2] as f32 / 3000.0 - 0.5).abs() < 0.04,
        "{counts:?}"
    );
    // Gradients of log p flow to the logits (d/dz_k log p_a = 1[k=a] − p_k).
    let g = d
        .log_prob(&a)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let g = g.get(logits.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
    let want0 = [-1.0 / 6.0, -2.0 / 6.0, 0.5];
    for (x, y) in g[0].iter().zip(want0) {
        assert!((x - y).abs() < 1e-5, "{g:?}");
    }
}

fn fd_check(f: impl Fn(&Tensor) -> Tensor, head0: &[[f64; 4]]) {
    let head = Var::from_tensor(&mat(head0, DType::F64)).unwrap();
    let grads = f(head.as_tensor()).backward().unwrap();
    let auto = v(grads.get(head.as_tensor()).unwrap());
    let h = 1e-6;
    let mut fd = Vec::new();
    for r in 0..head0.len() {
        for c in 0..4 {
            let eval = |delta: f64| {
                let mut p = head0.to_vec();
                p[r][c] += delta;
                f(&mat(&p, DType::F64)).to_scalar::<f64>().unwrap()
            };
            fd.push((eval(h) - eval(-h)) / (2.0 * h));
        }
    }
    close(&auto, &fd, 1e-7);
}

#[test]
fn beta_gradients_match_central_differences() {
    let dt = DType::F64;
    let low = t1(&[-1.0, -1.0], dt);
    let high = t1(&[2.0, 0.5], dt);
    let head0 = [[0.3, -1.2, 0.8, 2.0], [-0.4, 0.1, -2.5, 0.0]];
    let a = t2(&[[0.3, -0.2], [1.9, -0.8]], dt);
    let beta = |h: &Tensor| ActionDist::from_head(DistKind::Beta, h, None, &low, &high).unwrap();
    fd_check(|h| beta(h).log_prob(&a).unwrap().sum_all().unwrap(), &head0);
    fd_check(|h| beta(h).entropy().unwrap().sum_all().unwrap(), &head0);
    let q = beta(&mat(&[[0.0, 0.5, -0.5, 1.0], [1.0, 1.0, 0.0, -1.0]], dt));
    fd_check(|h| beta(h).kl(&q).unwrap().sum_all().unwrap(), &head0);
    // State-dependent normal: [mean | log_std].
    let normal =
        |h: &Tensor| ActionDist::from_head(DistKind::Normal, h, None, &low, &high).unwrap();
    fd_check(
        |h| normal(h).log_prob(&a).unwrap().sum_all().unwrap(),
        &head0,
    );
}

#[test]
fn sampling_is_seeded_and_has_the_right_moments() {
    let dt = DType::F32;
    let m = 4000;
    let mean = mat(&vec![[0.5, -1.0]; m], dt);
    let normal = ActionDist::from_head(
        DistKind::Normal,
        &mean,
        Some(&t1(&[-0.5, 0.3], dt)),
        &t1(&[-1.0, -1.0], dt),
        &t1(&[1.0, 1.0], dt),
    )
    .unwrap();
    let head = mat(&vec![[0.5, 1.0, 2.0, -0.5]; m], dt);
    let beta = ActionDist::from_head(
        DistKind::Beta,
        &head,
        None,
        &t1(&[-1.0, 0.0], dt),
        &t1(&[2.0, 1.0], dt),
    )
    .unwrap();
    for d in [&normal, &beta] {
        let s1 = d.sample(&mut ChaCha8Rng::seed_from_u64(7)).unwrap();
        let s2 = d.sample(&mut ChaCha8Rng::seed_from_u64(7)).unwrap();
        let s3 = d.sample(&mut ChaCha8Rng::seed_from_u64(8)).unwrap();
        assert_eq!(s1.dims(), [m, 2]);
        assert_eq!(v(&s1), v(&s2));
        assert_ne!(v(&s1), v(&s3));
        let emp = v(&s1.mean(0).unwrap());
        let want = v(&d.mean().unwrap().mean(0).unwrap());
        // Standard error of the mean is < 0.025 for these spreads; allow 4σ.
        for (e, w) in emp.iter().zip(&want) {
            assert!((e - w).abs() < 0.1, "empirical mean {e} vs {w}");
        }
    }
    let s = v(&beta.sample(&mut ChaCha8Rng::seed_from_u64(1)).unwrap());
    assert!(
        s.chunks(2)
            .all(|p| (-1.0..=2.0).contains(&p[0]) && (0.0..=1.0).contains(&p[1]))
    );
}

#[test]
fn from_head_rejects_bad_shapes() {
    let dt = DType::F32;
    let (low, high) = (t1(&[-1.0, -1.0], dt), t1(&[1.0, 1.0], dt));
    let head3 = Tensor::zeros((5, 3), dt, &Device::Cpu).unwrap();
    assert!(ActionDist::from_head(DistKind::Beta, &head3, None, &low, &high).is_err());
    assert!(ActionDist::from_head(DistKind::Normal, &head3, None, &low, &high).is_err());
    let head4 = Tensor::zeros((5, 4), dt, &Device::Cpu).unwrap();
    let ls = t1(&[0.0, 0.0], dt);
    assert!(ActionDist::from_head(DistKind::Beta, &head4, Some(&ls), &low, &high).is_err());
    assert!(ActionDist::from_head(DistKind::Normal, &head4, Some(&ls), &low, &high).is_err());
}
