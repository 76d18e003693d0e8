//! A whole capture file through the chain: the frames of a DCA1000 `.bin` file or of a dump of
//! its UDP packets, as heatmaps.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use super::capture::{Dca1000Reader, RawFrame};
use super::chain::HeatmapChain;
use super::description::RadarDescription;
use super::udp::{PacketDump, UdpFrame, UdpReader};
use crate::error::{Error, Result};

/// How a capture file stores its frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CaptureFormat {
    /// The DCA1000's `.bin` file: frames of int16 I/Q back to back.
    Bin,
    /// Raw UDP packets as the DCA1000 sends them (sequence number, byte count, data), back to
    /// back, each of `packet_bytes` (header included) but the last of a burst.
    Udp {
        /// Bytes of one packet, header included ([`super::udp::UDP_PACKET_BYTES`]).
        packet_bytes: usize,
    },
}

/// A capture file of either format read one whole frame at a time (memory: one frame). A UDP
/// frame that lost packets is an error naming it and the gaps: its bytes are never filled in
/// as data.
pub enum CaptureReader {
    /// A DCA1000 `.bin` file.
    Bin(Box<Dca1000Reader<BufReader<File>>>),
    /// A dump of UDP packets, with its path for errors.
    Udp(Box<UdpReader<PacketDump<BufReader<File>>>>, PathBuf),
}

impl CaptureReader {
    /// Opens the capture at `path` of `radar`'s frames in `format`.
    pub fn open(path: &Path, radar: &RadarDescription, format: CaptureFormat) -> Result<Self> {
        Ok(match format {
            CaptureFormat::Bin => Self::Bin(Box::new(Dca1000Reader::open(path, radar)?)),
            CaptureFormat::Udp { packet_bytes } => Self::Udp(
                Box::new(UdpReader::open(path, radar, packet_bytes)?),
                path.to_path_buf(),
            ),
        })
    }

    /// The next frame; `None` at the end.
    pub fn next_frame(&mut self) -> Result<Option<RawFrame>> {
        match self {
            Self::Bin(reader) => reader.next_frame(),
            Self::Udp(reader, path) => match reader.next_frame()? {
                None => Ok(None),
                Some(UdpFrame::Complete(frame)) => Ok(Some(frame)),
                Some(UdpFrame::Incomplete {
                    index, lost_bytes, ..
                }) => {
                    let gaps: Vec<String> = reader
                        .gaps()
                        .iter()
                        .map(|g| {
                            format!(
                                "{} packets after sequence {}",
                                g.missing_packets, g.after_sequence
                            )
                        })
                        .collect();
                    Err(Error::Input(format!(
                        "{}: frame {index} lost {lost_bytes} bytes (lost: {})",
                        path.display(),
                        gaps.join(", ")
                    )))
                }
            },
        }
    }
}

/// Every frame of the capture at `path` through `chain`, one heatmap (row-major, on the
/// chain's grid) a frame ([`CaptureReader`]'s frames: a UDP frame that lost packets is an
/// error).
pub fn capture_heatmaps(
    path: &Path,
    radar: &RadarDescription,
    chain: &HeatmapChain,
    format: CaptureFormat,
) -> Result<Vec<Vec<f32>>> {
    let mut reader = CaptureReader::open(path, radar, format)?;
    let mut maps = Vec::new();
    while let Some(frame) = reader.next_frame()? {
        maps.push(chain.heatmap(&frame)?);
    }
    Ok(maps)
}
