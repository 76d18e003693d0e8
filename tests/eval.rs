//! Metrics on hand-computed cases, and the assignment against brute force.

use raptr::assignment::{assign, mean_joint_distance};
use raptr::data::enclosing_box;
use raptr::eval::{oks, Mean, COCO17_SIGMAS};

fn total(cost: &[Vec<f64>], a: &[Option<usize>]) -> f64 {
    a.iter()
        .enumerate()
        .filter_map(|(r, c)| c.map(|c| cost[r][c]))
        .sum()
}

/// Every injective assignment of the smaller side, by recursion.
fn brute_force(cost: &[Vec<f64>]) -> f64 {
    fn go(cost: &[Vec<f64>], row: usize, used: &mut Vec<bool>, rows_left: usize) -> f64 {
        if row == cost.len() {
            return 0.0;
        }
        let cols = cost[0].len();
        let mut best = f64::INFINITY;
        // A row may stay unassigned only when there are more rows than columns.
        let free_cols = used.iter().filter(|u| !**u).count();
        if rows_left > free_cols {
            best = go(cost, row + 1, used, rows_left - 1);
        }
        for c in 0..cols {
            if !used[c] {
                used[c] = true;
                best = best.min(cost[row][c] + go(cost, row + 1, used, rows_left - 1));
                used[c] = false;
            }
        }
        best
    }
    go(cost, 0, &mut vec![false; cost[0].len()], cost.len())
}

#[test]
fn assignment_by_hand() {
    let cost = vec![
        vec![4.0, 1.0, 3.0],
        vec![2.0, 0.0, 5.0],
        vec![3.0, 2.0, 2.0],
    ];
    assert_eq!(assign(&cost), vec![Some(1), Some(0), Some(2)]);
    // More predictions than labels and the reverse.
    let wide = vec![vec![9.0, 1.0, 5.0], vec![1.0, 9.0, 9.0]];
    assert_eq!(assign(&wide), vec![Some(1), Some(0)]);
    let tall = vec![vec![9.0, 1.0], vec![1.0, 9.0], vec![0.5, 0.5]];
    let a = assign(&tall);
    assert_eq!(a.iter().filter(|c| c.is_some()).count(), 2);
    assert_eq!(total(&tall, &a), 1.5);
    assert_eq!(assign(&[]), Vec::<Option<usize>>::new());
    assert_eq!(assign(&[vec![]]), vec![None]);
}

#[test]
fn assignment_is_optimal_on_random_matrices() {
    let mut state = 7u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f64 / (1u64 << 24) as f64
    };
    for case in 0..200 {
        let rows = 1 + case % 5;
        let cols = 1 + (case / 5) % 5;
        let cost: Vec<Vec<f64>> = (0..rows)
            .map(|_| (0..cols).map(|_| (next() * 100.0).round()).collect())
            .collect();
        let a = assign(&cost);
        let mut cols_used: Vec<usize> = a.iter().flatten().copied().collect();
        cols_used.sort();
        cols_used.dedup();
        assert_eq!(cols_used.len(), rows.min(cols), "{cost:?}");
        assert_eq!(total(&cost, &a), brute_force(&cost), "{cost:?} -> {a:?}");
    }
}

#[test]
fn distances_boxes_and_oks_by_hand() {
    let a = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]];
    let b = [[3.0, 4.0, 0.0], [1.0, 1.0, 2.0]];
    assert_eq!(mean_joint_distance(&a, &b), 3.0); // (5 + 1) / 2
    let (centre, edges) = enclosing_box(&b);
    assert_eq!(centre, [2.0, 2.5, 1.0]);
    assert_eq!(edges, [2.0, 3.0, 2.0]);
    // One visible keypoint 10 px off, area 10000, sigma 0.025 (eye): exp(-100 / (2·10000·0.0025)).
    let pred = [[10.0, 0.0], [0.0, 0.0]];
    let label = [[0.0, 0.0], [50.0, 50.0]];
    let got = oks(&pred, &label, &[true, false], &COCO17_SIGMAS[1..3], 10000.0).unwrap();
    assert!((got - (-2.0f64).exp()).abs() < 1e-12);
    assert_eq!(
        oks(&pred, &label, &[false, false], &COCO17_SIGMAS, 1.0),
        None
    );
    assert_eq!(
        oks(&label, &label, &[true, true], &COCO17_SIGMAS, 1.0),
        Some(1.0)
    );
}

#[test]
fn means_merge_as_sums() {
    let (mut a, mut b, mut whole) = (Mean::default(), Mean::default(), Mean::default());
    for v in [1.0, 2.0, 6.0] {
        a.add(v);
        whole.add(v);
    }
    b.add(11.0);
    whole.add(11.0);
    a.merge(&b);
    assert_eq!(a, whole);
    assert_eq!(a.value(), Some(5.0));
    assert_eq!(Mean::default().value(), None);
}
