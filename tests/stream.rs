//! Streaming: frames pushed one at a time give exactly the poses of the same frames stacked by
//! the readers' rule; ids, gaps, bad frames and threads.

use std::path::Path;
use std::sync::Arc;

use ndarray::{s, Array2, Array4};
use raptr::data::stacked_positions;
use raptr::{Estimator, InferOptions, PoseStream, SampleErrorKind};

fn estimator() -> Arc<Estimator> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    Arc::new(
        Estimator::load(
            &root.join("weights/fixtures/tiny/model.safetensors"),
            &root.join("weights/fixtures/calib.json"),
        )
        .unwrap(),
    )
}

/// Frame `i` of a recording: positive, varied raw maps `[32, 48]` and `[32, 40]`.
fn frame(i: usize) -> (Array2<f32>, Array2<f32>) {
    let value = |(d, l): (usize, usize)| 1.0 + ((i * 11 + d * 3 + l * 7) % 17) as f32 / 8.0;
    (
        Array2::from_shape_fn((32, 48), value),
        Array2::from_shape_fn((32, 40), value),
    )
}

fn every_query() -> InferOptions {
    InferOptions {
        threshold: 0.0,
        ..Default::default()
    }
}

/// The poses of frame `i` of frames `first..` as a file would give them: stacked by the
/// readers' rule, one sample.
fn from_file(est: &Estimator, first: usize, i: usize) -> raptr::SampleOutcome {
    let (mut hor, mut ver) = (Array4::zeros((1, 4, 32, 48)), Array4::zeros((1, 4, 32, 40)));
    for (k, p) in stacked_positions(i - first, 4).into_iter().enumerate() {
        let (h, v) = frame(first + p);
        hor.slice_mut(s![0, k, .., ..]).assign(&h);
        ver.slice_mut(s![0, k, .., ..]).assign(&v);
    }
    est.infer(&hor, &ver, &every_query()).unwrap().remove(0)
}

#[test]
fn a_stream_gives_what_the_stacked_file_gives() {
    let est = estimator();
    let mut stream = PoseStream::new(est.clone(), every_query()).unwrap();
    for i in 0..7 {
        let (h, v) = frame(i);
        let got = stream.push(i as u64, h.view(), v.view()).unwrap();
        assert_eq!(got.frame_id, i as u64);
        assert!(got.outcome.is_ok());
        assert_eq!(got.outcome, from_file(&est, 0, i), "frame {i}");
    }
}

#[test]
fn ids_gaps_and_bad_frames_leave_the_stream_usable() {
    let est = estimator();
    let mut stream = PoseStream::new(est.clone(), every_query()).unwrap();
    for i in 0..3 {
        let (h, v) = frame(i);
        stream.push(i as u64, h.view(), v.view()).unwrap();
    }
    // A repeated id, an older one and a wrong shape are errors that change nothing.
    let (h, v) = frame(3);
    let err = stream.push(2, h.view(), v.view()).unwrap_err().to_string();
    assert!(err.contains("frame ids must increase"), "{err}");
    assert!(stream.push(1, h.view(), v.view()).is_err());
    let wide = Array2::<f32>::ones((32, 50));
    let err = stream
        .push(3, wide.view(), v.view())
        .unwrap_err()
        .to_string();
    assert!(err.contains("horizontal view is (32, 50)"), "{err}");
    let got = stream.push(3, h.view(), v.view()).unwrap();
    assert_eq!(got.outcome, from_file(&est, 0, 3));
    // A gap starts a new window: frame 10 stacked as the first of a recording.
    let (h, v) = frame(10);
    let got = stream.push(10, h.view(), v.view()).unwrap();
    assert_eq!(got.outcome, from_file(&est, 10, 10));
    let (h, v) = frame(11);
    assert_eq!(
        stream.push(11, h.view(), v.view()).unwrap().outcome,
        from_file(&est, 10, 11)
    );
    // reset() does the same.
    stream.reset();
    let (h, v) = frame(12);
    assert_eq!(
        stream.push(12, h.view(), v.view()).unwrap().outcome,
        from_file(&est, 12, 12)
    );
}

#[test]
fn a_non_finite_window_fails_alone() {
    let mut stream = PoseStream::new(estimator(), every_query()).unwrap();
    let (mut h, v) = frame(0);
    h.fill(f32::NAN);
    // The first frame fills the whole window: 100% NaN.
    let got = stream.push(0, h.view(), v.view()).unwrap();
    let kind = got.outcome.as_ref().err().map(|e| e.kind);
    assert_eq!(kind, Some(SampleErrorKind::NonFiniteInput));
    // Stacked [1, 1, 0, 1], a quarter of the window is NaN: within the default 50%.
    let (h, v) = frame(1);
    assert!(stream.push(1, h.view(), v.view()).unwrap().outcome.is_ok());
}

#[test]
fn many_streams_share_one_estimator_across_threads() {
    let est = estimator();
    let expected: Vec<_> = (0..6).map(|i| from_file(&est, 0, i)).collect();
    std::thread::scope(|scope| {
        for _ in 0..4 {
            let (est, expected) = (est.clone(), &expected);
            scope.spawn(move || {
                let mut stream = PoseStream::new(est, every_query()).unwrap();
                for (i, want) in expected.iter().enumerate() {
                    let (h, v) = frame(i);
                    assert_eq!(
                        &stream.push(i as u64, h.view(), v.view()).unwrap().outcome,
                        want
                    );
                }
            });
        }
    });
}
