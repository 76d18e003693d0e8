//! Raw captures: TI DCA1000 `.bin` files (little-endian int16, both lane layouts) read frame
//! by frame (the DCA1000's UDP packets: [`super::udp`]).

use std::io::Read;
use std::path::Path;

use rustfft::num_complex::Complex32;

use super::description::{LaneLayout, RadarDescription};
use crate::error::{Error, Result};

/// One frame of complex ADC samples in `[chirp][rx][sample]` order.
#[derive(Clone, Debug, PartialEq)]
pub struct RawFrame {
    /// `chirps_per_frame * rx * adc_samples` samples.
    pub samples: Vec<Complex32>,
}

/// Decodes one frame's bytes (exactly [`RadarDescription::frame_bytes`] of them).
pub fn decode_frame(bytes: &[u8], radar: &RadarDescription) -> Result<RawFrame> {
    if bytes.len() != radar.frame_bytes() {
        return Err(Error::Input(format!(
            "a frame holds {} bytes, expected {}",
            bytes.len(),
            radar.frame_bytes()
        )));
    }
    Ok(decode_with(
        |i| i16::from_le_bytes([bytes[2 * i], bytes[2 * i + 1]]),
        radar,
    ))
}

/// Decodes one frame of int16 ADC values in the capture's order (exactly
/// [`RadarDescription::frame_bytes`] / 2 of them), as a DCA1000 sends them.
pub fn decode_adc(values: &[i16], radar: &RadarDescription) -> Result<RawFrame> {
    if values.len() * 2 != radar.frame_bytes() {
        return Err(Error::Input(format!(
            "a frame holds {} int16 values, expected {}",
            values.len(),
            radar.frame_bytes() / 2
        )));
    }
    Ok(decode_with(|i| values[i], radar))
}

/// The frame whose `i`-th int16 value in the capture's order is `value(i)`.
fn decode_with(value: impl Fn(usize) -> i16, radar: &RadarDescription) -> RawFrame {
    let value = |i: usize| f32::from(value(i));
    let (n, rx) = (radar.adc_samples, radar.rx);
    let mut samples = vec![Complex32::new(0.0, 0.0); radar.samples_per_frame()];
    match radar.lanes {
        LaneLayout::TwoLane => {
            // Per chirp and receiver, n samples as n/2 groups [I0, I1, Q0, Q1].
            for (group, pair) in samples.chunks_exact_mut(2).enumerate() {
                let v = 4 * group;
                pair[0] = Complex32::new(value(v), value(v + 2));
                pair[1] = Complex32::new(value(v + 1), value(v + 3));
            }
        }
        LaneLayout::FourLane => {
            // Per chirp, n groups [I_rx0..I_rx3, Q_rx0..Q_rx3], one sample of every receiver.
            for (chirp, out) in samples.chunks_exact_mut(rx * n).enumerate() {
                for s in 0..n {
                    let v = 8 * (chirp * n + s);
                    for r in 0..4 {
                        out[r * n + s] = Complex32::new(value(v + r), value(v + 4 + r));
                    }
                }
            }
        }
    }
    RawFrame { samples }
}

/// Encodes a frame as a DCA1000 capture stores it (the inverse of [`decode_frame`]); values
/// are rounded and saturated to int16.
pub fn encode_frame(frame: &RawFrame, radar: &RadarDescription) -> Vec<u8> {
    let (n, rx) = (radar.adc_samples, radar.rx);
    let to_i16 = |v: f32| v.round().clamp(i16::MIN as f32, i16::MAX as f32) as i16;
    let mut values = vec![0i16; 2 * frame.samples.len()];
    match radar.lanes {
        LaneLayout::TwoLane => {
            for (group, pair) in frame.samples.chunks_exact(2).enumerate() {
                let v = 4 * group;
                values[v] = to_i16(pair[0].re);
                values[v + 1] = to_i16(pair[1].re);
                values[v + 2] = to_i16(pair[0].im);
                values[v + 3] = to_i16(pair[1].im);
            }
        }
        LaneLayout::FourLane => {
            for (chirp, chirp_samples) in frame.samples.chunks_exact(rx * n).enumerate() {
                for s in 0..n {
                    let v = 8 * (chirp * n + s);
                    for r in 0..4 {
                        values[v + r] = to_i16(chirp_samples[r * n + s].re);
                        values[v + 4 + r] = to_i16(chirp_samples[r * n + s].im);
                    }
                }
            }
        }
    }
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Reads `buf.len()` bytes or up to the end; returns how many were read.
pub fn read_up_to(input: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match input.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(k) => filled += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

/// A DCA1000 `.bin` capture read one frame at a time (memory: one frame).
pub struct Dca1000Reader<R> {
    input: R,
    name: String,
    radar: RadarDescription,
    buffer: Vec<u8>,
    frames: usize,
}

impl Dca1000Reader<std::io::BufReader<std::fs::File>> {
    /// Opens a capture file.
    pub fn open(path: &Path, radar: &RadarDescription) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(Self::new(
            std::io::BufReader::new(file),
            &path.display().to_string(),
            radar,
        ))
    }
}

impl<R: Read> Dca1000Reader<R> {
    /// Reads frames of `radar` from `input`; `name` names it in errors.
    pub fn new(input: R, name: &str, radar: &RadarDescription) -> Self {
        Self {
            input,
            name: name.to_string(),
            radar: radar.clone(),
            buffer: vec![0; radar.frame_bytes()],
            frames: 0,
        }
    }

    /// The next frame; `None` at the end. A last frame shorter than a whole one is an error
    /// that says how many bytes it has.
    pub fn next_frame(&mut self) -> Result<Option<RawFrame>> {
        let got = read_up_to(&mut self.input, &mut self.buffer).map_err(|e| {
            Error::Input(format!("{}: reading frame {}: {e}", self.name, self.frames))
        })?;
        if got == 0 {
            return Ok(None);
        }
        if got < self.buffer.len() {
            return Err(Error::Input(format!(
                "{}: frame {} is truncated: {got} of {} bytes (the capture ends inside it)",
                self.name,
                self.frames,
                self.buffer.len()
            )));
        }
        self.frames += 1;
        decode_frame(&self.buffer, &self.radar).map(Some)
    }
}
