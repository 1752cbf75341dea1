//! 3D convolution (stride 1) and its equalized-lr layer, for S's volume blocks (SPEC section 4).
// CONTRACT STUB.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// (B, Cin, D, H, W) * (Cout, Cin, k, k, k), zero padding `padding`, stride 1.
pub fn conv3d(xs: &Tensor, weight: &Tensor, padding: usize) -> Result<Tensor> {
    let (b, cin, d, h, w) = xs.dims5()?;
    let (cout, _, k, _, _) = weight.dims5()?;
    let xs = xs.pad_with_zeros(2, padding, padding)?;
    let dout = d + 2 * padding - k + 1;
    let mut acc: Option<Tensor> = None;
    for dz in 0..k {
        let slab =
            xs.narrow(2, dz, dout)?
                .permute((0, 2, 1, 3, 4))?
                .reshape((b * dout, cin, h, w))?;
        let wk = weight.narrow(2, dz, 1)?.squeeze(2)?.contiguous()?;
        let y = super::conv2d::conv2d(&slab, &wk, padding)?;
        acc = Some(match acc {
            None => y,
            Some(a) => (a + y)?,
        });
    }
    let y = acc.expect("kernel depth >= 1");
    let (_, _, ho, wo) = y.dims4()?;
    y.reshape((b, dout, cout, ho, wo))?
        .permute((0, 2, 1, 3, 4))?
        .contiguous()
}

#[derive(Debug, Clone)]
pub struct EqualConv3d {
    weight: Tensor,
    bias: Tensor,
    scale: f64,
    padding: usize,
}

impl EqualConv3d {
    /// Tensor names `weight` (out, in, k, k, k) ~ N(0, 1) and `bias` (out) = 0.
    pub fn new(
        in_c: usize,
        out_c: usize,
        kernel: usize,
        padding: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (out_c, in_c, kernel, kernel, kernel),
            "weight",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        let bias = vb.get_with_hints(out_c, "bias", Init::Const(0.))?;
        Ok(Self {
            weight,
            bias,
            scale: (2.0 / (in_c * kernel.pow(3)) as f64).sqrt(),
            padding,
        })
    }
}

impl Module for EqualConv3d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let w = (&self.weight * self.scale)?;
        conv3d(xs, &w, self.padding)?.broadcast_add(&self.bias.reshape((1, (), 1, 1, 1))?)
    }
}
