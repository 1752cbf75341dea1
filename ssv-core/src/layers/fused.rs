//! Fused CPU inference kernels for V's `conv3x3 -> instance norm -> leaky ReLU` blocks
//! (SPEC section 4, supplementary Table 4). They have no backward; training composes the
//! differentiable ops instead. Other devices and dtypes fall back to those composed ops.

use candle_core::{bail, CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;
use std::mem::MaybeUninit;

use super::activation::leaky_relu;
use super::conv2d::FoldedConv2d;
use super::norm::{instance_norm, EPS};

const SLOPE: f64 = 0.2;

/// Instance norm without affine (biased variance, eps 1e-5, over every axis after (B, C)),
/// then leaky ReLU 0.2, in two passes over each (b, c) plane, planes in parallel. Inference
/// only: a backward pass through it on the CPU fails rather than silently dropping gradients.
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
    instance_norm_leaky_relu(&conv.conv(xs)?)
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
        // One hand-over to the thread pool for the whole op (see conv2d's `ConvOp::run`).
        let out = match storage {
            CpuStorage::F32(x) => {
                CpuStorage::F32(rayon::scope(|_| normalize_planes(&x[start..end], plane)))
            }
            CpuStorage::F64(x) => {
                CpuStorage::F64(rayon::scope(|_| normalize_planes(&x[start..end], plane)))
            }
            _ => bail!("{}: f32 or f64 expected", self.name()),
        };
        Ok((out, layout.shape().clone()))
    }
}

fn normalize_planes<T: Elem>(x: &[T], plane: usize) -> Vec<T> {
    let mut y = Vec::with_capacity(x.len());
    // Small planes (the 4x4 and 8x8 stages) are grouped so a task is worth scheduling.
    if let Some(grain) = 4096usize.checked_div(plane) {
        y.spare_capacity_mut()[..x.len()]
            .par_chunks_mut(plane)
            .zip(x.par_chunks(plane))
            .with_min_len(grain.max(1))
            .for_each(|(y, x)| normalize_plane(x, y));
    }
    // SAFETY: `x` is a whole number of planes (B * C of them; none when a dimension is 0) and
    // `normalize_plane` writes every output of its plane.
    unsafe { y.set_len(x.len()) };
    y
}

/// Normalises one (b, c) plane and applies the leaky ReLU, writing all of `y`.
fn normalize_plane<T: Elem>(x: &[T], y: &mut [MaybeUninit<T>]) {
    // Both moments in one pass, in f64 and shifted by the first value, so that
    // E[d^2] - E[d]^2 keeps its digits even when the mean dwarfs the spread.
    let pivot = x.first().map_or(0., |v| v.to_f64());
    let (sum, sq) = T::shifted_moments(x, pivot);
    let n = x.len() as f64;
    let shift = sum / n;
    let var = (sq / n - shift * shift).max(0.);
    let (mean, inv_std) = (pivot + shift, 1. / (var + EPS).sqrt());
    let (mean, inv_std) = (T::from_f64(mean), T::from_f64(inv_std));
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has the feature `apply_avx512` is compiled for.
        return unsafe { apply_avx512(x, y, mean, inv_std) };
    }
    apply(x, y, mean, inv_std)
}

/// `y = leaky_relu((x - mean) * inv_std)`; a map, which the compiler vectorises by itself.
#[inline(always)]
fn apply<T: WithDType>(x: &[T], y: &mut [MaybeUninit<T>], mean: T, inv_std: T) {
    let (zero, slope) = (T::from_f64(0.), T::from_f64(SLOPE));
    for (y, &x) in y.iter_mut().zip(x) {
        let v = (x - mean) * inv_std;
        y.write(if v < zero { v * slope } else { v });
    }
}

/// [`apply`] compiled for AVX-512: the crate is built for baseline x86-64 (SSE2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn apply_avx512<T: WithDType>(x: &[T], y: &mut [MaybeUninit<T>], mean: T, inv_std: T) {
    apply(x, y, mean, inv_std)
}

/// The element types of the fused kernels.
trait Elem: WithDType {
    /// `(sum(x - pivot), sum((x - pivot)^2))` in f64.
    fn shifted_moments(x: &[Self], pivot: f64) -> (f64, f64) {
        x.iter().fold((0., 0.), |(s, q), v| {
            let d = v.to_f64() - pivot;
            (s + d, q + d * d)
        })
    }
}

impl Elem for f64 {}

impl Elem for f32 {
    fn shifted_moments(x: &[f32], pivot: f64) -> (f64, f64) {
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has the feature `moments_avx512` is compiled for.
            return unsafe { moments_avx512(x, pivot) };
        }
        x.iter().fold((0., 0.), |(s, q), &v| {
            let d = v as f64 - pivot;
            (s + d, q + d * d)
        })
    }
}

/// f32 moments with f64 accumulators, 16 values per step. The compiler keeps a lane-wise
/// accumulation like this scalar (it may not reassociate float sums), hence the intrinsics.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn moments_avx512(x: &[f32], pivot: f64) -> (f64, f64) {
    use std::arch::x86_64::*;
    let p = _mm512_set1_pd(pivot);
    let zero = _mm512_setzero_pd();
    let (mut s, mut q) = ([zero; 2], [zero; 2]);
    let (chunks, tail) = x.as_chunks::<16>();
    for c in chunks {
        for (half, (s, q)) in c.as_chunks::<8>().0.iter().zip(s.iter_mut().zip(&mut q)) {
            // SAFETY: `half` is 8 readable f32s; loadu has no alignment requirement.
            let d = _mm512_sub_pd(
                _mm512_cvtps_pd(unsafe { _mm256_loadu_ps(half.as_ptr()) }),
                p,
            );
            *s = _mm512_add_pd(*s, d);
            *q = _mm512_fmadd_pd(d, d, *q);
        }
    }
    let (ts, tq) = tail.iter().fold((0., 0.), |(s, q), &v| {
        let d = v as f64 - pivot;
        (s + d, q + d * d)
    });
    let s = _mm512_reduce_add_pd(_mm512_add_pd(s[0], s[1])) + ts;
    (s, _mm512_reduce_add_pd(_mm512_add_pd(q[0], q[1])) + tq)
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
        let v = candle_core::Var::from_tensor(&tensor(&values(8, 1), &[1, 2, 2, 2])).unwrap();
        let y = instance_norm_leaky_relu(&v).unwrap();
        assert!(
            y.sum_all().unwrap().backward().is_err(),
            "backward must fail loudly"
        );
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
