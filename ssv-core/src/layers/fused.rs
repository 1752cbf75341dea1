//! Fused CPU kernels for the `instance norm -> leaky ReLU` pairs of V (SPEC section 4,
//! supplementary Table 4) and its inference blocks `conv3x3 -> instance norm -> leaky ReLU`.
//! Other devices and dtypes fall back to the composed ops.
//!
//! The pair is differentiable. Its backward is one fused kernel too, whose result is not
//! differentiable again; inside [`with_differentiable_gradients`] (the WGAN-GP's inner
//! backward, whose gradients are differentiated once more) the backward is built from composed
//! candle ops instead, so that it can itself be differentiated.

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, WithDType, D,
};
use rayon::prelude::*;
use std::cell::Cell;
use std::mem::MaybeUninit;

use super::activation::leaky_relu;
use super::conv2d::FoldedConv2d;
use super::norm::{instance_norm, EPS};

const SLOPE: f64 = 0.2;

thread_local! {
    static DIFFERENTIABLE: Cell<bool> = const { Cell::new(false) };
}

/// Runs `backward` (a backward pass on this thread) so that the fused ops' gradients are
/// built from composed, differentiable ops: for a gradient that is differentiated again (the
/// gradient penalty's `grad_x`). Elsewhere the fused backward kernels run, and differentiating
/// their result fails loudly rather than silently.
pub fn with_differentiable_gradients<R>(backward: impl FnOnce() -> R) -> R {
    struct Reset(bool);
    impl Drop for Reset {
        fn drop(&mut self) {
            DIFFERENTIABLE.with(|d| d.set(self.0));
        }
    }
    let _reset = Reset(DIFFERENTIABLE.with(|d| d.replace(true)));
    backward()
}

fn differentiable_gradients() -> bool {
    DIFFERENTIABLE.with(Cell::get)
}

/// Instance norm without affine (biased variance, eps 1e-5, over every axis after (B, C)),
/// then leaky ReLU 0.2, in two passes over each (b, c) plane, planes in parallel.
/// Differentiable (see the module docs for how its gradient is computed).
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

/// The gradient of [`instance_norm_leaky_relu`] at `xs` for the output gradient `grad`, as
/// differentiable composed ops: with `x^ = (x - mean) / std` and `g' = grad * lrelu'(x^)`,
/// `dx = (g' - mean(g') - x^ mean(g' x^)) / std` per plane.
fn composed_backward(xs: &Tensor, grad: &Tensor) -> Result<Tensor> {
    let (b, c) = (xs.dim(0)?, xs.dim(1)?);
    let flat = xs.reshape((b, c, ()))?;
    let centered = flat.broadcast_sub(&flat.mean_keepdim(D::Minus1)?)?;
    let inv_std = (centered.sqr()?.mean_keepdim(D::Minus1)? + EPS)?
        .sqrt()?
        .recip()?;
    let x_hat = centered.broadcast_mul(&inv_std)?;
    // lrelu' is piecewise constant: no gradient flows through it.
    let slope = x_hat
        .ge(0f64)?
        .to_dtype(xs.dtype())?
        .affine(1. - SLOPE, SLOPE)?
        .detach();
    let g = grad.reshape((b, c, ()))?.mul(&slope)?;
    let mean_g = g.mean_keepdim(D::Minus1)?;
    let mean_gx = g.mul(&x_hat)?.mean_keepdim(D::Minus1)?;
    g.broadcast_sub(&mean_g)?
        .sub(&x_hat.broadcast_mul(&mean_gx)?)?
        .broadcast_mul(&inv_std)?
        .reshape(xs.shape())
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

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if differentiable_gradients() {
            composed_backward(arg, grad).map(Some)
        } else {
            arg.apply_op2(&grad.contiguous()?, InstanceNormLeakyReluGrad)
                .map(Some)
        }
    }
}

/// `(x, grad) -> dx` of [`InstanceNormLeakyRelu`], planes in parallel; not differentiable.
struct InstanceNormLeakyReluGrad;

impl CustomOp2 for InstanceNormLeakyReluGrad {
    fn name(&self) -> &'static str {
        "ssv-instance-norm-leaky-relu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (Some((a0, a1)), Some((b0, b1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            bail!("{}: inputs must be contiguous", self.name())
        };
        if l1.dims() != l2.dims() {
            bail!(
                "{}: shapes {:?} and {:?}",
                self.name(),
                l1.dims(),
                l2.dims()
            )
        }
        let plane = l1.dims()[2..].iter().product::<usize>();
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(g)) => CpuStorage::F32(rayon::scope(|_| {
                backward_planes(&x[a0..a1], &g[b0..b1], plane)
            })),
            (CpuStorage::F64(x), CpuStorage::F64(g)) => CpuStorage::F64(rayon::scope(|_| {
                backward_planes(&x[a0..a1], &g[b0..b1], plane)
            })),
            _ => bail!(
                "{}: f32 or f64 of one dtype expected, got {:?} and {:?}",
                self.name(),
                s1.dtype(),
                s2.dtype()
            ),
        };
        Ok((out, l1.shape().clone()))
    }
}

fn backward_planes<T: Elem>(x: &[T], g: &[T], plane: usize) -> Vec<T> {
    let mut dx = Vec::with_capacity(x.len());
    if let Some(grain) = 4096usize.checked_div(plane) {
        dx.spare_capacity_mut()[..x.len()]
            .par_chunks_mut(plane)
            .zip(x.par_chunks(plane).zip(g.par_chunks(plane)))
            .with_min_len(grain.max(1))
            .for_each(|(dx, (x, g))| backward_plane(x, g, dx));
    }
    // SAFETY: as in `normalize_planes`: `backward_plane` writes every output of its plane.
    unsafe { dx.set_len(x.len()) };
    dx
}

/// The statistics [`normalize_plane`] normalises one plane with: `(mean, 1 / std)`.
fn plane_stats<T: Elem>(x: &[T]) -> (T, T) {
    // Both moments in one pass, in f64 and shifted by the first value, so that
    // E[d^2] - E[d]^2 keeps its digits even when the mean dwarfs the spread.
    let pivot = x.first().map_or(0., |v| v.to_f64());
    let (sum, sq) = T::shifted_moments(x, pivot);
    let n = x.len() as f64;
    let shift = sum / n;
    let var = (sq / n - shift * shift).max(0.);
    (
        T::from_f64(pivot + shift),
        T::from_f64(1. / (var + EPS).sqrt()),
    )
}

/// `dx = (g' - mean(g') - x^ mean(g' x^)) / std` for one plane (see [`composed_backward`]).
fn backward_plane<T: Elem>(x: &[T], g: &[T], dx: &mut [MaybeUninit<T>]) {
    let (mean, inv_std) = plane_stats(x);
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has the feature `backward_avx512` is compiled for.
        return unsafe { backward_avx512(x, g, dx, mean, inv_std) };
    }
    backward_apply(x, g, dx, mean, inv_std)
}

/// Lanes of independent partial sums, so that the compiler can vectorise the reductions
/// (it may not reassociate one running float sum).
const LANES: usize = 16;

#[inline(always)]
fn backward_apply<T: WithDType>(x: &[T], g: &[T], dx: &mut [MaybeUninit<T>], mean: T, inv_std: T) {
    let (zero, slope) = (T::from_f64(0.), T::from_f64(SLOPE));
    let gated = |x: T, g: T| {
        let v = (x - mean) * inv_std;
        (v, if v < zero { g * slope } else { g })
    };
    let (mut s1, mut s2) = ([zero; LANES], [zero; LANES]);
    let (xc, xt) = x.as_chunks::<LANES>();
    let (gc, gt) = g.as_chunks::<LANES>();
    for (xc, gc) in xc.iter().zip(gc) {
        for l in 0..LANES {
            let (v, gz) = gated(xc[l], gc[l]);
            s1[l] += gz;
            s2[l] += gz * v;
        }
    }
    for (&x, &g) in xt.iter().zip(gt) {
        let (v, gz) = gated(x, g);
        s1[0] += gz;
        s2[0] += gz * v;
    }
    let n = T::from_f64(x.len() as f64);
    let sum = |s: [T; LANES]| s.into_iter().fold(zero, |a, b| a + b);
    let (m1, m2) = (sum(s1) / n, sum(s2) / n);
    for ((dx, &x), &g) in dx.iter_mut().zip(x).zip(g) {
        let (v, gz) = gated(x, g);
        dx.write((gz - m1 - v * m2) * inv_std);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn backward_avx512<T: WithDType>(x: &[T], g: &[T], dx: &mut [MaybeUninit<T>], mean: T, inv_std: T) {
    backward_apply(x, g, dx, mean, inv_std)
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
    let (mean, inv_std) = plane_stats(x);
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
    use crate::layers::conv2d::tests::{assert_close, finite_diff, flat, tensor, values};
    use crate::layers::conv2d::EqualConv2d;
    use candle_core::{Device, Module, Var};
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

    /// `sum(c * f(x))` and its gradient with respect to `x`, by autograd.
    fn weighted_grad(f: fn(&Tensor) -> Result<Tensor>, x: &Var, c: &Tensor) -> Tensor {
        let loss = f(x.as_tensor()).unwrap().mul(c).unwrap().sum_all().unwrap();
        loss.backward().unwrap().get(x.as_tensor()).unwrap().clone()
    }

    fn composed(x: &Tensor) -> Result<Tensor> {
        leaky_relu(&instance_norm(x)?)
    }

    #[test]
    fn fused_gradient_matches_finite_differences_and_the_composed_ops() {
        let shape = [2, 3, 5, 7];
        let n: usize = shape.iter().product();
        let (x0, c) = (values(n, 11), tensor(&values(n, 12), &shape));
        let x = Var::from_tensor(&tensor(&x0, &shape)).unwrap();
        let got = flat(&weighted_grad(instance_norm_leaky_relu, &x, &c));
        assert_close(
            &got,
            &flat(&weighted_grad(composed, &x, &c)),
            1e-10,
            "composed",
        );
        let f = |v: &[f64]| {
            let y = naive(v, 35);
            y.iter().zip(flat(&c)).map(|(y, c)| y * c).sum::<f64>()
        };
        assert_close(&got, &finite_diff(f, &x0, 1e-6), 1e-6, "finite differences");
        // f32: the same kernel, single precision.
        let x32 = Var::from_tensor(&x.as_tensor().to_dtype(DType::F32).unwrap()).unwrap();
        let c32 = c.to_dtype(DType::F32).unwrap();
        let g32 = flat(&weighted_grad(instance_norm_leaky_relu, &x32, &c32));
        assert_close(&g32, &got, 1e-5, "f32");
    }

    /// `sum(grad_x sum(c * f(x))^2)`, differentiated with respect to `x` once more: the shape
    /// of the WGAN-GP penalty.
    fn penalty_grad(f: fn(&Tensor) -> Result<Tensor>, x: &Var, c: &Tensor) -> Result<Tensor> {
        let g = with_differentiable_gradients(|| {
            let loss = f(x.as_tensor())?.mul(c)?.sum_all()?;
            Ok::<_, candle_core::Error>(loss.backward()?.get(x.as_tensor()).unwrap().clone())
        })?;
        let grads = g.sqr()?.sum_all()?.backward()?;
        Ok(grads.get(x.as_tensor()).unwrap().clone())
    }

    #[test]
    fn double_backward_is_exact_inside_differentiable_gradients_and_refused_outside() {
        let shape = [2, 2, 4, 3];
        let n: usize = shape.iter().product();
        let x = Var::from_tensor(&tensor(&values(n, 21), &shape)).unwrap();
        let c = tensor(&values(n, 22), &shape);
        let got = penalty_grad(instance_norm_leaky_relu, &x, &c).unwrap();
        let want = penalty_grad(composed, &x, &c).unwrap();
        assert_close(&flat(&got), &flat(&want), 1e-10, "double backward");
        // Outside, the fused gradient kernel's result cannot be differentiated: an error, not
        // a silently missing term (needs CANDLE_GRAD_DO_NOT_DETACH, set for the tests).
        let loss = instance_norm_leaky_relu(x.as_tensor())
            .unwrap()
            .mul(&c)
            .unwrap()
            .sum_all()
            .unwrap();
        let g = loss.backward().unwrap().get(x.as_tensor()).unwrap().clone();
        assert!(g.sqr().unwrap().sum_all().unwrap().backward().is_err());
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
