//! From flags to the library's objects: the weights (with what a report says of them), the
//! calibration, the estimator and its options. The ranges of options are the library's to
//! check; a refusal is shown with the flag that set the option.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::Path;

use raptr::config::ViewPreprocess;
use raptr::coords::Calibration;
use raptr::report::WeightsInfo;
use raptr::weights::WeightFile;
use raptr::{bundled, Estimator, InferOptions, KernelPath, LoadOptions, Model, KERNELS_VAR};

use crate::args::{BatchArgs, ModelArgs};
use crate::failure::{option_flag, usage, Failure};

/// Reads a weight file (or the bundled model) with what the report header says of it.
pub fn load_weights(
    path: Option<&Path>,
    onnx_config: Option<&Path>,
) -> Result<(WeightFile, WeightsInfo), Failure> {
    match path {
        Some(path) => {
            let file = Model::read_weights_with(path, onnx_config).map_err(option_flag)?;
            let info = WeightsInfo::of(path, &file)?;
            Ok((file, info))
        }
        None => Ok((bundled::weights()?, WeightsInfo::bundled())),
    }
}

/// The address `addr` that flag `flag` names (`stream --listen`, `live --hor-udp`, `send
/// --hor-udp`, ...): every address it resolves to must be loopback unless `any_host`, which the
/// flag `any_flag` (`--listen-any`, `--remote`) sets.
pub fn loopback_address(
    flag: &str,
    addr: &str,
    any_host: bool,
    any_flag: &str,
) -> Result<SocketAddr, Failure> {
    let addrs: Vec<SocketAddr> = addr
        .to_socket_addrs()
        .map_err(|e| usage(format!("{flag} {addr}: {e} (expected HOST:PORT)")))?
        .collect();
    let Some(&first) = addrs.first() else {
        return Err(usage(format!("{flag} {addr}: resolves to no address")));
    };
    if let Some(other) = addrs.iter().find(|a| !a.ip().is_loopback()) {
        if !any_host {
            return Err(usage(format!(
                "{flag} {addr} ({other}) is not a loopback address: add {any_flag} to allow \
                 other hosts"
            )));
        }
    }
    Ok(first)
}

/// Reads a calibration file, or the bundled one.
pub fn load_calibration(path: Option<&Path>) -> Result<Calibration, Failure> {
    Ok(match path {
        Some(path) => Calibration::load(path)?,
        None => bundled::calibration()?,
    })
}

impl ModelArgs {
    /// The files these flags name: weights, their ONNX config, calibration, preprocessing.
    pub fn files(&self) -> [Option<&Path>; 4] {
        [
            &self.weights,
            &self.onnx_config,
            &self.calib,
            &self.preprocess,
        ]
        .map(|p| p.as_deref())
    }

    /// Checks the flags, loads the model (on its own pool of `--threads` workers), calibration
    /// and preprocessing.
    pub fn load(&self) -> Result<(Estimator, InferOptions, WeightsInfo), Failure> {
        let options = InferOptions {
            threshold: self.threshold,
            max_people: self.max_people,
            initial_poses: false,
            max_non_finite: self.max_non_finite,
        };
        options.validate().map_err(option_flag)?;
        let kernels = match &self.kernels {
            Some(name) => KernelPath::from_name(name).map_err(|e| usage(format!("--kernels: {e}"))),
            None => KernelPath::from_env().map_err(|e| usage(format!("{KERNELS_VAR}: {e}"))),
        }?;
        let load_options = LoadOptions {
            kernels,
            threads: self.threads,
        };
        // Before any file is read: `--threads 100000` is refused at once.
        // The library's messages name the option (`threads ...`): here it is a flag.
        load_options.validate().map_err(option_flag)?;
        let (weight_file, weights) =
            load_weights(self.weights.as_deref(), self.onnx_config.as_deref())?;
        let model = Model::from_weights_with(weight_file, &load_options)?;
        let mut estimator = Estimator::new(model, load_calibration(self.calib.as_deref())?);
        if let Some(path) = &self.preprocess {
            let text = std::fs::read_to_string(path).map_err(|source| raptr::Error::Io {
                path: path.clone(),
                source,
            })?;
            let pre: ViewPreprocess = serde_json::from_str(&text)
                .map_err(|e| usage(format!("--preprocess {}: {e}", path.display())))?;
            pre.check()
                .map_err(|e| usage(format!("--preprocess {}: {e}", path.display())))?;
            estimator = estimator.with_preprocess(pre);
        }
        Ok((estimator, options, weights))
    }
}

impl BatchArgs {
    /// The batch size, checked by the library before anything is read.
    pub fn batch_size(&self) -> Result<usize, Failure> {
        raptr::input::check_batch_size(self.batch_size).map_err(option_flag)?;
        Ok(self.batch_size)
    }
}
