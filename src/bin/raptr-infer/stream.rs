//! `raptr-infer stream`: frame pairs from standard input or one TCP connection, one JSON line
//! of poses per frame out. When inference falls behind, every frame still enters the window but
//! only the newest window is inferred (unless `--every-frame`); each skipped frame gets a line
//! saying so.
//!
//! Framing, little-endian: the magic `RPF1`, frame id (u64), timestamp in nanoseconds (u64),
//! the horizontal view's rows and columns (u32 each), the vertical view's (u32 each), then the
//! horizontal view's f32 values row by row and the vertical view's.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use ndarray::Array2;
use raptr::report::StreamLine;
use raptr::PoseStream;

use crate::args::StreamArgs;
use crate::failure::usage;
use crate::failure::Failure;
use crate::load::loopback_address;
use crate::output::write_atomic;
use crate::terminal::latency_percentiles;

/// The first four bytes of every frame.
const MAGIC: &[u8; 4] = b"RPF1";
/// Frames read ahead of the inference at most (the reader waits beyond).
const QUEUE: usize = 16;

/// One frame as read.
struct Frame {
    id: u64,
    timestamp_ns: u64,
    hor: Array2<f32>,
    ver: Array2<f32>,
    received: Instant,
}

/// Why the input ended before its end: the message names the input, the frame and what was
/// expected. Not an I/O error of the output, whatever its cause.
#[derive(Debug)]
struct InputError(String);

impl std::fmt::Display for InputError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for InputError {}

/// Where frames come from, and how long a read may wait.
struct Input {
    reader: Box<dyn Read + Send>,
    /// `standard input`, or `the connection from ADDR`.
    name: String,
    /// The TCP read timeout, if any.
    timeout: Option<f64>,
}

impl Input {
    /// Reads `buf` whole (`Ok(true)`), or says what ended it; `Ok(false)` when the input ends
    /// cleanly before `buf`'s first byte and `at_start` allows that.
    fn fill(&mut self, buf: &mut [u8], at_start: bool, what: &str) -> Result<bool, String> {
        let mut filled = 0;
        while filled < buf.len() {
            match self.reader.read(&mut buf[filled..]) {
                Ok(0) if filled == 0 && at_start => return Ok(false),
                Ok(0) => {
                    return Err(format!(
                        "the input ends inside {what} ({filled} of its {} bytes arrived)",
                        buf.len()
                    ))
                }
                Ok(n) => filled += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    let seconds = self.timeout.unwrap_or_default();
                    return Err(format!(
                        "no byte arrived for {seconds} s (--read-timeout) while waiting for \
                         {what} ({filled} of its {} bytes arrived)",
                        buf.len()
                    ));
                }
                Err(e) => return Err(format!("{what}: {e}")),
            }
        }
        Ok(true)
    }

    /// Reads frame number `n` (counted from 0); `None` at a clean end of input. `shapes` are
    /// the model's `[D, W]`, `[D, H]`.
    fn frame(&mut self, n: usize, shapes: [[usize; 2]; 2]) -> Result<Option<Frame>, InputError> {
        let fail = |this: &Self, message: String| {
            InputError(format!("reading {}: frame {n}: {message}", this.name))
        };
        let mut head = [0u8; 4 + 8 + 8 + 16];
        match self.fill(&mut head, true, "the frame header") {
            Ok(true) => {}
            Ok(false) => return Ok(None),
            Err(m) => return Err(fail(self, m)),
        }
        if &head[..4] != MAGIC {
            let shown: String = head[..4]
                .iter()
                .map(|&b| match b {
                    b' '..=b'~' => (b as char).to_string(),
                    _ => format!("\\x{b:02x}"),
                })
                .collect();
            return Err(fail(
                self,
                format!("starts with \"{shown}\", not \"RPF1\" (the framing is out of step)"),
            ));
        }
        let u64_at = |i: usize| u64::from_le_bytes(head[i..i + 8].try_into().expect("8 bytes"));
        let u32_at =
            |i: usize| u32::from_le_bytes(head[i..i + 4].try_into().expect("4 bytes")) as usize;
        let (id, timestamp_ns) = (u64_at(4), u64_at(12));
        let received = Instant::now();
        let mut views = Vec::new();
        for (v, (name, want)) in [("horizontal", shapes[0]), ("vertical", shapes[1])]
            .into_iter()
            .enumerate()
        {
            let shape = [u32_at(20 + 8 * v), u32_at(24 + 8 * v)];
            if shape != want {
                return Err(fail(
                    self,
                    format!("(id {id}) the {name} view is {shape:?}, the model takes {want:?}"),
                ));
            }
            let mut bytes = vec![0u8; shape[0] * shape[1] * 4];
            let what = format!("frame id {id}'s {name} view");
            self.fill(&mut bytes, false, &what)
                .map_err(|m| fail(self, m))?;
            let values = bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
                .collect();
            views.push(Array2::from_shape_vec((shape[0], shape[1]), values).expect("sized"));
        }
        let ver = views.pop().expect("two views");
        let hor = views.pop().expect("two views");
        Ok(Some(Frame {
            id,
            timestamp_ns,
            hor,
            ver,
            received,
        }))
    }
}

/// Reads frames on a thread into a bounded queue; an input error ends the queue with it.
fn spawn_reader(
    mut input: Input,
    shapes: [[usize; 2]; 2],
) -> mpsc::Receiver<Result<Frame, InputError>> {
    let (send, receive) = mpsc::sync_channel(QUEUE);
    std::thread::spawn(move || {
        for n in 0.. {
            match input.frame(n, shapes) {
                Ok(Some(frame)) => {
                    if send.send(Ok(frame)).is_err() {
                        return;
                    }
                }
                Ok(None) => return,
                Err(e) => {
                    let _ = send.send(Err(e));
                    return;
                }
            }
        }
    });
    receive
}

/// The input, and the connection when the lines go back on it.
fn open_input(args: &StreamArgs) -> Result<(Input, Option<TcpStream>), Failure> {
    let Some(listen) = &args.listen else {
        let input = Input {
            reader: Box::new(std::io::stdin()),
            name: "standard input".into(),
            timeout: None,
        };
        return Ok((input, None));
    };
    if !(args.read_timeout.is_finite() && args.read_timeout > 0.0) {
        return Err(usage("--read-timeout must be positive".into()));
    }
    let addr = loopback_address("--listen", listen, args.listen_any, "--listen-any")?;
    let listener = TcpListener::bind(addr).map_err(|e| usage(format!("--listen {addr}: {e}")))?;
    eprintln!(
        "raptr-infer: listening on {}",
        listener.local_addr().map_err(Failure::bad_input)?
    );
    let (connection, peer) = listener.accept().map_err(Failure::bad_input)?;
    connection
        .set_read_timeout(Some(Duration::from_secs_f64(args.read_timeout)))
        .map_err(Failure::bad_input)?;
    eprintln!("raptr-infer: streaming from {peer}");
    let writer = connection.try_clone().map_err(Failure::bad_input)?;
    let input = Input {
        reader: Box::new(connection),
        name: format!("the connection from {peer}"),
        timeout: Some(args.read_timeout),
    };
    Ok((input, Some(writer)))
}

/// What a run did, for the summary line.
#[derive(Default)]
struct Counts {
    received: usize,
    skipped: usize,
    /// Receipt-to-line latency of every inferred window, in ms.
    latencies: Vec<f64>,
}

/// Feeds every frame of `frames` into `stream` and writes a line per frame to `out`. Frames
/// that arrived before an input error are all written before the error ends the run.
fn run(
    stream: &mut PoseStream,
    frames: &mpsc::Receiver<Result<Frame, InputError>>,
    every_frame: bool,
    out: &mut dyn Write,
    counts: &mut Counts,
) -> anyhow::Result<()> {
    let mut ended = None;
    while ended.is_none() {
        let mut batch = match frames.recv() {
            Ok(Ok(frame)) => vec![frame],
            Ok(Err(e)) => return Err(e.into()),
            Err(_) => return Ok(()),
        };
        // Everything already read enters the window; only the newest is inferred, unless
        // every frame is.
        while ended.is_none() && !every_frame {
            match frames.try_recv() {
                Ok(Ok(frame)) => batch.push(frame),
                Ok(Err(e)) => ended = Some(e),
                Err(_) => break,
            }
        }
        let written = write_batch(stream, &batch, out, counts);
        // What was written reaches the reader, whatever ends the run.
        out.flush()?;
        written?;
    }
    Err(ended.expect("the loop ends on an input error").into())
}

/// Adds a batch of frames to the window, inferring the newest one's, and writes their lines.
fn write_batch(
    stream: &mut PoseStream,
    batch: &[Frame],
    out: &mut dyn Write,
    counts: &mut Counts,
) -> anyhow::Result<()> {
    let newest = batch.len() - 1;
    for (k, frame) in batch.iter().enumerate() {
        counts.received += 1;
        if k < newest {
            stream.add(frame.id, frame.hor.view(), frame.ver.view())?;
            counts.skipped += 1;
            let line = StreamLine {
                frame_id: frame.id,
                timestamp_ns: Some(frame.timestamp_ns),
                skipped: true,
                ..StreamLine::default()
            };
            writeln!(out, "{}", line.to_json())?;
            continue;
        }
        let window = stream.push(frame.id, frame.hor.view(), frame.ver.view())?;
        let latency_ms = frame.received.elapsed().as_secs_f64() * 1e3;
        counts.latencies.push(latency_ms);
        let line = StreamLine {
            timestamp_ns: Some(frame.timestamp_ns),
            latency_ms: Some(latency_ms),
            ..window.line()
        };
        writeln!(out, "{}", line.to_json())?;
    }
    Ok(())
}

/// `stream`: every frame into the window, the newest window inferred, a JSON line per frame.
pub fn stream(args: StreamArgs) -> Result<(), Failure> {
    if let Some(output) = &args.output {
        crate::output::refuse_input_as_output("--output", output, &args.model.files())?;
    }
    let (estimator, options, _) = args.model.load()?;
    let cfg = estimator.model().config().clone();
    let mut stream = PoseStream::new(std::sync::Arc::new(estimator), options)?;
    let (input, connection) = open_input(&args)?;
    let frames = spawn_reader(input, [cfg.hor_shape, cfg.ver_shape]);
    let started = Instant::now();
    let mut counts = Counts::default();
    let mut feed =
        |out: &mut dyn Write| run(&mut stream, &frames, args.every_frame, out, &mut counts);
    let outcome = match (&args.output, connection) {
        (None, Some(connection)) => {
            let mut out = std::io::BufWriter::new(connection);
            feed(&mut out).map_err(|e| match e.downcast_ref::<std::io::Error>() {
                Some(_) => e.context("writing to the connection"),
                None => e,
            })
        }
        (path, _) => write_atomic(path.as_deref().unwrap_or(Path::new("-")), feed),
    };
    if !args.model.quiet {
        eprintln!("raptr-infer: {}", summary(&mut counts, started.elapsed()));
    }
    outcome.map_err(Failure::bad_input)
}

/// The summary line: frames received and inferred, their rates, and the latency.
fn summary(counts: &mut Counts, elapsed: Duration) -> String {
    let seconds = elapsed.as_secs_f64().max(1e-9);
    let inferred = counts.latencies.len();
    let mut line = format!(
        "{} frames received ({inferred} inferred, {} skipped as stale) in {seconds:.2} s: \
         {:.1} frames/s received, {:.1} windows/s inferred",
        counts.received,
        counts.skipped,
        counts.received as f64 / seconds,
        inferred as f64 / seconds,
    );
    line += &latency_percentiles(&mut counts.latencies, "latency");
    line
}
