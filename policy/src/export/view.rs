//! The box-assignment layer's observations as ONNX nodes: the team's view of the boxes
//! ([`Hierarchy::view`]), the low level's egocentric observation given an assignment
//! ([`Hierarchy::low_level`]) and the learned high level's observation
//! ([`Hierarchy::hl_obs`]). Each is written with the f32 operations of its Rust counterpart in
//! their order, and its choices (the first robot that sees a box, the nearest partner, the
//! three nearest boxes and robots) with the same tie-breaking: the lower index first.

use super::graph::Builder;
use super::net::zeros_like_bn;
use crate::hierarchy::{HL_PER_BOX, Hierarchy, MATES, OBSTACLES, PER_MATE, PER_OBSTACLE};

/// Box-view features, `[B, K, VIEW]`: pos (2), vel (2), goal (2), orient (2), large (0/1).
const VIEW: usize = 9;
/// A key that sorts after every real distance.
const FAR: f32 = f32::INFINITY;

/// The team view of one batch of raw observations.
pub(crate) struct View {
    /// Robot positions, `[B, N, 2]` (m).
    pub robots: String,
    /// `[B, K, 9]`, see [`VIEW`] (zeros for boxes nobody sees).
    pub boxes: String,
    /// `[B, K]` bool: seen by some robot and not delivered.
    pub present: String,
    /// The box tokens of every robot, `[B, N, K, 14]`.
    pub tokens: String,
}

/// [`Hierarchy::view`] on `obs` `[B, N, obs_dim]`.
pub(crate) fn team_view(b: &mut Builder, h: &Hierarchy, obs: &str) -> View {
    let k = h.boxes();
    let w = h.box_width;
    let pos = b.slice(obs, 2, h.pos_offset, h.pos_offset + 2);
    let half = b.f32s("arena_half", &[2], &h.half);
    let robots = b.mul(&pos, &half);
    let tokens = b.slice(obs, 2, h.box_offset, h.box_offset + k * w);
    let tokens = b.reshape(&tokens, &[0, 0, k as i64, w as i64]);
    let feat = |b: &mut Builder, f: usize| {
        let t = b.pick(&tokens, 3, f);
        b.squeeze(&t, &[3]) // [B, N, K]
    };
    let seen = feat(b, 13);
    let seen = b.gt(&seen, 0.5);
    let seen_f = b.as_f32(&seen);
    let deliv = feat(b, 12);
    let deliv = b.gt(&deliv, 0.5);
    let deliv = b.as_f32(&deliv);
    let deliv = b.reduce_sum(&deliv, &[1], false);
    let delivered = b.gt(&deliv, 0.5); // [B, K]
    // The first robot (in robot order) that sees each box: the one whose running count of
    // sightings is 1 where it sees the box.
    let axis = b.i64s("axis", &[], &[1]);
    let count = b.op("CumSum", &[&seen_f, &axis], vec![]);
    let one = b.scalar(1.0);
    let first = b.cmp("Equal", &count, &one);
    let first = b.and(&first, &seen);
    let first = b.as_f32(&first);
    let first = b.unsqueeze(&first, &[3]); // [B, N, K, 1]
    let any = b.reduce_sum(&seen_f, &[1], false);
    let any = b.gt(&any, 0.5);
    let not_delivered = b.not(&delivered);
    let present = b.and(&any, &not_delivered);
    // Each robot's reading of every box: its position plus the relative position, and so on
    // (`pos = robot + t[0..2]`, `goal = pos + t[4..6]`, as the Rust view adds them).
    let rel = b.slice(&tokens, 3, 0, 2);
    let me = b.unsqueeze(&robots, &[2]); // [B, N, 1, 2]
    let bpos = b.add(&me, &rel);
    let vel = b.slice(&tokens, 3, 2, 4);
    let goal_rel = b.slice(&tokens, 3, 4, 6);
    let goal = b.add(&bpos, &goal_rel);
    let orient = b.slice(&tokens, 3, 8, 10);
    let large = b.pick(&tokens, 3, 10);
    let large = b.gt(&large, 0.5);
    let large = b.as_f32(&large);
    let reading = b.concat(&[&bpos, &vel, &goal, &orient, &large], 3); // [B, N, K, 9]
    // Selecting by a one-hot sum is exact: one term is the value, the others are zeros.
    let picked = b.mul(&reading, &first);
    let boxes = b.reduce_sum(&picked, &[1], false); // [B, K, 9]
    View {
        robots,
        boxes,
        present,
        tokens,
    }
}

/// `data` `[B, K, F]` at per-robot indices `idx` `[B, N]` (in range) → `[B, N, F]`.
fn rows(b: &mut Builder, data: &str, idx: &str, f: usize) -> String {
    let i = b.unsqueeze(idx, &[2]);
    let i = b.expand(&i, &[1, 1, f as i64]);
    b.gather_elements(data, &i, 1)
}

/// The `k` smallest of `keys` `[B, N, M]` (`FAR` for excluded entries), ascending, ties to the
/// lower index: their indices `[B, N, k]` and whether each is a real entry.
fn nearest(b: &mut Builder, keys: &str, k: usize) -> (String, String) {
    let kk = b.i64v("k", &[k as i64]);
    let out = b.op_n(
        "TopK",
        &[keys, &kk],
        vec![
            super::graph::int("axis", 2),
            super::graph::int("largest", 0),
            super::graph::int("sorted", 1),
        ],
        2,
    );
    let far = b.scalar(FAR);
    let real = b.cmp("Less", &out[0], &far);
    (out[1].clone(), real)
}

/// `tokens` `[B, N, M, W]` at `idx` `[B, N, k]` → `[B, N, k, W]`.
fn pick_tokens(b: &mut Builder, tokens: &str, idx: &str, w: usize) -> String {
    let i = b.unsqueeze(idx, &[3]);
    let i = b.expand(&i, &[1, 1, 1, w as i64]);
    b.gather_elements(tokens, &i, 2)
}

/// `[B, N, k, F]` rows kept where `real` `[B, N, k]`, flattened to `[B, N, slots·F]` with
/// zero slots after the first `k`.
fn slots(b: &mut Builder, x: &str, real: &str, k: usize, slots: usize, f: usize) -> String {
    let r = b.unsqueeze(real, &[3]);
    let x = b.keep_where(&r, x);
    let x = b.reshape(&x, &[0, 0, (k * f) as i64]);
    if k < slots {
        let z = zeros_like_bn(b, &x, 3, (slots - k) * f);
        b.concat(&[&x, &z], 2)
    } else {
        x
    }
}

/// [`Hierarchy::low_level`]: raw `obs` `[B, N, obs_dim]` and `assignment` `[B, N]` (i64, a
/// box index or −1) → the egocentric observation `[B, N, ll_dim]`.
pub(crate) fn low_level(b: &mut Builder, h: &Hierarchy, obs: &str, assignment: &str) -> String {
    let (n, k) = (h.agents(), h.boxes());
    let v = team_view(b, h, obs);
    // Which box each robot is on, and whether that box is there to work on.
    let zero_i = b.i64s("zero", &[], &[0]);
    let k_i = b.i64s("boxes", &[], &[k as i64]);
    let ge0 = b.cmp("GreaterOrEqual", assignment, &zero_i);
    let ltk = b.cmp("Less", assignment, &k_i);
    let in_range = b.and(&ge0, &ltk);
    let idx = b.where_(&in_range, assignment, &zero_i);
    let present_f = b.as_f32(&v.present);
    let present_f = b.unsqueeze(&present_f, &[2]); // [B, K, 1]
    let tp = rows(b, &present_f, &idx, 1); // [B, N, 1]
    let tp = b.squeeze(&tp, &[2]);
    let tp = b.gt(&tp, 0.5);
    let valid = b.and(&in_range, &tp); // [B, N]
    let valid3 = b.unsqueeze(&valid, &[2]);
    let sel = rows(b, &v.boxes, &idx, VIEW); // [B, N, 9]
    let me = v.robots.clone();
    let bpos = b.slice(&sel, 2, 0, 2);
    let bvel = b.slice(&sel, 2, 2, 4);
    let goal = b.slice(&sel, 2, 4, 6);
    let orient = b.slice(&sel, 2, 6, 8);
    let large = b.slice(&sel, 2, 8, 9);
    let rel = b.sub(&bpos, &me);
    let g_box = b.sub(&goal, &bpos);
    let g_me = b.sub(&goal, &me);
    // "Touching me" from the robot's own token of its box.
    let touch = b.pick(&v.tokens, 3, 11);
    let touch = b.squeeze(&touch, &[3]); // [B, N, K]
    let i3 = b.unsqueeze(&idx, &[2]);
    let touch = b.gather_elements(&touch, &i3, 2); // [B, N, 1]
    let vf = b.as_f32(&valid3);
    let zero = b.mul_scalar(&vf, 0.0);
    // The partner: the nearest other robot on the same box (the first such when tied).
    let pj = b.unsqueeze(&me, &[1]); // [B, 1, N, 2]
    let pi = b.unsqueeze(&me, &[2]); // [B, N, 1, 2]
    let dd = b.sub(&pj, &pi); // robots[j] − me
    let dx = b.pick(&dd, 3, 0);
    let dy = b.pick(&dd, 3, 1);
    let dist = b.hypot(&dx, &dy);
    let dist = b.squeeze(&dist, &[3]); // [B, N, N]
    let aj = b.unsqueeze(assignment, &[1]);
    let ai = b.unsqueeze(assignment, &[2]);
    let same = b.cmp("Equal", &aj, &ai);
    let mut not_eye = vec![true; n * n];
    for i in 0..n {
        not_eye[i * n + i] = false;
    }
    let not_eye: Vec<i64> = not_eye.iter().map(|&x| i64::from(x)).collect();
    let not_eye = b.i64s("not_self", &[n, n], &not_eye);
    let one_i = b.i64s("one", &[], &[1]);
    let not_eye = b.cmp("Equal", &not_eye, &one_i);
    let cand = b.and(&same, &not_eye);
    let cand = b.and(&cand, &valid3);
    let far = b.scalar(FAR);
    let dmask = b.where_(&cand, &dist, &far);
    let j = b.op(
        "ArgMin",
        &[&dmask],
        vec![
            super::graph::int("axis", 2),
            super::graph::int("keepdims", 0),
            super::graph::int("select_last_index", 0),
        ],
    ); // [B, N]
    let cand_f = b.as_f32(&cand);
    let has = b.reduce_sum(&cand_f, &[2], true);
    let has = b.gt(&has, 0.5); // [B, N, 1]
    let ppos = rows(b, &me, &j, 2);
    let prel = b.sub(&ppos, &me);
    let prel = b.keep_where(&has, &prel);
    let has_f = b.as_f32(&has);
    let target = b.concat(
        &[
            &rel, &bvel, &g_box, &g_me, &orient, &large, &touch, &zero, &vf, &prel, &has_f, &vf,
        ],
        2,
    );
    let target = b.keep_where(&valid3, &target); // [B, N, 18]

    // The nearest other boxes each robot sees itself (its own tokens), not its target.
    let kc = k.min(64);
    let toks = if kc < k {
        b.slice(&v.tokens, 2, 0, kc)
    } else {
        v.tokens.clone()
    };
    let seen = b.pick(&toks, 3, 13);
    let seen = b.squeeze(&seen, &[3]);
    let seen = b.gt(&seen, 0.5); // [B, N, Kc]
    let ar: Vec<i64> = (0..kc as i64).collect();
    let ar = b.i64v("box_index", &ar);
    let is_target = b.cmp("Equal", &ai, &ar);
    let not_target = b.not(&is_target);
    let ok = b.and(&seen, &not_target);
    let tx = b.pick(&toks, 3, 0);
    let ty = b.pick(&toks, 3, 1);
    let (tx2, ty2) = (b.square(&tx), b.square(&ty));
    let key = b.add(&tx2, &ty2);
    let key = b.squeeze(&key, &[3]);
    let key = b.where_(&ok, &key, &far);
    let ko = OBSTACLES.min(kc);
    let (oi, oreal) = nearest(b, &key, ko);
    let ot = pick_tokens(b, &toks, &oi, h.box_width); // [B, N, ko, 14]
    let of = b.gather_const(&ot, &[0, 1, 2, 3, 8, 9, 10], &[7], 3);
    let ones = b.mul_scalar(&of, 0.0);
    let ones = b.slice(&ones, 3, 0, 1);
    let ones = b.add_scalar(&ones, 1.0);
    let of = b.concat(&[&of, &ones], 3);
    let obstacles = slots(b, &of, &oreal, ko, OBSTACLES, PER_OBSTACLE);

    // The nearest other robots it sees, and whether they are on its box.
    let mates = match h.robot_offset {
        Some(ro) if n > 1 => {
            let m = (n - 1).min(32);
            let rt = b.slice(obs, 2, ro, ro + m * 5);
            let rt = b.reshape(&rt, &[0, 0, m as i64, 5]);
            let vis = b.pick(&rt, 3, 4);
            let vis = b.squeeze(&vis, &[3]);
            let vis = b.gt(&vis, 0.5);
            let rx = b.pick(&rt, 3, 0);
            let ry = b.pick(&rt, 3, 1);
            let (rx2, ry2) = (b.square(&rx), b.square(&ry));
            let key = b.add(&rx2, &ry2);
            let key = b.squeeze(&key, &[3]);
            let key = b.where_(&vis, &key, &far);
            let km = MATES.min(m);
            let (mi, mreal) = nearest(b, &key, km);
            let mt = pick_tokens(b, &rt, &mi, 5); // [B, N, km, 5]
            let mf = b.slice(&mt, 3, 0, 4);
            // Slot s of robot i is robot s, or s + 1 from i on.
            let jmap: Vec<i64> = (0..n)
                .flat_map(|i| (0..m).map(move |s| if s < i { s as i64 } else { s as i64 + 1 }))
                .collect();
            let jmap = b.i64s("mate_robot", &[n, m], &jmap);
            let aj = b.op(
                "Gather",
                &[assignment, &jmap],
                vec![super::graph::int("axis", 1)],
            );
            let aj = b.gather_elements(&aj, &mi, 2); // [B, N, km]
            let same = b.cmp("Equal", &aj, &ai);
            let mine = b.cmp("GreaterOrEqual", &ai, &zero_i);
            let same = b.and(&same, &mine);
            let same = b.as_f32(&same);
            let same = b.unsqueeze(&same, &[3]);
            let ones = b.mul_scalar(&same, 0.0);
            let ones = b.add_scalar(&ones, 1.0);
            let mf = b.concat(&[&mf, &ones, &same], 3);
            slots(b, &mf, &mreal, km, MATES, PER_MATE)
        }
        _ => zeros_like_bn(b, obs, 3, MATES * PER_MATE),
    };
    let own = b.slice(obs, 2, 0, h.own);
    b.concat(&[&own, &target, &obstacles, &mates], 2)
}

/// [`Hierarchy::hl_obs`]: raw `obs` and the current `assignment` → `[B, N, hl_dim]`.
pub(crate) fn high_obs(b: &mut Builder, h: &Hierarchy, obs: &str, assignment: &str) -> String {
    let (n, k) = (h.agents(), h.boxes());
    let v = team_view(b, h, obs);
    let bpos = b.slice(&v.boxes, 2, 0, 2); // [B, K, 2]
    let goal = b.slice(&v.boxes, 2, 4, 6);
    let large = b.slice(&v.boxes, 2, 8, 9);
    // Per box: whether its straight path to the goal runs into another visible box.
    let d = b.sub(&goal, &bpos);
    let d0 = b.pick(&d, 2, 0); // [B, K, 1]
    let d1 = b.pick(&d, 2, 1);
    let (d00, d11) = (b.square(&d0), b.square(&d1));
    let len2 = b.add(&d00, &d11);
    let p0 = b.pick(&bpos, 2, 0);
    let p1 = b.pick(&bpos, 2, 1);
    let o0 = b.squeeze(&p0, &[2]);
    let o0 = b.unsqueeze(&o0, &[1]); // [B, 1, K]: the other box k
    let o1 = b.squeeze(&p1, &[2]);
    let o1 = b.unsqueeze(&o1, &[1]);
    let e0 = b.sub(&o0, &p0); // [B, K(b), K(k)]
    let e1 = b.sub(&o1, &p1);
    let a0 = b.mul(&e0, &d0);
    let a1 = b.mul(&e1, &d1);
    let dot = b.add(&a0, &a1);
    let t = b.div(&dot, &len2);
    let t = b.clip(&t, 0.0, 1.0);
    let td0 = b.mul(&t, &d0);
    let td1 = b.mul(&t, &d1);
    let c0 = b.add(&p0, &td0);
    let c1 = b.add(&p1, &td1);
    let f0 = b.sub(&c0, &o0);
    let f1 = b.sub(&c1, &o1);
    let dist = b.hypot(&f0, &f1);
    let size = |kk: usize| h.sizes.get(kk).copied().unwrap_or(0.5);
    let mut clear = vec![0f32; k * k];
    for bb in 0..k {
        for kk in 0..k {
            clear[bb * k + kk] = std::f32::consts::FRAC_1_SQRT_2 * (size(bb) + size(kk)) + 0.15;
        }
    }
    let clear = b.f32s("clearance", &[k, k], &clear);
    let near = b.cmp("Less", &dist, &clear);
    let ahead = b.gt(&t, 0.0);
    let hit = b.and(&near, &ahead);
    let pk = b.unsqueeze(&v.present, &[1]); // [B, 1, K]
    let hit = b.and(&hit, &pk);
    let mut off = vec![1i64; k * k];
    for bb in 0..k {
        off[bb * k + bb] = 0;
    }
    let off = b.i64s("other_box", &[k, k], &off);
    let one_i = b.i64s("one", &[], &[1]);
    let off = b.cmp("Equal", &off, &one_i);
    let hit = b.and(&hit, &off);
    let hit = b.as_f32(&hit);
    let hits = b.reduce_sum(&hit, &[2], true); // [B, K, 1]
    let blocked = b.gt(&hits, 0.5);
    let eps = b.scalar(1e-6);
    let long = b.cmp("GreaterOrEqual", &len2, &eps);
    let blocked = b.and(&blocked, &long);
    let blocked = b.as_f32(&blocked); // [B, K, 1]
    let g0 = b.pick(&goal, 2, 0);
    let g1 = b.pick(&goal, 2, 1);
    let q0 = b.sub(&p0, &g0);
    let q1 = b.sub(&p1, &g1);
    let dgoal = b.hypot(&q0, &q1); // [B, K, 1]
    // Robots on each box now.
    let ar: Vec<i64> = (0..k as i64).collect();
    let ar = b.i64v("box_index", &ar);
    let ai = b.unsqueeze(assignment, &[2]);
    let on = b.cmp("Equal", &ai, &ar);
    let on = b.as_f32(&on); // [B, N, K]
    let total = b.reduce_sum(&on, &[1], true); // [B, 1, K]
    let others = b.sub(&total, &on);
    let nn = b.scalar(n as f32);
    let others = b.div(&others, &nn);
    // Per robot and box: [1, pos − me, goal − pos, large, blocked, |pos − goal|, others/N, mine].
    let me = b.unsqueeze(&v.robots, &[2]); // [B, N, 1, 2]
    let bp4 = b.unsqueeze(&bpos, &[1]); // [B, 1, K, 2]
    let rel = b.sub(&bp4, &me); // [B, N, K, 2]
    let gb = b.sub(&goal, &bpos);
    let box_part = b.concat(&[&gb, &large, &blocked, &dgoal], 2); // [B, K, 5]
    let box_part = b.unsqueeze(&box_part, &[1]);
    let zeros = b.mul_scalar(&rel, 0.0);
    let zeros = b.slice(&zeros, 3, 0, 1); // [B, N, K, 1]
    let box_part = b.add(&box_part, &zeros); // [B, N, K, 5]
    let ones = b.add_scalar(&zeros, 1.0);
    let others = b.unsqueeze(&others, &[3]);
    let on4 = b.unsqueeze(&on, &[3]);
    let row = b.concat(&[&ones, &rel, &box_part, &others, &on4], 3); // [B, N, K, 10]
    let pres = b.unsqueeze(&v.present, &[1]);
    let pres = b.unsqueeze(&pres, &[3]); // [B, 1, K, 1]
    let row = b.keep_where(&pres, &row);
    let row = b.reshape(&row, &[0, 0, (k * HL_PER_BOX) as i64]);
    let own = b.slice(obs, 2, 0, h.own);
    b.concat(&[&own, &row], 2)
}
