//! What raptr ships compiled in, so that it runs with nothing beside it: the demo model
//! (`weights/bundled/model.safetensors`: trained on synthetic scenes only, for demonstration,
//! not for real radar data) and the calibrations of MMVR (`weights/fixtures/calib.json`) and
//! HIBER (`weights/fixtures/calib-hiber.json`).

use std::path::Path;

use crate::coords::Calibration;
use crate::error::Result;
use crate::weights::WeightFile;

/// The demo model's safetensors bytes (the `mmvr-demo` preset: 256 x 128 maps, COCO-17).
pub const MODEL: &[u8] = include_bytes!("../weights/bundled/model.safetensors");
/// How reports and errors name [`MODEL`].
pub const MODEL_NAME: &str = "<bundled demo model>";
/// MMVR's calibration: its axes, the camera's intrinsics and RETR's extrinsics (R79, t79).
pub const CALIBRATION: &str = include_str!("../weights/fixtures/calib.json");
/// HIBER's calibration: its axes (5 cm cells, the radar at row 160); no camera.
pub const HIBER_CALIBRATION: &str = include_str!("../weights/fixtures/calib-hiber.json");

/// The demo model's weight file.
pub fn weights() -> Result<WeightFile> {
    WeightFile::from_bytes(MODEL, Path::new(MODEL_NAME))
}

/// MMVR's calibration ([`CALIBRATION`]).
pub fn calibration() -> Result<Calibration> {
    Calibration::from_json(CALIBRATION)
}

/// HIBER's calibration ([`HIBER_CALIBRATION`]).
pub fn hiber_calibration() -> Result<Calibration> {
    Calibration::from_json(HIBER_CALIBRATION)
}
