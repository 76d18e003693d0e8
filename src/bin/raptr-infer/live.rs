//! `raptr-infer live`: two radars' DCA1000 UDP packets (or a paced replay of two captures,
//! sent to the same sockets) to a JSON line per frame pair, from the library's `RadarGateway`
//! (`LiveRadars` reassembles and pairs the frames, `RadarPoseStream` runs the chains and the
//! model, pairs that queued up while the model ran are added to the window without inference,
//! frames lost on a radar get a line saying so); this command binds the sockets, runs the
//! replay and decides when the run ends.

use std::io::Write;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use raptr::radar::capture::read_up_to;
use raptr::radar::datagrams::send_all;
use raptr::radar::{
    Grid, LiveRadars, Packetizer, RadarCounts, RadarDescription, RadarGateway, RadarPoseStream,
    View,
};
use raptr::report::StreamLine;

use crate::args::{LiveArgs, SendArgs};
use crate::failure::{usage, Failure};
use crate::load::loopback_address;
use crate::output::{refuse_input_as_output, write_atomic};
use crate::radar::descriptions;
use crate::terminal::latency_percentiles;

/// How long the loop waits for an event before looking at the clock.
const TICK: Duration = Duration::from_millis(100);
/// After a replay has sent its last packet, how long its last frames may take to arrive.
const REPLAY_GRACE: Duration = Duration::from_millis(500);
/// Packets a replay sends back to back before pausing (within a socket's receive buffer).
const BURST: usize = 16;

/// `live`: both radars' packets in, a JSON line per frame pair out.
pub fn live(args: LiveArgs) -> Result<(), Failure> {
    let replay = args.replay.clone().unwrap_or_default();
    let mut inputs: Vec<Option<&Path>> = vec![
        Some(args.link.radar.as_path()),
        args.link.ver_radar.as_deref(),
    ];
    inputs.extend(replay.iter().map(|p| Some(p.as_path())));
    inputs.extend(args.model.files());
    if let Some(output) = &args.output {
        refuse_input_as_output("--output", output, &inputs)?;
    }
    if !(args.idle_timeout > 0.0 && args.idle_timeout <= 86_400.0) {
        return Err(usage(
            "--idle-timeout must be within (0, 86400] seconds".into(),
        ));
    }
    if !(args.align_tolerance >= 0.0 && args.align_tolerance <= 60_000.0) {
        return Err(usage(
            "--align-tolerance must be within [0, 60000] milliseconds".into(),
        ));
    }
    check_fps(args.fps)?;
    let radars = descriptions(&args.link.radar, args.link.ver_radar.as_deref())?;
    let (estimator, options, _) = args.model.load()?;
    let grids = match &args.grid {
        Some(name) => [
            Grid::preset(name, View::Horizontal)?,
            Grid::preset(name, View::Vertical)?,
        ],
        None => {
            let (cfg, axes) = (estimator.model().config(), &estimator.calibration().axes);
            [
                Grid::of_view(axes, View::Horizontal, cfg.hor_shape)?,
                Grid::of_view(axes, View::Vertical, cfg.ver_shape)?,
            ]
        }
    };
    let stream = RadarPoseStream::new(Arc::new(estimator), radars.clone(), grids, options)?;
    let sockets = [
        bind(&args, "--hor-udp", &args.link.hor_udp)?,
        bind(&args, "--ver-udp", &args.link.ver_udp)?,
    ];
    let local = [0, 1].map(|v| sockets[v].local_addr().ok());
    let tolerance = Duration::from_secs_f64(args.align_tolerance / 1e3);
    let radios = LiveRadars::spawn(sockets, radars.clone(), args.link.packet_bytes, tolerance)?;
    let mut gateway = RadarGateway::new(radios, stream, args.every_frame)?;
    if !args.model.quiet {
        if let [Some(h), Some(v)] = local {
            eprintln!("raptr-infer: receiving the horizontal radar on {h}, the vertical on {v}");
        }
    }
    let replaying = match (replay.as_slice(), local) {
        ([h, v], [Some(ha), Some(va)]) => Some(spawn_replay(
            [h.clone(), v.clone()],
            &radars,
            [ha, va],
            args.fps,
            args.link.packet_bytes,
        )?),
        _ => None,
    };
    let started = Instant::now();
    let mut counts = Counts::default();
    let output = args.output.clone().unwrap_or_else(|| PathBuf::from("-"));
    let outcome = write_atomic(&output, |out| {
        run(&mut gateway, &args, replaying.as_ref(), out, &mut counts)
    });
    let radar_counts = gateway.finish();
    let replayed = replaying.map(Replay::stop);
    if !args.model.quiet {
        eprintln!("raptr-infer: {}", summary(&mut counts, started.elapsed()));
        if let Ok(radar_counts) = &radar_counts {
            for (name, c) in ["horizontal", "vertical"].iter().zip(radar_counts) {
                eprintln!("raptr-infer: {name} radar: {}", packets(c));
            }
        }
    }
    outcome.map_err(Failure::bad_input)?;
    radar_counts?;
    if let Some(Err(e)) = replayed {
        return Err(usage(format!("the replay stopped: {e}")));
    }
    Ok(())
}

/// `send`: two captures to two addresses as DCA1000 packets, at `--fps`, until they end.
pub fn send(args: SendArgs) -> Result<(), Failure> {
    check_fps(args.fps)?;
    let radars = descriptions(&args.link.radar, args.link.ver_radar.as_deref())?;
    let to = [
        loopback_address("--hor-udp", &args.link.hor_udp, args.remote, "--remote")?,
        loopback_address("--ver-udp", &args.link.ver_udp, args.remote, "--remote")?,
    ];
    let started = Instant::now();
    let replay = spawn_replay(
        [args.hor.clone(), args.ver.clone()],
        &radars,
        to,
        args.fps,
        args.link.packet_bytes,
    )?;
    let pairs = replay
        .wait()
        .map_err(|e| Failure::bad_input(anyhow::anyhow!("sending: {e}")))?;
    if !args.quiet {
        eprintln!(
            "raptr-infer: sent {pairs} frame pairs to {} and {} in {:.2} s",
            to[0],
            to[1],
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// `--fps` within its range.
fn check_fps(fps: f64) -> Result<(), Failure> {
    if !(fps.is_finite() && fps > 0.0 && fps <= 1000.0) {
        return Err(usage("--fps must be within (0, 1000]".into()));
    }
    Ok(())
}

/// A UDP socket bound to `addr` (the flag `flag`'s), which must be loopback unless
/// `--listen-any`.
fn bind(args: &LiveArgs, flag: &str, addr: &str) -> Result<UdpSocket, Failure> {
    let addr = loopback_address(flag, addr, args.listen_any, "--listen-any")?;
    UdpSocket::bind(addr).map_err(|e| usage(format!("{flag} {addr}: {e}")))
}

/// What a run did, for the summary line.
#[derive(Default)]
struct Counts {
    pairs: u64,
    skipped: u64,
    lost: u64,
    /// Last-packet-to-line latency of every inferred window, ms.
    latencies: Vec<f64>,
    /// When the first pair's line and the last pair's line were made.
    span: Option<(Instant, Instant)>,
}

impl Counts {
    /// Counts a line the gateway gave.
    fn count(&mut self, line: &StreamLine) {
        if let Some(lost) = line.lost_frames {
            self.lost += lost;
            return;
        }
        self.pairs += 1;
        let now = Instant::now();
        self.span = Some((self.span.map_or(now, |(first, _)| first), now));
        if line.skipped {
            self.skipped += 1;
        }
        self.latencies.extend(line.latency_ms);
    }
}

/// Writes the gateway's lines until the pairs asked for have come, the replay has ended, or no
/// pair arrived for the idle timeout.
fn run(
    gateway: &mut RadarGateway,
    args: &LiveArgs,
    replay: Option<&Replay>,
    out: &mut dyn Write,
    counts: &mut Counts,
) -> anyhow::Result<()> {
    let idle = Duration::from_secs_f64(args.idle_timeout);
    // Gaps do not count: a run that only ever loses frames ends at the idle timeout too.
    let mut last_pair = Instant::now();
    let mut replay_ended: Option<Instant> = None;
    loop {
        if args.frames.is_some_and(|n| counts.pairs >= n) {
            return Ok(());
        }
        let Some(line) = gateway.next(TICK)? else {
            // No line: the run may be over.
            if gateway.ended() {
                return Ok(());
            }
            if let Some(replay) = replay {
                if replay.done.load(Ordering::Relaxed) {
                    let since = *replay_ended.get_or_insert_with(Instant::now);
                    if since.elapsed() > REPLAY_GRACE {
                        return Ok(());
                    }
                }
            }
            if last_pair.elapsed() > idle {
                if counts.pairs == 0 {
                    anyhow::bail!(
                        "no frame pair arrived within {} s (--idle-timeout)",
                        args.idle_timeout
                    );
                }
                return Ok(());
            }
            continue;
        };
        if line.lost_frames.is_none() {
            last_pair = Instant::now();
        }
        counts.count(&line);
        writeln!(out, "{}", line.to_json())?;
        out.flush()?;
    }
}

/// The summary line: pairs, their rate from the first pair's line to the last,
/// skipped and lost frames, the latency.
fn summary(counts: &mut Counts, elapsed: Duration) -> String {
    let inferred = counts.latencies.len();
    let mut line = format!(
        "{} frame pairs in {:.2} s ({inferred} inferred, {} skipped as stale, {} frames lost)",
        counts.pairs,
        elapsed.as_secs_f64(),
        counts.skipped,
        counts.lost,
    );
    if let (Some((first, last)), true) = (counts.span, counts.pairs > 1) {
        let seconds = (last - first).as_secs_f64().max(1e-9);
        let rate = |n: f64| (n - 1.0).max(0.0) / seconds;
        line += &format!(
            ": {:.1} pairs/s, {:.1} windows/s inferred",
            rate(counts.pairs as f64),
            rate(inferred as f64)
        );
    }
    line += &latency_percentiles(&mut counts.latencies, "last packet to line");
    line
}

/// One radar's packet counts, for the summary.
fn packets(c: &RadarCounts) -> String {
    let mut line = format!(
        "{} packets ({} duplicates, {} late, {} rejected, {} from other hosts), {} gaps ({} \
         bytes lost)",
        c.packets.received,
        c.packets.duplicates,
        c.packets.late,
        c.packets.rejected,
        c.foreign,
        c.gaps,
        c.lost_bytes
    );
    if let Some(why) = &c.last_rejection {
        line += &format!("; last rejected: {why}");
    }
    line
}

/// A replay sending two captures' frames as DCA1000 packets.
struct Replay {
    /// Set by the replay when it has sent everything.
    done: Arc<AtomicBool>,
    /// Set to stop it early (the run ended first).
    stop: Arc<AtomicBool>,
    thread: JoinHandle<Result<u64, String>>,
}

impl Replay {
    /// Stops the replay at its next burst and waits for it ([`Replay::wait`]).
    fn stop(self) -> Result<u64, String> {
        self.stop.store(true, Ordering::Relaxed);
        self.wait()
    }

    /// Waits for the replay to end: the frame pairs it sent, or why it stopped.
    fn wait(self) -> Result<u64, String> {
        self.thread
            .join()
            .unwrap_or_else(|_| Err("the replay thread panicked".into()))
    }
}

/// Sends the captures `[hor, ver]` to `to` as the radars' DCA1000s would (packets of
/// `packet_bytes`), frame pair `k` starting at `k / fps` s, in bursts of [`BURST`] packets a
/// radar spread over most of the frame period.
fn spawn_replay(
    captures: [PathBuf; 2],
    radars: &[RadarDescription; 2],
    to: [SocketAddr; 2],
    fps: f64,
    packet_bytes: usize,
) -> Result<Replay, Failure> {
    let mut files = Vec::new();
    for path in &captures {
        let file = std::fs::File::open(path).map_err(|source| raptr::Error::Io {
            path: path.clone(),
            source,
        })?;
        files.push(std::io::BufReader::new(file));
    }
    let mut packetizers = [
        Packetizer::new(packet_bytes)?,
        Packetizer::new(packet_bytes)?,
    ];
    let frame_bytes = [radars[0].frame_bytes(), radars[1].frame_bytes()];
    // One socket a radar, as two DCA1000s are two hosts, bound to any address of the
    // destination's family (a loopback-bound socket cannot reach another host).
    let sockets = to
        .iter()
        .map(|addr| {
            let any: SocketAddr = if addr.is_ipv4() {
                (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
            } else {
                (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
            };
            UdpSocket::bind(any).map_err(Failure::bad_input)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let done = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let (finished, stopping) = (Arc::clone(&done), Arc::clone(&stop));
    let thread = std::thread::spawn(move || {
        let period = Duration::from_secs_f64(1.0 / fps);
        let start = Instant::now();
        let mut frames = frame_bytes.map(|n| vec![0u8; n]);
        let result = (|| {
            for k in 0u64.. {
                for (file, frame) in files.iter_mut().zip(&mut frames) {
                    if read_up_to(file, frame).map_err(|e| e.to_string())? < frame.len() {
                        return Ok(k);
                    }
                }
                let packets = [0, 1].map(|v| packetizers[v].packets(&frames[v]));
                let bursts = packets
                    .iter()
                    .map(|p| p.len().div_ceil(BURST))
                    .max()
                    .unwrap_or(1);
                let frame_start = start + period.mul_f64(k as f64);
                for b in 0..bursts {
                    if stopping.load(Ordering::Relaxed) {
                        return Ok(k);
                    }
                    let at = frame_start + period.mul_f64(0.8 * b as f64 / bursts as f64);
                    std::thread::sleep(at.saturating_duration_since(Instant::now()));
                    for (v, radar_packets) in packets.iter().enumerate() {
                        if let Some(burst) = radar_packets.chunks(BURST).nth(b) {
                            send_all(&sockets[v], to[v], burst).map_err(|e| e.to_string())?;
                        }
                    }
                }
            }
            Ok(0)
        })();
        finished.store(true, Ordering::Relaxed);
        result
    });
    Ok(Replay { done, stop, thread })
}
