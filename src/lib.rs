//! raptr: an inference engine for RAPTR, radar-based 3D human pose estimation.
//!
//! The modules follow the paper top-down: [`config`], the backbone, positions, encoder and
//! decoders (internal), [`model`] (the forward pass), [`coords`] (normalised, metric, world,
//! camera and image coordinates), then weight loading ([`weights`]).

mod backbone;
pub mod config;
pub mod coords;
pub mod data;
pub mod dataset;
mod decoder;
mod encoder;
pub mod error;
pub mod estimator;
pub mod eval;
pub mod input;
pub mod model;
mod nn;
#[cfg(feature = "onnx")]
pub mod onnx;
pub mod position;
#[cfg(feature = "radar")]
pub mod radar;
#[cfg(feature = "render")]
pub mod render;
pub mod stream;
pub mod synth;
pub mod weights;

pub use config::{Config, Preprocess};
pub use coords::Calibration;
pub use error::{Error, Result, SampleError, SampleErrorKind};
pub use estimator::{Estimator, InferOptions, InferOptionsBuilder, Joint, Pose, SampleOutcome};
pub use model::{LoadOptions, Model, ModelOutput, Stages};
pub use raptr_kernels::{Isa, KernelPath, PathError, KERNELS_VAR};
pub use stream::{PoseStream, WindowPoses};
