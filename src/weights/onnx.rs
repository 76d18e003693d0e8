//! ONNX weight import: the weights and config of a `torch.onnx.export` of the reference.
//!
//! The engine runs its own forward pass; only the initializers and the config come from the
//! ONNX file. Two export styles are understood:
//!
//! - **names preserved** (`do_constant_folding=False`, the exporter's default): initializers
//!   carry the contract names and are taken as they are;
//! - **eval-mode, constant-folded** (`do_constant_folding=True`): torch folds BatchNorm into the
//!   convolutions, transposes linear weights into `MatMul` operands, splits the attention's
//!   in-projection into three, and renames what it touched `onnx::*`. Those initializers are
//!   mapped back through the graph: the node that consumes them (through `Identity` aliases),
//!   the node's module scope (`/backbone/layer1/layer1.0/conv1/Conv`), and the named bias that
//!   follows a `MatMul`. A folded convolution comes back as its weight and bias with an identity
//!   BatchNorm (scale 1, shift = the folded bias, mean 0, variance `1 - eps`).
//!
//! Float initializers that map to nothing (folded positions, normalisation constants) are left
//! aside; when the model then misses a tensor they are listed with the error.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::{GraphProto, NodeProto, TensorProto};

use crate::config::Config;
use crate::error::{config_of, require_file, Error, Result};
use crate::weights::{WeightFile, CONFIG_KEY};

/// BatchNorm eps (PyTorch's default), used for the identity BatchNorm of folded convolutions.
const BN_EPS: f32 = 1e-5;

/// Reads the weights and config of an ONNX model. The config comes from `config` when given,
/// else from the model's `metadata_props` (`raptr_config`), else from a sidecar `.json` next to
/// the file.
pub fn read_onnx(path: impl AsRef<Path>, config: Option<&Path>) -> Result<WeightFile> {
    let path = path.as_ref();
    let fail = |problem: String| Error::Weights {
        path: path.to_path_buf(),
        problems: vec![problem],
    };
    require_file(path)?;
    let model = candle_onnx::read_file(path)
        .map_err(|e| fail(format!("not an ONNX (protobuf) model: {e}")))?;
    let graph = model
        .graph
        .as_ref()
        .ok_or_else(|| fail("the ONNX model has no graph".into()))?;
    let config = read_config(path, config, &model.metadata_props)?;
    let mut initializers = BTreeMap::new();
    let mut problems = Vec::new();
    for t in &graph.initializer {
        match decode(t) {
            Ok(Some(tensor)) => {
                initializers.insert(t.name.clone(), tensor);
            }
            Ok(None) => {} // integer constants (shapes, indices): not weights
            Err(p) => problems.push(format!("initializer {}: {p}", t.name)),
        }
    }
    if !problems.is_empty() {
        return Err(Error::Weights {
            path: path.to_path_buf(),
            problems,
        });
    }
    let (tensors, unmapped) = Mapper::new(graph, initializers).map().map_err(fail)?;
    Ok(WeightFile {
        path: path.to_path_buf(),
        config,
        tensors,
        dtypes: vec![DType::F32],
        unmapped_initializers: unmapped,
    })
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

/// A float initializer as an f32 tensor; `None` for non-float ones.
fn decode(t: &TensorProto) -> std::result::Result<Option<Tensor>, String> {
    let dims: Vec<usize> = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("negative dim {d}")))
        .collect::<std::result::Result<_, _>>()?;
    let count = dims
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or("dims overflow")?;
    if t.data_location == 1 {
        return Err(
            "external data is not supported; export with the weights inside the file".into(),
        );
    }
    let (dtype, size) = match t.data_type {
        FLOAT => (DType::F32, 4),
        FLOAT16 => (DType::F16, 2),
        BFLOAT16 => (DType::BF16, 2),
        DOUBLE => (DType::F64, 8),
        _ => return Ok(None),
    };
    let tensor = if t.data_type == FLOAT && !t.float_data.is_empty() {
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
    } else if t.data_type == FLOAT16 && !t.int32_data.is_empty() {
        // ONNX stores f16 in int32_data, one value per element, in the low 16 bits.
        if t.int32_data.len() != count {
            return Err(format!("{} halves for shape {dims:?}", t.int32_data.len()));
        }
        let halves: Vec<half::f16> = t
            .int32_data
            .iter()
            .map(|&v| half::f16::from_bits(v as u16))
            .collect();
        Tensor::from_vec(halves, dims.as_slice(), &Device::Cpu)
    } else {
        if t.raw_data.len() != count * size {
            return Err(format!(
                "{} bytes of data for shape {dims:?} ({} expected)",
                t.raw_data.len(),
                count * size
            ));
        }
        Tensor::from_raw_buffer(&t.raw_data, dtype, &dims, &Device::Cpu)
    };
    tensor
        .and_then(|t| t.to_dtype(DType::F32))
        .map(Some)
        .map_err(|e| e.to_string())
}

/// Maps initializers to contract names through the graph.
struct Mapper<'g> {
    nodes: &'g [NodeProto],
    initializers: BTreeMap<String, Tensor>,
    /// For each initializer, the (node, input slot) pairs that read it, through Identity nodes.
    consumers: HashMap<String, Vec<(usize, usize)>>,
    /// Which node reads each value (for following a MatMul to its bias Add).
    readers: HashMap<&'g str, Vec<usize>>,
    /// Identity outputs and the initializer (or value) they alias.
    alias: HashMap<&'g str, &'g str>,
}

/// What one unnamed initializer turned out to be.
enum Role {
    /// A contract tensor, already in contract layout.
    Tensor(String, Tensor),
    /// A folded convolution at a module scope: weight, and the folded bias's initializer.
    FoldedConv {
        scope: String,
        weight: Tensor,
        bias: Option<String>,
    },
    /// One of the q, k, v blocks of a MultiheadAttention in-projection.
    InProj {
        scope: String,
        part: usize,
        weight: Tensor,
        bias: String,
    },
    /// Consumed alongside another initializer's role (a folded conv bias, an in-proj bias).
    Partner,
}

impl<'g> Mapper<'g> {
    fn new(graph: &'g GraphProto, initializers: BTreeMap<String, Tensor>) -> Self {
        let nodes = graph.node.as_slice();
        let mut alias: HashMap<&str, &str> = HashMap::new();
        for n in nodes {
            if n.op_type == "Identity" && n.input.len() == 1 && n.output.len() == 1 {
                let src = alias
                    .get(n.input[0].as_str())
                    .copied()
                    .unwrap_or(n.input[0].as_str());
                alias.insert(n.output[0].as_str(), src);
            }
        }
        let mut consumers: HashMap<String, Vec<(usize, usize)>> = HashMap::new();
        let mut readers: HashMap<&str, Vec<usize>> = HashMap::new();
        for (i, n) in nodes.iter().enumerate() {
            for (slot, input) in n.input.iter().enumerate() {
                readers.entry(input.as_str()).or_default().push(i);
                let root = alias.get(input.as_str()).copied().unwrap_or(input.as_str());
                if initializers.contains_key(root) && n.op_type != "Identity" {
                    consumers
                        .entry(root.to_string())
                        .or_default()
                        .push((i, slot));
                }
            }
        }
        Self {
            nodes,
            initializers,
            consumers,
            readers,
            alias,
        }
    }

    /// `(contract tensors, float initializers that mapped to nothing)`.
    fn map(self) -> std::result::Result<(HashMap<String, Tensor>, Vec<String>), String> {
        let mut tensors = HashMap::new();
        let mut unmapped = Vec::new();
        let mut in_proj: BTreeMap<String, Vec<(usize, Tensor, Tensor)>> = BTreeMap::new();
        for (name, tensor) in &self.initializers {
            if !name.starts_with("onnx::") {
                tensors.insert(name.clone(), tensor.clone());
                continue;
            }
            match self
                .role(name, tensor)
                .map_err(|e| format!("initializer {name}: {e}"))?
            {
                Some(Role::Tensor(contract, t)) => {
                    tensors.insert(contract, t);
                }
                Some(Role::FoldedConv {
                    scope,
                    weight,
                    bias,
                }) => {
                    let cout = weight.dim(0).map_err(|e| e.to_string())?;
                    let bias = match bias {
                        Some(b) => self.initializer(&b, &scope)?,
                        None => zeros(cout),
                    };
                    for (key, t) in identity_batch_norm(bias).map_err(|e| e.to_string())? {
                        tensors.insert(format!("{}.{key}", bn_scope(&scope)), t);
                    }
                    tensors.insert(format!("{scope}.weight"), weight);
                }
                Some(Role::InProj {
                    scope,
                    part,
                    weight,
                    bias,
                }) => {
                    let bias = self.initializer(&bias, &scope)?;
                    in_proj.entry(scope).or_default().push((part, weight, bias));
                }
                Some(Role::Partner) => {}
                None => unmapped.push(format!("{name} {:?}", tensor.dims())),
            }
        }
        for (scope, mut parts) in in_proj {
            parts.sort_by_key(|p| p.0);
            if parts.len() != 3 {
                return Err(format!(
                    "{scope}: {} in-projection blocks, expected q, k and v",
                    parts.len()
                ));
            }
            let w: Vec<&Tensor> = parts.iter().map(|p| &p.1).collect();
            let b: Vec<&Tensor> = parts.iter().map(|p| &p.2).collect();
            let cat = |v: &[&Tensor]| Tensor::cat(v, 0).map_err(|e| e.to_string());
            tensors.insert(format!("{scope}.in_proj_weight"), cat(&w)?);
            tensors.insert(format!("{scope}.in_proj_bias"), cat(&b)?);
        }
        Ok((tensors, unmapped))
    }

    /// What an `onnx::*` initializer is, judged by the first node that reads it.
    fn role(&self, name: &str, tensor: &Tensor) -> std::result::Result<Option<Role>, String> {
        let Some(&(node, slot)) = self.consumers.get(name).and_then(|c| c.first()) else {
            return Ok(None);
        };
        let n = &self.nodes[node];
        let scope = module_scope(&n.name);
        let err = |e: candle_core::Error| e.to_string();
        Ok(match (n.op_type.as_str(), slot) {
            ("Conv", 1) if scope.starts_with("backbone") => {
                let bias = n
                    .input
                    .get(2)
                    .filter(|b| !b.is_empty())
                    .map(|b| self.root(b));
                Some(Role::FoldedConv {
                    scope,
                    weight: tensor.clone(),
                    bias,
                })
            }
            ("Conv", 2) if scope.starts_with("backbone") => Some(Role::Partner),
            ("Conv", 1) => Some(Role::Tensor(format!("{scope}.weight"), tensor.clone())),
            ("Conv", 2) => Some(Role::Tensor(format!("{scope}.bias"), tensor.clone())),
            ("MatMul", 1) => {
                let weight = tensor.t().and_then(|t| t.contiguous()).map_err(err)?;
                let bias = self.bias_after(node);
                match bias {
                    Some(b) if !b.starts_with("onnx::") && b.ends_with(".bias") => Some(
                        Role::Tensor(format!("{}weight", b.trim_end_matches("bias")), weight),
                    ),
                    Some(b) if scope.ends_with("self_attn") => Some(Role::InProj {
                        scope,
                        part: node_index(&n.name),
                        weight,
                        bias: b,
                    }),
                    Some(_) => Some(Role::Tensor(format!("{scope}.weight"), weight)),
                    None => None,
                }
            }
            ("Add", _) if self.reads_matmul(node) && scope.ends_with("self_attn") => {
                Some(Role::Partner)
            }
            ("Add", _) if self.reads_matmul(node) => {
                Some(Role::Tensor(format!("{scope}.bias"), tensor.clone()))
            }
            ("Gemm", 1) => {
                let trans_b = n.attribute.iter().any(|a| a.name == "transB" && a.i == 1);
                let weight = if trans_b {
                    tensor.clone()
                } else {
                    tensor.t().and_then(|t| t.contiguous()).map_err(err)?
                };
                Some(Role::Tensor(format!("{scope}.weight"), weight))
            }
            ("Gemm", 2) => Some(Role::Tensor(format!("{scope}.bias"), tensor.clone())),
            // GroupNorm: InstanceNormalization, then Mul by the weight and Add of the bias, [C, 1, 1].
            ("Mul", 1) if scope.starts_with("input_proj.") => Some(Role::Tensor(
                format!("{scope}.weight"),
                tensor.flatten_all().map_err(err)?,
            )),
            ("Add", 1) if scope.starts_with("input_proj.") => Some(Role::Tensor(
                format!("{scope}.bias"),
                tensor.flatten_all().map_err(err)?,
            )),
            // Embeddings unsqueezed to [1, n, c] before the batch expansion.
            ("Expand", 0) if tensor.dim(0).ok() == Some(1) => {
                let owner = if scope.is_empty() {
                    "level_embed".to_string()
                } else {
                    format!("{scope}.query_embed.weight")
                };
                Some(Role::Tensor(owner, tensor.squeeze(0).map_err(err)?))
            }
            _ => None,
        })
    }

    /// The initializer `name` that a node at `scope` reads as its bias; an error when the graph
    /// computes that value instead (a Constant node, another operator).
    fn initializer(&self, name: &str, scope: &str) -> std::result::Result<Tensor, String> {
        self.initializers.get(name).cloned().ok_or_else(|| {
            format!("{scope}: its bias {name} is computed by the graph, not an initializer")
        })
    }

    /// The initializer behind a value name (through Identity aliases), or the name itself.
    fn root(&self, value: &str) -> String {
        self.alias.get(value).copied().unwrap_or(value).to_string()
    }

    /// The initializer added to the output of MatMul `node` (its bias), if any.
    fn bias_after(&self, node: usize) -> Option<String> {
        let out = self.nodes[node].output.first()?;
        self.readers.get(out.as_str())?.iter().find_map(|&r| {
            let n = &self.nodes[r];
            (n.op_type == "Add")
                .then(|| n.input.iter().find(|i| *i != out).map(|b| self.root(b)))?
        })
    }

    /// Whether Add `node` adds to the output of a MatMul.
    fn reads_matmul(&self, node: usize) -> bool {
        self.nodes[node].input.iter().any(|i| {
            self.nodes
                .iter()
                .any(|n| n.op_type == "MatMul" && n.output.iter().any(|o| o == i))
        })
    }
}

/// The module path of a node: `/backbone/layer1/layer1.0/conv1/Conv` -> `backbone.layer1.0.conv1`.
/// Components repeat their parent's path (`layer1/layer1.0`) and carry call-count suffixes
/// (`backbone_1`, `layers.0_1`) when a module runs more than once.
fn module_scope(node_name: &str) -> String {
    let mut parts: Vec<String> = Vec::new();
    let comps: Vec<&str> = node_name.trim_start_matches('/').split('/').collect();
    for c in &comps[..comps.len().saturating_sub(1)] {
        let c = strip_call_suffix(c);
        match parts.last() {
            Some(last) if c.starts_with(&format!("{last}.")) => {
                *parts.last_mut().expect("non-empty") = c.to_string()
            }
            _ => parts.push(c.to_string()),
        }
    }
    parts.join(".")
}

fn strip_call_suffix(c: &str) -> &str {
    match c.rsplit_once('_') {
        Some((head, tail)) if !tail.is_empty() && tail.bytes().all(|b| b.is_ascii_digit()) => head,
        _ => c,
    }
}

/// The call index in a node's name: `.../MatMul` -> 0, `.../MatMul_2` -> 2.
fn node_index(node_name: &str) -> usize {
    let last = node_name.rsplit('/').next().unwrap_or("");
    last.rsplit_once('_')
        .and_then(|(_, n)| n.parse().ok())
        .unwrap_or(0)
}

/// The BatchNorm that follows a backbone convolution: `conv1` -> `bn1`, `downsample.0` -> `downsample.1`.
fn bn_scope(conv_scope: &str) -> String {
    if let Some(head) = conv_scope.strip_suffix("downsample.0") {
        return format!("{head}downsample.1");
    }
    match conv_scope.rsplit_once('.') {
        Some((head, last)) => format!("{head}.{}", last.replacen("conv", "bn", 1)),
        None => conv_scope.replacen("conv", "bn", 1),
    }
}

/// An eval-mode BatchNorm that leaves its input unchanged but for adding `bias`.
fn identity_batch_norm(bias: Tensor) -> candle_core::Result<Vec<(&'static str, Tensor)>> {
    let c = bias.dim(0)?;
    Ok(vec![
        ("weight", Tensor::ones(c, DType::F32, &Device::Cpu)?),
        ("bias", bias),
        ("running_mean", zeros(c)),
        ("running_var", Tensor::full(1.0 - BN_EPS, c, &Device::Cpu)?),
    ])
}

fn zeros(n: usize) -> Tensor {
    Tensor::zeros(n, DType::F32, &Device::Cpu).expect("zeros on the CPU cannot fail")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn module_scopes_follow_torch_node_names() {
        assert_eq!(
            module_scope("/backbone/layer1/layer1.0/conv1/Conv"),
            "backbone.layer1.0.conv1"
        );
        assert_eq!(
            module_scope("/backbone_1/layer2/layer2.0/downsample/downsample.0/Conv"),
            "backbone.layer2.0.downsample.0"
        );
        assert_eq!(
            module_scope("/input_proj.2/input_proj.2.1/Mul"),
            "input_proj.2.1"
        );
        assert_eq!(
            module_scope("/pose_decoder/layers.0_1/self_attn/MatMul_2"),
            "pose_decoder.layers.0.self_attn"
        );
        assert_eq!(module_scope("/Expand"), "");
        assert_eq!(node_index("/pose_decoder/layers.0/self_attn/MatMul_2"), 2);
        assert_eq!(node_index("/pose_decoder/layers.0/self_attn/MatMul"), 0);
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
        assert_eq!(
            decode(&t).unwrap().unwrap().to_vec1::<f32>().unwrap(),
            [1.5, -2.0]
        );
        let mut t = proto(FLOAT, vec![2]);
        t.raw_data = [0.25f32, 4.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(
            decode(&t).unwrap().unwrap().to_vec1::<f32>().unwrap(),
            [0.25, 4.0]
        );
        let halves = [half::f16::from_f32(0.5), half::f16::from_f32(-3.0)];
        let mut t = proto(FLOAT16, vec![2]);
        t.raw_data = halves.iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(
            decode(&t).unwrap().unwrap().to_vec1::<f32>().unwrap(),
            [0.5, -3.0]
        );
        let mut t = proto(FLOAT16, vec![2]);
        t.int32_data = halves.iter().map(|v| v.to_bits() as i32).collect();
        assert_eq!(
            decode(&t).unwrap().unwrap().to_vec1::<f32>().unwrap(),
            [0.5, -3.0]
        );
        assert!(
            decode(&proto(7, vec![3])).unwrap().is_none(),
            "int64 constants are not weights"
        );
        let mut t = proto(FLOAT, vec![3]);
        t.raw_data = vec![0; 8];
        assert!(decode(&t)
            .unwrap_err()
            .contains("8 bytes of data for shape [3]"));
        assert!(decode(&proto(FLOAT, vec![-1]))
            .unwrap_err()
            .contains("negative dim"));
    }

    #[test]
    fn batch_norms_follow_their_convolutions() {
        assert_eq!(bn_scope("backbone.conv1"), "backbone.bn1");
        assert_eq!(bn_scope("backbone.layer3.1.conv2"), "backbone.layer3.1.bn2");
        assert_eq!(
            bn_scope("backbone.layer4.0.downsample.0"),
            "backbone.layer4.0.downsample.1"
        );
    }
}
