//! Radar front end: raw FMCW ADC frames of a TI radar (through a DCA1000) to RAPTR's heatmaps.
//!
//! - [`description`]: the radar (ADC samples, chirps, TDM-MIMO array, waveform, lane layout) and
//!   the chain's settings, from JSON;
//! - [`grid`]: the metric depth x lateral grid of each view, from a calibration's axes;
//! - [`capture`]: DCA1000 `.bin` files, frame by frame;
//! - [`datagrams`]: UDP datagrams a burst at a time (one system call for many);
//! - [`udp`]: the DCA1000's UDP packets reassembled by their byte counts (reordering within a
//!   window, duplicates dropped, loss reported), and dumps of them read frame by frame;
//! - [`chain`]: clutter removal, range, Doppler and angle FFTs, resampling onto the grid;
//! - [`file`]: a whole capture file (either format) through the chain;
//! - [`simulate`]: the beat signal of moving point reflectors, for tests and demos;
//! - [`stream`]: raw frames of both radars to the poses of each window;
//! - [`live`]: both radars' UDP packets received on sockets, their frames paired by index;
//! - [`gateway`]: live radars to a line of poses per frame pair, stale pairs skipped.

pub mod capture;
pub mod chain;
pub mod datagrams;
pub mod description;
pub mod file;
pub mod gateway;
pub mod grid;
pub mod live;
pub mod simulate;
pub mod stream;
pub mod udp;

pub use capture::{decode_adc, decode_frame, Dca1000Reader, RawFrame};
pub use chain::{HeatmapChain, PolarMap};
pub use description::{LaneLayout, Processing, RadarDescription, Window};
pub use file::{capture_heatmaps, CaptureFormat, CaptureReader};
pub use gateway::RadarGateway;
pub use grid::{Grid, View};
pub use live::{FramePair, FramePairer, LiveEvent, LiveRadars, RadarCounts, ReceivedFrame};
/// A complex sample (rustfft's `Complex<f32>`).
pub use rustfft::num_complex::Complex32;
pub use simulate::{simulate_frame, Reflector};
pub use stream::{RadarPoseStream, RadarWindow};
pub use udp::{
    PacketCounts, PacketDump, PacketGap, PacketSource, Packetizer, Reassembler, SocketPackets,
    UdpFrame, UdpReader,
};
