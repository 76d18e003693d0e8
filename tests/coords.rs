//! Coordinate conversions: round trips, hand-computed points and the MMVR camera.

use raptr::coords::{Axes, AxisRange, Calibration, Camera, Transform};

fn mmvr_camera() -> Camera {
    Camera {
        fx: 379.476,
        fy: 379.476,
        cx: 322.457,
        cy: 241.627,
        width: 640,
        height: 480,
        distortion: [-0.0566423, 0.0700418, 6.1314e-05, -0.0222783, -0.000190029],
    }
}

fn calibration() -> Calibration {
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/fixtures/calib.json");
    Calibration::load(std::path::Path::new(fixture)).unwrap()
}

fn close(a: &[f64], b: &[f64], tol: f64) {
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= tol, "{a:?} vs {b:?}");
    }
}

#[test]
fn normalized_to_metric_follows_the_axis_ranges() {
    let c = calibration();
    // MMVR: x in [-1, 4], y in [-2, 3], z in [8, 0] (row 0 is far).
    close(&c.to_radar([0.0, 0.0, 0.0]), &[-1.0, -2.0, 8.0], 1e-12);
    close(&c.to_radar([1.0, 1.0, 1.0]), &[4.0, 3.0, 0.0], 1e-12);
    close(&c.to_radar([0.5, 0.2, 0.25]), &[1.5, -1.0, 6.0], 1e-12);
}

#[test]
fn round_trips() {
    let c = calibration();
    // Points inside the camera's field of view (the distortion model holds there).
    for u in [[0.1, 0.2, 0.3], [0.4, 0.5, 0.2], [0.0, 1.0, 0.5]] {
        let radar = c.to_radar(u);
        close(&c.to_normalized(radar), &u, 1e-12);
        close(&c.world_to_radar(c.to_world(radar)).unwrap(), &radar, 1e-12);
        let cam = c.radar_to_camera.as_ref().unwrap().apply(radar);
        let pixel = c.camera.as_ref().unwrap().project(cam).unwrap();
        let ray = c.camera.as_ref().unwrap().unproject(pixel);
        close(&ray, &[cam[0] / cam[2], cam[1] / cam[2]], 1e-9);
    }
}

#[test]
fn world_transform_by_hand() {
    let c = calibration();
    // The radar frame is x right, y up, z forward (depth); the world's x right, y forward, z up
    // with the floor at 0: R maps (x, y, z) to (x, z, y), then t = (0, 0, 1.05).
    close(&c.to_world([1.0, 2.0, 3.0]), &[1.0, 3.0, 3.05], 1e-12);
}

#[test]
fn mmvr_camera_by_hand() {
    let cam = mmvr_camera();
    // On the optical axis: the principal point, whatever the distortion.
    close(
        &cam.project([0.0, 0.0, 2.0]).unwrap(),
        &[322.457, 241.627],
        1e-9,
    );
    // x' = 0.1, y' = 0: r² = 0.01, radial = 1 + k1·0.01 + k2·1e-4 + k3·1e-6,
    // x'' = 0.1·radial + p2·(r² + 2x'²), y'' = p1·r²; u = fx·x'' + cx, v = fy·y'' + cy.
    close(
        &cam.project([0.3, 0.0, 3.0]).unwrap(),
        &[360.129748986051, 241.62723267191464],
        1e-9,
    );
    close(
        &cam.project([0.4, -0.2, 2.0]).unwrap(),
        &[397.0505827440517, 204.12001998327736],
        1e-9,
    );
    assert_eq!(cam.project([0.1, 0.1, -1.0]), None, "behind the camera");
}

#[test]
fn bad_calibrations_are_errors() {
    let good = serde_json::to_value(calibration()).unwrap();
    let mut empty_axis = good.clone();
    empty_axis["axes"]["x"] = serde_json::json!([1.0, 1.0]);
    let err = Calibration::from_json(&empty_axis.to_string())
        .unwrap_err()
        .to_string();
    assert!(err.contains("axis x"), "{err}");
    let mut singular = good.clone();
    singular["radar_to_world"]["R"] = serde_json::json!([[0, 0, 0], [0, 1, 0], [0, 0, 1]]);
    let err = Calibration::from_json(&singular.to_string())
        .unwrap_err()
        .to_string();
    assert!(err.contains("singular"), "{err}");
    // `diag(2, ...)` doubled world x silently: a matrix that is no rotation is refused, and
    // one rounded to a few decimals is not.
    let mut scaling = good.clone();
    scaling["radar_to_world"]["R"] = serde_json::json!([[2, 0, 0], [0, 0, 1], [0, -1, 0]]);
    let err = Calibration::from_json(&scaling.to_string())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("`radar_to_world.R` is not a rotation"),
        "{err}"
    );
    let mut sheared = good.clone();
    sheared["radar_to_camera"]["R"] = serde_json::json!([[1, 0.01, 0], [0, -1, 0], [0, 0, -1]]);
    let err = Calibration::from_json(&sheared.to_string())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("`radar_to_camera.R` is not a rotation"),
        "{err}"
    );
    let c = 0.6f64.cos();
    let s = 0.6f64.sin();
    let mut rounded = good.clone();
    rounded["radar_to_world"]["R"] = serde_json::json!([
        [(c * 1e5).round() / 1e5, -(s * 1e5).round() / 1e5, 0],
        [(s * 1e5).round() / 1e5, (c * 1e5).round() / 1e5, 0],
        [0, 0, -1]
    ]);
    Calibration::from_json(&rounded.to_string()).unwrap();
    let mut no_camera = good.clone();
    no_camera.as_object_mut().unwrap().remove("camera");
    let err = Calibration::from_json(&no_camera.to_string())
        .unwrap_err()
        .to_string();
    assert!(err.contains("go together"), "{err}");
    let err = Calibration::from_json("{\"axes\": 3}")
        .unwrap_err()
        .to_string();
    assert!(err.contains("invalid JSON"), "{err}");
}

#[test]
fn calibration_without_camera_has_no_pixels() {
    let c = Calibration {
        axes: Axes {
            x: AxisRange(0.0, 1.0),
            y: AxisRange(0.0, 1.0),
            z: AxisRange(0.0, 1.0),
        },
        radar_to_world: Transform {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
        },
        radar_to_camera: None,
        camera: None,
    };
    assert_eq!(c.to_image([0.5, 0.5, 0.5]), None);
}

#[test]
fn dataset_axes_are_written_once_and_the_bundled_calibration_uses_mmvrs() {
    assert_eq!(calibration().axes, Axes::MMVR);
    let (mmvr, shape) = Axes::preset("mmvr").unwrap();
    assert_eq!((mmvr, shape), (Axes::MMVR, [256, 128]));
    // HIBER: 160 x 200 cells of 5 cm, the radar at row 160 (the last row's outer edge).
    let (hiber, [rows, columns]) = Axes::preset("hiber").unwrap();
    let cell = |r: AxisRange, n: usize| (r.1 - r.0).abs() / n as f64;
    assert_eq!((rows, columns), (160, 200));
    for (range, n) in [(hiber.z, rows), (hiber.x, columns), (hiber.y, columns)] {
        assert!((cell(range, n) - 0.05).abs() < 1e-12);
    }
    assert_eq!(hiber.z.1, 0.0, "depth 0 at row 160");
    assert!(Axes::preset("nope").is_none());
    let hiber_file = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/weights/fixtures/calib-hiber.json"
    );
    let bundled = Calibration::load(std::path::Path::new(hiber_file)).unwrap();
    assert_eq!(bundled.axes, Axes::HIBER, "the bundled HIBER calibration");
}

#[test]
fn unknown_calibration_keys_are_errors_that_name_them() {
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/fixtures/calib.json");
    let good: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture).unwrap()).unwrap();
    for (edit, key) in [
        (&["extra"][..], "extra"),
        (&["camera", "focal"][..], "focal"),
        (&["radar_to_world", "T"][..], "T"),
        (&["axes", "w"][..], "w"),
    ] {
        let mut json = good.clone();
        let mut at = &mut json;
        for k in &edit[..edit.len() - 1] {
            at = &mut at[*k];
        }
        at[edit[edit.len() - 1]] = 1.into();
        let err = Calibration::from_json(&json.to_string())
            .unwrap_err()
            .to_string();
        assert!(err.contains(&format!("unknown field `{key}`")), "{err}");
    }
}
