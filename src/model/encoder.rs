//! The cross-view deformable encoder: every layer updates both views' tokens `[B, n_v, d]`, each
//! attending to the other's (one shared MSDeformAttn), then LN, FFN, LN; returns the memory
//! `[B, n_hor + n_ver, d]`. When both views have one shape the two directions run stacked; one
//! attention serves both cases.
//! Implements weights/CONTRACT.md, section 4 ("Cross-view encoder (enc_layers layers)").
//! Kernels: `raptr_kernels::DeformSampling` (one view, 2D locations: `projected_into`) over a
//! `raptr_kernels::ViewLayout`; `raptr_kernels::FeedForward` (through
//! `nn::FeedForward`); `raptr_kernels::conv::PackedConv` (through `nn::Linear`) for the
//! projections; `raptr_kernels::conv::MapBuffers` for the caller's buffers (`Workspace`).

use raptr_kernels::conv::MapBuffers;
use raptr_kernels::{DeformSampling, KernelPath, ViewLayout};

use super::nn::{FeedForward, Linear};
use super::position::ViewGeometry;
use crate::config::Config;
use crate::error::{Error, Result};
use crate::weights::Scope;

/// Deformable DETR's multi-scale deformable attention.
#[derive(Clone, Debug)]
struct MsDeformAttn {
    /// `sampling_offsets` and `attention_weights` as one product on the query.
    query_proj: Linear,
    value_proj: Linear,
    output_proj: Linear,
    heads: usize,
}

/// Where the attention samples: the value view's levels, offsets divided by each level's
/// `(cols, rows)`.
#[derive(Clone, Debug)]
struct ValueView {
    sampler: DeformSampling,
}

impl ValueView {
    fn new(levels: &[(usize, usize)], kernels: KernelPath) -> Result<Self> {
        let layout = ViewLayout {
            levels: levels.to_vec(),
            col_axis: 0,
            row_axis: 1,
        };
        Ok(Self {
            sampler: DeformSampling::new(vec![layout], 2, kernels)?,
        })
    }
}

impl MsDeformAttn {
    fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let (d, m, s, p) = (cfg.d_model, cfg.num_heads, cfg.num_levels, cfg.enc_points);
        let query_proj = Linear::stacked(
            vb,
            &[
                ("sampling_offsets", m * s * p * 2),
                ("attention_weights", m * s * p),
            ],
            d,
        )?;
        Ok(Self {
            query_proj,
            value_proj: Linear::load(&vb.pp("value_proj"), d, d)?,
            output_proj: Linear::load(&vb.pp("output_proj"), d, d)?,
            heads: m,
        })
    }

    /// The query projection's share of the positions `pos` `[n, d]`, `[n, F]`: the query is
    /// `x + pos`, so its projection is `x W^T + b` plus this constant.
    fn project_positions(&self, pos: &[f32]) -> Result<Vec<f32>> {
        let buffers = &mut MapBuffers::default();
        self.query_proj
            .without_bias()
            .forward((pos, 1), None, false, buffers)
    }

    /// `x + attn(x + pos)` of one direction: the queries `x` `[batch, n, d]` (row-major), with
    /// their positions' projection ([`Self::project_positions`]) and reference points `[n, 2]`,
    /// sample `value` `[batch, n_v, d]` laid out as `view`. Every buffer comes from `buffers`
    /// and goes back to it but the result's.
    fn attend(
        &self,
        (x, batch): (&[f32], usize),
        value: &[f32],
        pos_projected: &[f32],
        reference: &[f32],
        view: &ValueView,
        buffers: &mut MapBuffers,
    ) -> Result<Vec<f32>> {
        let (d, m) = (self.value_proj.dims().0, self.heads);
        let tokens = x.len() / (batch * d).max(1);
        let value_tokens = value.len() / (batch * d).max(1);
        let value = self
            .value_proj
            .forward((value, batch), None, false, buffers)?;
        // Offsets and logits in one product; softmax and locations happen in the kernel.
        let projected =
            self.query_proj
                .forward((x, batch), Some((pos_projected, 1)), false, buffers)?;
        let mut sampled = buffers.take_floats(x.len());
        let features = projected.len() / (batch * tokens).max(1);
        view.sampler
            .projected_into(
                (&value, &[batch, value_tokens, m, d / m]),
                (&projected, &[batch, tokens, features]),
                (reference, &[1, tokens, 1, 2]),
                false,
                &mut sampled,
            )
            .map_err(|e| Error::Input(format!("encoder attention: {e}")))?;
        buffers.keep(value);
        buffers.keep(projected);
        let out = self
            .output_proj
            .forward((&sampled, batch), Some((x, batch)), false, buffers)?;
        buffers.keep(sampled);
        Ok(out)
    }
}

/// One encoder layer: both views attend to each other, then a residual LayerNorm and FFN.
#[derive(Clone, Debug)]
struct EncoderLayer {
    cross_attn: MsDeformAttn,
    /// [`MsDeformAttn::project_positions`] of each view.
    hor_pos: Vec<f32>,
    ver_pos: Vec<f32>,
    /// `norm1`, `linear1`, `linear2`, `norm2`.
    ffn: FeedForward,
}

impl EncoderLayer {
    fn load(vb: &Scope, cfg: &Config, hor: &ViewGeometry, ver: &ViewGeometry) -> Result<Self> {
        let cross_attn = MsDeformAttn::load(&vb.pp("cross_attn"), cfg)?;
        Ok(Self {
            hor_pos: cross_attn.project_positions(&hor.pos)?,
            ver_pos: cross_attn.project_positions(&ver.pos)?,
            cross_attn,
            ffn: FeedForward::load(vb, "norm1", "norm2", cfg.d_model, cfg.ffn_dim)?,
        })
    }
}

/// The stack of encoder layers with each view's geometry.
#[derive(Clone, Debug)]
pub(crate) struct Encoder {
    layers: Vec<EncoderLayer>,
    hor_values: ValueView,
    ver_values: ValueView,
    /// Token width.
    d: usize,
}

/// What sees each encoder layer's output: the layer's index and both views' tokens (row-major
/// `[B, n_v, d]`).
pub(crate) type LayerRecorder<'a> = &'a mut dyn FnMut(usize, &[f32], &[f32]);

impl Encoder {
    pub(crate) fn load(
        vb: &Scope,
        cfg: &Config,
        hor: &ViewGeometry,
        ver: &ViewGeometry,
    ) -> Result<Self> {
        let layers = (0..cfg.enc_layers)
            .map(|i| EncoderLayer::load(&vb.pp("layers").pp(i), cfg, hor, ver))
            .collect::<Result<_>>()?;
        Ok(Self {
            layers,
            hor_values: ValueView::new(&hor.levels, vb.kernels())?,
            ver_values: ValueView::new(&ver.levels, vb.kernels())?,
            d: cfg.d_model,
        })
    }

    /// Runs every layer on the tokens `[b, n_v, d]` (row-major) of both views; returns the
    /// memory `[b, n_hor + n_ver, d]` (each sample's horizontal tokens, then its vertical
    /// ones). `record`, when given, sees each layer's output. The layers run on buffers from
    /// `buffers` (the caller's, kept from one pass to the next: fresh memory each pass faulted
    /// about 2000 pages in). When both views have one geometry they run stacked along the
    /// batch (`[hor; ver]` attending to `[ver; hor]`), halving the number of operations;
    /// otherwise each direction runs alone, through the same attention.
    pub(crate) fn forward(
        &self,
        (x_hor, x_ver): (&[f32], &[f32]),
        b: usize,
        hor: &ViewGeometry,
        ver: &ViewGeometry,
        mut record: Option<LayerRecorder>,
        buffers: &mut MapBuffers,
    ) -> Result<Vec<f32>> {
        let d = self.d;
        let (n_hor, n_ver) = (hor.pos.len() / d, ver.pos.len() / d);
        for (view, x, n) in [("horizontal", x_hor, n_hor), ("vertical", x_ver, n_ver)] {
            if x.len() != b * n * d {
                return Err(Error::Input(format!(
                    "encoder: the {view} view's tokens ({} values) are not {b} samples of {n} \
                     tokens of {d}",
                    x.len()
                )));
            }
        }
        let stacked = hor.levels == ver.levels;
        let (hor_len, ver_len) = (x_hor.len(), x_ver.len());
        // Both views' tokens, one after the other: `[hor; ver]`.
        let mut x = buffers.take_floats(hor_len + ver_len);
        x[..hor_len].copy_from_slice(x_hor);
        x[hor_len..].copy_from_slice(x_ver);
        for (i, layer) in self.layers.iter().enumerate() {
            let attn = &layer.cross_attn;
            let (h, v) = x.split_at(hor_len);
            let mut y = if stacked {
                let mut swapped = buffers.take_floats(x.len());
                swapped[..ver_len].copy_from_slice(v);
                swapped[ver_len..].copy_from_slice(h);
                let y = attn.attend(
                    (&x, 2 * b),
                    &swapped,
                    &layer.hor_pos,
                    &hor.reference,
                    &self.hor_values,
                    buffers,
                )?;
                buffers.keep(swapped);
                y
            } else {
                let y_hor = attn.attend(
                    (h, b),
                    v,
                    &layer.hor_pos,
                    &hor.reference,
                    &self.ver_values,
                    buffers,
                )?;
                let y_ver = attn.attend(
                    (v, b),
                    h,
                    &layer.ver_pos,
                    &ver.reference,
                    &self.hor_values,
                    buffers,
                )?;
                let mut y = buffers.take_floats(x.len());
                y[..hor_len].copy_from_slice(&y_hor);
                y[hor_len..].copy_from_slice(&y_ver);
                buffers.keep(y_hor);
                buffers.keep(y_ver);
                y
            };
            layer.ffn.apply(&mut y)?;
            buffers.keep(std::mem::replace(&mut x, y));
            if let Some(record) = record.as_mut() {
                record(i, &x[..hor_len], &x[hor_len..]);
            }
        }
        // The memory: each sample's horizontal tokens, then its vertical ones.
        let (hor_rows, ver_rows) = x.split_at(hor_len);
        let mut memory = Vec::with_capacity(x.len());
        for (h, v) in hor_rows
            .chunks((n_hor * d).max(1))
            .zip(ver_rows.chunks((n_ver * d).max(1)))
        {
            memory.extend_from_slice(h);
            memory.extend_from_slice(v);
        }
        buffers.keep(x);
        Ok(memory)
    }
}
