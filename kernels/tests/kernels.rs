//! The fast kernels against their naive twins and hand-computed cases.

use candle_core::{DType, Device, Tensor};
use raptr_kernels::naive::{self, SamplingShape};
use raptr_kernels::{apply_view_mask, DeformSampling, ViewLayout};

/// Largest absolute difference allowed between the f32 kernels and the f64 twins.
const TOL: f32 = 1e-5;

/// A small deterministic generator (xorshift), uniform in [lo, hi).
struct Rng(u64);
impl Rng {
    fn uniform(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                self.0 ^= self.0 << 13;
                self.0 ^= self.0 >> 7;
                self.0 ^= self.0 << 17;
                lo + (hi - lo) * ((self.0 >> 40) as f32 / (1u64 << 24) as f32)
            })
            .collect()
    }
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn hor() -> ViewLayout {
    ViewLayout {
        levels: vec![(4, 5), (2, 3), (1, 1)],
        col_axis: 0,
        row_axis: 2,
    }
}
fn ver() -> ViewLayout {
    ViewLayout {
        levels: vec![(4, 3), (2, 2), (1, 2)],
        col_axis: 1,
        row_axis: 2,
    }
}
fn third() -> ViewLayout {
    ViewLayout {
        levels: vec![(3, 3), (1, 1), (2, 1)],
        col_axis: 0,
        row_axis: 1,
    }
}

struct Case {
    views: Vec<ViewLayout>,
    shape: SamplingShape,
    value: Vec<f32>,
    loc: Vec<f32>,
    weights: Vec<f32>,
}

/// Random value and weights; locations from -0.5 to 1.5 so that many fall outside, plus, in the
/// first points, every border of the map and exact pixel centres.
fn case(views: Vec<ViewLayout>, loc_dim: usize, seed: u64) -> Case {
    let shape = SamplingShape {
        batch: 2,
        query_batch: 4,
        queries: 3,
        heads: 2,
        head_dim: 3,
        points: 5,
        loc_dim,
    };
    let mut rng = Rng(seed);
    let tokens: usize = views
        .iter()
        .flat_map(|v| &v.levels)
        .map(|(r, c)| r * c)
        .sum();
    let levels = views[0].levels.len();
    let value = rng.uniform(
        shape.batch * tokens * shape.heads * shape.head_dim,
        -1.0,
        1.0,
    );
    let npoints = shape.query_batch * shape.queries * shape.heads * levels * shape.points;
    let mut loc = rng.uniform(npoints * loc_dim, -0.5, 1.5);
    let specials: [f32; 9] = [0.0, 1.0, 0.1, 0.5, 0.25, -0.1, 1.1, 0.125, 0.9];
    for (i, l) in loc
        .iter_mut()
        .take(specials.len() * loc_dim * 3)
        .enumerate()
    {
        *l = specials[(i / loc_dim + i % loc_dim) % specials.len()];
    }
    let weights = rng.uniform(npoints * views.len(), 0.0, 1.0);
    Case {
        views,
        shape,
        value,
        loc,
        weights,
    }
}

fn run_fast(c: &Case) -> Vec<f32> {
    let s = c.shape;
    let levels = c.views[0].levels.len();
    let op = DeformSampling::new(c.views.clone(), s.loc_dim).unwrap();
    let dev = Device::Cpu;
    let value =
        Tensor::from_slice(&c.value, (s.batch, op.tokens(), s.heads, s.head_dim), &dev).unwrap();
    let loc_shape = (
        s.query_batch,
        s.queries,
        s.heads,
        levels,
        s.points,
        s.loc_dim,
    );
    let loc = Tensor::from_slice(&c.loc, loc_shape, &dev).unwrap();
    let w_shape = (
        s.query_batch,
        s.queries,
        s.heads,
        levels,
        s.points,
        c.views.len(),
    );
    let weights = Tensor::from_slice(&c.weights, w_shape, &dev).unwrap();
    let out = op.forward(&value, &loc, &weights).unwrap();
    assert_eq!(
        out.dims(),
        &[s.query_batch, s.queries, s.heads * s.head_dim]
    );
    out.flatten_all().unwrap().to_vec1().unwrap()
}

fn check(c: &Case) {
    let fast = run_fast(c);
    let slow = naive::deform_sampling(&c.views, c.shape, &c.value, &c.loc, &c.weights);
    let diff = max_diff(&fast, &slow);
    assert!(diff <= TOL, "max difference {diff} > {TOL}");
    assert!(slow.iter().any(|&x| x != 0.0), "the case samples nothing");
}

#[test]
fn one_view_2d_matches_naive() {
    check(&case(
        vec![ViewLayout {
            levels: hor().levels,
            col_axis: 0,
            row_axis: 1,
        }],
        2,
        1,
    ));
}

#[test]
fn two_views_3d_matches_naive() {
    check(&case(vec![hor(), ver()], 3, 2));
}

#[test]
fn three_views_3d_matches_naive() {
    check(&case(vec![hor(), ver(), third()], 3, 3));
}

#[test]
fn one_by_one_maps_match_naive() {
    let tiny = ViewLayout {
        levels: vec![(1, 1), (1, 1)],
        col_axis: 0,
        row_axis: 2,
    };
    let tiny_ver = ViewLayout {
        levels: vec![(1, 1), (1, 1)],
        col_axis: 1,
        row_axis: 2,
    };
    check(&case(vec![tiny, tiny_ver], 3, 4));
}

/// Samples one point of a 2x3 single-level map with weight 1.
fn sample_one(x: f32, y: f32) -> f32 {
    let view = ViewLayout {
        levels: vec![(2, 3)],
        col_axis: 0,
        row_axis: 1,
    };
    let op = DeformSampling::new(vec![view], 2).unwrap();
    let dev = Device::Cpu;
    let value = Tensor::new(&[1f32, 2., 3., 4., 5., 6.], &dev)
        .unwrap()
        .reshape((1, 6, 1, 1))
        .unwrap();
    let loc = Tensor::new(&[x, y], &dev)
        .unwrap()
        .reshape((1, 1, 1, 1, 1, 2))
        .unwrap();
    let w = Tensor::ones((1, 1, 1, 1, 1, 1), DType::F32, &dev).unwrap();
    op.forward(&value, &loc, &w)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()[0]
}

#[test]
fn pixel_centres_give_the_pixel() {
    // Map [[1, 2, 3], [4, 5, 6]]: the centre of pixel (row r, col c) is ((c+0.5)/3, (r+0.5)/2).
    for r in 0..2 {
        for c in 0..3 {
            let got = sample_one((c as f32 + 0.5) / 3.0, (r as f32 + 0.5) / 2.0);
            assert_eq!(got, (r * 3 + c + 1) as f32);
        }
    }
}

#[test]
fn borders_fade_to_zero_outside() {
    // x = 0 sits half a pixel left of column 0's centre: half of column 0, half of zero padding.
    assert!((sample_one(0.0, 0.25) - 0.5).abs() < 1e-6);
    // The bottom-right corner of the map: a quarter of pixel (1, 2).
    assert!((sample_one(1.0, 1.0) - 1.5).abs() < 1e-6);
    // Midway between the centres of columns 0 and 1 of row 0.
    assert!((sample_one(1.0 / 3.0, 0.25) - 1.5).abs() < 1e-6);
    // A pixel or more outside: nothing.
    assert_eq!(sample_one(-0.2, 0.5), 0.0);
    assert_eq!(sample_one(0.5, 1.5), 0.0);
    assert_eq!(sample_one(f32::NAN, 0.5), 0.0);
}

#[test]
fn f16_and_bf16_inputs_are_accepted() {
    let c = case(vec![hor(), ver()], 3, 5);
    let s = c.shape;
    let op = DeformSampling::new(c.views.clone(), 3).unwrap();
    let dev = Device::Cpu;
    let value =
        Tensor::from_slice(&c.value, (s.batch, op.tokens(), s.heads, s.head_dim), &dev).unwrap();
    let loc = Tensor::from_slice(
        &c.loc,
        (s.query_batch, s.queries, s.heads, 3, s.points, 3),
        &dev,
    )
    .unwrap();
    let w = Tensor::from_slice(
        &c.weights,
        (s.query_batch, s.queries, s.heads, 3, s.points, 2),
        &dev,
    )
    .unwrap();
    let want = op.forward(&value, &loc, &w).unwrap();
    for dt in [DType::F16, DType::BF16] {
        let got = op
            .forward(
                &value.to_dtype(dt).unwrap(),
                &loc.to_dtype(dt).unwrap(),
                &w.to_dtype(dt).unwrap(),
            )
            .unwrap();
        let diff = (got - &want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 0.1, "{dt:?} differs by {diff}");
    }
}

#[test]
fn wrong_shapes_are_errors() {
    let op = DeformSampling::new(vec![hor(), ver()], 3).unwrap();
    let dev = Device::Cpu;
    let value = Tensor::zeros((1, op.tokens() + 1, 2, 3), DType::F32, &dev).unwrap();
    let loc = Tensor::zeros((1, 1, 2, 3, 1, 3), DType::F32, &dev).unwrap();
    let w = Tensor::zeros((1, 1, 2, 3, 1, 2), DType::F32, &dev).unwrap();
    let err = op.forward(&value, &loc, &w).unwrap_err().to_string();
    assert!(err.contains("tokens"), "{err}");
    assert!(DeformSampling::new(vec![], 3).is_err());
    assert!(
        DeformSampling::new(vec![hor()], 2).is_err(),
        "row axis 2 needs 3-D locations"
    );
}

fn mask_case(logits: Vec<f32>, seed: u64) -> (Vec<f32>, Vec<f32>, [usize; 6]) {
    let dims = [2, 1, 2, 3, 4, 2]; // Bq, Q, M, S, P, V
    let mut rng = Rng(seed);
    let mut w = rng.uniform(dims.iter().product(), 0.0, 1.0);
    for head in w.chunks_mut(3 * 4 * 2) {
        let total: f32 = head.iter().sum();
        head.iter_mut().for_each(|x| *x /= total);
    }
    (w, logits, dims)
}

fn run_mask(w: &[f32], logits: &[f32], d: [usize; 6]) -> Vec<f32> {
    let dev = Device::Cpu;
    let wt = Tensor::from_slice(w, &d, &dev).unwrap();
    let lt = Tensor::from_slice(logits, (d[0], d[1], d[4], d[5]), &dev).unwrap();
    apply_view_mask(&wt, &lt)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

#[test]
fn every_mask_pattern_matches_naive_and_the_rule() {
    // Sample 0: points [1,1], [1,0], [0,1], [0,0]; sample 1: every view dropped.
    let logits = vec![
        1., 2., 3., -1., -2., 0.5, -1., -0.1, -1., -1., -1., -1., -1., -1., -1., -1.,
    ];
    let (w, logits, d) = mask_case(logits, 7);
    let fast = run_mask(&w, &logits, d);
    let slow = naive::view_mask(&w, &logits, d[2], d[3], d[4], d[5]);
    assert!(max_diff(&fast, &slow) <= 1e-6);
    let per_head = d[3] * d[4] * d[5];
    for (h, head) in fast.chunks(per_head).enumerate() {
        let total: f32 = head.iter().sum();
        let want = if h < d[2] { 1.0 } else { 0.0 };
        assert!((total - want).abs() < 1e-5, "head {h} sums to {total}");
    }
    // Sample 0, head 0, level 0: hand-computed from the rule.
    let at = |s: usize, p: usize, v: usize| (s * 4 + p) * 2 + v;
    let pool: f32 = (0..3).map(|s| w[at(s, 3, 0)] + w[at(s, 3, 1)]).sum();
    let share = pool / (3.0 * 4.0); // 4 kept entries per level, 3 levels
    let close = |a: f32, b: f32| assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    close(fast[at(0, 0, 0)], w[at(0, 0, 0)] + share);
    close(fast[at(0, 0, 1)], w[at(0, 0, 1)] + share);
    close(fast[at(0, 1, 0)], w[at(0, 1, 0)] + w[at(0, 1, 1)] + share);
    close(fast[at(0, 1, 1)], 0.0);
    close(fast[at(0, 2, 0)], 0.0);
    close(fast[at(0, 2, 1)], w[at(0, 2, 0)] + w[at(0, 2, 1)] + share);
    close(fast[at(0, 3, 0)], 0.0);
    close(fast[at(0, 3, 1)], 0.0);
}

#[test]
fn mask_keeps_everything_when_all_logits_are_positive() {
    let (w, logits, d) = mask_case(vec![1.0; 16], 8);
    assert!(max_diff(&run_mask(&w, &logits, d), &w) <= 1e-7);
}

mod conv {
    use super::{max_diff, Rng};
    use raptr_kernels::conv::{max_pool_3x3_s2, ConvGeometry, FeatureMap, PackedConv};
    use raptr_kernels::naive;

    fn map(rng: &mut Rng, batch: usize, channels: usize, rows: usize, cols: usize) -> FeatureMap {
        FeatureMap {
            data: rng.uniform(batch * channels * rows * cols, -1.0, 1.0),
            batch,
            channels,
            rows,
            cols,
        }
    }

    #[test]
    fn packed_conv_matches_direct_convolution() {
        let mut rng = Rng(11);
        // The backbone's shapes: the 7x7 stem, 3x3 stride 1 and 2, 1x1 stride 2 and 1, odd sizes.
        for (cin, cout, kernel, stride, padding, rows, cols) in [
            (4, 6, 7, 2, 3, 17, 12),
            (5, 7, 3, 1, 1, 9, 8),
            (5, 6, 3, 2, 1, 9, 7),
            (5, 8, 1, 2, 0, 7, 6),
            (6, 3, 1, 1, 0, 4, 5),
        ] {
            let g = ConvGeometry {
                cin,
                cout,
                kernel,
                stride,
                padding,
            };
            let weight = rng.uniform(cout * cin * kernel * kernel, -0.5, 0.5);
            let bias = rng.uniform(cout, -0.5, 0.5);
            let conv = PackedConv::new(g, weight.clone(), bias.clone()).unwrap();
            let x = map(&mut rng, 2, cin, rows, cols);
            let want = naive::conv2d(
                &x.data,
                2,
                (cin, rows, cols),
                &weight,
                &bias,
                (cout, kernel),
                stride,
                padding,
            );
            let plain = conv.forward(&x, None, false).unwrap();
            assert!(max_diff(&plain.data, &want) < 1e-5, "{g:?}");
            // Fused residual and ReLU.
            let residual = map(&mut rng, 2, cout, plain.rows, plain.cols);
            let fused = conv.forward(&x, Some(&residual), true).unwrap();
            let expect: Vec<f32> = want
                .iter()
                .zip(&residual.data)
                .map(|(a, r)| (a + r).max(0.0))
                .collect();
            assert!(max_diff(&fused.data, &expect) < 1e-5, "{g:?} fused");
        }
    }

    #[test]
    fn conv_refuses_inputs_that_do_not_fit() {
        let g = ConvGeometry {
            cin: 2,
            cout: 3,
            kernel: 3,
            stride: 1,
            padding: 1,
        };
        assert!(PackedConv::new(g, vec![0.0; 5], vec![0.0; 3]).is_none());
        let conv = PackedConv::new(g, vec![0.0; 54], vec![0.0; 3]).unwrap();
        let x = FeatureMap {
            data: vec![0.0; 3 * 4 * 4],
            batch: 1,
            channels: 3,
            rows: 4,
            cols: 4,
        };
        assert!(conv.forward(&x, None, false).is_none());
    }

    #[test]
    fn max_pool_pads_with_minus_infinity() {
        let x = FeatureMap {
            data: vec![-1., -2., -3., -4., -5., -6.],
            batch: 1,
            channels: 1,
            rows: 2,
            cols: 3,
        };
        let y = max_pool_3x3_s2(&x);
        assert_eq!((y.rows, y.cols), (1, 2));
        assert_eq!(y.data, vec![-1.0, -2.0]);
    }
}
