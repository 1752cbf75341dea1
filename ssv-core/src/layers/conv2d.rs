//! The equalized-learning-rate 2D convolution layer and its folded inference form
//! (docs/method.md, "Networks"; the convolutions of supplementary Tables 4 and 5). The
//! convolution itself is [`crate::kernels::conv2d`].

use std::sync::OnceLock;

use candle_core::{bail, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::kernels::conv2d::{conv2d, conv2d_with_bias, scaled_conv2d, scaled_conv2d_with_bias};
use crate::kernels::fused::instance_norm_leaky_relu;
use crate::kernels::gathered_conv2d::GatheredConv2d;
use crate::kernels::winograd::{self, Winograd3x3};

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
    /// Tensor names `weight` (out_c, in_c, kernel, kernel) ~ N(0, 1) and `bias` (out_c) = 0.
    pub fn new(
        in_c: usize,
        out_c: usize,
        kernel: usize,
        padding: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if in_c == 0 || out_c == 0 || kernel == 0 {
            bail!("EqualConv2d: empty layer {in_c} -> {out_c}, kernel {kernel}")
        }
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

    /// The stored, unscaled weight.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// `sqrt(2 / fan_in)`.
    pub fn scale(&self) -> f64 {
        self.scale
    }

    pub fn padding(&self) -> usize {
        self.padding
    }

    /// The inference form: the scale folded into a detached copy of the weight, once, so a
    /// forward pass is just the convolution and the bias.
    pub fn folded(&self) -> Result<FoldedConv2d> {
        Ok(FoldedConv2d {
            weight: (self.weight.detach() * self.scale)?,
            bias: self.bias.detach(),
            padding: self.padding,
            winograd: None,
            gathered: OnceLock::new(),
        })
    }
}

impl Module for EqualConv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        scaled_conv2d_with_bias(xs, &self.weight, self.scale, &self.bias, self.padding)
    }
}

impl super::ConvBeforeNorm for EqualConv2d {
    fn forward_before_norm(&self, xs: &Tensor) -> Result<Tensor> {
        scaled_conv2d(xs, &self.weight, self.scale, self.padding)
    }
}

/// An [`EqualConv2d`] frozen for inference (see [`EqualConv2d::folded`]); not differentiable
/// with respect to its parameters, and [`Self::conv`] (Winograd, the gathered layout) not with
/// respect to its input either.
#[derive(Debug, Clone)]
pub struct FoldedConv2d {
    weight: Tensor,
    bias: Tensor,
    padding: usize,
    /// Set by [`FoldedConv2d::with_winograd`].
    winograd: Option<Winograd3x3>,
    /// The weight in the gathered GEMM's layout, made on the first call that takes that path
    /// (only V's smaller maps do), and kept for the next.
    gathered: OnceLock<GatheredConv2d>,
}

impl FoldedConv2d {
    /// Precomputes the Winograd F(2x2, 3x3) weights when this is a 3x3, padding-1 conv on the
    /// CPU with the channels for it to pay (see [`crate::kernels::winograd`]), so that [`Self::conv`]
    /// can use them; otherwise a no-op. Worth it for weights that serve many calls: the
    /// transform reads the whole weight.
    pub fn with_winograd(mut self) -> Result<Self> {
        let suits = match self.weight.dims() {
            &[c_out, c_in, 3, 3] => self.padding == 1 && winograd::pays_off_for(c_in, c_out),
            _ => false,
        };
        if suits && self.weight.device().is_cpu() {
            self.winograd = Some(Winograd3x3::new(&self.weight)?);
        }
        Ok(self)
    }

    /// The convolution without the bias: by Winograd where it is set up and pays off, else on
    /// the weight kept in the gathered GEMM's layout where `conv2d` would take that path.
    pub fn conv(&self, xs: &Tensor) -> Result<Tensor> {
        match &self.winograd {
            Some(w) if w.accepts(xs) => w.forward(xs),
            _ if GatheredConv2d::takes(xs, &self.weight, self.padding) => {
                let gathered = match self.gathered.get() {
                    Some(g) => g,
                    // Two calls racing here both build it; one is kept, both are right.
                    None => {
                        let _ = self
                            .gathered
                            .set(GatheredConv2d::new(&self.weight, self.padding)?);
                        self.gathered.get().expect("just set")
                    }
                };
                gathered.forward(xs)
            }
            _ => conv2d(xs, &self.weight, self.padding),
        }
    }

    /// `leaky_relu(instance_norm(conv(xs)))`, fused on the CPU. The bias is dropped: a
    /// per-channel constant is removed exactly by the instance norm's mean subtraction, so
    /// adding it would be wasted work.
    pub fn forward_instance_norm_leaky_relu(&self, xs: &Tensor) -> Result<Tensor> {
        instance_norm_leaky_relu(&self.conv(xs)?)
    }

    /// The effective weight, `scale * stored weight`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    pub fn padding(&self) -> usize {
        self.padding
    }
}

impl Module for FoldedConv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        match &self.winograd {
            Some(w) if w.accepts(xs) => {
                w.forward(xs)?
                    .broadcast_add(&self.bias.reshape((1, (), 1, 1))?)
            }
            _ => conv2d_with_bias(xs, &self.weight, &self.bias, self.padding),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{assert_close, finite_diff, flat, naive_conv, tensor, values};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn folded_conv_keeps_the_gathered_weight_and_matches_conv2d() {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let folded = EqualConv2d::new(16, 32, 3, 1, vb)
            .unwrap()
            .folded()
            .unwrap();
        let x = tensor(&values(16 * 8 * 8, 4), &[1, 16, 8, 8])
            .to_dtype(DType::F32)
            .unwrap();
        let want = flat(&conv2d(&x, folded.weight(), 1).unwrap());
        // The first call builds the gathered copy where the CPU has the kernel; the second
        // reads it.
        for call in 0..2 {
            assert_close(&flat(&folded.conv(&x).unwrap()), &want, 1e-6, "folded conv");
            let gathers = GatheredConv2d::takes(&x, folded.weight(), 1);
            assert_eq!(folded.gathered.get().is_some(), gathers, "call {call}");
        }
    }

    #[test]
    fn equal_conv_scales_names_and_folds() {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu);
        let layer = EqualConv2d::new(3, 2, 3, 1, vb).unwrap();
        let names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
        assert!(
            names.contains(&"weight".into()) && names.contains(&"bias".into()),
            "{names:?}"
        );
        map.data().lock().unwrap()["bias"]
            .set(&tensor(&[0.5, -1.], &[2]))
            .unwrap();
        assert!((layer.scale() - (2f64 / 27.).sqrt()).abs() < 1e-15);

        let x = tensor(&values(2 * 3 * 4 * 5, 3), &[2, 3, 4, 5]);
        let w = flat(layer.weight())
            .iter()
            .map(|v| v * layer.scale())
            .collect::<Vec<_>>();
        let (y, shape) = naive_conv(&flat(&x), [2, 3, 4, 5], &w, [2, 3, 3, 3], 1);
        let plane = shape[2] * shape[3];
        let want: Vec<f64> = y
            .iter()
            .enumerate()
            .map(|(k, v)| v + [0.5, -1.][(k / plane) % 2])
            .collect();
        assert_close(
            &flat(&layer.forward(&x).unwrap()),
            &want,
            1e-13,
            "EqualConv2d",
        );
        assert_close(
            &flat(&layer.folded().unwrap().forward(&x).unwrap()),
            &want,
            1e-13,
            "folded",
        );
    }

    #[test]
    fn equal_conv_parameter_gradients_match_finite_differences() {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu);
        let layer = EqualConv2d::new(2, 3, 3, 1, vb).unwrap();
        let x = tensor(&values(2 * 2 * 3 * 4, 5), &[2, 2, 3, 4]);
        let r = tensor(&values(2 * 3 * 3 * 4, 6), &[2, 3, 3, 4]);
        let loss = |y: Tensor| y.sqr().unwrap().mul(&r).unwrap().sum_all().unwrap();
        let vars = map.data().lock().unwrap().clone();
        let grads = loss(layer.forward(&x).unwrap()).backward().unwrap();
        for name in ["weight", "bias"] {
            let v = &vars[name];
            let v0 = flat(v.as_tensor());
            let fd = finite_diff(
                |p| {
                    v.set(&tensor(p, v.dims())).unwrap();
                    loss(layer.forward(&x).unwrap()).to_scalar::<f64>().unwrap()
                },
                &v0,
                1e-5,
            );
            v.set(&tensor(&v0, v.dims())).unwrap();
            assert_close(&flat(grads.get(v).unwrap()), &fd, 1e-7, name);
        }
    }
}
