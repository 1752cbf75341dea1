//! Stride-1 2D convolution and the equalized-learning-rate conv layer (SPEC section 4).
// CONTRACT STUB: replaced by the fast CPU implementation.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// Stride-1 convolution of `xs` (B, Cin, H, W) with `weight` (Cout, Cin, kh, kw), zero padding
/// `padding` on every side. Differentiable to any order.
pub fn conv2d(xs: &Tensor, weight: &Tensor, padding: usize) -> Result<Tensor> {
    xs.conv2d(weight, padding, 1, 1, 1)
}

/// Conv with equalized learning rate: the stored weight is N(0, 1) and is multiplied by
/// `sqrt(2 / fan_in)` at run time; bias starts at zero.
#[derive(Debug, Clone)]
pub struct EqualConv2d {
    weight: Tensor,
    bias: Tensor,
    scale: f64,
    padding: usize,
}

impl EqualConv2d {
    pub fn new(
        in_c: usize,
        out_c: usize,
        kernel: usize,
        padding: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (out_c, in_c, kernel, kernel),
            "weight",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        let bias = vb.get_with_hints(out_c, "bias", Init::Const(0.))?;
        let scale = (2.0 / (in_c * kernel * kernel) as f64).sqrt();
        Ok(Self {
            weight,
            bias,
            scale,
            padding,
        })
    }
}

impl Module for EqualConv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let w = (&self.weight * self.scale)?;
        conv2d(xs, &w, self.padding)?.broadcast_add(&self.bias.reshape((1, (), 1, 1))?)
    }
}
