//! A radar gateway: both radars' live packets to a line per frame pair. The receivers and the
//! pairing of [`LiveRadars`], each pair through a [`RadarPoseStream`]; when the model falls
//! behind, pairs that queued up meanwhile enter the window (their chains run) without
//! inference and only the newest is inferred, as `raptr-infer stream` does. The binary's
//! `live` command and the C ABI's live stream both run on it.

use std::collections::VecDeque;
use std::time::Duration;

use super::live::{FramePair, LiveEvent, LiveRadars, RadarCounts};
use super::stream::RadarPoseStream;
use crate::error::Result;
use crate::report::{StageTimes, StreamLine};

/// Live radars to poses: a [`StreamLine`] per frame pair (inferred, or skipped as stale) and per
/// run of frames lost on either radar.
pub struct RadarGateway {
    radios: LiveRadars,
    stream: RadarPoseStream,
    every_frame: bool,
    /// Events taken from the radars and not yet turned into lines.
    pending: VecDeque<LiveEvent>,
}

impl RadarGateway {
    /// A gateway running the pairs of `radios` through `stream`; `every_frame` infers every
    /// pair's window, however far behind.
    pub fn new(radios: LiveRadars, stream: RadarPoseStream, every_frame: bool) -> Self {
        Self {
            radios,
            stream,
            every_frame,
            pending: VecDeque::new(),
        }
    }

    /// The next line, waiting at most `timeout` for the radars; `Ok(None)` when it passed with
    /// none, or both receivers have ended ([`RadarGateway::ended`]).
    pub fn next(&mut self, timeout: Duration) -> Result<Option<StreamLine>> {
        if self.pending.is_empty() {
            match self.radios.next(timeout)? {
                Some(event) => self.pending.push_back(event),
                None => return Ok(None),
            }
        }
        if !self.every_frame {
            // Whatever else is ready decides whether this pair is stale.
            while self.radios.ready()? {
                match self.radios.next(Duration::ZERO)? {
                    Some(event) => self.pending.push_back(event),
                    None => break,
                }
            }
        }
        let Some(event) = self.pending.pop_front() else {
            return Ok(None);
        };
        Ok(Some(match event {
            LiveEvent::Lost { first, count } => StreamLine {
                frame_id: first,
                lost_frames: Some(count),
                ..StreamLine::default()
            },
            LiveEvent::Pair(pair) => {
                let newer = self.pending.iter().any(|e| matches!(e, LiveEvent::Pair(_)));
                self.pair_line(&pair, !self.every_frame && newer)?
            }
        }))
    }

    /// A pair's line: inferred, or (`skip`) added to the window without inference.
    fn pair_line(&mut self, pair: &FramePair, skip: bool) -> Result<StreamLine> {
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let reassembly = ms(pair.arrived.1 - pair.arrived.0);
        let [hor, ver] = &pair.frames;
        if skip {
            let (restarted, chain) = self.stream.add(pair.index, hor, ver)?;
            return Ok(StreamLine {
                frame_id: pair.index,
                skipped: true,
                restarted,
                stages_ms: Some(StageTimes {
                    reassembly,
                    chain: ms(chain),
                    model: 0.0,
                }),
                ..StreamLine::default()
            });
        }
        let window = self.stream.push(pair.index, hor, ver)?;
        Ok(StreamLine {
            latency_ms: Some(ms(pair.arrived.1.elapsed())),
            restarted: window.restarted,
            stages_ms: Some(StageTimes {
                reassembly,
                chain: ms(window.chain),
                model: ms(window.model),
            }),
            ..window.poses.line()
        })
    }

    /// Whether both receivers have ended and every line was given.
    pub fn ended(&self) -> bool {
        self.pending.is_empty() && self.radios.ended()
    }

    /// The stream the pairs run through.
    pub fn stream(&self) -> &RadarPoseStream {
        &self.stream
    }

    /// Stops the receivers and returns each radar's packet counts.
    pub fn finish(self) -> Result<[RadarCounts; 2]> {
        self.radios.finish()
    }
}
