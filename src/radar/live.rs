//! Live radars: each radar's DCA1000 UDP packets received on its own socket and thread,
//! reassembled into frames by their byte counts (a frame's index is the bytes sent before it
//! over the frame's bytes, its time the arrival of its last packet), and the two radars'
//! frames paired by index. A frame lost on either radar pairs with nothing: the pair is a gap.
//! Memory is bounded whatever the peers send: the reassembly's window, [`QUEUE`] frames
//! between a receiver and the pairing, [`PAIR_WINDOW`] frames waiting for their partner.

use std::collections::BTreeMap;
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::capture::{decode_frame, RawFrame};
use super::description::RadarDescription;
use super::udp::{PacketCounts, PacketSource, SocketPackets, UdpFrame, UdpReader};
use crate::error::{Error, Result};

/// Frames the two receivers together may hand over ahead of the pairing; beyond, a receiver
/// stops reading its socket (whose packets the kernel then drops: a loss, reported as such).
pub const QUEUE: usize = 8;
/// Frames of one radar that may wait for the other radar's frame of the same index; the
/// oldest beyond are dropped as unpaired.
pub const PAIR_WINDOW: usize = 16;
/// How far apart the first pair's two frames may arrive by default (`raptr-infer live
/// --align-tolerance`, the C ABI's live stream).
pub const ALIGN_TOLERANCE: Duration = Duration::from_millis(25);
/// The receive buffer asked for each socket, bytes.
const RECEIVE_BUFFER: usize = 8 << 20;

/// When a receiver began a frame and when it had reassembled it (right after its last packet,
/// unless the receiver was waiting for the pairing to take its previous frame).
pub type Arrival = (Instant, Instant);

/// One radar's frame as received.
#[derive(Clone, Debug, PartialEq)]
pub struct ReceivedFrame {
    /// The frame's index in its radar's capture (bytes sent before it / frame bytes).
    pub index: u64,
    /// The frame's bytes, or `None` when packets carrying them were lost.
    pub frame: Option<Vec<u8>>,
    /// How many frames this stands for: 1, or more when lost packets swallowed whole frames.
    pub frames: u64,
    /// When the receiver began it, and when it had reassembled it ([`Arrival`]).
    pub arrived: Arrival,
}

/// Both radars' frames of one index.
#[derive(Clone, Debug, PartialEq)]
pub struct FramePair<F = RawFrame> {
    /// The frame index.
    pub index: u64,
    /// The horizontal and vertical radars' frames (their bytes, while paired).
    pub frames: [F; 2],
    /// When the earlier frame was begun, and when the later one was reassembled.
    pub arrived: Arrival,
}

/// What the radars gave: a pair, or frame indices that no pair will have.
#[derive(Clone, Debug, PartialEq)]
pub enum LiveEvent<F = RawFrame> {
    /// Both radars' frames of one index.
    Pair(FramePair<F>),
    /// Frames `first..first + count` were lost on at least one radar.
    Lost {
        /// The first lost index.
        first: u64,
        /// How many.
        count: u64,
    },
}

/// Pairs the two radars' frames by index, in increasing order. The streams are aligned at
/// their first pair: its two frames must have arrived within the tolerance of each other.
#[derive(Debug)]
pub struct FramePairer {
    /// Whole frames waiting for their partner: bytes and arrival times, by index.
    waiting: [BTreeMap<u64, (Vec<u8>, Arrival)>; 2],
    /// The index each radar's stream has reached (the next it will give).
    next: [u64; 2],
    /// The index below which every pair was given or lost.
    done: u64,
    tolerance: Duration,
    aligned: bool,
    /// Whether each radar has given a frame yet.
    started: [bool; 2],
}

impl FramePairer {
    /// A pairer whose first pair's frames must arrive within `tolerance` of each other.
    pub fn new(tolerance: Duration) -> Self {
        Self {
            waiting: [BTreeMap::new(), BTreeMap::new()],
            next: [0, 0],
            done: 0,
            tolerance,
            aligned: false,
            started: [false, false],
        }
    }

    /// Takes radar `view`'s (0 horizontal, 1 vertical) next frame; returns the pairs and gaps
    /// it completes, in index order. An error when the first pair's frames arrived further
    /// apart than the tolerance (the captures did not start together).
    pub fn push(&mut self, view: usize, frame: ReceivedFrame) -> Result<Vec<LiveEvent<Vec<u8>>>> {
        let other = 1 - view;
        self.next[view] = self.next[view].max(frame.index.saturating_add(frame.frames));
        self.started[view] = true;
        // Before the first pair, radars further apart than the pairing can wait for never
        // pair: their captures did not start together.
        let apart = self.next[view].abs_diff(self.next[other]);
        if !self.aligned && self.started[other] && apart > PAIR_WINDOW as u64 {
            return Err(Error::Input(format!(
                "the radars' frame indices are {apart} apart before their first pair (at most \
                 {PAIR_WINDOW} can wait): their captures did not start together"
            )));
        }
        let mut events = Vec::new();
        if let Some(raw) = frame.frame {
            match self.waiting[other].remove(&frame.index) {
                Some((partner, partner_arrived)) => {
                    self.lose_before(frame.index, &mut events);
                    let (first, last) = (
                        frame.arrived.0.min(partner_arrived.0),
                        frame.arrived.1.max(partner_arrived.1),
                    );
                    if !self.aligned {
                        let apart = if frame.arrived.1 > partner_arrived.1 {
                            frame.arrived.1 - partner_arrived.1
                        } else {
                            partner_arrived.1 - frame.arrived.1
                        };
                        if apart > self.tolerance {
                            return Err(Error::Input(format!(
                                "the radars' frames {} arrived {:.1} ms apart (tolerance {:.1} ms): \
                                 their captures did not start together",
                                frame.index,
                                apart.as_secs_f64() * 1e3,
                                self.tolerance.as_secs_f64() * 1e3
                            )));
                        }
                        self.aligned = true;
                    }
                    let frames = if view == 0 {
                        [raw, partner]
                    } else {
                        [partner, raw]
                    };
                    events.push(LiveEvent::Pair(FramePair {
                        index: frame.index,
                        frames,
                        arrived: (first, last),
                    }));
                    self.done = frame.index.saturating_add(1);
                }
                // The other radar passed this index without it: lost there.
                None if self.next[other] > frame.index => {}
                None => {
                    self.waiting[view].insert(frame.index, (raw, frame.arrived));
                    if self.waiting[view].len() > PAIR_WINDOW {
                        self.waiting[view].pop_first();
                    }
                }
            }
        }
        // A frame still waiting at an index the other radar has passed will pair with nothing.
        for v in 0..2 {
            let passed = self.next[1 - v];
            self.waiting[v].retain(|&i, _| i >= passed);
        }
        // Whatever neither radar can still pair is lost.
        let reached = self.next[0].min(self.next[1]);
        let pending = self.waiting.iter().flat_map(|w| w.keys()).min().copied();
        let settled = pending.map_or(reached, |p| p.min(reached));
        self.lose_before(settled, &mut events);
        Ok(events)
    }

    /// Reports the indices from `done` up to `index` as lost, dropping what waits for them.
    fn lose_before(&mut self, index: u64, events: &mut Vec<LiveEvent<Vec<u8>>>) {
        if index > self.done {
            events.push(LiveEvent::Lost {
                first: self.done,
                count: index - self.done,
            });
            self.done = index;
        }
        for w in &mut self.waiting {
            w.retain(|&i, _| i >= index);
        }
    }
}

/// What a receiver hands to the pairing.
enum Received {
    Frame(usize, ReceivedFrame),
    /// The receiver ended: its counts and gaps, or its error.
    Ended(usize, Result<RadarCounts>),
}

/// One radar's packets at the end of a run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RadarCounts {
    /// Received, duplicate, late and rejected packets.
    pub packets: PacketCounts,
    /// How many gaps lost packets left.
    pub gaps: u64,
    /// Bytes lost in those gaps.
    pub lost_bytes: u64,
    /// Datagrams dropped because a host other than the radar's sent them.
    pub foreign: u64,
    /// The last rejected packet's problem.
    pub last_rejection: Option<String>,
}

/// Both radars' receivers and the pairing of their frames.
pub struct LiveRadars {
    received: Receiver<Received>,
    pairer: FramePairer,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    ended: [Option<RadarCounts>; 2],
    queued: std::collections::VecDeque<LiveEvent<Vec<u8>>>,
    radars: [RadarDescription; 2],
}

impl LiveRadars {
    /// Receives the horizontal and vertical radars' packets (of at most `packet_bytes`) on
    /// `sockets`, the first pair's frames within `tolerance` of each other.
    pub fn spawn(
        sockets: [UdpSocket; 2],
        radars: [RadarDescription; 2],
        packet_bytes: usize,
        tolerance: Duration,
    ) -> Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let (send, received) = sync_channel(QUEUE);
        // Both readers are made before any thread starts: a failure leaves none running.
        let mut readers = Vec::new();
        for (view, (socket, radar)) in sockets.into_iter().zip(&radars).enumerate() {
            let name = ["horizontal radar", "vertical radar"][view];
            // Room for a few frames while this thread is descheduled (the kernel caps it at
            // net.core.rmem_max; the default 208 KiB holds a fifth of an IWR1843 frame).
            let _ = socket2::SockRef::from(&socket).set_recv_buffer_size(RECEIVE_BUFFER);
            let source = SocketPackets::new(socket, Arc::clone(&stop))
                .map_err(|e| Error::Input(format!("{name}: {e}")))?;
            readers.push(UdpReader::from_source(source, name, radar, packet_bytes)?.rejecting());
        }
        let mut threads = Vec::new();
        for (view, mut reader) in readers.into_iter().enumerate() {
            let send = send.clone();
            let stopping = Arc::clone(&stop);
            threads.push(std::thread::spawn(move || {
                let ended = loop {
                    // Bytes only: decoding waits for the consumer, so that this thread goes
                    // back to its socket at once.
                    match reader.next_frame_bytes() {
                        Ok(Some(frame)) => {
                            let received = received_frame(frame, &reader);
                            if send.send(Received::Frame(view, received)).is_err() {
                                return;
                            }
                        }
                        Ok(None) => break Ok(counts_of(&reader)),
                        // Stopped inside a frame: its end never came, as expected.
                        Err(_) if stopping.load(Ordering::Relaxed) => break Ok(counts_of(&reader)),
                        Err(e) => break Err(e),
                    }
                };
                let _ = send.send(Received::Ended(view, ended));
            }));
        }
        Ok(Self {
            received,
            pairer: FramePairer::new(tolerance),
            stop,
            threads,
            ended: [None, None],
            queued: Default::default(),
            radars,
        })
    }

    /// The next pair (decoded) or gap, waiting at most `timeout`; `Ok(None)` when it passed
    /// with none, or both receivers have ended ([`LiveRadars::ended`]).
    pub fn next(&mut self, timeout: Duration) -> Result<Option<LiveEvent>> {
        let now = Instant::now();
        let deadline = now
            .checked_add(timeout)
            .unwrap_or(now + Duration::from_secs(3600));
        loop {
            if let Some(event) = self.queued.pop_front() {
                return self.decoded(event).map(Some);
            }
            if self.ended.iter().all(Option::is_some) {
                return Ok(None);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            match self.received.recv_timeout(left) {
                Ok(Received::Frame(view, frame)) => {
                    let events = self.pairer.push(view, frame)?;
                    self.queued.extend(events);
                }
                Ok(Received::Ended(view, counts)) => self.end(view, counts)?,
                Err(RecvTimeoutError::Timeout) => return Ok(None),
                // Both receivers are gone without saying so (a panic): nothing more will come.
                Err(RecvTimeoutError::Disconnected) => {
                    for e in &mut self.ended {
                        e.get_or_insert_with(RadarCounts::default);
                    }
                    return Ok(None);
                }
            }
        }
    }

    /// A pair's frames decoded.
    fn decoded(&self, event: LiveEvent<Vec<u8>>) -> Result<LiveEvent> {
        Ok(match event {
            LiveEvent::Lost { first, count } => LiveEvent::Lost { first, count },
            LiveEvent::Pair(FramePair {
                index,
                frames: [hor, ver],
                arrived,
            }) => LiveEvent::Pair(FramePair {
                index,
                frames: [
                    decode_frame(&hor, &self.radars[0])?,
                    decode_frame(&ver, &self.radars[1])?,
                ],
                arrived,
            }),
        })
    }

    /// Records that receiver `view` ended: with its counts, or (ended all the same) its error.
    fn end(&mut self, view: usize, counts: Result<RadarCounts>) -> Result<()> {
        let (counts, outcome) = match counts {
            Ok(c) => (c, Ok(())),
            Err(e) => (RadarCounts::default(), Err(e)),
        };
        self.ended[view] = Some(counts);
        outcome
    }

    /// Stops the receivers (at their next poll), waits for their threads and returns each
    /// radar's counts, or the first receiver's error.
    pub fn finish(mut self) -> Result<[RadarCounts; 2]> {
        self.stop.store(true, Ordering::Relaxed);
        let mut failed = Ok(());
        while self.ended.iter().any(Option::is_none) {
            match self.received.recv() {
                Ok(Received::Ended(view, counts)) => {
                    let outcome = self.end(view, counts);
                    failed = failed.and(outcome);
                }
                Ok(Received::Frame(..)) => {}
                Err(_) => break,
            }
        }
        for thread in std::mem::take(&mut self.threads) {
            let _ = thread.join();
        }
        failed?;
        let [hor, ver] = std::mem::take(&mut self.ended);
        Ok([hor.unwrap_or_default(), ver.unwrap_or_default()])
    }

    /// Whether both receivers have ended (their sockets stopped).
    pub fn ended(&self) -> bool {
        self.ended.iter().all(Option::is_some)
    }
}

impl Drop for LiveRadars {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// A reader's frame with its index and arrival times.
fn received_frame<S: PacketSource>(
    frame: UdpFrame<Vec<u8>>,
    reader: &UdpReader<S>,
) -> ReceivedFrame {
    let now = Instant::now();
    let arrived = reader.arrivals().unwrap_or((now, now));
    match frame {
        UdpFrame::Complete(bytes) => ReceivedFrame {
            index: reader.frames_read() as u64 - 1,
            frame: Some(bytes),
            frames: 1,
            arrived,
        },
        UdpFrame::Incomplete { index, frames, .. } => ReceivedFrame {
            index: index as u64,
            frame: None,
            frames: frames as u64,
            arrived: (now, now),
        },
    }
}

/// A reader's counts at its end.
fn counts_of(reader: &UdpReader<SocketPackets>) -> RadarCounts {
    let (gaps, lost_bytes) = reader.gap_totals();
    RadarCounts {
        packets: reader.counts().clone(),
        gaps,
        lost_bytes,
        foreign: reader.source().foreign(),
        last_rejection: reader.last_rejection().map(str::to_string),
    }
}
