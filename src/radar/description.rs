//! The radar description: what the ADC delivers (samples, chirps, antennas, lanes), the FMCW
//! waveform, and how the signal chain processes it. Read from JSON (README.md, "Radar front end").

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Speed of light, m/s.
pub const SPEED_OF_LIGHT: f64 = 299_792_458.0;

/// Most ADC samples per chirp, chirps per frame, antennas and angle bins a description may ask
/// for: far above any TI device, low enough that no frame buffer is sized by a hostile file.
const MAX_SAMPLES: usize = 4096;
const MAX_CHIRPS: usize = 4096;
const MAX_ANTENNAS: usize = 16;
const MAX_ANGLE_BINS: usize = 1024;
/// The most range FFT bins (`processing.range_bins`).
const MAX_RANGE_BINS: usize = 16384;
/// Most complex samples in one frame (64 MiB of int16 I/Q; an IWR1843 frame holds 196 608).
const MAX_FRAME_SAMPLES: usize = 1 << 24;

/// How the DCA1000 interleaves a chirp's complex int16 samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LaneLayout {
    /// xWR16xx, IWR1843, IWR6843: groups of 4 values `[I0, I1, Q0, Q1]` are two consecutive
    /// complex samples; all samples of RX0 come first, then RX1, and so on.
    TwoLane,
    /// xWR12xx/14xx: groups of 8 values `[I_rx0..I_rx3, Q_rx0..Q_rx3]` are one sample of each of
    /// four receivers.
    FourLane,
}

/// A window applied before an FFT (the symmetric forms, as NumPy's `hanning`, `hamming`,
/// `blackman`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Window {
    /// Rectangular.
    #[default]
    None,
    /// `0.5 - 0.5 cos(2πn/(N-1))`.
    Hann,
    /// `0.54 - 0.46 cos(2πn/(N-1))`.
    Hamming,
    /// `0.42 - 0.5 cos(2πn/(N-1)) + 0.08 cos(4πn/(N-1))`.
    Blackman,
}

impl Window {
    /// The `n` coefficients.
    pub fn coefficients(self, n: usize) -> Vec<f32> {
        if n <= 1 {
            return vec![1.0; n];
        }
        (0..n)
            .map(|i| {
                let a = 2.0 * std::f64::consts::PI * i as f64 / (n - 1) as f64;
                let w = match self {
                    Window::None => 1.0,
                    Window::Hann => 0.5 - 0.5 * a.cos(),
                    Window::Hamming => 0.54 - 0.46 * a.cos(),
                    Window::Blackman => 0.42 - 0.5 * a.cos() + 0.08 * (2.0 * a).cos(),
                };
                w as f32
            })
            .collect()
    }
}

/// The Doppler FFT, for chains that filter Doppler bins.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DopplerProcessing {
    /// Window over the chirp loops.
    #[serde(default)]
    pub window: Window,
    /// Leave out the bins with |Doppler index| below this (1: the zero-Doppler bin, i.e. static
    /// reflectors; 0: keep every bin).
    #[serde(default)]
    pub exclude_bins: usize,
}

/// How the chain turns a frame into a heatmap.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Processing {
    /// Subtract each virtual channel's mean over the chirp loops (static clutter removal).
    #[serde(default = "yes")]
    pub clutter_removal: bool,
    /// Window over a chirp's samples.
    #[serde(default)]
    pub range_window: Window,
    /// Window over the azimuth virtual array.
    #[serde(default)]
    pub angle_window: Window,
    /// Angle FFT length of the polar map (the array zero-padded to it); even.
    pub angle_bins: usize,
    /// Range FFT length: each chirp's samples zero-padded to it, at least `adc_samples` and
    /// even (default `adc_samples`: no padding). Padding samples the range profile finer, so a
    /// target between range bins keeps its peak.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_bins: Option<usize>,
    /// A Doppler FFT over the loops with bins left out; without it the power is summed over the
    /// chirp loops, which equals the sum over all Doppler bins (Parseval).
    #[serde(default)]
    pub doppler: Option<DopplerProcessing>,
}

fn yes() -> bool {
    true
}

/// One radar: its ADC capture, FMCW waveform, MIMO array and processing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadarDescription {
    /// Complex ADC samples per chirp.
    pub adc_samples: usize,
    /// Chirps per frame, all transmitters together (loops x TX count).
    pub chirps_per_frame: usize,
    /// Transmitters.
    pub tx: usize,
    /// TDM order: chirp `c` is sent by transmitter `tdm_order[c % tx]` (default 0, 1, ...).
    #[serde(default)]
    pub tdm_order: Option<Vec<usize>>,
    /// Receivers.
    pub rx: usize,
    /// Virtual antenna `t * rx + r` (transmitter t, receiver r) at `[along, across]` in half
    /// wavelengths: `along` is the lateral axis of the heatmap, `across` the other one. The
    /// azimuth array is the antennas with `across == 0`, at integer `along` positions.
    pub virtual_antennas: Vec<[f64; 2]>,
    /// ADC sample rate, Hz (complex sampling).
    pub sample_rate_hz: f64,
    /// Chirp slope, Hz/s.
    pub chirp_slope_hz_per_s: f64,
    /// Chirp start frequency, Hz.
    pub start_frequency_hz: f64,
    /// Time from one chirp's start to the next one's, s.
    pub chirp_period_s: f64,
    /// The DCA1000 lane layout.
    pub lanes: LaneLayout,
    /// The signal chain's settings.
    pub processing: Processing,
}

/// One antenna of the azimuth array: which chirp slot and receiver feed it, and where it sits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ArrayElement {
    /// The TDM slot (`chirp % tx`) of its transmitter.
    pub slot: usize,
    /// Its receiver.
    pub rx: usize,
    /// Its position along the array, in half wavelengths.
    pub position: usize,
}

impl RadarDescription {
    /// Parses and checks a description.
    pub fn from_json(json: &str) -> Result<Self> {
        let radar: Self =
            serde_json::from_str(json).map_err(|e| Error::Input(format!("radar: {e}")))?;
        radar.validate()?;
        Ok(radar)
    }

    /// Reads and checks a description file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text).map_err(|e| Error::Input(format!("{}: {e}", path.display())))
    }

    /// Checks every value and their consistency.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Input(format!("radar: {m}")));
        for (key, value, max) in [
            ("adc_samples", self.adc_samples, MAX_SAMPLES),
            ("chirps_per_frame", self.chirps_per_frame, MAX_CHIRPS),
            ("tx", self.tx, MAX_ANTENNAS),
            ("rx", self.rx, MAX_ANTENNAS),
            (
                "processing.angle_bins",
                self.processing.angle_bins,
                MAX_ANGLE_BINS,
            ),
            ("processing.range_bins", self.range_bins(), MAX_RANGE_BINS),
        ] {
            if value == 0 || value > max {
                return bad(format!("`{key}` {value} must be within [1, {max}]"));
            }
        }
        if self.samples_per_frame() > MAX_FRAME_SAMPLES {
            return bad(format!(
                "a frame of {} complex samples (chirps x rx x samples) is more than {MAX_FRAME_SAMPLES}",
                self.samples_per_frame()
            ));
        }
        let padded = self.chirps_per_frame * self.rx * self.range_bins();
        if padded > MAX_FRAME_SAMPLES {
            return bad(format!(
                "a frame padded to `processing.range_bins` holds {padded} complex samples \
                 (chirps x rx x range bins), more than {MAX_FRAME_SAMPLES}"
            ));
        }
        if !self.chirps_per_frame.is_multiple_of(self.tx) {
            return bad(format!(
                "`chirps_per_frame` {} is not a multiple of `tx` {}",
                self.chirps_per_frame, self.tx
            ));
        }
        if !self.adc_samples.is_multiple_of(2) {
            return bad(format!("`adc_samples` {} must be even", self.adc_samples));
        }
        if self.range_bins() < self.adc_samples || !self.range_bins().is_multiple_of(2) {
            return bad(format!(
                "`processing.range_bins` {} must be even and at least `adc_samples` {}",
                self.range_bins(),
                self.adc_samples
            ));
        }
        if !self.processing.angle_bins.is_multiple_of(2) {
            return bad(format!(
                "`processing.angle_bins` {} must be even",
                self.processing.angle_bins
            ));
        }
        if self.lanes == LaneLayout::FourLane && self.rx != 4 {
            return bad(format!(
                "the four-lane layout carries 4 receivers, not {}",
                self.rx
            ));
        }
        let order = self.tdm_order();
        let mut sorted = order.clone();
        sorted.sort_unstable();
        if sorted != (0..self.tx).collect::<Vec<_>>() {
            return bad(format!(
                "`tdm_order` {order:?} must order the transmitters 0..{}",
                self.tx
            ));
        }
        if self.virtual_antennas.len() != self.tx * self.rx {
            return bad(format!(
                "`virtual_antennas` has {} entries, expected tx x rx = {}",
                self.virtual_antennas.len(),
                self.tx * self.rx
            ));
        }
        if !self
            .virtual_antennas
            .iter()
            .flatten()
            .all(|v| v.is_finite())
        {
            return bad("`virtual_antennas` has a non-finite position".into());
        }
        for (key, value) in [
            ("sample_rate_hz", self.sample_rate_hz),
            ("chirp_slope_hz_per_s", self.chirp_slope_hz_per_s),
            ("start_frequency_hz", self.start_frequency_hz),
            ("chirp_period_s", self.chirp_period_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return bad(format!("`{key}` {value} must be positive"));
            }
        }
        let ramp = self.adc_samples as f64 / self.sample_rate_hz;
        if ramp > self.chirp_period_s {
            return bad(format!(
                "sampling a chirp takes {ramp:e} s, longer than `chirp_period_s` {:e}",
                self.chirp_period_s
            ));
        }
        let array = self.azimuth_array()?;
        if let Some(e) = array
            .iter()
            .find(|e| e.position >= self.processing.angle_bins)
        {
            return bad(format!(
                "the azimuth antenna at {} half wavelengths does not fit `processing.angle_bins` {}",
                e.position, self.processing.angle_bins
            ));
        }
        if let Some(d) = &self.processing.doppler {
            let loops = self.loops();
            if 2 * d.exclude_bins > loops {
                return bad(format!(
                    "`processing.doppler.exclude_bins` {} leaves none of the {loops} Doppler bins",
                    d.exclude_bins
                ));
            }
        }
        Ok(())
    }

    /// The TDM order (the given one, or 0, 1, ...).
    pub fn tdm_order(&self) -> Vec<usize> {
        self.tdm_order
            .clone()
            .unwrap_or_else(|| (0..self.tx).collect())
    }

    /// Chirp loops per frame (`chirps_per_frame / tx`).
    pub fn loops(&self) -> usize {
        self.chirps_per_frame / self.tx
    }

    /// Complex samples in one frame.
    pub fn samples_per_frame(&self) -> usize {
        self.chirps_per_frame * self.rx * self.adc_samples
    }

    /// Bytes of one frame in a DCA1000 capture (int16 I and Q per complex sample).
    pub fn frame_bytes(&self) -> usize {
        self.samples_per_frame() * 4
    }

    /// The swept bandwidth that the samples cover, Hz.
    pub fn bandwidth_hz(&self) -> f64 {
        self.chirp_slope_hz_per_s * self.adc_samples as f64 / self.sample_rate_hz
    }

    /// The frequency in the middle of the sampled sweep, Hz: the carrier that the array's
    /// phases seen through a symmetric range window belong to (a DFT of the beat signal puts
    /// the phase of its middle sample on every bin), so the angle spectrum's `sin θ` is its
    /// spatial frequency over `centre / start`, the antennas being spaced in the start
    /// frequency's half wavelengths.
    pub fn centre_frequency_hz(&self) -> f64 {
        self.start_frequency_hz
            + self.chirp_slope_hz_per_s * (self.adc_samples as f64 - 1.0)
                / (2.0 * self.sample_rate_hz)
    }

    /// The angle spectrum's variable over `sin θ`: the centre frequency over the start one
    /// (see [`RadarDescription::centre_frequency_hz`]).
    pub fn angle_stretch(&self) -> f64 {
        self.centre_frequency_hz() / self.start_frequency_hz
    }

    /// Range resolution and range-bin spacing `c / 2B`, m.
    pub fn range_resolution_m(&self) -> f64 {
        SPEED_OF_LIGHT / (2.0 * self.bandwidth_hz())
    }

    /// The range FFT's length (`processing.range_bins`, default `adc_samples`).
    pub fn range_bins(&self) -> usize {
        self.processing.range_bins.unwrap_or(self.adc_samples)
    }

    /// The spacing of the range FFT's bins, m: the range resolution over the padding factor.
    pub fn range_bin_m(&self) -> f64 {
        self.range_resolution_m() * self.adc_samples as f64 / self.range_bins() as f64
    }

    /// The carrier wavelength at the start frequency, m.
    pub fn wavelength_m(&self) -> f64 {
        SPEED_OF_LIGHT / self.start_frequency_hz
    }

    /// The azimuth array: the virtual antennas with `across == 0` (integer `along` positions,
    /// each once), ordered by position.
    pub fn azimuth_array(&self) -> Result<Vec<ArrayElement>> {
        let order = self.tdm_order();
        let mut array = Vec::new();
        for (slot, &t) in order.iter().enumerate() {
            for rx in 0..self.rx {
                let [along, across] = self.virtual_antennas[t * self.rx + rx];
                if across != 0.0 {
                    continue;
                }
                if along < 0.0 || along.fract() != 0.0 {
                    return Err(Error::Input(format!(
                        "radar: azimuth antenna (tx {t}, rx {rx}) at {along} half wavelengths; \
                         the angle FFT needs non-negative integer positions"
                    )));
                }
                array.push(ArrayElement {
                    slot,
                    rx,
                    position: along as usize,
                });
            }
        }
        array.sort_by_key(|e| e.position);
        if let Some(w) = array.windows(2).find(|w| w[0].position == w[1].position) {
            return Err(Error::Input(format!(
                "radar: two azimuth antennas at {} half wavelengths",
                w[0].position
            )));
        }
        if array.is_empty() {
            return Err(Error::Input(
                "radar: no virtual antenna with `across` 0 to form the azimuth array".into(),
            ));
        }
        Ok(array)
    }

    /// The angular resolution of the azimuth array in sin θ (`2 / aperture`, the aperture in
    /// half wavelengths: the spacing of the angle spectrum's first nulls).
    pub fn angle_resolution(&self) -> Result<f64> {
        let array = self.azimuth_array()?;
        let aperture = array.last().map_or(0, |e| e.position) + 1;
        Ok(2.0 / aperture as f64)
    }
}
