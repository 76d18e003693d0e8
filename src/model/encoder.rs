//! The cross-view deformable encoder: every layer updates both views' tokens `[B, n_v, d]`, each
//! attending to the other's (one shared MSDeformAttn), then LN, FFN, LN; returns the memory
//! `[B, n_hor + n_ver, d]`. When both views have one shape the two directions run stacked; one
//! attention serves both cases.
//! Implements weights/CONTRACT.md, section 4 ("Cross-view encoder (enc_layers layers)").
//! Kernels: `raptr_kernels::DeformSampling` (one view, 2D locations: `forward_projected`,
//! `projected_into`) over a `raptr_kernels::ViewLayout`; `raptr_kernels::FeedForward` (through
//! `nn::FeedForward`); `raptr_kernels::conv::PackedConv` (through `nn::Linear`) for the
//! projections; `raptr_kernels::conv::MapBuffers` for the caller's buffers (`Workspace`).

use candle_core::Tensor;
use raptr_kernels::conv::MapBuffers;
use raptr_kernels::{DeformSampling, KernelPath, ViewLayout};

use super::nn::{FeedForward, Linear};
use super::position::ViewGeometry;
use crate::config::Config;
use crate::error::{Error, Result};
use crate::weights::{with_host_f32, Scope};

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

    /// The query projection's share of the positions `pos` `[n, d]`, `[1, n, F]`: the query
    /// is `x + pos`, so its projection is `x W^T + b` plus this constant.
    fn project_positions(&self, pos: &Tensor) -> Result<Tensor> {
        let projected = self.query_proj.without_bias().forward(pos)?;
        Ok(projected.unsqueeze(0)?)
    }

    /// `x + attn(x + pos)` of one direction: the queries `x` `[batch, n, d]` (row-major), with
    /// their positions' projection ([`Self::project_positions`]) and reference points `[n, 2]`,
    /// sample `value` `[batch, n_v, d]` laid out as `view`. Every buffer comes from `buffers`
    /// and goes back to it but the result's.
    fn attend(
        &self,
        (x, batch): (&[f32], usize),
        value: &[f32],
        pos_projected: &Tensor,
        reference: &Tensor,
        view: &ValueView,
        buffers: &mut MapBuffers,
    ) -> Result<Vec<f32>> {
        let (d, m) = (self.value_proj.dims().0, self.heads);
        let tokens = x.len() / (batch * d).max(1);
        let value_tokens = value.len() / (batch * d).max(1);
        let value = self
            .value_proj
            .forward_rows((value, batch), None, false, buffers)?;
        // Offsets and logits in one product; softmax and locations happen in the kernel.
        let projected = with_host_f32(pos_projected, |pos| {
            self.query_proj
                .forward_rows((x, batch), Some((pos, 1)), false, buffers)
        })??;
        let mut sampled = buffers.take_floats(x.len());
        let features = projected.len() / (batch * tokens).max(1);
        with_host_f32(reference, |r| {
            view.sampler.projected_into(
                (&value, &[batch, value_tokens, m, d / m]),
                (&projected, &[batch, tokens, features]),
                (r, &[1, tokens, 1, 2]),
                false,
                &mut sampled,
            )
        })??;
        buffers.keep(value);
        buffers.keep(projected);
        let out =
            self.output_proj
                .forward_rows((&sampled, batch), Some((x, batch)), false, buffers)?;
        buffers.keep(sampled);
        Ok(out)
    }
}

/// One encoder layer: both views attend to each other, then a residual LayerNorm and FFN.
#[derive(Clone, Debug)]
struct EncoderLayer {
    cross_attn: MsDeformAttn,
    /// [`MsDeformAttn::project_positions`] of each view.
    hor_pos: Tensor,
    ver_pos: Tensor,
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
}

/// What sees each encoder layer's output: the layer's index and both views' tokens.
pub(crate) type LayerRecorder<'a> = &'a mut dyn FnMut(usize, &Tensor, &Tensor);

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
        })
    }

    /// Runs every layer on the tokens `[B, n_v, d]` of both views; returns the memory
    /// `[B, n_hor + n_ver, d]` (each sample's horizontal tokens, then its vertical ones).
    /// `record`, when given, sees each layer's output. The layers run on host buffers from
    /// `buffers` (the caller's, kept from one pass to the next: fresh memory each pass faulted
    /// about 2000 pages in); only the result, and each layer's output when recorded, become
    /// tensors. When both views have one geometry they run stacked along the batch (`[hor;
    /// ver]` attending to `[ver; hor]`), halving the number of operations; otherwise each
    /// direction runs alone, through the same attention.
    pub(crate) fn forward(
        &self,
        x_hor: &Tensor,
        x_ver: &Tensor,
        hor: &ViewGeometry,
        ver: &ViewGeometry,
        mut record: Option<LayerRecorder>,
        buffers: &mut MapBuffers,
    ) -> Result<Tensor> {
        let (b, n_hor, d) = x_hor.dims3()?;
        let (b_ver, n_ver, d_ver) = x_ver.dims3()?;
        if (b_ver, d_ver) != (b, d) {
            return Err(Error::Input(format!(
                "encoder: the vertical view's tokens {:?} do not match the horizontal's {:?}",
                x_ver.dims(),
                x_hor.dims()
            )));
        }
        let stacked = hor.levels == ver.levels;
        let (hor_len, ver_len) = (x_hor.elem_count(), x_ver.elem_count());
        // Both views' tokens, one after the other: `[hor; ver]`.
        let mut x = buffers.take_floats(hor_len + ver_len);
        with_host_f32(x_hor, |h| x[..hor_len].copy_from_slice(h))?;
        with_host_f32(x_ver, |v| x[hor_len..].copy_from_slice(v))?;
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
                let device = x_hor.device();
                let h = Tensor::from_slice(&x[..hor_len], (b, n_hor, d), device)?;
                let v = Tensor::from_slice(&x[hor_len..], (b, n_ver, d), device)?;
                record(i, &h, &v);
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
        Ok(Tensor::from_vec(
            memory,
            (b, n_hor + n_ver, d),
            x_hor.device(),
        )?)
    }
}
