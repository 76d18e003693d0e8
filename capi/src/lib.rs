//! The C ABI of raptr (`include/raptr.h`, generated from this file by cbindgen).
//!
//! Handles are opaque: a model (`RaptrModel`), a stream of frame pairs bound to a model
//! (`RaptrStream`) and the poses of one window (`RaptrResult`). Every call that can fail
//! returns a [`RaptrStatus`]; the message of the last failure on the calling thread is
//! [`raptr_last_error`]. Input buffers belong to the caller and are read during the call only;
//! their lengths are checked against the model. No Rust panic crosses the boundary: one becomes
//! `RAPTR_PANIC`.
//!
//! Thread safety: a model may be used from any number of threads at once (streams on it, from
//! their own threads); a stream by one thread at a time; a result is immutable and may be read
//! from any thread. Freeing a model while streams on it live is allowed: they keep it alive.

#![warn(missing_docs)]

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::Arc;

use ndarray::ArrayView2;
use raptr::report::StreamLine;
use raptr::{
    Calibration, Estimator, InferOptions, LoadOptions, Model, Pose, PoseStream, SampleErrorKind,
    WindowPoses,
};

#[cfg(feature = "radar")]
mod radar;

/// The version of this ABI: raised whenever a signature or a struct changes.
pub const RAPTR_ABI_VERSION: u32 = 3;

/// The most worker threads `raptr_model_load` takes (`raptr::MAX_THREADS`); more is refused
/// with `RAPTR_INVALID_ARGUMENT` before the weights are read.
pub const RAPTR_MAX_THREADS: usize = 1024;
const _: () = assert!(RAPTR_MAX_THREADS == raptr::MAX_THREADS);

/// What a call did.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RaptrStatus {
    /// Success.
    RaptrOk = 0,
    /// A required pointer argument is NULL.
    RaptrNullArgument = 1,
    /// An argument is out of its range: a buffer length, an index, a threshold, a string that
    /// is not UTF-8.
    RaptrInvalidArgument = 2,
    /// A file could not be read.
    RaptrIo = 3,
    /// The weight file or its config is unusable, or does not match itself.
    RaptrBadWeights = 4,
    /// The calibration file is unusable.
    RaptrBadCalibration = 5,
    /// The input is unusable: a frame id that does not increase, a wrong shape.
    RaptrBadInput = 6,
    /// The frame entered the window, but its window has no poses: too many non-finite values
    /// in a view.
    RaptrNonFiniteInput = 7,
    /// The frame entered the window, but the model's output for it is not finite.
    RaptrNonFiniteOutput = 8,
    /// The frame entered the window, but its window failed otherwise.
    RaptrSampleFailed = 9,
    /// An internal error (a bug): the message says more.
    RaptrInternal = 10,
    /// A panic was caught at the boundary (a bug).
    RaptrPanic = 11,
    /// The frame entered the window, but one frame of its window is unusable (too many
    /// non-finite values, or constant, as a dropped frame): every window holding it fails.
    RaptrBadFrame = 12,
}

/// The shapes a model expects.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RaptrModelInfo {
    /// Frames per window, T.
    pub frames: usize,
    /// Horizontal view: depth rows D and lateral columns W (`hor_len` = D * W).
    pub hor_rows: usize,
    /// See `hor_rows`.
    pub hor_cols: usize,
    /// Vertical view: depth rows D and lateral columns H (`ver_len` = D * H).
    pub ver_rows: usize,
    /// See `ver_rows`.
    pub ver_cols: usize,
    /// Joints per pose, K (`world_len` of `raptr_result_pose` is at least 3 * K).
    pub joints: usize,
}

/// A loaded model with its calibration and preprocessing.
pub struct RaptrModel {
    estimator: Arc<Estimator>,
}

/// A stream of frame pairs from one pair of radars.
pub struct RaptrStream {
    stream: PoseStream,
}

/// The poses of the window that ends at one pushed frame.
pub struct RaptrResult {
    frame_id: u64,
    poses: Vec<Pose>,
    json: CString,
}

impl RaptrResult {
    /// The result of a pushed window, or the status and message of why it has no poses.
    fn of_window(window: WindowPoses) -> Result<Self, Failure> {
        Self::of_line(window.line())
    }

    /// The result of a window's line (its JSON kept as it is), or the status and message of
    /// why the window has no poses.
    fn of_line(line: StreamLine) -> Result<Self, Failure> {
        let frame_id = line.frame_id;
        // The stream's own line type: f32 values print as they read back.
        let json = line.to_json();
        if let Some(e) = line.error {
            let status = match e.kind {
                SampleErrorKind::NonFiniteInput => RaptrStatus::RaptrNonFiniteInput,
                SampleErrorKind::NonFiniteOutput => RaptrStatus::RaptrNonFiniteOutput,
                SampleErrorKind::BadFrame => RaptrStatus::RaptrBadFrame,
                _ => RaptrStatus::RaptrSampleFailed,
            };
            return Err(Failure(status, format!("frame {frame_id}: {e}")));
        }
        Ok(Self {
            frame_id,
            poses: line.poses.unwrap_or_default(),
            json: CString::new(json).expect("JSON has no NUL"),
        })
    }

    /// Pose `index`, or an error naming how many the result has.
    fn pose(&self, index: usize) -> Result<&Pose, Failure> {
        self.poses.get(index).ok_or_else(|| {
            Failure(
                RaptrStatus::RaptrInvalidArgument,
                format!("pose {index}: the result has {}", self.poses.len()),
            )
        })
    }
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(message: &str) {
    let text = CString::new(message.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = text);
}

/// A failure: its status and message.
struct Failure(RaptrStatus, String);

impl From<raptr::Error> for Failure {
    fn from(e: raptr::Error) -> Self {
        let status = match &e {
            raptr::Error::Config(_) | raptr::Error::Weights { .. } => RaptrStatus::RaptrBadWeights,
            raptr::Error::Calibration(_) => RaptrStatus::RaptrBadCalibration,
            raptr::Error::Input(_) => RaptrStatus::RaptrBadInput,
            raptr::Error::Options(_) => RaptrStatus::RaptrInvalidArgument,
            raptr::Error::Io { .. } => RaptrStatus::RaptrIo,
            _ => RaptrStatus::RaptrInternal,
        };
        Failure(status, e.to_string())
    }
}

/// Runs `body`, turning its failure or panic into a status and the thread's last error.
fn guard(body: impl FnOnce() -> Result<(), Failure>) -> RaptrStatus {
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => RaptrStatus::RaptrOk,
        Ok(Err(Failure(status, message))) => {
            set_last_error(&message);
            status
        }
        Err(_) => {
            set_last_error("a panic was caught at the C boundary (a bug in raptr)");
            RaptrStatus::RaptrPanic
        }
    }
}

/// Checks an out-parameter and sets it to NULL until the call succeeds.
///
/// # Safety
/// `out` is NULL or points to writable storage.
unsafe fn clear_out<T>(out: *mut *mut T) -> Result<(), Failure> {
    if out.is_null() {
        return Err(null("out"));
    }
    // SAFETY: non-NULL and writable, by this function's contract.
    unsafe { *out = std::ptr::null_mut() };
    Ok(())
}

/// Frees a handle made by `Box::into_raw`; NULL is allowed.
///
/// # Safety
/// `handle` is NULL or made by `Box::into_raw` and not used afterwards.
unsafe fn free_handle<T>(handle: *mut T) {
    if !handle.is_null() {
        // SAFETY: made by Box::into_raw and freed once, by this function's contract.
        drop(unsafe { Box::from_raw(handle) });
    }
}

fn null(what: &str) -> Failure {
    Failure(RaptrStatus::RaptrNullArgument, format!("{what} is NULL"))
}

/// A C string argument as a path.
///
/// # Safety
/// `s` is NULL or a NUL-terminated string valid for the call.
unsafe fn path_arg<'a>(s: *const c_char, what: &str) -> Result<&'a Path, Failure> {
    // SAFETY: as this function's contract.
    unsafe { str_arg(s, what) }.map(Path::new)
}

/// A C string argument as UTF-8 text.
///
/// # Safety
/// `s` is NULL or a NUL-terminated string valid for the call.
unsafe fn str_arg<'a>(s: *const c_char, what: &str) -> Result<&'a str, Failure> {
    if s.is_null() {
        return Err(null(what));
    }
    // SAFETY: non-NULL and NUL-terminated, by the caller's contract.
    unsafe { CStr::from_ptr(s) }.to_str().map_err(|_| {
        Failure(
            RaptrStatus::RaptrInvalidArgument,
            format!("{what} is not UTF-8"),
        )
    })
}

/// The version of the ABI this library implements ([`RAPTR_ABI_VERSION`] of its header).
/// Thread-safe.
#[no_mangle]
pub extern "C" fn raptr_abi_version() -> u32 {
    RAPTR_ABI_VERSION
}

/// The message of the last failed call on this thread ("" before any). The pointer stays valid
/// until the next failed call on this thread. Thread-safe (each thread has its own).
#[no_mangle]
pub extern "C" fn raptr_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// Loads a weight file (`.safetensors`, or `.onnx` when the library is built with its `onnx`
/// feature; otherwise an `.onnx` file is refused saying so) and a calibration JSON into `*out`,
/// the model running on its own pool of `threads` workers (0: the process's shared pool, one
/// worker per core; at most `RAPTR_MAX_THREADS`). On failure `*out` is NULL. Thread-safe.
///
/// # Safety
/// `weights` and `calibration` are NUL-terminated strings; `out` points to writable storage.
#[no_mangle]
pub unsafe extern "C" fn raptr_model_load(
    weights: *const c_char,
    calibration: *const c_char,
    threads: usize,
    out: *mut *mut RaptrModel,
) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or writable, by the caller's contract.
        unsafe { clear_out(out) }?;
        // SAFETY: NUL-terminated or NULL, by the caller's contract.
        let weights = unsafe { path_arg(weights, "weights") }?;
        // SAFETY: as above.
        let calibration = unsafe { path_arg(calibration, "calibration") }?;
        let options = LoadOptions {
            threads: (threads > 0).then_some(threads),
            ..LoadOptions::default()
        };
        let model = Model::load_with(weights, &options)?;
        let estimator = Estimator::new(model, Calibration::load(calibration)?);
        let model = Box::new(RaptrModel {
            estimator: Arc::new(estimator),
        });
        // SAFETY: `out` was checked writable above.
        unsafe { *out = Box::into_raw(model) };
        Ok(())
    })
}

/// The shapes `model` expects, into `*info`. Thread-safe.
///
/// # Safety
/// `model` is NULL or a live handle of `raptr_model_load`; `info` points to writable storage.
#[no_mangle]
pub unsafe extern "C" fn raptr_model_info(
    model: *const RaptrModel,
    info: *mut RaptrModelInfo,
) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or a live handle, by the caller's contract.
        let model = unsafe { model.as_ref() }.ok_or_else(|| null("model"))?;
        if info.is_null() {
            return Err(null("info"));
        }
        let cfg = model.estimator.model().config();
        // SAFETY: non-NULL and writable, by the caller's contract.
        unsafe {
            *info = RaptrModelInfo {
                frames: cfg.num_frames,
                hor_rows: cfg.hor_shape[0],
                hor_cols: cfg.hor_shape[1],
                ver_rows: cfg.ver_shape[0],
                ver_cols: cfg.ver_shape[1],
                joints: cfg.num_joints,
            }
        };
        Ok(())
    })
}

/// Frees a model (NULL is allowed). Streams on it keep it alive until they are freed.
///
/// # Safety
/// `model` is NULL or a live handle of `raptr_model_load`, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn raptr_model_free(model: *mut RaptrModel) {
    // SAFETY: NULL or made by raptr_model_load and not used afterwards, by the caller's contract.
    unsafe { free_handle(model) }
}

/// A new stream on `model` reporting poses whose score is at least `threshold` (in [0, 1]),
/// into `*out` (NULL on failure). Thread-safe for the model.
///
/// # Safety
/// `model` is NULL or a live handle; `out` points to writable storage.
#[no_mangle]
pub unsafe extern "C" fn raptr_stream_new(
    model: *const RaptrModel,
    threshold: f32,
    out: *mut *mut RaptrStream,
) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or writable, by the caller's contract.
        unsafe { clear_out(out) }?;
        // SAFETY: NULL or a live handle.
        let model = unsafe { model.as_ref() }.ok_or_else(|| null("model"))?;
        let options = InferOptions {
            threshold,
            ..InferOptions::default()
        };
        let stream = PoseStream::new(Arc::clone(&model.estimator), options)?;
        // SAFETY: `out` was checked writable above.
        unsafe { *out = Box::into_raw(Box::new(RaptrStream { stream })) };
        Ok(())
    })
}

/// A caller's buffer of `len` floats as a `[rows, cols]` view, checked.
///
/// # Safety
/// `data` is NULL or points to `len` readable floats for the lifetime `'a`.
unsafe fn view_arg<'a>(
    data: *const f32,
    len: usize,
    [rows, cols]: [usize; 2],
    what: &str,
) -> Result<ArrayView2<'a, f32>, Failure> {
    if data.is_null() {
        return Err(null(what));
    }
    if len != rows * cols {
        return Err(Failure(
            RaptrStatus::RaptrInvalidArgument,
            format!(
                "{what} has {len} floats; the model expects {rows} x {cols} = {}",
                rows * cols
            ),
        ));
    }
    // SAFETY: `data` points to `len` = rows * cols readable floats, by the caller's contract.
    let slice = unsafe { std::slice::from_raw_parts(data, len) };
    Ok(ArrayView2::from_shape((rows, cols), slice).expect("len = rows * cols"))
}

/// Pushes frame `frame_id` (raw power, row-major: `hor` D x W floats, `ver` D x H) and puts the
/// poses of the window ending at it into `*out` (NULL on failure). Frame ids must increase; a gap
/// starts a new window. `RAPTR_BAD_INPUT` and `RAPTR_INVALID_ARGUMENT` leave the stream as it
/// was; `RAPTR_NON_FINITE_INPUT`, `RAPTR_NON_FINITE_OUTPUT` and `RAPTR_SAMPLE_FAILED` mean the
/// frame entered the window but its window has no poses. One thread at a time per stream.
///
/// # Safety
/// `stream` is NULL or a live handle; `hor` and `ver` point to `hor_len` and `ver_len` readable
/// floats; `out` points to writable storage.
#[no_mangle]
pub unsafe extern "C" fn raptr_stream_push(
    stream: *mut RaptrStream,
    frame_id: u64,
    hor: *const f32,
    hor_len: usize,
    ver: *const f32,
    ver_len: usize,
    out: *mut *mut RaptrResult,
) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or writable, by the caller's contract.
        unsafe { clear_out(out) }?;
        // SAFETY: NULL or a live handle, used by this thread only.
        let stream = unsafe { stream.as_mut() }.ok_or_else(|| null("stream"))?;
        let cfg = stream.stream.config();
        let (hor_shape, ver_shape) = (cfg.hor_shape, cfg.ver_shape);
        // SAFETY: buffers of the stated lengths, by the caller's contract.
        let hor = unsafe { view_arg(hor, hor_len, hor_shape, "hor") }?;
        // SAFETY: as above.
        let ver = unsafe { view_arg(ver, ver_len, ver_shape, "ver") }?;
        let window = stream.stream.push(frame_id, hor, ver)?;
        let result = RaptrResult::of_window(window)?;
        // SAFETY: `out` was checked writable above.
        unsafe { *out = Box::into_raw(Box::new(result)) };
        Ok(())
    })
}

/// Forgets the stream's window: the next frame starts a new recording.
///
/// # Safety
/// `stream` is NULL or a live handle, used by this thread only.
#[no_mangle]
pub unsafe extern "C" fn raptr_stream_reset(stream: *mut RaptrStream) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or a live handle.
        let stream = unsafe { stream.as_mut() }.ok_or_else(|| null("stream"))?;
        stream.stream.reset();
        Ok(())
    })
}

/// Frees a stream (NULL is allowed).
///
/// # Safety
/// `stream` is NULL or a live handle of `raptr_stream_new`, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn raptr_stream_free(stream: *mut RaptrStream) {
    // SAFETY: NULL or made by raptr_stream_new and not used afterwards, by the caller's contract.
    unsafe { free_handle(stream) }
}

/// The frame the result's window ends at; 0 for NULL.
///
/// # Safety
/// `result` is NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn raptr_result_frame_id(result: *const RaptrResult) -> u64 {
    // SAFETY: NULL or a live handle.
    unsafe { result.as_ref() }.map_or(0, |r| r.frame_id)
}

/// Number of poses in the result, highest score first; 0 for NULL.
///
/// # Safety
/// `result` is NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn raptr_result_count(result: *const RaptrResult) -> usize {
    // SAFETY: NULL or a live handle.
    unsafe { result.as_ref() }.map_or(0, |r| r.poses.len())
}

/// Pose `index`: its score into `*score` and its K joints' world coordinates (metres, x y z
/// per joint) into `world`, which holds `world_len` >= 3 K doubles.
///
/// # Safety
/// `result` is NULL or a live handle; `score` points to a writable float; `world` to
/// `world_len` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn raptr_result_pose(
    result: *const RaptrResult,
    index: usize,
    score: *mut f32,
    world: *mut f64,
    world_len: usize,
) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or a live handle.
        let result = unsafe { result.as_ref() }.ok_or_else(|| null("result"))?;
        if score.is_null() {
            return Err(null("score"));
        }
        if world.is_null() {
            return Err(null("world"));
        }
        let pose = result.pose(index)?;
        let need = 3 * pose.joints.len();
        if world_len < need {
            return Err(Failure(
                RaptrStatus::RaptrInvalidArgument,
                format!("world holds {world_len} doubles; the pose needs {need}"),
            ));
        }
        // SAFETY: `world` holds `world_len` >= need writable doubles, `score` one float.
        let out = unsafe { std::slice::from_raw_parts_mut(world, need) };
        for (o, j) in out.chunks_exact_mut(3).zip(&pose.joints) {
            o.copy_from_slice(&j.world);
        }
        // SAFETY: as above.
        unsafe { *score = pose.score };
        Ok(())
    })
}

/// The track id of pose `index` into `*track`: the same person keeps its id from frame to frame
/// of a stream (a gap or `raptr_stream_reset` starts new ids).
///
/// # Safety
/// `result` is NULL or a live handle; `track` points to a writable `uint64_t`.
#[no_mangle]
pub unsafe extern "C" fn raptr_result_track(
    result: *const RaptrResult,
    index: usize,
    track: *mut u64,
) -> RaptrStatus {
    guard(|| {
        // SAFETY: NULL or a live handle.
        let result = unsafe { result.as_ref() }.ok_or_else(|| null("result"))?;
        if track.is_null() {
            return Err(null("track"));
        }
        let pose = result.pose(index)?;
        // SAFETY: non-NULL and writable, by the caller's contract.
        unsafe { *track = pose.track.unwrap_or_default() };
        Ok(())
    })
}

/// The result as JSON (`{"frame_id", "poses": [...]}`, the poses as in raptr-infer's report),
/// owned by the result; NULL for NULL.
///
/// # Safety
/// `result` is NULL or a live handle; the string lives as long as the result.
#[no_mangle]
pub unsafe extern "C" fn raptr_result_json(result: *const RaptrResult) -> *const c_char {
    // SAFETY: NULL or a live handle.
    unsafe { result.as_ref() }.map_or(std::ptr::null(), |r| r.json.as_ptr())
}

/// Frees a result (NULL is allowed).
///
/// # Safety
/// `result` is NULL or a live handle of `raptr_stream_push`, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn raptr_result_free(result: *mut RaptrResult) {
    // SAFETY: NULL or made by raptr_stream_push and not used afterwards, by the caller's contract.
    unsafe { free_handle(result) }
}
