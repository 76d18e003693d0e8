//! raptr's Python bindings: the native module `raptr._raptr`, which the package `raptr`
//! re-exports. Each class and function wires the library (`raptr`): none reimplements it.
//! Every call into the engine releases the GIL.

use pyo3::prelude::*;

mod arrays;
mod errors;
mod estimator;
mod eval;
mod files;
mod pool;
#[cfg(feature = "radar")]
mod radar;
mod stream;

/// The native module.
#[pymodule]
fn _raptr(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<estimator::Estimator>()?;
    m.add_class::<estimator::Pose>()?;
    m.add_class::<estimator::SampleError>()?;
    m.add_class::<estimator::SampleResult>()?;
    m.add_class::<estimator::BatchResult>()?;
    m.add_class::<stream::PoseStream>()?;
    m.add_class::<files::HeatmapReader>()?;
    m.add_class::<eval::Dataset>()?;
    m.add_class::<eval::Sample>()?;
    m.add_class::<eval::EvalReport>()?;
    m.add_function(wrap_pyfunction!(files::read_heatmaps, m)?)?;
    m.add_function(wrap_pyfunction!(eval::open_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(eval::evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(eval::synthesize, m)?)?;
    m.add_function(wrap_pyfunction!(estimator::_input_address, m)?)?;
    #[cfg(feature = "radar")]
    {
        m.add_class::<radar::Description>()?;
        m.add_class::<radar::CaptureReader>()?;
        m.add_function(wrap_pyfunction!(radar::radar_heatmaps, m)?)?;
    }
    Ok(())
}
