//! The viewpoint network V (paper Sec. 3, supplementary Table 4, SPEC section 4).
//!
//! V is at once the viewpoint estimator and the discriminator of the synthesis network: a
//! shared convolutional backbone feeds a real/fake score, a style code, and per angle a
//! magnitude (`log cos^2, log sin^2`) and a sign-class head (SPEC section 2).
//!
//! ```text
//! 1x1 conv 3 -> stem
//! [conv3x3 -> IN -> LReLU -> conv3x3 -> IN -> LReLU -> x0.5] per block
//! at 4x4: + minibatch-stddev channel -> conv3x3 -> IN -> LReLU -> conv4x4 (valid) -> LReLU
//! heads: score (1), style (style_dim), per angle fc -> ReLU -> {log_ccss (2), sign (4)}
//! ```
//!
//! [`ViewpointNet::forward`] is the training graph (autograd, batch statistics in the stddev
//! channel). [`ViewpointNet::predict`] is the inference graph: no autograd, fused kernels on the
//! CPU, and the stddev channel computed as for a batch of one, so that an image's outputs do not
//! depend on its batch mates.

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::config::VConfig;
use crate::layers::{bilinear, leaky_relu, norm, EqualConv2d, EqualLinear};
use crate::viewpoint::{AngleHead, ViewpointHeads};

/// Everything V predicts for a batch.
#[derive(Debug, Clone)]
pub struct VOutput {
    /// (B,) real/fake score (WGAN critic value).
    pub score: Tensor,
    /// (B, style_dim) predicted style code.
    pub style: Tensor,
    pub heads: ViewpointHeads,
}

/// Whether a pass builds the training graph or the batch-invariant inference graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Train,
    Infer,
}

/// IN -> LReLU, the pair that follows every backbone conv but the last.
fn norm_act(xs: &Tensor, mode: Mode) -> Result<Tensor> {
    match mode {
        Mode::Train => leaky_relu(&norm::instance_norm(xs)?),
        Mode::Infer => crate::layers::fused::instance_norm_leaky_relu(xs),
    }
}

/// [conv3x3 -> IN -> LReLU] x 2 (the x0.5 downsample is applied by the caller).
#[derive(Debug, Clone)]
struct ConvBlock {
    conv1: EqualConv2d,
    conv2: EqualConv2d,
}

impl ConvBlock {
    fn new(in_c: usize, out_c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv1: EqualConv2d::new(in_c, out_c, 3, 1, vb.pp("conv1"))?,
            conv2: EqualConv2d::new(out_c, out_c, 3, 1, vb.pp("conv2"))?,
        })
    }

    fn forward(&self, xs: &Tensor, mode: Mode) -> Result<Tensor> {
        let xs = norm_act(&xs.apply(&self.conv1)?, mode)?;
        norm_act(&xs.apply(&self.conv2)?, mode)
    }
}

/// The 4x4 block: stddev channel, conv3x3 -> IN -> LReLU, conv4x4 (valid) -> LReLU.
#[derive(Debug, Clone)]
struct FinalBlock {
    conv1: EqualConv2d,
    conv2: EqualConv2d,
}

impl FinalBlock {
    fn new(in_c: usize, out_c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv1: EqualConv2d::new(in_c + 1, out_c, 3, 1, vb.pp("conv1"))?,
            conv2: EqualConv2d::new(out_c, out_c, 4, 0, vb.pp("conv2"))?,
        })
    }

    fn forward(&self, xs: &Tensor, mode: Mode) -> Result<Tensor> {
        let xs = norm::minibatch_stddev(xs, mode == Mode::Infer)?;
        let xs = norm_act(&xs.apply(&self.conv1)?, mode)?;
        leaky_relu(&xs.apply(&self.conv2)?)?.flatten_from(1)
    }
}

/// One angle's head: fc -> ReLU -> {magnitude logits -> log-softmax, sign logits}.
#[derive(Debug, Clone)]
struct AngleNet {
    fc: EqualLinear,
    log_ccss: EqualLinear,
    sign: EqualLinear,
}

impl AngleNet {
    fn new(in_dim: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc: EqualLinear::new(in_dim, hidden, vb.pp("fc"))?,
            log_ccss: EqualLinear::new(hidden, 2, vb.pp("log_ccss"))?,
            sign: EqualLinear::new(hidden, 4, vb.pp("sign"))?,
        })
    }

    fn forward(&self, features: &Tensor) -> Result<AngleHead> {
        let hidden = features.apply(&self.fc)?.relu()?;
        Ok(AngleHead {
            log_ccss: candle_nn::ops::log_softmax(&hidden.apply(&self.log_ccss)?, D::Minus1)?,
            sign_logits: hidden.apply(&self.sign)?,
        })
    }
}

/// The viewpoint network V.
#[derive(Debug, Clone)]
pub struct ViewpointNet {
    config: VConfig,
    stem: EqualConv2d,
    /// The released network's second stem; see [`VConfig::skip_first_block`].
    stem_skip: Option<EqualConv2d>,
    blocks: Vec<ConvBlock>,
    final_block: FinalBlock,
    score: EqualLinear,
    style: EqualLinear,
    azimuth: AngleNet,
    elevation: AngleNet,
    tilt: AngleNet,
}

impl ViewpointNet {
    /// Builds V; the `vb` paths are the checkpoint's tensor names (see `weights-format.md`).
    pub fn new(config: &VConfig, vb: VarBuilder) -> Result<Self> {
        let mut in_c = config.stem_channels;
        let mut blocks = Vec::with_capacity(config.block_channels.len());
        for (i, &out_c) in config.block_channels.iter().enumerate() {
            blocks.push(ConvBlock::new(in_c, out_c, vb.pp(format!("blocks.{i}")))?);
            in_c = out_c;
        }
        let stem_skip = match config.skip_first_block {
            true => Some(EqualConv2d::new(
                3,
                config.block_channels[0],
                1,
                0,
                vb.pp("stem_skip"),
            )?),
            false => None,
        };
        let f = config.final_channels;
        let heads = |name: &str| AngleNet::new(f, config.head_channels, vb.pp(name));
        Ok(Self {
            config: config.clone(),
            stem: EqualConv2d::new(3, config.stem_channels, 1, 0, vb.pp("stem"))?,
            stem_skip,
            blocks,
            final_block: FinalBlock::new(in_c, f, vb.pp("final"))?,
            score: EqualLinear::new(f, 1, vb.pp("score"))?,
            style: EqualLinear::new(f, config.style_dim, vb.pp("style"))?,
            azimuth: heads("azimuth")?,
            elevation: heads("elevation")?,
            tilt: heads("tilt")?,
        })
    }

    pub fn config(&self) -> &VConfig {
        &self.config
    }

    /// The training graph: images (B, 3, R, R) in [-1, 1].
    pub fn forward(&self, images: &Tensor) -> Result<VOutput> {
        self.run(images, Mode::Train)
    }

    /// The inference graph: batch-invariant and without autograd (inputs must not need
    /// gradients). Same outputs as [`Self::forward`] on a batch of one.
    pub fn predict(&self, images: &Tensor) -> Result<VOutput> {
        self.run(&images.detach(), Mode::Infer)
    }

    /// The backbone's feature vector (B, final_channels), e.g. for a frozen-feature baseline.
    pub fn features(&self, images: &Tensor) -> Result<Tensor> {
        self.backbone(&images.detach(), Mode::Infer)
    }

    fn backbone(&self, images: &Tensor, mode: Mode) -> Result<Tensor> {
        let r = self.config.resolution;
        let (_, c, h, w) = images.dims4()?;
        if (c, h, w) != (3, r, r) {
            candle_core::bail!(
                "V expects images of shape (B, 3, {r}, {r}), got {:?}",
                images.dims()
            );
        }
        let mut xs = match &self.stem_skip {
            // Both the 1x1 stem and the x0.5 downsample are linear and the stem has no
            // activation, so pooling first gives the same result at a quarter of the cost.
            Some(stem) => bilinear::downsample2x(images)?.apply(stem)?,
            None => images.apply(&self.stem)?,
        };
        let skip = usize::from(self.stem_skip.is_some());
        for block in self.blocks.iter().skip(skip) {
            xs = bilinear::downsample2x(&block.forward(&xs, mode)?)?;
        }
        self.final_block.forward(&xs, mode)
    }

    fn run(&self, images: &Tensor, mode: Mode) -> Result<VOutput> {
        let features = self.backbone(images, mode)?;
        Ok(VOutput {
            score: features.apply(&self.score)?.squeeze(1)?,
            style: features.apply(&self.style)?,
            heads: ViewpointHeads {
                azimuth: self.azimuth.forward(&features)?,
                elevation: self.elevation.forward(&features)?,
                tilt: self.tilt.forward(&features)?,
            },
        })
    }
}
