//! Optimal assignment (the Hungarian algorithm) and its usual cost, the mean joint distance:
//! the one home of matching, used by the metrics (predictions to labelled people) and by the
//! stream's tracking (poses to earlier poses).

/// Optimal assignment of rows to columns minimising the total cost (Hungarian algorithm,
/// O(n²m)). `cost` is `rows x cols`, any shape; every row gets a column when `rows <= cols`,
/// otherwise every column gets a row. Returns, per row, its column (or `None`). Non-finite costs
/// (and the entries a row shorter than the first lacks) are treated as prohibitively large.
pub fn assign(cost: &[Vec<f64>]) -> Vec<Option<usize>> {
    let rows = cost.len();
    let cols = cost.first().map_or(0, Vec::len);
    if rows == 0 || cols == 0 {
        return vec![None; rows];
    }
    let big = cost
        .iter()
        .flatten()
        .filter(|c| c.is_finite())
        .fold(0.0f64, |a, &c| a.max(c.abs()))
        * 4.0
        * (rows + cols) as f64
        + 1.0;
    // A row shorter than the first (a ragged matrix) has no cost for the columns it lacks.
    let at = |r: usize, c: usize| match cost[r].get(c) {
        Some(&v) if v.is_finite() => v,
        _ => big,
    };
    // Work on n <= m (rows <= cols); transpose otherwise.
    let transposed = rows > cols;
    let (n, m) = if transposed {
        (cols, rows)
    } else {
        (rows, cols)
    };
    let a = |i: usize, j: usize| if transposed { at(j, i) } else { at(i, j) };
    // Potentials and matching, 1-based with a virtual column 0 (e-maxx formulation).
    let (mut u, mut v) = (vec![0.0; n + 1], vec![0.0; m + 1]);
    let mut matched_row = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        matched_row[0] = i;
        let mut j0 = 0;
        let mut min_v = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = matched_row[j0];
            let (mut delta, mut j1) = (f64::INFINITY, 0);
            for j in 1..=m {
                if !used[j] {
                    let cur = a(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < min_v[j] {
                        min_v[j] = cur;
                        way[j] = j0;
                    }
                    if min_v[j] < delta {
                        delta = min_v[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[matched_row[j]] += delta;
                    v[j] -= delta;
                } else {
                    min_v[j] -= delta;
                }
            }
            j0 = j1;
            if matched_row[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            matched_row[j0] = matched_row[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut result = vec![None; rows];
    for (j, &row) in matched_row.iter().enumerate().skip(1) {
        if row != 0 {
            let (i, jj) = (row - 1, j - 1);
            if transposed {
                result[jj] = Some(i);
            } else {
                result[i] = Some(jj);
            }
        }
    }
    result
}

/// Mean of the joint-wise Euclidean distances between two poses of the same joints.
pub fn mean_joint_distance(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    let d: f64 = a.iter().zip(b).map(|(p, q)| distance(p, q)).sum();
    d / a.len().max(1) as f64
}

/// The Euclidean distance between two points.
pub fn distance(p: &[f64; 3], q: &[f64; 3]) -> f64 {
    ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
}
