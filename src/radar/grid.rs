//! The metric Cartesian grid a heatmap is resampled onto: depth rows by lateral columns.
//!
//! A grid is one view of a calibration's axes ([`crate::coords::Axes`]) at a map shape, so a
//! dataset's geometry is written once: the horizontal view is depth (`z`) by lateral `x`, the
//! vertical one depth by lateral `y`. A range `[a, b]` puts `a` at the outer edge of the first
//! row (or column) and `b` at the outer edge of the last; `z = [8, 0]` makes row 0 the far one.

use serde::{Deserialize, Serialize};

use crate::coords::{Axes, AxisRange};
use crate::error::{Error, Result};

/// Most rows or columns of a grid, and most cells.
const MAX_CELLS_PER_AXIS: usize = 4096;
const MAX_CELLS: usize = 1 << 20;

/// Which of the two heatmaps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum View {
    /// Depth by lateral x.
    Horizontal,
    /// Depth by lateral y.
    Vertical,
}

impl std::fmt::Display for View {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            View::Horizontal => "horizontal",
            View::Vertical => "vertical",
        })
    }
}

/// A depth x lateral grid in the radar's metric coordinates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// Depth range from row 0's outer edge to the last row's, m (the first value is row 0).
    pub depth: AxisRange,
    /// Lateral range from column 0's outer edge to the last column's, m.
    pub lateral: AxisRange,
    /// Depth rows.
    pub rows: usize,
    /// Lateral columns.
    pub columns: usize,
}

impl Grid {
    /// The grid of `view` on `axes` with `[rows, columns]` cells.
    pub fn of_view(axes: &Axes, view: View, [rows, columns]: [usize; 2]) -> Result<Self> {
        let lateral = match view {
            View::Horizontal => axes.x,
            View::Vertical => axes.y,
        };
        let grid = Self {
            depth: axes.z,
            lateral,
            rows,
            columns,
        };
        grid.validate()?;
        Ok(grid)
    }

    /// A dataset's grid of `view`: `mmvr` (256 x 128 cells, depth 8 m to 0, x in [-1, 4] m,
    /// y in [-2, 3] m) or `hiber` (160 x 200 cells of 5 cm, the radar at row 160).
    pub fn preset(name: &str, view: View) -> Result<Self> {
        let (axes, shape) = Axes::preset(name)
            .ok_or_else(|| Error::Input(format!("unknown grid {name:?}; known: mmvr, hiber")))?;
        Self::of_view(&axes, view, shape)
    }

    /// Checks that the ranges are finite with a positive depth and the sizes sane.
    pub fn validate(&self) -> Result<()> {
        let AxisRange(near_or_far, other) = self.depth;
        let ranges_ok = [self.depth, self.lateral]
            .iter()
            .all(|r| r.0.is_finite() && r.1.is_finite() && r.0 != r.1);
        if !ranges_ok || near_or_far.min(other) < 0.0 {
            return Err(Error::Input(format!(
                "grid: depth {:?} and lateral {:?} must be finite and non-empty, depth >= 0",
                self.depth, self.lateral
            )));
        }
        for (key, n) in [("rows", self.rows), ("columns", self.columns)] {
            if n == 0 || n > MAX_CELLS_PER_AXIS {
                return Err(Error::Input(format!(
                    "grid: `{key}` {n} must be within [1, {MAX_CELLS_PER_AXIS}]"
                )));
            }
        }
        if self.rows * self.columns > MAX_CELLS {
            return Err(Error::Input(format!(
                "grid: {} x {} cells is more than {MAX_CELLS}",
                self.rows, self.columns
            )));
        }
        Ok(())
    }

    /// The depth of row `i`'s centre, m.
    pub fn row_depth(&self, i: usize) -> f64 {
        centre(self.depth, i, self.rows)
    }

    /// The lateral position of column `j`'s centre, m.
    pub fn column_lateral(&self, j: usize) -> f64 {
        centre(self.lateral, j, self.columns)
    }

    /// Cell `(i, j)`'s extent: its depths `[low, high]` and lateral positions `[low, high]`, m.
    pub fn cell_bounds(&self, i: usize, j: usize) -> ([f64; 2], [f64; 2]) {
        (
            edges(self.depth, i, self.rows),
            edges(self.lateral, j, self.columns),
        )
    }

    /// The `(row, column)` cell holding a metric `(depth, lateral)` point, if inside.
    pub fn cell_of(&self, depth: f64, lateral: f64) -> Option<(usize, usize)> {
        let index = |r: AxisRange, n: usize, v: f64| {
            let u = (v - r.0) / (r.1 - r.0) * n as f64;
            (u >= 0.0 && u < n as f64).then_some(u as usize)
        };
        Some((
            index(self.depth, self.rows, depth)?,
            index(self.lateral, self.columns, lateral)?,
        ))
    }
}

/// The centre of cell `i` of `n` over `range`.
fn centre(range: AxisRange, i: usize, n: usize) -> f64 {
    range.0 + (range.1 - range.0) * (i as f64 + 0.5) / n as f64
}

/// The edges of cell `i` of `n` over `range`, in increasing order.
fn edges(range: AxisRange, i: usize, n: usize) -> [f64; 2] {
    let at = |k: usize| range.0 + (range.1 - range.0) * k as f64 / n as f64;
    let (a, b) = (at(i), at(i + 1));
    [a.min(b), a.max(b)]
}
