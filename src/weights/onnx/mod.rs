//! ONNX weight import: the weights and config of a `torch.onnx.export` of a RAPTR model.
//!
//! The engine runs its own forward pass; only the initializers and the config come from the
//! ONNX file. The loader asks for every contract tensor (name and shape, as the model requests
//! them) and [`resolve`] answers from the graph's data flow, whatever the exporter renamed,
//! transposed, split or folded: torch's dynamo exporter (optimised or not), the TorchScript
//! exporter with or without constant folding. A BatchNorm-folded convolution is answered by its
//! folded weight and bias (no BatchNorm is made up). Weights may lie in an external data file
//! beside the model (`external_data=True`), and may be f16 or bf16 (converted to f32 at load;
//! [`WeightFile::dtypes`] says which).
//!
//! Float initializers that map to nothing (folded positions, normalisation constants) are left
//! aside; when the model then misses a tensor they are listed with the error.

mod graph;
mod resolve;

use std::collections::{BTreeMap, HashMap};
use std::path::{Component, Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::TensorProto;

use crate::config::Config;
use crate::error::{config_of, require_file, Error, Result};
use crate::weights::{exported_by, Contract, WeightFile, CONFIG_KEY};

/// Reads the weights and config of an ONNX model, resolving the tensors `contract` lists. The
/// config comes from `config` when given, else from the model's `metadata_props`
/// (`raptr_config`), else from a sidecar `.json` next to the file.
pub(crate) fn read_onnx(
    path: &Path,
    config: Option<&Path>,
    contract: &dyn Contract,
) -> Result<WeightFile> {
    let fail = |problem: String| Error::Weights {
        path: path.to_path_buf(),
        problems: vec![problem],
    };
    require_file(path)?;
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let model = <candle_onnx::onnx::ModelProto as prost::Message>::decode(bytes.as_slice())
        .map_err(|e| fail(format!("not an ONNX (protobuf) model: {e}")))?;
    let graph = model
        .graph
        .as_ref()
        .ok_or_else(|| fail("the ONNX model has no graph".into()))?;
    let config = read_config(path, config, &model.metadata_props)?;
    let mut external = ExternalData::new(path);
    let mut initializers = BTreeMap::new();
    let mut dtypes = HashMap::new();
    // Initializers by problem, so that one bad data file is one message.
    let mut problems: BTreeMap<String, Vec<&str>> = BTreeMap::new();
    for t in &graph.initializer {
        match decode(t, &mut external) {
            Ok(Some((tensor, dtype))) => {
                initializers.insert(t.name.clone(), tensor);
                dtypes.insert(t.name.clone(), dtype);
            }
            Ok(None) => {} // integer constants (shapes, indices): not weights
            Err(p) => problems.entry(p).or_default().push(&t.name),
        }
    }
    if !problems.is_empty() {
        let problems = problems
            .into_iter()
            .map(|(problem, names)| match names.as_slice() {
                [one] => format!("initializer {one}: {problem}"),
                [first, rest @ ..] => {
                    format!("initializers {first} and {} more: {problem}", rest.len())
                }
                [] => problem,
            })
            .collect();
        return Err(Error::Weights {
            path: path.to_path_buf(),
            problems,
        });
    }
    let wanted: HashMap<String, Vec<usize>> = contract.tensors(&config)?.into_iter().collect();
    let sixteen_bit = dtypes
        .iter()
        .filter(|(_, d)| matches!(d, DType::F16 | DType::BF16))
        .map(|(name, _)| name.clone())
        .collect();
    let index = graph::Graph::new(graph, &bytes).map_err(&fail)?;
    let resolved = resolve::resolve(
        &index,
        &initializers,
        &wanted,
        &config,
        &sixteen_bit,
        contract,
    )
    .map_err(|mut problems| {
        // Which exporter wrote it: the first thing to know about an export that does not map.
        problems.push(exported_by(&exporter(&model)));
        Error::Weights {
            path: path.to_path_buf(),
            problems,
        }
    })?;
    let mut used_dtypes: Vec<DType> = Vec::new();
    for d in resolved.used.iter().filter_map(|name| dtypes.get(name)) {
        if !used_dtypes.contains(d) {
            used_dtypes.push(*d);
        }
    }
    used_dtypes.sort_by_key(|d| std::cmp::Reverse(d.size_in_bytes()));
    let unmapped = initializers
        .iter()
        .filter(|(name, _)| !resolved.used.contains(*name))
        .map(|(name, t)| match resolved.notes.get(name) {
            Some(why) => format!("{name} {:?} ({})", t.dims(), why.join("; ")),
            None => format!("{name} {:?}", t.dims()),
        })
        .collect();
    Ok(WeightFile {
        path: path.to_path_buf(),
        config,
        tensors: resolved
            .tensors
            .into_iter()
            .map(|(name, t)| (name, t.into()))
            .collect(),
        dtypes: used_dtypes,
        unmapped_initializers: unmapped,
        exporter: Some(exporter(&model)),
        sources: resolved.sources,
    })
}

/// What wrote `model`: the producer and its version, the torch version raptr's exporter
/// records (`torch_version`), and the opsets.
fn exporter(model: &candle_onnx::onnx::ModelProto) -> String {
    let producer = match (
        model.producer_name.as_str(),
        model.producer_version.as_str(),
    ) {
        ("", "") => "an unnamed producer".to_string(),
        (name, "") => name.to_string(),
        (name, version) => format!("{name} {version}"),
    };
    let torch = model
        .metadata_props
        .iter()
        .find(|p| p.key == "torch_version")
        .map_or(String::new(), |p| format!(", torch {}", p.value));
    let opsets: Vec<String> = model
        .opset_import
        .iter()
        .map(|o| match o.domain.as_str() {
            "" | "ai.onnx" => format!("opset {}", o.version),
            domain => format!("{domain} {}", o.version),
        })
        .collect();
    let opsets = if opsets.is_empty() {
        "no opset".to_string()
    } else {
        opsets.join(", ")
    };
    format!("{producer}{torch} ({opsets})")
}

fn read_config(
    path: &Path,
    explicit: Option<&Path>,
    meta: &[candle_onnx::onnx::StringStringEntryProto],
) -> Result<Config> {
    let read = |p: &Path| {
        std::fs::read_to_string(p).map_err(|source| Error::Io {
            path: p.to_path_buf(),
            source,
        })
    };
    if let Some(p) = explicit {
        return Config::from_json(&read(p)?).map_err(config_of(p));
    }
    if let Some(entry) = meta.iter().find(|e| e.key == CONFIG_KEY) {
        return Config::from_json(&entry.value).map_err(config_of(path));
    }
    let sidecar = path.with_extension("json");
    if sidecar.is_file() {
        return Config::from_json(&read(&sidecar)?).map_err(config_of(&sidecar));
    }
    Err(Error::Weights {
        path: path.to_path_buf(),
        problems: vec![format!(
            "no config: no `{CONFIG_KEY}` in metadata_props, no {} and none given",
            sidecar.display()
        )],
    })
}

/// ONNX `TensorProto.DataType` codes.
const FLOAT: i32 = 1;
const FLOAT16: i32 = 10;
const DOUBLE: i32 = 11;
const BFLOAT16: i32 = 16;

/// A float initializer as an f32 tensor and its stored dtype; `None` for non-float ones.
fn decode(
    t: &TensorProto,
    external: &mut ExternalData,
) -> std::result::Result<Option<(Tensor, DType)>, String> {
    let dims: Vec<usize> = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("negative dim {d}")))
        .collect::<std::result::Result<_, _>>()?;
    let (dtype, size) = match t.data_type {
        FLOAT => (DType::F32, 4),
        FLOAT16 => (DType::F16, 2),
        BFLOAT16 => (DType::BF16, 2),
        DOUBLE => (DType::F64, 8),
        _ => return Ok(None),
    };
    if dims.len() > graph::MAX_RANK {
        return Err(format!("{} dimensions", dims.len()));
    }
    let count = dims
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or("dims overflow")?;
    if count == 0 {
        return Ok(None); // no values: not a weight, whatever its other dimensions
    }
    let bytes = count.checked_mul(size).ok_or("dims overflow")?;
    let tensor = if t.data_location == EXTERNAL {
        let data = external.read(t, bytes)?;
        Tensor::from_raw_buffer(&data, dtype, &dims, &Device::Cpu)
    } else if t.data_type == FLOAT && !t.float_data.is_empty() {
        if t.float_data.len() != count {
            return Err(format!("{} floats for shape {dims:?}", t.float_data.len()));
        }
        Tensor::from_slice(&t.float_data, dims.as_slice(), &Device::Cpu)
    } else if t.data_type == DOUBLE && !t.double_data.is_empty() {
        if t.double_data.len() != count {
            return Err(format!(
                "{} doubles for shape {dims:?}",
                t.double_data.len()
            ));
        }
        Tensor::from_slice(&t.double_data, dims.as_slice(), &Device::Cpu)
    } else if (t.data_type == FLOAT16 || t.data_type == BFLOAT16) && !t.int32_data.is_empty() {
        // ONNX stores 16-bit floats in int32_data, one value per element, in the low 16 bits.
        if t.int32_data.len() != count {
            return Err(format!("{} halves for shape {dims:?}", t.int32_data.len()));
        }
        let bits: Vec<u8> = t
            .int32_data
            .iter()
            .flat_map(|&v| (v as u16).to_le_bytes())
            .collect();
        Tensor::from_raw_buffer(&bits, dtype, &dims, &Device::Cpu)
    } else {
        if t.raw_data.len() != bytes {
            return Err(format!(
                "{} bytes of data for shape {dims:?} ({bytes} expected)",
                t.raw_data.len(),
            ));
        }
        Tensor::from_raw_buffer(&t.raw_data, dtype, &dims, &Device::Cpu)
    };
    tensor
        .and_then(|t| t.to_dtype(DType::F32))
        .map(|t| Some((t, dtype)))
        .map_err(|e| e.to_string())
}

/// `TensorProto.DataLocation` of data in an external file.
const EXTERNAL: i32 = 1;

/// The external data files of a model (`external_data=True`), each mapped once. Their paths
/// must stay inside the model's directory.
struct ExternalData {
    dir: PathBuf,
    files: HashMap<String, memmap2::Mmap>,
}

impl ExternalData {
    fn new(model: &Path) -> Self {
        let dir = match model.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        Self {
            dir,
            files: HashMap::new(),
        }
    }

    /// The `bytes` bytes of `t`'s data, as its `external_data` entries place them.
    fn read(&mut self, t: &TensorProto, bytes: usize) -> std::result::Result<Vec<u8>, String> {
        let entry = |key: &str| {
            t.external_data
                .iter()
                .find(|e| e.key == key)
                .map(|e| e.value.as_str())
        };
        let location = entry("location").ok_or("external data without a location")?;
        let number = |key: &str| -> std::result::Result<Option<usize>, String> {
            entry(key)
                .map(|v| v.parse().map_err(|_| format!("external data {key} {v:?}")))
                .transpose()
        };
        let offset = number("offset")?.unwrap_or(0);
        let length = number("length")?.unwrap_or(bytes);
        if length != bytes {
            return Err(format!(
                "external data of {length} bytes for {bytes} bytes of values"
            ));
        }
        let map = self.map(location)?;
        let end = offset
            .checked_add(length)
            .filter(|&e| e <= map.len())
            .ok_or_else(|| {
                format!(
                    "external data {location}: bytes {offset}..{} are past its end ({} bytes)",
                    offset.saturating_add(length),
                    map.len()
                )
            })?;
        Ok(map[offset..end].to_vec())
    }

    /// The external file `location`, mapped; refused when it would leave the model's directory.
    fn map(&mut self, location: &str) -> std::result::Result<&memmap2::Mmap, String> {
        let slot = match self.files.entry(location.to_string()) {
            std::collections::hash_map::Entry::Occupied(e) => return Ok(e.into_mut()),
            std::collections::hash_map::Entry::Vacant(v) => v,
        };
        {
            let relative = Path::new(location);
            if !relative
                .components()
                .all(|c| matches!(c, Component::Normal(_)))
            {
                return Err(format!(
                    "external data {location:?} is not a plain relative path inside the model's \
                     directory"
                ));
            }
            let path = self.dir.join(relative);
            // A link inside the folder must not lead out of it either.
            let inside = match (
                std::fs::canonicalize(&path),
                std::fs::canonicalize(&self.dir),
            ) {
                (Ok(target), Ok(dir)) => target.starts_with(dir),
                _ => true, // a missing file fails to open below, naming it
            };
            if !inside {
                return Err(format!(
                    "external data {location:?} leads outside the model's directory"
                ));
            }
            let file = std::fs::File::open(&path)
                .map_err(|e| format!("external data {}: {e}", path.display()))?;
            // SAFETY: the map is read-only and only copied out of while the model loads; a
            // file truncated under us may fault, the usual caveat of memory-mapped reading.
            let map = unsafe { memmap2::Mmap::map(&file) }
                .map_err(|e| format!("external data {}: {e}", path.display()))?;
            Ok(slot.insert(map))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn none() -> ExternalData {
        ExternalData::new(Path::new("model.onnx"))
    }

    fn decoded(t: &TensorProto) -> Vec<f32> {
        let (tensor, _) = decode(t, &mut none()).unwrap().unwrap();
        tensor.to_vec1::<f32>().unwrap()
    }

    fn proto(data_type: i32, dims: Vec<i64>) -> TensorProto {
        TensorProto {
            name: "t".into(),
            data_type,
            dims,
            ..Default::default()
        }
    }

    #[test]
    fn initializers_decode_from_every_storage() {
        let mut t = proto(FLOAT, vec![2]);
        t.float_data = vec![1.5, -2.0];
        assert_eq!(decoded(&t), [1.5, -2.0]);
        let mut t = proto(FLOAT, vec![2]);
        t.raw_data = [0.25f32, 4.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(decoded(&t), [0.25, 4.0]);
        let halves = [half::f16::from_f32(0.5), half::f16::from_f32(-3.0)];
        let mut t = proto(FLOAT16, vec![2]);
        t.raw_data = halves.iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(decoded(&t), [0.5, -3.0]);
        let mut t = proto(FLOAT16, vec![2]);
        t.int32_data = halves.iter().map(|v| v.to_bits() as i32).collect();
        assert_eq!(decoded(&t), [0.5, -3.0]);
        assert!(
            decode(&proto(7, vec![3]), &mut none()).unwrap().is_none(),
            "int64 constants are not weights"
        );
        let mut t = proto(FLOAT, vec![3]);
        t.raw_data = vec![0; 8];
        assert!(decode(&t, &mut none())
            .unwrap_err()
            .contains("8 bytes of data for shape [3]"));
        assert!(decode(&proto(FLOAT, vec![-1]), &mut none())
            .unwrap_err()
            .contains("negative dim"));
    }
}
