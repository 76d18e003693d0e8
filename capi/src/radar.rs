//! Raw radar frames to poses (the `radar` feature): a stream that runs each radar's frame
//! through its chain onto the model's grids, then the window.

use std::ffi::c_char;
use std::sync::Arc;

use raptr::radar::{Grid, RadarDescription, RadarPoseStream, View};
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
        // SAFETY: NULL or a live handle.
        let model = unsafe { model.as_ref() }.ok_or_else(|| null("model"))?;
        // SAFETY: NUL-terminated, by the caller's contract.
        let hor =
            RadarDescription::from_json(unsafe { str_arg(hor_radar_json, "hor_radar_json") }?)?;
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
        let stream = RadarPoseStream::new(Arc::clone(estimator), [hor, ver], grids, options)?;
        // SAFETY: `out` was checked writable above.
        unsafe { *out = Box::into_raw(Box::new(RaptrRadarStream { stream })) };
        Ok(())
    })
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
