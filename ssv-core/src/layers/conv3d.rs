//! The equalized-learning-rate 3D convolution layer of S's volume blocks (docs/method.md,
//! "Networks"; supplementary Table 5). The convolution itself is [`crate::kernels::conv3d`].

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::kernels::conv3d::{scaled_conv3d, scaled_conv3d_with_bias};

/// 3D convolution with equalized learning rate: the stored weight is N(0, 1) and is multiplied
/// by `sqrt(2 / fan_in)` (fan_in = in * k^3) at run time; the bias starts at zero.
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
        let shape = (out_c, in_c, kernel, kernel, kernel);
        let weight = vb.get_with_hints(
            shape,
            "weight",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        let bias = vb.get_with_hints(out_c, "bias", Init::Const(0.))?;
        let scale = (2.0 / (in_c * kernel.pow(3)) as f64).sqrt();
        Ok(Self {
            weight,
            bias,
            scale,
            padding,
        })
    }
}

impl Module for EqualConv3d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        scaled_conv3d_with_bias(xs, &self.weight, self.scale, &self.bias, self.padding)
    }
}

impl super::ConvBeforeNorm for EqualConv3d {
    fn forward_before_norm(&self, xs: &Tensor) -> Result<Tensor> {
        scaled_conv3d(xs, &self.weight, self.scale, self.padding)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conv3d::conv3d;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn equal_conv3d_scales_weight_and_adds_bias() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F64, &Device::Cpu);
        let layer = EqualConv3d::new(2, 3, 3, 1, vb.pp("c")).unwrap();
        let data = varmap.data().lock().unwrap();
        let weight = data["c.weight"].as_tensor().clone();
        assert_eq!(weight.dims(), &[3, 2, 3, 3, 3]);
        let bias = Tensor::new(&[0.5f64, -1.0, 2.0], &Device::Cpu).unwrap();
        data["c.bias"].set(&bias).unwrap();
        drop(data);

        // The convolution is checked against naive loops in `kernels::conv3d`; here, the
        // layer's scale and bias around it.
        let x = Tensor::from_vec(
            (0..120).map(|i| (i as f64 * 0.7548 + 0.9).sin()).collect(),
            (1, 2, 3, 4, 5),
            &Device::Cpu,
        )
        .unwrap();
        let got = layer.forward(&x).unwrap();
        let scaled = (weight * (2.0f64 / 54.0).sqrt()).unwrap();
        let want = conv3d(&x, &scaled, 1).unwrap();
        let want: Vec<f64> = want.flatten_all().unwrap().to_vec1().unwrap();
        let want: Vec<f64> = want
            .iter()
            .enumerate()
            .map(|(i, v)| v + [0.5, -1.0, 2.0][i / 60])
            .collect();
        let got: Vec<f64> = got.flatten_all().unwrap().to_vec1().unwrap();
        let err = got
            .iter()
            .zip(&want)
            .fold(0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(err < 1e-12, "max error {err:e}");
    }
}
