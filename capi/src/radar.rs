//! Raw radar frames to poses (the `radar` feature): a stream that runs each radar's frame
//! through its chain onto the model's grids, then the window; and a live stream that receives
//! both radars' DCA1000 UDP packets itself.

use std::ffi::c_char;
use std::net::{SocketAddr, UdpSocket};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::time::Duration;

use raptr::radar::live::ALIGN_TOLERANCE;
use raptr::radar::udp::UDP_PACKET_BYTES;
use raptr::radar::{Grid, LiveRadars, RadarDescription, RadarGateway, RadarPoseStream, View};
use raptr::report::StreamLine;
use raptr::InferOptions;

use super::{
    clear_out, free_handle, guard, null, str_arg, Failure, RaptrModel, RaptrResult, RaptrStatus,
};

/// A stream of raw frame pairs from one pair of radars, each frame through its radar's chain.
pub struct RaptrRadarStream {
    stream: RadarPoseStream,
}

/// A new radar stream on `model` into `*out` (NULL on failure): `hor_radar_json` describes the
/// horizontal radar (the radar description JSON of README's radar front end, as text),
/// `ver_radar_json` the vertical one (NULL: the same); `grid` is `"mmvr"` or `"hiber"`, or NULL
/// for the model calibration's axes at the model's map shapes; poses whose score is at least
/// `threshold` are reported. Thread-safe for the model.
///
/// # Safety
/// `model` is NULL or a live handle; the strings are NULL or NUL-terminated; `out` points to
/// writable storage.
#[no_mangle]
pub unsafe extern "C" fn raptr_radar_stream_new(
    model: *const RaptrModel,
    hor_radar_json: *const c_char,
    ver_radar_json: *const c_char,
    grid: *const c_char,
    threshold: f32,
    out: *mut *mut RaptrRadarStream,
) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or writable, by the caller's contract.
        unsafe { clear_out(out) }?;
        // SAFETY: the caller's contract is this function's.
        let stream =
            unsafe { radar_stream(model, hor_radar_json, ver_radar_json, grid, threshold) }?;
        // SAFETY: `out` was checked writable above.
        unsafe { *out = Box::into_raw(Box::new(RaptrRadarStream { stream })) };
        Ok(())
    })
}

/// The radar stream of `raptr_radar_stream_new`'s and `raptr_radar_live_new`'s arguments.
///
/// # Safety
/// `model` is NULL or a live handle; the strings are NULL or NUL-terminated.
unsafe fn radar_stream(
    model: *const RaptrModel,
    hor_radar_json: *const c_char,
    ver_radar_json: *const c_char,
    grid: *const c_char,
    threshold: f32,
) -> Result<RadarPoseStream, Failure> {
    // SAFETY: NULL or a live handle.
    let model = unsafe { model.as_ref() }.ok_or_else(|| null("model"))?;
    // SAFETY: NUL-terminated, by the caller's contract.
    let hor = RadarDescription::from_json(unsafe { str_arg(hor_radar_json, "hor_radar_json") }?)?;
    let ver = if ver_radar_json.is_null() {
        hor.clone()
    } else {
        // SAFETY: as above.
        RadarDescription::from_json(unsafe { str_arg(ver_radar_json, "ver_radar_json") }?)?
    };
    let estimator = &model.estimator;
    let views = [View::Horizontal, View::Vertical];
    let grids = if grid.is_null() {
        let cfg = estimator.model().config();
        let axes = &estimator.calibration().axes;
        [
            Grid::of_view(axes, views[0], cfg.hor_shape)?,
            Grid::of_view(axes, views[1], cfg.ver_shape)?,
        ]
    } else {
        // SAFETY: as above.
        let name = unsafe { str_arg(grid, "grid") }?;
        [Grid::preset(name, views[0])?, Grid::preset(name, views[1])?]
    };
    let options = InferOptions {
        threshold,
        ..InferOptions::default()
    };
    Ok(RadarPoseStream::new(
        Arc::clone(estimator),
        [hor, ver],
        grids,
        options,
    )?)
}

/// A caller's buffer of `len` int16 values, checked for NULL (its length is the stream's to
/// check).
///
/// # Safety
/// `data` is NULL or points to `len` readable values for the lifetime `'a`.
unsafe fn adc_arg<'a>(data: *const i16, len: usize, what: &str) -> Result<&'a [i16], Failure> {
    if data.is_null() {
        return Err(null(what));
    }
    // SAFETY: `data` points to `len` readable values, by the caller's contract.
    Ok(unsafe { std::slice::from_raw_parts(data, len) })
}

/// Pushes frame pair `frame_id`: each radar's frame as the int16 ADC values its DCA1000 sends,
/// in the capture's order (`hor_len` and `ver_len` values: each radar's frame bytes / 2), and
/// puts the poses of the window ending there into `*out` (NULL on failure). Frame ids must
/// increase; skipped ids (a frame lost on either radar) start a new window. Statuses as
/// `raptr_stream_push`. One thread at a time per stream.
///
/// # Safety
/// `stream` is NULL or a live handle; `hor_adc` and `ver_adc` point to `hor_len` and `ver_len`
/// readable int16 values; `out` points to writable storage.
#[no_mangle]
pub unsafe extern "C" fn raptr_radar_stream_push(
    stream: *mut RaptrRadarStream,
    frame_id: u64,
    hor_adc: *const i16,
    hor_len: usize,
    ver_adc: *const i16,
    ver_len: usize,
    out: *mut *mut RaptrResult,
) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or writable, by the caller's contract.
        unsafe { clear_out(out) }?;
        // SAFETY: NULL or a live handle, used by this thread only.
        let stream = unsafe { stream.as_mut() }.ok_or_else(|| null("stream"))?;
        // SAFETY: buffers of the stated lengths, by the caller's contract.
        let hor = unsafe { adc_arg(hor_adc, hor_len, "hor_adc") }?;
        // SAFETY: as above.
        let ver = unsafe { adc_arg(ver_adc, ver_len, "ver_adc") }?;
        let window = stream.stream.push_adc(frame_id, hor, ver)?;
        let result = RaptrResult::of_window(window.poses)?;
        // SAFETY: `out` was checked writable above.
        unsafe { *out = Box::into_raw(Box::new(result)) };
        Ok(())
    })
}

/// Int16 values of one frame of the stream's horizontal (`view` 0) or vertical (1) radar, or 0
/// for NULL or another view.
///
/// # Safety
/// `stream` is NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn raptr_radar_stream_frame_len(
    stream: *const RaptrRadarStream,
    view: u32,
) -> usize {
    // SAFETY: NULL or a live handle.
    let Some(stream) = (unsafe { stream.as_ref() }) else {
        return 0;
    };
    stream
        .stream
        .radars()
        .get(view as usize)
        .map_or(0, |r| r.frame_bytes() / 2)
}

/// Forgets the stream's window: the next frame starts a new recording.
///
/// # Safety
/// `stream` is NULL or a live handle, used by this thread only.
#[no_mangle]
pub unsafe extern "C" fn raptr_radar_stream_reset(stream: *mut RaptrRadarStream) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or a live handle.
        let stream = unsafe { stream.as_mut() }.ok_or_else(|| null("stream"))?;
        stream.stream.reset();
        Ok(())
    })
}

/// Frees a radar stream (NULL is allowed).
///
/// # Safety
/// `stream` is NULL or a live handle of `raptr_radar_stream_new`, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn raptr_radar_stream_free(stream: *mut RaptrRadarStream) {
    // SAFETY: NULL or made by raptr_radar_stream_new and not used afterwards, by the caller's
    // contract.
    unsafe { free_handle(stream) }
}

/// Two live radars' DCA1000 UDP sockets to poses: the library's radar gateway (reassembly,
/// pairing by frame index, lost frames, stale pairs skipped) behind one call an event.
pub struct RaptrRadarLive {
    gateway: Option<RadarGateway>,
    ports: [u16; 2],
}

/// What `raptr_radar_live_next` gave.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
// The C names are the variants' (`RAPTR_LIVE_POSES`): the prefix is C's namespace.
#[allow(clippy::enum_variant_names)]
pub enum RaptrLiveKind {
    /// Nothing within the timeout.
    RaptrLiveNone = 0,
    /// A frame pair whose window was inferred: its poses are in the result.
    RaptrLivePoses = 1,
    /// A frame pair added to the window without inference: newer pairs were waiting.
    RaptrLiveSkipped = 2,
    /// Frames `frame_id .. frame_id + lost_frames` were lost on a radar: no window ends at
    /// them, and the next one restarts.
    RaptrLiveLost = 3,
    /// Both receivers have ended: nothing more will come.
    RaptrLiveEnded = 4,
}

/// One event of a live stream, with where its time went (milliseconds; 0 where it does not
/// apply).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RaptrLiveEvent {
    /// What happened.
    pub kind: RaptrLiveKind,
    /// The frame pair's index (bytes each radar sent before it / its frame bytes), or the
    /// first lost one.
    pub frame_id: u64,
    /// How many frames were lost (`RAPTR_LIVE_LOST`).
    pub lost_frames: u64,
    /// The window started afresh at this pair (after lost frames, or at the first).
    pub restarted: bool,
    /// From the later frame's last packet to the poses (`RAPTR_LIVE_POSES`).
    pub latency_ms: f64,
    /// From the pair's first bytes to the later frame's last packet.
    pub reassembly_ms: f64,
    /// Both radars' chains.
    pub chain_ms: f64,
    /// The model on the window.
    pub model_ms: f64,
}

impl RaptrLiveEvent {
    /// An event of `kind` with nothing else to say.
    fn empty(kind: RaptrLiveKind) -> Self {
        Self {
            kind,
            frame_id: 0,
            lost_frames: 0,
            restarted: false,
            latency_ms: 0.0,
            reassembly_ms: 0.0,
            chain_ms: 0.0,
            model_ms: 0.0,
        }
    }

    /// A gateway line's event.
    fn of_line(line: &StreamLine) -> Self {
        let kind = match (line.lost_frames, line.skipped) {
            (Some(_), _) => RaptrLiveKind::RaptrLiveLost,
            (None, true) => RaptrLiveKind::RaptrLiveSkipped,
            (None, false) => RaptrLiveKind::RaptrLivePoses,
        };
        let stages = line.stages_ms.as_ref();
        Self {
            kind,
            frame_id: line.frame_id,
            lost_frames: line.lost_frames.unwrap_or(0),
            restarted: line.restarted,
            latency_ms: line.latency_ms.unwrap_or(0.0),
            reassembly_ms: stages.map_or(0.0, |s| s.reassembly),
            chain_ms: stages.map_or(0.0, |s| s.chain),
            model_ms: stages.map_or(0.0, |s| s.model),
        }
    }
}

/// A UDP socket bound to the C string `addr` (an IP address and port; port 0 picks a free
/// one).
///
/// # Safety
/// `addr` is NULL or NUL-terminated.
unsafe fn bind(addr: *const c_char, what: &str) -> Result<UdpSocket, Failure> {
    // SAFETY: NULL or NUL-terminated, by the caller's contract.
    let text = unsafe { str_arg(addr, what) }?;
    let addr: SocketAddr = text.parse().map_err(|e| {
        Failure(
            RaptrStatus::RaptrInvalidArgument,
            format!("{what} {text:?}: {e} (expected an IP address and port)"),
        )
    })?;
    UdpSocket::bind(addr).map_err(|e| Failure(RaptrStatus::RaptrIo, format!("{what} {addr}: {e}")))
}

/// A new live stream on `model` into `*out` (NULL on failure): the radars and grid as
/// `raptr_radar_stream_new`'s, each radar's DCA1000 packets received on a UDP socket bound to
/// `hor_addr` and `ver_addr` (an IP address and port, `"127.0.0.1:4098"`, no host names; any
/// address: the caller chooses; port 0 picks a free one, see `raptr_radar_live_port`), packets of the DCA1000's 1466 bytes, the first pair's
/// frames within 25 ms of each other. With `every_frame` every pair's window is inferred,
/// however far behind; without it pairs that queued up while the model ran enter the window
/// without inference. A receiver thread per socket starts here.
///
/// # Safety
/// As `raptr_radar_stream_new`; `hor_addr` and `ver_addr` are NULL or NUL-terminated.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn raptr_radar_live_new(
    model: *const RaptrModel,
    hor_radar_json: *const c_char,
    ver_radar_json: *const c_char,
    grid: *const c_char,
    threshold: f32,
    hor_addr: *const c_char,
    ver_addr: *const c_char,
    every_frame: bool,
    out: *mut *mut RaptrRadarLive,
) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or writable, by the caller's contract.
        unsafe { clear_out(out) }?;
        // SAFETY: the caller's contract is this function's.
        let stream =
            unsafe { radar_stream(model, hor_radar_json, ver_radar_json, grid, threshold) }?;
        // SAFETY: NULL or NUL-terminated, by the caller's contract.
        let sockets = [unsafe { bind(hor_addr, "hor_addr") }?, unsafe {
            bind(ver_addr, "ver_addr")
        }?];
        let port = |s: &UdpSocket| s.local_addr().map_or(0, |a| a.port());
        let ports = [port(&sockets[0]), port(&sockets[1])];
        let radars = stream.radars().clone();
        let radios = LiveRadars::spawn(sockets, radars, UDP_PACKET_BYTES, ALIGN_TOLERANCE)?;
        let gateway = Some(RadarGateway::new(radios, stream, every_frame)?);
        // SAFETY: `out` was checked writable above.
        unsafe { *out = Box::into_raw(Box::new(RaptrRadarLive { gateway, ports })) };
        Ok(())
    })
}

/// The UDP port the horizontal (`view` 0) or vertical (1) radar's socket is bound to, or 0 for
/// NULL or another view.
///
/// # Safety
/// `live` is NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn raptr_radar_live_port(live: *const RaptrRadarLive, view: u32) -> u16 {
    // SAFETY: NULL or a live handle.
    let Some(live) = (unsafe { live.as_ref() }) else {
        return 0;
    };
    live.ports.get(view as usize).copied().unwrap_or(0)
}

/// Waits at most `timeout_ms` for the next event into `*event`; for `RAPTR_LIVE_POSES` the
/// window's poses go into `*out` (NULL otherwise). A window without poses (non-finite values,
/// an unusable frame) fills `*event` and returns its status as `raptr_stream_push` does; a
/// receiver's or the stream's failure returns its status with `*event` `RAPTR_LIVE_NONE`.
/// One thread at a time per live stream.
///
/// # Safety
/// `live` is NULL or a live handle; `event` and `out` point to writable storage.
#[no_mangle]
pub unsafe extern "C" fn raptr_radar_live_next(
    live: *mut RaptrRadarLive,
    timeout_ms: u32,
    event: *mut RaptrLiveEvent,
    out: *mut *mut RaptrResult,
) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or writable, by the caller's contract.
        unsafe { clear_out(out) }?;
        if event.is_null() {
            return Err(null("event"));
        }
        // SAFETY: non-NULL and writable, by the caller's contract.
        unsafe { *event = RaptrLiveEvent::empty(RaptrLiveKind::RaptrLiveNone) };
        // SAFETY: NULL or a live handle, used by this thread only.
        let live = unsafe { live.as_mut() }.ok_or_else(|| null("live"))?;
        let gateway = live.gateway.as_mut().ok_or_else(|| {
            Failure(
                RaptrStatus::RaptrInternal,
                "the live stream has ended".into(),
            )
        })?;
        let timeout = Duration::from_millis(timeout_ms.into());
        let Some(line) = gateway.next(timeout)? else {
            if gateway.ended() {
                // SAFETY: checked writable above.
                unsafe { *event = RaptrLiveEvent::empty(RaptrLiveKind::RaptrLiveEnded) };
            }
            return Ok(());
        };
        let happened = RaptrLiveEvent::of_line(&line);
        // SAFETY: checked writable above.
        unsafe { *event = happened };
        if happened.kind == RaptrLiveKind::RaptrLivePoses {
            let result = RaptrResult::of_line(line)?;
            // SAFETY: `out` was checked writable above.
            unsafe { *out = Box::into_raw(Box::new(result)) };
        }
        Ok(())
    })
}

/// Stops the receivers, waits for their threads and frees the live stream (NULL is allowed).
///
/// # Safety
/// `live` is NULL or a live handle of `raptr_radar_live_new`, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn raptr_radar_live_free(live: *mut RaptrRadarLive) {
    if live.is_null() {
        return;
    }
    // SAFETY: made by raptr_radar_live_new and not used afterwards, by the caller's contract.
    let mut live = unsafe { Box::from_raw(live) };
    if let Some(gateway) = live.gateway.take() {
        let _ = catch_unwind(AssertUnwindSafe(|| gateway.finish()));
    }
}
