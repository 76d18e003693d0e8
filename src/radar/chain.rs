//! The signal chain: one radar frame to a heatmap of raw power on a metric grid.
//!
//! Per frame: static clutter removal (each virtual channel's mean over the chirp loops
//! subtracted), range FFT over each chirp's samples, the TDM-MIMO azimuth array gathered from the
//! chirp slots, optionally a Doppler FFT over the loops with bins left out, a zero-padded angle
//! FFT over the array, power summed over loops (or kept Doppler bins, divided by the loop count,
//! so that keeping every bin gives the same power: Parseval), then bilinear resampling of the
//! (range, sin θ) map onto the grid. FFTs are unnormalised; the output is raw power in ADC counts²
//! (README.md, "Radar front end", states its scale against MMVR's).

use std::sync::Arc;

use rayon::prelude::*;
use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};

use super::capture::RawFrame;
use super::description::{ArrayElement, RadarDescription};
use super::grid::Grid;
use crate::error::{Error, Result};

/// Power over range bins by angle bins, before resampling: bin `m` is at range
/// `m * range_resolution`, angle column `j` at `sin θ = 2 j / angles - 1` (positive towards
/// increasing `along` positions of the array).
#[derive(Clone, Debug, PartialEq)]
pub struct PolarMap {
    /// Range bins (the ADC samples per chirp).
    pub ranges: usize,
    /// Angle bins (the angle FFT's length).
    pub angles: usize,
    /// Range-bin spacing, m.
    pub range_resolution_m: f64,
    /// `[range][angle]` power.
    pub power: Vec<f32>,
}

impl PolarMap {
    /// `sin θ` of angle column `j`.
    pub fn sin_theta(&self, j: usize) -> f64 {
        2.0 * j as f64 / self.angles as f64 - 1.0
    }

    /// Power at range bin `m`, angle column `j`.
    pub fn at(&self, m: usize, j: usize) -> f32 {
        self.power[m * self.angles + j]
    }
}

/// The four polar taps of one grid cell (weights 0 outside the radar's field).
#[derive(Clone, Copy, Debug, Default)]
struct CellTaps {
    index: [u32; 4],
    weight: [f32; 4],
}

/// A radar's chain to one grid: FFT plans, windows and the resampling table, built once.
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
    taps: Vec<CellTaps>,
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
        let mut chain = Self {
            radar: radar.clone(),
            grid: grid.clone(),
            range_window: p.range_window.coefficients(radar.adc_samples),
            angle_window: p.angle_window.coefficients(array.len()),
            doppler_window: doppler
                .map(|d| d.window.coefficients(radar.loops()))
                .unwrap_or_default(),
            range_fft: planner.plan_fft_forward(radar.adc_samples),
            angle_fft: planner.plan_fft_forward(p.angle_bins),
            doppler_fft: planner.plan_fft_forward(radar.loops()),
            array,
            taps: Vec::new(),
        };
        chain.taps = chain.resampling_taps();
        Ok(chain)
    }

    /// The grid this chain resamples onto.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Per grid cell, the bilinear taps into the polar map.
    fn resampling_taps(&self) -> Vec<CellTaps> {
        let (ranges, angles) = (self.radar.adc_samples, self.radar.processing.angle_bins);
        let resolution = self.radar.range_resolution_m();
        let mut taps = vec![CellTaps::default(); self.grid.rows * self.grid.columns];
        for i in 0..self.grid.rows {
            let depth = self.grid.row_depth(i);
            for j in 0..self.grid.columns {
                let lateral = self.grid.column_lateral(j);
                let range = depth.hypot(lateral);
                if depth <= 0.0 {
                    continue;
                }
                let m = range / resolution;
                let a = (lateral / range + 1.0) * angles as f64 / 2.0;
                let (m0, a0) = (m.floor() as usize, a.floor() as usize);
                if m0 + 1 >= ranges {
                    continue;
                }
                let (tm, ta) = ((m - m0 as f64) as f32, (a - a0 as f64) as f32);
                // The angle spectrum is periodic: sin θ = 1 is sin θ = -1.
                let (a0, a1) = (a0 % angles, (a0 + 1) % angles);
                let index = |m: usize, a: usize| (m * angles + a) as u32;
                taps[i * self.grid.columns + j] = CellTaps {
                    index: [
                        index(m0, a0),
                        index(m0, a1),
                        index(m0 + 1, a0),
                        index(m0 + 1, a1),
                    ],
                    weight: [
                        (1.0 - tm) * (1.0 - ta),
                        (1.0 - tm) * ta,
                        tm * (1.0 - ta),
                        tm * ta,
                    ],
                };
            }
        }
        taps
    }

    /// The frame's heatmap: `rows * columns` values of raw power, row-major.
    pub fn heatmap(&self, frame: &RawFrame) -> Result<Vec<f32>> {
        Ok(self.resample(&self.polar(frame)?))
    }

    /// Resamples a polar map of this chain onto its grid.
    pub fn resample(&self, polar: &PolarMap) -> Vec<f32> {
        self.taps
            .iter()
            .map(|t| {
                (0..4)
                    .map(|k| t.weight[k] * polar.power[t.index[k] as usize])
                    .sum()
            })
            .collect()
    }

    /// The frame's power over range and angle.
    pub fn polar(&self, frame: &RawFrame) -> Result<PolarMap> {
        let r = &self.radar;
        if frame.samples.len() != r.samples_per_frame() {
            return Err(Error::Input(format!(
                "a radar frame has {} samples, expected {} (chirps x rx x samples)",
                frame.samples.len(),
                r.samples_per_frame()
            )));
        }
        let (n, loops, angles) = (r.adc_samples, r.loops(), r.processing.angle_bins);
        // Range profiles of the azimuth array: [element][loop][range bin].
        let mut profiles = vec![Complex32::new(0.0, 0.0); self.array.len() * loops * n];
        profiles
            .par_chunks_mut(loops * n)
            .zip(&self.array)
            .for_each(|(element_rows, e)| {
                for (l, row) in element_rows.chunks_exact_mut(n).enumerate() {
                    let chirp = l * r.tx + e.slot;
                    let start = (chirp * r.rx + e.rx) * n;
                    row.copy_from_slice(&frame.samples[start..start + n]);
                }
                if r.processing.clutter_removal {
                    remove_mean_over_rows(element_rows, n);
                }
                for row in element_rows.chunks_exact_mut(n) {
                    for (x, w) in row.iter_mut().zip(&self.range_window) {
                        *x *= w;
                    }
                }
                self.range_fft.process(element_rows);
            });
        let (slow, scale) = match &r.processing.doppler {
            None => ((0..loops).collect::<Vec<_>>(), 1.0),
            Some(d) => {
                self.doppler_transform(&mut profiles, n, loops);
                let kept = (0..loops)
                    .filter(|&k| signed_bin(k, loops).unsigned_abs() >= d.exclude_bins)
                    .collect();
                (kept, 1.0 / loops as f32)
            }
        };
        let mut power = vec![0.0f32; n * angles];
        power.par_chunks_mut(angles).enumerate().for_each_init(
            || vec![Complex32::new(0.0, 0.0); slow.len() * angles],
            |spectra, (m, out)| {
                spectra.fill(Complex32::new(0.0, 0.0));
                for (spectrum, &d) in spectra.chunks_exact_mut(angles).zip(&slow) {
                    for ((e, w), element) in self.array.iter().zip(&self.angle_window).zip(0..) {
                        spectrum[e.position] = profiles[(element * loops + d) * n + m] * w;
                    }
                }
                self.angle_fft.process(spectra);
                for spectrum in spectra.chunks_exact(angles) {
                    for (j, o) in out.iter_mut().enumerate() {
                        // Column j (sin θ = 2j/N - 1) is FFT bin (N/2 - j) mod N.
                        let k = (angles + angles / 2 - j) % angles;
                        *o += spectrum[k].norm_sqr() * scale;
                    }
                }
            },
        );
        Ok(PolarMap {
            ranges: n,
            angles,
            range_resolution_m: r.range_resolution_m(),
            power,
        })
    }

    /// Replaces each element's `[loop][range]` profiles by `[Doppler bin][range]` (a windowed
    /// FFT over the loops).
    fn doppler_transform(&self, profiles: &mut [Complex32], n: usize, loops: usize) {
        profiles.par_chunks_mut(loops * n).for_each(|rows| {
            let mut column = vec![Complex32::new(0.0, 0.0); loops];
            for m in 0..n {
                for (l, c) in column.iter_mut().enumerate() {
                    *c = rows[l * n + m] * self.doppler_window[l];
                }
                self.doppler_fft.process(&mut column);
                for (k, c) in column.iter().enumerate() {
                    rows[k * n + m] = *c;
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
