//! Which initializer holds each contract tensor, judged by the graph's data flow.
//!
//! An initializer that carries a contract name is taken by that name. Every other one is
//! followed through the layout operators to the nodes that use it, and the use says what it is:
//! input 1 of a `Conv` is that module's weight (input 2 its bias: BatchNorm folded in when the
//! contract's convolution has none), input 1 of a `MatMul` a `Linear`'s transposed weight, the
//! initializer added to that product its bias, the scale and shift of a `LayerNormalization`
//! or `BatchNormalization` theirs, a `Mul` and `Add` after an `InstanceNormalization` a
//! GroupNorm's weight and bias. The module comes from the node's scope. A
//! `MultiheadAttention`'s in-projection split into three products is told apart by where each
//! flows: the product with the softmax's output is v, the query side of the score product q,
//! the key side k. What is left (embeddings expanded to the batch) is matched by shape within
//! its module. Two initializers claiming one name with different values is an error naming both.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use candle_core::Tensor;

use super::graph::{Graph, Use};
use crate::config::Config;
use crate::weights::Contract;

mod folded;

/// What each contract tensor was resolved to, and where it came from.
pub(super) struct Resolved {
    /// Contract tensors (and the folded biases of BatchNorm-folded convolutions), by name.
    pub tensors: HashMap<String, Tensor>,
    /// For each of them, the initializer and the transform that gave it.
    pub sources: BTreeMap<String, String>,
    /// The initializers that gave a tensor.
    pub used: BTreeSet<String>,
    /// Why initializers that gave none were not read as the folded forms they could have been.
    pub notes: BTreeMap<String, Vec<String>>,
}

/// What the product of a `MatMul` or `Gemm` node (or the scale `Mul` of a GroupNorm) belongs to,
/// so that the initializer added to it is known as its bias.
#[derive(Clone)]
enum Target {
    /// `module.weight`: the bias is `module.bias`.
    Linear(String),
    /// Block `role` (q 0, k 1, v 2) of `module.in_proj_weight`.
    InProjPart(String, usize),
    /// The whole `module.in_proj_weight`.
    InProj(String),
}

/// Claims on contract names, checked for collisions.
#[derive(Default)]
struct Claims {
    /// Each claimed name: its value, the initializers it came from, how.
    tensors: HashMap<String, (Tensor, Vec<String>, String)>,
    /// Initializers that gave a tensor, also as an agreeing copy of another's.
    used: BTreeSet<String>,
    problems: Vec<String>,
}

impl Claims {
    /// `name` is `value`, from initializer `init` by `how`.
    fn claim(&mut self, name: String, value: Tensor, init: &str, how: String) {
        self.claim_from(name, value, vec![init.to_string()], how, AGREE)
    }

    /// `name` is `value`, made from the initializers `inits` by `how`; another claim within
    /// `tolerance` of it agrees (a value derived from rounded data is only that close).
    fn claim_from(
        &mut self,
        name: String,
        value: Tensor,
        inits: Vec<String>,
        how: String,
        tolerance: f32,
    ) {
        if let Some((old, old_inits, _)) = self.tensors.get(&name) {
            if within(old, &value, tolerance) {
                self.used.extend(inits);
            } else {
                self.problems.push(format!(
                    "{name}: initializers {} and {} both map to it, with different values",
                    old_inits.join(", "),
                    inits.join(", ")
                ));
            }
            return;
        }
        self.used.extend(inits.iter().cloned());
        self.tensors.insert(name, (value, inits, how));
    }

    fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// Two claims on one name agree when they are equal to within [`AGREE`] (copies of one weight
/// that an exporter folded separately differ by rounding at most).
fn same(a: &Tensor, b: &Tensor) -> bool {
    within(a, b, AGREE)
}

/// Whether `a` and `b` have one shape and differ by at most `tolerance` anywhere.
fn within(a: &Tensor, b: &Tensor, tolerance: f32) -> bool {
    let values = |t: &Tensor| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).ok();
    match (values(a), values(b)) {
        (Some(x), Some(y)) => {
            a.dims() == b.dims() && x.iter().zip(&y).all(|(p, q)| (p - q).abs() <= tolerance)
        }
        _ => false,
    }
}

/// See [`same`]; far below any difference between two distinct weights.
const AGREE: f32 = 1e-5;

/// Resolves the contract tensors `wanted` (name -> shape) from the float `initializers` of a
/// model of `cfg`; `sixteen_bit` names those stored in f16 or bf16.
pub(super) fn resolve(
    graph: &Graph,
    initializers: &BTreeMap<String, Tensor>,
    wanted: &HashMap<String, Vec<usize>>,
    cfg: &Config,
    sixteen_bit: &BTreeSet<String>,
    contract: &dyn Contract,
) -> Result<Resolved, Vec<String>> {
    let mut claims = Claims::default();
    for (name, t) in initializers {
        if wanted.contains_key(name) {
            claims.claim(name.clone(), t.clone(), name, "by name".into());
        }
    }
    let uses: Vec<(&String, Vec<Use>)> = initializers
        .iter()
        .map(|(name, t)| (name, graph.uses(name, t)))
        .collect();
    let mut resolver = Resolver {
        graph,
        wanted,
        claims,
        targets: HashMap::new(),
        in_proj: BTreeMap::new(),
        in_proj_bias: BTreeMap::new(),
        query_halves: BTreeMap::new(),
        pending_blocks: Vec::new(),
        contract,
        level_rows: Vec::new(),
        level_spread: 0.0,
        sine_levels: HashMap::new(),
        initial_refs: Vec::new(),
        notes: BTreeMap::new(),
        unread_positions: Vec::new(),
        err: Vec::new(),
    };
    for (name, uses) in &uses {
        for u in uses {
            resolver.weight_use(name, u);
        }
    }
    resolver.place_pending_blocks();
    for (name, uses) in &uses {
        for u in uses {
            resolver.bias_use(name, u);
        }
    }
    // Pass 3a: folded positions, read first: a row of `level_embed` added to sine positions
    // is known by them.
    let mut rest = Vec::new();
    for (name, uses) in &uses {
        if resolver.claims.used.contains(*name) || resolver.in_proj_member(name) {
            continue;
        }
        let sixteen = sixteen_bit.contains(*name);
        if !uses
            .iter()
            .any(|u| resolver.positions_use(name, u, cfg, sixteen))
        {
            rest.push((*name, uses));
        }
    }
    // Pass 3b: the other folded forms, then embeddings.
    for (name, uses) in rest {
        if resolver.query_half(name, uses) {
            continue;
        }
        for u in uses {
            let sixteen = sixteen_bit.contains(name);
            if !(resolver.level_row_use(name, u, cfg, sixteen) || resolver.folded_use(name, u, cfg))
            {
                resolver.embedding_use(name, u);
            }
        }
    }
    resolver.assemble_in_projections();
    resolver.assemble_query_embeddings();
    resolver.assemble_level_embed(cfg);
    resolver.assemble_initial_references();
    resolver.refuse_unread_positions();
    let Resolver {
        claims,
        mut err,
        notes,
        ..
    } = resolver;
    err.extend(claims.problems);
    if !err.is_empty() {
        return Err(err);
    }
    let mut resolved = Resolved {
        tensors: HashMap::new(),
        sources: BTreeMap::new(),
        used: claims.used,
        notes,
    };
    for (name, (t, inits, how)) in claims.tensors {
        let init = inits.join(", ");
        resolved
            .sources
            .insert(name.clone(), format!("{init} ({how})"));
        resolved.tensors.insert(name, t);
    }
    Ok(resolved)
}

struct Resolver<'a, 'g> {
    graph: &'a Graph<'g>,
    wanted: &'a HashMap<String, Vec<usize>>,
    claims: Claims,
    targets: HashMap<usize, Target>,
    /// In-projection blocks by module: (weight `[d, d]`, initializer) per role.
    in_proj: BTreeMap<String, [Option<(Tensor, String)>; 3]>,
    in_proj_bias: BTreeMap<String, [Option<(Tensor, String)>; 3]>,
    /// Square linear blocks of unknown module, placed once the out-projections are known.
    pending_blocks: Vec<(String, Use, Tensor)>,
    /// The model's side of the contract (its sine positions).
    contract: &'a dyn Contract,
    /// Query embeddings found as halves by module: (position, content).
    query_halves: BTreeMap<String, [Option<(Tensor, String)>; 2]>,
    /// Rows of `level_embed` found in folded forms, by level, and the largest spread allowed
    /// between two readings of one (16-bit exports round them).
    level_rows: Vec<Option<folded::LevelRow>>,
    level_spread: f32,
    /// Constants read as one level's sine positions alone: their level.
    sine_levels: HashMap<String, usize>,
    /// The pose decoder's initial references found folded.
    initial_refs: Vec<folded::InitialReferences>,
    /// Why initializers were not read as a folded form they could have been.
    notes: BTreeMap<String, Vec<String>>,
    /// View-sized constants at a positions consumer that fit no positions reading, with the
    /// error they are unless another folded form reads them.
    unread_positions: Vec<(String, String)>,
    err: Vec<String>,
}

const ROLES: [&str; 3] = ["q", "k", "v"];

/// Whether `Gemm` node `n` is `x W^T + b` or `x W + b` (no scaling, no transposed input).
fn gemm_is_linear(n: &candle_onnx::onnx::NodeProto) -> bool {
    n.attribute.iter().all(|a| match a.name.as_str() {
        "alpha" | "beta" => a.f == 1.0,
        "transA" => a.i == 0,
        _ => true,
    })
}

/// Puts `value` (from `init`) in place `slot` of a tensor found in parts; an agreeing copy is
/// fine, another value is an error naming both initializers (`what` names the place).
fn place<const N: usize>(
    parts: &mut [Option<(Tensor, String)>; N],
    slot: usize,
    value: Tensor,
    init: &str,
    what: &str,
) -> Result<(), String> {
    match &parts[slot] {
        Some((old, old_init)) if !same(old, &value) => Err(format!(
            "initializers {old_init} and {init} are both its {what}"
        )),
        Some(_) => Ok(()),
        None => {
            parts[slot] = Some((value, init.to_string()));
            Ok(())
        }
    }
}

/// `dims` without leading 1s (a batch of one), keeping at least one.
fn without_leading_ones(dims: &[usize]) -> Vec<usize> {
    let first = dims
        .iter()
        .position(|&d| d != 1)
        .unwrap_or(dims.len().saturating_sub(1));
    dims[first..].to_vec()
}

impl Resolver<'_, '_> {
    fn wants(&self, name: &str) -> bool {
        self.wanted.contains_key(name)
    }

    /// Whether initializer `init` is one of the in-projection blocks or biases found.
    fn in_proj_member(&self, init: &str) -> bool {
        self.in_proj
            .values()
            .chain(self.in_proj_bias.values())
            .flatten()
            .flatten()
            .any(|(_, i)| i == init)
    }

    /// Claims `name` unless the initializer already gave it by name.
    fn claim(&mut self, name: String, value: Tensor, init: &str, how: String) {
        if name == init {
            return;
        }
        self.claims.claim(name, value, init, how);
    }

    /// Where a use sits, for the provenance: `Transpose [1, 0] -> MatMul input 1 at scope`.
    fn how(&self, u: &Use, what: &str) -> String {
        let n = &self.graph.nodes[u.node];
        let mut steps = u.steps.clone();
        steps.push(format!(
            "{} input {} at `{}`",
            n.op_type,
            u.slot,
            self.graph.scope(u.node)
        ));
        format!("{}: {what}", steps.join(" -> "))
    }

    /// Pass 1: weights, norms and their targets.
    fn weight_use(&mut self, init: &str, u: &Use) {
        let n = &self.graph.nodes[u.node];
        let s = self.graph.scope(u.node).to_string();
        let flat = |t: &Tensor| t.flatten_all().ok();
        match (n.op_type.as_str(), u.slot) {
            ("Conv", 1) => {
                if let Some(m) = self.module(&s, "weight", u.value.dims()) {
                    let how = self.how(u, "the convolution's weight");
                    self.claim(format!("{m}.weight"), u.value.clone(), init, how);
                    self.targets.insert(u.node, Target::Linear(m));
                }
            }
            // A Gemm that scales its product or transposes its input is no Linear.
            ("Gemm", 1) if !gemm_is_linear(n) => {}
            ("Gemm", 1) => {
                let trans_b = n.attribute.iter().any(|a| a.name == "transB" && a.i == 1);
                let weight = if trans_b {
                    Some(u.value.clone())
                } else {
                    u.value.t().and_then(|t| t.contiguous()).ok()
                };
                if let Some(w) = weight {
                    self.linear_weight(init, u, &s, w);
                }
            }
            ("MatMul", 1) if u.value.rank() == 2 => {
                if let Ok(w) = u.value.t().and_then(|t| t.contiguous()) {
                    self.linear_weight(init, u, &s, w);
                }
            }
            ("LayerNormalization", 1 | 2) | ("BatchNormalization", 1..=4) => {
                let key = match (n.op_type.as_str(), u.slot) {
                    (_, 1) => "weight",
                    (_, 2) => "bias",
                    (_, 3) => "running_mean",
                    _ => "running_var",
                };
                if let Some(v) = flat(&u.value) {
                    if let Some(m) = self.module(&s, key, v.dims()) {
                        let how = self.how(u, key);
                        self.claim(format!("{m}.{key}"), v, init, how);
                    }
                }
            }
            ("Mul", slot) if slot < 2 => {
                let Some(other) = n.input.get(1 - slot) else {
                    return;
                };
                let v = flat(&u.value);
                let m = v
                    .as_ref()
                    .and_then(|v| self.module(&s, "weight", v.dims()))
                    .filter(|_| self.graph.comes_from_instance_norm(other));
                if let (Some(m), Some(v)) = (m, v) {
                    let how = self.how(u, "the GroupNorm's scale");
                    self.claim(format!("{m}.weight"), v, init, how);
                    self.targets.insert(u.node, Target::Linear(m));
                }
            }
            _ => {}
        }
    }

    /// A linear weight `w` (`[out, in]`) of the product at `u`, module scope `s`.
    fn linear_weight(&mut self, init: &str, u: &Use, s: &str, w: Tensor) {
        if let Some(module) = init.strip_suffix(".weight").filter(|_| self.wants(init)) {
            // Taken by its name; a bias added to its product is that module's.
            self.targets
                .insert(u.node, Target::Linear(module.to_string()));
            return;
        }
        let dims = w.dims().to_vec();
        if dims.len() != 2 {
            return;
        }
        let module = self
            .module(s, "weight", &dims)
            .or_else(|| self.module_of_named_bias(u.node, &dims));
        if let Some(m) = module {
            let how = self.how(u, "a Linear's weight, transposed back");
            self.claim(format!("{m}.weight"), w, init, how);
            self.targets.insert(u.node, Target::Linear(m));
            return;
        }
        let d = dims[1];
        match self.module(s, "in_proj_weight", &[3 * d, d]) {
            Some(m) if dims == [3 * d, d] => {
                let how = self.how(u, "the in-projection, transposed back");
                self.claim(format!("{m}.in_proj_weight"), w, init, how);
                self.targets.insert(u.node, Target::InProj(m));
            }
            Some(m) if dims == [d, d] => self.in_proj_block(&m, init, u, w),
            // A square block outside any attention's scope (attention written out in the
            // top-level forward): its module is known once the out-projections are.
            None if dims == [d, d] => self.pending_blocks.push((init.to_string(), u.clone(), w)),
            _ => {}
        }
    }

    /// Block `w` of module `m`'s in-projection, its role (q, k or v) told by its data flow.
    fn in_proj_block(&mut self, m: &str, init: &str, u: &Use, w: Tensor) {
        let Some(role) = self.attention_role(u.node) else {
            self.err.push(format!(
                "{m}: initializer {init} is an in-projection block whose product reaches no \
                 attention product, so it is neither q, k nor v"
            ));
            return;
        };
        let parts = self.in_proj.entry(m.to_string()).or_default();
        if let Err(e) = place(parts, role, w, init, &format!("{} block", ROLES[role])) {
            self.err.push(format!("{m}: {e}"));
        }
        self.targets
            .insert(u.node, Target::InProjPart(m.to_string(), role));
    }

    /// Pass 1b: square blocks whose module the scopes did not give belong to the attention
    /// whose out-projection their products reach.
    fn place_pending_blocks(&mut self) {
        for (init, u, w) in std::mem::take(&mut self.pending_blocks) {
            if let Some(m) = self.attention_module(u.node) {
                self.in_proj_block(&m, &init, &u, w);
            }
        }
    }

    /// The attention module (`m` of `m.out_proj`) whose out-projection the product of `node`
    /// reaches through the score and value products.
    fn attention_module(&self, node: usize) -> Option<String> {
        let mut at = node;
        for _ in 0..4 {
            let (next, _) = self.graph.next_product(at)?;
            if let Some(Target::Linear(m)) = self.targets.get(&next) {
                return m.strip_suffix(".out_proj").map(str::to_string);
            }
            at = next;
        }
        None
    }

    /// The module at scope `s` whose tensor `key` has shape `dims`: `s` itself when the contract
    /// has `s.key`, else the one module under `s`'s parent whose path ends with `s`'s last name
    /// (a method such as `cross_attn.project_values` calling `value_proj` leaves `cross_attn`
    /// out of TorchScript's scopes).
    fn module(&self, s: &str, key: &str, dims: &[usize]) -> Option<String> {
        if self.wants(&format!("{s}.{key}")) {
            return Some(s.to_string());
        }
        let (parent, last) = s.rsplit_once('.')?;
        let (head, tail) = (format!("{parent}."), format!(".{last}"));
        let suffix = format!(".{key}");
        let mut found = self.wanted.iter().filter_map(|(name, shape)| {
            let m = name.strip_suffix(&suffix)?;
            (shape.as_slice() == dims && m.starts_with(&head) && m.ends_with(&tail))
                .then(|| m.to_string())
        });
        match (found.next(), found.next()) {
            (Some(m), None) => Some(m),
            _ => None,
        }
    }

    /// The module of a product whose added bias is a named contract bias `m.bias` with a weight
    /// of shape `dims` (the neighbouring tensor names the module when scopes do not).
    fn module_of_named_bias(&self, node: usize, dims: &[usize]) -> Option<String> {
        let out = self.graph.nodes[node].output.first()?;
        self.graph.readers(out).iter().find_map(|&(r, slot)| {
            let n = &self.graph.nodes[r];
            let other = n.input.get(1 - slot.min(1))?;
            let m = other.strip_suffix(".bias")?;
            (n.op_type == "Add"
                && self.wants(other)
                && self.wanted.get(&format!("{m}.weight")).map(Vec::as_slice) == Some(dims))
            .then(|| m.to_string())
        })
    }

    /// q (0), k (1) or v (2): where the product of in-projection block `node` flows.
    fn attention_role(&self, node: usize) -> Option<usize> {
        let (product, slot) = self.graph.next_product(node)?;
        let other = self.graph.nodes[product].input.get(1 - slot.min(1))?;
        Some(if self.graph.comes_from_softmax(other) {
            2
        } else if slot == 0 {
            0
        } else {
            1
        })
    }

    /// Pass 2: biases. Input 2 of a resolved `Conv` or `Gemm` is its module's bias (a `Conv`'s
    /// is BatchNorm folded in when the contract's convolution has none); an initializer added to
    /// a resolved product (or to a GroupNorm's scaled output) is that module's bias. Each must
    /// have the bias's shape.
    fn bias_use(&mut self, init: &str, u: &Use) {
        let n = &self.graph.nodes[u.node];
        let target = match (n.op_type.as_str(), u.slot) {
            ("Conv" | "Gemm", 2) => self.targets.get(&u.node).cloned(),
            ("Add", slot) if slot < 2 => n
                .input
                .get(1 - slot)
                .and_then(|i| self.graph.producer(i))
                .and_then(|p| self.targets.get(&p).cloned()),
            _ => None,
        };
        let (Some(target), Ok(v)) = (target, u.value.flatten_all()) else {
            return;
        };
        match target {
            Target::Linear(m) => {
                let (name, folded) = (format!("{m}.bias"), !self.wants(&format!("{m}.bias")));
                let shape = if folded {
                    // A convolution without bias in the contract: BatchNorm folded in, one
                    // value per output channel.
                    let cout = (n.op_type == "Conv")
                        .then(|| self.wanted.get(&format!("{m}.weight")))
                        .flatten()
                        .and_then(|w| w.first().copied());
                    cout.map(|c| vec![c])
                } else {
                    self.wanted.get(&name).cloned()
                };
                if shape.as_deref() != Some(v.dims()) {
                    return;
                }
                let what = match (n.op_type.as_str(), folded) {
                    ("Conv", true) => "the convolution's bias, BatchNorm folded in",
                    ("Conv" | "Gemm", _) => "the product's bias",
                    _ => "added to that module's product: its bias",
                };
                let how = self.how(u, what);
                self.claim(name, v, init, how);
            }
            Target::InProj(m) => {
                let how = self.how(u, "the in-projection's bias");
                self.claim(format!("{m}.in_proj_bias"), v, init, how);
            }
            Target::InProjPart(m, role) => {
                let parts = self.in_proj_bias.entry(m.clone()).or_default();
                if let Err(e) = place(parts, role, v, init, &format!("{} bias", ROLES[role])) {
                    self.err.push(format!("{m}: {e}"));
                }
            }
        }
    }

    /// Pass 3: an initializer nothing else claimed, used as it is (an embedding expanded to the
    /// batch), is the one embedding of its module with its shape.
    fn embedding_use(&mut self, init: &str, u: &Use) {
        // The use belongs to the first module its data flows into (scopes alone mislead when
        // layers are driven from the top-level forward).
        let s = self
            .module_downstream(u.node)
            .unwrap_or_else(|| self.graph.scope(u.node).to_string());
        let dims = without_leading_ones(u.value.dims());
        // The embedding as it is, or expanded to the batch (copies along a first axis).
        let fits = |shape: &[usize]| {
            (dims == shape || dims.len() == shape.len() + 1 && dims.ends_with(shape))
                .then(|| folded::fit(&u.value, shape.iter().product()))
                .flatten()
        };
        // The embedding's owner (`pose_decoder` of `pose_decoder.query_embed.weight`, the root
        // for `level_embed`) holds the use.
        let under = |name: &str| {
            let owner = name
                .trim_end_matches(".weight")
                .rsplit_once('.')
                .map_or("", |(owner, _)| owner);
            s.starts_with(owner)
        };
        let mut candidates: Vec<&String> = self
            .wanted
            .iter()
            .filter(|(name, shape)| {
                under(name)
                    && (name.ends_with("embed") || name.ends_with("embed.weight"))
                    && fits(shape).is_some()
                    && !self.claims.has(name)
            })
            .map(|(name, _)| name)
            .collect();
        candidates.sort();
        match candidates.as_slice() {
            [] => {}
            [one] => {
                let name = (*one).clone();
                let shape = self.wanted[&name].clone();
                if let Some(Ok(v)) = fits(&shape).map(|v| v.reshape(shape.as_slice())) {
                    let how = self.how(u, "the module's one embedding of this shape");
                    self.claim(name, v, init, how);
                }
            }
            many => self.err.push(format!(
                "initializer {init} {dims:?} at `{s}` could be any of {}",
                many.iter()
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )),
        }
    }

    /// The first module (a resolved product's) that the output of `node` flows into, breadth
    /// first.
    fn module_downstream(&self, node: usize) -> Option<String> {
        let mut frontier = vec![node];
        let mut seen = std::collections::HashSet::from([node]);
        for _ in 0..32 {
            let mut next = Vec::new();
            for &n in &frontier {
                for out in &self.graph.nodes[n].output {
                    for &(r, _) in self.graph.readers(out) {
                        match self.targets.get(&r) {
                            Some(
                                Target::Linear(m) | Target::InProj(m) | Target::InProjPart(m, _),
                            ) => return Some(m.clone()),
                            None if seen.insert(r) => next.push(r),
                            None => {}
                        }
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

    /// The in-projections found as three blocks, concatenated q, k, v.
    fn assemble_in_projections(&mut self) {
        let weights = std::mem::take(&mut self.in_proj);
        let mut biases = std::mem::take(&mut self.in_proj_bias);
        for (m, parts) in weights {
            let Some(w) = self.complete(&m, "in-projection block", parts) else {
                continue;
            };
            let how = "three in-projection blocks, told apart by their data flow";
            self.claims
                .claim_from(format!("{m}.in_proj_weight"), w.0, w.1, how.into(), AGREE);
            let Some(bias) = biases.remove(&m) else {
                self.err
                    .push(format!("{m}: in-projection blocks without biases"));
                continue;
            };
            if let Some(b) = self.complete(&m, "in-projection bias", bias) {
                self.claims.claim_from(
                    format!("{m}.in_proj_bias"),
                    b.0,
                    b.1,
                    "the biases added to those blocks".into(),
                    AGREE,
                );
            }
        }
    }

    /// Three blocks concatenated in q, k, v order with their initializers' names, or an error
    /// naming the ones missing.
    fn complete(
        &mut self,
        m: &str,
        what: &str,
        parts: [Option<(Tensor, String)>; 3],
    ) -> Option<(Tensor, Vec<String>)> {
        let missing: Vec<&str> = (0..3)
            .filter(|&r| parts[r].is_none())
            .map(|r| ROLES[r])
            .collect();
        if !missing.is_empty() {
            let found: Vec<String> = (0..3)
                .filter_map(|r| {
                    parts[r]
                        .as_ref()
                        .map(|(_, i)| format!("{} = {i}", ROLES[r]))
                })
                .collect();
            self.err.push(format!(
                "{m}: no {what} for {} (found {})",
                missing.join(", "),
                if found.is_empty() {
                    "none".to_string()
                } else {
                    found.join(", ")
                }
            ));
            return None;
        }
        let parts: Vec<(Tensor, String)> = parts.into_iter().flatten().collect();
        let tensors: Vec<&Tensor> = parts.iter().map(|p| &p.0).collect();
        let names: Vec<&str> = parts.iter().map(|p| p.1.as_str()).collect();
        match Tensor::cat(&tensors, 0) {
            Ok(t) => Some((t, names.iter().map(|n| n.to_string()).collect())),
            Err(e) => {
                self.err.push(format!("{m}: {what}s: {e}"));
                None
            }
        }
    }
}
