//! Maximum-weight assignment of rows to columns (Kuhn–Munkres, the Hungarian method) for the
//! scripted level's many small problems.
//!
//! This is pathfinding 4.16's `kuhn_munkres` (MIT / Apache-2.0) step for step: the same
//! labels, the same choice of the smallest slack (the first one, scanning columns in order),
//! the same augmenting paths, so the same assignment, ties included (tested against it). What
//! differs is where its buffers live. pathfinding allocates eight vectors and an index set
//! (hashing every row it adds) per call, and the scripted assignment solves up to 56 matrices
//! of 4 rows per decision, on a policy server's hot path. A [`Solver`] keeps
//! its buffers between calls.

/// Reusable buffers of the solver; one per decision (or per thread) is enough.
#[derive(Debug, Default)]
pub struct Solver {
    /// The column matched to each row.
    xy: Vec<Option<usize>>,
    /// The row matched to each column.
    yx: Vec<Option<usize>>,
    /// Row labels.
    lx: Vec<i64>,
    /// Column labels.
    ly: Vec<i64>,
    /// Rows on the current alternating tree, in the order they joined it.
    tree: Vec<usize>,
    /// Per column on the tree, the row it was reached from.
    alternating: Vec<Option<usize>>,
    /// Per column, the smallest margin to a row on the tree, and that row.
    slack: Vec<i64>,
    slackx: Vec<usize>,
    /// The answer: the column of each row.
    cols: Vec<usize>,
}

impl Solver {
    /// The assignment of each of `rows` rows to a distinct one of `cols` columns that
    /// maximises the summed weights, `w` row-major `[rows, cols]`: the total and each row's
    /// column. Needs `rows ≤ cols` and weights far from `i64`'s bounds.
    pub fn solve(&mut self, rows: usize, cols: usize, w: &[i64]) -> (i64, &[usize]) {
        assert!(
            rows <= cols,
            "{rows} rows, {cols} columns: more rows than columns"
        );
        assert_eq!(w.len(), rows * cols, "weights are not [{rows}, {cols}]");
        let at = |x: usize, y: usize| w[x * cols + y];
        let Self {
            xy,
            yx,
            lx,
            ly,
            tree,
            alternating,
            slack,
            slackx,
            cols: out,
        } = self;
        xy.clear();
        xy.resize(rows, None);
        yx.clear();
        yx.resize(cols, None);
        lx.clear();
        lx.extend((0..rows).map(|x| (0..cols).map(|y| at(x, y)).max().unwrap_or(0)));
        ly.clear();
        ly.resize(cols, 0);
        slack.clear();
        slack.resize(cols, 0);
        for root in 0..rows {
            alternating.clear();
            alternating.resize(cols, None);
            tree.clear();
            tree.push(root);
            for y in 0..cols {
                slack[y] = lx[root] + ly[y] - at(root, y);
            }
            slackx.clear();
            slackx.resize(cols, root);
            let end = loop {
                // The smallest slack off the tree, and its edge.
                let (mut delta, mut x, mut y) = (i64::MAX, 0, 0);
                for yy in 0..cols {
                    if alternating[yy].is_none() && slack[yy] < delta {
                        delta = slack[yy];
                        x = slackx[yy];
                        y = yy;
                    }
                }
                if delta > 0 {
                    for &t in tree.iter() {
                        lx[t] -= delta;
                    }
                    for yy in 0..cols {
                        if alternating[yy].is_some() {
                            ly[yy] += delta;
                        } else {
                            slack[yy] -= delta;
                        }
                    }
                }
                alternating[y] = Some(x);
                let Some(x) = yx[y] else {
                    break y;
                };
                // `x` is matched to `y`, which was off the tree, so `x` is new to it.
                tree.push(x);
                for yy in 0..cols {
                    if alternating[yy].is_none() {
                        let alt = lx[x] + ly[yy] - at(x, yy);
                        if slack[yy] > alt {
                            slack[yy] = alt;
                            slackx[yy] = x;
                        }
                    }
                }
            };
            // Flip the augmenting path.
            let mut y = Some(end);
            while let Some(yy) = y {
                let Some(x) = alternating[yy] else {
                    break;
                };
                let prev = xy[x];
                yx[yy] = Some(x);
                xy[x] = Some(yy);
                y = prev;
            }
        }
        out.clear();
        out.extend(xy.iter().map(|c| c.unwrap_or(0)));
        (lx.iter().sum::<i64>() + ly.iter().sum::<i64>(), out)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use pathfinding::kuhn_munkres::kuhn_munkres;
    use pathfinding::matrix::Matrix;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The same total and the same columns as pathfinding's solver, one `Solver` reused over
    /// every shape from 1×1 to 6×12, with weights drawn from small ranges (many ties) and wide
    /// ones, negative and positive.
    #[test]
    fn solves_as_pathfinding_does_ties_included() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut solver = Solver::default();
        let mut cases = 0;
        for rows in 1..=6 {
            for cols in rows..=12 {
                for range in [2i64, 5, 1_000, 2_000_000] {
                    for _ in 0..6 {
                        let w: Vec<i64> = (0..rows * cols)
                            .map(|_| rng.random_range(-range..=range))
                            .collect();
                        let m = Matrix::from_vec(rows, cols, w.clone()).unwrap();
                        let (want_total, want_cols) = kuhn_munkres(&m);
                        let (total, got) = solver.solve(rows, cols, &w);
                        assert_eq!(total, want_total, "{rows}×{cols}: {w:?}");
                        assert_eq!(got, want_cols.as_slice(), "{rows}×{cols}: {w:?}");
                        cases += 1;
                    }
                }
            }
        }
        assert_eq!(cases, 57 * 4 * 6);
    }

    /// Hand-checked: rows 0, 1 want column 0 most, but 0 loses less by moving.
    #[test]
    fn a_hand_computed_assignment() {
        let w = [9, 8, 1, 10, 2, 3];
        let mut solver = Solver::default();
        let (total, cols) = solver.solve(2, 3, &w);
        assert_eq!((total, cols), (18, &[1usize, 0][..]));
    }
}
