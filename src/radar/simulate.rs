//! Simulated raw data: the FMCW beat signal of moving point reflectors, per transmitter,
//! receiver, chirp and sample, with the phase from the geometry, plus complex Gaussian noise.
//!
//! A reflector at range `R` and direction cosines `(u_along, u_across)` seen by the virtual
//! antenna at `(p_along, p_across)` half wavelengths has the round-trip delay
//! `τ = (2R - (p_along u_along + p_across u_across) λ/2) / c` (far field), and its beat signal at
//! sample `n` is `A exp(j 2π (f0 τ + S τ n / fs))`. Positions move with the reflector's velocity
//! from chirp to chirp.

use serde::{Deserialize, Serialize};

use super::capture::RawFrame;
use super::description::{RadarDescription, SPEED_OF_LIGHT};
use super::grid::View;
use crate::synth::Rng;
use rustfft::num_complex::Complex32;

/// A point reflector in the radar's metric coordinates (x lateral, y the other lateral axis,
/// z depth, as the calibration's radar frame).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reflector {
    /// Position at time 0, m.
    pub position: [f64; 3],
    /// Velocity, m/s.
    #[serde(default)]
    pub velocity: [f64; 3],
    /// Beat-signal amplitude at the ADC, counts.
    pub amplitude: f64,
}

impl View {
    /// A radar-frame point `(x, y, z)` as `(along, across, depth)` for this view's radar, whose
    /// array lies along the view's lateral axis.
    pub fn array_axes(self, [x, y, z]: [f64; 3]) -> [f64; 3] {
        match self {
            View::Horizontal => [x, y, z],
            View::Vertical => [y, x, z],
        }
    }
}

/// The raw frame that starts at `start_s` seconds, for the radar of `view`.
pub fn simulate_frame(
    radar: &RadarDescription,
    view: View,
    reflectors: &[Reflector],
    start_s: f64,
    noise_std: f64,
    rng: &mut Rng,
) -> RawFrame {
    let (n, rx) = (radar.adc_samples, radar.rx);
    let order = radar.tdm_order();
    let half_wavelength = radar.wavelength_m() / 2.0;
    let mut samples = vec![Complex32::new(0.0, 0.0); radar.samples_per_frame()];
    let mut signal = vec![(0.0f64, 0.0f64); n];
    for (chirp, chirp_samples) in samples.chunks_exact_mut(rx * n).enumerate() {
        let t = start_s + chirp as f64 * radar.chirp_period_s;
        let tx = order[chirp % radar.tx];
        for (r, out) in chirp_samples.chunks_exact_mut(n).enumerate() {
            let [p_along, p_across] = radar.virtual_antennas[tx * rx + r];
            signal.fill((0.0, 0.0));
            for reflector in reflectors {
                let moved: [f64; 3] =
                    std::array::from_fn(|i| reflector.position[i] + reflector.velocity[i] * t);
                let [along, across, depth] = view.array_axes(moved);
                let range = (along * along + across * across + depth * depth).sqrt();
                if range == 0.0 {
                    continue;
                }
                let path =
                    2.0 * range - (p_along * along + p_across * across) / range * half_wavelength;
                let delay = path / SPEED_OF_LIGHT;
                let phase = 2.0 * std::f64::consts::PI * radar.start_frequency_hz * delay;
                let step = 2.0 * std::f64::consts::PI * radar.chirp_slope_hz_per_s * delay
                    / radar.sample_rate_hz;
                for (k, s) in signal.iter_mut().enumerate() {
                    let (sin, cos) = (phase + step * k as f64).sin_cos();
                    s.0 += reflector.amplitude * cos;
                    s.1 += reflector.amplitude * sin;
                }
            }
            for (o, &(re, im)) in out.iter_mut().zip(&signal) {
                *o = Complex32::new(
                    (re + noise_std * rng.normal()) as f32,
                    (im + noise_std * rng.normal()) as f32,
                );
            }
        }
    }
    RawFrame { samples }
}
