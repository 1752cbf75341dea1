//! Helpers shared by ssv-core's integration tests.

use candle_core::{DType, Device, Tensor};

/// Deterministic pseudo-random values in [-1, 1) of `dtype` (a small LCG: candle's CPU RNG
/// cannot be seeded).
pub fn uniform(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let data: Vec<f64> = (0..shape.iter().product())
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu)
        .and_then(|t| t.to_dtype(dtype))
        .unwrap()
}
