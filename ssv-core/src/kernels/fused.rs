//! Fused CPU kernels for the `instance norm -> leaky ReLU` pairs of V (supplementary Table 4;
//! docs/method.md, "Networks") and its inference blocks `conv3x3 -> instance norm -> leaky ReLU`.
//! Other devices and dtypes fall back to the composed ops.
//!
//! The pair is differentiable. Its backward is one fused kernel too, whose result is not
//! differentiable again; inside [`crate::double_backward::differentiable`] (a gradient
//! penalty's inner backward, whose gradients are differentiated once more) the backward is built from composed
//! candle ops instead, so that it can itself be differentiated.

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
    WithDType, D,
};
use rayon::prelude::*;
use std::cell::Cell;
use std::mem::MaybeUninit;

use super::composed::{instance_norm, leaky_relu, EPS};
use super::flag::with_flag_set;

use super::composed::LEAKY_SLOPE as SLOPE;

thread_local! {
    static DIFFERENTIABLE: Cell<bool> = const { Cell::new(false) };
}

/// Runs `backward` (a backward pass on this thread) so that the fused ops' gradients are
/// built from composed, differentiable ops: for a gradient that is differentiated again (the
/// gradient penalty's `grad_x`). Elsewhere the fused backward kernels run, and differentiating
/// their result fails loudly rather than silently.
pub(crate) fn with_differentiable_gradients<R>(backward: impl FnOnce() -> R) -> R {
    with_flag_set(&DIFFERENTIABLE, backward)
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

/// AdaIN then leaky ReLU 0.2: `leaky_relu(gamma * instance_norm(xs) + beta)` with `gamma`,
/// `beta` (B, C), one per (b, c) plane of `xs` (B, C, spatial...). Differentiable in all three
/// (see the module docs for how the gradients are computed).
pub fn adain_leaky_relu(xs: &Tensor, gamma: &Tensor, beta: &Tensor) -> Result<Tensor> {
    let (b, c) = (xs.dim(0)?, xs.dim(1)?);
    if xs.rank() < 3 || gamma.dims() != [b, c] || beta.dims() != [b, c] {
        bail!(
            "adain_leaky_relu: expected (B, C, spatial...) with (B, C) gamma and beta, got {:?}, {:?}, {:?}",
            xs.dims(),
            gamma.dims(),
            beta.dims()
        )
    }
    let fusable = |t: &Tensor| t.device().is_cpu() && t.dtype() == xs.dtype();
    if fusable(xs)
        && fusable(gamma)
        && fusable(beta)
        && matches!(xs.dtype(), DType::F32 | DType::F64)
    {
        xs.contiguous()?
            .apply_op3(&gamma.contiguous()?, &beta.contiguous()?, AdaInLeakyRelu)
    } else {
        composed_adain_leaky_relu(xs, gamma, beta)
    }
}

fn composed_adain_leaky_relu(xs: &Tensor, gamma: &Tensor, beta: &Tensor) -> Result<Tensor> {
    let (b, c) = (xs.dim(0)?, xs.dim(1)?);
    let x_hat = instance_norm(xs)?.reshape((b, c, ()))?;
    let z = x_hat
        .broadcast_mul(&gamma.unsqueeze(2)?)?
        .broadcast_add(&beta.unsqueeze(2)?)?;
    leaky_relu(&z)?.reshape(xs.shape())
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
            CpuStorage::F32(x) => CpuStorage::F32(rayon::scope(|_| {
                normalize_planes(&x[start..end], plane, &Affines::Identity)
            })),
            CpuStorage::F64(x) => CpuStorage::F64(rayon::scope(|_| {
                normalize_planes(&x[start..end], plane, &Affines::Identity)
            })),
            _ => bail!("{}: f32 or f64 expected", self.name()),
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let differentiable = differentiable_gradients();
        arg.apply_op2(
            &grad.contiguous()?,
            InstanceNormLeakyReluGrad { differentiable },
        )
        .map(Some)
    }
}

struct AdaInLeakyRelu;

impl CustomOp3 for AdaInLeakyRelu {
    fn name(&self) -> &'static str {
        "ssv-adain-leaky-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let offsets = [l1, l2, l3].map(|l| l.contiguous_offsets());
        let [Some((x0, x1)), Some((g0, g1)), Some((b0, b1))] = offsets else {
            bail!("{}: inputs must be contiguous", self.name())
        };
        let plane = l1.dims()[2..].iter().product::<usize>();
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(g), CpuStorage::F32(b)) => {
                let affines = Affines::PerPlane {
                    gamma: &g[g0..g1],
                    beta: &b[b0..b1],
                };
                CpuStorage::F32(rayon::scope(|_| {
                    normalize_planes(&x[x0..x1], plane, &affines)
                }))
            }
            (CpuStorage::F64(x), CpuStorage::F64(g), CpuStorage::F64(b)) => {
                let affines = Affines::PerPlane {
                    gamma: &g[g0..g1],
                    beta: &b[b0..b1],
                };
                CpuStorage::F64(rayon::scope(|_| {
                    normalize_planes(&x[x0..x1], plane, &affines)
                }))
            }
            _ => bail!("{}: f32 or f64 operands of one dtype expected", self.name()),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        if differentiable_gradients() {
            let grads = composed_adain_grads(x, gamma, beta, grad)?;
            return Ok((Some(grads.0), Some(grads.1), Some(grads.2)));
        }
        let packed = Tensor::stack(&[gamma, beta], 2)?;
        let dx_and_sums = x.apply_op3(
            &grad.contiguous()?,
            &packed.contiguous()?,
            AdaInLeakyReluGrad,
        )?;
        // The grad kernel returns dx followed by the (B, C, 2) sums (beta's and gamma's
        // gradients), flattened, to need one pass over the map for all three.
        let n = x.elem_count();
        let dx = dx_and_sums.narrow(0, 0, n)?.reshape(x.shape())?;
        let sums =
            dx_and_sums
                .narrow(0, n, 2 * gamma.elem_count())?
                .reshape((x.dim(0)?, x.dim(1)?, 2))?;
        let d_beta = sums.narrow(2, 0, 1)?.squeeze(2)?;
        let d_gamma = sums.narrow(2, 1, 1)?.squeeze(2)?;
        Ok((Some(dx), Some(d_gamma), Some(d_beta)))
    }
}

/// The gradients of [`adain_leaky_relu`] with respect to `(x, gamma, beta)` for the output
/// gradient `grad`, as differentiable composed ops: with `x^` the normalised map, `z = gamma x^ +
/// beta` and `g' = grad * lrelu'(z)`: `d beta = sum(g')`, `d gamma = sum(g' x^)` and `dx =
/// gamma (g' - mean(g') - x^ mean(g' x^)) / std` per plane.
fn composed_adain_grads(
    xs: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    grad: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (b, c) = (xs.dim(0)?, xs.dim(1)?);
    let flat = xs.reshape((b, c, ()))?;
    let centered = flat.broadcast_sub(&flat.mean_keepdim(D::Minus1)?)?;
    let inv_std = (centered.sqr()?.mean_keepdim(D::Minus1)? + EPS)?
        .sqrt()?
        .recip()?;
    let x_hat = centered.broadcast_mul(&inv_std)?;
    let (gamma, beta) = (gamma.unsqueeze(2)?, beta.unsqueeze(2)?);
    let z = x_hat.broadcast_mul(&gamma)?.broadcast_add(&beta)?;
    let slope = z
        .ge(0f64)?
        .to_dtype(xs.dtype())?
        .affine(1. - SLOPE, SLOPE)?
        .detach();
    let g = grad.reshape((b, c, ()))?.mul(&slope)?;
    let d_beta = g.sum(D::Minus1)?;
    let d_gamma = g.mul(&x_hat)?.sum(D::Minus1)?;
    let mean_g = g.mean_keepdim(D::Minus1)?;
    let mean_gx = g.mul(&x_hat)?.mean_keepdim(D::Minus1)?;
    let dx = g
        .broadcast_sub(&mean_g)?
        .sub(&x_hat.broadcast_mul(&mean_gx)?)?
        .broadcast_mul(&inv_std.mul(&gamma)?)?
        .reshape(xs.shape())?;
    Ok((dx, d_gamma, d_beta))
}

/// `(x, grad, [gamma, beta] (B, C, 2)) -> [dx.., (sum(g'), sum(g' x^)) per plane]` of
/// [`AdaInLeakyRelu`], flattened; not differentiable.
struct AdaInLeakyReluGrad;

impl CustomOp3 for AdaInLeakyReluGrad {
    fn name(&self) -> &'static str {
        "ssv-adain-leaky-relu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let offsets = [l1, l2, l3].map(|l| l.contiguous_offsets());
        let [Some((x0, x1)), Some((g0, g1)), Some((p0, p1))] = offsets else {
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
        fn run<T: Elem>(x: &[T], g: &[T], packed: &[T], plane: usize) -> Vec<T> {
            let (gamma, beta): (Vec<T>, Vec<T>) =
                packed.chunks_exact(2).map(|p| (p[0], p[1])).unzip();
            let affines = Affines::PerPlane {
                gamma: &gamma,
                beta: &beta,
            };
            let (mut dx, sums) = rayon::scope(|_| backward_planes(x, g, plane, &affines));
            dx.extend(sums.into_iter().flat_map(|(s1, s2)| [s1, s2]));
            dx
        }
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(g), CpuStorage::F32(p)) => {
                CpuStorage::F32(run(&x[x0..x1], &g[g0..g1], &p[p0..p1], plane))
            }
            (CpuStorage::F64(x), CpuStorage::F64(g), CpuStorage::F64(p)) => {
                CpuStorage::F64(run(&x[x0..x1], &g[g0..g1], &p[p0..p1], plane))
            }
            _ => bail!("{}: f32 or f64 operands of one dtype expected", self.name()),
        };
        let len = l1.shape().elem_count() + l3.shape().elem_count();
        Ok((out, Shape::from(len)))
    }
}

/// `(x, grad) -> dx` of [`InstanceNormLeakyRelu`], planes in parallel; not differentiable.
/// `dx` of [`instance_norm_leaky_relu`] at `x` for the output gradient `g`. Made inside
/// [`crate::double_backward::differentiable`] it can be differentiated once more (the gradient
/// penalty), by [`InstanceNormLeakyReluGradGrad`]'s fused kernel; otherwise that fails.
struct InstanceNormLeakyReluGrad {
    differentiable: bool,
}

impl CustomOp2 for InstanceNormLeakyReluGrad {
    fn name(&self) -> &'static str {
        "ssv-instance-norm-leaky-relu-grad"
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        u: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        if !self.differentiable {
            bail!(
                "{}: made outside ssv_core::double_backward::differentiable, it cannot be differentiated",
                self.name()
            )
        }
        let n = x.elem_count();
        let both = x.apply_op3(g, &u.contiguous()?, InstanceNormLeakyReluGradGrad)?;
        let dx = both.narrow(0, 0, n)?.reshape(x.shape())?;
        let dg = both.narrow(0, n, n)?.reshape(x.shape())?;
        Ok((Some(dx), Some(dg)))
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
                backward_planes(&x[a0..a1], &g[b0..b1], plane, &Affines::Identity).0
            })),
            (CpuStorage::F64(x), CpuStorage::F64(g)) => CpuStorage::F64(rayon::scope(|_| {
                backward_planes(&x[a0..a1], &g[b0..b1], plane, &Affines::Identity).0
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

/// The second derivatives of [`instance_norm_leaky_relu`]: for `dx = J(x) (s * g)` (J the
/// instance norm's symmetric Jacobian, `s` the leaky ReLU's slopes) and an upstream gradient
/// `u` of `dx`, the gradients of `<u, dx>` to `g`, `s * J u`, and to `x`,
/// `x^ (Q / n - P) / (n sigma^2) - (<x^, h> J u + <u, x^> J h) / (n sigma)` per plane of n
/// values, with `h = s * g`, `P = <u, h> - n mean(u) mean(h)` and `Q = <u, x^> <x^, h>`
/// (the slopes are piecewise constant). Returns both, flattened and concatenated. Not
/// differentiable again.
struct InstanceNormLeakyReluGradGrad;

impl CustomOp3 for InstanceNormLeakyReluGradGrad {
    fn name(&self) -> &'static str {
        "ssv-instance-norm-leaky-relu-grad-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let offsets = [l1, l2, l3].map(|l| l.contiguous_offsets());
        let [Some((x0, x1)), Some((g0, g1)), Some((u0, u1))] = offsets else {
            bail!("{}: inputs must be contiguous", self.name())
        };
        if l1.dims() != l2.dims() || l1.dims() != l3.dims() {
            bail!(
                "{}: shapes {:?}, {:?} and {:?}",
                self.name(),
                l1.dims(),
                l2.dims(),
                l3.dims()
            )
        }
        let plane = l1.dims()[2..].iter().product::<usize>();
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(g), CpuStorage::F32(u)) => {
                CpuStorage::F32(rayon::scope(|_| {
                    second_order_planes(&x[x0..x1], &g[g0..g1], &u[u0..u1], plane)
                }))
            }
            (CpuStorage::F64(x), CpuStorage::F64(g), CpuStorage::F64(u)) => {
                CpuStorage::F64(rayon::scope(|_| {
                    second_order_planes(&x[x0..x1], &g[g0..g1], &u[u0..u1], plane)
                }))
            }
            _ => bail!("{}: f32 or f64 operands of one dtype expected", self.name()),
        };
        Ok((out, (2 * l1.shape().elem_count()).into()))
    }
}

/// [`InstanceNormLeakyReluGradGrad`]'s kernel: `[d/dx; d/dg]`, planes in parallel, sums in f64.
fn second_order_planes<T: WithDType>(x: &[T], g: &[T], u: &[T], plane: usize) -> Vec<T> {
    let n = x.len();
    let mut out = vec![T::zero(); 2 * n];
    if plane == 0 {
        return out;
    }
    let (dx, dg) = out.split_at_mut(n);
    let inv_n = 1.0 / plane as f64;
    dx.par_chunks_mut(plane)
        .zip(dg.par_chunks_mut(plane))
        .zip(
            x.par_chunks(plane)
                .zip(g.par_chunks(plane))
                .zip(u.par_chunks(plane)),
        )
        .for_each(|((dx, dg), ((x, g), u))| {
            let mean = x.iter().map(|v| v.to_f64()).sum::<f64>() * inv_n;
            let var = x.iter().map(|v| (v.to_f64() - mean).powi(2)).sum::<f64>() * inv_n;
            let sigma = (var + EPS).sqrt();
            let x_hat = |i: usize| (x[i].to_f64() - mean) / sigma;
            let slope = |xh: f64| if xh > 0.0 { 1.0 } else { SLOPE };
            let (mut sh, mut sxh, mut su, mut sxu, mut suh) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for i in 0..plane {
                let xh = x_hat(i);
                let (h, ui) = (slope(xh) * g[i].to_f64(), u[i].to_f64());
                sh += h;
                sxh += xh * h;
                su += ui;
                sxu += xh * ui;
                suh += ui * h;
            }
            let p = suh - su * sh * inv_n;
            let q = sxu * sxh;
            let scale = (q * inv_n - p) * inv_n / (sigma * sigma);
            for i in 0..plane {
                let xh = x_hat(i);
                let s = slope(xh);
                let (h, ui) = (s * g[i].to_f64(), u[i].to_f64());
                // (J v)_i = (v_i - mean(v) - x^_i <x^, v> / n) / sigma
                let ju = (ui - su * inv_n - xh * sxu * inv_n) / sigma;
                let jh = (h - sh * inv_n - xh * sxh * inv_n) / sigma;
                dg[i] = T::from_f64(s * ju);
                dx[i] = T::from_f64(xh * scale - (sxh * ju + sxu * jh) * inv_n / sigma);
            }
        });
    out
}

/// The per-plane affine map applied after normalising: none (instance norm), or AdaIN's
/// `gamma * x^ + beta` with one (gamma, beta) per (b, c) plane.
enum Affines<'a, T> {
    Identity,
    PerPlane { gamma: &'a [T], beta: &'a [T] },
}

impl<T: WithDType> Affines<'_, T> {
    fn of(&self, plane: usize) -> (T, T) {
        match self {
            Affines::Identity => (T::from_f64(1.), T::from_f64(0.)),
            Affines::PerPlane { gamma, beta } => (gamma[plane], beta[plane]),
        }
    }
}

/// `dx` of every plane, and per plane `(sum(g'), sum(g' x^))` with `g' = grad * lrelu'(z)`:
/// the gradients of AdaIN's beta and gamma.
fn backward_planes<T: Elem>(
    x: &[T],
    g: &[T],
    plane: usize,
    affines: &Affines<T>,
) -> (Vec<T>, Vec<(T, T)>) {
    let mut dx = Vec::with_capacity(x.len());
    let mut sums = vec![(T::zero(), T::zero()); x.len().checked_div(plane).unwrap_or(0)];
    if let Some(grain) = 4096usize.checked_div(plane) {
        dx.spare_capacity_mut()[..x.len()]
            .par_chunks_mut(plane)
            .zip(x.par_chunks(plane).zip(g.par_chunks(plane)))
            .zip(sums.par_iter_mut())
            .enumerate()
            .with_min_len(grain.max(1))
            .for_each(|(i, ((dx, (x, g)), sums))| {
                *sums = backward_plane(x, g, dx, affines.of(i));
            });
    }
    // SAFETY: as in `normalize_planes`: `backward_plane` writes every output of its plane.
    unsafe { dx.set_len(x.len()) };
    (dx, sums)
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

/// `dx = gamma (g' - mean(g') - x^ mean(g' x^)) / std` for one plane (see
/// [`composed_backward`]); returns `(sum(g'), sum(g' x^))`.
fn backward_plane<T: Elem>(x: &[T], g: &[T], dx: &mut [MaybeUninit<T>], affine: (T, T)) -> (T, T) {
    let stats = plane_stats(x);
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has the feature `backward_avx512` is compiled for.
        return unsafe { backward_avx512(x, g, dx, stats, affine) };
    }
    backward_apply(x, g, dx, stats, affine)
}

/// Lanes of independent partial sums, so that the compiler can vectorise the reductions
/// (it may not reassociate one running float sum).
const LANES: usize = 16;

#[inline(always)]
fn backward_apply<T: WithDType>(
    x: &[T],
    g: &[T],
    dx: &mut [MaybeUninit<T>],
    (mean, inv_std): (T, T),
    (gamma, beta): (T, T),
) -> (T, T) {
    let (zero, slope) = (T::from_f64(0.), T::from_f64(SLOPE));
    let gated = |x: T, g: T| {
        let v = (x - mean) * inv_std;
        (
            v,
            if gamma * v + beta < zero {
                g * slope
            } else {
                g
            },
        )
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
    let (s1, s2) = (sum(s1), sum(s2));
    let (m1, m2, scale) = (s1 / n, s2 / n, gamma * inv_std);
    for ((dx, &x), &g) in dx.iter_mut().zip(x).zip(g) {
        let (v, gz) = gated(x, g);
        dx.write((gz - m1 - v * m2) * scale);
    }
    (s1, s2)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn backward_avx512<T: WithDType>(
    x: &[T],
    g: &[T],
    dx: &mut [MaybeUninit<T>],
    stats: (T, T),
    affine: (T, T),
) -> (T, T) {
    backward_apply(x, g, dx, stats, affine)
}

fn normalize_planes<T: Elem>(x: &[T], plane: usize, affines: &Affines<T>) -> Vec<T> {
    let mut y = Vec::with_capacity(x.len());
    // Small planes (the 4x4 and 8x8 stages) are grouped so a task is worth scheduling.
    if let Some(grain) = 4096usize.checked_div(plane) {
        y.spare_capacity_mut()[..x.len()]
            .par_chunks_mut(plane)
            .zip(x.par_chunks(plane))
            .enumerate()
            .with_min_len(grain.max(1))
            .for_each(|(i, (y, x))| normalize_plane(x, y, affines.of(i)));
    }
    // SAFETY: `x` is a whole number of planes (B * C of them; none when a dimension is 0) and
    // `normalize_plane` writes every output of its plane.
    unsafe { y.set_len(x.len()) };
    y
}

/// Normalises one (b, c) plane, applies its affine map and the leaky ReLU, writing all of `y`.
fn normalize_plane<T: Elem>(x: &[T], y: &mut [MaybeUninit<T>], affine: (T, T)) {
    let stats = plane_stats(x);
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has the feature `apply_avx512` is compiled for.
        return unsafe { apply_avx512(x, y, stats, affine) };
    }
    apply(x, y, stats, affine)
}

/// `y = leaky_relu(gamma (x - mean) inv_std + beta)`; a map, which the compiler vectorises by
/// itself.
#[inline(always)]
fn apply<T: WithDType>(
    x: &[T],
    y: &mut [MaybeUninit<T>],
    (mean, inv_std): (T, T),
    (gamma, beta): (T, T),
) {
    let (zero, slope) = (T::from_f64(0.), T::from_f64(SLOPE));
    let scale = gamma * inv_std;
    for (y, &x) in y.iter_mut().zip(x) {
        let v = (x - mean) * scale + beta;
        y.write(if v < zero { v * slope } else { v });
    }
}

/// [`apply`] compiled for AVX-512: the crate is built for baseline x86-64 (SSE2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn apply_avx512<T: WithDType>(x: &[T], y: &mut [MaybeUninit<T>], stats: (T, T), affine: (T, T)) {
    apply(x, y, stats, affine)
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
mod tests;
