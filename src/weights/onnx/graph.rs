//! An index of an ONNX graph for following data flow: who produces and who reads each value,
//! the integer constants (shapes, axes), each node's module scope, and the layout operators
//! (`Identity`, `Cast`, `Transpose`, `Reshape`, `Unsqueeze`, `Squeeze`) applied to an
//! initializer on its way to the node that uses it.

use std::collections::{HashMap, HashSet};

use candle_core::Tensor;
use candle_onnx::onnx::{GraphProto, NodeProto, StringStringEntryProto, TensorProto};

/// The longest chain of layout operators followed from an initializer, and the deepest search
/// through the attention's data flow: far more than any export has, and a bound for graphs that
/// loop.
const MAX_DEPTH: usize = 24;

/// The most nodes visited from one initializer, uses and layout steps together: real exports
/// read a weight a few times (each view once); a bound on the work and the copies of hostile
/// graphs that fan out.
const MAX_VISITS: usize = 64;

/// The highest rank a layout step may produce (weights have at most 6 dimensions).
pub(super) const MAX_RANK: usize = 8;

/// Integer constants longer than this are not shapes or axes.
const MAX_INT_CONSTANT: usize = 64;

/// A node that uses an initializer, after the layout operators on the way.
#[derive(Clone, Debug)]
pub(super) struct Use {
    /// The node's index in the graph.
    pub node: usize,
    /// Which of its inputs the value is.
    pub slot: usize,
    /// The initializer's value as that input sees it.
    pub value: Tensor,
    /// The layout operators applied, in order (`Transpose [1, 0]`, `Reshape [32]`, ...).
    pub steps: Vec<String>,
}

/// Producers, readers and constants of one graph.
pub(super) struct Graph<'g> {
    pub nodes: &'g [NodeProto],
    /// Each node's module scope.
    scopes: Vec<String>,
    producer: HashMap<&'g str, usize>,
    readers: HashMap<&'g str, Vec<(usize, usize)>>,
    ints: HashMap<&'g str, Vec<i64>>,
}

impl<'g> Graph<'g> {
    /// The index of `graph`, whose nodes' metadata (lost by candle-onnx's schema) is read from
    /// `file`, the model's bytes.
    pub(super) fn new(graph: &'g GraphProto, file: &[u8]) -> Result<Self, String> {
        let nodes = graph.node.as_slice();
        let metadata = NodeMetadata::of(file);
        let scopes = nodes
            .iter()
            .enumerate()
            .map(|(i, n)| scope(n, metadata.get(i)))
            .collect();
        let mut producer = HashMap::new();
        let mut readers: HashMap<&str, Vec<(usize, usize)>> = HashMap::new();
        let mut ints = HashMap::new();
        for t in &graph.initializer {
            if let Some(v) = int_tensor(t) {
                ints.insert(t.name.as_str(), v);
            }
        }
        for (i, n) in nodes.iter().enumerate() {
            for out in n.output.iter().filter(|o| !o.is_empty()) {
                if producer.insert(out.as_str(), i).is_some() {
                    return Err(format!(
                        "the graph computes value {out:?} twice (node {}); ONNX values have one \
                         producer",
                        n.name
                    ));
                }
            }
            for (slot, input) in n.input.iter().enumerate() {
                if !input.is_empty() {
                    readers.entry(input.as_str()).or_default().push((i, slot));
                }
            }
            if n.op_type == "Constant" {
                if let (Some(out), Some(v)) = (n.output.first(), constant_ints(n)) {
                    ints.insert(out.as_str(), v);
                }
            }
        }
        Ok(Self {
            nodes,
            scopes,
            producer,
            readers,
            ints,
        })
    }

    /// The nodes that read `value`, with the input slot.
    pub(super) fn readers(&self, value: &str) -> &[(usize, usize)] {
        self.readers
            .get(value)
            .map(Vec::as_slice)
            .unwrap_or_default()
    }

    /// The module scope of node `node`.
    pub(super) fn scope(&self, node: usize) -> &str {
        &self.scopes[node]
    }

    /// The node that produces `value`, if a node does.
    pub(super) fn producer(&self, value: &str) -> Option<usize> {
        self.producer.get(value).copied()
    }

    /// The integer constant `value` (an int initializer or a `Constant` node's output).
    fn ints(&self, value: &str) -> Option<&[i64]> {
        self.ints.get(value).map(Vec::as_slice)
    }

    /// Every node that uses the initializer `name` (value `value`), through layout operators.
    pub(super) fn uses(&self, name: &str, value: &Tensor) -> Vec<Use> {
        let mut out = Vec::new();
        let mut visits = 0;
        self.follow(name, value, &mut Vec::new(), &mut visits, &mut out);
        out
    }

    fn follow(
        &self,
        name: &str,
        value: &Tensor,
        steps: &mut Vec<String>,
        visits: &mut usize,
        out: &mut Vec<Use>,
    ) {
        for &(node, slot) in self.readers(name) {
            *visits += 1;
            if *visits > MAX_VISITS {
                return;
            }
            let n = &self.nodes[node];
            let next = if slot == 0 && steps.len() < MAX_DEPTH {
                self.apply_layout(n, value)
            } else {
                None
            };
            match (next, n.output.first()) {
                (Some((v, step)), Some(output)) => {
                    steps.push(step);
                    self.follow(output, &v, steps, visits, out);
                    steps.pop();
                }
                _ => out.push(Use {
                    node,
                    slot,
                    value: value.clone(),
                    steps: steps.clone(),
                }),
            }
        }
    }

    /// `value` after layout node `n`, and a description; `None` when `n` is not a layout
    /// operator or its shape or axes are not constants.
    fn apply_layout(&self, n: &NodeProto, value: &Tensor) -> Option<(Tensor, String)> {
        let dims = value.dims().to_vec();
        let rank = dims.len() as i64;
        let axis = |a: i64, rank: i64| -> Option<usize> {
            let a = if a < 0 { a + rank } else { a };
            (0..rank).contains(&a).then_some(a as usize)
        };
        // The axes of `Unsqueeze`/`Squeeze`: the attribute (opset < 13) or a constant input;
        // `Some(None)` when there are none (Squeeze: every dimension of size 1).
        let axes = || -> Option<Option<Vec<i64>>> {
            match (
                n.attribute.iter().find(|a| a.name == "axes"),
                n.input.get(1),
            ) {
                (Some(a), _) if a.ints.len() <= MAX_RANK => Some(Some(a.ints.clone())),
                (Some(_), _) => None,
                (None, Some(i)) if !i.is_empty() => self.ints(i).map(|v| Some(v.to_vec())),
                (None, _) => Some(None),
            }
        };
        match n.op_type.as_str() {
            "Identity" | "Cast" => Some((value.clone(), n.op_type.clone())),
            "Transpose" => {
                let perm: Vec<usize> = match n.attribute.iter().find(|a| a.name == "perm") {
                    Some(a) => a
                        .ints
                        .iter()
                        .map(|&p| axis(p, rank))
                        .collect::<Option<_>>()?,
                    None => (0..dims.len()).rev().collect(),
                };
                let v = value.permute(perm.clone()).ok()?.contiguous().ok()?;
                Some((v, format!("Transpose {perm:?}")))
            }
            "Reshape" => {
                let target = self.ints(n.input.get(1)?)?;
                let allow_zero = n
                    .attribute
                    .iter()
                    .any(|a| a.name == "allowzero" && a.i == 1);
                let count: usize = dims.iter().product();
                let mut shape = Vec::with_capacity(target.len());
                let mut infer = None;
                for (i, &d) in target.iter().enumerate() {
                    match d {
                        -1 if infer.is_none() => {
                            infer = Some(i);
                            shape.push(1);
                        }
                        0 if !allow_zero => shape.push(*dims.get(i)?),
                        d if d >= 0 => shape.push(usize::try_from(d).ok()?),
                        _ => return None,
                    }
                }
                let known = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))?;
                if let Some(i) = infer {
                    if known == 0 || !count.is_multiple_of(known) {
                        return None;
                    }
                    shape[i] = count / known;
                } else if known != count {
                    return None;
                }
                if shape.len() > MAX_RANK {
                    return None;
                }
                let v = value.reshape(shape.as_slice()).ok()?;
                Some((v, format!("Reshape {shape:?}")))
            }
            "Unsqueeze" => {
                let axes = axes()??;
                let out_rank = rank + axes.len() as i64;
                if out_rank as usize > MAX_RANK {
                    return None;
                }
                let mut at: Vec<usize> = axes
                    .iter()
                    .map(|&a| axis(a, out_rank))
                    .collect::<Option<_>>()?;
                at.sort_unstable();
                if at.windows(2).any(|w| w[0] == w[1]) {
                    return None;
                }
                let mut shape = dims.clone();
                for a in at {
                    if a > shape.len() {
                        return None;
                    }
                    shape.insert(a, 1);
                }
                let v = value.reshape(shape.as_slice()).ok()?;
                Some((v, format!("Unsqueeze to {shape:?}")))
            }
            "Squeeze" => {
                let drop: HashSet<usize> = match axes()? {
                    Some(a) => a.iter().map(|&a| axis(a, rank)).collect::<Option<_>>()?,
                    None => (0..dims.len()).filter(|&i| dims[i] == 1).collect(),
                };
                if drop.iter().any(|&i| dims[i] != 1) {
                    return None;
                }
                let shape: Vec<usize> = (0..dims.len())
                    .filter(|i| !drop.contains(i))
                    .map(|i| dims[i])
                    .collect();
                let v = value.reshape(shape.as_slice()).ok()?;
                Some((v, format!("Squeeze to {shape:?}")))
            }
            _ => None,
        }
    }

    /// The first product (`MatMul` or `Gemm`) that the output of `node` flows into, through
    /// element-wise, layout and softmax operators (never through `Shape`), and the input slot
    /// it arrives at.
    pub(super) fn next_product(&self, node: usize) -> Option<(usize, usize)> {
        let mut frontier: Vec<&str> = self.nodes[node].output.iter().map(String::as_str).collect();
        let mut seen = HashSet::new();
        for _ in 0..MAX_DEPTH {
            let mut next = Vec::new();
            for value in frontier {
                for &(r, slot) in self.readers(value) {
                    let n = &self.nodes[r];
                    if n.op_type == "MatMul" || n.op_type == "Gemm" {
                        return Some((r, slot));
                    }
                    let passes = PASS_THROUGH.contains(&n.op_type.as_str())
                        && (slot == 0 || ELEMENTWISE.contains(&n.op_type.as_str()));
                    if passes && seen.insert(r) {
                        next.extend(n.output.iter().map(String::as_str));
                    }
                }
            }
            if next.is_empty() {
                return None;
            }
            frontier = next;
        }
        None
    }

    /// Whether `value` is computed from a `Softmax` a few element-wise or layout steps back.
    pub(super) fn comes_from_softmax(&self, value: &str) -> bool {
        self.comes_from(
            value,
            "Softmax",
            |op| PASS_THROUGH.contains(&op) || op == "Dropout",
            8,
        )
    }

    /// Whether `value` is the output of an `InstanceNormalization` (through layout operators):
    /// the normalisation step of a GroupNorm.
    pub(super) fn comes_from_instance_norm(&self, value: &str) -> bool {
        self.comes_from(
            value,
            "InstanceNormalization",
            |op| matches!(op, "Reshape" | "Identity" | "Cast"),
            4,
        )
    }

    /// Whether `value` is computed from a node whose operator is one of `ops`, at most `steps`
    /// nodes back through any of their inputs.
    pub(super) fn computed_from(&self, value: &str, ops: &[&str], steps: usize) -> bool {
        let mut frontier = vec![value];
        let mut seen = HashSet::new();
        for _ in 0..steps {
            let mut next = Vec::new();
            for v in frontier {
                let Some(p) = self.producer(v).filter(|&p| seen.insert(p)) else {
                    continue;
                };
                let n = &self.nodes[p];
                if ops.contains(&n.op_type.as_str()) {
                    return true;
                }
                next.extend(n.input.iter().map(String::as_str));
            }
            if next.len() > MAX_VISITS {
                return false;
            }
            frontier = next;
        }
        false
    }

    /// The input slot at which the output of `node` enters a `Concat`, through layout
    /// operators; `None` when it enters none, or several at different slots.
    pub(super) fn concat_slot(&self, node: usize) -> Option<usize> {
        let mut frontier = vec![node];
        let mut seen = HashSet::from([node]);
        let mut slots = HashSet::new();
        for _ in 0..MAX_DEPTH {
            let mut next = Vec::new();
            for &n in &frontier {
                for out in &self.nodes[n].output {
                    for &(r, slot) in self.readers(out) {
                        match self.nodes[r].op_type.as_str() {
                            "Concat" => {
                                slots.insert(slot);
                            }
                            op if slot == 0 && LAYOUT.contains(&op) && seen.insert(r) => {
                                next.push(r)
                            }
                            _ => {}
                        }
                    }
                }
            }
            frontier = next;
        }
        match slots.into_iter().collect::<Vec<_>>().as_slice() {
            [one] => Some(*one),
            _ => None,
        }
    }

    /// The initializer or graph input that `value` is, through layout operators.
    pub(super) fn layout_source<'v>(&'v self, value: &'v str) -> &'v str {
        let mut value = value;
        for _ in 0..MAX_DEPTH {
            let Some(n) = self.producer(value).map(|p| &self.nodes[p]) else {
                break;
            };
            match n.input.first() {
                Some(i) if LAYOUT.contains(&n.op_type.as_str()) => value = i,
                _ => break,
            }
        }
        value
    }

    /// Whether `value` is the output of an `op` node, at most `steps` nodes back through first
    /// inputs of nodes that `through` accepts.
    fn comes_from(
        &self,
        value: &str,
        op: &str,
        through: impl Fn(&str) -> bool,
        steps: usize,
    ) -> bool {
        let mut value = value;
        for _ in 0..steps {
            let Some(p) = self.producer(value) else {
                return false;
            };
            let n = &self.nodes[p];
            if n.op_type == op {
                return true;
            }
            match n.input.first() {
                Some(i) if through(&n.op_type) => value = i,
                _ => return false,
            }
        }
        false
    }
}

/// Operators the attention's data flow passes through between a projection and its product.
const PASS_THROUGH: [&str; 13] = [
    "Softmax",
    "Add",
    "Mul",
    "Div",
    "Sub",
    "Reshape",
    "Transpose",
    "Unsqueeze",
    "Squeeze",
    "Cast",
    "Identity",
    "Expand",
    "Split",
];

/// Operators that only move or copy their first input's values.
const LAYOUT: [&str; 8] = [
    "Reshape",
    "Transpose",
    "Flatten",
    "Unsqueeze",
    "Squeeze",
    "Expand",
    "Identity",
    "Cast",
];

/// Of those, the ones whose every input is data (the others take shapes or axes after slot 0).
const ELEMENTWISE: [&str; 4] = ["Add", "Mul", "Div", "Sub"];

/// Node metadata, as ONNX (IR 10) stores it: field 9 of `NodeProto`, which candle-onnx's schema
/// predates (prost skips it). Decoded from the same bytes, node for node.
#[derive(Clone, PartialEq, prost::Message)]
struct NodeMetadata {
    #[prost(message, repeated, tag = "9")]
    metadata_props: Vec<StringStringEntryProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct GraphNodes {
    #[prost(message, repeated, tag = "1")]
    node: Vec<NodeMetadata>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct ModelGraph {
    #[prost(message, optional, tag = "7")]
    graph: Option<GraphNodes>,
}

impl NodeMetadata {
    /// Every node's metadata in the model `file` (none when it does not decode).
    fn of(file: &[u8]) -> Vec<Self> {
        <ModelGraph as prost::Message>::decode(file)
            .ok()
            .and_then(|m| m.graph)
            .map(|g| g.node)
            .unwrap_or_default()
    }
}

/// The module path of a node: the exporter's scope metadata where present (dynamo), else its
/// name (TorchScript: `/backbone/layer1/layer1.0/conv1/Conv` -> `backbone.layer1.0.conv1`).
fn scope(node: &NodeProto, metadata: Option<&NodeMetadata>) -> String {
    let scopes = metadata.and_then(|m| {
        m.metadata_props
            .iter()
            .find(|m| m.key == "pkg.torch.onnx.name_scopes")
    });
    match scopes {
        // A Python list of strings: the module paths from the root, then the operator.
        Some(m) => {
            let items: Vec<&str> = m.value.split('\'').skip(1).step_by(2).collect();
            match items.len() {
                0 | 1 => String::new(),
                n => items[n - 2].to_string(),
            }
        }
        None => module_scope(&node.name),
    }
}

/// A TorchScript node name's module path: components repeat their parent's path
/// (`layer1/layer1.0`) and carry call-count suffixes (`backbone_1`) when a module runs twice.
pub(super) fn module_scope(node_name: &str) -> String {
    let mut parts: Vec<String> = Vec::new();
    let comps: Vec<&str> = node_name.trim_start_matches('/').split('/').collect();
    for c in &comps[..comps.len().saturating_sub(1)] {
        let c = strip_call_suffix(c);
        match parts.last_mut() {
            Some(last) if c.starts_with(&format!("{last}.")) => *last = c.to_string(),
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

/// ONNX `TensorProto.DataType` codes of integers.
const INT32: i32 = 6;
const INT64: i32 = 7;

/// A short integer tensor's values (shapes, axes), else `None`.
fn int_tensor(t: &TensorProto) -> Option<Vec<i64>> {
    let count = t
        .dims
        .iter()
        .try_fold(1i64, |a, &d| a.checked_mul(d).filter(|&c| c >= 0))?;
    if count as usize > MAX_INT_CONSTANT {
        return None;
    }
    let count = count as usize;
    let values: Vec<i64> = match t.data_type {
        INT64 if !t.int64_data.is_empty() => t.int64_data.clone(),
        INT32 if !t.int32_data.is_empty() => t.int32_data.iter().map(|&v| v as i64).collect(),
        INT64 => t
            .raw_data
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().expect("chunks of 8")))
            .collect(),
        INT32 => t
            .raw_data
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes(b.try_into().expect("chunks of 4")) as i64)
            .collect(),
        _ => return None,
    };
    (values.len() == count).then_some(values)
}

/// The integers a `Constant` node outputs, if it outputs integers.
fn constant_ints(n: &NodeProto) -> Option<Vec<i64>> {
    let a = n.attribute.first()?;
    match a.name.as_str() {
        "value" => int_tensor(a.t.as_ref()?),
        "value_ints" if a.ints.len() <= MAX_INT_CONSTANT => Some(a.ints.clone()),
        "value_int" => Some(vec![a.i]),
        _ => None,
    }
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
    }

    #[test]
    fn dynamo_scopes_come_from_metadata() {
        let node = NodeProto {
            name: "node_MatMul_12".into(),
            ..Default::default()
        };
        let metadata = NodeMetadata {
            metadata_props: vec![StringStringEntryProto {
                key: "pkg.torch.onnx.name_scopes".into(),
                value: "['', 'encoder', 'encoder.layers.0', 'encoder.layers.0.linear1', 'linear']"
                    .into(),
            }],
        };
        assert_eq!(scope(&node, Some(&metadata)), "encoder.layers.0.linear1");
        assert_eq!(
            scope(&node, None),
            "",
            "no metadata and no TorchScript path"
        );
    }
}
