//! A whole capture file through the chain: the frames of a DCA1000 `.bin` file or of a dump of
//! its UDP packets, as heatmaps.

use std::path::Path;

use super::capture::{Dca1000Reader, RawFrame};
use super::chain::HeatmapChain;
use super::description::RadarDescription;
use super::udp::{UdpFrame, UdpReader};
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

/// Every frame of the capture at `path` through `chain`, one heatmap (row-major, on the
/// chain's grid) a frame. A frame that lost packets is an error naming it and the gaps: its
/// bytes are never filled in as data.
pub fn capture_heatmaps(
    path: &Path,
    radar: &RadarDescription,
    chain: &HeatmapChain,
    format: CaptureFormat,
) -> Result<Vec<Vec<f32>>> {
    let mut maps = Vec::new();
    let mut push = |frame: &RawFrame| -> Result<()> {
        maps.push(chain.heatmap(frame)?);
        Ok(())
    };
    match format {
        CaptureFormat::Bin => {
            let mut reader = Dca1000Reader::open(path, radar)?;
            while let Some(frame) = reader.next_frame()? {
                push(&frame)?;
            }
        }
        CaptureFormat::Udp { packet_bytes } => {
            let mut reader = UdpReader::open(path, radar, packet_bytes)?;
            while let Some(frame) = reader.next_frame()? {
                match frame {
                    UdpFrame::Complete(frame) => push(&frame)?,
                    UdpFrame::Incomplete {
                        index, lost_bytes, ..
                    } => {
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
                        return Err(Error::Input(format!(
                            "{}: frame {index} lost {lost_bytes} bytes (lost: {})",
                            path.display(),
                            gaps.join(", ")
                        )));
                    }
                }
            }
        }
    }
    Ok(maps)
}
