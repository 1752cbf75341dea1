//! The viewpoint-aware synthesis network S (paper Sec. 4, supplementary Table 5; docs/method.md,
//! "Networks").
//!
//! S renders an image from a viewpoint and a style code `z = (z3, z2)`: a learned constant 3D
//! feature volume is styled by `z3` through AdaIN 3D blocks, rigidly rotated by the viewpoint's
//! rotation (docs/method.md, "Angles and rotations"), refined by unstyled 3D convs, projected
//! to 2D by folding depth into channels, and decoded by AdaIN 2D blocks styled by `z2`.
//!
//! ```text
//! z3, z2 -> shared mapping MLP (PixelNorm, n x [linear, LReLU]) -> w3, w2
//! const (C, 4, 4, 4) -> [AdaIN(w3) -> LReLU -> conv3d -> AdaIN(w3) -> LReLU]
//!   -> {x2 trilinear -> conv3d -> AdaIN -> LReLU -> conv3d -> AdaIN -> LReLU} ...
//! rotate by R(v) -> [conv3d -> LReLU] ... -> (B, C*D, H, W) -> 1x1 conv -> PReLU
//! -> [conv -> AdaIN(w2) -> LReLU] x 2 -> {x2 bilinear -> [conv -> AdaIN -> LReLU] x 2} ...
//! -> 1x1 conv to RGB (no output activation)
//! ```

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::config::SConfig;
use crate::layers::{
    bilinear, leaky_relu, norm, rotate, shading, trilinear, AdaIn, ConvBeforeNorm, EqualConv2d,
    EqualConv3d, EqualLinear,
};

/// The mapping MLP shared by both style halves (its learning rate is 0.01x the rest: the
/// trainer finds its parameters under the `mapping.` prefix).
#[derive(Debug, Clone)]
struct Mapping {
    layers: Vec<EqualLinear>,
}

impl Mapping {
    fn new(dim: usize, depth: usize, vb: VarBuilder) -> Result<Self> {
        let layers = (0..depth)
            .map(|i| EqualLinear::new(dim, dim, vb.pp(i.to_string())))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }
}

impl Module for Mapping {
    fn forward(&self, z: &Tensor) -> Result<Tensor> {
        self.layers
            .iter()
            .try_fold(norm::pixel_norm(z)?, |xs, layer| {
                leaky_relu(&xs.apply(layer)?)
            })
    }
}

/// A styled block: [(conv ->) AdaIN -> LReLU -> conv -> AdaIN -> LReLU], in 3D or 2D.
#[derive(Debug, Clone)]
struct StyledBlock<C> {
    conv1: Option<C>,
    adain1: AdaIn,
    conv2: C,
    adain2: AdaIn,
}

impl<C: ConvBeforeNorm> StyledBlock<C> {
    fn forward(&self, xs: &Tensor, w: &Tensor) -> Result<Tensor> {
        let xs = match &self.conv1 {
            Some(conv) => conv.forward_before_norm(xs)?,
            None => xs.clone(),
        };
        let xs = self.adain1.forward_leaky_relu(&xs, w)?;
        self.adain2
            .forward_leaky_relu(&self.conv2.forward_before_norm(&xs)?, w)
    }
}

fn styled_block<C>(
    in_c: Option<usize>,
    out_c: usize,
    style_dim: usize,
    conv: fn(usize, usize, VarBuilder) -> Result<C>,
    vb: VarBuilder,
) -> Result<StyledBlock<C>> {
    Ok(StyledBlock {
        conv1: in_c.map(|c| conv(c, out_c, vb.pp("conv1"))).transpose()?,
        adain1: AdaIn::new(out_c, style_dim, vb.pp("adain1"))?,
        conv2: conv(out_c, out_c, vb.pp("conv2"))?,
        adain2: AdaIn::new(out_c, style_dim, vb.pp("adain2"))?,
    })
}

/// The synthesis network S.
#[derive(Debug, Clone)]
pub struct SynthesisNet {
    config: SConfig,
    mapping: Mapping,
    constant: Tensor,
    blocks3d: Vec<StyledBlock<EqualConv3d>>,
    post_rotation: Vec<EqualConv3d>,
    projection: EqualConv2d,
    projection_slope: Tensor,
    blocks2d: Vec<StyledBlock<EqualConv2d>>,
    to_rgb: EqualConv2d,
    /// With [`SConfig::shading`]: the 2D style's light, (x, y, ambient) ([`Self::light`]).
    light: Option<EqualLinear>,
}

/// Which way S's own light falls ([`SConfig::shading`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lit {
    /// As the style gives it.
    AsStyled,
    /// Mirrored (its x negated): the light of the mirror image, for S's flip consistency.
    Mirrored,
}

impl SynthesisNet {
    /// Builds S; the `vb` paths are the checkpoint's tensor names (see `weights-format.md`).
    pub fn new(config: &SConfig, vb: VarBuilder) -> Result<Self> {
        let half = config.style_half;
        let c0 = config.blocks3d[0];
        let constant = vb.get_with_hints(
            (1, c0, 4, 4, 4),
            "constant",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        let mut blocks3d = Vec::new();
        let mut in_c = None;
        for (i, &c) in config.blocks3d.iter().enumerate() {
            blocks3d.push(styled_block(
                in_c,
                c,
                half,
                conv3x3x3,
                vb.pp(format!("blocks3d.{i}")),
            )?);
            in_c = Some(c);
        }
        let mut c = *config.blocks3d.last().expect("validated non-empty");
        let mut post_rotation = Vec::new();
        for (i, &o) in config.post_rotation.iter().enumerate() {
            post_rotation.push(EqualConv3d::new(
                c,
                o,
                3,
                1,
                vb.pp(format!("post_rotation.{i}")),
            )?);
            c = o;
        }
        let folded = c * config.volume_size();
        let p = config.projection_channels;
        let projection = EqualConv2d::new(folded, p, 1, 0, vb.pp("projection"))?;
        let projection_slope = vb.get_with_hints(p, "projection_slope", Init::Const(0.25))?;
        let mut blocks2d = Vec::new();
        let mut in_c = p;
        for (i, &c) in config.blocks2d.iter().enumerate() {
            blocks2d.push(styled_block(
                Some(in_c),
                c,
                half,
                conv3x3,
                vb.pp(format!("blocks2d.{i}")),
            )?);
            in_c = c;
        }
        Ok(Self {
            config: config.clone(),
            mapping: Mapping::new(half, config.mapping_layers, vb.pp("mapping"))?,
            constant,
            blocks3d,
            post_rotation,
            projection,
            projection_slope,
            blocks2d,
            to_rgb: EqualConv2d::new(in_c, config.output_channels(), 1, 0, vb.pp("to_rgb"))?,
            light: config
                .shading
                .then(|| EqualLinear::new(half, 3, vb.pp("light")))
                .transpose()?,
        })
    }

    pub fn config(&self) -> &SConfig {
        &self.config
    }

    /// Renders images (B, 3, R, R) from rotations `rotation` (B, 3, 3) (see
    /// [`crate::rotation`]) and style codes `style` (B, 2 * style_half) = (z3, z2).
    pub fn forward(&self, rotation: &Tensor, style: &Tensor) -> Result<Tensor> {
        self.forward_lit(rotation, style, Lit::AsStyled)
    }

    /// [`Self::forward`] with S's own light mirrored or not (no effect without
    /// [`SConfig::shading`]).
    pub fn forward_lit(&self, rotation: &Tensor, style: &Tensor, lit: Lit) -> Result<Tensor> {
        let (b, style_dim) = style.dims2()?;
        let half = self.config.style_half;
        if style_dim != 2 * half {
            candle_core::bail!(
                "S expects style codes of size {}, got {style_dim}",
                2 * half
            );
        }
        if rotation.dims() != [b, 3, 3] {
            candle_core::bail!(
                "S expects rotations of shape ({b}, 3, 3), got {:?}",
                rotation.dims()
            );
        }
        let w3 = style.narrow(1, 0, half)?.apply(&self.mapping)?;
        let w2 = style.narrow(1, half, half)?.apply(&self.mapping)?;

        let mut xs = self.constant.repeat((b, 1, 1, 1, 1))?;
        for (i, block) in self.blocks3d.iter().enumerate() {
            if i > 0 {
                xs = trilinear::upsample2x(&xs)?;
            }
            xs = block.forward(&xs, &w3)?;
        }
        xs = rotate::rotate_volume(&xs, rotation)?;
        for conv in &self.post_rotation {
            xs = leaky_relu(&xs.apply(conv)?)?;
        }

        // The camera looks along depth: fold it into channels (B, C * D, H, W).
        let (_, c, d, h, w) = xs.dims5()?;
        let xs = xs.reshape((b, c * d, h, w))?.apply(&self.projection)?;
        let mut xs = prelu(&xs, &self.projection_slope)?;
        for (i, block) in self.blocks2d.iter().enumerate() {
            if i > 0 {
                xs = bilinear::upsample2x(&xs)?;
            }
            xs = block.forward(&xs, &w2)?;
        }
        let out = xs.apply(&self.to_rgb)?;
        match &self.light {
            None => Ok(out),
            Some(light) => {
                let (direction, ambient) = Self::light(light, &w2, lit)?;
                shading::lambert(
                    &out.narrow(1, 0, 3)?,
                    &out.narrow(1, 3, 1)?,
                    &direction,
                    &ambient,
                )
            }
        }
    }

    /// The light of mapped 2D styles `w2`: a direction (x, y, -1) towards the camera's side,
    /// its x and y from the style, and the ambient share, a sigmoid of the third output.
    fn light(light: &EqualLinear, w2: &Tensor, lit: Lit) -> Result<(Tensor, Tensor)> {
        let raw = w2.apply(light)?;
        let b = raw.dim(0)?;
        let x = match lit {
            Lit::AsStyled => raw.narrow(1, 0, 1)?,
            Lit::Mirrored => raw.narrow(1, 0, 1)?.neg()?,
        };
        let towards_camera = Tensor::full(-1f32, (b, 1), raw.device())?.to_dtype(raw.dtype())?;
        let direction = Tensor::cat(&[&x, &raw.narrow(1, 1, 1)?, &towards_camera], 1)?;
        let ambient = candle_nn::ops::sigmoid(&raw.narrow(1, 2, 1)?)?;
        Ok((direction, ambient))
    }
}

fn conv3x3x3(in_c: usize, out_c: usize, vb: VarBuilder) -> Result<EqualConv3d> {
    EqualConv3d::new(in_c, out_c, 3, 1, vb)
}

fn conv3x3(in_c: usize, out_c: usize, vb: VarBuilder) -> Result<EqualConv2d> {
    EqualConv2d::new(in_c, out_c, 3, 1, vb)
}

/// PReLU with one learned slope per channel of (B, C, H, W).
fn prelu(xs: &Tensor, slope: &Tensor) -> Result<Tensor> {
    let pos = xs.relu()?;
    let neg = (xs - &pos)?;
    pos + neg.broadcast_mul(&slope.reshape((1, (), 1, 1))?)?
}
