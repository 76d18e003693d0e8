//! raptr: an inference engine for RAPTR, radar-based 3D human pose estimation.
//!
//! [`config`] is the model's contract in types; [`model`] the forward pass, with one module per
//! block of the paper (backbone, input projection, positions, encoder, pseudo-3D attention, the
//! decoder layer, pose and joint decoders); [`weights`] the weight sources (safetensors, ONNX,
//! the store that checks them); [`estimator`] and [`stream`] the embedding API (the stream built of
//! [`window`], [`track`] and the estimator's frame operations), [`bundled`] the
//! demo model and calibrations compiled in; [`coords`]
//! normalised, metric, world, camera and image coordinates. Apart from the model: input files
//! ([`input`]), NumPy arrays ([`npy`]), datasets ([`data`], [`dataset`], [`synth`]), evaluation and its metrics ([`eval`], with
//! [`assignment`]), the reports' types ([`report`]), the radar front
//! end ([`radar`]) and figures ([`render`]).

#![warn(missing_docs)]

pub mod assignment;
pub mod bundled;
pub mod config;
pub mod coords;
pub mod data;
pub mod dataset;
pub mod digest;
pub mod error;
pub mod estimator;
pub mod eval;
pub mod input;
pub mod model;
pub mod npy;
#[cfg(feature = "radar")]
pub mod radar;
#[cfg(feature = "render")]
pub mod render;
pub mod report;
pub mod stream;
pub mod synth;
pub mod track;
pub mod weights;
pub mod window;

/// The tensor crate of [`Model::forward`]'s tensors, re-exported so that callers use the version
/// raptr was built with.
pub use candle_core;
/// The array crate of [`Estimator::infer`]'s and [`PoseStream::push`]'s arrays, re-exported so
/// that callers use the version raptr was built with.
pub use ndarray;

pub use model::position;
/// ONNX weight import (feature `onnx`).
#[cfg(feature = "onnx")]
pub mod onnx {
    pub use crate::model::read_onnx;
}

pub use config::{Config, Preprocess};
pub use coords::Calibration;
pub use error::{Error, Result, SampleError, SampleErrorKind};
pub use estimator::{
    Estimator, InferOptions, InferOptionsBuilder, Joint, Pose, PreparedFrame, SampleOutcome,
};
pub use model::{LoadOptions, Model, ModelOutput, Stages, Workspace, MAX_THREADS};
pub use raptr_kernels::{Isa, KernelPath, PathError, KERNELS_VAR};
pub use stream::{PoseStream, WindowPoses};

/// The README's Rust example runs as a doc test, so that the front page stays true.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
struct ReadmeExample;

/// Any Rust block of the library guide compiles and runs as a doc test.
#[cfg(doctest)]
#[doc = include_str!("../docs/library.md")]
struct LibraryGuide;
