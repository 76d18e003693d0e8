//! The evaluation's plots: per-joint MPJPE bars, error against depth, and the cumulative
//! distribution of the error, each as PNG and SVG.

use plotters::coord::Shift;
use plotters::prelude::*;

use super::glyphs::Glyphs;
use super::{draw_error, draw_on, encode_png, register_font, FAMILY};
use crate::error::Result;
use crate::eval::{MatchedPerson, Metrics};

/// Size of every plot, pixels.
const SIZE: (u32, u32) = (800, 480);

/// The plots, by file stem.
#[derive(Clone, Copy, Debug)]
enum Plot {
    PerJoint,
    ErrorVsDepth,
    ErrorCdf,
}

impl Plot {
    const ALL: [Plot; 3] = [Plot::PerJoint, Plot::ErrorVsDepth, Plot::ErrorCdf];

    fn stem(self) -> &'static str {
        match self {
            Plot::PerJoint => "per_joint_mpjpe",
            Plot::ErrorVsDepth => "error_vs_depth",
            Plot::ErrorCdf => "error_cdf",
        }
    }
}

/// The evaluation's figures, and the plots left out for want of data.
#[derive(Debug, Default)]
pub struct EvalPlots {
    /// `(file name, bytes)` of every plot drawn, each as `.png` and `.svg`.
    pub files: Vec<(String, Vec<u8>)>,
    /// `(plot name, why)` of every plot left out.
    pub left_out: Vec<(&'static str, &'static str)>,
}

/// Every plot of `report`: `per_joint_mpjpe`, `error_vs_depth` and `error_cdf`, each `.png`
/// and `.svg`. A plot without data is left out and named in [`EvalPlots::left_out`]: all of
/// them when no labelled person was matched, the per-joint plot without joint labels (MMVR,
/// whose error is the box-centre distance).
pub fn eval_plots(report: &Metrics) -> Result<EvalPlots> {
    let mut plots = EvalPlots::default();
    for plot in Plot::ALL {
        let why = if report.matches.is_empty() {
            Some("no labelled person was matched")
        } else if matches!(plot, Plot::PerJoint) && report.mpjpe.count == 0 {
            Some("the labels have no joints")
        } else {
            None
        };
        if let Some(why) = why {
            plots.left_out.push((plot.stem(), why));
            continue;
        }
        register_font()?;
        let mut rgb = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
        let root = Glyphs(BitMapBackend::with_buffer(&mut rgb, SIZE)).into_drawing_area();
        draw_on(root, |root| draw(root, plot, report))?;
        plots.files.push((
            format!("{}.png", plot.stem()),
            encode_png(&rgb, SIZE.0, SIZE.1)?,
        ));
        let mut svg = String::new();
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        draw_on(root, |root| draw(root, plot, report))?;
        plots
            .files
            .push((format!("{}.svg", plot.stem()), svg.into_bytes()));
    }
    Ok(plots)
}

/// What the error of a matched person is: MPJPE, or the box-centre distance without joints.
fn error_name(report: &Metrics) -> &'static str {
    if report.mpjpe.count > 0 {
        "MPJPE (cm)"
    } else {
        "box-centre error (cm)"
    }
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    plot: Plot,
    report: &Metrics,
) -> Result<()> {
    root.fill(&WHITE).map_err(draw_error)?;
    let cm = |m: &MatchedPerson| 100.0 * m.error;
    let top = |values: &mut dyn Iterator<Item = f64>| values.fold(1.0f64, f64::max) * 1.1;
    match plot {
        Plot::PerJoint => {
            let values: Vec<f64> = report
                .per_joint
                .iter()
                .map(|m| 100.0 * m.value().unwrap_or(0.0))
                .collect();
            let n = values.len();
            // Horizontal bars, so that the joint names read across.
            let mut chart = ChartBuilder::on(root)
                .caption("MPJPE per joint", (FAMILY, 20))
                .margin(12)
                .x_label_area_size(44)
                .y_label_area_size(110)
                // plotters' integer ranges include their end: one row a joint.
                .build_cartesian_2d(
                    0.0..top(&mut values.iter().copied()),
                    (0..n.saturating_sub(1)).into_segmented(),
                )
                .map_err(draw_error)?;
            let names = &report.joint_names;
            chart
                .configure_mesh()
                .disable_y_mesh()
                .y_labels(n)
                .y_label_formatter(&|v| match v {
                    SegmentValue::CenterOf(i) => names.get(*i).cloned().unwrap_or_default(),
                    _ => String::new(),
                })
                .x_desc("MPJPE (cm)")
                .label_style((FAMILY, 12))
                .draw()
                .map_err(draw_error)?;
            chart
                .draw_series(
                    Histogram::horizontal(&chart)
                        .style(RGBColor(60, 110, 200).filled())
                        .margin(3)
                        .data(values.iter().enumerate().map(|(i, &v)| (i, v))),
                )
                .map_err(draw_error)?;
        }
        Plot::ErrorVsDepth => {
            let (lo, hi) = report
                .matches
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), m| {
                    (lo.min(m.depth), hi.max(m.depth))
                });
            let mut chart = ChartBuilder::on(root)
                .caption(
                    format!("{} against depth", error_name(report)),
                    (FAMILY, 20),
                )
                .margin(12)
                .x_label_area_size(44)
                .y_label_area_size(56)
                .build_cartesian_2d(
                    (lo - 0.25)..(hi + 0.25),
                    0.0..top(&mut report.matches.iter().map(cm)),
                )
                .map_err(draw_error)?;
            chart
                .configure_mesh()
                .x_desc("depth of the labelled person (m)")
                .y_desc(error_name(report))
                .label_style((FAMILY, 12))
                .draw()
                .map_err(draw_error)?;
            chart
                .draw_series(
                    report
                        .matches
                        .iter()
                        .map(|m| Circle::new((m.depth, cm(m)), 3, RGBColor(60, 110, 200).filled())),
                )
                .map_err(draw_error)?;
        }
        Plot::ErrorCdf => {
            let mut errors: Vec<f64> = report.matches.iter().map(cm).collect();
            errors.sort_by(f64::total_cmp);
            let n = errors.len() as f64;
            let mut chart = ChartBuilder::on(root)
                .caption(
                    format!("cumulative distribution of the {}", error_name(report)),
                    (FAMILY, 20),
                )
                .margin(12)
                .x_label_area_size(44)
                .y_label_area_size(56)
                .build_cartesian_2d(0.0..top(&mut errors.iter().copied()), 0.0..1.0)
                .map_err(draw_error)?;
            chart
                .configure_mesh()
                .x_desc(error_name(report))
                .y_desc("fraction of matched people")
                .label_style((FAMILY, 12))
                .draw()
                .map_err(draw_error)?;
            let steps = errors
                .iter()
                .enumerate()
                .flat_map(|(i, &e)| [(e, i as f64 / n), (e, (i + 1) as f64 / n)]);
            chart
                .draw_series(LineSeries::new(
                    std::iter::once((0.0, 0.0)).chain(steps),
                    RGBColor(60, 110, 200).stroke_width(2),
                ))
                .map_err(draw_error)?;
        }
    }
    Ok(())
}
