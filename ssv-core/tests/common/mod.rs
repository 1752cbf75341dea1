//! Helpers shared by ssv-core's integration tests.

use candle_core::{DType, Device, Tensor};

#[path = "../../src/test_support/lcg.rs"]
mod lcg;

/// Deterministic pseudo-random values in [-1, 1) of `dtype` (the unit tests' LCG).
pub fn uniform(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
    let data = lcg::uniform_values(shape.iter().product(), seed);
    Tensor::from_vec(data, shape, &Device::Cpu)
        .and_then(|t| t.to_dtype(dtype))
        .unwrap()
}
