//! Fused CPU inference kernels for V's `conv3x3 -> instance norm -> leaky ReLU` blocks
//! (SPEC section 4, supplementary Table 4). They have no backward; training composes the
//! differentiable ops instead. Other devices and dtypes fall back to those composed ops.

use candle_core::{bail, CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use super::activation::leaky_relu;
use super::conv2d::{conv2d, FoldedConv2d};
use super::norm::{instance_norm, EPS};

const SLOPE: f64 = 0.2;

/// Instance norm without affine (biased variance, eps 1e-5, over every axis after (B, C)),
/// then leaky ReLU 0.2, in two passes over each (b, c) plane, planes in parallel.
pub fn instance_norm_leaky_relu(xs: &Tensor) -> Result<Tensor> {
    if xs.rank() < 3 {
        bail!(
            "instance_norm_leaky_relu: expected (B, C, spatial...), got {:?}",
            xs.dims()
        )
    }
    if xs.device().is_cpu() && matches!(xs.dtype(), DType::F32 | DType::F64) {
        xs.contiguous()?.apply_op1(InstanceNormLeakyRelu)
    } else {
        leaky_relu(&instance_norm(xs)?)
    }
}

/// `leaky_relu(instance_norm(conv(xs)))`. The conv bias is dropped: a per-channel constant is
/// removed exactly by the instance norm's mean subtraction, so adding it would be wasted work.
pub fn conv2d_instance_norm_leaky_relu(xs: &Tensor, conv: &FoldedConv2d) -> Result<Tensor> {
    instance_norm_leaky_relu(&conv2d(xs, conv.weight(), conv.padding())?)
}

struct InstanceNormLeakyRelu;

impl CustomOp1 for InstanceNormLeakyRelu {
    fn name(&self) -> &'static str {
        "ssv-instance-norm-leaky-relu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            bail!("{}: input must be contiguous", self.name())
        };
        let plane = layout.dims()[2..].iter().product::<usize>();
        let out = match storage {
            CpuStorage::F32(x) => CpuStorage::F32(normalize_planes(&x[start..end], plane)),
            CpuStorage::F64(x) => CpuStorage::F64(normalize_planes(&x[start..end], plane)),
            _ => bail!("{}: f32 or f64 expected", self.name()),
        };
        Ok((out, layout.shape().clone()))
    }
}

fn normalize_planes<T: WithDType>(x: &[T], plane: usize) -> Vec<T> {
    let mut y = vec![T::from_f64(0.); x.len()];
    // Small planes (the 4x4 and 8x8 stages) are grouped so a task is worth scheduling.
    if let Some(grain) = 4096usize.checked_div(plane) {
        y.par_chunks_mut(plane)
            .zip(x.par_chunks(plane))
            .with_min_len(grain.max(1))
            .for_each(|(y, x)| normalize_plane(x, y));
    }
    y
}

fn normalize_plane<T: WithDType>(x: &[T], y: &mut [T]) {
    // One pass for both moments: accumulated in f64 and shifted by the first value, so that
    // E[d^2] - E[d]^2 keeps its digits even when the mean dwarfs the spread; independent lanes
    // let the loop vectorise.
    const LANES: usize = 8;
    let pivot = x.first().map_or(0., |v| v.to_f64());
    let (mut sum, mut sq) = ([0f64; LANES], [0f64; LANES]);
    let chunks = x.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for l in 0..LANES {
            let v = c[l].to_f64() - pivot;
            sum[l] += v;
            sq[l] += v * v;
        }
    }
    let (mut sum, mut sq) = (sum.iter().sum::<f64>(), sq.iter().sum::<f64>());
    for v in tail {
        let v = v.to_f64() - pivot;
        sum += v;
        sq += v * v;
    }
    let n = x.len() as f64;
    let shift = sum / n;
    let var = (sq / n - shift * shift).max(0.);
    let (mean, inv_std) = (
        T::from_f64(pivot + shift),
        T::from_f64(1. / (var + EPS).sqrt()),
    );
    let (zero, slope) = (T::from_f64(0.), T::from_f64(SLOPE));
    for (y, &x) in y.iter_mut().zip(x) {
        let v = (x - mean) * inv_std;
        *y = if v < zero { v * slope } else { v };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::conv2d::tests::{assert_close, flat, tensor, values};
    use crate::layers::conv2d::EqualConv2d;
    use candle_core::{Device, Module};
    use candle_nn::{VarBuilder, VarMap};

    /// Two-pass mean and biased variance per plane, then the leaky ReLU, in f64.
    fn naive(x: &[f64], plane: usize) -> Vec<f64> {
        x.chunks(plane)
            .flat_map(|p| {
                let n = p.len() as f64;
                let mean = p.iter().sum::<f64>() / n;
                let var = p.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
                p.iter().map(move |v| {
                    let z = (v - mean) / (var + 1e-5).sqrt();
                    if z > 0. {
                        z
                    } else {
                        0.2 * z
                    }
                })
            })
            .collect()
    }

    #[test]
    fn instance_norm_leaky_relu_matches_naive() {
        // 2D maps with an odd plane (tail lanes), a 3D volume, 1x1 planes (zero variance), and
        // an offset far larger than the spread (cancellation in the one-pass variance).
        let cases: [(&[usize], f64); 4] = [
            (&[2, 3, 5, 7], 0.),
            (&[1, 2, 3, 4, 5], 0.),
            (&[2, 4, 1, 1], 0.),
            (&[1, 2, 16, 16], 1e3),
        ];
        for (shape, offset) in cases {
            let n = shape.iter().product::<usize>();
            let x: Vec<f64> = values(n, n as u64).iter().map(|v| v + offset).collect();
            let want = naive(&x, shape[2..].iter().product());
            for dtype in [DType::F64, DType::F32] {
                let xt = tensor(&x, shape).to_dtype(dtype).unwrap();
                let got = instance_norm_leaky_relu(&xt).unwrap();
                assert_eq!(got.dims(), shape);
                // f32 cannot hold the offset case's inputs to better than 6e-5 of their spread.
                let rtol = match (dtype, offset > 0.) {
                    (DType::F64, _) => 1e-10,
                    (_, false) => 1e-5,
                    (_, true) => 1e-3,
                };
                assert_close(
                    &flat(&got),
                    &want,
                    rtol,
                    &format!("{dtype:?} {shape:?} +{offset}"),
                );
            }
        }
        assert!(
            instance_norm_leaky_relu(&tensor(&[1., 2.], &[1, 2])).is_err(),
            "rank 2"
        );
    }

    #[test]
    fn conv_block_matches_composed_ops() {
        let map = VarMap::new();
        let conv = EqualConv2d::new(
            3,
            4,
            3,
            1,
            VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu),
        )
        .unwrap();
        // A non-zero bias, which the fused block must be right to drop.
        map.data().lock().unwrap()["bias"]
            .set(&tensor(&[1., -2., 3., 0.5], &[4]))
            .unwrap();
        let x = tensor(&values(2 * 3 * 6 * 5, 4), &[2, 3, 6, 5]);
        let want = naive(&flat(&conv.forward(&x).unwrap()), 30);
        let got = conv2d_instance_norm_leaky_relu(&x, &conv.folded().unwrap()).unwrap();
        assert_eq!(got.dims(), &[2, 4, 6, 5]);
        assert_close(&flat(&got), &want, 1e-10, "conv block");
    }
}
