//! Fully connected layer with equalized learning rate (SPEC section 4).
// CONTRACT STUB.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

#[derive(Debug, Clone)]
pub struct EqualLinear {
    weight: Tensor,
    bias: Tensor,
    scale: f64,
}

impl EqualLinear {
    /// `weight` (out, in) ~ N(0, 1), `bias` (out) = 0.
    pub fn new(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Self::new_with_bias(in_dim, out_dim, Init::Const(0.), vb)
    }

    /// As [`EqualLinear::new`] with a chosen bias initialisation (AdaIN starts at gamma = 1).
    pub fn new_with_bias(
        in_dim: usize,
        out_dim: usize,
        bias_init: Init,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (out_dim, in_dim),
            "weight",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        let bias = vb.get_with_hints(out_dim, "bias", bias_init)?;
        Ok(Self {
            weight,
            bias,
            scale: (2.0 / in_dim as f64).sqrt(),
        })
    }
}

impl Module for EqualLinear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let w = (&self.weight * self.scale)?;
        xs.matmul(&w.t()?)?.broadcast_add(&self.bias)
    }
}
