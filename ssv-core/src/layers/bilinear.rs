//! Bilinear x2 upsampling and x0.5 downsampling of 2D maps, align_corners = false
//! (docs/method.md, "Networks": S's 2D blocks upsample, V's blocks downsample).
//!
//! Both are separable linear maps: a sparse 1D resampling matrix applied along H and along W.
//! On the CPU they run as one custom op whose backward is the same op with the transposed
//! matrices, so they are differentiable to any order (V sits inside the WGAN-GP double
//! backward) at one pass over the data each way; on other devices and dtypes the same matrices
//! are applied with two matmuls.

use std::sync::Arc;

use candle_core::{
    backend::BackendStorage, bail, CpuStorage, CustomOp1, DType, Device, Layout, Result, Shape,
    Tensor, WithDType,
};
use rayon::prelude::*;

/// (B, C, H, W) -> (B, C, 2H, 2W), PyTorch `interpolate(scale_factor=2, mode="bilinear")`.
pub fn upsample2x(xs: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = xs.dims4()?;
    if h == 0 || w == 0 {
        bail!("upsample2x: empty map {:?}", xs.shape())
    }
    Separable::new(Resampling::upsample2x(h), Resampling::upsample2x(w)).apply(xs)
}

/// (B, C, H, W) -> (B, C, H/2, W/2); bilinear x0.5 with align_corners = false is 2x2 average pooling.
pub fn downsample2x(xs: &Tensor) -> Result<Tensor> {
    let (_, _, h, w) = xs.dims4()?;
    if h == 0 || w == 0 || h % 2 != 0 || w % 2 != 0 {
        bail!(
            "downsample2x: needs even, non-zero H and W, got {:?}",
            xs.shape()
        )
    }
    Separable::new(Resampling::average2x(h / 2), Resampling::average2x(w / 2)).apply(xs)
}

/// A sparse 1D linear map `y = M x` from `n_in` to `n_out` samples, stored by rows: output `o`
/// is the weighted sum `taps[start[o]..start[o + 1]]` of inputs.
#[derive(Debug, Clone, PartialEq)]
struct Resampling {
    n_in: usize,
    start: Vec<usize>,
    taps: Vec<(usize, f64)>,
}

impl Resampling {
    fn from_rows(n_in: usize, rows: impl IntoIterator<Item = Vec<(usize, f64)>>) -> Self {
        let (mut start, mut taps) = (vec![0], Vec::new());
        for row in rows {
            taps.extend(row.into_iter().filter(|&(_, w)| w != 0.0));
            start.push(taps.len());
        }
        Self { n_in, start, taps }
    }

    fn n_out(&self) -> usize {
        self.start.len() - 1
    }

    fn row(&self, o: usize) -> &[(usize, f64)] {
        &self.taps[self.start[o]..self.start[o + 1]]
    }

    /// PyTorch's bilinear x2 (align_corners = false): output `o` samples the input at
    /// `(o + 0.5) / 2 - 0.5`, clamped to the first and last sample.
    fn upsample2x(n: usize) -> Self {
        let rows = (0..2 * n).map(|o| {
            let src = ((o as f64 + 0.5) / 2.0 - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(n - 1);
            let i1 = (i0 + 1).min(n - 1);
            let frac = src - i0 as f64;
            if i0 == i1 {
                vec![(i0, 1.0)]
            } else {
                vec![(i0, 1.0 - frac), (i1, frac)]
            }
        });
        Self::from_rows(n, rows)
    }

    /// Mean of sample pairs, `2 n_out -> n_out` (bilinear x0.5 samples at `2 o + 0.5`).
    fn average2x(n_out: usize) -> Self {
        Self::from_rows(
            2 * n_out,
            (0..n_out).map(|o| vec![(2 * o, 0.5), (2 * o + 1, 0.5)]),
        )
    }

    fn transpose(&self) -> Self {
        let mut rows = vec![Vec::new(); self.n_in];
        for o in 0..self.n_out() {
            for &(i, w) in self.row(o) {
                rows[i].push((o, w));
            }
        }
        Self::from_rows(self.n_out(), rows)
    }

    /// The dense (n_out, n_in) matrix.
    fn dense(&self, dtype: DType, device: &Device) -> Result<Tensor> {
        let mut m = vec![0.0; self.n_out() * self.n_in];
        for o in 0..self.n_out() {
            for &(i, w) in self.row(o) {
                m[o * self.n_in + i] += w;
            }
        }
        Tensor::from_vec(m, (self.n_out(), self.n_in), device)?.to_dtype(dtype)
    }
}

/// `rows` along H and `cols` along W of a (B, C, H, W) map.
#[derive(Debug, Clone)]
struct Separable {
    rows: Arc<Resampling>,
    cols: Arc<Resampling>,
}

impl Separable {
    fn new(rows: Resampling, cols: Resampling) -> Self {
        Self {
            rows: Arc::new(rows),
            cols: Arc::new(cols),
        }
    }

    /// The adjoint map, which is also the backward pass.
    fn transpose(&self) -> Self {
        Self::new(self.rows.transpose(), self.cols.transpose())
    }

    fn apply(&self, xs: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = xs.dims4()?;
        if h != self.rows.n_in || w != self.cols.n_in {
            bail!(
                "{}: expected (B, C, {}, {}), got {:?}",
                self.name(),
                self.rows.n_in,
                self.cols.n_in,
                xs.shape()
            )
        }
        if xs.device().is_cpu() && matches!(xs.dtype(), DType::F32 | DType::F64) {
            xs.contiguous()?.apply_op1(self.clone())
        } else {
            self.apply_dense(xs)
        }
    }

    /// The same map from differentiable matmuls, for devices without the custom op.
    fn apply_dense(&self, xs: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = xs.dims4()?;
        let (h_out, w_out) = (self.rows.n_out(), self.cols.n_out());
        let cols = self.cols.dense(xs.dtype(), xs.device())?.t()?;
        let rows = self.rows.dense(xs.dtype(), xs.device())?;
        let along_w = xs.reshape((b * c * h, w))?.matmul(&cols)?;
        rows.broadcast_matmul(&along_w.reshape((b * c, h, w_out))?)?
            .reshape((b, c, h_out, w_out))
    }

    /// Per (b, c) plane, one pass along each axis through a scratch plane. The pass along H
    /// combines whole rows (contiguous, vectorisable axpys); the pass along W gathers, so it
    /// runs on whichever intermediate map is smaller.
    fn kernel<T: WithDType>(&self, src: &[T], planes: usize) -> Vec<T> {
        let (h_in, w_in) = (self.rows.n_in, self.cols.n_in);
        let (h_out, w_out) = (self.rows.n_out(), self.cols.n_out());
        let mut dst = vec![T::zero(); planes * h_out * w_out];
        if dst.is_empty() {
            return dst;
        }
        let (rows, cols) = (TypedTaps::new(&self.rows), TypedTaps::new(&self.cols));
        let h_first = h_out < h_in;
        let scratch_len = if h_first { h_out * w_in } else { h_in * w_out };
        dst.par_chunks_mut(h_out * w_out)
            .zip(src.par_chunks(h_in * w_in))
            .for_each_init(
                || vec![T::zero(); scratch_len],
                |scratch, (out, plane)| {
                    if h_first {
                        rows.combine_rows(plane, scratch, w_in);
                        cols.resample_rows(scratch, w_in, out, w_out);
                    } else {
                        cols.resample_rows(plane, w_in, scratch, w_out);
                        rows.combine_rows(scratch, out, w_out);
                    }
                },
            );
        dst
    }
}

/// A [`Resampling`]'s taps with weights in the kernel's dtype.
struct TypedTaps<'a, T> {
    start: &'a [usize],
    taps: Vec<(usize, T)>,
}

impl<'a, T: WithDType> TypedTaps<'a, T> {
    fn new(r: &'a Resampling) -> Self {
        let taps = r.taps.iter().map(|&(i, w)| (i, T::from_f64(w))).collect();
        Self {
            start: &r.start,
            taps,
        }
    }

    fn row(&self, o: usize) -> &[(usize, T)] {
        &self.taps[self.start[o]..self.start[o + 1]]
    }

    /// Applies the map along each row: `src` rows of `w_in` to `dst` rows of `w_out`.
    fn resample_rows(&self, src: &[T], w_in: usize, dst: &mut [T], w_out: usize) {
        for (src_row, dst_row) in src.chunks_exact(w_in).zip(dst.chunks_exact_mut(w_out)) {
            for (o, d) in dst_row.iter_mut().enumerate() {
                *d = self
                    .row(o)
                    .iter()
                    .fold(T::zero(), |acc, &(i, w)| acc + src_row[i] * w);
            }
        }
    }

    /// Applies the map across rows of length `n`: output row `o` is the weighted sum of input
    /// rows.
    fn combine_rows(&self, src: &[T], dst: &mut [T], n: usize) {
        for (o, dst_row) in dst.chunks_exact_mut(n).enumerate() {
            dst_row.fill(T::zero());
            for &(i, w) in self.row(o) {
                for (d, &s) in dst_row.iter_mut().zip(&src[i * n..(i + 1) * n]) {
                    *d += s * w;
                }
            }
        }
    }
}

impl CustomOp1 for Separable {
    fn name(&self) -> &'static str {
        "bilinear-resample-2d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, _, _) = layout.shape().dims4()?;
        let Some((start, end)) = layout.contiguous_offsets() else {
            bail!("{}: input must be contiguous", self.name())
        };
        let out = match storage {
            CpuStorage::F32(xs) => CpuStorage::F32(self.kernel(&xs[start..end], b * c)),
            CpuStorage::F64(xs) => CpuStorage::F64(self.kernel(&xs[start..end], b * c)),
            other => bail!("{}: unsupported dtype {:?}", self.name(), other.dtype()),
        };
        Ok((
            out,
            Shape::from((b, c, self.rows.n_out(), self.cols.n_out())),
        ))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        // `apply` records the adjoint op too, so this gradient is itself differentiable.
        self.transpose().apply(grad_res).map(Some)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    const DEV: Device = Device::Cpu;

    /// Deterministic uniform samples in `[-1, 1)` (splitmix64), so failures reproduce.
    fn uniform(shape: &[usize], seed: u64) -> Result<Tensor> {
        let mut state = seed;
        let n = shape.iter().product();
        let data: Vec<f64> = (0..n)
            .map(|_| {
                state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                z ^= z >> 31;
                2.0 * (z >> 11) as f64 / (1u64 << 53) as f64 - 1.0
            })
            .collect();
        Tensor::from_vec(data, shape, &DEV)
    }

    /// PyTorch's `upsample_bilinear2d` (align_corners = false, scale = in / out) in f64 loops.
    fn naive_bilinear(xs: &Tensor, oh: usize, ow: usize) -> Result<Vec<f64>> {
        let (b, c, h, w) = xs.dims4()?;
        let x = xs.flatten_all()?.to_vec1::<f64>()?;
        let source = |o: usize, n_in: usize, n_out: usize| {
            let src = ((n_in as f64 / n_out as f64) * (o as f64 + 0.5) - 0.5).max(0.0);
            let i0 = src as usize;
            let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
            (i0, i1, src - i0 as f64)
        };
        let mut out = Vec::with_capacity(b * c * oh * ow);
        for p in 0..b * c {
            let at = |y: usize, x_: usize| x[p * h * w + y * w + x_];
            for oy in 0..oh {
                let (y0, y1, ly) = source(oy, h, oh);
                for ox in 0..ow {
                    let (x0, x1, lx) = source(ox, w, ow);
                    let top = (1.0 - lx) * at(y0, x0) + lx * at(y0, x1);
                    let bottom = (1.0 - lx) * at(y1, x0) + lx * at(y1, x1);
                    out.push((1.0 - ly) * top + ly * bottom);
                }
            }
        }
        Ok(out)
    }

    fn max_abs_diff(a: &Tensor, b: &[f64]) -> Result<f64> {
        let a = a.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
        assert_eq!(a.len(), b.len());
        Ok(a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max))
    }

    /// Autograd gradient of the scalar `f` at `x` against central differences (all f64).
    fn check_gradient(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Tensor, tol: f64) -> Result<()> {
        let var = Var::from_tensor(x)?;
        let grads = f(var.as_tensor())?.backward()?;
        let analytic = grads
            .get(var.as_tensor())
            .expect("no gradient")
            .flatten_all()?;
        let analytic = analytic.to_vec1::<f64>()?;
        let x0 = x.flatten_all()?.to_vec1::<f64>()?;
        let eval = |i: usize, h: f64| -> Result<f64> {
            let mut xs = x0.clone();
            xs[i] += h;
            f(&Tensor::from_vec(xs, x.shape(), x.device())?)?.to_scalar::<f64>()
        };
        let h = 1e-5;
        for (i, g) in analytic.iter().enumerate() {
            let numeric = (eval(i, h)? - eval(i, -h)?) / (2.0 * h);
            let tol = tol * (1.0 + g.abs().max(numeric.abs()));
            assert!(
                (g - numeric).abs() <= tol,
                "d/dx[{i}]: autograd {g}, finite differences {numeric}"
            );
        }
        Ok(())
    }

    /// `x -> sum(v * d/dx sum(u * op(x)^2))`: differentiating it runs the backward op backward.
    fn gradient_probe<'a>(
        op: fn(&Tensor) -> Result<Tensor>,
        u: &'a Tensor,
        v: &'a Tensor,
    ) -> impl Fn(&Tensor) -> Result<Tensor> + 'a {
        move |x| {
            let x = Var::from_tensor(x)?;
            let grads = (op(x.as_tensor())?.sqr()? * u)?.sum_all()?.backward()?;
            (grads.get(x.as_tensor()).expect("no gradient") * v)?.sum_all()
        }
    }

    #[test]
    fn upsample_hand_case() -> Result<()> {
        let x = Tensor::new(&[[[[1f64, 2.], [3., 4.]]]], &DEV)?;
        let want = [
            1.0, 1.25, 1.75, 2.0, 1.5, 1.75, 2.25, 2.5, 2.5, 2.75, 3.25, 3.5, 3.0, 3.25, 3.75, 4.0,
        ];
        assert!(max_abs_diff(&upsample2x(&x)?, &want)? < 1e-15);
        Ok(())
    }

    #[test]
    fn upsample_matches_pytorch_formula() -> Result<()> {
        for (k, &(b, c, h, w)) in [(2, 3, 5, 7), (1, 1, 1, 1), (1, 2, 1, 4), (1, 1, 6, 2)]
            .iter()
            .enumerate()
        {
            let x = uniform(&[b, c, h, w], k as u64)?;
            let want = naive_bilinear(&x, 2 * h, 2 * w)?;
            let up = upsample2x(&x)?;
            assert_eq!(up.dims(), [b, c, 2 * h, 2 * w]);
            assert!(max_abs_diff(&up, &want)? < 1e-15);
            assert!(max_abs_diff(&upsample2x(&x.to_dtype(DType::F32)?)?, &want)? < 1e-6);
            // candle's own (forward-only) kernel agrees.
            let candle = x.upsample_bilinear2d(2 * h, 2 * w, false)?;
            assert!(max_abs_diff(&candle, &want)? < 1e-12);
        }
        Ok(())
    }

    #[test]
    fn downsample_is_bilinear_half_and_average_pooling() -> Result<()> {
        for (k, &(b, c, h, w)) in [(2, 3, 6, 8), (1, 1, 2, 2), (1, 2, 4, 2)]
            .iter()
            .enumerate()
        {
            let x = uniform(&[b, c, h, w], 10 + k as u64)?;
            let want = naive_bilinear(&x, h / 2, w / 2)?;
            let down = downsample2x(&x)?;
            assert!(max_abs_diff(&down, &want)? < 1e-15);
            let pooled = x.avg_pool2d(2)?.flatten_all()?.to_vec1::<f64>()?;
            assert!(max_abs_diff(&down, &pooled)? < 1e-15);
            assert!(max_abs_diff(&downsample2x(&x.to_dtype(DType::F32)?)?, &want)? < 1e-6);
        }
        Ok(())
    }

    #[test]
    fn dense_fallback_and_strided_inputs_agree() -> Result<()> {
        let x = uniform(&[2, 3, 4, 6], 20)?;
        for op in [
            Separable::new(Resampling::upsample2x(4), Resampling::upsample2x(6)),
            Separable::new(Resampling::average2x(2), Resampling::average2x(3)),
        ] {
            for op in [op.clone(), op.transpose().transpose()] {
                let fast = op.apply(&x)?.flatten_all()?.to_vec1::<f64>()?;
                assert!(max_abs_diff(&op.apply_dense(&x)?, &fast)? < 1e-15);
                let bf16 = op.apply(&x.to_dtype(DType::BF16)?)?;
                assert!(max_abs_diff(&bf16, &fast)? < 2e-2);
            }
        }
        // A transposed (non-contiguous) view resamples like its contiguous copy.
        let t = uniform(&[2, 3, 6, 4], 21)?.transpose(2, 3)?;
        let want = upsample2x(&t.contiguous()?)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        assert!(max_abs_diff(&upsample2x(&t)?, &want)? < 1e-15);
        Ok(())
    }

    #[test]
    fn transpose_is_the_adjoint() -> Result<()> {
        // <M x, y> = <x, M^T y> on random vectors, for both 1D maps.
        for m in [
            Resampling::upsample2x(5),
            Resampling::average2x(3),
            Resampling::upsample2x(1),
        ] {
            let (x, y) = (uniform(&[m.n_in, 1], 30)?, uniform(&[m.n_out(), 1], 31)?);
            let dense = m.dense(DType::F64, &DEV)?;
            let lhs = dense.matmul(&x)?.mul(&y)?.sum_all()?.to_scalar::<f64>()?;
            let rhs = m
                .transpose()
                .dense(DType::F64, &DEV)?
                .matmul(&y)?
                .mul(&x)?
                .sum_all()?;
            assert!((lhs - rhs.to_scalar::<f64>()?).abs() < 1e-14);
            assert_eq!(m.transpose().transpose(), m);
        }
        Ok(())
    }

    #[test]
    fn gradients_match_finite_differences() -> Result<()> {
        let x = uniform(&[2, 2, 3, 4], 40)?;
        let wu = uniform(&[2, 2, 6, 8], 41)?;
        check_gradient(|x| (upsample2x(x)?.sqr()? * &wu)?.sum_all(), &x, 1e-8)?;
        let wd = uniform(&[2, 2, 1, 2], 42)?;
        check_gradient(
            |x| (downsample2x(x)?.sqr()? * &wd)?.sum_all(),
            &x.narrow(2, 0, 2)?,
            1e-8,
        )
    }

    #[test]
    fn double_backward_matches_finite_differences() -> Result<()> {
        let x = uniform(&[1, 2, 4, 6], 50)?;
        let (u, v) = (uniform(&[1, 2, 2, 3], 51)?, uniform(&[1, 2, 4, 6], 52)?);
        check_gradient(gradient_probe(downsample2x, &u, &v), &x, 1e-7)?;
        let (u, v) = (uniform(&[1, 2, 8, 12], 53)?, uniform(&[1, 2, 4, 6], 54)?);
        check_gradient(gradient_probe(upsample2x, &u, &v), &x, 1e-7)
    }

    #[test]
    fn bad_shapes_are_errors() -> Result<()> {
        assert!(downsample2x(&uniform(&[1, 1, 3, 4], 60)?).is_err());
        assert!(downsample2x(&uniform(&[1, 1, 4, 5], 61)?).is_err());
        assert!(upsample2x(&uniform(&[1, 4, 5], 62)?).is_err());
        assert!(upsample2x(&Tensor::zeros((1, 1, 0, 3), DType::F32, &DEV)?).is_err());
        assert!(downsample2x(&uniform(&[4, 4], 63)?).is_err());
        Ok(())
    }
}
