//! The signal chain: one radar frame to a heatmap of raw power on a metric grid.
//!
//! Per frame: static clutter removal (each virtual channel's mean over the chirp loops
//! subtracted), a range FFT over each chirp's samples zero-padded to `processing.range_bins`,
//! the TDM-MIMO azimuth array gathered from the chirp slots, optionally a Doppler FFT over the
//! loops with bins left out, then per range bin the array's lag sums (the sum over loops, or
//! kept Doppler bins divided by the loop count, of `x_p conj(x_q)` by lag `p - q`): the angle
//! spectrum of the power summed over loops is their Fourier series, `P(u) = Σ_l R_l e^{iπ l u}`,
//! exactly, at any angle, `u` being `sin θ` times the sweep's centre frequency over its start
//! (the antennas are spaced in the start frequency's half wavelengths; the phases the range
//! FFT keeps are those of the sweep's middle). FFTs are unnormalised; the output is raw power
//! in ADC counts² (docs/radar.md states its scale against MMVR's).
//!
//! **A cell's value is the most power anywhere inside it**: over every range bin whose range
//! crosses the cell, the largest `P(u)` over the arc of the cell at that range (cut into pieces
//! of at most [`MAX_PIECE`] in `sin θ`, or an eighth of the angle lobe for long arrays; on
//! each, the most of `P`'s second-order Taylor expansion about the piece's middle: for an
//! 8-antenna array within 1e-5 of the peak power of the exact maximum that
//! `weights/radar_ref.py`'s dense sampling finds). Sampling a cell at its centre instead lets
//! the brightest cell of a point target slide along its range arc to wherever a cell centre
//! happens to meet the narrow range lobe; the most power inside a cell puts it in the cell that
//! holds the target, up to half a range bin in range. The angle FFT (`processing.angle_bins`)
//! only makes the polar map ([`HeatmapChain::polar`]), for inspection.
//!
//! The pieces are evaluated [`LANES`] at a time: per block of grid rows, the pieces of each range
//! bin side by side (one bin's lag sums for all of them), on AVX's registers where the kernel
//! path has them; the lag sums run along the range bins in real and imaginary parts, compiled by
//! [`KernelPath::vectorize`]. No multiply-add is fused and every lane does the operations a
//! single piece (or sum) would, in the same order, so the maps are the same bit for bit on every
//! path.

use std::f32::consts::PI;
use std::sync::Arc;

use raptr_kernels::{KernelPath, Vectorized};
use rayon::prelude::*;
use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};

use super::capture::RawFrame;
use super::description::{ArrayElement, RadarDescription};
use super::grid::Grid;
use crate::error::{Error, Result};

/// The widest piece of a cell's arc, in `sin θ`, on which `P`'s second-order expansion stands
/// for it; narrower still for long arrays: an eighth of the angle lobe, `0.25 / lags`
/// ([`piece_width`]).
pub const MAX_PIECE: f64 = 0.01;

/// The most lag terms a chain may evaluate a frame (its pieces of arc by the array's lags):
/// some 30 times the IWR1843-like description's on HIBER's grid, low enough that no hostile
/// description makes a chain take gigabytes or minutes a frame.
const MAX_WORK: usize = 1 << 25;

/// Range bins a worker sums the lags of at a time.
const BIN_BLOCK: usize = 64;

/// Pieces of arc of one range bin evaluated side by side (a vector register of f32 on AVX).
const LANES: usize = 8;

/// Grid rows whose cells a worker takes at a time.
const BLOCK_ROWS: usize = 8;

/// Power over range bins by angle bins: bin `m` is at range `m * range_bin_m`, angle column `j`
/// at the spectral variable `2 j / angles - 1`, `sin θ` times `stretch` (positive towards
/// increasing `along` positions of the array).
#[derive(Clone, Debug, PartialEq)]
pub struct PolarMap {
    /// Range bins (the range FFT's length).
    pub ranges: usize,
    /// Angle bins (the angle FFT's length).
    pub angles: usize,
    /// Range-bin spacing, m.
    pub range_bin_m: f64,
    /// The angle spectrum's variable over `sin θ` ([`RadarDescription::angle_stretch`]).
    pub stretch: f64,
    /// `[range][angle]` power.
    pub power: Vec<f32>,
}

impl PolarMap {
    /// `sin θ` of angle column `j`, whose spectral variable is `2 j / angles - 1`.
    pub fn sin_theta(&self, j: usize) -> f64 {
        (2.0 * j as f64 / self.angles as f64 - 1.0) / self.stretch
    }

    /// Power at range bin `m`, angle column `j`.
    pub fn at(&self, m: usize, j: usize) -> f32 {
        self.power[m * self.angles + j]
    }
}

/// A piece of one cell's arc at one range bin: the spectral variable `u` within `half` of the
/// middle `u`, whose `e^{iπ u}` it keeps.
#[derive(Clone, Copy, Debug)]
struct Piece {
    bin: u32,
    middle: Complex32,
    half: f32,
}

/// Every cell's pieces in groups of [`LANES`] of one range bin each: per block of
/// [`BLOCK_ROWS`] grid rows, the groups of its cells' pieces bin after bin, the last group of a
/// bin filled up with copies of its last piece (which leave the cell's maximum as it is).
struct PieceGroups {
    /// Each group's range bin.
    bins: Vec<u32>,
    /// Per lane (a group's [`LANES`] after the previous group's): the piece's middle
    /// `e^{iπ u}`, real and imaginary parts, its half-width in `u` and its cell (row-major).
    re: Vec<f32>,
    im: Vec<f32>,
    half: Vec<f32>,
    cell: Vec<u32>,
    /// Where each block's groups begin: block `b`'s are `blocks[b]..blocks[b + 1]`.
    blocks: Vec<usize>,
    /// Cells a block holds (the last may hold fewer).
    block_cells: usize,
}

impl PieceGroups {
    /// The groups of `pieces` (cell after cell, cell `k`'s `pieces[starts[k]..starts[k + 1]]`)
    /// on a grid of `columns` columns; `None` past `most` lanes.
    fn new(pieces: &[Piece], starts: &[usize], columns: usize, most: usize) -> Option<Self> {
        let mut groups = Self {
            bins: Vec::new(),
            re: Vec::new(),
            im: Vec::new(),
            half: Vec::new(),
            cell: Vec::new(),
            blocks: vec![0],
            block_cells: BLOCK_ROWS * columns,
        };
        let cells = starts.len() - 1;
        for first in (0..cells).step_by(groups.block_cells) {
            let last = (first + groups.block_cells).min(cells);
            let mut block: Vec<(u32, u32, &Piece)> = (first..last)
                .flat_map(|k| pieces[starts[k]..starts[k + 1]].iter().map(move |p| (k, p)))
                .map(|(k, p)| (p.bin, k as u32, p))
                .collect();
            block.sort_by_key(|&(bin, cell, _)| (bin, cell));
            for same_bin in block.chunk_by(|a, b| a.0 == b.0) {
                for group in same_bin.chunks(LANES) {
                    groups.bins.push(group[0].0);
                    for lane in 0..LANES {
                        let (_, cell, p) = group[lane.min(group.len() - 1)];
                        groups.re.push(p.middle.re);
                        groups.im.push(p.middle.im);
                        groups.half.push(p.half);
                        groups.cell.push(cell);
                    }
                    if groups.cell.len() > most {
                        return None;
                    }
                }
            }
            groups.blocks.push(groups.bins.len());
        }
        Some(groups)
    }

    /// Group `group`'s lanes of `field`.
    fn lanes(&self, field: &[f32], group: usize) -> [f32; LANES] {
        std::array::from_fn(|k| field[group * LANES + k])
    }

    /// Raises each cell of block `block` (`out`: the block's cells, from `first_cell` on) to
    /// the most power of its pieces, each group by `evaluate`.
    #[inline(always)]
    fn block_maxima(
        &self,
        block: usize,
        sums: &LagSums,
        first_cell: usize,
        out: &mut [f32],
        evaluate: impl Fn(&Self, usize, &[Complex32]) -> [f32; LANES],
    ) {
        for group in self.blocks[block]..self.blocks[block + 1] {
            let maxima = evaluate(self, group, sums.bin(self.bins[group] as usize));
            let cells = &self.cell[group * LANES..(group + 1) * LANES];
            for (&cell, v) in cells.iter().zip(maxima) {
                let out = &mut out[cell as usize - first_cell];
                *out = out.max(v);
            }
        }
    }
}

/// The lag sums of one block of range bins (`width` bins from `first`) over the loops `slow` of
/// a chain's range `profiles` (`[element][loop][bin]`), compiled for a kernel path: real parts
/// lag after lag, then imaginary parts, each `width` long. Each element's row is split into real
/// and imaginary parts first, so that the products run along the bins in whole vector
/// registers; each sum takes `x_p conj(x_q)` as the complex product would, so the sums do not
/// depend on the path.
struct BlockLagSums<'a> {
    chain: &'a HeatmapChain,
    profiles: &'a [Complex32],
    slow: &'a [usize],
    first: usize,
    width: usize,
}

impl Vectorized for BlockLagSums<'_> {
    type Output = Vec<f32>;

    #[inline(always)]
    fn run<const FMA: bool>(self) -> Vec<f32> {
        let Self {
            chain,
            profiles,
            slow,
            first,
            width,
        } = self;
        let (elements, lags) = (chain.array.len(), chain.lags);
        let (bins, loops) = (chain.radar.range_bins(), chain.radar.loops());
        let mut by_lag = vec![0.0f32; 2 * lags * width];
        let (sum_re, sum_im) = by_lag.split_at_mut(lags * width);
        let mut rows = vec![0.0f32; 2 * elements * width];
        for &d in slow {
            let (row_re, row_im) = rows.split_at_mut(elements * width);
            for e in 0..elements {
                let row = &profiles[(e * loops + d) * bins + first..][..width];
                let (re, im) = (
                    &mut row_re[e * width..][..width],
                    &mut row_im[e * width..][..width],
                );
                for ((re, im), x) in re.iter_mut().zip(im.iter_mut()).zip(row) {
                    (*re, *im) = (x.re, x.im);
                }
            }
            for &(a, b, lag) in &chain.pairs {
                let (pr, pi) = (&row_re[a * width..][..width], &row_im[a * width..][..width]);
                let (qr, qi) = (&row_re[b * width..][..width], &row_im[b * width..][..width]);
                let or = &mut sum_re[lag * width..][..width];
                for k in 0..width {
                    or[k] += pr[k] * qr[k] + pi[k] * qi[k];
                }
                let oi = &mut sum_im[lag * width..][..width];
                for k in 0..width {
                    oi[k] += pi[k] * qr[k] - pr[k] * qi[k];
                }
            }
        }
        by_lag
    }
}

/// Per range bin, the azimuth array's lag sums `R_0 .. R_{L-1}` (`R_{-l}` is `conj(R_l)`).
struct LagSums {
    lags: usize,
    sums: Vec<Complex32>,
}

impl LagSums {
    /// Range bin `m`'s lag sums.
    fn bin(&self, m: usize) -> &[Complex32] {
        &self.sums[m * self.lags..][..self.lags]
    }
}

/// A radar's chain to one grid: FFT plans, windows and each cell's pieces, built once (a clone
/// shares the plans).
#[derive(Clone)]
pub struct HeatmapChain {
    radar: RadarDescription,
    grid: Grid,
    array: Vec<ArrayElement>,
    range_window: Vec<f32>,
    angle_window: Vec<f32>,
    doppler_window: Vec<f32>,
    range_fft: Arc<dyn Fft<f32>>,
    angle_fft: Arc<dyn Fft<f32>>,
    doppler_fft: Arc<dyn Fft<f32>>,
    /// Lags of the array: its last position + 1.
    lags: usize,
    /// Every pair of array elements `(p, q)` with `position(p) >= position(q)`, and their lag.
    pairs: Vec<(usize, usize, usize)>,
    /// Every cell's pieces of arc, grouped by range bin (shared by clones).
    groups: Arc<PieceGroups>,
    /// The path the pieces are evaluated on (the maps do not depend on it).
    kernels: KernelPath,
}

impl std::fmt::Debug for HeatmapChain {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HeatmapChain")
            .field("radar", &self.radar)
            .field("grid", &self.grid)
            .finish_non_exhaustive()
    }
}

impl HeatmapChain {
    /// Plans the chain of `radar` onto `grid`.
    pub fn new(radar: &RadarDescription, grid: &Grid) -> Result<Self> {
        radar.validate()?;
        grid.validate()?;
        let array = radar.azimuth_array()?;
        let p = &radar.processing;
        let mut planner = FftPlanner::new();
        let doppler = p.doppler.as_ref();
        let lags = array.last().map_or(1, |e| e.position + 1);
        let pairs = (0..array.len())
            .flat_map(|a| (0..=a).map(move |b| (a, b)))
            .map(|(a, b)| (a, b, array[a].position - array[b].position))
            .collect();
        let most = MAX_WORK / lags;
        let groups = cell_pieces(
            grid,
            radar.range_bin_m(),
            radar.range_bins(),
            radar.angle_stretch(),
            piece_width(lags),
            most,
        )
        .and_then(|(pieces, starts)| PieceGroups::new(&pieces, &starts, grid.columns, most))
        .ok_or_else(|| {
            Error::Input(format!(
                "radar: its chain onto this grid would evaluate more than {MAX_WORK} lag terms \
                 a frame (pieces of arc, one per range bin crossing each cell, by the array's \
                 {lags} lags): fewer `processing.range_bins`, a shorter array or a coarser grid"
            ))
        })?;
        Ok(Self {
            radar: radar.clone(),
            grid: grid.clone(),
            range_window: p.range_window.coefficients(radar.adc_samples),
            angle_window: p.angle_window.coefficients(array.len()),
            doppler_window: doppler
                .map(|d| d.window.coefficients(radar.loops()))
                .unwrap_or_default(),
            range_fft: planner.plan_fft_forward(radar.range_bins()),
            angle_fft: planner.plan_fft_forward(p.angle_bins),
            doppler_fft: planner.plan_fft_forward(radar.loops()),
            array,
            lags,
            pairs,
            groups: Arc::new(groups),
            kernels: KernelPath::best(),
        })
    }

    /// The chain on kernel path `kernels` (the fastest this CPU runs by default): the maps are
    /// the same bit for bit on every path, only their speed differs.
    pub fn with_kernels(mut self, kernels: KernelPath) -> Self {
        self.kernels = kernels;
        self
    }

    /// The grid this chain resamples onto.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The frame's heatmap: `rows * columns` values of raw power, row-major, each the most
    /// power inside its cell.
    pub fn heatmap(&self, frame: &RawFrame) -> Result<Vec<f32>> {
        let sums = self.lag_sums(frame)?;
        let mut map = vec![0.0f32; self.grid.rows * self.grid.columns];
        let block_cells = self.groups.block_cells;
        map.par_chunks_mut(block_cells)
            .enumerate()
            .for_each(|(block, out)| {
                let first_cell = block * block_cells;
                match self.kernels.isa() {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: a kernel path of AVX2 or AVX-512 is only made where the CPU has
                    // it, and with it AVX.
                    raptr_kernels::Isa::Avx2 | raptr_kernels::Isa::Avx512 => unsafe {
                        avx::block_maxima(&self.groups, block, &sums, first_cell, out)
                    },
                    _ => self
                        .groups
                        .block_maxima(block, &sums, first_cell, out, group_max),
                }
            });
        Ok(map)
    }

    /// The frame's power over range and angle: per range bin, the angle spectrum at the angle
    /// FFT's columns (the lag sums' Fourier series, which equals the power of the zero-padded
    /// array's FFT summed over loops).
    pub fn polar(&self, frame: &RawFrame) -> Result<PolarMap> {
        let sums = self.lag_sums(frame)?;
        let (ranges, angles) = (self.radar.range_bins(), self.radar.processing.angle_bins);
        let mut power = vec![0.0f32; ranges * angles];
        power.par_chunks_mut(angles).enumerate().for_each_init(
            || vec![Complex32::new(0.0, 0.0); angles],
            |series, (m, out)| {
                series.fill(Complex32::new(0.0, 0.0));
                for (l, r) in sums.bin(m).iter().enumerate() {
                    series[l % angles] += r;
                    if l > 0 {
                        series[(angles - l % angles) % angles] += r.conj();
                    }
                }
                self.angle_fft.process(series);
                for (j, o) in out.iter_mut().enumerate() {
                    // Column j (u = 2j/N - 1) is FFT bin (N/2 - j) mod N.
                    *o = series[(angles + angles / 2 - j) % angles].re;
                }
            },
        );
        Ok(PolarMap {
            ranges,
            angles,
            range_bin_m: self.radar.range_bin_m(),
            stretch: self.radar.angle_stretch(),
            power,
        })
    }

    /// The azimuth array's lag sums per range bin.
    fn lag_sums(&self, frame: &RawFrame) -> Result<LagSums> {
        let r = &self.radar;
        if frame.samples.len() != r.samples_per_frame() {
            return Err(Error::Input(format!(
                "a radar frame has {} samples, expected {} (chirps x rx x samples)",
                frame.samples.len(),
                r.samples_per_frame()
            )));
        }
        let (n, bins, loops) = (r.adc_samples, r.range_bins(), r.loops());
        // Range profiles of the azimuth array: [element][loop][range bin].
        let mut profiles = vec![Complex32::new(0.0, 0.0); self.array.len() * loops * bins];
        profiles
            .par_chunks_mut(loops * bins)
            .zip(self.array.par_iter().zip(&self.angle_window))
            .for_each(|(element_rows, (e, angle_weight))| {
                for (l, row) in element_rows.chunks_exact_mut(bins).enumerate() {
                    let chirp = l * r.tx + e.slot;
                    let start = (chirp * r.rx + e.rx) * n;
                    row[..n].copy_from_slice(&frame.samples[start..start + n]);
                }
                if r.processing.clutter_removal {
                    remove_mean_over_rows(element_rows, bins);
                }
                // The element's angle-window weight with the range window.
                for row in element_rows.chunks_exact_mut(bins) {
                    for (x, w) in row.iter_mut().zip(&self.range_window) {
                        *x *= w * angle_weight;
                    }
                }
                self.range_fft.process(element_rows);
            });
        let (slow, scale) = match &r.processing.doppler {
            None => ((0..loops).collect::<Vec<_>>(), 1.0),
            Some(d) => {
                self.doppler_transform(&mut profiles, bins, loops);
                let kept = (0..loops)
                    .filter(|&k| signed_bin(k, loops).unsigned_abs() >= d.exclude_bins)
                    .collect();
                (kept, 1.0 / loops as f32)
            }
        };
        // A block of range bins at a time, each element's profile read along the bins, each
        // lag's sums along them too (lag-major), then put bin-major.
        let mut sums = vec![Complex32::new(0.0, 0.0); bins * self.lags];
        sums.par_chunks_mut(BIN_BLOCK * self.lags)
            .enumerate()
            .for_each(|(block, out)| {
                let width = out.len() / self.lags;
                let by_lag = self.kernels.vectorize(BlockLagSums {
                    chain: self,
                    profiles: &profiles,
                    slow: &slow,
                    first: block * BIN_BLOCK,
                    width,
                });
                let (re, im) = by_lag.split_at(self.lags * width);
                for (lag, (re, im)) in re
                    .chunks_exact(width)
                    .zip(im.chunks_exact(width))
                    .enumerate()
                {
                    for (k, (&re, &im)) in re.iter().zip(im).enumerate() {
                        out[k * self.lags + lag] = Complex32::new(re, im) * scale;
                    }
                }
            });
        Ok(LagSums {
            lags: self.lags,
            sums,
        })
    }

    /// Replaces each element's `[loop][range]` profiles by `[Doppler bin][range]` (a windowed
    /// FFT over the loops).
    fn doppler_transform(&self, profiles: &mut [Complex32], bins: usize, loops: usize) {
        profiles.par_chunks_mut(loops * bins).for_each(|rows| {
            let mut column = vec![Complex32::new(0.0, 0.0); loops];
            for m in 0..bins {
                for (l, c) in column.iter_mut().enumerate() {
                    *c = rows[l * bins + m] * self.doppler_window[l];
                }
                self.doppler_fft.process(&mut column);
                for (k, c) in column.iter().enumerate() {
                    rows[k * bins + m] = *c;
                }
            }
        });
    }
}

/// FFT bin `k` of `n` as a signed frequency index in `[-n/2, n/2)`.
fn signed_bin(k: usize, n: usize) -> isize {
    if k < n.div_ceil(2) {
        k as isize
    } else {
        k as isize - n as isize
    }
}

/// Subtracts, per column, the mean over the rows of `width`-wide rows.
fn remove_mean_over_rows(rows: &mut [Complex32], width: usize) {
    let count = (rows.len() / width) as f32;
    let mut mean = vec![Complex32::new(0.0, 0.0); width];
    for row in rows.chunks_exact(width) {
        for (m, x) in mean.iter_mut().zip(row) {
            *m += x;
        }
    }
    mean.iter_mut().for_each(|m| *m /= count);
    for row in rows.chunks_exact_mut(width) {
        for (x, m) in row.iter_mut().zip(&mean) {
            *x -= m;
        }
    }
}

/// The most power on each of group `group`'s [`LANES`] pieces of arc of one range bin (lag sums
/// `sums`), one lane after another: `P(u) = R_0 + 2 Re Σ_{l ≥ 1}
/// R_l z^l` with its first and second derivatives in `u` at each middle, then the most of that
/// second-order expansion on the piece (at its vertex where `P` is concave and the vertex lies
/// on the piece, else at the end the slope points to).
fn group_max(groups: &PieceGroups, group: usize, sums: &[Complex32]) -> [f32; LANES] {
    let [re, im, half] = [&groups.re, &groups.im, &groups.half].map(|f| groups.lanes(f, group));
    let (mut value, mut slope, mut curvature) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
    // z^l of each lane.
    let (mut zr, mut zi) = (re, im);
    for (l, r) in sums.iter().enumerate().skip(1) {
        let l = l as f32;
        for k in 0..LANES {
            let wr = r.re * zr[k] - r.im * zi[k];
            let wi = r.re * zi[k] + r.im * zr[k];
            value[k] += wr;
            slope[k] += l * wi;
            curvature[k] += l * l * wr;
            let next_re = zr[k] * re[k] - zi[k] * im[k];
            zi[k] = zi[k] * re[k] + zr[k] * im[k];
            zr[k] = next_re;
        }
    }
    let r0 = sums.first().map_or(0.0, |r| r.re);
    let mut most = [0.0f32; LANES];
    for k in 0..LANES {
        let value = r0 + 2.0 * value[k];
        let slope = -2.0 * PI * slope[k];
        let curvature = -2.0 * PI * PI * curvature[k];
        let h = half[k];
        let vertex = value - slope * slope / (2.0 * curvature);
        let end = value + slope.abs() * h + curvature * h * h / 2.0;
        let on_piece = curvature < 0.0 && slope.abs() <= -curvature * h;
        most[k] = if on_piece { vertex } else { end };
    }
    most
}

/// [`group_max`] on AVX's registers, the same operations in the same order on all lanes at
/// once (no fused multiply-adds), so that the maps are the same bit for bit.
#[cfg(target_arch = "x86_64")]
mod avx {
    use std::arch::x86_64::*;

    use super::{Complex32, LagSums, PieceGroups, LANES, PI};

    /// [`PieceGroups::block_maxima`] with [`group_max`].
    ///
    /// # Safety
    /// The CPU has AVX.
    #[target_feature(enable = "avx")]
    pub(super) unsafe fn block_maxima(
        groups: &PieceGroups,
        block: usize,
        sums: &LagSums,
        first_cell: usize,
        out: &mut [f32],
    ) {
        // SAFETY: this function's target features are the caller's guarantee.
        groups.block_maxima(block, sums, first_cell, out, |g, group, s| unsafe {
            group_max(g, group, s)
        })
    }

    /// [`super::group_max`] on AVX.
    ///
    /// # Safety
    /// The CPU has AVX.
    #[target_feature(enable = "avx")]
    unsafe fn group_max(groups: &PieceGroups, group: usize, sums: &[Complex32]) -> [f32; LANES] {
        let load = |field: &[f32]| {
            let lanes = &field[group * LANES..(group + 1) * LANES];
            // SAFETY: `lanes` holds LANES (8) floats; the load is unaligned.
            unsafe { _mm256_loadu_ps(lanes.as_ptr()) }
        };
        let (re, im, half) = (load(&groups.re), load(&groups.im), load(&groups.half));
        let zero = _mm256_setzero_ps();
        let (mut value, mut slope, mut curvature) = (zero, zero, zero);
        let (mut zr, mut zi) = (re, im);
        for (l, r) in sums.iter().enumerate().skip(1) {
            let l = l as f32;
            let (rr, ri) = (_mm256_set1_ps(r.re), _mm256_set1_ps(r.im));
            let wr = _mm256_sub_ps(_mm256_mul_ps(rr, zr), _mm256_mul_ps(ri, zi));
            let wi = _mm256_add_ps(_mm256_mul_ps(rr, zi), _mm256_mul_ps(ri, zr));
            value = _mm256_add_ps(value, wr);
            slope = _mm256_add_ps(slope, _mm256_mul_ps(_mm256_set1_ps(l), wi));
            curvature = _mm256_add_ps(curvature, _mm256_mul_ps(_mm256_set1_ps(l * l), wr));
            let next_re = _mm256_sub_ps(_mm256_mul_ps(zr, re), _mm256_mul_ps(zi, im));
            zi = _mm256_add_ps(_mm256_mul_ps(zi, re), _mm256_mul_ps(zr, im));
            zr = next_re;
        }
        let r0 = sums.first().map_or(0.0, |r| r.re);
        let two = _mm256_set1_ps(2.0);
        let value = _mm256_add_ps(_mm256_set1_ps(r0), _mm256_mul_ps(two, value));
        let slope = _mm256_mul_ps(_mm256_set1_ps(-2.0 * PI), slope);
        let curvature = _mm256_mul_ps(_mm256_set1_ps(-2.0 * PI * PI), curvature);
        let abs_slope = _mm256_andnot_ps(_mm256_set1_ps(-0.0), slope);
        let vertex = _mm256_sub_ps(
            value,
            _mm256_div_ps(_mm256_mul_ps(slope, slope), _mm256_mul_ps(two, curvature)),
        );
        let end = _mm256_add_ps(
            _mm256_add_ps(value, _mm256_mul_ps(abs_slope, half)),
            _mm256_div_ps(_mm256_mul_ps(_mm256_mul_ps(curvature, half), half), two),
        );
        let concave = _mm256_cmp_ps::<_CMP_LT_OQ>(curvature, zero);
        let reach = _mm256_mul_ps(_mm256_sub_ps(zero, curvature), half);
        let inside = _mm256_cmp_ps::<_CMP_LE_OQ>(abs_slope, reach);
        let on_piece = _mm256_and_ps(concave, inside);
        let most = _mm256_blendv_ps(end, vertex, on_piece);
        let mut lanes = [0.0f32; LANES];
        // SAFETY: `lanes` holds LANES (8) floats; the store is unaligned.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), most) };
        lanes
    }
}

/// The widest piece of arc, in `sin θ`, for an array of `lags` lags: [`MAX_PIECE`], or an eighth
/// of the angle lobe (`2 / lags`) when that is narrower.
fn piece_width(lags: usize) -> f64 {
    MAX_PIECE.min(0.25 / lags as f64)
}

/// Every cell's pieces of arc (row-major, cell after cell) and where each cell's begin: for
/// each range bin `m` (at `m * bin_m`, `0 < m < bins`) whose range crosses the cell, the arc of
/// the cell at that range, cut into pieces of at most `widest` in `sin θ`, kept in the angle
/// spectrum's variable `sin θ · stretch` (the centre frequency over the start one). A cell that
/// no range bin crosses (smaller than a bin) takes the bin nearest its centre, at its centre's
/// angle; a cell wholly behind the radar has none (power 0). `None` past `most` pieces.
fn cell_pieces(
    grid: &Grid,
    bin_m: f64,
    bins: usize,
    stretch: f64,
    widest: f64,
    most: usize,
) -> Option<(Vec<Piece>, Vec<usize>)> {
    let mut pieces = Vec::new();
    let mut starts = vec![0];
    // A piece in the spectrum's variable, `sin θ` times `stretch`.
    let piece = |m: usize, s: f64, half: f64| {
        let (sin, cos) = (std::f64::consts::PI * s * stretch).sin_cos();
        Piece {
            bin: m as u32,
            middle: Complex32::new(cos as f32, sin as f32),
            half: (half * stretch) as f32,
        }
    };
    for i in 0..grid.rows {
        for j in 0..grid.columns {
            let ([z0, z1], [x0, x1]) = grid.cell_bounds(i, j);
            let z0 = z0.max(0.0);
            let first = pieces.len();
            if z1 > 0.0 {
                let nearest_x = 0.0f64.clamp(x0, x1);
                let (near, far) = (nearest_x.hypot(z0), x0.abs().max(x1.abs()).hypot(z1));
                let lowest = ((near / bin_m).ceil() as usize).max(1);
                let highest = ((far / bin_m).floor() as usize).min(bins - 1);
                for m in lowest..=highest {
                    for [s0, s1] in arcs(m as f64 * bin_m, [x0, x1], [z0, z1]) {
                        let count = ((s1 - s0) / widest).ceil().max(1.0);
                        let width = (s1 - s0) / count;
                        for k in 0..count as usize {
                            let middle = s0 + width * (k as f64 + 0.5);
                            pieces.push(piece(m, middle, width / 2.0));
                            if pieces.len() > most {
                                return None;
                            }
                        }
                    }
                }
                let (zc, xc) = ((z0 + z1) / 2.0, (x0 + x1) / 2.0);
                let m = (zc.hypot(xc) / bin_m).round() as usize;
                if pieces.len() == first && (1..bins).contains(&m) {
                    pieces.push(piece(m, xc / zc.hypot(xc), 0.0));
                }
            }
            starts.push(pieces.len());
        }
    }
    Some((pieces, starts))
}

/// The `sin θ` intervals of the points at range `r` inside the rectangle `x0..x1` by `z0..z1`
/// (`z0 >= 0`): `x = r s` and `z = r sqrt(1 - s²)`; at most two (either side of `s = 0` when the
/// arc leaves through the far edge).
fn arcs(r: f64, [x0, x1]: [f64; 2], [z0, z1]: [f64; 2]) -> Vec<[f64; 2]> {
    if r < z0 {
        return Vec::new();
    }
    let inner = (1.0 - (z1 / r).powi(2)).max(0.0).sqrt();
    let outer = (1.0 - (z0 / r).powi(2)).max(0.0).sqrt();
    let (lo, hi) = ((x0 / r).max(-1.0), (x1 / r).min(1.0));
    let bands = if inner == 0.0 {
        vec![[-outer, outer]]
    } else {
        vec![[-outer, -inner], [inner, outer]]
    };
    bands
        .into_iter()
        .map(|[a, b]| [a.max(lo), b.min(hi)])
        .filter(|[a, b]| b > a)
        .collect()
}
