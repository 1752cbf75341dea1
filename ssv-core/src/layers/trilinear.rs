//! Trilinear x2 upsampling of 3D volumes, between the styled 3D blocks of S (supplementary
//! Table 5; docs/method.md, "Networks"): PyTorch `F.interpolate(scale_factor=2, mode="trilinear",
//! align_corners=False)`.
//!
//! With align_corners = false, output index i reads the source position (i + 0.5) / 2 - 0.5,
//! clamped at 0 (and its upper neighbour at n - 1). For a factor of 2 that is a fixed two-tap
//! stencil along each axis,
//!
//! `out[2j] = 0.75 x[j] + 0.25 x[max(j - 1, 0)]`,
//! `out[2j + 1] = 0.75 x[j] + 0.25 x[min(j + 1, n - 1)]`,
//!
//! and trilinear interpolation is that stencil applied along W, H and D in turn. candle's own
//! upsampling ops have no backward, so on the CPU the whole upsampling is one custom op that
//! runs the three stencils plane by plane (the intermediates stay in cache), and its backward is
//! the transposed op, the adjoint stencils in reverse order (and vice versa): the gradient costs
//! about what the forward does and is itself differentiable. Other devices compose the same
//! stencils from candle ops.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

const NEAR: f64 = 0.75;
const FAR: f64 = 0.25;

/// (B, C, D, H, W) -> (B, C, 2D, 2H, 2W), differentiable w.r.t. `xs`.
pub fn upsample2x(xs: &Tensor) -> Result<Tensor> {
    check(xs)?;
    if xs.device().is_cpu() {
        Upsample2x { transposed: false }.apply(xs)
    } else {
        upsample2x_with_ops(xs)
    }
}

/// [`upsample2x`] composed from candle ops (differentiable to any order, any device); what
/// [`upsample2x`] runs off the CPU, where the custom op has no kernel.
pub fn upsample2x_with_ops(xs: &Tensor) -> Result<Tensor> {
    check(xs)?;
    [4, 3, 2]
        .into_iter()
        .try_fold(xs.clone(), |t, axis| upsample_axis_ops(&t, axis))
}

fn check(xs: &Tensor) -> Result<()> {
    let (b, c, d, h, w) = xs.dims5()?;
    if [b, c, d, h, w].contains(&0) {
        bail!("trilinear upsample2x: empty volume {:?}", xs.dims());
    }
    Ok(())
}

/// The stencil along one axis from differentiable candle ops (any device).
fn upsample_axis_ops(xs: &Tensor, axis: usize) -> Result<Tensor> {
    let n = xs.dim(axis)?;
    let (prev, next) = if n == 1 {
        (xs.clone(), xs.clone())
    } else {
        let (first, last) = (xs.narrow(axis, 0, 1)?, xs.narrow(axis, n - 1, 1)?);
        (
            Tensor::cat(&[&first, &xs.narrow(axis, 0, n - 1)?], axis)?,
            Tensor::cat(&[&xs.narrow(axis, 1, n - 1)?, &last], axis)?,
        )
    };
    let near = (xs * NEAR)?;
    let even = (&near + (prev * FAR)?)?;
    let odd = (near + (next * FAR)?)?;
    let mut dims = xs.dims().to_vec();
    dims[axis] *= 2;
    Tensor::stack(&[even, odd], axis + 1)?.reshape(dims)
}

/// The stencil along the middle axis of `src` (outer, n, inner) into `dst` (outer, 2n, inner).
fn stencil<T: WithDType>(src: &[T], dst: &mut [T], n: usize, inner: usize) {
    let (near, far) = (T::from_f64(NEAR), T::from_f64(FAR));
    let pairs = src
        .chunks_exact(n * inner)
        .zip(dst.chunks_exact_mut(2 * n * inner));
    for (src, dst) in pairs {
        let row = |k: usize| &src[k * inner..(k + 1) * inner];
        for j in 0..n {
            let (even, odd) = dst[2 * j * inner..(2 * j + 2) * inner].split_at_mut(inner);
            let (here, prev, next) = (row(j), row(j.saturating_sub(1)), row((j + 1).min(n - 1)));
            for i in 0..inner {
                even[i] = near * here[i] + far * prev[i];
                odd[i] = near * here[i] + far * next[i];
            }
        }
    }
}

/// The adjoint of [`stencil`]: `src` (outer, 2n, inner) into `dst` (outer, n, inner), every
/// output scattered back to the two sources it was read from.
fn stencil_adjoint<T: WithDType>(src: &[T], dst: &mut [T], n: usize, inner: usize) {
    let (near, far) = (T::from_f64(NEAR), T::from_f64(FAR));
    dst.fill(T::zero());
    let pairs = src
        .chunks_exact(2 * n * inner)
        .zip(dst.chunks_exact_mut(n * inner));
    for (src, dst) in pairs {
        for j in 0..n {
            let (even, odd) = src[2 * j * inner..(2 * j + 2) * inner].split_at(inner);
            let (here, prev, next) = (j, j.saturating_sub(1), (j + 1).min(n - 1));
            for i in 0..inner {
                dst[here * inner + i] += near * (even[i] + odd[i]);
                dst[prev * inner + i] += far * even[i];
                dst[next * inner + i] += far * odd[i];
            }
        }
    }
}

/// The whole x2 upsampling (B, C, D, H, W) -> (B, C, 2D, 2H, 2W) or, `transposed`, its adjoint.
#[derive(Debug, Clone, Copy)]
struct Upsample2x {
    transposed: bool,
}

impl Upsample2x {
    fn apply(self, xs: &Tensor) -> Result<Tensor> {
        xs.contiguous()?.apply_op1(self)
    }

    /// Runs every (D, H, W) channel plane through the three stencils, W first: its inner loop
    /// is the least vectorisable, so it gets the least data (and, adjoint, the reverse order).
    fn run<T: WithDType>(&self, src: &[T], (d, h, w): (usize, usize, usize)) -> Vec<T> {
        let (small, large) = (d * h * w, 8 * d * h * w);
        let scratch = || (vec![T::zero(); 2 * small], vec![T::zero(); 4 * small]);
        if !self.transposed {
            let mut dst = vec![T::zero(); src.len() * 8];
            let planes = dst.par_chunks_mut(large).zip(src.par_chunks(small));
            planes.for_each_init(scratch, |(a, b), (dst, src)| {
                stencil(src, a, w, 1);
                stencil(a, b, h, 2 * w);
                stencil(b, dst, d, 4 * h * w);
            });
            dst
        } else {
            let mut dst = vec![T::zero(); src.len() / 8];
            let planes = dst.par_chunks_mut(small).zip(src.par_chunks(large));
            planes.for_each_init(scratch, |(a, b), (dst, src)| {
                stencil_adjoint(src, b, d, 4 * h * w);
                stencil_adjoint(b, a, h, 2 * w);
                stencil_adjoint(a, dst, w, 1);
            });
            dst
        }
    }
}

impl CustomOp1 for Upsample2x {
    fn name(&self) -> &'static str {
        "trilinear-upsample2x"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            bail!("trilinear upsample2x: input must be contiguous");
        };
        let (b, c, d, h, w) = layout.shape().dims5()?;
        let (small, out) = if self.transposed {
            if d % 2 != 0 || h % 2 != 0 || w % 2 != 0 {
                bail!("trilinear upsample2x adjoint: odd size {:?}", layout.dims());
            }
            ((d / 2, h / 2, w / 2), (b, c, d / 2, h / 2, w / 2))
        } else {
            ((d, h, w), (b, c, 2 * d, 2 * h, 2 * w))
        };
        let out_storage = match storage {
            CpuStorage::F32(v) => CpuStorage::F32(self.run(&v[start..end], small)),
            CpuStorage::F64(v) => CpuStorage::F64(self.run(&v[start..end], small)),
            CpuStorage::F16(v) => CpuStorage::F16(self.run(&v[start..end], small)),
            CpuStorage::BF16(v) => CpuStorage::BF16(self.run(&v[start..end], small)),
            s => bail!("trilinear upsample2x: unsupported dtype {:?}", s.dtype()),
        };
        Ok((out_storage, Shape::from(out)))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let adjoint = Self {
            transposed: !self.transposed,
        };
        Ok(Some(adjoint.apply(grad)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn tensor(shape: &[usize], seed: f64) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7548 + seed).sin()).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn to_vec(t: &Tensor) -> Vec<f64> {
        t.flatten_all().unwrap().to_vec1::<f64>().unwrap()
    }

    /// PyTorch's align_corners = false source taps for one output index: (i0, i1, weight of i1).
    fn source(i: usize, n: usize) -> (usize, usize, f64) {
        let src = ((i as f64 + 0.5) / 2.0 - 0.5).max(0.0);
        let i0 = src.floor() as usize;
        (i0, (i0 + 1).min(n - 1), src - i0 as f64)
    }

    fn naive_upsample(x: &Tensor) -> Vec<f64> {
        let (b, c, d, h, w) = x.dims5().unwrap();
        let xv = to_vec(x);
        let at = |bc: usize, z: usize, y: usize, x: usize| xv[((bc * d + z) * h + y) * w + x];
        let mut out = Vec::new();
        for bc in 0..b * c {
            for oz in 0..2 * d {
                for oy in 0..2 * h {
                    for ox in 0..2 * w {
                        let (z0, z1, lz) = source(oz, d);
                        let (y0, y1, ly) = source(oy, h);
                        let (x0, x1, lx) = source(ox, w);
                        let mut v = 0.0;
                        for (z, wz) in [(z0, 1.0 - lz), (z1, lz)] {
                            for (y, wy) in [(y0, 1.0 - ly), (y1, ly)] {
                                for (x, wx) in [(x0, 1.0 - lx), (x1, lx)] {
                                    v += wz * wy * wx * at(bc, z, y, x);
                                }
                            }
                        }
                        out.push(v);
                    }
                }
            }
        }
        out
    }

    fn assert_close(got: &[f64], want: &[f64], tol: f64) {
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol * w.abs().max(1.0),
                "entry {i}: got {g}, want {w}"
            );
        }
    }

    #[test]
    fn hand_computed_row() {
        let x = Tensor::new(&[0f64, 4., 8.], &Device::Cpu)
            .unwrap()
            .reshape((1, 1, 1, 1, 3))
            .unwrap();
        let y = upsample2x(&x).unwrap();
        assert_eq!(y.dims(), &[1, 1, 2, 2, 6]);
        let row = [0., 1., 3., 5., 7., 8.];
        assert_eq!(to_vec(&y), row.repeat(4));
    }

    #[test]
    fn matches_pytorch_formula_with_edges() {
        // Length-1 and length-2 axes exercise both clamps at once.
        for shape in [[2, 3, 3, 4, 5], [1, 2, 1, 2, 3], [1, 1, 1, 1, 1]] {
            let x = tensor(&shape, 0.4);
            let want = naive_upsample(&x);
            assert_close(&to_vec(&upsample2x(&x).unwrap()), &want, 1e-14);
            assert_close(&to_vec(&upsample2x_with_ops(&x).unwrap()), &want, 1e-14);
            let x32 = x.to_dtype(candle_core::DType::F32).unwrap();
            let got32 = upsample2x(&x32)
                .unwrap()
                .to_dtype(candle_core::DType::F64)
                .unwrap();
            assert_close(&to_vec(&got32), &want, 1e-6);
        }
    }

    #[test]
    fn accepts_strided_input() {
        let x = tensor(&[2, 3, 4, 3, 2], 1.3);
        let strided = x.permute((0, 1, 4, 3, 2)).unwrap();
        let want = naive_upsample(&strided.contiguous().unwrap());
        assert_close(&to_vec(&upsample2x(&strided).unwrap()), &want, 1e-14);
    }

    /// Gradient of `loss(x)` by central differences in f64.
    fn numeric_grad(loss: impl Fn(&Tensor) -> f64, at: &Tensor) -> Vec<f64> {
        let base = to_vec(at);
        let eps = 1e-5;
        let eval = |v: &[f64]| loss(&Tensor::from_slice(v, at.shape(), &Device::Cpu).unwrap());
        (0..base.len())
            .map(|i| {
                let mut v = base.clone();
                v[i] += eps;
                let up = eval(&v);
                v[i] -= 2.0 * eps;
                (up - eval(&v)) / (2.0 * eps)
            })
            .collect()
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let x = Var::from_tensor(&tensor(&[1, 2, 3, 2, 4], 0.1)).unwrap();
        let g = tensor(&[1, 2, 6, 4, 8], 2.9);
        let loss = |up: &dyn Fn(&Tensor) -> Result<Tensor>, t: &Tensor| {
            (up(t).unwrap() * &g).unwrap().sum_all().unwrap()
        };
        for up in [
            &upsample2x as &dyn Fn(&Tensor) -> Result<Tensor>,
            &upsample2x_with_ops,
        ] {
            let grads = loss(up, &x).backward().unwrap();
            let want = numeric_grad(|t| loss(up, t).to_scalar::<f64>().unwrap(), &x);
            assert_close(&to_vec(grads.get(&x).unwrap()), &want, 1e-8);
        }
    }

    #[test]
    fn gradient_is_differentiable() {
        // A gradient-penalty-shaped objective: ||d/dx sum(g * up(x)^2)||^2 needs the backward of
        // the backward, i.e. the forward stencil again.
        let x = Var::from_tensor(&tensor(&[1, 1, 2, 3, 2], 0.6)).unwrap();
        let g = tensor(&[1, 1, 4, 6, 4], 1.7);
        let penalty = |t: &Tensor| {
            let inner = (upsample2x(t).unwrap().sqr().unwrap() * &g)
                .unwrap()
                .sum_all()
                .unwrap();
            let grad = inner.backward().unwrap().get(t).unwrap().clone();
            grad.sqr().unwrap().sum_all().unwrap()
        };
        let grads = penalty(x.as_tensor()).backward().unwrap();
        let want = numeric_grad(
            |t| {
                let t = Var::from_tensor(t).unwrap();
                penalty(t.as_tensor()).to_scalar::<f64>().unwrap()
            },
            &x,
        );
        assert_close(&to_vec(grads.get(&x).unwrap()), &want, 1e-7);
    }

    #[test]
    fn rejects_bad_input() {
        assert!(upsample2x(&tensor(&[1, 2, 3, 4], 0.0)).is_err(), "4D input");
        assert!(upsample2x(
            &Tensor::zeros((1, 2, 0, 3, 3), candle_core::DType::F32, &Device::Cpu).unwrap()
        )
        .is_err());
        assert!(upsample2x(
            &Tensor::zeros((1, 1, 2, 2, 2), candle_core::DType::U32, &Device::Cpu).unwrap()
        )
        .is_err());
    }
}
