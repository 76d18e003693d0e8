//! The shared ResNet-18 backbone: heatmaps `[B, T, D, L]` -> the `layer2`, `layer3`, `layer4`
//! levels channels last, `[B, D_s, L_s, C_s]` with C_s = 2w, 4w, 8w at strides 8, 16, 32; both
//! views go through the one set of weights, BatchNorm (eval) folded into each convolution.
//! Implements weights/CONTRACT.md, section 3 ("Backbone and input projection"): the backbone.
//! Kernels: `raptr_kernels::conv::PackedConv` (direct or Winograd convolution, bias, residual
//! and ReLU fused; folded by `nn::load_conv_bn`), `raptr_kernels::conv::max_pool_3x3_s2`, and
//! the NHWC maps and buffers `raptr_kernels::conv::{FeatureMap, MapBuffers}` (the buffers are
//! the caller's `Workspace`).

use candle_core::Tensor;
use raptr_kernels::conv::{max_pool_3x3_s2, ConvGeometry, FeatureMap, MapBuffers, PackedConv};
use raptr_kernels::KernelPath;

use super::nn::load_conv_bn;
use crate::config::Config;
use crate::error::{at_run, Result};
use crate::weights::with_host_f32;
use crate::weights::Scope;

/// A torchvision `BasicBlock`: two 3x3 convolutions and a residual, optionally downsampled.
#[derive(Clone, Debug)]
struct BasicBlock {
    conv1: PackedConv,
    conv2: PackedConv,
    downsample: Option<PackedConv>,
}

/// Every map between the backbone's convolutions carries this zero border: the padding of the
/// 3x3 convolutions that read it (the 1x1 downsampling reads inside it).
const BORDER: usize = 1;

/// `conv` on `x` with the output border `out_pad`, in memory from `buffers` where it can, or
/// an error naming the map and the convolution that do not fit.
fn run(
    conv: &PackedConv,
    x: &FeatureMap,
    residual: Option<&FeatureMap>,
    relu: bool,
    out_pad: usize,
    buffers: &mut MapBuffers,
) -> Result<FeatureMap> {
    conv.forward_with(x, residual.map(FeatureMap::view), relu, out_pad, buffers)
        .map_err(at_run("backbone"))
}

impl BasicBlock {
    fn load(vb: &Scope, cin: usize, cout: usize, stride: usize) -> Result<Self> {
        let conv = |cin, kernel, stride, padding| ConvGeometry {
            cin,
            cout,
            kernel,
            stride,
            padding,
        };
        let conv1 = load_conv_bn(&vb.pp("conv1"), &vb.pp("bn1"), conv(cin, 3, stride, 1))?;
        let conv2 = load_conv_bn(&vb.pp("conv2"), &vb.pp("bn2"), conv(cout, 3, 1, 1))?;
        let downsample = if stride != 1 || cin != cout {
            let ds = vb.pp("downsample");
            Some(load_conv_bn(&ds.pp(0), &ds.pp(1), conv(cin, 1, stride, 0))?)
        } else {
            None
        };
        Ok(Self {
            conv1,
            conv2,
            downsample,
        })
    }

    /// `relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x))`, the residual and ReLU fused;
    /// `x` and the block's intermediate maps go to `buffers` after.
    fn forward(&self, x: FeatureMap, buffers: &mut MapBuffers) -> Result<FeatureMap> {
        let y = run(&self.conv1, &x, None, true, BORDER, buffers)?;
        let out = match &self.downsample {
            Some(ds) => {
                let shortcut = run(ds, &x, None, false, BORDER, buffers)?;
                let out = run(&self.conv2, &y, Some(&shortcut), true, BORDER, buffers)?;
                buffers.recycle(shortcut);
                out
            }
            None => run(&self.conv2, &y, Some(&x), true, BORDER, buffers)?,
        };
        buffers.recycle(y);
        buffers.recycle(x);
        Ok(out)
    }
}

/// One level of the backbone's output, channels last: `[B, D_s, L_s, C_s]` row-major.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Level {
    /// The values.
    pub data: Vec<f32>,
    /// `[B, D_s, L_s, C_s]`.
    pub dims: [usize; 4],
}

impl Level {
    /// Samples `start..start + count` of the level.
    pub(crate) fn samples(&self, start: usize, count: usize) -> Self {
        let [b, rows, cols, c] = self.dims;
        let per = rows * cols * c;
        debug_assert!(start + count <= b);
        Self {
            data: self.data[start * per..(start + count) * per].to_vec(),
            dims: [count, rows, cols, c],
        }
    }
}

/// ResNet-18 with a T-channel stem; returns the `layer2`, `layer3`, `layer4` features.
#[derive(Clone, Debug)]
pub(crate) struct Backbone {
    stem: PackedConv,
    layers: Vec<Vec<BasicBlock>>,
    /// The kernel path of the max-pool (the convolutions carry their own).
    kernels: KernelPath,
}

impl Backbone {
    pub(crate) fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let w = cfg.backbone_width;
        let stem_shape = ConvGeometry {
            cin: cfg.num_frames,
            cout: w,
            kernel: 7,
            stride: 2,
            padding: 3,
        };
        let stem = load_conv_bn(&vb.pp("conv1"), &vb.pp("bn1"), stem_shape)?;
        let mut layers = Vec::new();
        let mut cin = w;
        for (i, cout) in [w, 2 * w, 4 * w, 8 * w].into_iter().enumerate() {
            let layer = vb.pp(format!("layer{}", i + 1));
            let stride = if i == 0 { 1 } else { 2 };
            let first = BasicBlock::load(&layer.pp(0), cin, cout, stride)?;
            let second = BasicBlock::load(&layer.pp(1), cout, cout, 1)?;
            layers.push(vec![first, second]);
            cin = cout;
        }
        Ok(Self {
            stem,
            layers,
            kernels: vb.kernels(),
        })
    }

    /// `x` `[B, T, D, L]` -> the three levels, channels last: `[B, D_s, L_s, C_s]`. Each map's
    /// memory comes from `buffers` and goes back to it, for a later map of this pass and the
    /// caller's next pass.
    pub(crate) fn forward(&self, x: &Tensor, buffers: &mut MapBuffers) -> Result<Vec<Level>> {
        let (b, t, rows, cols) = x.dims4()?;
        let stem_pad = self.stem.geometry().padding;
        let input = with_host_f32(x, |data| {
            FeatureMap::from_nchw_with(data, [b, t, rows, cols], stem_pad, buffers)
                .map_err(at_run("backbone"))
        })??;
        // The max-pool clips its windows itself, so the stem's output needs no border.
        let stem = run(&self.stem, &input, None, true, 0, buffers)?;
        let mut x = max_pool_3x3_s2(&stem, BORDER, self.kernels, buffers);
        buffers.recycle(stem);
        buffers.recycle(input);
        let mut levels = Vec::with_capacity(3);
        for (i, layer) in self.layers.iter().enumerate() {
            for block in layer {
                x = block.forward(x, buffers)?;
            }
            if i >= 1 {
                levels.push(Level {
                    data: x.to_nhwc(),
                    dims: [x.batch(), x.rows(), x.cols(), x.channels()],
                });
            }
        }
        buffers.recycle(x);
        Ok(levels)
    }
}
