//! Constants that an exporter folded out of weights (TorchScript's constant folding, the dynamo
//! exporter's optimiser), read back where the contract allows it exactly.
//!
//! A folded constant is known by what consumes it and by its element count, whatever shape the
//! folding left (batch copies, unit axes, a 2D map channel-first or last); every reading
//! consistent with both is checked against the contract's arithmetic, and exactly one verified
//! reading is accepted (several that disagree are an error naming them):
//!
//! - the encoder's positions, `sine + level_embed[l]`: one level, a view's levels or both
//!   views' concatenated; the contract's sine positions are subtracted, and what is left must be
//!   one vector per level (a row of `level_embed`; none left: the sine positions alone);
//! - a row of `level_embed` alone (`[d]`, `[1, d, 1, 1]`, ...) added to sine positions (a
//!   constant read as such, or computed in the graph from `Sin`/`Cos`): its level is the slot at
//!   which the sum enters the concatenation of the levels;
//! - a decoder's query embedding, whole or sliced into its position and content halves, expanded
//!   to the batch: the content half is the one whose sum feeds a `LayerNormalization` (the first
//!   residual), the position half the other (added to every layer's queries);
//! - the pose decoder's initial references `ref_pose_head(query_pos)`, which depend on weights
//!   alone, as logits (added to the first refinement) or after the sigmoid (entering the
//!   inverse sigmoid of the first refinement): the product cannot be split back into
//!   `ref_pose_head`, so it is kept as the folded form the pose decoder accepts instead
//!   (`pose_decoder.initial_reference_logits`);
//! - a decoder's first self-attention, folded into the constant entering its first `norm1`.

use candle_core::{Device, Tensor};

use super::{place, without_leading_ones, Resolver, Use};
use crate::config::Config;
use crate::weights::{FIRST_RESIDUAL, INITIAL_LOGITS, QUERY_POS};

/// Largest spread of `positions - sine` within one level still read as one level embedding:
/// the rounding of the exporter's sines, about 1e-7 in f32, and 2^-9 (the spacing of f16 values
/// near 2) in a 16-bit export.
const LEVEL_SPREAD: f32 = 1e-4;
const LEVEL_SPREAD_16_BIT: f32 = 2e-3;

/// The contract's inverse sigmoid clamps at this distance from 0 and 1.
const INVERSE_SIGMOID_EPS: f32 = 1e-5;

const VIEWS: [&str; 2] = ["horizontal", "vertical"];

/// One row of `level_embed` found: its value, the initializer and how it was read.
pub(super) type LevelRow = (Vec<f32>, String, String);

/// The initial references found in one form: `[N, 3K]` logits, the initializer, how.
pub(super) struct InitialReferences {
    logits: Tensor,
    sigmoid: bool,
    init: String,
    how: String,
}

/// Per level covered by a positions constant, its row of `level_embed` (`None`: the sine
/// positions alone).
type LevelRows = Vec<(usize, Option<Vec<f32>>)>;

/// One verified reading of a positions constant: what it covers, and its rows.
type PositionsReading = (String, LevelRows);

/// The levels a positions constant may cover, in order: (level, rows, cols) each.
type Span = Vec<(usize, usize, usize)>;

impl Resolver<'_, '_> {
    /// Pass 3a: an unmapped initializer added to something or concatenated, read as folded
    /// positions.
    /// `sixteen_bit`: the initializer is stored in f16 or bf16.
    pub(super) fn positions_use(
        &mut self,
        init: &str,
        u: &Use,
        cfg: &Config,
        sixteen_bit: bool,
    ) -> bool {
        let op = self.graph.nodes[u.node].op_type.as_str();
        if !(op == "Add" && u.slot < 2 || op == "Concat") {
            return false;
        }
        let spread = if sixteen_bit {
            LEVEL_SPREAD_16_BIT
        } else {
            LEVEL_SPREAD
        };
        let d = cfg.d_model;
        let views = [cfg.hor_shape, cfg.ver_shape].map(Config::level_shapes);
        let numbered = |v: usize| -> Span {
            views[v]
                .iter()
                .enumerate()
                .map(|(l, &(r, c))| (l, r, c))
                .collect()
        };
        // The spans a positions constant may cover: one level, a view's levels, both views'.
        let mut spans: Vec<(String, Span)> = Vec::new();
        for (v, view) in VIEWS.iter().enumerate() {
            for level in numbered(v) {
                let label = format!("level {} of the {view} view", level.0);
                spans.push((label, vec![level]));
            }
            spans.push((format!("the {view} view's levels"), numbered(v)));
        }
        spans.push((
            "both views' levels".into(),
            [numbered(0), numbered(1)].concat(),
        ));
        let mut readings: Vec<PositionsReading> = Vec::new();
        let mut failed = Vec::new();
        // Whether a whole view's (or both views') count fits: then it cannot be anything else.
        let mut view_sized = false;
        for (label, span) in spans {
            let tokens: usize = span.iter().map(|&(_, r, c)| r * c).sum();
            // One token leaves nothing to check (any vector is sine plus a constant): such a
            // level is read with the others, or as a row of its own.
            if tokens < 2 {
                continue;
            }
            let Some(values) = fit(&u.value, tokens * d) else {
                continue;
            };
            // A single level's map may be channel-first ([d, rows, cols]).
            let layouts = if span.len() == 1 {
                vec![values.clone(), transposed(&values, d, tokens)]
            } else {
                vec![values]
            };
            view_sized |= span.len() > 1;
            for values in layouts {
                let Ok(values) = values.to_vec1::<f32>() else {
                    continue;
                };
                match self.level_residuals(&values, &span, d, spread) {
                    Ok(rows) => readings.push((label.clone(), rows)),
                    Err(seen) => {
                        failed.push(format!("{label} (its remainder varies by {seen:.1e})"))
                    }
                }
            }
        }
        let mut distinct: Vec<PositionsReading> = Vec::new();
        for (label, rows) in readings {
            let Some(rows) = by_level(rows, spread) else {
                failed.push(format!("{label} (its levels disagree)"));
                continue;
            };
            if !distinct.iter().any(|(_, r)| same_rows(r, &rows, spread)) {
                distinct.push((label, rows));
            }
        }
        let readings = distinct;
        match readings.as_slice() {
            [] if view_sized => {
                // A view's positions the contract cannot express (running the contract's
                // instead would silently compute something else), unless another folded
                // form reads it: judged once those have had their turn.
                self.unread_positions.push((
                    init.to_string(),
                    format!(
                        "initializer {init} {:?} is where a view's positions go, but is not the \
                         contract's sine positions plus one vector per level: not the positions \
                         of {}",
                        u.value.dims(),
                        failed.join(", ")
                    ),
                ));
                false
            }
            [] => {
                if !failed.is_empty() {
                    self.note(init, format!("not the positions of {}", failed.join(", ")));
                }
                false
            }
            [(label, rows)] => {
                let how = self.how(
                    u,
                    &format!("{label}: the folded positions less the contract's sine positions"),
                );
                let mut sine_levels = Vec::new();
                for (level, row) in rows {
                    match row {
                        Some(row) => self.level_row(*level, row.clone(), init, &how, spread),
                        None => sine_levels.push(*level),
                    }
                }
                if rows.len() == 1 && !sine_levels.is_empty() {
                    self.sine_levels.insert(init.to_string(), sine_levels[0]);
                }
                self.claims.used.insert(init.to_string());
                true
            }
            many => {
                let labels: Vec<&str> = many.iter().map(|(l, _)| l.as_str()).collect();
                self.err.push(format!(
                    "initializer {init} {:?} reads as the positions of {}, with different level \
                     embeddings",
                    u.value.dims(),
                    labels.join(" and of ")
                ));
                true
            }
        }
    }

    /// Per level of `span` (level, rows, cols), `positions - sine` as one vector (`None` when it
    /// is zero: the sine positions alone); `Err` with the spread seen when it is not constant.
    fn level_residuals(
        &self,
        values: &[f32],
        span: &[(usize, usize, usize)],
        d: usize,
        spread: f32,
    ) -> Result<LevelRows, f32> {
        let mut start = 0;
        let mut rows = Vec::with_capacity(span.len());
        for &(level, r, c) in span {
            let sine = self.contract.sine_position(r, c, d);
            let part = &values[start * d..(start + r * c) * d];
            let residual: Vec<f32> = part.iter().zip(&sine).map(|(p, s)| p - s).collect();
            let mut mean = vec![0f64; d];
            for token in residual.chunks(d) {
                mean.iter_mut()
                    .zip(token)
                    .for_each(|(m, &x)| *m += f64::from(x));
            }
            let mean: Vec<f32> = mean.iter().map(|m| (m / (r * c) as f64) as f32).collect();
            let seen = residual
                .chunks(d)
                .flat_map(|t| t.iter().zip(&mean).map(|(a, b)| (a - b).abs()))
                .fold(0f32, f32::max);
            if seen.is_nan() || seen > spread {
                return Err(seen);
            }
            let zero = mean.iter().all(|m| m.abs() <= spread);
            rows.push((level, (!zero).then_some(mean)));
            start += r * c;
        }
        Ok(rows)
    }

    /// Pass 3b: a `[d]` constant added to sine positions, read as one row of `level_embed`.
    pub(super) fn level_row_use(
        &mut self,
        init: &str,
        u: &Use,
        cfg: &Config,
        sixteen_bit: bool,
    ) -> bool {
        let node = &self.graph.nodes[u.node];
        if node.op_type != "Add" || u.slot > 1 {
            return false;
        }
        let Some(row) = fit(&u.value, cfg.d_model) else {
            return false;
        };
        let Some(other) = node.input.get(1 - u.slot) else {
            return false;
        };
        // The other side: a constant read as sine positions, or sines computed in the graph.
        let source = self.graph.layout_source(other);
        let sine_level = self.sine_levels.get(source).copied();
        let computed = sine_level.is_none() && self.graph.computed_from(other, &["Sin", "Cos"], 24);
        let slot = self.graph.concat_slot(u.node);
        let level = match (sine_level, slot) {
            (Some(l), Some(s)) if l == s => l,
            (Some(l), None) => l,
            (None, Some(s)) if computed => s,
            (Some(l), Some(s)) => {
                self.note(
                    init,
                    format!("added to level {l}'s sine positions but entering level {s}'s slot"),
                );
                return false;
            }
            _ => return false,
        };
        if level >= cfg.num_levels {
            return false;
        }
        let spread = if sixteen_bit {
            LEVEL_SPREAD_16_BIT
        } else {
            LEVEL_SPREAD
        };
        let what = format!(
            "row {level} of level_embed, added to that level's sine positions{}",
            if computed {
                " (computed in the graph)"
            } else {
                ""
            }
        );
        let how = self.how(u, &what);
        let Ok(row) = row.to_vec1::<f32>() else {
            return false;
        };
        self.level_row(level, row, init, &how, spread);
        self.claims.used.insert(init.to_string());
        true
    }

    /// Row `level` of `level_embed` is `row`; another reading of it must agree within `spread`.
    fn level_row(&mut self, level: usize, row: Vec<f32>, init: &str, how: &str, spread: f32) {
        if self.level_rows.len() <= level {
            self.level_rows.resize(level + 1, None);
        }
        match &self.level_rows[level] {
            Some((old, old_init, _)) => {
                let agree = old
                    .iter()
                    .zip(&row)
                    .all(|(a, b)| (a - b).abs() <= spread.max(super::AGREE));
                if !agree {
                    self.err.push(format!(
                        "level_embed: initializers {old_init} and {init} give row {level} different values"
                    ));
                }
            }
            None => self.level_rows[level] = Some((row, init.to_string(), how.to_string())),
        }
        self.level_spread = self.level_spread.max(spread);
    }

    /// `level_embed` from the rows found, when some were: every level's, or an error.
    pub(super) fn assemble_level_embed(&mut self, cfg: &Config) {
        let rows = std::mem::take(&mut self.level_rows);
        if rows.iter().all(Option::is_none) {
            return;
        }
        let missing: Vec<String> = (0..cfg.num_levels)
            .filter(|&l| rows.get(l).is_none_or(Option::is_none))
            .map(|l| l.to_string())
            .collect();
        if !missing.is_empty() {
            let found: Vec<String> = rows
                .iter()
                .enumerate()
                .filter_map(|(l, r)| {
                    r.as_ref()
                        .map(|(_, init, _)| format!("row {l} from {init}"))
                })
                .collect();
            self.err.push(format!(
                "level_embed: no folded form gives row {} ({})",
                missing.join(", "),
                found.join(", ")
            ));
            return;
        }
        let rows: Vec<LevelRow> = rows.into_iter().flatten().collect();
        let mut inits: Vec<String> = rows.iter().map(|(_, i, _)| i.clone()).collect();
        inits.dedup();
        let mut hows: Vec<String> = rows.iter().map(|(_, _, h)| h.clone()).collect();
        hows.dedup();
        let values: Vec<f32> = rows
            .iter()
            .flat_map(|(r, _, _)| r.iter().copied())
            .collect();
        match Tensor::from_vec(values, (cfg.num_levels, cfg.d_model), &Device::Cpu) {
            Ok(t) => {
                let tolerance = self.level_spread.max(super::AGREE);
                self.claims
                    .claim_from("level_embed".into(), t, inits, hows.join("; "), tolerance)
            }
            Err(e) => self.err.push(format!("level_embed: {e}")),
        }
    }

    /// Claims what a folded constant holds; `false` when `u` is not one of the folded forms.
    pub(super) fn folded_use(&mut self, init: &str, u: &Use, cfg: &Config) -> bool {
        let node = &self.graph.nodes[u.node];
        let dims = without_leading_ones(u.value.dims());
        let scope = self.graph.scope(u.node).to_string();
        if node.op_type == "LayerNormalization" && u.slot == 0 {
            return self.first_residual(init, u, &dims, &scope);
        }
        self.initial_references(init, u, cfg)
    }

    /// A constant entering a decoder's first `norm1`: the first layer's self-attention folded.
    /// The norm is known by its named scale where the scope does not say.
    fn first_residual(&mut self, init: &str, u: &Use, dims: &[usize], scope: &str) -> bool {
        let named_scale = self.graph.nodes[u.node]
            .input
            .get(1)
            .and_then(|w| w.strip_suffix(".weight"))
            .filter(|m| self.wants(&format!("{m}.weight")));
        let norm = named_scale.unwrap_or(scope);
        let Some(owner) = norm.strip_suffix(".layers.0.norm1").map(str::to_string) else {
            return false;
        };
        let Some(value) = one_copy(&u.value, dims) else {
            return false;
        };
        let wanted = format!("{owner}.layers.0.norm1.weight");
        if self.wanted.get(&wanted).map(Vec::as_slice) != value.dims().get(1..) {
            return false;
        }
        let how = self.how(
            u,
            "the first layer's tgt + self_attn(tgt + pos, tgt), folded by the exporter",
        );
        self.claim(
            format!("{owner}.layers.0.{FIRST_RESIDUAL}"),
            value,
            init,
            how,
        );
        true
    }

    /// A decoder's query-embedding half, expanded to the batch, judged over all its uses (each
    /// an `Add`): the content half is the one whose sum feeds a `LayerNormalization` (the first
    /// layer's residual), the position half the other. `false` when it is not one.
    pub(super) fn query_half(&mut self, init: &str, uses: &[Use]) -> bool {
        let Some(first) = uses.first() else {
            return false;
        };
        let adds = uses
            .iter()
            .all(|u| u.slot < 2 && self.graph.nodes[u.node].op_type == "Add");
        let dims = without_leading_ones(first.value.dims());
        let Some(value) = one_copy(&first.value, &dims).filter(|_| adds) else {
            return false;
        };
        let &[n, d] = value.dims() else {
            return false;
        };
        let downstream = self
            .module_downstream(first.node)
            .unwrap_or_else(|| self.graph.scope(first.node).to_string());
        let owner = self.wanted.iter().find_map(|(name, shape)| {
            let m = name.strip_suffix(".query_embed.weight")?;
            (shape.as_slice() == [n, 2 * d] && downstream.starts_with(m)).then(|| m.to_string())
        });
        let Some(owner) = owner else {
            return false;
        };
        let feeds_norm = uses.iter().any(|u| {
            self.graph.nodes[u.node].output.first().is_some_and(|out| {
                self.graph
                    .readers(out)
                    .iter()
                    .any(|&(r, _)| self.graph.nodes[r].op_type == "LayerNormalization")
            })
        });
        let half = usize::from(feeds_norm);
        let which = ["position half", "content half"][half];
        let halves = self.query_halves.entry(owner.clone()).or_default();
        if let Err(e) = place(halves, half, value, init, which) {
            self.err.push(format!("{owner}.query_embed.weight: {e}"));
        }
        self.claims.used.insert(init.to_string());
        true
    }

    /// A constant of the initial references' size where the first refinement uses them: added
    /// to the pose head's product (logits), or entering the inverse sigmoid that is (after the
    /// sigmoid). Kept for [`Self::assemble_initial_references`].
    fn initial_references(&mut self, init: &str, u: &Use, cfg: &Config) -> bool {
        let (n, k) = (cfg.num_queries, cfg.num_joints);
        if self.claims.has("pose_decoder.ref_pose_head.weight") {
            return false;
        }
        let Some(value) = fit(&u.value, n * 3 * k) else {
            return false;
        };
        let logits = self.added_to_pose_head(u.node, u.slot);
        let probabilities = value
            .to_vec1::<f32>()
            .is_ok_and(|v| v.iter().all(|p| (0.0..=1.0).contains(p)));
        let sigmoid = !logits && probabilities && self.inverse_sigmoid_of(u.node);
        if !logits && !sigmoid {
            return false;
        }
        let Ok(value) = value.reshape((n, 3 * k)) else {
            return false;
        };
        let what = if logits {
            "the initial references' logits ref_pose_head(query_pos), folded by the exporter"
        } else {
            "the initial references sigmoid(ref_pose_head(query_pos)), folded by the exporter"
        };
        let how = self.how(u, what);
        self.initial_refs.push(InitialReferences {
            logits: value,
            sigmoid,
            init: init.to_string(),
            how,
        });
        self.claims.used.insert(init.to_string());
        true
    }

    /// Whether input `slot` of `Add` node `node` meets, on its other input, a product of the
    /// pose head.
    fn added_to_pose_head(&self, node: usize, slot: usize) -> bool {
        let n = &self.graph.nodes[node];
        n.op_type == "Add"
            && slot < 2
            && n.input
                .get(1 - slot)
                .is_some_and(|other| self.flows_from(other, "pose_decoder.pose_head"))
    }

    /// Whether the output of `node` (a use of the references) reaches, through the inverse
    /// sigmoid's operators, an `Add` with the pose head's product.
    fn inverse_sigmoid_of(&self, node: usize) -> bool {
        const INVERSE_SIGMOID: [&str; 9] = [
            "Clip", "Max", "Min", "Sub", "Div", "Log", "Neg", "Identity", "Cast",
        ];
        let mut frontier = vec![node];
        let mut seen = std::collections::HashSet::from([node]);
        for _ in 0..8 {
            let mut next = Vec::new();
            for &at in &frontier {
                if !INVERSE_SIGMOID.contains(&self.graph.nodes[at].op_type.as_str()) {
                    continue;
                }
                for out in &self.graph.nodes[at].output {
                    for &(r, slot) in self.graph.readers(out) {
                        if self.added_to_pose_head(r, slot) {
                            return true;
                        }
                        if seen.insert(r) {
                            next.push(r);
                        }
                    }
                }
            }
            frontier = next;
        }
        false
    }

    /// `pose_decoder.initial_reference_logits` from the forms found: the logits, checked
    /// against every sigmoid form (`sigmoid(logits)` within 1e-6); from a sigmoid form alone,
    /// the contract's inverse sigmoid of it.
    pub(super) fn assemble_initial_references(&mut self) {
        let refs = std::mem::take(&mut self.initial_refs);
        let (sigmoids, logits): (Vec<_>, Vec<_>) = refs.into_iter().partition(|r| r.sigmoid);
        let chosen = match logits.first() {
            Some(l) => {
                for s in &sigmoids {
                    let agree = candle_nn::ops::sigmoid(&l.logits)
                        .is_ok_and(|p| super::within(&p, &s.logits, 1e-6));
                    if !agree {
                        self.err.push(format!(
                            "pose_decoder.{INITIAL_LOGITS}: {} (the references after the sigmoid) \
                             is not the sigmoid of {} (their logits)",
                            s.init, l.init
                        ));
                    }
                }
                Some((l.logits.clone(), &l.init, l.how.clone()))
            }
            None => sigmoids.first().and_then(|s| {
                for other in &sigmoids[1..] {
                    if !super::within(&other.logits, &s.logits, 1e-6) {
                        self.err.push(format!(
                            "pose_decoder.{INITIAL_LOGITS}: {} and {} (the references after the \
                             sigmoid) differ",
                            s.init, other.init
                        ));
                    }
                }
                let logit = inverse_sigmoid(&s.logits).ok()?;
                Some((logit, &s.init, s.how.clone()))
            }),
        };
        if let Some((t, init, how)) = chosen {
            let init = init.clone();
            for other in logits.iter().skip(1) {
                self.claims.claim_from(
                    format!("pose_decoder.{INITIAL_LOGITS}"),
                    other.logits.clone(),
                    vec![other.init.clone()],
                    other.how.clone(),
                    super::AGREE,
                );
            }
            self.claims.claim_from(
                format!("pose_decoder.{INITIAL_LOGITS}"),
                t,
                vec![init],
                how,
                super::AGREE,
            );
        }
    }

    /// Whether `value` is computed, a few steps back, from a product of a module under `prefix`.
    fn flows_from(&self, value: &str, prefix: &str) -> bool {
        let mut frontier = vec![value.to_string()];
        let mut seen = std::collections::HashSet::new();
        for _ in 0..8 {
            let mut next = Vec::new();
            for v in &frontier {
                let Some(p) = self.graph.producer(v).filter(|&p| seen.insert(p)) else {
                    continue;
                };
                if let Some(super::Target::Linear(m)) = self.targets.get(&p) {
                    if m.starts_with(prefix) {
                        return true;
                    }
                }
                next.extend(self.graph.nodes[p].input.iter().cloned());
            }
            frontier = next;
        }
        false
    }

    /// The query embeddings found as two halves, joined `[position | content]`.
    pub(super) fn assemble_query_embeddings(&mut self) {
        for (owner, halves) in std::mem::take(&mut self.query_halves) {
            match halves {
                [Some((pos, pi)), Some((tgt, ti))] => match Tensor::cat(&[&pos, &tgt], 1) {
                    Ok(t) => self.claims.claim_from(
                        format!("{owner}.query_embed.weight"),
                        t,
                        vec![pi, ti],
                        "its position and content halves, told apart by their data flow".into(),
                        super::AGREE,
                    ),
                    Err(e) => self.err.push(format!("{owner}.query_embed.weight: {e}")),
                },
                [Some((pos, pi)), None]
                    if self
                        .claims
                        .has(&format!("{owner}.layers.0.{FIRST_RESIDUAL}")) =>
                {
                    self.claims.claim(
                        format!("{owner}.{QUERY_POS}"),
                        pos,
                        &pi,
                        "the query embedding's position half; the content half was folded into \
                         the first layer's self-attention"
                            .into(),
                    )
                }
                [pos, tgt] => self.err.push(format!(
                    "{owner}.query_embed.weight: found its {} half only ({})",
                    if pos.is_some() { "position" } else { "content" },
                    pos.or(tgt).map(|(_, i)| i).unwrap_or_default()
                )),
            }
        }
    }

    /// The view-sized positions constants no folded form read: errors.
    pub(super) fn refuse_unread_positions(&mut self) {
        for (init, message) in std::mem::take(&mut self.unread_positions) {
            if !self.claims.used.contains(&init) {
                self.err.push(message);
            }
        }
    }

    /// Why initializer `init` was not read as a folded form it could have been.
    fn note(&mut self, init: &str, why: String) {
        self.notes.entry(init.to_string()).or_default().push(why);
    }
}

/// A `[n, d]` tensor from `value` of `dims` `[n, d]`, or `[copies, n, d]` whose copies (an
/// expansion to the batch) are all equal.
pub(super) fn one_copy(value: &Tensor, dims: &[usize]) -> Option<Tensor> {
    let value = value.reshape(dims).ok()?;
    match *dims {
        [_, _] => Some(value),
        [copies, _, _] => {
            let first = value.get(0).ok()?;
            (1..copies)
                .all(|c| value.get(c).is_ok_and(|v| super::same(&v, &first)))
                .then_some(first)
        }
        _ => None,
    }
}

/// The `count` values of `value` (flat), where it holds `count` values, or equal copies of
/// them along its first axis of more than one entry (an expansion to the batch).
pub(super) fn fit(value: &Tensor, count: usize) -> Option<Tensor> {
    let all = value.elem_count();
    let flat = value.flatten_all().ok()?;
    if all == count {
        return Some(flat);
    }
    let copies = without_leading_ones(value.dims()).first().copied()?;
    if copies < 2 || count == 0 || copies * count != all {
        return None;
    }
    let rows = flat.reshape((copies, count)).ok()?;
    let first = rows.get(0).ok()?;
    (1..copies)
        .all(|c| rows.get(c).is_ok_and(|v| super::same(&v, &first)))
        .then_some(first)
}

/// `[d, tokens]` values (a channel-first map) as `[tokens, d]`; as they are when they do not
/// convert (the reading then fails its check).
fn transposed(values: &Tensor, d: usize, tokens: usize) -> Tensor {
    values
        .reshape((d, tokens))
        .and_then(|t| t.t()?.contiguous()?.flatten_all())
        .unwrap_or_else(|_| values.clone())
}

/// A reading's rows by level, each level once (a level covered twice, as when an expansion
/// to the batch is read as both views, must agree within `spread`); `None` when they disagree.
fn by_level(rows: LevelRows, spread: f32) -> Option<LevelRows> {
    let mut out: LevelRows = Vec::new();
    for (level, row) in rows {
        match out.iter().find(|(l, _)| *l == level) {
            Some((_, seen)) => {
                if !same_rows(&[(level, seen.clone())], &[(level, row)], spread) {
                    return None;
                }
            }
            None => out.push((level, row)),
        }
    }
    out.sort_by_key(|(l, _)| *l);
    Some(out)
}

/// Whether two readings cover the same levels with rows equal within `spread`.
fn same_rows(
    a: &[(usize, Option<Vec<f32>>)],
    b: &[(usize, Option<Vec<f32>>)],
    spread: f32,
) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|((la, ra), (lb, rb))| {
            la == lb
                && match (ra, rb) {
                    (Some(x), Some(y)) => x.iter().zip(y).all(|(p, q)| (p - q).abs() <= spread),
                    (None, None) => true,
                    _ => false,
                }
        })
}

/// The contract's inverse sigmoid: `log(max(x, eps) / max(1 - x, eps))` of `x` clamped to
/// `[0, 1]`.
fn inverse_sigmoid(x: &Tensor) -> candle_core::Result<Tensor> {
    let x = x.clamp(0f32, 1f32)?;
    let num = x.clamp(INVERSE_SIGMOID_EPS, f32::MAX)?;
    let den = x.affine(-1.0, 1.0)?.clamp(INVERSE_SIGMOID_EPS, f32::MAX)?;
    (num / den)?.log()
}
