//! `raptr-infer stream`: frame pairs from standard input or one TCP connection, one JSON line
//! of poses per frame out. When inference falls behind, every frame still enters the window but
//! only the newest window is inferred; each skipped frame gets a line saying so.
//!
//! Framing, little-endian: the magic `RPF1`, frame id (u64), timestamp in nanoseconds (u64),
//! the horizontal view's rows and columns (u32 each), the vertical view's (u32 each), then the
//! horizontal view's f32 values row by row and the vertical view's.

use std::io::Read;
use std::net::{SocketAddr, TcpListener};
use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use ndarray::Array2;
use raptr::PoseStream;

use crate::args::{usage, ModelArgs};
use crate::output::write_atomic;
use crate::Failure;

/// The first four bytes of every frame.
const MAGIC: &[u8; 4] = b"RPF1";
/// Frames read ahead of the inference at most (the reader waits beyond).
const QUEUE: usize = 16;

/// `stream`: live frames in, poses out.
#[derive(Debug, Args)]
pub struct StreamArgs {
    /// Read frames from one TCP connection on this address (default: standard input).
    #[arg(long, value_name = "ADDR:PORT")]
    pub listen: Option<SocketAddr>,
    /// Allow a --listen address that is not loopback.
    #[arg(long, requires = "listen")]
    pub listen_any: bool,
    /// Give up when no byte arrives for this many seconds (TCP).
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    pub read_timeout: f64,
    /// The model and how to run it.
    #[command(flatten)]
    pub model: ModelArgs,
}

/// One frame as read.
struct Frame {
    id: u64,
    timestamp_ns: u64,
    hor: Array2<f32>,
    ver: Array2<f32>,
    received: Instant,
}

/// Reads one frame; `None` at a clean end of input. `shapes` are the model's `[D, W]`, `[D, H]`.
fn read_frame(input: &mut impl Read, shapes: [[usize; 2]; 2]) -> anyhow::Result<Option<Frame>> {
    let mut head = [0u8; 4 + 8 + 8 + 16];
    match input.read(&mut head[..1])? {
        0 => return Ok(None),
        _ => input
            .read_exact(&mut head[1..])
            .context("the input ends inside a frame header")?,
    }
    anyhow::ensure!(&head[..4] == MAGIC, "a frame must start with {MAGIC:?}");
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
        anyhow::ensure!(
            shape == want,
            "frame {id}: the {name} view is {shape:?}, the model takes {want:?}"
        );
        let mut bytes = vec![0u8; shape[0] * shape[1] * 4];
        input
            .read_exact(&mut bytes)
            .with_context(|| format!("frame {id}: the input ends inside the {name} view"))?;
        let values = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        views.push(Array2::from_shape_vec((shape[0], shape[1]), values)?);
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

/// Reads frames on a thread into a bounded queue; a read error ends the queue with it.
fn spawn_reader(
    mut input: Box<dyn Read + Send>,
    shapes: [[usize; 2]; 2],
) -> mpsc::Receiver<anyhow::Result<Frame>> {
    let (send, receive) = mpsc::sync_channel(QUEUE);
    std::thread::spawn(move || loop {
        match read_frame(&mut input, shapes) {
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
    });
    receive
}

/// The input: one accepted TCP connection, or standard input.
fn open_input(args: &StreamArgs) -> Result<Box<dyn Read + Send>, Failure> {
    let Some(addr) = args.listen else {
        return Ok(Box::new(std::io::stdin()));
    };
    if !addr.ip().is_loopback() && !args.listen_any {
        return Err(usage(format!(
            "--listen {addr} is not a loopback address: add --listen-any to accept other hosts"
        )));
    }
    if !(args.read_timeout.is_finite() && args.read_timeout > 0.0) {
        return Err(usage("--read-timeout must be positive".into()));
    }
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
    Ok(Box::new(connection))
}

/// The `p`-th percentile of sorted values.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// `stream`: every frame into the window, the newest window inferred, a JSON line per frame.
pub fn stream(args: StreamArgs) -> Result<(), Failure> {
    let (estimator, options, _) = args.model.load()?;
    let cfg = estimator.model().config().clone();
    let mut stream = PoseStream::new(std::sync::Arc::new(estimator), options)?;
    let frames = spawn_reader(open_input(&args)?, [cfg.hor_shape, cfg.ver_shape]);
    let started = Instant::now();
    let (mut count, mut skipped, mut latencies) = (0usize, 0usize, Vec::new());
    write_atomic(Path::new("-"), |out| {
        while let Ok(first) = frames.recv() {
            // Everything already read enters the window; only the newest is inferred.
            let mut batch = vec![first?];
            while let Ok(more) = frames.try_recv() {
                batch.push(more?);
            }
            let newest = batch.len() - 1;
            for (k, frame) in batch.iter().enumerate() {
                stream.add(frame.id, frame.hor.view(), frame.ver.view())?;
                count += 1;
                if k < newest {
                    skipped += 1;
                    let line = serde_json::json!({"frame_id": frame.id,
                        "timestamp_ns": frame.timestamp_ns, "skipped": true});
                    writeln!(out, "{line}")?;
                }
            }
            let frame = &batch[newest];
            let window = stream.poses()?.expect("a frame was just added");
            let latency_ms = frame.received.elapsed().as_secs_f64() * 1e3;
            latencies.push(latency_ms);
            let mut line = serde_json::json!({"frame_id": window.frame_id,
                "timestamp_ns": frame.timestamp_ns, "latency_ms": latency_ms});
            match &window.outcome {
                Ok(poses) => line["poses"] = serde_json::to_value(poses)?,
                Err(e) => line["error"] = serde_json::to_value(e)?,
            }
            writeln!(out, "{line}")?;
            out.flush()?;
        }
        Ok(())
    })
    .map_err(Failure::bad_input)?;
    latencies.sort_by(f64::total_cmp);
    let seconds = started.elapsed().as_secs_f64();
    eprintln!(
        "raptr-infer: {count} frames ({} inferred, {skipped} skipped as stale) in {seconds:.2} s: \
         {:.1} frames/s, latency p50 {:.1} ms, p99 {:.1} ms",
        latencies.len(),
        count as f64 / seconds.max(1e-9),
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.99)
    );
    Ok(())
}
