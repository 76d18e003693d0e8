//! The radar front end (the `radar` feature): raw DCA1000 captures to heatmaps, as
//! `raptr.radar`.

use std::path::PathBuf;
use std::sync::Mutex;

use numpy::ndarray::Array3;
use numpy::{Complex32, IntoPyArray, PyArray3};
use pyo3::prelude::*;

use raptr::radar::{capture_heatmaps, CaptureFormat, Grid, HeatmapChain, RadarDescription, View};

use crate::errors::{raise, OrRaise};
use crate::estimator::to_python;
use crate::pool::on_process_pool;

/// A radar's description (`weights/radar/*.json`): its chirp, its array, its processing.
#[pyclass(frozen, module = "raptr._raptr", name = "RadarDescription")]
pub struct Description {
    inner: RadarDescription,
}

#[pymethods]
impl Description {
    /// Reads the description file at `path`.
    #[new]
    fn new(path: PathBuf) -> PyResult<Self> {
        Ok(Self {
            inner: RadarDescription::load(&path).or_raise()?,
        })
    }

    /// A description from its JSON text.
    #[staticmethod]
    fn from_json(text: &str) -> PyResult<Self> {
        Ok(Self {
            inner: RadarDescription::from_json(text).or_raise()?,
        })
    }

    /// Bytes of one frame of the capture.
    #[getter]
    fn frame_bytes(&self) -> usize {
        self.inner.frame_bytes()
    }

    /// Range resolution, m.
    #[getter]
    fn range_resolution_m(&self) -> f64 {
        self.inner.range_resolution_m()
    }

    /// The description, as a dict.
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &self.inner)
    }
}

/// A capture's format from Python: `"bin"` or `"udp"` (with its packet size; None: 1466).
fn capture_format(format: &str, packet_bytes: Option<usize>) -> PyResult<CaptureFormat> {
    match format {
        "bin" => Ok(CaptureFormat::Bin),
        "udp" => Ok(CaptureFormat::Udp {
            packet_bytes: packet_bytes.unwrap_or(raptr::radar::udp::UDP_PACKET_BYTES),
        }),
        other => Err(raise(
            "OptionsError",
            format!("format {other:?}: \"bin\" or \"udp\""),
            None,
        )),
    }
}

/// The raw frames of a capture file, one at a time (memory: one frame): iterate for complex64
/// arrays `[chirps, rx, adc_samples]`. A UDP frame that lost packets is an error naming it.
#[pyclass(module = "raptr._raptr")]
pub struct CaptureReader {
    inner: Mutex<raptr::radar::CaptureReader>,
    shape: (usize, usize, usize),
}

#[pymethods]
impl CaptureReader {
    /// Opens the capture at `path` of `description`'s radar (`format` `"bin"` or `"udp"`).
    #[new]
    #[pyo3(signature = (path, description, *, format="bin", packet_bytes=None))]
    fn new(
        path: PathBuf,
        description: &Description,
        format: &str,
        packet_bytes: Option<usize>,
    ) -> PyResult<Self> {
        let radar = &description.inner;
        let format = capture_format(format, packet_bytes)?;
        let inner = raptr::radar::CaptureReader::open(&path, radar, format).or_raise()?;
        Ok(Self {
            inner: Mutex::new(inner),
            shape: (radar.chirps_per_frame, radar.rx, radar.adc_samples),
        })
    }

    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    fn __next__<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray3<Complex32>>>> {
        let frame = py
            .detach(|| {
                self.inner
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .next_frame()
            })
            .or_raise()?;
        frame
            .map(|f| {
                Array3::from_shape_vec(self.shape, f.samples)
                    .map(|a| a.into_pyarray(py))
                    .map_err(|e| raise("TensorError", format!("a frame: {e}"), None))
            })
            .transpose()
    }
}

/// Every frame of the capture at `path` (`format` `"bin"`: the DCA1000's file; `"udp"`: its
/// packets back to back, reassembled by their byte counts) through the chain onto the `grid`
/// preset (`"mmvr"`, `"hiber"`) of `view` (`"horizontal"`, `"vertical"`): `[N, D, L]` float32.
/// `packet_bytes`: of one UDP packet, header included (None: the DCA1000's 1466). A frame that
/// lost packets is an error naming it.
#[pyfunction]
#[pyo3(signature = (path, description, *, grid="mmvr", view="horizontal", format="bin", packet_bytes=None))]
pub fn radar_heatmaps<'py>(
    py: Python<'py>,
    path: PathBuf,
    description: &Description,
    grid: &str,
    view: &str,
    format: &str,
    packet_bytes: Option<usize>,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let view = match view {
        "horizontal" => View::Horizontal,
        "vertical" => View::Vertical,
        other => {
            return Err(raise(
                "OptionsError",
                format!("view {other:?}: \"horizontal\" or \"vertical\""),
                None,
            ))
        }
    };
    let format = capture_format(format, packet_bytes)?;
    let radar = &description.inner;
    let (maps, grid) = py
        .detach(|| {
            on_process_pool(|| {
                let grid = Grid::preset(grid, view)?;
                let chain = HeatmapChain::new(radar, &grid)?;
                Ok((capture_heatmaps(&path, radar, &chain, format)?, grid))
            })
        })
        .or_raise()?;
    let (rows, columns) = (grid.rows, grid.columns);
    let flat: Vec<f32> = maps.into_iter().flatten().collect();
    let n = flat.len() / (rows * columns).max(1);
    let array = Array3::from_shape_vec((n, rows, columns), flat)
        .map_err(|e| raise("TensorError", format!("heatmaps: {e}"), None))?;
    Ok(array.into_pyarray(py))
}
