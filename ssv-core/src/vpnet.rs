//! The viewpoint network V (paper Sec. 3, supplementary Table 4; docs/method.md, "Networks").
//!
//! V is at once the viewpoint estimator and the discriminator of the synthesis network: a
//! shared convolutional backbone feeds a real/fake score, a style code, and per angle a
//! magnitude (`log cos^2, log sin^2`) and a sign-class head (docs/method.md,
//! "Viewpoint representation and loss").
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

use std::sync::Arc;

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::config::VConfig;
use crate::kernels::fused;
use crate::layers::conv2d::FoldedConv2d;
use crate::layers::linear::FoldedLinear;
use crate::layers::{bilinear, leaky_relu, norm, ConvBeforeNorm, EqualConv2d, EqualLinear};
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

/// IN -> LReLU, the pair that follows every backbone conv but the last: one fused op with a
/// fused backward on the CPU (see `kernels::fused`).
fn norm_act(xs: &Tensor) -> Result<Tensor> {
    fused::instance_norm_leaky_relu(xs)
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

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let xs = norm_act(&self.conv1.forward_before_norm(xs)?)?;
        norm_act(&self.conv2.forward_before_norm(&xs)?)
    }

    fn folded(&self) -> Result<[FoldedConv2d; 2]> {
        Ok([self.conv1.folded()?, self.conv2.folded()?])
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

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let xs = norm::minibatch_stddev(xs, false)?;
        leaky_relu(&norm_act(&self.conv1.forward_before_norm(&xs)?)?.apply(&self.conv2)?)?
            .flatten_from(1)
    }
}

/// The backbone's convolutions with the equalized-lr scale folded into detached weights: the
/// inference graph, where each conv -> IN -> LReLU runs as one fused kernel (and, once frozen,
/// the 3x3 convs by Winograd F(2x2, 3x3)).
#[derive(Debug, Clone)]
struct FoldedBackbone {
    /// The stem actually computed (the second stem when the first block is skipped).
    stem: FoldedConv2d,
    pool_before_stem: bool,
    blocks: Vec<[FoldedConv2d; 2]>,
    final_conv1: FoldedConv2d,
    final_conv2: FoldedConv2d,
}

impl FoldedBackbone {
    /// Precomputes Winograd weights for every 3x3 conv (see `kernels::winograd`): once per
    /// frozen net, as the transform costs a pass over the weights.
    fn with_winograd(self) -> Result<Self> {
        Ok(Self {
            blocks: self
                .blocks
                .into_iter()
                .map(|[c1, c2]| Ok([c1.with_winograd()?, c2.with_winograd()?]))
                .collect::<Result<_>>()?,
            final_conv1: self.final_conv1.with_winograd()?,
            ..self
        })
    }

    fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let mut xs = match self.pool_before_stem {
            true => bilinear::downsample2x(images)?.apply(&self.stem)?,
            false => images.apply(&self.stem)?,
        };
        for [conv1, conv2] in &self.blocks {
            let ys = conv1.forward_instance_norm_leaky_relu(&xs)?;
            xs = bilinear::downsample2x(&conv2.forward_instance_norm_leaky_relu(&ys)?)?;
        }
        // As for a batch of one: an image's outputs must not depend on its batch mates.
        let xs = norm::minibatch_stddev(&xs, true)?;
        let xs = self.final_conv1.forward_instance_norm_leaky_relu(&xs)?;
        leaky_relu(&xs.apply(&self.final_conv2)?)?.flatten_from(1)
    }
}

/// V's inference graph layer by layer, every equalized-lr scale folded into its weights: what
/// [`ViewpointNet::predict`] computes, for runtimes other than this crate (an ONNX export).
///
/// In order, on images (B, 3, R, R) in [-1, 1]:
/// 1. with `pool_before_stem`, a x0.5 bilinear downsample (2x2 average pooling);
/// 2. `stem`, a 1x1 conv with bias and no activation;
/// 3. per block: `conv1` -> instance norm -> leaky ReLU, `conv2` -> instance norm -> leaky
///    ReLU, then a x0.5 downsample (the convs' biases cancel in the norms, so they are left out);
/// 4. a constant channel `sqrt(STDDEV_EPS)` appended (the minibatch stddev of a batch of one,
///    [`crate::layers::norm::STDDEV_EPS`]), `final_conv1` (3x3) -> instance norm -> leaky ReLU,
///    `final_conv2` (4x4, valid, with bias) -> leaky ReLU, flattened to the features;
/// 5. on the features: `score`, `style`, and per angle `fc` -> ReLU -> `log_ccss` ->
///    log-softmax, and `sign` (the sign-class logits) from the same hidden layer.
///
/// Instance norms have no affine and eps [`crate::layers::norm::EPS`]; leaky ReLUs have slope
/// [`crate::kernels::composed::LEAKY_SLOPE`].
#[derive(Debug, Clone)]
pub struct InferenceLayers {
    pub pool_before_stem: bool,
    pub stem: FoldedConv2d,
    pub blocks: Vec<[FoldedConv2d; 2]>,
    pub final_conv1: FoldedConv2d,
    pub final_conv2: FoldedConv2d,
    pub score: FoldedLinear,
    pub style: FoldedLinear,
    /// Azimuth, elevation, tilt.
    pub angles: [FoldedAngleHead; 3],
}

/// One angle's head of [`InferenceLayers`].
#[derive(Debug, Clone)]
pub struct FoldedAngleHead {
    pub fc: FoldedLinear,
    pub log_ccss: FoldedLinear,
    pub sign: FoldedLinear,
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
    /// Set by [`ViewpointNet::freeze`]; otherwise the inference graph folds on every call.
    frozen: Option<Arc<FoldedBackbone>>,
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
            frozen: None,
        })
    }

    /// Fixes the weights for inference: the folded convolutions of [`Self::predict`] are
    /// computed once here instead of on every call. Later changes to the variables the net was
    /// built from are not seen by `predict` (training uses [`Self::forward`], which always
    /// reads them).
    pub fn freeze(mut self) -> Result<Self> {
        self.frozen = Some(Arc::new(self.folded_backbone()?.with_winograd()?));
        Ok(self)
    }

    fn folded_backbone(&self) -> Result<FoldedBackbone> {
        let skip = usize::from(self.stem_skip.is_some());
        Ok(FoldedBackbone {
            stem: self.stem_skip.as_ref().unwrap_or(&self.stem).folded()?,
            pool_before_stem: self.stem_skip.is_some(),
            blocks: self
                .blocks
                .iter()
                .skip(skip)
                .map(ConvBlock::folded)
                .collect::<Result<_>>()?,
            final_conv1: self.final_block.conv1.folded()?,
            final_conv2: self.final_block.conv2.folded()?,
        })
    }

    pub fn config(&self) -> &VConfig {
        &self.config
    }

    /// The inference graph's layers with their folded weights (see [`InferenceLayers`]).
    pub fn inference_layers(&self) -> Result<InferenceLayers> {
        let backbone = self.folded_backbone()?;
        let head = |h: &AngleNet| -> Result<FoldedAngleHead> {
            Ok(FoldedAngleHead {
                fc: h.fc.folded()?,
                log_ccss: h.log_ccss.folded()?,
                sign: h.sign.folded()?,
            })
        };
        Ok(InferenceLayers {
            pool_before_stem: backbone.pool_before_stem,
            stem: backbone.stem,
            blocks: backbone.blocks,
            final_conv1: backbone.final_conv1,
            final_conv2: backbone.final_conv2,
            score: self.score.folded()?,
            style: self.style.folded()?,
            angles: [
                head(&self.azimuth)?,
                head(&self.elevation)?,
                head(&self.tilt)?,
            ],
        })
    }

    /// The training graph: images (B, 3, R, R) in [-1, 1].
    pub fn forward(&self, images: &Tensor) -> Result<VOutput> {
        self.check_input(images)?;
        let mut xs = match &self.stem_skip {
            // Both the 1x1 stem and the x0.5 downsample are linear and the stem has no
            // activation, so pooling first gives the same result at a quarter of the cost.
            Some(stem) => bilinear::downsample2x(images)?.apply(stem)?,
            None => images.apply(&self.stem)?,
        };
        let skip = usize::from(self.stem_skip.is_some());
        for block in self.blocks.iter().skip(skip) {
            xs = bilinear::downsample2x(&block.forward(&xs)?)?;
        }
        self.heads(&self.final_block.forward(&xs)?)
    }

    /// The inference graph: batch-invariant and without autograd (inputs must not need
    /// gradients). Same outputs as [`Self::forward`] on a batch of one.
    pub fn predict(&self, images: &Tensor) -> Result<VOutput> {
        // Called from outside the thread pool, each parallel op would hand its work to the
        // pool and wait, two context switches per op, which at batch 1 cost a fifth of the
        // pass (docs/performance.md); one hand-over for the whole pass instead. Inside a pool
        // (`pool.install`) this runs in place. The pool's other threads stay awake for the
        // pass: between ops they would fall asleep and be woken a dozen times per image.
        rayon::scope(|scope| {
            let _awake = crate::kernels::awake::keep_pool_awake(scope);
            self.heads(&self.features(images)?)
        })
    }

    /// The backbone's feature vector (B, final_channels) of the inference graph, e.g. for a
    /// frozen-feature baseline.
    pub fn features(&self, images: &Tensor) -> Result<Tensor> {
        self.check_input(images)?;
        let images = images.detach();
        match &self.frozen {
            Some(frozen) => frozen.forward(&images),
            None => self.folded_backbone()?.forward(&images),
        }
    }

    fn check_input(&self, images: &Tensor) -> Result<()> {
        let r = self.config.resolution;
        match images.dims() {
            [_, 3, h, w] if (*h, *w) == (r, r) => Ok(()),
            dims => candle_core::bail!("V expects images of shape (B, 3, {r}, {r}), got {dims:?}"),
        }
    }

    fn heads(&self, features: &Tensor) -> Result<VOutput> {
        Ok(VOutput {
            score: features.apply(&self.score)?.squeeze(1)?,
            style: features.apply(&self.style)?,
            heads: ViewpointHeads {
                azimuth: self.azimuth.forward(features)?,
                elevation: self.elevation.forward(features)?,
                tilt: self.tilt.forward(features)?,
            },
        })
    }
}
