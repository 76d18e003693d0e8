//! Raw captures: TI DCA1000 `.bin` files (little-endian int16, both lane layouts) read frame
//! by frame, and dumps of the DCA1000's raw UDP packets reassembled by their byte counts with
//! every lost packet reported.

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
    let value = |i: usize| i16::from_le_bytes([bytes[2 * i], bytes[2 * i + 1]]) as f32;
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
    Ok(RawFrame { samples })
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
fn read_up_to(input: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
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

/// Bytes of a raw DCA1000 UDP packet's header: a 4-byte sequence number and a 6-byte count of
/// the bytes sent before this packet, both little-endian.
pub const UDP_HEADER_BYTES: usize = 10;
/// The DCA1000's default packet: the header and 1456 data bytes.
pub const UDP_PACKET_BYTES: usize = UDP_HEADER_BYTES + 1456;

/// Packets that never arrived.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PacketGap {
    /// The sequence number of the last packet before the gap (0: the capture's start).
    pub after_sequence: u32,
    /// How many sequence numbers are missing.
    pub missing_packets: u32,
    /// How many data bytes are missing.
    pub missing_bytes: u64,
}

/// One frame of a UDP capture.
#[derive(Clone, Debug, PartialEq)]
pub enum UdpFrame {
    /// Every byte arrived.
    Complete(RawFrame),
    /// Packets carrying some of its bytes were lost.
    Incomplete {
        /// Frame index in the capture.
        index: usize,
        /// How many consecutive frames this stands for: 1, or more when a gap swallowed whole
        /// frames.
        frames: usize,
        /// How many of their bytes are missing.
        lost_bytes: u64,
    },
}

/// A dump of raw DCA1000 UDP packets (each its header and data, back to back, every packet
/// `packet_bytes` long but the capture's last), reassembled into frames by the packets' byte
/// counts. Lost packets are recorded as [`PacketGap`]s and spoil only the frames they touch.
pub struct UdpReader<R> {
    input: R,
    name: String,
    radar: RadarDescription,
    packet: Vec<u8>,
    /// Data of the current packet not yet handed to a frame.
    pending: std::ops::Range<usize>,
    /// Stream bytes accounted for (received or lost).
    offset: u64,
    last_sequence: u32,
    /// Missing stream bytes still to account for before the pending data.
    missing: u64,
    gaps: Vec<PacketGap>,
    /// Packets read so far.
    packets: u64,
    frames: usize,
    ended: bool,
}

impl UdpReader<std::io::BufReader<std::fs::File>> {
    /// Opens a dump of packets of `packet_bytes` (e.g. [`UDP_PACKET_BYTES`]).
    pub fn open(path: &Path, radar: &RadarDescription, packet_bytes: usize) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::new(
            std::io::BufReader::new(file),
            &path.display().to_string(),
            radar,
            packet_bytes,
        )
    }
}

impl<R: Read> UdpReader<R> {
    /// Reads packets of `packet_bytes` from `input`; `name` names it in errors.
    pub fn new(
        input: R,
        name: &str,
        radar: &RadarDescription,
        packet_bytes: usize,
    ) -> Result<Self> {
        if !(UDP_HEADER_BYTES < packet_bytes && packet_bytes <= 65536) {
            return Err(Error::Input(format!(
                "a UDP packet of {packet_bytes} bytes cannot hold the {UDP_HEADER_BYTES}-byte header and data"
            )));
        }
        Ok(Self {
            input,
            name: name.to_string(),
            radar: radar.clone(),
            packet: vec![0; packet_bytes],
            pending: 0..0,
            offset: 0,
            last_sequence: 0,
            missing: 0,
            gaps: Vec::new(),
            packets: 0,
            frames: 0,
            ended: false,
        })
    }

    /// The gaps found so far.
    pub fn gaps(&self) -> &[PacketGap] {
        &self.gaps
    }

    /// Reads the next packet into `pending`, recording a gap before it; `false` at the end.
    fn next_packet(&mut self) -> Result<bool> {
        let got = read_up_to(&mut self.input, &mut self.packet)
            .map_err(|e| Error::Input(format!("{}: {e}", self.name)))?;
        if got == 0 {
            return Ok(false);
        }
        self.packets += 1;
        let what = |m: String| {
            Error::Input(format!(
                "{}: packet {} of the dump: {m}",
                self.name, self.packets
            ))
        };
        if got <= UDP_HEADER_BYTES {
            return Err(what(format!("{got} bytes, shorter than its header")));
        }
        let p = &self.packet;
        let sequence = u32::from_le_bytes([p[0], p[1], p[2], p[3]]);
        let count = u64::from_le_bytes([p[4], p[5], p[6], p[7], p[8], p[9], 0, 0]);
        let expected = self.offset + self.missing;
        if sequence <= self.last_sequence || count < expected {
            return Err(what(format!(
                "sequence {sequence} with byte count {count} comes after sequence {} at byte {expected}: \
                 packets out of order or repeated",
                self.last_sequence
            )));
        }
        let lost_packets = u64::from(sequence - self.last_sequence - 1);
        let capacity = (self.packet.len() - UDP_HEADER_BYTES) as u64;
        if count - expected > lost_packets * capacity {
            return Err(what(format!(
                "byte count {count} is {} bytes past the previous packet's data, more than its \
                 {lost_packets} missing packets can hold",
                count - expected
            )));
        }
        if count > expected || lost_packets > 0 {
            self.gaps.push(PacketGap {
                after_sequence: self.last_sequence,
                missing_packets: sequence - self.last_sequence - 1,
                missing_bytes: count - expected,
            });
            self.missing += count - expected;
        }
        self.last_sequence = sequence;
        self.pending = UDP_HEADER_BYTES..got;
        Ok(true)
    }

    /// The next frame: complete, or incomplete with its lost byte count; `None` at the end. A
    /// last frame that the capture ends inside is an error saying how many bytes it has.
    pub fn next_frame(&mut self) -> Result<Option<UdpFrame>> {
        let frame_bytes = self.radar.frame_bytes();
        if self.missing >= frame_bytes as u64 {
            // A gap that swallowed whole frames: one entry for all of them.
            let frames = self.missing / frame_bytes as u64;
            let lost_bytes = frames * frame_bytes as u64;
            self.missing -= lost_bytes;
            self.offset += lost_bytes;
            let index = self.frames;
            self.frames += frames as usize;
            return Ok(Some(UdpFrame::Incomplete {
                index,
                frames: frames as usize,
                lost_bytes,
            }));
        }
        let mut frame = vec![0u8; frame_bytes];
        let (mut filled, mut lost) = (0, 0);
        while filled < frame_bytes {
            if self.missing > 0 {
                let skip = (self.missing as usize).min(frame_bytes - filled);
                self.missing -= skip as u64;
                self.offset += skip as u64;
                filled += skip;
                lost += skip;
                continue;
            }
            if self.pending.is_empty() {
                if self.ended || !self.next_packet()? {
                    self.ended = true;
                    break;
                }
                continue;
            }
            let take = self.pending.len().min(frame_bytes - filled);
            let start = self.pending.start;
            frame[filled..filled + take].copy_from_slice(&self.packet[start..start + take]);
            self.pending.start += take;
            self.offset += take as u64;
            filled += take;
        }
        if filled == 0 {
            return Ok(None);
        }
        let index = self.frames;
        if filled < frame_bytes {
            return Err(Error::Input(format!(
                "{}: frame {index} is truncated: {filled} of {frame_bytes} bytes (the capture ends inside it)",
                self.name
            )));
        }
        self.frames += 1;
        if lost > 0 {
            return Ok(Some(UdpFrame::Incomplete {
                index,
                frames: 1,
                lost_bytes: lost as u64,
            }));
        }
        Ok(Some(UdpFrame::Complete(decode_frame(&frame, &self.radar)?)))
    }
}
