//! The cross-view deformable encoder: every layer updates both views' tokens `[B, n_v, d]`, each
//! attending to the other's (one shared MSDeformAttn), then LN, FFN, LN; returns the memory
//! `[B, n_hor + n_ver, d]`. When both views have one shape the two directions run stacked.
//! Implements weights/CONTRACT.md, section 4 ("Cross-view encoder (enc_layers layers)").
//! Kernels: `raptr_kernels::DeformSampling` (one view, 2D locations: `forward_projected`,
//! `projected_into`) over a `raptr_kernels::ViewLayout`; `raptr_kernels::FeedForward` (through
//! `nn::FeedForward`); `raptr_kernels::conv::PackedConv` (through `nn::Linear`) for the
//! projections; `raptr_kernels::conv::{MapBuffers, SparedBuffers}` for the reused buffers.

use candle_core::Tensor;
use raptr_kernels::conv::{MapBuffers, SparedBuffers};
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

    /// `x + attn(x + pos)`: `x` `[B, n, d]` with reference points `[n, 2]` and its positions'
    /// projection ([`Self::project_positions`]), sampling `value` `[B, n_v, d]` laid out as
    /// `view`.
    fn forward(
        &self,
        x: &Tensor,
        pos_projected: &Tensor,
        reference: &Tensor,
        value: &Tensor,
        view: &ValueView,
    ) -> Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let m = self.heads;
        let v = self
            .value_proj
            .forward(value)?
            .reshape((b, value.dim(1)?, m, d / m))?;
        // Offsets and logits in one product; softmax and locations happen in the kernel.
        let projected = self
            .query_proj
            .forward_fused(x, Some(pos_projected), false)?;
        let reference = reference.reshape((1, n, 1, 2))?;
        let out = view.sampler.forward_projected(&v, &projected, &reference)?;
        self.output_proj.forward_fused(&out, Some(x), false)
    }

    /// [`Self::forward`] of both views stacked (`x` `[2B, n, d]` as `[hor; ver]`, row-major),
    /// each sampling the other (`value` `[ver; hor]`) laid out as `view`, with every buffer
    /// from `buffers` and given back to it but the result's.
    fn forward_stacked(
        &self,
        (x, batch): (&[f32], usize),
        pos_projected: &Tensor,
        reference: &Tensor,
        view: &ValueView,
        buffers: &mut MapBuffers,
    ) -> Result<Vec<f32>> {
        let (d, m) = (self.value_proj.dims().0, self.heads);
        let (tokens, half) = (x.len() / (batch * d).max(1), x.len() / 2);
        let mut swapped = buffers.take_floats(x.len());
        swapped[..half].copy_from_slice(&x[half..]);
        swapped[half..].copy_from_slice(&x[..half]);
        let value = self
            .value_proj
            .forward_rows((&swapped, batch), None, false, buffers)?;
        buffers.keep(swapped);
        // Offsets and logits in one product; softmax and locations happen in the kernel.
        let projected = with_host_f32(pos_projected, |pos| {
            self.query_proj
                .forward_rows((x, batch), Some((pos, 1)), false, buffers)
        })??;
        let mut sampled = buffers.take_floats(x.len());
        let features = projected.len() / (batch * tokens).max(1);
        with_host_f32(reference, |r| {
            view.sampler.projected_into(
                (&value, &[batch, tokens, m, d / m]),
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

    /// The norms and FFN after the attention; `attended` is `x + attn(x + pos)`.
    fn residual(&self, attended: &Tensor) -> Result<Tensor> {
        self.ffn.forward(attended)
    }
}

/// The stack of encoder layers with each view's geometry.
#[derive(Clone, Debug)]
pub(crate) struct Encoder {
    layers: Vec<EncoderLayer>,
    hor_values: ValueView,
    ver_values: ValueView,
    /// The stacked layers' buffers between passes.
    spare: SparedBuffers,
}

/// What sees each encoder layer's output: the layer's index and both views' tokens.
pub(crate) type LayerRecorder<'a> = &'a mut dyn FnMut(usize, &Tensor, &Tensor);

/// Bytes of buffers the stacked encoder keeps between passes: all of a batch-1 pass at hiber's
/// size (about 5 MiB), the smaller ones of a larger batch.
const SPARE_BYTES: usize = 8 << 20;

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
            spare: SparedBuffers::new(SPARE_BYTES),
        })
    }

    /// Runs every layer on the tokens `[B, n_v, d]` of both views; returns the memory
    /// `[B, n_hor + n_ver, d]` (each sample's horizontal tokens, then its vertical ones).
    /// `record`, when given, sees each layer's output.
    pub(crate) fn forward(
        &self,
        mut x_hor: Tensor,
        mut x_ver: Tensor,
        hor: &ViewGeometry,
        ver: &ViewGeometry,
        mut record: Option<LayerRecorder>,
    ) -> Result<Tensor> {
        if hor.levels == ver.levels {
            return self.forward_stacked(x_hor, x_ver, hor, record);
        }
        for (i, layer) in self.layers.iter().enumerate() {
            let attn = &layer.cross_attn;
            let a_hor = attn.forward(
                &x_hor,
                &layer.hor_pos,
                &hor.reference,
                &x_ver,
                &self.ver_values,
            )?;
            let a_ver = attn.forward(
                &x_ver,
                &layer.ver_pos,
                &ver.reference,
                &x_hor,
                &self.hor_values,
            )?;
            x_hor = layer.residual(&a_hor)?;
            x_ver = layer.residual(&a_ver)?;
            if let Some(record) = record.as_mut() {
                record(i, &x_hor, &x_ver);
            }
        }
        Ok(Tensor::cat(&[&x_hor, &x_ver], 1)?)
    }

    /// The same layers when both views have one geometry: the views are stacked along the batch
    /// (`[hor; ver]` attending to `[ver; hor]`), halving the number of operations. The
    /// layers run on buffers kept from one pass to the next (fresh memory each pass faulted
    /// about 2000 pages in: a layer's 5 MiB of intermediates, freed and trimmed by the
    /// allocator at its end); only the result, and each layer's output when recorded, become
    /// tensors.
    fn forward_stacked(
        &self,
        x_hor: Tensor,
        x_ver: Tensor,
        geom: &ViewGeometry,
        mut record: Option<LayerRecorder>,
    ) -> Result<Tensor> {
        let dims = x_hor.dims3()?;
        if x_ver.dims3()? != dims {
            return Err(Error::Input(format!(
                "encoder: the vertical view's tokens {:?} differ from the horizontal's {:?}",
                x_ver.dims(),
                x_hor.dims()
            )));
        }
        let (b, half) = (dims.0, x_hor.elem_count());
        let mut buffers = self.spare.take();
        let mut x = buffers.take_floats(2 * half);
        with_host_f32(&x_hor, |h| x[..half].copy_from_slice(h))?;
        with_host_f32(&x_ver, |v| x[half..].copy_from_slice(v))?;
        let halves = |x: &[f32]| -> Result<(Tensor, Tensor)> {
            let device = x_hor.device();
            Ok((
                Tensor::from_slice(&x[..half], dims, device)?,
                Tensor::from_slice(&x[half..], dims, device)?,
            ))
        };
        for (i, layer) in self.layers.iter().enumerate() {
            let mut y = layer.cross_attn.forward_stacked(
                (&x, 2 * b),
                &layer.hor_pos,
                &geom.reference,
                &self.hor_values,
                &mut buffers,
            )?;
            layer.ffn.apply(&mut y)?;
            buffers.keep(std::mem::replace(&mut x, y));
            if let Some(record) = record.as_mut() {
                let (h, v) = halves(&x)?;
                record(i, &h, &v);
            }
        }
        // The memory: each sample's horizontal tokens, then its vertical ones.
        let per_sample = (half / b.max(1)).max(1);
        let (hor_rows, ver_rows) = x.split_at(half);
        let mut memory = Vec::with_capacity(x.len());
        for (h, v) in hor_rows.chunks(per_sample).zip(ver_rows.chunks(per_sample)) {
            memory.extend_from_slice(h);
            memory.extend_from_slice(v);
        }
        buffers.keep(x);
        self.spare.give_back(buffers);
        Ok(Tensor::from_vec(
            memory,
            (b, 2 * dims.1, dims.2),
            x_hor.device(),
        )?)
    }
}
