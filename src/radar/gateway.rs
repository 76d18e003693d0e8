//! A radar gateway: both radars' live packets to a line per frame pair. The receivers and the
//! pairing of [`LiveRadars`], each pair's chains on a thread of their own (so that the chains of
//! the next frames run while the model runs on this one), then the window of a
//! [`RadarPoseStream`]; when the model falls behind, pairs that queued up meanwhile enter the
//! window without inference and only the newest is inferred, as `raptr-infer stream` does. The
//! binary's `live` command and the C ABI's live stream both run on it.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::chain::HeatmapChain;
use super::live::{Arrival, LiveEvent, LiveRadars, RadarCounts};
use super::stream::RadarPoseStream;
use crate::error::{Error, Result};
use crate::report::{StageTimes, StreamLine};

/// Chained pairs that may wait for the model; beyond, the chain thread waits, and the
/// receivers' queue behind it fills.
pub const CHAINED: usize = 8;
/// How often the chain thread looks at its stop flag while no pair comes.
const TICK: Duration = Duration::from_millis(20);

/// What the chain thread hands on.
enum Chained {
    /// A pair's heatmaps, when its frames arrived, and its chains' time.
    Pair {
        index: u64,
        maps: [Vec<f32>; 2],
        arrived: Arrival,
        chain: Duration,
    },
    /// Frames lost on either radar.
    Lost { first: u64, count: u64 },
    /// The radars or a chain failed (the gateway reports it; its caller may go on).
    Failed(Error),
}

/// Live radars to poses: a [`StreamLine`] per frame pair (inferred, or skipped as stale) and per
/// run of frames lost on either radar.
pub struct RadarGateway {
    stream: RadarPoseStream,
    every_frame: bool,
    /// Chained events not yet turned into lines.
    pending: VecDeque<Chained>,
    chained: Receiver<Chained>,
    stop: Arc<AtomicBool>,
    chainer: Option<JoinHandle<Result<[RadarCounts; 2]>>>,
    ended: bool,
}

impl RadarGateway {
    /// A gateway running the pairs of `radios` through `stream`'s chains (on a thread of
    /// their own, one worker) and window; `every_frame` infers every pair's window, however
    /// far behind.
    pub fn new(radios: LiveRadars, stream: RadarPoseStream, every_frame: bool) -> Result<Self> {
        let chains = stream.chains().clone();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(|_| "raptr-chain".into())
            .build()
            .map_err(|e| Error::Options(format!("the chain thread: {e}")))?;
        let (send, chained) = sync_channel(CHAINED);
        let stop = Arc::new(AtomicBool::new(false));
        let stopping = Arc::clone(&stop);
        let chainer = std::thread::Builder::new()
            .name("raptr-gateway".into())
            .spawn(move || pool.install(|| chain_pairs(radios, &chains, &send, &stopping)))
            .map_err(|e| Error::Options(format!("the chain thread: {e}")))?;
        Ok(Self {
            stream,
            every_frame,
            pending: VecDeque::new(),
            chained,
            stop,
            chainer: Some(chainer),
            ended: false,
        })
    }

    /// The next line, waiting at most `timeout` for the radars; `Ok(None)` when it passed with
    /// none, or both receivers have ended ([`RadarGateway::ended`]: the chain thread is gone).
    pub fn next(&mut self, timeout: Duration) -> Result<Option<StreamLine>> {
        if self.pending.is_empty() && !self.ended {
            match self.chained.recv_timeout(timeout) {
                Ok(event) => self.pending.push_back(event),
                Err(RecvTimeoutError::Timeout) => return Ok(None),
                Err(RecvTimeoutError::Disconnected) => self.ended = true,
            }
        }
        if !self.every_frame {
            // Whatever else is ready decides whether this pair is stale (a channel's worth at
            // a time: at most twice [`CHAINED`] pairs wait here and there).
            let room = CHAINED.saturating_sub(self.pending.len());
            self.pending.extend(self.chained.try_iter().take(room));
        }
        let Some(event) = self.pending.pop_front() else {
            return Ok(None);
        };
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        Ok(Some(match event {
            Chained::Failed(e) => return Err(e),
            Chained::Lost { first, count } => StreamLine {
                frame_id: first,
                lost_frames: Some(count),
                ..StreamLine::default()
            },
            Chained::Pair {
                index,
                maps,
                arrived,
                chain,
            } => {
                let reassembly = ms(arrived.1 - arrived.0);
                let newer = self
                    .pending
                    .iter()
                    .any(|e| matches!(e, Chained::Pair { .. }));
                if !self.every_frame && newer {
                    let restarted = self.stream.add_heatmaps(index, &maps)?;
                    StreamLine {
                        frame_id: index,
                        skipped: true,
                        restarted,
                        stages_ms: Some(StageTimes {
                            reassembly,
                            chain: ms(chain),
                            model: 0.0,
                        }),
                        ..StreamLine::default()
                    }
                } else {
                    let window = self.stream.push_heatmaps(index, &maps, chain)?;
                    StreamLine {
                        latency_ms: Some(ms(arrived.1.elapsed())),
                        restarted: window.restarted,
                        stages_ms: Some(StageTimes {
                            reassembly,
                            chain: ms(window.chain),
                            model: ms(window.model),
                        }),
                        ..window.poses.line()
                    }
                }
            }
        }))
    }

    /// Whether both receivers have ended and every line was given.
    pub fn ended(&self) -> bool {
        self.ended && self.pending.is_empty()
    }

    /// Stops the receivers and the chain thread and returns each radar's packet counts.
    pub fn finish(mut self) -> Result<[RadarCounts; 2]> {
        self.stop.store(true, Ordering::Relaxed);
        // Whatever the chain thread still sends is dropped, so that it never waits on us.
        while self.chained.recv().is_ok() {}
        match self.chainer.take().map(JoinHandle::join) {
            Some(Ok(counts)) => counts,
            // A panic there is a bug: it goes on here.
            Some(Err(panic)) => std::panic::resume_unwind(panic),
            None => Ok(Default::default()),
        }
    }
}

impl Drop for RadarGateway {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// The chain thread: each pair of `radios` through `chains`, handed on to `send`, until the
/// receivers end, `stop` is set or the gateway is gone; the radars' counts. The channel closes
/// when it returns.
fn chain_pairs(
    mut radios: LiveRadars,
    chains: &[HeatmapChain; 2],
    send: &SyncSender<Chained>,
    stop: &AtomicBool,
) -> Result<[RadarCounts; 2]> {
    while !stop.load(Ordering::Relaxed) {
        let chained = match radios.next(TICK) {
            Ok(Some(LiveEvent::Pair(pair))) => {
                let started = Instant::now();
                let [hor, ver] = &pair.frames;
                match (chains[0].heatmap(hor), chains[1].heatmap(ver)) {
                    (Ok(h), Ok(v)) => Chained::Pair {
                        index: pair.index,
                        maps: [h, v],
                        arrived: pair.arrived,
                        chain: started.elapsed(),
                    },
                    (Err(e), _) | (_, Err(e)) => Chained::Failed(e),
                }
            }
            Ok(Some(LiveEvent::Lost { first, count })) => Chained::Lost { first, count },
            // Both receivers ended: this thread ends, and the gateway sees its channel close.
            Ok(None) if radios.ended() => break,
            Ok(None) => continue,
            Err(e) => Chained::Failed(e),
        };
        if send.send(chained).is_err() {
            break;
        }
    }
    radios.finish()
}
