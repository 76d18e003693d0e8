//! Pictures of one sample (feature `render`): the horizontal and vertical heatmaps of its last
//! frame (log power, viridis, metric axes) with the predicted skeletons and their scores and the
//! labels projected onto each view, a 3D view, and the camera's image plane when the calibration
//! has a camera. Figures are drawn by plotters into memory (PNG or SVG), so that a caller can
//! write them atomically; [`plots`] draws the evaluation's plots.

mod glyphs;
pub mod plots;

use std::ops::Range;
use std::sync::Once;

use ndarray::ArrayView2;
use plotters::coord::Shift;
use plotters::prelude::*;

use self::glyphs::Glyphs;
use crate::coords::Calibration;
use crate::dataset::Labels;
use crate::error::{Error, Result};

/// The font every figure is written in (DejaVu Sans, `src/render/font/LICENSE`).
const FONT: &[u8] = include_bytes!("font/DejaVuSans.ttf");
/// The family name figures use for [`FONT`].
const FAMILY: &str = "sans-serif";

/// Colours of the predicted people, in report order (the first pose is the first colour).
pub const POSE_COLOURS: [(u8, u8, u8); 6] = [
    (255, 40, 40),
    (255, 150, 0),
    (230, 0, 230),
    (0, 200, 255),
    (120, 255, 60),
    (255, 110, 180),
];
/// Colour of the labels: skeletons, boxes and keypoints.
pub const LABEL_COLOUR: (u8, u8, u8) = (255, 255, 255);
// A prediction is never drawn in the labels' colour.
const _: () = {
    let mut i = 0;
    while i < POSE_COLOURS.len() {
        let c = POSE_COLOURS[i];
        assert!(!(c.0 == LABEL_COLOUR.0 && c.1 == LABEL_COLOUR.1 && c.2 == LABEL_COLOUR.2));
        i += 1;
    }
};

/// Radius, in pixels, of a drawn joint.
pub const JOINT_RADIUS: i32 = 4;

/// Width and height of one panel, pixels.
const PANEL: (u32, u32) = (420, 540);
/// Height of the figure's title bar, pixels.
const TITLE_HEIGHT: u32 = 32;

/// COCO-17 bones.
const COCO17_BONES: [(usize, usize); 16] = [
    (0, 1),
    (0, 2),
    (1, 3),
    (2, 4),
    (5, 6),
    (5, 7),
    (7, 9),
    (6, 8),
    (8, 10),
    (5, 11),
    (6, 12),
    (11, 12),
    (11, 13),
    (13, 15),
    (12, 14),
    (14, 16),
];
/// HIBER's 14 bones (nose, neck, right arm, left arm, right leg, left leg).
const HIBER14_BONES: [(usize, usize); 13] = [
    (0, 1),
    (1, 2),
    (2, 3),
    (3, 4),
    (1, 5),
    (5, 6),
    (6, 7),
    (1, 8),
    (8, 9),
    (9, 10),
    (1, 11),
    (11, 12),
    (12, 13),
];

/// The bones of a skeleton of `k` joints: COCO-17 or HIBER's 14; none for other joint sets.
pub fn bones(k: usize) -> &'static [(usize, usize)] {
    match k {
        17 => &COCO17_BONES,
        14 => &HIBER14_BONES,
        _ => &[],
    }
}

/// One predicted person: metric radar joints and the pose's score.
#[derive(Clone, Debug, PartialEq)]
pub struct Person {
    /// K joints in metric radar coordinates.
    pub joints: Vec<[f64; 3]>,
    /// `σ(score)` in [0, 1].
    pub score: f32,
}

/// What one figure shows.
#[derive(Clone, Debug)]
pub struct Scene<'a> {
    /// The horizontal heatmap `[D, W]` (raw power) of the frame to show.
    pub hor: ArrayView2<'a, f32>,
    /// The vertical heatmap `[D, H]` (raw power).
    pub ver: ArrayView2<'a, f32>,
    /// Axes of the maps, radar to world and the camera.
    pub calibration: &'a Calibration,
    /// The predicted people, drawn in [`POSE_COLOURS`].
    pub predicted: &'a [Person],
    /// The labels, drawn in [`LABEL_COLOUR`].
    pub labels: Option<&'a Labels>,
    /// The line above the panels.
    pub title: String,
}

/// One of the two heatmap views.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum View {
    /// Depth x lateral x, seen from above: x across, depth up (the far row at the top).
    Horizontal,
    /// Depth x lateral y, seen from the side: depth across (near at the left), height up.
    Vertical,
}

impl View {
    /// The radar axes along the panel's columns and rows: `(across, up)` (0 = x, 1 = y,
    /// 2 = depth).
    fn axes(self) -> (usize, usize) {
        match self {
            View::Horizontal => (0, 2),
            View::Vertical => (2, 1),
        }
    }
}

/// Where a figure put its heatmaps: enough to find the pixel of a metric point.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// Figure width, pixels.
    pub width: u32,
    /// Figure height, pixels.
    pub height: u32,
    /// Number of panels (3, or 4 with a camera).
    pub panels: usize,
    maps: [MapArea; 2],
}

/// The plotting area of one map: its pixel ranges and the metric ranges they span.
#[derive(Clone, Debug, PartialEq)]
struct MapArea {
    columns: Range<i32>,
    rows: Range<i32>,
    /// Metric range along the columns (left to right) and the rows (bottom to top).
    across: (f64, f64),
    up: (f64, f64),
}

impl Layout {
    /// The pixel `(column, row)` where metric radar point `radar` lands in `view`'s map.
    pub fn map_pixel(&self, view: View, radar: [f64; 3]) -> (i32, i32) {
        let m = &self.maps[view as usize];
        let (across, up) = view.axes();
        let along = |v: f64, (lo, hi): (f64, f64), px: &Range<i32>, flip: bool| {
            let f = (v - lo) / (hi - lo);
            let f = if flip { 1.0 - f } else { f };
            px.start + (f * (px.end - px.start) as f64).round() as i32
        };
        (
            along(radar[across], m.across, &m.columns, false),
            along(radar[up], m.up, &m.rows, true),
        )
    }
}

fn draw_error(e: impl std::fmt::Display) -> Error {
    Error::Render(e.to_string())
}

fn register_font() -> Result<()> {
    static ONCE: Once = Once::new();
    let mut result = Ok(());
    ONCE.call_once(|| {
        result = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT)
            .map_err(|_| Error::Render("the bundled font does not parse".into()));
    });
    result
}

/// The figure's size for `scene`: three panels, four with a camera.
fn figure_size(scene: &Scene) -> (u32, u32, usize) {
    let panels = if scene.calibration.camera.is_some() {
        4
    } else {
        3
    };
    (PANEL.0 * panels as u32, PANEL.1 + TITLE_HEIGHT, panels)
}

/// Draws `scene` into an RGB buffer (`width * height * 3` bytes, row-major).
pub fn render_rgb(scene: &Scene) -> Result<(Vec<u8>, Layout)> {
    register_font()?;
    let (w, h, _) = figure_size(scene);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    let root = Glyphs(BitMapBackend::with_buffer(&mut buf, (w, h))).into_drawing_area();
    let layout = draw_on(root, |root| draw(root, scene))?;
    Ok((buf, layout))
}

/// Draws `scene` as a PNG file's bytes.
pub fn render_png(scene: &Scene) -> Result<(Vec<u8>, Layout)> {
    let (rgb, layout) = render_rgb(scene)?;
    Ok((encode_png(&rgb, layout.width, layout.height)?, layout))
}

/// Draws `scene` as an SVG document (the heatmaps embedded as PNG images).
pub fn render_svg(scene: &Scene) -> Result<(String, Layout)> {
    register_font()?;
    let (w, h, _) = figure_size(scene);
    let mut svg = String::new();
    let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
    let layout = draw_on(root, |root| draw(root, scene))?;
    Ok((svg, layout))
}

/// Draws onto `root` with `paint`, then flushes it to its backend.
pub(crate) fn draw_on<DB: DrawingBackend, T>(
    root: DrawingArea<DB, Shift>,
    paint: impl FnOnce(&DrawingArea<DB, Shift>) -> Result<T>,
) -> Result<T> {
    let out = paint(&root)?;
    root.present().map_err(draw_error)?;
    Ok(out)
}

/// An RGB buffer as PNG bytes.
pub(crate) fn encode_png(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(draw_error)?;
    writer.write_image_data(rgb).map_err(draw_error)?;
    writer.finish().map_err(draw_error)?;
    Ok(out)
}

fn rgb((r, g, b): (u8, u8, u8)) -> RGBColor {
    RGBColor(r, g, b)
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, scene: &Scene) -> Result<Layout> {
    let (width, height, panels) = figure_size(scene);
    root.fill(&WHITE).map_err(draw_error)?;
    let (title, body) = root.split_vertically(TITLE_HEIGHT);
    title
        .draw_text(
            &scene.title,
            &(FAMILY, 18).into_font().color(&BLACK),
            (10, 8),
        )
        .map_err(draw_error)?;
    let areas = body.split_evenly((1, panels));
    let hor = draw_map(&areas[0], scene, View::Horizontal)?;
    let ver = draw_map(&areas[1], scene, View::Vertical)?;
    draw_3d(&areas[2], scene)?;
    if panels == 4 {
        draw_image_plane(&areas[3], scene)?;
    }
    Ok(Layout {
        width,
        height,
        panels,
        maps: [hor, ver],
    })
}

/// Sorted `(lo, hi)` of an axis range.
fn sorted(a: f64, b: f64) -> (f64, f64) {
    (a.min(b), a.max(b))
}

/// The natural log of every cell, and the finite minimum and maximum (NaN where not finite).
fn log_power(map: &ArrayView2<f32>) -> (ndarray::Array2<f64>, f64, f64) {
    let logs = map.mapv(|v| if v > 0.0 { (v as f64).ln() } else { f64::NAN });
    let (lo, hi) = logs
        .iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    (logs, lo, hi)
}

fn draw_map<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    scene: &Scene,
    view: View,
) -> Result<MapArea> {
    let axes = &scene.calibration.axes;
    let (map, lateral_axis, caption) = match view {
        View::Horizontal => (&scene.hor, 0, "horizontal view (from above)"),
        View::Vertical => (&scene.ver, 1, "vertical view (from the side)"),
    };
    let (across_axis, up_axis) = view.axes();
    let range = |axis: usize| {
        let r = [axes.x, axes.y, axes.z][axis];
        sorted(r.0, r.1)
    };
    let (across, up) = (range(across_axis), range(up_axis));
    let name = |axis: usize| ["x (m)", "y (m)", "depth (m)"][axis];
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FAMILY, 16))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(44)
        .build_cartesian_2d(across.0..across.1, up.0..up.1)
        .map_err(draw_error)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(name(across_axis))
        .y_desc(name(up_axis))
        .label_style((FAMILY, 12))
        .draw()
        .map_err(draw_error)?;
    let (columns, rows) = chart.plotting_area().get_pixel_range();
    let placed = MapArea {
        columns: columns.clone(),
        rows: rows.clone(),
        across,
        up,
    };
    // The heatmap, resampled (nearest cell) to the plotting area's pixels.
    let (w, h) = (columns.len() as u32, rows.len() as u32);
    let (logs, lo, hi) = log_power(map);
    let (d, l) = map.dim();
    let mut pixels = Vec::with_capacity((w * h * 3) as usize);
    for r in 0..h {
        let v = up.1 - (r as f64 + 0.5) / h as f64 * (up.1 - up.0);
        for c in 0..w {
            let a = across.0 + (c as f64 + 0.5) / w as f64 * (across.1 - across.0);
            let mut radar = [0.0; 3];
            radar[across_axis] = a;
            radar[up_axis] = v;
            let u = scene.calibration.to_normalized(radar);
            let cell = |u: f64, n: usize| ((u * n as f64).floor().max(0.0) as usize).min(n - 1);
            let value = logs[[cell(u[2], d), cell(u[lateral_axis], l)]];
            let colour = if value.is_finite() && hi > lo {
                ViridisRGB::get_color((value - lo) / (hi - lo))
            } else {
                BLACK
            };
            pixels.extend_from_slice(&[colour.0, colour.1, colour.2]);
        }
    }
    let image = BitMapElement::with_owned_buffer((across.0, up.1), (w, h), pixels)
        .ok_or_else(|| Error::Render("heatmap image of the wrong size".into()))?;
    chart
        .draw_series(std::iter::once(image))
        .map_err(draw_error)?;
    let project = |p: &[f64; 3]| (p[across_axis], p[up_axis]);
    if let Some(labels) = scene.labels {
        let white = rgb(LABEL_COLOUR);
        for b in &labels.boxes {
            let (c, s) = (b.centre, b.size);
            let corner = |sign: f64| {
                (
                    c[across_axis] + sign * s[across_axis] / 2.0,
                    c[up_axis] + sign * s[up_axis] / 2.0,
                )
            };
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [corner(-1.0), corner(1.0)],
                    white.stroke_width(2),
                )))
                .map_err(draw_error)?;
        }
        for joints in &labels.joints {
            let points: Vec<_> = joints.iter().map(|j| Some(project(j))).collect();
            draw_skeleton_2d(&mut chart, &points, white, false)?;
        }
    }
    for (i, person) in scene.predicted.iter().enumerate() {
        let colour = rgb(POSE_COLOURS[i % POSE_COLOURS.len()]);
        let points: Vec<_> = person.joints.iter().map(|j| Some(project(j))).collect();
        draw_skeleton_2d(&mut chart, &points, colour, true)?;
        let top = person
            .joints
            .iter()
            .map(project)
            .fold(
                (f64::NAN, f64::NEG_INFINITY),
                |a, b| if b.1 > a.1 { b } else { a },
            );
        // The score above the topmost joint, clear of the joints' own pixels.
        let score = EmptyElement::at(top)
            + Text::new(
                format!("{:.2}", person.score),
                (6, -20),
                (FAMILY, 14).into_font().color(&colour),
            );
        chart
            .draw_series(std::iter::once(score))
            .map_err(draw_error)?;
    }
    Ok(placed)
}

/// Bones as lines, then joints as dots (filled for predictions, rings for labels). A joint
/// that is `None` (outside the image, or not visible) is left out with its bones.
fn draw_skeleton_2d<DB: DrawingBackend, CT: CoordTranslate<From = (f64, f64)>>(
    chart: &mut ChartContext<DB, CT>,
    points: &[Option<(f64, f64)>],
    colour: RGBColor,
    filled: bool,
) -> Result<()> {
    for &(a, b) in bones(points.len()) {
        if let (Some(p), Some(q)) = (points[a], points[b]) {
            chart
                .draw_series(LineSeries::new([p, q], colour.stroke_width(2)))
                .map_err(draw_error)?;
        }
    }
    let style = if filled {
        colour.filled()
    } else {
        colour.stroke_width(2)
    };
    chart
        .draw_series(
            points
                .iter()
                .flatten()
                .map(|&p| Circle::new(p, JOINT_RADIUS, style)),
        )
        .map_err(draw_error)?;
    Ok(())
}

fn draw_3d<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, scene: &Scene) -> Result<()> {
    let axes = &scene.calibration.axes;
    let (x, y, z) = (
        sorted(axes.x.0, axes.x.1),
        sorted(axes.y.0, axes.y.1),
        sorted(axes.z.0, axes.z.1),
    );
    let mut chart = ChartBuilder::on(area)
        .caption("3D (radar frame, m)", (FAMILY, 16))
        .margin(12)
        .build_cartesian_3d(x.0..x.1, y.0..y.1, z.0..z.1)
        .map_err(draw_error)?;
    chart.with_projection(|mut p| {
        p.pitch = 0.35;
        p.yaw = 0.7;
        p.scale = 0.85;
        p.into_matrix()
    });
    // Four labels an axis, so that the corner where the axes meet stays clear, and each axis
    // named at its far end.
    chart
        .configure_axes()
        .label_style((FAMILY, 11))
        .x_labels(4)
        .y_labels(4)
        .z_labels(4)
        .draw()
        .map_err(draw_error)?;
    // Beside the middle of the edges that carry the tick labels (x along the far depth, depth
    // along the last x, y up the first x and far depth), clear of the labels.
    let name_style = (FAMILY, 13).into_font().color(&BLACK);
    let mid = |(lo, hi): (f64, f64)| (lo + hi) / 2.0;
    let names = [
        ("x (m)", (mid(x), y.0, z.1), (-44, 22)),
        ("depth (m)", (x.1, y.0, mid(z)), (22, 22)),
        ("y (m)", (x.0, mid(y), z.1), (-60, -6)),
    ];
    for (name, at, offset) in names {
        let label = EmptyElement::at(at) + Text::new(name, offset, name_style.clone());
        chart
            .draw_series(std::iter::once(label))
            .map_err(draw_error)?;
    }
    let mut skeleton = |joints: &[[f64; 3]], colour: RGBColor| -> Result<()> {
        for &(a, b) in bones(joints.len()) {
            let (p, q) = (joints[a], joints[b]);
            chart
                .draw_series(LineSeries::new(
                    [(p[0], p[1], p[2]), (q[0], q[1], q[2])],
                    colour.stroke_width(2),
                ))
                .map_err(draw_error)?;
        }
        chart
            .draw_series(
                joints
                    .iter()
                    .map(|j| Circle::new((j[0], j[1], j[2]), 3, colour.filled())),
            )
            .map_err(draw_error)?;
        Ok(())
    };
    if let Some(labels) = scene.labels {
        for joints in &labels.joints {
            skeleton(joints, RGBColor(90, 90, 90))?;
        }
    }
    for (i, person) in scene.predicted.iter().enumerate() {
        skeleton(&person.joints, rgb(POSE_COLOURS[i % POSE_COLOURS.len()]))?;
    }
    Ok(())
}

fn draw_image_plane<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    scene: &Scene,
) -> Result<()> {
    let calib = scene.calibration;
    let Some(camera) = &calib.camera else {
        return Ok(());
    };
    let (w, h) = (camera.width as f64, camera.height as f64);
    // The image keeps its aspect ratio: the panel's width sets its height.
    let (panel_w, panel_h) = area.dim_in_pixel();
    let image_h = ((panel_w as f64 - 56.0) * h / w + 84.0).min(panel_h as f64) as u32;
    let (area, _) = area.split_vertically(image_h);
    let mut chart = ChartBuilder::on(&area)
        .caption("camera image plane (px)", (FAMILY, 16))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(44)
        .build_cartesian_2d(0.0..w, 0.0..h)
        .map_err(draw_error)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .label_style((FAMILY, 12))
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{:.0}", h - v))
        .draw()
        .map_err(draw_error)?;
    chart
        .plotting_area()
        .fill(&RGBColor(30, 30, 30))
        .map_err(draw_error)?;
    // Image rows grow downwards; a point outside the image is not drawn (nor its bones).
    let onto =
        |[u, v]: [f64; 2]| ((0.0..=w).contains(&u) && (0.0..=h).contains(&v)).then_some((u, h - v));
    if let Some(labels) = scene.labels {
        let white = rgb(LABEL_COLOUR);
        for b in &labels.image_boxes {
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(b[0], h - b[1]), (b[2], h - b[3])],
                    white.stroke_width(2),
                )))
                .map_err(draw_error)?;
        }
        for kp in &labels.keypoints {
            let visible: Vec<_> = kp
                .iter()
                .map(|k| onto([k[0], k[1]]).filter(|_| k[2] > 0.0))
                .collect();
            draw_skeleton_2d(&mut chart, &visible, white, false)?;
        }
    }
    for (i, person) in scene.predicted.iter().enumerate() {
        let pixels: Vec<_> = person
            .joints
            .iter()
            .map(|&j| calib.to_image(j).and_then(onto))
            .collect();
        let colour = rgb(POSE_COLOURS[i % POSE_COLOURS.len()]);
        draw_skeleton_2d(&mut chart, &pixels, colour, true)?;
    }
    Ok(())
}
