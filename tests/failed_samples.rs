//! A failed sample fails alone: the library's per-sample errors (`SampleError`), their limits,
//! and the batch's other samples, which keep exactly the results they have without it.

use std::path::Path;

use ndarray::{s, Array4};
use raptr::config::{Preprocess, ViewPreprocess};
use raptr::{Error, Estimator, InferOptions, SampleErrorKind, SampleOutcome};

fn estimator() -> Estimator {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    Estimator::load(
        root.join("weights/fixtures/tiny/model.safetensors"),
        root.join("weights/fixtures/calib.json"),
    )
    .unwrap()
}

/// The tiny model's estimator with a logarithm in both views' preprocessing.
fn estimator_with_log() -> Estimator {
    let log = Preprocess {
        log: true,
        nan_fill: 0.0,
        mean: 0.5,
        std: 0.3,
    };
    estimator().with_preprocess(ViewPreprocess {
        hor: log.clone(),
        ver: log,
    })
}

/// `b` samples of positive, varied raw power for the tiny model (`[B, 4, 32, 48]`, `[B, 4, 32, 40]`).
fn maps(b: usize) -> (Array4<f32>, Array4<f32>) {
    let value = |(i, t, d, l): (usize, usize, usize, usize)| {
        1.0 + ((i * 7 + t * 5 + d * 3 + l) % 13) as f32 / 10.0
    };
    (
        Array4::from_shape_fn((b, 4, 32, 48), value),
        Array4::from_shape_fn((b, 4, 32, 40), value),
    )
}

fn every_query() -> InferOptions {
    InferOptions {
        threshold: 0.0,
        ..Default::default()
    }
}

fn error_kind(o: &SampleOutcome) -> Option<SampleErrorKind> {
    o.as_ref().err().map(|e| e.kind)
}

#[test]
fn a_non_finite_view_fails_its_sample_and_no_other() {
    let est = estimator();
    let (clean_hor, ver) = maps(3);
    let clean = est.infer(&clean_hor, &ver, &every_query()).unwrap();
    assert!(clean.iter().all(|o| o.as_ref().is_ok_and(|p| p.len() == 4)));

    let mut hor = clean_hor.clone();
    hor.slice_mut(s![1, .., .., ..]).fill(f32::NAN);
    let outcomes = est.infer(&hor, &ver, &every_query()).unwrap();
    let e = outcomes[1].as_ref().unwrap_err();
    assert_eq!(e.kind, SampleErrorKind::NonFiniteInput);
    assert!(
        e.message.contains("horizontal") && e.message.contains("100.0%"),
        "{e}"
    );
    // Bit-identical to the clean batch: the failed sample changes nothing in the others.
    assert_eq!(outcomes[0], clean[0]);
    assert_eq!(outcomes[2], clean[2]);

    // A view whose values overflow the model (near f32 max) fails its sample at the output.
    // (Varied: a constant frame is a dropped one, a bad frame before the model runs.)
    let mut huge = clean_hor.clone();
    for (n, v) in huge.slice_mut(s![2, .., .., ..]).iter_mut().enumerate() {
        *v = 3.0e38 - 1.0e36 * (n % 7) as f32;
    }
    let outcomes = est.infer(&huge, &ver, &every_query()).unwrap();
    assert_eq!(
        error_kind(&outcomes[2]),
        Some(SampleErrorKind::NonFiniteOutput)
    );
    assert_eq!(outcomes[0], clean[0]);
    assert_eq!(outcomes[1], clean[1]);
}

#[test]
fn zeros_negatives_and_infinities_count_after_the_log() {
    let est = estimator_with_log();
    let (hor, clean_ver) = maps(2);
    let per_sample = 4 * 32 * 40;
    // Sample 0: 40% of each frame of the vertical view is 0, -1 or +inf (every one non-finite
    // after the log): 40% of the view, and of every frame (the limit holds per frame too).
    let mut ver = clean_ver.clone();
    let bad = [0.0, -1.0, f32::INFINITY];
    let per_frame = per_sample / 4;
    for (n, v) in ver.slice_mut(s![0, .., .., ..]).iter_mut().enumerate() {
        if n % per_frame < per_frame * 2 / 5 {
            *v = bad[n % 3];
        }
    }
    let lenient = est.infer(&hor, &ver, &every_query()).unwrap();
    assert!(lenient[0].is_ok(), "40% is within the default 50%");
    let strict = InferOptions {
        max_non_finite: 0.3,
        ..every_query()
    };
    let outcomes = est.infer(&hor, &ver, &strict).unwrap();
    let e = outcomes[0].as_ref().unwrap_err();
    assert_eq!(e.kind, SampleErrorKind::NonFiniteInput);
    assert!(
        e.message.contains("vertical") && e.message.contains("40.0%"),
        "{e}"
    );
    assert!(e.message.contains("30%"), "names the limit: {e}");
    assert!(outcomes[1].is_ok());
    assert_eq!(
        outcomes[1],
        est.infer(&hor, &clean_ver, &strict).unwrap()[1]
    );
}

#[test]
fn exactly_the_limit_passes_and_one_more_value_fails() {
    let est = estimator_with_log();
    let (mut hor, ver) = maps(1);
    // Half of every frame (the limit holds for the view and for each frame).
    let per_frame = hor.len() / 4;
    for (n, v) in hor.iter_mut().enumerate() {
        if n % per_frame < per_frame / 2 {
            *v = 0.0;
        }
    }
    let outcomes = est.infer(&hor, &ver, &every_query()).unwrap();
    assert!(outcomes[0].is_ok(), "exactly 50% is allowed");
    hor.iter_mut().nth(per_frame / 2).map(|v| *v = 0.0).unwrap();
    let outcomes = est.infer(&hor, &ver, &every_query()).unwrap();
    assert_eq!(
        error_kind(&outcomes[0]),
        Some(SampleErrorKind::NonFiniteInput)
    );
}

#[test]
fn options_out_of_range_fail_the_call() {
    let est = estimator();
    let (hor, ver) = maps(1);
    for opts in [
        InferOptions {
            threshold: -0.1,
            ..Default::default()
        },
        InferOptions {
            threshold: f32::NAN,
            ..Default::default()
        },
        InferOptions {
            max_non_finite: 1.5,
            ..Default::default()
        },
    ] {
        let e = est.infer(&hor, &ver, &opts).unwrap_err();
        assert!(matches!(e, Error::Options(_)), "{e}");
        assert!(e.to_string().contains("within [0, 1]"), "{e}");
    }
}

#[test]
fn sample_errors_serialise_as_kind_and_message() {
    let est = estimator();
    let (mut hor, ver) = maps(1);
    hor.fill(f32::NAN);
    let e = est
        .infer(&hor, &ver, &every_query())
        .unwrap()
        .remove(0)
        .unwrap_err();
    let json = serde_json::to_value(&e).unwrap();
    assert_eq!(json["kind"], "non_finite_input");
    assert_eq!(json["message"], e.message);
    let back: raptr::SampleError = serde_json::from_value(json).unwrap();
    assert_eq!(back, e);
}

#[test]
fn the_options_builder_checks_ranges() {
    let opts = raptr::InferOptions::builder()
        .threshold(0.7)
        .max_people(2)
        .initial_poses(true)
        .max_non_finite(0.25)
        .build()
        .unwrap();
    assert_eq!(
        (
            opts.threshold,
            opts.max_people,
            opts.initial_poses,
            opts.max_non_finite
        ),
        (0.7, Some(2), true, 0.25)
    );
    for (builder, what) in [
        (
            raptr::InferOptions::builder().threshold(-0.1),
            "threshold -0.1",
        ),
        (
            raptr::InferOptions::builder().threshold(f32::NAN),
            "threshold NaN",
        ),
        (
            raptr::InferOptions::builder().max_non_finite(1.5),
            "max_non_finite 1.5",
        ),
    ] {
        match builder.build() {
            Err(raptr::Error::Options(m)) => assert!(m.contains(what), "{m}"),
            other => panic!("{what}: {other:?}"),
        }
    }
}

/// One dropped frame of the horizontal view (all NaN, or all zero as many capture tools send
/// it) made a confident phantom person (score 0.733 on the bundled sample): 25% of the view is
/// within the 50% a view may have, but the frame is unusable, and the sample fails naming it.
#[test]
fn a_dropped_frame_fails_its_sample_naming_the_view_and_the_frame() {
    let est = estimator_with_log();
    let (clean_hor, ver) = maps(2);
    let clean = est.infer(&clean_hor, &ver, &every_query()).unwrap();
    for dropped in [f32::NAN, 0.0] {
        let mut hor = clean_hor.clone();
        hor.slice_mut(s![1, 3, .., ..]).fill(dropped);
        let outcomes = est.infer(&hor, &ver, &every_query()).unwrap();
        let e = outcomes[1].as_ref().unwrap_err();
        assert_eq!(e.kind, SampleErrorKind::BadFrame, "{dropped}: {e}");
        assert!(
            e.message
                .contains("frame 3 of the horizontal view has 100.0% values"),
            "{e}"
        );
        assert_eq!(outcomes[0], clean[0], "the other sample keeps its poses");
    }
    // Without a log, an all-zero frame is finite but constant: dropped all the same.
    let est = estimator();
    let mut ver0 = ver.clone();
    ver0.slice_mut(s![0, 1, .., ..]).fill(0.0);
    let e = est
        .infer(&clean_hor, &ver0, &every_query())
        .unwrap()
        .remove(0)
        .unwrap_err();
    assert_eq!(e.kind, SampleErrorKind::BadFrame);
    assert!(
        e.message
            .contains("frame 1 of the vertical view is constant"),
        "{e}"
    );
    let json = serde_json::to_value(&e).unwrap();
    assert_eq!(json["kind"], "bad_frame");
}
