//! Constants that torch's dynamo exporter (its optimiser, on by default) folds out of weights,
//! read back where the contract allows it exactly:
//!
//! - the encoder's positions, `sine + level_embed[l]` per level: the contract's sine positions
//!   are subtracted, and what is left must be one vector per level (`level_embed`);
//! - a decoder's query embedding, sliced into its position and content halves and expanded to
//!   the batch: the content half is the one whose sum feeds a `LayerNormalization` (the first
//!   residual), the position half the other (added to every layer's queries);
//! - the pose decoder's initial references `ref_pose_head(query_pos)`, which depend on weights
//!   alone: the product cannot be split back into `ref_pose_head`, so it is kept as the folded
//!   form the pose decoder accepts instead (`pose_decoder.initial_reference_logits`).

use candle_core::{Device, Tensor};

use super::{place, without_leading_ones, Resolver, Use};
use crate::config::Config;
use crate::weights::{FIRST_RESIDUAL, INITIAL_LOGITS, QUERY_POS};

/// Largest spread of `positions - sine` within one level still read as one level embedding:
/// the rounding of the exporter's sines, about 1e-7 in f32, and 2^-9 (the spacing of f16 values
/// near 2) in a 16-bit export.
const LEVEL_SPREAD: f32 = 1e-4;
const LEVEL_SPREAD_16_BIT: f32 = 2e-3;

impl Resolver<'_, '_> {
    /// Claims what a folded constant holds; `false` when `u` is not one of the folded forms.
    /// `sixteen_bit`: the initializer is stored in f16 or bf16.
    pub(super) fn folded_use(
        &mut self,
        init: &str,
        u: &Use,
        cfg: &Config,
        sixteen_bit: bool,
    ) -> bool {
        let node = &self.graph.nodes[u.node];
        let dims = without_leading_ones(u.value.dims());
        let scope = self.graph.scope(u.node).to_string();
        if node.op_type == "LayerNormalization" && u.slot == 0 {
            return self.first_residual(init, u, &dims, &scope);
        }
        if node.op_type != "Add" || u.slot > 1 {
            return false;
        }
        let spread = if sixteen_bit {
            LEVEL_SPREAD_16_BIT
        } else {
            LEVEL_SPREAD
        };
        self.level_embed(init, u, &dims, cfg, spread) || self.initial_logits(init, u, &dims, cfg)
    }

    fn level_embed(
        &mut self,
        init: &str,
        u: &Use,
        dims: &[usize],
        cfg: &Config,
        spread: f32,
    ) -> bool {
        let d = cfg.d_model;
        for view in [cfg.hor_shape, cfg.ver_shape] {
            let levels = Config::level_shapes(view);
            let tokens: usize = levels.iter().map(|(r, c)| r * c).sum();
            if dims != [tokens, d] {
                continue;
            }
            let Ok(values) = u.value.flatten_all().and_then(|t| t.to_vec1::<f32>()) else {
                return false;
            };
            let mut embed = Vec::with_capacity(levels.len() * d);
            let mut start = 0;
            for &(rows, cols) in &levels {
                let sine = self.contract.sine_position(rows, cols, d);
                let level = &values[start * d..(start + rows * cols) * d];
                let residual: Vec<f32> = level.iter().zip(&sine).map(|(p, s)| p - s).collect();
                let mut mean = vec![0f64; d];
                for token in residual.chunks(d) {
                    mean.iter_mut()
                        .zip(token)
                        .for_each(|(m, &r)| *m += r as f64);
                }
                let mean: Vec<f32> = mean
                    .iter()
                    .map(|m| (m / (rows * cols) as f64) as f32)
                    .collect();
                let constant = residual
                    .chunks(d)
                    .all(|t| t.iter().zip(&mean).all(|(a, b)| (a - b).abs() <= spread));
                if !constant {
                    return false;
                }
                embed.extend_from_slice(&mean);
                start += rows * cols;
            }
            let Ok(t) = Tensor::from_vec(embed, (levels.len(), d), &Device::Cpu) else {
                return false;
            };
            let how = self.how(
                u,
                "the folded positions less the contract's sine positions, one vector per level",
            );
            // Both views' positions give it; in a 16-bit export they agree to its rounding only.
            self.claims.claim_from(
                "level_embed".into(),
                t,
                vec![init.to_string()],
                how,
                spread.max(super::AGREE),
            );
            return true;
        }
        false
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

    /// A constant added to the pose head's first refinement: `σ⁻¹(σ(ref_pose_head(pos)))`.
    fn initial_logits(&mut self, init: &str, u: &Use, dims: &[usize], cfg: &Config) -> bool {
        let k = cfg.num_joints;
        if dims != [cfg.num_queries, k, 3] || self.claims.has("pose_decoder.ref_pose_head.weight") {
            return false;
        }
        let Some(other) = self.graph.nodes[u.node].input.get(1 - u.slot) else {
            return false;
        };
        if !self.flows_from(other, "pose_decoder.pose_head") {
            return false;
        }
        let Ok(t) = u.value.reshape((cfg.num_queries, 3 * k)) else {
            return false;
        };
        let how = self.how(
            u,
            "the initial references' logits ref_pose_head(query_pos), folded by the exporter",
        );
        self.claim(format!("pose_decoder.{INITIAL_LOGITS}"), t, init, how);
        true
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
}

/// A `[n, d]` tensor from `value` of `dims` `[n, d]`, or `[copies, n, d]` whose copies (an
/// expansion to the batch) are all equal.
fn one_copy(value: &Tensor, dims: &[usize]) -> Option<Tensor> {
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
