//! ResNet-18 backbone (contract section 3) with BatchNorm folded into the convolutions.

use candle_core::Tensor;

use crate::config::Config;
use crate::error::Result;
use crate::nn::{ConvBn, ConvShape};
use crate::weights::Scope;

/// A torchvision `BasicBlock`: two 3x3 convolutions and a residual, optionally downsampled.
#[derive(Clone, Debug)]
struct BasicBlock {
    conv1: ConvBn,
    conv2: ConvBn,
    downsample: Option<ConvBn>,
}

impl BasicBlock {
    fn load(vb: &Scope, cin: usize, cout: usize, stride: usize) -> Result<Self> {
        let conv = |cin, kernel, stride, padding| ConvShape {
            cin,
            cout,
            kernel,
            stride,
            padding,
        };
        let conv1 = ConvBn::load(&vb.pp("conv1"), &vb.pp("bn1"), conv(cin, 3, stride, 1))?;
        let conv2 = ConvBn::load(&vb.pp("conv2"), &vb.pp("bn2"), conv(cout, 3, 1, 1))?;
        let downsample = if stride != 1 || cin != cout {
            let ds = vb.pp("downsample");
            Some(ConvBn::load(&ds.pp(0), &ds.pp(1), conv(cin, 1, stride, 0))?)
        } else {
            None
        };
        Ok(Self {
            conv1,
            conv2,
            downsample,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv2.forward(&self.conv1.forward(x)?.relu()?)?;
        let shortcut = match &self.downsample {
            Some(ds) => ds.forward(x)?,
            None => x.clone(),
        };
        Ok((y + shortcut)?.relu()?)
    }
}

/// ResNet-18 with a T-channel stem; returns the `layer2`, `layer3`, `layer4` features.
#[derive(Clone, Debug)]
pub(crate) struct Backbone {
    stem: ConvBn,
    layers: Vec<Vec<BasicBlock>>,
}

impl Backbone {
    pub(crate) fn load(vb: &Scope, cfg: &Config) -> Result<Self> {
        let w = cfg.backbone_width;
        let stem_shape = ConvShape {
            cin: cfg.num_frames,
            cout: w,
            kernel: 7,
            stride: 2,
            padding: 3,
        };
        let stem = ConvBn::load(&vb.pp("conv1"), &vb.pp("bn1"), stem_shape)?;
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
        Ok(Self { stem, layers })
    }

    /// `x` `[B, T, D, L]` -> the three levels `[B, C_s, D_s, L_s]`.
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let x = self.stem.forward(x)?.relu()?;
        // MaxPool2d(3, 2, padding 1): after the ReLU every value is >= 0, so zero padding
        // gives the same maxima as PyTorch's -inf padding.
        let mut x = x
            .pad_with_zeros(2, 1, 1)?
            .pad_with_zeros(3, 1, 1)?
            .max_pool2d_with_stride(3, 2)?;
        let mut levels = Vec::with_capacity(3);
        for (i, layer) in self.layers.iter().enumerate() {
            for block in layer {
                x = block.forward(&x)?;
            }
            if i >= 1 {
                levels.push(x.clone());
            }
        }
        Ok(levels)
    }
}
