//! Stride-1 2D convolution and the equalized-learning-rate conv layer (docs/method.md,
//! "Networks"; the convolutions of supplementary Tables 4 and 5).
//!
//! On the CPU (f32, f64) the convolution runs at GEMM speed in one of two layouts:
//! - implicit (large images): the input is zero-padded once, and for each kernel tap (i, j) the
//!   padded image read from offset `i * Wp + j` already *is* that tap's (Cin x Ho*Wp) matrix of
//!   input columns (rows Hp*Wp apart, columns contiguous), so `Y += W_tap * X_tap` runs on it
//!   directly with no im2col buffer. Output rows carry `kw - 1` wrapped-around columns, dropped
//!   at the end.
//! - explicit (small images, where kh*kw thin GEMMs per image would cost more in calls than
//!   they compute): one im2col matrix over the whole batch and a single GEMM.
//!
//! Forward, input gradient and weight gradient are the three partial derivatives of one
//! trilinear form `T(x, w, g) = <conv(x, w), g>`. Each is a custom op whose backward is
//! expressed through the other two, so gradients are exact to any order (the WGAN-GP gradient
//! penalty differentiates the input gradient once more). Other devices and dtypes use candle's
//! built-in `conv2d`.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};

use super::bias::add_in_place;
use super::drivers::{auto_path, forward_cpu, input_grad_cpu, weight_grad_cpu, Path};
use super::elem::Elem;
use super::geom::Geom;
use super::partials::{biased_backward, Kind};

/// Stride-1 convolution of `xs` (B, Cin, H, W) with `weight` (Cout, Cin, kh, kw), zero padding
/// `padding` on every side. Differentiable to any order.
pub fn conv2d(xs: &Tensor, weight: &Tensor, padding: usize) -> Result<Tensor> {
    conv2d_with_algo(xs, weight, padding, Conv2dAlgo::Auto)
}

/// [`conv2d`] plus `bias` (Cout) on every output channel. On the CPU the convolution op adds
/// the bias in place and computes its gradient with [`super::bias::channel_sum`]: no broadcast node, whose
/// backward would be a slow strided reduction and one more full-size gradient.
pub fn conv2d_with_bias(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    padding: usize,
) -> Result<Tensor> {
    scaled_conv2d_with_bias(xs, weight, 1.0, bias, padding)
}

/// [`conv2d_with_bias`] with the weight `scale * weight`, the scale applied inside the op (to
/// its copy of the weight, or to the weight gradient): the equalized learning rate without a
/// weight-sized `scale * weight` node, and its gradient, in every forward pass.
pub fn scaled_conv2d_with_bias(
    xs: &Tensor,
    weight: &Tensor,
    scale: f64,
    bias: &Tensor,
    padding: usize,
) -> Result<Tensor> {
    let g = Geom::forward(xs.dims(), weight.dims(), padding)?;
    if bias.dims() != [g.c_out] {
        bail!(
            "conv2d: the bias has shape {:?} but the weight has {} output channels",
            bias.dims(),
            g.c_out
        )
    }
    let fast = xs.device().is_cpu()
        && weight.device().is_cpu()
        && bias.device().is_cpu()
        && matches!(xs.dtype(), DType::F32 | DType::F64)
        && xs.dtype() == weight.dtype()
        && xs.dtype() == bias.dtype();
    if fast {
        let op = ConvOp {
            scale,
            ..ConvOp::new(Kind::Forward, padding, Conv2dAlgo::Auto)
        };
        xs.contiguous()?
            .apply_op3(&weight.contiguous()?, &bias.contiguous()?, BiasedConv(op))
    } else {
        conv2d(xs, &(weight * scale)?, padding)?.broadcast_add(&bias.reshape((1, (), 1, 1))?)
    }
}

/// [`conv2d`] with a chosen CPU algorithm, for benchmarks and tuning; its gradients use the
/// same one.
pub fn conv2d_with_algo(
    xs: &Tensor,
    weight: &Tensor,
    padding: usize,
    algo: Conv2dAlgo,
) -> Result<Tensor> {
    scaled_conv2d_with_algo(xs, weight, 1.0, padding, algo)
}

/// [`conv2d`] with the weight `scale * weight`, the scale applied inside the op as in
/// [`scaled_conv2d_with_bias`].
pub fn scaled_conv2d(xs: &Tensor, weight: &Tensor, scale: f64, padding: usize) -> Result<Tensor> {
    scaled_conv2d_with_algo(xs, weight, scale, padding, Conv2dAlgo::Auto)
}

fn scaled_conv2d_with_algo(
    xs: &Tensor,
    weight: &Tensor,
    scale: f64,
    padding: usize,
    algo: Conv2dAlgo,
) -> Result<Tensor> {
    // Validated here so that the fallback reports the same errors.
    Geom::forward(xs.dims(), weight.dims(), padding)?;
    let fast = xs.device().is_cpu()
        && weight.device().is_cpu()
        && matches!(xs.dtype(), DType::F32 | DType::F64)
        && xs.dtype() == weight.dtype();
    if fast {
        ConvOp {
            scale,
            ..ConvOp::new(Kind::Forward, padding, algo)
        }
        .apply(xs, weight)
    } else if scale == 1.0 {
        xs.conv2d(weight, padding, 1, 1, 1)
    } else {
        xs.conv2d(&(weight * scale)?, padding, 1, 1, 1)
    }
}

/// How the CPU kernels lay a convolution out as GEMMs (other devices ignore it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Conv2dAlgo {
    /// [`Conv2dAlgo::Explicit`] when the column matrix is small, else
    /// [`Conv2dAlgo::Implicit`].
    #[default]
    Auto,
    /// One GEMM over the whole batch with an explicit im2col matrix.
    Explicit,
    /// kh*kw GEMMs per image on strided views of the padded input, no im2col.
    Implicit,
    /// The forward pass as a direct convolution (AVX-512, f32; else [`Conv2dAlgo::Implicit`]),
    /// its gradients as [`Conv2dAlgo::Implicit`].
    Direct,
}

#[derive(Debug, Clone, Copy)]
struct ConvOp {
    kind: Kind,
    padding: usize,
    algo: Conv2dAlgo,
    /// The weight's factor: every kind computes its partial of `scale * T(x, w, g)`.
    scale: f64,
}

impl ConvOp {
    fn new(kind: Kind, padding: usize, algo: Conv2dAlgo) -> Self {
        Self {
            kind,
            padding,
            algo,
            scale: 1.0,
        }
    }

    /// The op on (a, b), recorded for backprop.
    fn apply(self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        a.contiguous()?.apply_op2(&b.contiguous()?, self)
    }

    /// The same convolution's op of another kind.
    fn sibling(&self, kind: Kind) -> Self {
        Self { kind, ..*self }
    }

    fn path<T: Elem>(&self, g: &Geom) -> Path {
        match self.algo {
            Conv2dAlgo::Auto => auto_path::<T>(g),
            Conv2dAlgo::Explicit => Path::Explicit,
            Conv2dAlgo::Implicit => Path::Implicit,
            Conv2dAlgo::Direct if T::has_direct() => Path::Direct,
            Conv2dAlgo::Direct => Path::Implicit,
        }
    }

    fn geom(&self, a: &[usize], b: &[usize]) -> Result<Geom> {
        match self.kind {
            Kind::Forward => Geom::forward(a, b, self.padding),
            Kind::InputGrad => Geom::input_grad(a, b, self.padding),
            Kind::WeightGrad => Geom::weight_grad(a, b, self.padding),
        }
    }

    fn run<T: Elem>(&self, g: &Geom, a: &[T], b: &[T]) -> (Vec<T>, Shape) {
        // Called from outside the thread pool, each parallel region below (every gemm, the
        // im2col) would hand its work to the pool and wait: a wake-up and a sleep each time,
        // which small layers notice (docs/performance.md). Moving the whole op onto a worker
        // once turns those regions into plain work-stealing.
        rayon::scope(|_| self.run_on_worker(g, a, b))
    }

    fn run_on_worker<T: Elem>(&self, g: &Geom, a: &[T], b: &[T]) -> (Vec<T>, Shape) {
        let path = self.path::<T>(g);
        let scale = T::from_f64(self.scale);
        let scaled: Vec<T>;
        // The weight (operand b of the forward pass and of the input gradient) is small: scale a
        // copy of it; the weight gradient is scaled on the way out.
        let b = match self.kind {
            Kind::Forward | Kind::InputGrad if self.scale != 1.0 => {
                scaled = b.iter().map(|&v| v * scale).collect();
                &scaled[..]
            }
            _ => b,
        };
        if g.batch == 0 {
            // An empty batch: no images to convolve, and a zero weight gradient.
            let shape: Shape = match self.kind {
                Kind::Forward => (0, g.c_out, g.ho(), g.wo()).into(),
                Kind::InputGrad => (0, g.c_in, g.h, g.w).into(),
                Kind::WeightGrad => (g.c_out, g.c_in, g.kh, g.kw).into(),
            };
            return (vec![T::from_f64(0.); shape.elem_count()], shape);
        }
        match self.kind {
            Kind::Forward => (
                forward_cpu(g, a, b, path),
                (g.batch, g.c_out, g.ho(), g.wo()).into(),
            ),
            Kind::InputGrad => (
                input_grad_cpu(g, a, b, path),
                (g.batch, g.c_in, g.h, g.w).into(),
            ),
            Kind::WeightGrad => {
                let mut dw = weight_grad_cpu(g, a, b, path);
                if self.scale != 1.0 {
                    dw.iter_mut().for_each(|v| *v *= scale);
                }
                (dw, (g.c_out, g.c_in, g.kh, g.kw).into())
            }
        }
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        match self.kind {
            Kind::Forward => "ssv-conv2d",
            Kind::InputGrad => "ssv-conv2d-input-grad",
            Kind::WeightGrad => "ssv-conv2d-weight-grad",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.geom(l1.dims(), l2.dims())?;
        Ok(match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(b)) => {
                let (out, shape) = self.run(&g, contiguous(a, l1)?, contiguous(b, l2)?);
                (CpuStorage::F32(out), shape)
            }
            (CpuStorage::F64(a), CpuStorage::F64(b)) => {
                let (out, shape) = self.run(&g, contiguous(a, l1)?, contiguous(b, l2)?);
                (CpuStorage::F64(out), shape)
            }
            _ => bail!(
                "{}: f32 or f64 operands of one dtype expected, got {:?} and {:?}",
                self.name(),
                s1.dtype(),
                s2.dtype()
            ),
        })
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        self.kind
            .backward(a, b, grad, &|kind, l, r| self.sibling(kind).apply(l, r))
    }
}

/// The forward convolution with a bias added to its output in place.
struct BiasedConv(ConvOp);

impl CustomOp3 for BiasedConv {
    fn name(&self) -> &'static str {
        "ssv-conv2d-bias"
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
        let g = self.0.geom(l1.dims(), l2.dims())?;
        let plane = g.ho() * g.wo();
        Ok(match (s1, s2, s3) {
            (CpuStorage::F32(a), CpuStorage::F32(b), CpuStorage::F32(c)) => {
                let (mut out, shape) = self.0.run(&g, contiguous(a, l1)?, contiguous(b, l2)?);
                add_in_place(&mut out, contiguous(c, l3)?, plane);
                (CpuStorage::F32(out), shape)
            }
            (CpuStorage::F64(a), CpuStorage::F64(b), CpuStorage::F64(c)) => {
                let (mut out, shape) = self.0.run(&g, contiguous(a, l1)?, contiguous(b, l2)?);
                add_in_place(&mut out, contiguous(c, l3)?, plane);
                (CpuStorage::F64(out), shape)
            }
            _ => bail!(
                "{}: f32 or f64 operands of one dtype expected, got {:?}, {:?} and {:?}",
                self.name(),
                s1.dtype(),
                s2.dtype(),
                s3.dtype()
            ),
        })
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        biased_backward(&self.0, (x, w, bias), res, grad)
    }
}

fn contiguous<'a, T>(data: &'a [T], layout: &Layout) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("conv2d: operands must be contiguous"),
    }
}

#[cfg(test)]
mod tests;
