//! Figures (feature `render`): where joints and heatmap cells land, sizes, skeletons, and the
//! `render` command's checks. No golden image bytes: every test reads pixels.
#![cfg(feature = "render")]

mod common;

use std::path::{Path, PathBuf};

use common::run;
use ndarray::Array2;
use raptr::coords::Calibration;
use raptr::render::{bones, render_rgb, render_svg, Layout, Person, Scene, View, POSE_COLOURS};

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn mmvr_calibration() -> Calibration {
    Calibration::load(repo("weights/fixtures/calib.json")).unwrap()
}

fn hiber_calibration() -> Calibration {
    Calibration::load(repo("weights/fixtures/calib-hiber.json")).unwrap()
}

/// Seeded background noise of raw power around 1e7, `[rows, cols]`.
fn noise(rows: usize, cols: usize, seed: u64) -> Array2<f32> {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    Array2::from_shape_fn((rows, cols), |_| {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        1e7 * (1.0 + (state >> 40) as f32 / (1u64 << 24) as f32)
    })
}

fn pixel(rgb: &[u8], layout: &Layout, (x, y): (i32, i32)) -> (u8, u8, u8) {
    let i = 3 * (y as usize * layout.width as usize + x as usize);
    (rgb[i], rgb[i + 1], rgb[i + 2])
}

/// A person of `k` joints spread over the field of view (no two joints share a pixel).
fn spread_person(k: usize, calib: &Calibration) -> Person {
    let joints = (0..k)
        .map(|i| {
            let f = (i as f64 + 0.5) / k as f64;
            calib.to_radar([0.15 + 0.7 * f, 0.8 - 0.6 * f, 0.1 + 0.8 * f])
        })
        .collect();
    Person { joints, score: 0.9 }
}

fn scene<'a>(
    hor: &'a Array2<f32>,
    ver: &'a Array2<f32>,
    calib: &'a Calibration,
    people: &'a [Person],
) -> Scene<'a> {
    Scene {
        hor: hor.view(),
        ver: ver.view(),
        calibration: calib,
        predicted: people,
        labels: None,
        title: "test".into(),
    }
}

/// Every joint's pixel, in both views, has its pose's colour; a map corner far from every
/// joint has not.
fn check_joints_land(calib: &Calibration, k: usize, shape: [usize; 2]) {
    let (hor, ver) = (noise(shape[0], shape[1], 1), noise(shape[0], shape[1], 2));
    let people = [spread_person(k, calib)];
    let (rgb, layout) = render_rgb(&scene(&hor, &ver, calib, &people)).unwrap();
    for view in [View::Horizontal, View::Vertical] {
        for (j, joint) in people[0].joints.iter().enumerate() {
            let at = layout.map_pixel(view, *joint);
            assert_eq!(
                pixel(&rgb, &layout, at),
                POSE_COLOURS[0],
                "{view:?} joint {j} at {joint:?} -> pixel {at:?}"
            );
        }
        // Near a corner of the map, far from the joints and their bones.
        let corner = calib.to_radar([0.01, 0.01, 0.99]);
        let at = layout.map_pixel(view, corner);
        assert_ne!(
            pixel(&rgb, &layout, at),
            POSE_COLOURS[0],
            "{view:?} corner {at:?}"
        );
    }
}

#[test]
fn joints_land_on_their_pixels_mmvr() {
    check_joints_land(&mmvr_calibration(), 17, [256, 128]);
}

#[test]
fn joints_land_on_their_pixels_hiber() {
    check_joints_land(&hiber_calibration(), 14, [160, 200]);
}

/// One bright cell of the map is drawn where `map_pixel` puts the cell's metric centre, and
/// spans the cell's pixels: the heatmap and the joints share one mapping.
#[test]
fn a_bright_cell_is_drawn_where_its_metric_centre_lands() {
    let calib = mmvr_calibration();
    let (d, w) = (256, 128);
    let (row, col) = (180, 40);
    let mut hor = Array2::from_elem((d, w), 1e7f32);
    hor[[row, col]] = 1e12;
    let ver = Array2::from_elem((d, w), 1e7f32);
    let (rgb, layout) = render_rgb(&scene(&hor, &ver, &calib, &[])).unwrap();
    let u = |i: usize, n: usize| (i as f64 + 0.5) / n as f64;
    let centre = calib.to_radar([u(col, w), 0.5, u(row, d)]);
    let at = layout.map_pixel(View::Horizontal, centre);
    let bright = pixel(&rgb, &layout, at);
    let background = pixel(
        &rgb,
        &layout,
        layout.map_pixel(View::Horizontal, calib.to_radar([0.5, 0.5, 0.5])),
    );
    assert_ne!(
        bright, background,
        "the cell's centre pixel {at:?} is background"
    );
    // Pixels of the bright colour near the cell: their box is the cell's, centred on `at`.
    let (mut lo, mut hi) = ((i32::MAX, i32::MAX), (i32::MIN, i32::MIN));
    for y in at.1 - 20..=at.1 + 20 {
        for x in at.0 - 20..=at.0 + 20 {
            if pixel(&rgb, &layout, (x, y)) == bright {
                lo = (lo.0.min(x), lo.1.min(y));
                hi = (hi.0.max(x), hi.1.max(y));
            }
        }
    }
    let cell = |dx: f64, dz: f64| {
        calib.to_radar([u(col, w) + dx / w as f64, 0.5, u(row, d) + dz / d as f64])
    };
    let (a, b) = (
        layout.map_pixel(View::Horizontal, cell(-0.5, -0.5)),
        layout.map_pixel(View::Horizontal, cell(0.5, 0.5)),
    );
    let (cell_w, cell_h) = ((b.0 - a.0).abs(), (b.1 - a.1).abs());
    let (box_w, box_h) = (hi.0 - lo.0 + 1, hi.1 - lo.1 + 1);
    assert!(
        (box_w - cell_w).abs() <= 1 && (box_h - cell_h).abs() <= 1,
        "bright box {box_w}x{box_h} px, cell {cell_w}x{cell_h} px"
    );
    let mid = ((lo.0 + hi.0) as f64 / 2.0, (lo.1 + hi.1) as f64 / 2.0);
    assert!(
        (mid.0 - at.0 as f64).abs() <= 1.0 && (mid.1 - at.1 as f64).abs() <= 1.0,
        "bright box centred at {mid:?}, the cell's centre maps to {at:?}"
    );
}

#[test]
fn figure_size_follows_the_layout() {
    for (calib, shape, panels) in [
        (mmvr_calibration(), [256, 128], 4),
        (hiber_calibration(), [160, 200], 3),
    ] {
        let (hor, ver) = (noise(shape[0], shape[1], 3), noise(shape[0], shape[1], 4));
        let (rgb, layout) = render_rgb(&scene(&hor, &ver, &calib, &[])).unwrap();
        assert_eq!(layout.panels, panels, "a camera adds the image-plane panel");
        assert_eq!(layout.width, 420 * panels as u32);
        assert_eq!(rgb.len(), (layout.width * layout.height * 3) as usize);
    }
}

#[test]
fn skeletons_connect_every_joint_once() {
    for k in [17, 14] {
        let b = bones(k);
        assert_eq!(b.len(), k - 1, "a tree over {k} joints");
        let mut seen = vec![false; k];
        for &(i, j) in b {
            assert!(i < k && j < k && i != j);
            seen[i] = true;
            seen[j] = true;
        }
        assert!(seen.iter().all(|&s| s), "every joint of {k} is on a bone");
    }
    assert!(
        bones(5).is_empty(),
        "other joint sets are drawn as dots only"
    );
}

#[test]
fn svg_embeds_both_heatmaps() {
    let calib = mmvr_calibration();
    let (hor, ver) = (noise(256, 128, 5), noise(256, 128, 6));
    let people = [spread_person(17, &calib)];
    let (svg, layout) = render_svg(&scene(&hor, &ver, &calib, &people)).unwrap();
    assert!(svg.starts_with("<svg"), "{}", &svg[..60.min(svg.len())]);
    assert!(svg.contains(&format!("width=\"{}\"", layout.width)));
    assert_eq!(
        svg.matches("<image").count(),
        2,
        "the two maps, as embedded PNG images"
    );
    assert_eq!(svg.matches(";base64,").count(), 2);
    assert!(svg.contains("0.90"), "the pose's score is written");
}

// ---- the `render` command -------------------------------------------------------------------

fn scratch(test: &str) -> PathBuf {
    common::scratch("render", test)
}

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `(width, height)` from a PNG's IHDR chunk.
fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(
        &bytes[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is a PNG",
        path.display()
    );
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

/// Runs raptr-infer and asserts that it succeeded.
fn ok(args: &[&str]) {
    let o = run(args);
    assert!(o.status.success(), "{args:?}: {}", stderr(&o));
}

/// `synth -n count --seed seed` into `dir/s`.
fn synth(dir: &Path, count: &str, seed: &str) -> PathBuf {
    let data = dir.join("s");
    ok(&[
        "synth",
        "-n",
        count,
        "--seed",
        seed,
        "-o",
        data.to_str().unwrap(),
    ]);
    data
}

/// The poses of `input`, written to `poses`.
fn infer(input: &Path, poses: &Path) {
    ok(&[input.to_str().unwrap(), "-o", poses.to_str().unwrap(), "-q"]);
}

fn render(input: &Path, poses: &Path, figure: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "render",
        input.to_str().unwrap(),
        "--poses",
        poses.to_str().unwrap(),
        "-o",
        figure.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run(&args)
}

#[test]
fn render_draws_a_synthetic_sample_with_its_labels() {
    let dir = scratch("synthetic");
    let input = synth(&dir, "2", "3").join("00001.npz");
    let poses = dir.join("poses.json");
    infer(&input, &poses);
    let png = dir.join("figure.png");
    let o = render(&input, &poses, &png, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        png_size(&png),
        (1680, 572),
        "4 panels: the bundled calibration has a camera"
    );
    let svg = dir.join("figure.svg");
    let o = render(&input, &poses, &svg, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    // The title says predicted and labelled apart ("2 people" beside 3 labelled was ambiguous).
    let svg = std::fs::read_to_string(&svg).unwrap();
    assert!(
        svg.contains(" predicted, ") && svg.contains(" labelled (white)"),
        "the title"
    );
}

/// `render` refused to run without `--poses`: it draws the input and its labels alone.
#[test]
fn render_draws_an_input_alone() {
    let dir = scratch("alone");
    let input = synth(&dir, "1", "5").join("00000.npz");
    let svg = dir.join("alone.svg");
    let o = run(&[
        "render",
        input.to_str().unwrap(),
        "-o",
        svg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains("input alone, ") && text.contains(" labelled (white)"));
    // --weights and --calib choose how to read it; beside --poses they are refused.
    let poses = dir.join("poses.json");
    infer(&input, &poses);
    let o = render(
        &input,
        &poses,
        &svg,
        &["--calib", "weights/fixtures/calib.json"],
    );
    assert_eq!(o.status.code(), Some(2));
}

/// The vertical view put height along the horizontal axis (a standing person lay down): it is
/// a side view, depth across and height up.
#[test]
fn the_vertical_view_is_a_side_view() {
    let calib = mmvr_calibration();
    let (hor, ver) = (noise(256, 128, 1), noise(256, 128, 2));
    let people = [spread_person(17, &calib)];
    let (_, layout) = render_rgb(&scene(&hor, &ver, &calib, &people)).unwrap();
    let head = layout.map_pixel(View::Vertical, [1.0, 1.5, 4.0]);
    let feet = layout.map_pixel(View::Vertical, [1.0, -1.0, 4.0]);
    assert_eq!(head.0, feet.0, "one depth, one column");
    assert!(
        head.1 < feet.1,
        "the head above the feet: {head:?} {feet:?}"
    );
    let near = layout.map_pixel(View::Vertical, [1.0, 0.0, 2.0]);
    let far = layout.map_pixel(View::Vertical, [1.0, 0.0, 6.0]);
    assert!(
        near.0 < far.0 && near.1 == far.1,
        "depth across: {near:?} {far:?}"
    );
    // The horizontal view stays a view from above: x across, depth up.
    let left = layout.map_pixel(View::Horizontal, [-0.5, 0.0, 4.0]);
    let right = layout.map_pixel(View::Horizontal, [3.0, 0.0, 4.0]);
    let far = layout.map_pixel(View::Horizontal, [1.0, 0.0, 7.0]);
    let near = layout.map_pixel(View::Horizontal, [1.0, 0.0, 1.0]);
    assert!(left.0 < right.0 && far.1 < near.1);
}

/// Joints outside the camera image were drawn on its edge: they are left out, with their
/// bones.
#[test]
fn joints_outside_the_camera_image_are_not_drawn() {
    let calib = mmvr_calibration();
    let camera = calib.camera.clone().unwrap();
    // A point of the radar's field of view that the camera does not see.
    let outside = (0..50)
        .flat_map(|i| (0..50).map(move |j| [i as f64 / 49.0, 0.5, 0.05 + j as f64 / 55.0]))
        .map(|u| calib.to_radar(u))
        .find(|&p| {
            calib.to_image(p).is_some_and(|[u, v]| {
                !(0.0..=camera.width as f64).contains(&u)
                    || !(0.0..=camera.height as f64).contains(&v)
            })
        })
        .expect("the radar sees wider than the camera");
    let people = [Person {
        joints: vec![outside; 17],
        score: 0.9,
    }];
    let (hor, ver) = (noise(256, 128, 1), noise(256, 128, 2));
    let (rgb, layout) = render_rgb(&scene(&hor, &ver, &calib, &people)).unwrap();
    assert_eq!(layout.panels, 4);
    let panel = layout.width as i32 / 4;
    let drawn = (3 * panel..layout.width as i32)
        .flat_map(|x| (0..layout.height as i32).map(move |y| (x, y)))
        .filter(|&at| pixel(&rgb, &layout, at) == POSE_COLOURS[0])
        .count();
    assert_eq!(drawn, 0, "pixels of the pose's colour on the image plane");
    // The same joints are drawn in the maps.
    let at = layout.map_pixel(View::Horizontal, outside);
    assert_eq!(pixel(&rgb, &layout, at), POSE_COLOURS[0]);
}

#[test]
fn render_refuses_another_inputs_poses_and_a_sample_out_of_range() {
    let dir = scratch("refusals");
    let data = synth(&dir, "2", "4");
    let (a, b) = (data.join("00000.npz"), data.join("00001.npz"));
    let poses = dir.join("poses-a.json");
    infer(&a, &poses);
    let figure = dir.join("figure.png");
    let o = render(&b, &poses, &figure, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("holds the poses of other inputs"),
        "{}",
        stderr(&o)
    );
    assert!(
        stderr(&o).contains("00000.npz"),
        "names the inputs it has: {}",
        stderr(&o)
    );
    let o = render(&a, &poses, &figure, &["--sample", "1"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("--sample 1") && e.contains("has 1 samples"),
        "{e}"
    );
    let o = render(&a, &poses, &dir.join("figure.gif"), &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains(".png or .svg"), "{}", stderr(&o));
    assert!(!figure.exists(), "no figure is written on a refusal");
}

#[test]
fn eval_plots_writes_png_and_svg() {
    let dir = scratch("plots");
    let data = synth(&dir, "4", "6");
    let plots = dir.join("plots");
    // Threshold 0: every query is reported, so that some person is matched.
    ok(&[
        "eval",
        data.to_str().unwrap(),
        "--threshold",
        "0",
        "-q",
        "--plots",
        plots.to_str().unwrap(),
    ]);
    for stem in ["per_joint_mpjpe", "error_vs_depth", "error_cdf"] {
        assert_eq!(
            png_size(&plots.join(format!("{stem}.png"))),
            (800, 480),
            "{stem}"
        );
        let svg = std::fs::read_to_string(plots.join(format!("{stem}.svg"))).unwrap();
        assert!(svg.starts_with("<svg"), "{stem}.svg");
    }
}

/// `eval --plots` threw the run away when nothing matched (`render: no labelled person was
/// matched`, exit 2, no table, no report): the table and the report are written, the plots
/// without data left out and named.
#[test]
fn eval_plots_without_matches_keep_the_table_and_the_report() {
    let dir = scratch("plots-unmatched");
    let data = synth(&dir, "2", "6");
    let plots = dir.join("plots");
    let report = dir.join("report.json");
    // Threshold 1: no pose is reported, so no labelled person is matched.
    let o = run(&[
        "eval",
        data.to_str().unwrap(),
        "--threshold",
        "1",
        "-q",
        "-o",
        report.to_str().unwrap(),
        "--plots",
        plots.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("MPJPE"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert!(json["report"].is_object(), "{json}");
    for stem in ["per_joint_mpjpe", "error_vs_depth", "error_cdf"] {
        assert!(
            stderr(&o).contains(&format!("{stem} left out: no labelled person was matched")),
            "{}",
            stderr(&o)
        );
        assert!(!plots.join(format!("{stem}.png")).exists());
    }
}
