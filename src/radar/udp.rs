//! The DCA1000's raw UDP packets, reassembled into the capture's byte stream by their byte
//! counts: each packet is placed where its count says, packets reordered within
//! [`REORDER_WINDOW`] packets are put back in order, identical duplicates are dropped, and only
//! real loss (reported as a [`PacketGap`]) or conflicting data (an error) remain.

use std::collections::{BTreeMap, VecDeque};
use std::io::Read;
use std::net::{SocketAddr, UdpSocket};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::capture::{decode_frame, read_up_to, RawFrame};
use super::datagrams::DatagramBatch;
use super::description::RadarDescription;
use crate::error::{Error, Result};

/// Bytes of a raw DCA1000 UDP packet's header: a 4-byte sequence number and a 6-byte count of
/// the bytes sent before this packet, both little-endian.
pub const UDP_HEADER_BYTES: usize = 10;
/// The DCA1000's default packet: the header and 1456 data bytes.
pub const UDP_PACKET_BYTES: usize = UDP_HEADER_BYTES + 1456;
/// How many packets may arrive ahead of a missing one before it is declared lost: a packet
/// that arrives later than this many others sent after it is late (dropped, its bytes already
/// reported lost). Also how many delivered packets are remembered to recognise duplicates.
pub const REORDER_WINDOW: usize = 64;

/// Gaps a reassembler remembers at least (the most recent); older ones are only counted.
pub const KEPT_GAPS: usize = 1024;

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

/// One received packet.
#[derive(Clone, Debug, PartialEq, Eq)]
struct Packet {
    sequence: u32,
    /// Stream bytes sent before this packet.
    count: u64,
    data: Vec<u8>,
}

impl Packet {
    fn end(&self) -> u64 {
        self.count + self.data.len() as u64
    }
}

/// A piece of the reassembled stream, in stream order.
#[derive(Debug)]
enum Chunk {
    /// Bytes that arrived, from `.1` on.
    Data(Vec<u8>, usize),
    /// This many bytes were lost.
    Lost(u64),
}

/// What the packets said so far beyond their data.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PacketCounts {
    /// Packets received.
    pub received: u64,
    /// Identical copies of a packet already received, dropped.
    pub duplicates: u64,
    /// Packets that arrived after their bytes had been declared lost, dropped.
    pub late: u64,
    /// Packets that conflicted with the stream (see [`Reassembler::push`]), dropped by a
    /// reader that rejects bad packets instead of failing ([`UdpReader::rejecting`]).
    pub rejected: u64,
}

/// Puts packets back into the capture's byte stream by their byte counts. Memory is bounded:
/// at most [`REORDER_WINDOW`] packets wait for a missing one, and as many are remembered.
#[derive(Debug)]
pub struct Reassembler {
    /// The largest data a packet may carry.
    capacity: usize,
    /// Packets received ahead of the stream's end, by byte count.
    waiting: BTreeMap<u64, Packet>,
    /// The last packets placed in the stream, to recognise duplicates.
    recent: VecDeque<Packet>,
    /// Stream bytes placed (received or declared lost).
    placed: u64,
    /// The sequence number of the last packet placed (0 before any).
    last_sequence: u32,
    stream: VecDeque<Chunk>,
    /// The most recent gaps (at most `2 * KEPT_GAPS`), and all gaps' count and bytes.
    gaps: Vec<PacketGap>,
    gap_totals: (u64, u64),
    counts: PacketCounts,
}

impl Reassembler {
    /// A reassembler of packets of at most `packet_bytes` (header and data), e.g.
    /// [`UDP_PACKET_BYTES`].
    pub fn new(packet_bytes: usize) -> Result<Self> {
        if !(UDP_HEADER_BYTES < packet_bytes && packet_bytes <= 65536) {
            return Err(Error::Input(format!(
                "a UDP packet of {packet_bytes} bytes cannot hold the {UDP_HEADER_BYTES}-byte header and data"
            )));
        }
        Ok(Self {
            capacity: packet_bytes - UDP_HEADER_BYTES,
            waiting: BTreeMap::new(),
            recent: VecDeque::new(),
            placed: 0,
            last_sequence: 0,
            stream: VecDeque::new(),
            gaps: Vec::new(),
            gap_totals: (0, 0),
            counts: PacketCounts::default(),
        })
    }

    /// The gaps found so far: the most recent ones, at least [`KEPT_GAPS`] of them (a live
    /// stream's loss must not grow memory).
    pub fn gaps(&self) -> &[PacketGap] {
        &self.gaps
    }

    /// How many gaps there were in all, and how many bytes they lost.
    pub fn gap_totals(&self) -> (u64, u64) {
        self.gap_totals
    }

    /// What the packets said so far: received, duplicates, late ones.
    pub fn counts(&self) -> &PacketCounts {
        &self.counts
    }

    /// Takes one packet (its header and data). An error names what conflicts: a packet of
    /// more than the packet size, data that differs from a packet already received for the same
    /// bytes, or sequence numbers and byte counts that disagree.
    pub fn push(&mut self, packet: &[u8]) -> Result<()> {
        self.counts.received += 1;
        let fail = |m: String| Err(Error::Input(m));
        if packet.len() <= UDP_HEADER_BYTES {
            return fail(format!(
                "{} bytes, shorter than a packet's header",
                packet.len()
            ));
        }
        if packet.len() - UDP_HEADER_BYTES > self.capacity {
            return fail(format!(
                "{} data bytes, more than a packet of {} carries",
                packet.len() - UDP_HEADER_BYTES,
                self.capacity
            ));
        }
        let p = packet;
        let new = Packet {
            sequence: u32::from_le_bytes([p[0], p[1], p[2], p[3]]),
            count: u64::from_le_bytes([p[4], p[5], p[6], p[7], p[8], p[9], 0, 0]),
            data: p[UDP_HEADER_BYTES..].to_vec(),
        };
        let conflict = |other: &Packet, why: &str| {
            fail(format!(
                "sequence {} (bytes {}..{}) {why} sequence {} (bytes {}..{})",
                new.sequence,
                new.count,
                new.end(),
                other.sequence,
                other.count,
                other.end()
            ))
        };
        let same = |other: &Packet| other.count == new.count && other.end() == new.end();
        // A copy of what was already placed, or a packet too late for the window.
        if new.count < self.placed {
            for r in &self.recent {
                if *r == new {
                    self.counts.duplicates += 1;
                    return Ok(());
                }
                if r.count < new.end() && new.count < r.end() || r.sequence == new.sequence {
                    return conflict(r, "differs from the data already received as");
                }
            }
            if new.end() > self.placed {
                return fail(format!(
                    "sequence {} (bytes {}..{}) overlaps bytes already placed (up to {})",
                    new.sequence,
                    new.count,
                    new.end(),
                    self.placed
                ));
            }
            self.counts.late += 1;
            return Ok(());
        }
        if new.sequence <= self.last_sequence {
            return fail(format!(
                "sequence {} with byte count {} comes after sequence {} at byte {}: its sequence \
                 number is older than data already placed",
                new.sequence, new.count, self.last_sequence, self.placed
            ));
        }
        // The bytes between the stream's end and this packet must fit the sequence numbers
        // between: a byte count that jumps further is hostile or corrupt.
        let missing_packets = u64::from(new.sequence) - u64::from(self.last_sequence) - 1;
        let missing_bytes = new.count - self.placed;
        if missing_bytes > missing_packets * self.capacity as u64 {
            return fail(format!(
                "byte count {} is {missing_bytes} bytes past the data placed before it, more \
                 than its {missing_packets} missing packets can hold",
                new.count
            ));
        }
        if let Some(before) = self.waiting.range(..=new.count).next_back().map(|(_, p)| p) {
            if *before == new {
                self.counts.duplicates += 1;
                return Ok(());
            }
            if same(before) || before.end() > new.count || before.sequence >= new.sequence {
                return conflict(before, "conflicts with");
            }
        }
        if let Some((_, after)) = self.waiting.range(new.count + 1..).next() {
            if new.end() > after.count || new.sequence >= after.sequence {
                return conflict(after, "conflicts with");
            }
        }
        self.waiting.insert(new.count, new);
        self.place(false)
    }

    /// Declares lost whatever is still missing before the packets that arrived: the capture
    /// has ended.
    pub fn finish(&mut self) -> Result<()> {
        self.place(true)
    }

    /// Places the waiting packets that continue the stream; declares the bytes before the
    /// first waiting one lost when the window is full or `all`.
    fn place(&mut self, all: bool) -> Result<()> {
        let mut waiting = self.waiting.len();
        while let Some(entry) = self.waiting.first_entry() {
            let first = entry.get();
            if first.count > self.placed {
                if !all && waiting <= REORDER_WINDOW {
                    return Ok(());
                }
                // `push` checked the byte count against the sequence numbers on arrival; the
                // ordering checks keep this packet's sequence above every placed one.
                let missing_bytes = first.count - self.placed;
                let missing_packets = first.sequence - self.last_sequence - 1;
                self.gap_totals.0 += 1;
                self.gap_totals.1 += missing_bytes;
                if self.gaps.len() >= 2 * KEPT_GAPS {
                    self.gaps.drain(..KEPT_GAPS);
                }
                self.gaps.push(PacketGap {
                    after_sequence: self.last_sequence,
                    missing_packets,
                    missing_bytes,
                });
                self.stream.push_back(Chunk::Lost(missing_bytes));
                self.placed = first.count;
            }
            let packet = entry.remove();
            waiting -= 1;
            self.placed = packet.end();
            self.last_sequence = packet.sequence;
            self.stream.push_back(Chunk::Data(packet.data.clone(), 0));
            self.recent.push_back(packet);
            if self.recent.len() > REORDER_WINDOW {
                self.recent.pop_front();
            }
        }
        Ok(())
    }

    /// Whether placed bytes wait to be read.
    fn has_bytes(&self) -> bool {
        !self.stream.is_empty()
    }

    /// Takes up to `frame_bytes - filled` placed bytes into `frame[filled..]`, or the lost
    /// bytes among them; returns `(bytes taken, of which lost)`.
    fn take(&mut self, frame: &mut [u8], filled: usize) -> (usize, usize) {
        let want = frame.len() - filled;
        match self.stream.front_mut() {
            None => (0, 0),
            Some(Chunk::Lost(n)) => {
                let skip = (*n).min(want as u64) as usize;
                *n -= skip as u64;
                if *n == 0 {
                    self.stream.pop_front();
                }
                (skip, skip)
            }
            Some(Chunk::Data(data, start)) => {
                let take = (data.len() - *start).min(want);
                frame[filled..filled + take].copy_from_slice(&data[*start..*start + take]);
                *start += take;
                if *start == data.len() {
                    self.stream.pop_front();
                }
                (take, 0)
            }
        }
    }

    /// At a frame's start: when at least `frame_bytes` lost bytes come next, takes the whole
    /// frames they cover and returns how many.
    fn take_lost_frames(&mut self, frame_bytes: u64) -> u64 {
        match self.stream.front_mut() {
            Some(Chunk::Lost(n)) if *n >= frame_bytes => {
                let frames = *n / frame_bytes;
                *n -= frames * frame_bytes;
                if *n == 0 {
                    self.stream.pop_front();
                }
                frames
            }
            _ => 0,
        }
    }
}

/// One frame of a UDP capture: decoded (`RawFrame`), or its bytes (`Vec<u8>`, from
/// [`UdpReader::next_frame_bytes`]).
#[derive(Clone, Debug, PartialEq)]
pub enum UdpFrame<F = RawFrame> {
    /// Every byte arrived.
    Complete(F),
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

/// Cuts a capture's bytes into DCA1000 packets as the DCA1000 sends them: sequence numbers
/// from 1, byte counts from 0, every packet full but the last (for replays and tests).
#[derive(Clone, Debug)]
pub struct Packetizer {
    data: usize,
    sequence: u32,
    sent: u64,
}

impl Packetizer {
    /// Packets of `packet_bytes` (header and data) at most.
    pub fn new(packet_bytes: usize) -> Result<Self> {
        Reassembler::new(packet_bytes)?;
        Ok(Self {
            data: packet_bytes - UDP_HEADER_BYTES,
            sequence: 0,
            sent: 0,
        })
    }

    /// The packets carrying `bytes`, the next part of the capture.
    pub fn packets(&mut self, bytes: &[u8]) -> Vec<Vec<u8>> {
        bytes
            .chunks(self.data)
            .map(|chunk| {
                self.sequence = self.sequence.wrapping_add(1);
                let mut packet = Vec::with_capacity(UDP_HEADER_BYTES + chunk.len());
                packet.extend_from_slice(&self.sequence.to_le_bytes());
                packet.extend_from_slice(&self.sent.to_le_bytes()[..6]);
                packet.extend_from_slice(chunk);
                self.sent += chunk.len() as u64;
                packet
            })
            .collect()
    }
}

/// Where a [`UdpReader`] takes its packets from.
pub trait PacketSource {
    /// Reads the next packet into `buf`, which holds one byte more than the largest packet (so
    /// that a longer one shows); its length, or `None` at the end.
    fn next_packet(&mut self, buf: &mut [u8]) -> std::io::Result<Option<usize>>;
}

/// A dump of packets back to back, every one the largest packet's length but the last.
#[derive(Debug)]
pub struct PacketDump<R>(pub R);

impl<R: Read> PacketSource for PacketDump<R> {
    fn next_packet(&mut self, buf: &mut [u8]) -> std::io::Result<Option<usize>> {
        let packet = buf.len().saturating_sub(1);
        let got = read_up_to(&mut self.0, &mut buf[..packet])?;
        Ok((got > 0).then_some(got))
    }
}

/// A bound UDP socket, one datagram a packet, from one sender: the first host and port that
/// sends to it is the radar's DCA1000, and datagrams from any other are dropped (counted in
/// [`SocketPackets::foreign`]). The socket is read without blocking: while it is empty, the
/// source sleeps [`SocketPackets::POLL`] between looks (one wake-up per look, however many
/// packets queued meanwhile, instead of one per packet), and it ends once `stop` is set.
#[derive(Debug)]
pub struct SocketPackets {
    socket: UdpSocket,
    stop: Arc<AtomicBool>,
    sender: Option<SocketAddr>,
    foreign: u64,
    /// Datagrams read a batch at a time, each cut to the first read's buffer.
    batch: Option<DatagramBatch>,
}

impl SocketPackets {
    /// How long the source sleeps while its socket is empty: about how much a frame's arrival
    /// time can lag its last packet (the sleep's own slack aside).
    pub const POLL: Duration = Duration::from_millis(1);

    /// Packets of `socket` (made non-blocking) until `stop` is set.
    pub fn new(socket: UdpSocket, stop: Arc<AtomicBool>) -> std::io::Result<Self> {
        socket.set_nonblocking(true)?;
        Ok(Self {
            socket,
            stop,
            sender: None,
            foreign: 0,
            batch: None,
        })
    }

    /// Datagrams dropped because another host sent them.
    pub fn foreign(&self) -> u64 {
        self.foreign
    }
}

impl PacketSource for SocketPackets {
    fn next_packet(&mut self, buf: &mut [u8]) -> std::io::Result<Option<usize>> {
        loop {
            // Before every read: a peer that never stops sending must not keep it running.
            if self.stop.load(Ordering::Relaxed) {
                return Ok(None);
            }
            let batch = self
                .batch
                .get_or_insert_with(|| DatagramBatch::new(buf.len()));
            match batch.next(&self.socket)? {
                Some((datagram, from)) if *self.sender.get_or_insert(from) == from => {
                    let n = datagram.len().min(buf.len());
                    buf[..n].copy_from_slice(&datagram[..n]);
                    return Ok(Some(n));
                }
                Some(_) => self.foreign += 1,
                None => std::thread::sleep(Self::POLL),
            }
        }
    }
}

/// Raw DCA1000 UDP packets (each its header and data) from a [`PacketSource`] (a dump file, or
/// a socket), reassembled into frames by a [`Reassembler`]. Lost packets are recorded as
/// [`PacketGap`]s and spoil only the frames they touch.
pub struct UdpReader<S> {
    input: S,
    name: String,
    radar: RadarDescription,
    packet: Vec<u8>,
    reassembler: Reassembler,
    frames: usize,
    ended: bool,
    /// Drop (and count) packets that conflict with the stream instead of failing.
    rejecting: bool,
    /// The last rejected packet's problem.
    last_rejection: Option<String>,
    /// When the last frame's first bytes and its last packet arrived.
    arrivals: Option<(Instant, Instant)>,
}

impl UdpReader<PacketDump<std::io::BufReader<std::fs::File>>> {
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

impl<R: Read> UdpReader<PacketDump<R>> {
    /// Reads a dump of packets of `packet_bytes` from `input`; `name` names it in errors.
    pub fn new(
        input: R,
        name: &str,
        radar: &RadarDescription,
        packet_bytes: usize,
    ) -> Result<Self> {
        Self::from_source(PacketDump(input), name, radar, packet_bytes)
    }
}

impl<S: PacketSource> UdpReader<S> {
    /// Reads packets of at most `packet_bytes` from `input`; `name` names it in errors.
    pub fn from_source(
        input: S,
        name: &str,
        radar: &RadarDescription,
        packet_bytes: usize,
    ) -> Result<Self> {
        Ok(Self {
            input,
            name: name.to_string(),
            radar: radar.clone(),
            packet: vec![0; packet_bytes + 1],
            reassembler: Reassembler::new(packet_bytes)?,
            frames: 0,
            ended: false,
            rejecting: false,
            last_rejection: None,
            arrivals: None,
        })
    }

    /// This reader drops a packet that conflicts with the stream (counted in
    /// [`PacketCounts::rejected`]) instead of failing: for a live socket, where any host may
    /// send anything.
    pub fn rejecting(mut self) -> Self {
        self.rejecting = true;
        self
    }

    /// The last rejected packet's problem, if any.
    pub fn last_rejection(&self) -> Option<&str> {
        self.last_rejection.as_deref()
    }

    /// For the frame [`UdpReader::next_frame`] last returned: when this reader began it (its
    /// first bytes were placed then or earlier) and when it had it whole (right after the
    /// packet that completed it arrived).
    pub fn arrivals(&self) -> Option<(Instant, Instant)> {
        self.arrivals
    }

    /// The gaps found so far.
    pub fn gaps(&self) -> &[PacketGap] {
        self.reassembler.gaps()
    }

    /// Frames read so far (whole or not).
    pub fn frames_read(&self) -> usize {
        self.frames
    }

    /// How many gaps there were in all, and how many bytes they lost.
    pub fn gap_totals(&self) -> (u64, u64) {
        self.reassembler.gap_totals()
    }

    /// Where the packets come from.
    pub fn source(&self) -> &S {
        &self.input
    }

    /// What the packets said so far: received, duplicates, late ones.
    pub fn counts(&self) -> &PacketCounts {
        self.reassembler.counts()
    }

    /// Reads packets until placed bytes wait; `false` when the dump has no more.
    fn fill(&mut self) -> Result<bool> {
        while !self.reassembler.has_bytes() {
            if self.ended {
                return Ok(false);
            }
            let got = self
                .input
                .next_packet(&mut self.packet)
                .map_err(|e| Error::Input(format!("{}: {e}", self.name)))?;
            let Some(got) = got else {
                self.ended = true;
                self.reassembler.finish()?;
                continue;
            };
            let packets = self.reassembler.counts().received + 1;
            match self.reassembler.push(&self.packet[..got]) {
                Ok(()) => {}
                Err(Error::Input(m)) if self.rejecting => {
                    self.reassembler.counts.rejected += 1;
                    self.last_rejection = Some(format!("{}: packet {packets}: {m}", self.name));
                }
                Err(Error::Input(m)) => {
                    return Err(Error::Input(format!(
                        "{}: packet {packets} of the dump: {m}",
                        self.name
                    )))
                }
                Err(other) => return Err(other),
            }
        }
        Ok(true)
    }

    /// The next frame: complete, or incomplete with its lost byte count; `None` at the end. A
    /// last frame that the capture ends inside is an error saying how many bytes it has.
    pub fn next_frame(&mut self) -> Result<Option<UdpFrame>> {
        Ok(match self.next_frame_bytes()? {
            None => None,
            Some(UdpFrame::Complete(bytes)) => {
                Some(UdpFrame::Complete(decode_frame(&bytes, &self.radar)?))
            }
            Some(UdpFrame::Incomplete {
                index,
                frames,
                lost_bytes,
            }) => Some(UdpFrame::Incomplete {
                index,
                frames,
                lost_bytes,
            }),
        })
    }

    /// [`UdpReader::next_frame`] with the frame's bytes, not decoded (for a reader that must
    /// go back to its socket at once).
    pub fn next_frame_bytes(&mut self) -> Result<Option<UdpFrame<Vec<u8>>>> {
        let frame_bytes = self.radar.frame_bytes();
        if !self.fill()? {
            return Ok(None);
        }
        let first = Instant::now();
        let swallowed = self.reassembler.take_lost_frames(frame_bytes as u64);
        if swallowed > 0 {
            // A gap that swallowed whole frames: one entry for all of them.
            let index = self.frames;
            self.frames += swallowed as usize;
            return Ok(Some(UdpFrame::Incomplete {
                index,
                frames: swallowed as usize,
                lost_bytes: swallowed * frame_bytes as u64,
            }));
        }
        let mut frame = vec![0u8; frame_bytes];
        let (mut filled, mut lost) = (0, 0);
        while filled < frame_bytes && self.fill()? {
            let (took, of_them_lost) = self.reassembler.take(&mut frame, filled);
            filled += took;
            lost += of_them_lost;
        }
        let index = self.frames;
        if filled < frame_bytes {
            return Err(Error::Input(format!(
                "{}: frame {index} is truncated: {filled} of {frame_bytes} bytes (the capture ends inside it)",
                self.name
            )));
        }
        self.frames += 1;
        self.arrivals = Some((first, Instant::now()));
        if lost > 0 {
            return Ok(Some(UdpFrame::Incomplete {
                index,
                frames: 1,
                lost_bytes: lost as u64,
            }));
        }
        Ok(Some(UdpFrame::Complete(frame)))
    }
}
