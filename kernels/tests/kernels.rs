//! The fast kernels against their naive twins and hand-computed cases.

use candle_core::{DType, Device, Tensor};
use raptr_kernels::naive::{self, SamplingShape};
use raptr_kernels::{apply_view_mask, DeformSampling, KernelPath, ViewLayout};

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

/// Every kernel path this CPU runs (the portable one included), each tested on its own.
fn paths() -> Vec<KernelPath> {
    KernelPath::available()
}

/// The SIMD path every CPU of the architecture has is among the tested ones (NEON on aarch64;
/// AVX2 and AVX-512 depend on the x86-64 CPU), and paths are chosen, named and refused.
#[test]
fn paths_are_detected_named_and_refused() {
    use raptr_kernels::{Isa, PathError};
    let names: Vec<String> = paths().iter().map(|p| p.to_string()).collect();
    assert_eq!(names.last().map(String::as_str), Some("portable"));
    assert_eq!(paths()[0], KernelPath::best());
    if cfg!(target_arch = "aarch64") {
        assert_eq!(KernelPath::best().isa(), Isa::Neon);
    }
    for isa in Isa::ALL {
        match KernelPath::from_name(isa.name()) {
            Ok(path) => assert!(isa.runs_here() && path.isa() == isa),
            Err(e) => {
                assert!(!isa.runs_here());
                assert_eq!(e, PathError::Unsupported(isa));
                assert!(e.to_string().contains("it runs:"), "{e}");
            }
        }
    }
    let unknown = KernelPath::from_name("sse9").unwrap_err();
    assert!(unknown.to_string().contains("unknown kernel path `sse9`"));
}

fn sampler(c: &Case, path: KernelPath) -> DeformSampling {
    DeformSampling::new(c.views.clone(), c.shape.loc_dim, path).unwrap()
}

fn run_fast(c: &Case, kernel: KernelPath) -> Vec<f32> {
    let s = c.shape;
    let levels = c.views[0].levels.len();
    let op = sampler(c, kernel);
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
    let slow = naive::deform_sampling(&c.views, c.shape, &c.value, &c.loc, &c.weights);
    assert!(slow.iter().any(|&x| x != 0.0), "the case samples nothing");
    for kernel in paths() {
        let diff = max_diff(&run_fast(c, kernel), &slow);
        assert!(diff <= TOL, "{kernel:?}: max difference {diff} > {TOL}");
    }
    check_projected(c);
}

/// `forward_projected` on a random projection (offsets of a few pixels, logits of a few
/// units) against the naive projection then the naive sampling; with one reference point per
/// query shared by the batch, and with one per point and query batch entry. And
/// `forward_projected_masked`, each query's features followed by random view-mask logits,
/// against the naive projection, the naive view mask, then the naive sampling.
fn check_projected(c: &Case) {
    let s = c.shape;
    let (levels, v, dev) = (c.views[0].levels.len(), c.views.len(), Device::Cpu);
    let features = s.heads * levels * s.points * (s.loc_dim + v);
    let mut rng = Rng(s.points as u64 * 31 + v as u64);
    let mut projected = rng.uniform(s.query_batch * s.queries * features, -3.0, 3.0);
    projected[0] = f32::NAN; // a NaN offset samples nothing at that point
    let mask = rng.uniform(s.query_batch * s.queries * s.points * v, -1.0, 1.0);
    let with_mask: Vec<f32> = projected
        .chunks(features)
        .zip(mask.chunks(s.points * v))
        .flat_map(|(f, m)| f.iter().chain(m).copied())
        .collect();
    for (ref_batch, refs) in [(1, 1), (s.query_batch, s.points)] {
        let reference = rng.uniform(ref_batch * s.queries * refs * s.loc_dim, -0.2, 1.2);
        let (loc, weights) = naive::project_points(&c.views, s, &projected, &reference, refs);
        let masked_weights = naive::view_mask(&weights, &mask, s.heads, levels, s.points, v);
        for (masked, input, weights) in [
            (false, &projected, weights),
            (true, &with_mask, masked_weights),
        ] {
            let want = naive::deform_sampling(&c.views, s, &c.value, &loc, &weights);
            assert!(want.iter().all(|x| x.is_finite()));
            let width = input.len() / (s.query_batch * s.queries);
            for kernel in paths() {
                let op = sampler(c, kernel);
                let value_shape = (s.batch, op.tokens(), s.heads, s.head_dim);
                let value = Tensor::from_slice(&c.value, value_shape, &dev).unwrap();
                let input =
                    Tensor::from_slice(input, (s.query_batch, s.queries, width), &dev).unwrap();
                let reference_shape = (ref_batch, s.queries, refs, s.loc_dim);
                let reference = Tensor::from_slice(&reference, reference_shape, &dev).unwrap();
                let got = if masked {
                    op.forward_projected_masked(&value, &input, &reference)
                } else {
                    op.forward_projected(&value, &input, &reference)
                };
                let got = got.unwrap().flatten_all().unwrap().to_vec1().unwrap();
                let diff = max_diff(&got, &want);
                assert!(
                    diff <= TOL,
                    "{kernel:?} refs {refs} masked {masked}: max difference {diff} > {TOL}"
                );
            }
        }
    }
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
    let op = DeformSampling::new(vec![view], 2, KernelPath::best()).unwrap();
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
    let op = DeformSampling::new(c.views.clone(), 3, KernelPath::best()).unwrap();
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
    let op = DeformSampling::new(vec![hor(), ver()], 3, KernelPath::best()).unwrap();
    let dev = Device::Cpu;
    let value = Tensor::zeros((1, op.tokens() + 1, 2, 3), DType::F32, &dev).unwrap();
    let loc = Tensor::zeros((1, 1, 2, 3, 1, 3), DType::F32, &dev).unwrap();
    let w = Tensor::zeros((1, 1, 2, 3, 1, 2), DType::F32, &dev).unwrap();
    let err = op.forward(&value, &loc, &w).unwrap_err().to_string();
    assert!(err.contains("tokens"), "{err}");
    assert!(DeformSampling::new(vec![], 3, KernelPath::best()).is_err());
    assert!(
        DeformSampling::new(vec![hor()], 2, KernelPath::best()).is_err(),
        "row axis 2 needs 3-D locations"
    );
    // Projected: M*S*(C+V) = 2*3*5 = 30 features per point.
    let value = Tensor::zeros((1, op.tokens(), 2, 3), DType::F32, &dev).unwrap();
    let projected = |f: usize| Tensor::zeros((2, 4, f), DType::F32, &dev).unwrap();
    let reference = |dims: (usize, usize, usize, usize)| Tensor::zeros(dims, DType::F32, &dev);
    let good = reference((1, 4, 2, 3)).unwrap();
    assert!(op.forward_projected(&value, &projected(60), &good).is_ok());
    let err = op
        .forward_projected(&value, &projected(61), &good)
        .unwrap_err()
        .to_string();
    assert!(err.contains("61 projected features"), "{err}");
    for bad in [(3, 4, 2, 3), (1, 5, 2, 3), (1, 4, 3, 3), (1, 4, 2, 2)] {
        let err = op
            .forward_projected(&value, &projected(60), &reference(bad).unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("reference"), "{bad:?}: {err}");
    }
    // The slice entry: every output value written (over NaN), lengths held to their dims.
    let value = vec![1f32; op.tokens() * 2 * 3];
    let (projected, reference) = (vec![0f32; 2 * 4 * 60], vec![0.5f32; 4 * 2 * 3]);
    let value_dims = [1, op.tokens(), 2, 3];
    let run = |value: &[f32], out: &mut [f32]| {
        op.projected_into(
            (value, &value_dims),
            (&projected, &[2, 4, 60]),
            (&reference, &[1, 4, 2, 3]),
            false,
            out,
        )
    };
    let mut out = vec![f32::NAN; 2 * 4 * 6];
    run(&value, &mut out).unwrap();
    assert!(out.iter().all(|v| v.is_finite()), "{out:?}");
    let err = run(&value[1..], &mut out).unwrap_err().to_string();
    assert!(err.contains("value holds"), "{err}");
    let err = run(&value, &mut out[1..]).unwrap_err().to_string();
    assert!(err.contains("output holds"), "{err}");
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

/// Self-attention against its f64 twin: one token and one head, a decoder's 14 queries of 8
/// heads of 16 channels, odd head widths; scores of a few units (logits that a max-free
/// softmax would overflow are in the last case).
#[test]
fn attention_matches_naive() {
    use raptr_kernels::{attention, AttentionShape};
    let mut rng = Rng(17);
    for (batch, len, heads, head_dim, spread) in [
        (1, 1, 1, 1, 1.0),
        (2, 14, 8, 16, 2.0),
        (3, 10, 2, 5, 2.0),
        (1, 7, 3, 4, 60.0),
    ] {
        let shape = AttentionShape {
            batch,
            len,
            heads,
            head_dim,
        };
        let d = heads * head_dim;
        let qk = rng.uniform(batch * len * 2 * d, -spread, spread);
        let v = rng.uniform(batch * len * d, -1.0, 1.0);
        let want = naive::attention(&qk, &v, shape);
        for path in paths() {
            let got = attention(&qk, &v, shape, path).unwrap();
            assert!(max_diff(&got, &want) < 1e-5, "{shape:?} {path:?}");
        }
        assert!(attention(&qk[1..], &v, shape, paths()[0]).is_err());
    }
}

/// The fused feed-forward block and LayerNorm against the naive norm and products, on a
/// width that is not a multiple of any register (tails), token counts below one tile, within
/// one chunk and over several, and a NaN token that stays NaN without touching the others.
#[test]
fn feed_forward_matches_naive_norms_and_products() {
    use raptr_kernels::conv::{ConvGeometry, PackedConv};
    use raptr_kernels::{FeedForward, LayerNorm};
    let (d, hidden, eps) = (20, 70, 1e-5);
    let mut rng = Rng(21);
    let norm = |rng: &mut Rng| (rng.uniform(d, 0.5, 1.5), rng.uniform(d, -0.5, 0.5));
    let (w_in, b_in) = norm(&mut rng);
    let (w_out, b_out) = norm(&mut rng);
    let (up_w, up_b) = (
        rng.uniform(hidden * d, -0.3, 0.3),
        rng.uniform(hidden, -0.3, 0.3),
    );
    let (down_w, down_b) = (
        rng.uniform(d * hidden, -0.3, 0.3),
        rng.uniform(d, -0.3, 0.3),
    );
    let linear = |cin, cout| ConvGeometry {
        cin,
        cout,
        kernel: 1,
        stride: 1,
        padding: 0,
    };
    for tokens in [1, 5, 30, 150] {
        let mut input = rng.uniform(tokens * d, -2.0, 2.0);
        if tokens > 1 {
            input[d] = f32::NAN; // token 1
        }
        let x = naive::layer_norm(&input, &w_in, &b_in, eps);
        let hidden_act: Vec<f32> = naive::linear(&x, &up_w, &up_b)
            .into_iter()
            .map(|h| h.max(0.0))
            .collect();
        let sum: Vec<f32> = naive::linear(&hidden_act, &down_w, &down_b)
            .iter()
            .zip(&x)
            .map(|(a, b)| a + b)
            .collect();
        let want = naive::layer_norm(&sum, &w_out, &b_out, eps);
        for path in paths() {
            let make_norm = |w: &[f32], b: &[f32]| {
                LayerNorm::new(w.to_vec(), b.to_vec(), eps as f32, path).unwrap()
            };
            let norm_in = make_norm(&w_in, &b_in);
            let normed = norm_in.forward(&input).unwrap();
            let block = FeedForward::new(
                norm_in,
                PackedConv::new(linear(d, hidden), &up_w, &up_b, path).unwrap(),
                PackedConv::new(linear(hidden, d), &down_w, &down_b, path).unwrap(),
                make_norm(&w_out, &b_out),
            )
            .unwrap();
            let got = block.forward(&input).unwrap();
            for (i, (got, want)) in [(&normed, &x), (&got, &want)].into_iter().enumerate() {
                for (t, (g, w)) in got.chunks(d).zip(want.chunks(d)).enumerate() {
                    if t == 1 && tokens > 1 {
                        assert!(g.iter().all(|v| v.is_nan()), "{path:?} NaN token");
                    } else {
                        let diff = max_diff(g, w);
                        assert!(diff <= 1e-5, "{path:?} {tokens} tokens, step {i}: {diff}");
                    }
                }
            }
            assert!(block.forward(&input[1..]).is_err(), "a partial token");
        }
    }
}

mod conv {
    use super::{max_diff, paths, Rng};
    use raptr_kernels::conv::{
        max_pool_3x3_s2, ConvGeometry, ConvMethod, FeatureMap, MapBuffers, PackedConv,
    };
    use raptr_kernels::{naive, KernelPath};

    /// `[B, H, W, C]` -> `[B, C, H, W]`.
    fn nchw(nhwc: &[f32], [_, h, w, c]: [usize; 4]) -> Vec<f32> {
        let mut out = vec![0.0; nhwc.len()];
        for (i, &v) in nhwc.iter().enumerate() {
            let (bi, y, x, ci) = (i / (h * w * c), i / (w * c) % h, i / c % w, i % c);
            out[((bi * c + ci) * h + y) * w + x] = v;
        }
        out
    }

    #[test]
    fn packed_conv_matches_direct_convolution() {
        let mut rng = Rng(11);
        // The backbone's shapes: the 7x7 stem, 3x3 stride 1 and 2, 1x1 stride 2 and 1, odd
        // sizes; channel counts below, at and above one block of every path (16 or 32
        // channels), rows longer than two tiles of every path (4, 6 or 12 pixels).
        let long = 2 * 12 + 3;
        for (cin, cout, kernel, stride, padding, rows, cols) in [
            (4, 6, 7, 2, 3, 17, 12),
            (5, 7, 3, 1, 1, 9, 8),
            (5, 6, 3, 2, 1, 9, 7),
            (5, 8, 1, 2, 0, 7, 6),
            (6, 3, 1, 1, 0, 4, 5),
            (3, 16, 3, 1, 1, 3, long),
            (3, 32, 3, 1, 1, 3, long),
            (7, 21, 3, 2, 1, 5, long),
            (7, 37, 3, 2, 1, 5, long),
            (9, 64, 1, 1, 0, 2, 1),
            // Weight panels (16 KiB of packed rows each; a kernel row's taps are one row of
            // k * cin channels): several kernel rows per panel with a short last one, and one
            // kernel row's channels split over panels, on every path.
            (8, 20, 7, 1, 3, 9, long),
            (40, 20, 3, 1, 1, 5, long),
            (300, 33, 3, 2, 1, 5, 9),
            // Winograd's 2x2 blocks in many groups (300 blocks) on every path.
            (6, 10, 3, 1, 1, 20, 30),
            // Output channels over one block of every path and not a whole number of blocks.
            (9, 40, 3, 1, 1, 6, 7),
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
            let input = rng.uniform(2 * cin * rows * cols, -1.0, 1.0);
            let direct = |weight: &[f32]| {
                let (shape, kernel_shape) = ((cin, rows, cols), (cout, kernel));
                naive::conv2d(
                    &input,
                    2,
                    shape,
                    weight,
                    &bias,
                    kernel_shape,
                    stride,
                    padding,
                )
            };
            let want = direct(&weight);
            let (out_rows, out_cols) = g.output(rows, cols).unwrap();
            let out_shape = [2, out_rows, out_cols, cout];
            let residual = rng.uniform(want.len(), -1.0, 1.0);
            // relu(conv + residual), a residual of one sample (NCHW) added to both.
            let fused = |want: &[f32], residual: &[f32]| -> Vec<f32> {
                let r = |i: usize| residual[i % residual.len()];
                want.iter()
                    .enumerate()
                    .map(|(i, a)| (a + r(i)).max(0.0))
                    .collect()
            };
            let expect = fused(&want, &residual);
            // The model's path: BatchNorm's scale folded in as the weights are packed, and a
            // residual of batch 1 that both samples add.
            let scale = rng.uniform(cout, 0.5, 1.5);
            let scaled: Vec<f32> = weight
                .iter()
                .enumerate()
                .map(|(i, w)| w * scale[i / (cin * kernel * kernel)])
                .collect();
            let want_scaled = direct(&scaled);
            let first = &residual[..residual.len() / 2];
            let expect_scaled = fused(&want_scaled, first);
            // A border wider than the padding (input and residual), and one output border,
            // change nothing.
            for pad in [padding, padding + 2] {
                let x = FeatureMap::from_nchw(&input, [2, cin, rows, cols], pad).unwrap();
                let res_pad = pad - padding + 1;
                let res = FeatureMap::from_nchw(&residual, [2, cout, out_rows, out_cols], res_pad);
                let res1 = FeatureMap::from_nchw(first, [1, cout, out_rows, out_cols], 1);
                for (kernel, method) in paths_and_methods(g) {
                    let conv =
                        PackedConv::with_method(g, &weight, None, &bias, kernel, method).unwrap();
                    let plain = conv.forward(&x, None, false, 0).unwrap();
                    let got = nchw(&plain.to_nhwc(), out_shape);
                    assert!(max_diff(&got, &want) < 1e-5, "{g:?} {kernel:?} {method:?}");
                    let fused = conv
                        .forward(&x, res.as_ref().ok().map(FeatureMap::view), true, 1)
                        .unwrap();
                    let got = nchw(&fused.to_nhwc(), out_shape);
                    let diff = max_diff(&got, &expect);
                    assert!(diff < 1e-5, "{g:?} {kernel:?} {method:?} fused");
                    let conv =
                        PackedConv::with_method(g, &weight, Some(&scale), &bias, kernel, method)
                            .unwrap();
                    let fused = conv
                        .forward(&x, res1.as_ref().ok().map(FeatureMap::view), true, 0)
                        .unwrap();
                    let got = nchw(&fused.to_nhwc(), out_shape);
                    let diff = max_diff(&got, &expect_scaled);
                    // The scale makes outputs up to ~24 (300 x 9-term f32 sums): within 1e-6
                    // of the largest output (at least 1).
                    let top = expect_scaled.iter().fold(1f32, |m, v| m.max(v.abs()));
                    assert!(
                        diff < 1e-6 * top,
                        "{g:?} {kernel:?} {method:?} scaled, batch-1 residual: {diff} of {top}"
                    );
                }
            }
        }
    }

    /// Every kernel path with every method that computes `g` (Winograd's where it fits).
    fn paths_and_methods(g: ConvGeometry) -> Vec<(KernelPath, ConvMethod)> {
        let mut methods = vec![ConvMethod::Direct];
        if ConvMethod::winograd_fits(g) {
            methods.push(ConvMethod::Winograd);
        }
        paths()
            .into_iter()
            .flat_map(|p| methods.iter().map(move |&m| (p, m)))
            .collect()
    }

    /// A NaN input reaches exactly the outputs whose 3x3 window holds it, by either method
    /// (Winograd's mixes a 4x4 block of inputs into four outputs, but no output takes a
    /// transformed point its window lacks), at every position of a 2x2 block.
    #[test]
    fn a_nan_input_reaches_the_outputs_of_its_window() {
        let g = ConvGeometry {
            cin: 3,
            cout: 5,
            kernel: 3,
            stride: 1,
            padding: 1,
        };
        let mut rng = Rng(3);
        let weight = rng.uniform(5 * 3 * 9, -0.5, 0.5);
        let (rows, cols) = (6, 7);
        for (ny, nx) in [(2, 2), (2, 3), (3, 2), (3, 3), (0, 6), (5, 0)] {
            let mut input = vec![1.0; 3 * rows * cols];
            input[rows * cols + ny * cols + nx] = f32::NAN;
            let x = FeatureMap::from_nchw(&input, [1, 3, rows, cols], 1).unwrap();
            for (path, method) in paths_and_methods(g) {
                let conv =
                    PackedConv::with_method(g, &weight, None, &[0.0; 5], path, method).unwrap();
                let out = conv.forward(&x, None, true, 0).unwrap().to_nhwc();
                for (i, v) in out.chunks(5).enumerate() {
                    let (oy, ox) = (i / cols, i % cols);
                    let inside = oy.abs_diff(ny) <= 1 && ox.abs_diff(nx) <= 1;
                    let nan = v.iter().all(|v| v.is_nan());
                    let finite = v.iter().all(|v| v.is_finite());
                    assert!(
                        if inside { nan } else { finite },
                        "{path:?} {method:?} {oy},{ox}"
                    );
                }
            }
        }
    }

    /// `y = weight * x + bias` on one channel.
    /// A map written into recycled memory (here full of NaN, larger and smaller than needed)
    /// is the map written into fresh zeros: interior overwritten, border zero (a
    /// convolution's output, an input copy, a max-pool).
    #[test]
    fn recycled_memory_gives_the_same_map() {
        let mut rng = Rng(5);
        let g = ConvGeometry {
            cin: 40,
            cout: 20,
            kernel: 3,
            stride: 1,
            padding: 1,
        };
        let weight = rng.uniform(20 * 40 * 9, -0.5, 0.5);
        let input = rng.uniform(2 * 40 * 6 * 7, -1.0, 1.0);
        let x = FeatureMap::from_nchw(&input, [2, 40, 6, 7], 1).unwrap();
        for (path, method) in paths_and_methods(g) {
            let conv =
                PackedConv::with_method(g, &weight, None, &[0.25; 20], path, method).unwrap();
            let fresh = conv.forward(&x, None, true, 1).unwrap();
            for floats in [50_000, 2_000, 10] {
                let nan = vec![f32::NAN; floats];
                let garbage = FeatureMap::from_nhwc(nan, [1, 1, 1, floats]).unwrap();
                let mut buffers = MapBuffers::default();
                buffers.recycle(garbage);
                let reused = conv.forward_with(&x, None, true, 1, &mut buffers).unwrap();
                assert_eq!(
                    reused, fresh,
                    "{path:?} {method:?}, {floats} recycled floats"
                );
                // The input copy and the max-pool, into the same kind of memory.
                let garbage = |buffers: &mut MapBuffers| {
                    let nan = FeatureMap::from_nhwc(vec![f32::NAN; floats], [1, 1, 1, floats]);
                    buffers.recycle(nan.unwrap());
                };
                garbage(&mut buffers);
                let copied = FeatureMap::from_nchw_with(&input, [2, 40, 6, 7], 1, &mut buffers);
                assert_eq!(
                    copied.as_ref(),
                    Ok(&x),
                    "{path:?}, {floats} recycled floats"
                );
                let pooled = max_pool_3x3_s2(&x, 1, path, &mut MapBuffers::default());
                garbage(&mut buffers);
                let reused = max_pool_3x3_s2(&x, 1, path, &mut buffers);
                assert_eq!(
                    reused, pooled,
                    "{path:?} max-pool, {floats} recycled floats"
                );
            }
        }
    }

    /// Maps without channels are empty maps, not panics (an input copy, a max-pool).
    #[test]
    fn maps_without_channels_are_empty() {
        let x = FeatureMap::from_nchw(&[], [1, 0, 3, 4], 1).unwrap();
        assert!(x.to_nhwc().is_empty());
        for path in paths() {
            let y = max_pool_3x3_s2(&x, 1, path, &mut MapBuffers::default());
            assert_eq!((y.rows(), y.cols(), y.channels()), (2, 2, 0));
        }
    }

    /// Kept buffers serve later maps, the smallest that holds a map first; once used, a
    /// buffer is gone until it is kept again.
    #[test]
    fn kept_buffers_serve_the_smallest_fit_first() {
        let map = |floats: usize| FeatureMap::from_nhwc(vec![1.0; floats], [1, 1, 1, floats]);
        let mut buffers = MapBuffers::default();
        for n in [900, 100, 5000] {
            buffers.recycle(map(n).unwrap());
        }
        // What a map of `floats` finds in `buffers`: the length of the memory it reuses, or
        // none when it would allocate.
        let reused = |buffers: &mut MapBuffers, floats: usize| {
            let data =
                FeatureMap::from_nchw_with(&vec![0.5; floats], [1, 1, 1, floats], 0, buffers);
            let y = data.unwrap().into_nhwc();
            (y.capacity() != floats).then_some(y.capacity())
        };
        assert_eq!(reused(&mut buffers, 50), Some(100));
        assert_eq!(reused(&mut buffers, 50), Some(900));
        assert_eq!(reused(&mut buffers, 1000), Some(5000));
        assert_eq!(reused(&mut buffers, 50), None);
    }

    fn affine(weight: f32, bias: f32) -> (ConvGeometry, PackedConv) {
        let g = ConvGeometry {
            cin: 1,
            cout: 1,
            kernel: 1,
            stride: 1,
            padding: 0,
        };
        (
            g,
            PackedConv::new(g, &[weight], &[bias], KernelPath::best()).unwrap(),
        )
    }

    #[test]
    fn output_border_is_zero() {
        let (g, conv) = affine(2.0, 1.0);
        let x = FeatureMap::from_nchw(&[1.0, 2.0], [1, 1, 1, 2], 0).unwrap();
        let y = conv.forward(&x, None, false, 1).unwrap();
        assert_eq!(y.to_nhwc(), vec![3.0, 5.0]);
        // Read back through a 3x3 convolution that sums its window: the border adds nothing.
        let sum = ConvGeometry {
            kernel: 3,
            padding: 1,
            ..g
        };
        let ones = PackedConv::new(sum, &[1.0; 9], &[0.0], KernelPath::best()).unwrap();
        assert_eq!(
            ones.forward(&y, None, false, 0).unwrap().to_nhwc(),
            vec![8.0, 8.0]
        );
    }

    #[test]
    fn a_residual_of_one_sample_is_added_to_every_sample() {
        let (_, conv) = affine(2.0, 0.0);
        let x = FeatureMap::from_nhwc(vec![1.0, 2.0, 3.0, 4.0], [2, 1, 2, 1]).unwrap();
        let one = FeatureMap::from_nhwc(vec![10.0, 20.0], [1, 1, 2, 1]).unwrap();
        let y = conv.forward(&x, Some(one.view()), false, 0).unwrap();
        assert_eq!(y.to_nhwc(), vec![12.0, 24.0, 16.0, 28.0]);
        let three = FeatureMap::from_nhwc(vec![0.0; 6], [3, 1, 2, 1]).unwrap();
        assert!(conv.forward(&x, Some(three.view()), false, 0).is_err());
    }

    /// A NaN input must reach the output as NaN (as in PyTorch), with or without ReLU: the
    /// estimator's finiteness check relies on it. Neither -inf nor 0 may stand in for it.
    #[test]
    fn nan_stays_nan_through_relu_and_residual() {
        let (_, conv) = affine(1.0, 0.0);
        let x = FeatureMap::from_nchw(&[f32::NAN, -1.0], [1, 1, 1, 2], 0).unwrap();
        for relu in [false, true] {
            let y = conv.forward(&x, Some(x.view()), relu, 0).unwrap().to_nhwc();
            assert!(y[0].is_nan(), "relu {relu}: {y:?}");
            assert_eq!(y[1], if relu { 0.0 } else { -2.0 });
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
        assert!(PackedConv::new(g, &[0.0; 5], &[0.0; 3], KernelPath::best()).is_err());
        let conv = PackedConv::new(g, &[0.0; 54], &[0.0; 3], KernelPath::best()).unwrap();
        let three_channels = FeatureMap::zeros(1, 4, 4, 3, 1);
        assert!(conv.forward(&three_channels, None, false, 0).is_err());
        let no_border = FeatureMap::zeros(1, 4, 4, 2, 0);
        assert!(conv.forward(&no_border, None, false, 0).is_err());
        let bad_residual = FeatureMap::zeros(1, 4, 3, 3, 0);
        let x = FeatureMap::zeros(1, 4, 4, 2, 1);
        assert!(conv
            .forward(&x, Some(bad_residual.view()), false, 0)
            .is_err());
        assert!(FeatureMap::from_nchw(&[0.0; 7], [1, 2, 2, 2], 0).is_err());
    }

    #[test]
    fn max_pool_pads_with_minus_infinity() {
        let x = FeatureMap::from_nchw(&[-1., -2., -3., -4., -5., -6.], [1, 1, 2, 3], 0).unwrap();
        for path in paths() {
            let y = max_pool_3x3_s2(&x, 1, path, &mut MapBuffers::default());
            assert_eq!((y.rows(), y.cols()), (1, 2));
            assert_eq!(y.to_nhwc(), vec![-1.0, -2.0], "{path}");
        }
    }

    #[test]
    fn max_pool_keeps_nan_as_pytorch() {
        let x = FeatureMap::from_nchw(&[1., f32::NAN, 3., 4., 5., 6.], [1, 1, 2, 3], 0).unwrap();
        for path in paths() {
            let y = max_pool_3x3_s2(&x, 0, path, &mut MapBuffers::default()).to_nhwc();
            assert!(y[0].is_nan(), "{path}: {y:?}");
            assert!(y[1].is_nan(), "{path}: {y:?}");
        }
    }
}

/// Degenerate shapes: 0 heads divided by zero in the view mask, head width 0 chunked by 0 in
/// the sampling; both now give empty results, and empty maps and convolutions are refused.
#[test]
fn degenerate_shapes_are_results_or_errors_never_panics() {
    use raptr_kernels::conv::{ConvGeometry, PackedConv};
    let dev = Device::Cpu;
    let zeros = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &dev).unwrap();
    let out = apply_view_mask(&zeros(&[1, 2, 0, 3, 4, 2]), &zeros(&[1, 2, 4, 2])).unwrap();
    assert_eq!(out.dims(), &[1, 2, 0, 3, 4, 2]);
    for path in paths() {
        let op = DeformSampling::new(vec![hor(), ver()], 3, path).unwrap();
        let n = op.tokens();
        for (heads, head_dim) in [(0, 4), (2, 0)] {
            let value = zeros(&[1, n, heads, head_dim]);
            let loc = zeros(&[1, 5, heads, 3, 2, 3]);
            let weights = zeros(&[1, 5, heads, 3, 2, 2]);
            let out = op.forward(&value, &loc, &weights).unwrap();
            assert_eq!(out.dims(), &[1, 5, 0], "{path}: M={heads} Dh={head_dim}");
        }
        let empty_level = ViewLayout {
            levels: vec![(0, 3)],
            col_axis: 0,
            row_axis: 1,
        };
        assert!(DeformSampling::new(vec![empty_level], 2, path).is_err());
        let huge_level = ViewLayout {
            levels: vec![(1, (1 << 24) + 1)],
            col_axis: 0,
            row_axis: 1,
        };
        let err = DeformSampling::new(vec![huge_level], 2, path).unwrap_err();
        assert!(err.to_string().contains("along a side"), "{err}");
        // Sides that fit, but 2^31 tokens over the levels: more than a token index holds.
        let many_tokens = ViewLayout {
            levels: vec![(1 << 23, 1 << 7), (1 << 23, 1 << 7)],
            col_axis: 0,
            row_axis: 1,
        };
        let err = DeformSampling::new(vec![many_tokens], 2, path).unwrap_err();
        assert!(err.to_string().contains("value tokens"), "{err}");
        let g = |cin, cout| ConvGeometry {
            cin,
            cout,
            kernel: 1,
            stride: 1,
            padding: 0,
        };
        assert!(PackedConv::new(g(0, 4), &[], &[0.0; 4], path).is_err());
        assert!(PackedConv::new(g(4, 0), &[], &[], path).is_err());
    }
}
