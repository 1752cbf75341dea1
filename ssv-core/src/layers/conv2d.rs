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

use super::bias::{add_in_place, channel_sum};
use super::winograd::{self, Winograd3x3};
use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Module, Result, Shape, Tensor, WithDType,
};
use candle_nn::{Init, VarBuilder};
use gemm::Parallelism;
use rayon::prelude::*;
use std::borrow::Cow;
use std::cell::Cell;

thread_local! {
    static INPUT_GRADIENTS_ONLY: Cell<bool> = const { Cell::new(false) };
}

/// Runs `backward` (a backward pass on this thread) without the convolutions' weight and
/// bias gradients, which come out as zeros: for a backward whose only
/// use is the gradient to the input, such as the gradient penalty's inner one (a third of its
/// convolution work). Every gradient that is computed is exact, and the result can still be
/// differentiated with respect to the weights.
pub(crate) fn with_input_gradients_only<R>(backward: impl FnOnce() -> R) -> R {
    with_flag_set(&INPUT_GRADIENTS_ONLY, backward)
}

/// Runs `f` with the thread-local `flag` set, restoring its previous value afterwards (also
/// on a panic), so that such scopes nest.
pub(super) fn with_flag_set<R>(
    flag: &'static std::thread::LocalKey<Cell<bool>>,
    f: impl FnOnce() -> R,
) -> R {
    struct Reset(&'static std::thread::LocalKey<Cell<bool>>, bool);
    impl Drop for Reset {
        fn drop(&mut self) {
            self.0.with(|d| d.set(self.1));
        }
    }
    let _reset = Reset(flag, flag.with(|d| d.replace(true)));
    f()
}

/// The gradient `f` of the weight or bias `t` for the incoming gradient `grad`, or zeros inside
/// [`with_input_gradients_only`] (candle's backward needs a gradient for every tracked input).
///
/// A variable's gradient is computed from the forward activations, so it would keep their
/// graph alive; when `grad` carries no graph (candle's detaching backward) it is detached, as
/// candle's own ops leave it.
fn parameter_gradient(t: &Tensor, grad: &Tensor, f: &dyn Fn() -> Result<Tensor>) -> Result<Tensor> {
    if INPUT_GRADIENTS_ONLY.with(Cell::get) {
        return t.zeros_like();
    }
    let g = f()?;
    Ok(if t.is_variable() && !grad.track_op() {
        g.detach()
    } else {
        g
    })
}

/// Stride-1 convolution of `xs` (B, Cin, H, W) with `weight` (Cout, Cin, kh, kw), zero padding
/// `padding` on every side. Differentiable to any order.
pub fn conv2d(xs: &Tensor, weight: &Tensor, padding: usize) -> Result<Tensor> {
    conv2d_with_algo(xs, weight, padding, Conv2dAlgo::Auto)
}

/// [`conv2d`] plus `bias` (Cout) on every output channel. On the CPU the convolution op adds
/// the bias in place and computes its gradient with [`channel_sum`]: no broadcast node, whose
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

/// [`Conv2dAlgo`] resolved for one op.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Path {
    Explicit,
    Implicit,
    Direct,
}

/// Sizes of one convolution, whichever of its three tensors they were read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Geom {
    batch: usize,
    c_in: usize,
    c_out: usize,
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    pad: usize,
}

impl Geom {
    fn hp(&self) -> usize {
        self.h + 2 * self.pad
    }
    fn wp(&self) -> usize {
        self.w + 2 * self.pad
    }
    fn ho(&self) -> usize {
        self.hp() + 1 - self.kh
    }
    fn wo(&self) -> usize {
        self.wp() + 1 - self.kw
    }
    fn taps(&self) -> usize {
        self.kh * self.kw
    }

    fn checked(self) -> Result<Self> {
        if [self.c_in, self.c_out, self.h, self.w, self.kh, self.kw].contains(&0) {
            bail!("conv2d: empty channel, spatial or kernel dimension in {self:?}")
        }
        if self.kh > self.hp() || self.kw > self.wp() {
            bail!(
                "conv2d: kernel {}x{} larger than the padded input {}x{}",
                self.kh,
                self.kw,
                self.hp(),
                self.wp()
            )
        }
        Ok(self)
    }

    /// From x (B, Cin, H, W) and w (Cout, Cin, kh, kw).
    fn forward(x: &[usize], w: &[usize], pad: usize) -> Result<Self> {
        let (&[batch, c_in, h, wd], &[c_out, c_in_w, kh, kw]) = (x, w) else {
            bail!("conv2d: expected input (B, Cin, H, W) and weight (Cout, Cin, kh, kw), got {x:?} and {w:?}")
        };
        if c_in != c_in_w {
            bail!("conv2d: input has {c_in} channels but the weight expects {c_in_w}")
        }
        Self {
            batch,
            c_in,
            c_out,
            h,
            w: wd,
            kh,
            kw,
            pad,
        }
        .checked()
    }

    /// From the output gradient g (B, Cout, Ho, Wo) and w: stride 1 makes H = Ho + kh - 1 - 2p.
    fn input_grad(g: &[usize], w: &[usize], pad: usize) -> Result<Self> {
        let (&[batch, c_out, ho, wo], &[c_out_w, c_in, kh, kw]) = (g, w) else {
            bail!("conv2d input grad: expected rank-4 gradient and weight, got {g:?} and {w:?}")
        };
        let (Some(h), Some(wd)) = (
            (ho + kh).checked_sub(1 + 2 * pad),
            (wo + kw).checked_sub(1 + 2 * pad),
        ) else {
            bail!("conv2d input grad: gradient {g:?} too small for kernel {kh}x{kw} and padding {pad}")
        };
        if c_out != c_out_w {
            bail!("conv2d input grad: gradient has {c_out} channels but the weight has {c_out_w}")
        }
        Self {
            batch,
            c_in,
            c_out,
            h,
            w: wd,
            kh,
            kw,
            pad,
        }
        .checked()
    }

    /// From x and the output gradient g: kh = H + 2p + 1 - Ho.
    fn weight_grad(x: &[usize], g: &[usize], pad: usize) -> Result<Self> {
        let (&[batch, c_in, h, wd], &[batch_g, c_out, ho, wo]) = (x, g) else {
            bail!("conv2d weight grad: expected rank-4 input and gradient, got {x:?} and {g:?}")
        };
        let (Some(kh), Some(kw)) = (
            (h + 2 * pad + 1).checked_sub(ho),
            (wd + 2 * pad + 1).checked_sub(wo),
        ) else {
            bail!("conv2d weight grad: gradient {g:?} larger than the padded input {x:?}")
        };
        if batch != batch_g {
            bail!("conv2d weight grad: batch {batch} of the input but {batch_g} of the gradient")
        }
        Self {
            batch,
            c_in,
            c_out,
            h,
            w: wd,
            kh,
            kw,
            pad,
        }
        .checked()
    }
}

/// Which partial of the trilinear form `T(x, w, g) = <conv(x, w), g>` a convolution op
/// computes (conv2d's and direct3d's ops share it).
#[derive(Debug, Clone, Copy)]
pub(super) enum Kind {
    /// (x, w) -> y
    Forward,
    /// (g, w) -> dT/dx
    InputGrad,
    /// (x, g) -> dT/dw
    WeightGrad,
}

impl Kind {
    /// The backward of this kind's op on (a, b) for its output gradient `grad`, with
    /// `apply(kind, lhs, rhs)` running the same convolution's op of another kind. Every partial
    /// of T is bilinear in the other two arguments, so the partials of one partial are the
    /// remaining two with `grad` in the differentiated slot. A leaf constant (the input image, a
    /// frozen weight) gets no gradient, and skips its kernels.
    pub(super) fn backward(
        self,
        a: &Tensor,
        b: &Tensor,
        grad: &Tensor,
        apply: &dyn Fn(Kind, &Tensor, &Tensor) -> Result<Tensor>,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let when = |t: &Tensor, f: &dyn Fn() -> Result<Tensor>| t.track_op().then(f).transpose();
        let weight = |t: &Tensor, f: &dyn Fn() -> Result<Tensor>| match t.track_op() {
            true => parameter_gradient(t, grad, f).map(Some),
            false => Ok(None),
        };
        use Kind::{Forward, InputGrad, WeightGrad};
        Ok(match self {
            Forward => (
                when(a, &|| apply(InputGrad, grad, b))?,
                weight(b, &|| apply(WeightGrad, a, grad))?,
            ),
            InputGrad => (
                when(a, &|| apply(Forward, grad, b))?,
                weight(b, &|| apply(WeightGrad, grad, a))?,
            ),
            WeightGrad => (
                when(a, &|| apply(InputGrad, b, grad))?,
                when(b, &|| apply(Forward, a, grad))?,
            ),
        })
    }
}

/// The backward of a biased forward convolution `conv(x, w) + bias`: `forward`'s op's
/// gradients and the bias's, a channel sum of `grad`.
pub(super) fn biased_backward(
    forward: &impl CustomOp2,
    (x, w, bias): (&Tensor, &Tensor, &Tensor),
    res: &Tensor,
    grad: &Tensor,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let (dx, dw) = forward.bwd(x, w, res, grad)?;
    let db = match bias.track_op() {
        true => Some(parameter_gradient(bias, grad, &|| channel_sum(grad))?),
        false => None,
    };
    Ok((dx, dw, db))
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
            Conv2dAlgo::Auto => {
                // A 1x1 unpadded conv already is one GEMM on the input as it lies.
                let pointwise = g.taps() == 1 && g.pad == 0;
                if !pointwise && g.batch * g.ho() * g.wo() <= EXPLICIT_MAX_COLUMNS {
                    Path::Explicit
                } else if !pointwise && T::has_direct() {
                    // Large maps: the direct kernel reads the padded image in place, where
                    // gemm would pack each tap's shifted copy of it first.
                    Path::Direct
                } else {
                    Path::Implicit
                }
            }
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

/// The element types gemm runs on.
pub(super) trait Elem: WithDType {
    /// Whether [`Elem::correlate_direct`] has a kernel for this type on this CPU.
    fn has_direct() -> bool {
        false
    }

    /// Weights (rows, k) in the direct kernel's layout.
    fn pack_direct(_w: &[Self], _rows: usize, _k: usize) -> Vec<Self> {
        unreachable!("no direct kernel")
    }

    /// `dst[r, n] = sum_k w[r, k] * src[offsets[k] + n]` for r < rows, n < len.
    #[allow(clippy::too_many_arguments)]
    fn correlate_direct(
        _src: &[Self],
        _offsets: &[usize],
        _packed: &[Self],
        _shape: (usize, usize, usize, usize),
        _dst: &mut [Self],
        _dst_rs: usize,
        _parallel: bool,
    ) {
        unreachable!("no direct kernel")
    }

    /// Whether `gather_gemm` runs this type's convolutions with `c_out` output channels on
    /// this CPU (whole vectors of them).
    fn gathers(_c_out: usize) -> bool {
        false
    }

    /// The forward pass on `gather_gemm` ([`forward_gathered`]), where [`Elem::gathers`].
    fn forward_gathered(_g: &Geom, _x: &[Self], _w: &[Self]) -> Vec<Self> {
        unreachable!("no gather_gemm")
    }

    /// The weight gradient on `gather_gemm` ([`weight_grad_gathered`]), where
    /// [`Elem::gathers`].
    fn weight_grad_gathered(_g: &Geom, _x: &[Self], _grad: &[Self]) -> Vec<Self> {
        unreachable!("no gather_gemm")
    }

    /// `dw[r, k] += sum_(image, n) g_image[r, n] * src_image[offsets[k] + n]` for r < rows,
    /// n < len, over `images` = (source offset, gradient offset) pairs, the gradient's rows
    /// `g_rs` apart.
    fn weight_grad_direct(
        _src: &[Self],
        _offsets: &[usize],
        _g: &[Self],
        _images: &[(usize, usize)],
        _shape: (usize, usize, usize),
        _dw: &mut [Self],
    ) {
        unreachable!("no direct kernel")
    }
}

impl Elem for f64 {}

impl Elem for f32 {
    #[cfg(target_arch = "x86_64")]
    fn has_direct() -> bool {
        is_x86_feature_detected!("avx512f")
    }

    #[cfg(target_arch = "x86_64")]
    fn pack_direct(w: &[f32], rows: usize, k: usize) -> Vec<f32> {
        direct::pack(w, rows, k)
    }

    #[cfg(target_arch = "x86_64")]
    fn correlate_direct(
        src: &[f32],
        offsets: &[usize],
        packed: &[f32],
        shape: (usize, usize, usize, usize),
        dst: &mut [f32],
        dst_rs: usize,
        parallel: bool,
    ) {
        direct::correlate(src, offsets, packed, shape, dst, dst_rs, parallel)
    }

    #[cfg(target_arch = "x86_64")]
    fn gathers(c_out: usize) -> bool {
        super::gather_gemm::supports(c_out)
    }

    #[cfg(target_arch = "x86_64")]
    fn forward_gathered(g: &Geom, x: &[f32], w: &[f32]) -> Vec<f32> {
        forward_gathered(g, x, w)
    }

    #[cfg(target_arch = "x86_64")]
    fn weight_grad_gathered(g: &Geom, x: &[f32], grad: &[f32]) -> Vec<f32> {
        weight_grad_gathered(g, x, grad)
    }

    #[cfg(target_arch = "x86_64")]
    fn weight_grad_direct(
        src: &[f32],
        offsets: &[usize],
        g: &[f32],
        images: &[(usize, usize)],
        shape: (usize, usize, usize),
        dw: &mut [f32],
    ) {
        direct::weight_grad(src, offsets, g, images, shape, dw)
    }
}

/// A strided matrix inside a slice: element (r, c) at `offset + r * rs + c * cs`.
#[derive(Debug, Clone, Copy)]
pub(super) struct View {
    offset: usize,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl View {
    pub(super) fn dense(offset: usize, rows: usize, cols: usize, rs: usize) -> Self {
        Self {
            offset,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }
    fn t(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }
    fn fits(&self, len: usize) -> bool {
        self.rows == 0
            || self.cols == 0
            || self.offset + (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < len
    }
}

/// `dst = lhs * rhs`, or `dst += lhs * rhs` when `accumulate`. Each view is checked against its
/// slice, which is what keeps the raw gemm call in bounds.
pub(super) fn matmul<T: Elem>(
    dst: (&mut [T], View),
    lhs: (&[T], View),
    rhs: (&[T], View),
    accumulate: bool,
    par: Parallelism,
) {
    let ((d, dv), (l, lv), (r, rv)) = (dst, lhs, rhs);
    assert!(
        dv.rows == lv.rows && lv.cols == rv.rows && rv.cols == dv.cols,
        "gemm shapes {dv:?} {lv:?} {rv:?}"
    );
    assert!(
        dv.fits(d.len()) && lv.fits(l.len()) && rv.fits(r.len()),
        "gemm view out of bounds"
    );
    let (one, zero) = (T::from_f64(1.), T::from_f64(0.));
    // SAFETY: all three views lie inside their slices (checked above), `dst` is borrowed
    // mutably and so overlaps neither operand, and `Elem` admits only f32 and f64.
    unsafe {
        gemm::gemm(
            dv.rows,
            dv.cols,
            lv.cols,
            d.as_mut_ptr().add(dv.offset),
            dv.cs as isize,
            dv.rs as isize,
            accumulate,
            l.as_ptr().add(lv.offset),
            lv.cs as isize,
            lv.rs as isize,
            r.as_ptr().add(rv.offset),
            rv.cs as isize,
            rv.rs as isize,
            if accumulate { one } else { zero },
            one,
            false,
            false,
            false,
            par,
        )
    }
}

/// Per-thread work buffers, reused from image to image.
struct Scratch<T> {
    padded: Vec<T>,
    wide: Vec<T>,
}

impl<T> Default for Scratch<T> {
    fn default() -> Self {
        Self {
            padded: Vec::new(),
            wide: Vec::new(),
        }
    }
}

/// Zero-pads (c, h, w) by `ph` rows and `pw` columns on each side into `dst`; negative amounts
/// crop instead. Returns the new (h, w).
fn pad_into<T: Elem>(
    src: &[T],
    (c, h, w): (usize, usize, usize),
    (ph, pw): (isize, isize),
    dst: &mut Vec<T>,
) -> (usize, usize) {
    let (hs, ws) = (
        (h as isize + 2 * ph) as usize,
        (w as isize + 2 * pw) as usize,
    );
    let zero = T::from_f64(0.);
    let (x0, sx0, cols) = (pw.max(0) as usize, (-pw).max(0) as usize, w.min(ws));
    // Written front to back in one pass: zeros only where the border is.
    dst.clear();
    dst.reserve(c * hs * ws);
    for ch in 0..c {
        for y in 0..hs {
            match usize::try_from(y as isize - ph).ok().filter(|&sy| sy < h) {
                Some(sy) => {
                    let s = (ch * h + sy) * w + sx0;
                    dst.extend(std::iter::repeat_n(zero, x0));
                    dst.extend_from_slice(&src[s..s + cols]);
                    dst.extend(std::iter::repeat_n(zero, ws - x0 - cols));
                }
                None => dst.extend(std::iter::repeat_n(zero, ws)),
            }
        }
    }
    (hs, ws)
}

/// Kernel taps as matrices: tap `(i, j)` is `views[i * kw + j]` into `weight`.
struct Taps<'a, T> {
    weight: &'a [T],
    views: Vec<View>,
    kh: usize,
    kw: usize,
}

impl<'a, T> Taps<'a, T> {
    /// W_(i,j) (Cout x Cin) of a tap-major weight (see [`tap_major`]).
    fn forward(g: &Geom, tap_major: &'a [T]) -> Self {
        let plane = g.c_out * g.c_in;
        let views = (0..g.taps())
            .map(|t| View::dense(t * plane, g.c_out, g.c_in, g.c_in))
            .collect();
        Self {
            weight: tap_major,
            views,
            kh: g.kh,
            kw: g.kw,
        }
    }

    /// W_(kh-1-i, kw-1-j)^T (Cin x Cout): correlating the output gradient with the flipped,
    /// transposed kernel is the adjoint of the forward pass.
    fn adjoint(g: &Geom, tap_major: &'a [T]) -> Self {
        let (plane, taps) = (g.c_out * g.c_in, g.taps());
        let views = (0..taps)
            .map(|t| View::dense((taps - 1 - t) * plane, g.c_out, g.c_in, g.c_in).t())
            .collect();
        Self {
            weight: tap_major,
            views,
            kh: g.kh,
            kw: g.kw,
        }
    }
}

/// (Cout, Cin, kh, kw) -> (kh, kw, Cout, Cin): each tap's matrix contiguous, so that packing it
/// for gemm reads whole cache lines instead of one value in kh * kw.
fn tap_major<T: Elem>(g: &Geom, w: &[T]) -> Vec<T> {
    let taps = g.taps();
    (0..taps)
        .flat_map(|t| w[t..].iter().step_by(taps).copied())
        .collect()
}

/// The product of one image's kernel taps with its padded source: `engine(src, (hs, ws),
/// dst, dst_rs, len)` fills the first `len` columns of each row of `dst`, on the padded-width
/// grid.
type Engine<'a, T> = dyn Fn(&[T], (usize, usize), &mut [T], usize, usize) + Sync + 'a;

/// One image of `out (rows, hs-kh+1, ws-kw+1) = sum_(i,j) tap(i,j) * shift_(i,j)(pad(src))`,
/// `src` being (channels, h, w): pads, lets `engine` compute on the padded-width grid, and
/// drops the wrapped-around columns.
fn correlate_image<T: Elem>(
    src: &[T],
    (c, h, w): (usize, usize, usize),
    pad: (isize, isize),
    (rows, kh, kw): (usize, usize, usize),
    engine: &Engine<T>,
    out: &mut [T],
    scratch: &mut Scratch<T>,
) {
    let (src, hs, ws) = if pad == (0, 0) {
        (src, h, w)
    } else {
        let (hs, ws) = pad_into(src, (c, h, w), pad, &mut scratch.padded);
        (&scratch.padded[..], hs, ws)
    };
    let (ho, wo) = (hs + 1 - kh, ws + 1 - kw);
    // Output columns live on the padded-width grid; the last row needs only `wo` of them.
    let len = (ho - 1) * ws + wo;
    let dense = wo == ws;
    let (dst, dst_rs) = if dense {
        (&mut out[..], ho * wo)
    } else {
        scratch.wide.resize(rows * len, T::from_f64(0.));
        (&mut scratch.wide[..], len)
    };
    engine(src, (hs, ws), dst, dst_rs, len);
    if !dense {
        for (row, o) in out.chunks_exact_mut(wo).enumerate() {
            let s = (row / ho) * len + (row % ho) * ws;
            o.copy_from_slice(&scratch.wide[s..s + wo]);
        }
    }
}

/// The implicit-GEMM engine: one GEMM per tap on a strided view of the padded source.
fn tap_gemms<'a, T: Elem>(
    taps: &'a Taps<'a, T>,
    par: Parallelism,
) -> impl Fn(&[T], (usize, usize), &mut [T], usize, usize) + Sync + 'a {
    move |src, (hs, ws), dst, dst_rs, len| {
        let (rows, c) = (taps.views[0].rows, taps.views[0].cols);
        for i in 0..taps.kh {
            for j in 0..taps.kw {
                let t = i * taps.kw + j;
                let shifted = View::dense(i * ws + j, c, len, hs * ws);
                let dv = View::dense(0, rows, len, dst_rs);
                let tap = (taps.weight, taps.views[t]);
                matmul((&mut *dst, dv), tap, (src, shifted), t > 0, par);
            }
        }
    }
}

/// How the batch is spread over the rayon threads: whole images per thread (no
/// synchronisation inside gemm) for the first `bulk` images, gemm's own threads for the rest.
struct Split {
    threads: usize,
    bulk: usize,
}

impl Split {
    fn new(batch: usize) -> Self {
        let threads = rayon::current_num_threads().max(1);
        Self {
            threads,
            bulk: batch - batch % threads,
        }
    }
    fn per_thread(&self) -> usize {
        self.bulk / self.threads
    }
}

/// gemm's own threading, for work that is not split by image.
pub(super) fn gemm_threads() -> Parallelism {
    match rayon::current_num_threads() {
        0 | 1 => Parallelism::None,
        n => Parallelism::Rayon(n),
    }
}

/// Runs `f(image_in, image_out, scratch, parallelism)` for every image of the batch.
fn per_image<T: Elem>(
    batch: usize,
    input: (&[T], usize),
    out_len: usize,
    f: impl Fn(&[T], &mut [T], &mut Scratch<T>, Parallelism) + Sync,
) -> Vec<T> {
    let (input, in_len) = input;
    let mut out = vec![T::from_f64(0.); batch * out_len];
    let split = Split::new(batch);
    let (bulk_out, rest_out) = out.split_at_mut(split.bulk * out_len);
    let (bulk_in, rest_in) = input.split_at(split.bulk * in_len);
    if split.bulk > 0 {
        let n = split.per_thread();
        bulk_out
            .par_chunks_mut(n * out_len)
            .zip(bulk_in.par_chunks(n * in_len))
            .for_each(|(o, x)| {
                let mut scratch = Scratch::default();
                for (o, x) in o.chunks_exact_mut(out_len).zip(x.chunks_exact(in_len)) {
                    f(x, o, &mut scratch, Parallelism::None)
                }
            });
    }
    let mut scratch = Scratch::default();
    for (o, x) in rest_out
        .chunks_exact_mut(out_len)
        .zip(rest_in.chunks_exact(in_len))
    {
        f(x, o, &mut scratch, gemm_threads())
    }
    out
}

/// [`Conv2dAlgo::Auto`]'s switch, in output pixels over the whole batch. Below it the kh*kw
/// per-image GEMMs of the implicit path are too thin to pay for their calls, and one GEMM with
/// K = Cin*kh*kw over all images (using the weight in its own layout) wins; above it the
/// im2col copy, 1 / (2 Cout) of the work, no longer pays for itself. The value is where the
/// two layouts change places on V's shapes (docs/performance.md).
const EXPLICIT_MAX_COLUMNS: usize = 1024;

/// Calls `f(column offset, input offset, len)` for every contiguous run that im2col copies
/// from the (b, ci) input plane into channel ci's kh*kw rows of the column matrix: row
/// (ci, i, j), column (b, r, c) holds x[b, ci, r + i - p, c + j - p] (zero outside). Column
/// offsets are relative to channel ci's rows, input offsets to the plane.
fn patch_runs(g: &Geom, b: usize, mut f: impl FnMut(usize, usize, usize)) {
    let (ho, wo, p) = (g.ho(), g.wo(), g.pad);
    let n = g.batch * ho * wo;
    for i in 0..g.kh {
        for j in 0..g.kw {
            let row = (i * g.kw + j) * n;
            // Output columns c whose input column c + j - p lies inside the image.
            let (c0, c1) = (p.saturating_sub(j), wo.min((g.w + p).saturating_sub(j)));
            if c0 >= c1 {
                continue;
            }
            for r in 0..ho {
                let Some(y) = (r + i).checked_sub(p).filter(|&y| y < g.h) else {
                    continue;
                };
                f(row + (b * ho + r) * wo + c0, y * g.w + c0 + j - p, c1 - c0);
            }
        }
    }
}

fn im2col<T: Elem>(g: &Geom, x: &[T]) -> Vec<T> {
    let (rows, n) = (g.taps(), g.batch * g.ho() * g.wo());
    let plane = g.h * g.w;
    let mut col = vec![T::from_f64(0.); g.c_in * rows * n];
    col.par_chunks_mut(rows * n)
        .enumerate()
        .for_each(|(ci, block)| {
            for b in 0..g.batch {
                let src = &x[(b * g.c_in + ci) * plane..][..plane];
                patch_runs(g, b, |o, s, len| {
                    block[o..o + len].copy_from_slice(&src[s..s + len])
                });
            }
        });
    col
}

/// The adjoint of [`im2col`]: every column entry added back onto the input pixel it came from.
fn col2im<T: Elem>(g: &Geom, col: &[T]) -> Vec<T> {
    let (rows, n) = (g.taps(), g.batch * g.ho() * g.wo());
    let plane = g.h * g.w;
    let mut x = vec![T::from_f64(0.); g.batch * g.c_in * plane];
    x.par_chunks_mut(plane).enumerate().for_each(|(bc, dst)| {
        let (b, ci) = (bc / g.c_in, bc % g.c_in);
        let block = &col[ci * rows * n..][..rows * n];
        patch_runs(g, b, |o, s, len| {
            dst[s..s + len]
                .iter_mut()
                .zip(&block[o..o + len])
                .for_each(|(d, &v)| *d += v);
        });
    });
    x
}

/// (a, b, s) -> (b, a, s), between the batch-major layout of tensors and the channel-major
/// one of the explicit GEMM's columns.
fn swap_outer<T: Elem>(v: &[T], (a, b, s): (usize, usize, usize)) -> Cow<'_, [T]> {
    if a == 1 || b == 1 {
        return Cow::Borrowed(v);
    }
    let mut out = vec![T::from_f64(0.); v.len()];
    for (k, chunk) in v.chunks_exact(s).enumerate() {
        let (i, j) = (k / b, k % b);
        out[(j * a + i) * s..][..s].copy_from_slice(chunk);
    }
    Cow::Owned(out)
}

fn forward_cpu<T: Elem>(g: &Geom, x: &[T], w: &[T], path: Path) -> Vec<T> {
    let (spatial, k) = (g.ho() * g.wo(), g.c_in * g.taps());
    let pad = (g.pad as isize, g.pad as isize);
    let (shape, kernel) = ((g.c_in, g.h, g.w), (g.c_out, g.kh, g.kw));
    match path {
        // Small maps: gather_gemm fills its vectors with output channels where gemm would
        // pack an im2col copy of every tap.
        Path::Explicit if gathers::<T>(g) => T::forward_gathered(g, x, w),
        Path::Explicit => {
            let n = g.batch * spatial;
            let (col, mut y) = (im2col(g, x), vec![T::from_f64(0.); g.c_out * n]);
            let dst = (&mut y[..], View::dense(0, g.c_out, n, n));
            let lhs = (w, View::dense(0, g.c_out, k, k));
            let rhs = (&col[..], View::dense(0, k, n, n));
            matmul(dst, lhs, rhs, false, gemm_threads());
            swap_outer(&y, (g.c_out, g.batch, spatial)).into_owned()
        }
        Path::Implicit => {
            let wt = tap_major(g, w);
            let taps = Taps::forward(g, &wt);
            per_image(
                g.batch,
                (x, g.c_in * g.h * g.w),
                g.c_out * spatial,
                |x, y, s, par| correlate_image(x, shape, pad, kernel, &tap_gemms(&taps, par), y, s),
            )
        }
        Path::Direct => {
            // The weight's rows are (ci, i, j)-ordered, like these source offsets.
            let (hs, ws) = (g.hp(), g.wp());
            let offsets: Vec<usize> = (0..g.c_in)
                .flat_map(|c| {
                    (0..g.kh).flat_map(move |i| (0..g.kw).map(move |j| (c * hs + i) * ws + j))
                })
                .collect();
            let packed = T::pack_direct(w, g.c_out, k);
            per_image(
                g.batch,
                (x, g.c_in * g.h * g.w),
                g.c_out * spatial,
                |x, y, s, par| {
                    let (hs, ws) = pad_into(x, (g.c_in, g.h, g.w), pad, &mut s.padded);
                    debug_assert_eq!((hs, ws), (g.hp(), g.wp()));
                    let (ho, wo) = (g.ho(), g.wo());
                    let parallel = !matches!(par, Parallelism::None);
                    // Rows narrower than a vector leave lanes idle (half of them at 8 wide);
                    // computing on the padded-width grid, wrapped columns included, fills
                    // them, at the cost of compacting the rows afterwards.
                    let len = (ho - 1) * ws + wo;
                    if len.div_ceil(16) < ho * wo.div_ceil(16) {
                        s.wide.resize(g.c_out * len, T::from_f64(0.));
                        let shape = (g.c_out, 1, len, len);
                        T::correlate_direct(
                            &s.padded,
                            &offsets,
                            &packed,
                            shape,
                            &mut s.wide,
                            len,
                            parallel,
                        );
                        for (row, o) in y.chunks_exact_mut(wo).enumerate() {
                            let start = (row / ho) * len + (row % ho) * ws;
                            o.copy_from_slice(&s.wide[start..start + wo]);
                        }
                    } else {
                        // Straight into the output: the kernel skips the wrapped-around columns.
                        let shape = (g.c_out, ho, wo, ws);
                        T::correlate_direct(
                            &s.padded, &offsets, &packed, shape, y, spatial, parallel,
                        )
                    }
                },
            )
        }
    }
}

/// dx: the explicit path's W^T * G then col2im, or else the full correlation of the output
/// gradient with the flipped, transposed kernel: pad the gradient by `k - 1 - p` (a crop when
/// p > k - 1) and run the forward kernel.
fn input_grad_cpu<T: Elem>(g: &Geom, grad: &[T], w: &[T], path: Path) -> Vec<T> {
    let (ho, wo, k) = (g.ho(), g.wo(), g.c_in * g.taps());
    if path != Path::Implicit && g.pad < g.kh.min(g.kw) && g.kh == g.kw {
        // The adjoint is itself a stride-1 convolution: of the output gradient, padded by
        // k - 1 - p, with the flipped kernel whose in and out channels trade places.
        let flipped = Geom {
            c_in: g.c_out,
            c_out: g.c_in,
            h: ho,
            w: wo,
            pad: g.kh - 1 - g.pad,
            ..*g
        };
        // The flipped kernel's copy costs as much per weight as gather_gemm's transposes: the
        // forward's positions must pay for it too.
        if path == Path::Direct || gathers::<T>(&flipped) && enough_positions(g) {
            let wt = flipped_kernel(w, g.c_out, g.c_in, g.taps());
            return forward_cpu(&flipped, grad, &wt, path);
        }
    }
    if path == Path::Explicit {
        let n = g.batch * ho * wo;
        let gy = swap_outer(grad, (g.batch, g.c_out, ho * wo));
        let mut gcol = vec![T::from_f64(0.); k * n];
        let dst = (&mut gcol[..], View::dense(0, k, n, n));
        let lhs = (w, View::dense(0, g.c_out, k, k).t());
        matmul(
            dst,
            lhs,
            (&gy[..], View::dense(0, g.c_out, n, n)),
            false,
            gemm_threads(),
        );
        return col2im(g, &gcol);
    }
    let wt = tap_major(g, w);
    let taps = Taps::adjoint(g, &wt);
    let pad = (
        g.kh as isize - 1 - g.pad as isize,
        g.kw as isize - 1 - g.pad as isize,
    );
    per_image(
        g.batch,
        (grad, g.c_out * ho * wo),
        g.c_in * g.h * g.w,
        |gy, dx, s, par| {
            let (shape, kernel) = ((g.c_out, ho, wo), (g.c_in, g.kh, g.kw));
            correlate_image(gy, shape, pad, kernel, &tap_gemms(&taps, par), dx, s)
        },
    )
}

/// dw: the explicit path's G * im2col(x)^T, or else per tap (Cout x Cin) the sum over images
/// of G (Cout x L) * X_tap^T (L x Cin), with G the output gradient spread onto the
/// padded-width grid (zeros in the wrapped columns) so that the forward pass's strided view of
/// the padded input serves again.
fn weight_grad_cpu<T: Elem>(g: &Geom, x: &[T], grad: &[T], path: Path) -> Vec<T> {
    let (hp, wp, ho, wo, taps) = (g.hp(), g.wp(), g.ho(), g.wo(), g.taps());
    if path != Path::Implicit && gathers::<T>(g) {
        return T::weight_grad_gathered(g, x, grad);
    }
    if path == Path::Direct {
        return weight_grad_direct(g, x, grad);
    }
    if path == Path::Explicit {
        let (n, k) = (g.batch * ho * wo, g.c_in * taps);
        let (col, gy) = (im2col(g, x), swap_outer(grad, (g.batch, g.c_out, ho * wo)));
        let mut gw = vec![T::from_f64(0.); g.c_out * k];
        let dst = (&mut gw[..], View::dense(0, g.c_out, k, k));
        let lhs = (&gy[..], View::dense(0, g.c_out, n, n));
        matmul(
            dst,
            lhs,
            (&col[..], View::dense(0, k, n, n).t()),
            false,
            gemm_threads(),
        );
        return gw;
    }
    let (in_len, g_len) = (g.c_in * g.h * g.w, g.c_out * ho * wo);
    let acc_len = taps * g.c_out * g.c_in;
    let len = (ho - 1) * wp + wo;
    let image = |x: &[T], gy: &[T], acc: &mut [T], first: bool, s: &mut Scratch<T>, par| {
        let src = if g.pad == 0 {
            x
        } else {
            let pad = (g.pad as isize, g.pad as isize);
            pad_into(x, (g.c_in, g.h, g.w), pad, &mut s.padded);
            &s.padded[..]
        };
        let (gmat, g_rs) = if wo == wp {
            (gy, ho * wo)
        } else {
            s.wide.clear();
            s.wide.resize(g.c_out * len, T::from_f64(0.));
            for (row, r) in gy.chunks_exact(wo).enumerate() {
                let d = (row / ho) * len + (row % ho) * wp;
                s.wide[d..d + wo].copy_from_slice(r);
            }
            (&s.wide[..], len)
        };
        for i in 0..g.kh {
            for j in 0..g.kw {
                let t = i * g.kw + j;
                let dv = View::dense(t * g.c_out * g.c_in, g.c_out, g.c_in, g.c_in);
                let lhs = (gmat, View::dense(0, g.c_out, len, g_rs));
                let shifted = View::dense(i * wp + j, g.c_in, len, hp * wp).t();
                matmul((&mut *acc, dv), lhs, (src, shifted), !first, par);
            }
        }
    };
    let split = Split::new(g.batch);
    let mut acc = vec![T::from_f64(0.); acc_len];
    if split.bulk > 0 {
        let n = split.per_thread();
        let partials: Vec<Vec<T>> = x[..split.bulk * in_len]
            .par_chunks(n * in_len)
            .zip(grad[..split.bulk * g_len].par_chunks(n * g_len))
            .map(|(xs, gs)| {
                let (mut part, mut s) = (vec![T::from_f64(0.); acc_len], Scratch::default());
                for (k, (x, gy)) in xs
                    .chunks_exact(in_len)
                    .zip(gs.chunks_exact(g_len))
                    .enumerate()
                {
                    image(x, gy, &mut part, k == 0, &mut s, Parallelism::None);
                }
                part
            })
            .collect();
        for part in &partials {
            acc.iter_mut().zip(part).for_each(|(a, &p)| *a += p);
        }
    }
    let mut s = Scratch::default();
    let rest = x[split.bulk * in_len..]
        .chunks_exact(in_len)
        .zip(grad[split.bulk * g_len..].chunks_exact(g_len));
    for (k, (x, gy)) in rest.enumerate() {
        image(
            x,
            gy,
            &mut acc,
            split.bulk == 0 && k == 0,
            &mut s,
            gemm_threads(),
        );
    }
    // (taps, Cout, Cin) -> (Cout, Cin, kh, kw)
    let mut out = vec![T::from_f64(0.); acc_len];
    for (t, plane) in acc.chunks_exact(g.c_out * g.c_in).enumerate() {
        for (oc, &v) in plane.iter().enumerate() {
            out[oc * taps + t] = v;
        }
    }
    out
}

/// The kernel of a stride-1 convolution's adjoint: (Cout, Cin, taps) -> (Cin, Cout, taps)
/// with the taps in reverse order (2D here, 3D in `direct3d`).
pub(super) fn flipped_kernel<T: Elem>(w: &[T], c_out: usize, c_in: usize, taps: usize) -> Vec<T> {
    let mut flipped = vec![T::from_f64(0.); w.len()];
    for (o, filters) in w.chunks_exact(c_in * taps).enumerate() {
        for (i, tap) in filters.chunks_exact(taps).enumerate() {
            for (t, &v) in tap.iter().enumerate() {
                flipped[(i * c_out + o) * taps + taps - 1 - t] = v;
            }
        }
    }
    flipped
}

/// Whether a convolution runs on `gather_gemm`: its output channels fill whole vectors, and
/// the batch has enough output positions (64) to share out in tiles and to pay for the
/// transposes: V's final 4x4 convolution (one position per image) is slower on it than on
/// gemm (docs/performance.md).
fn gathers<T: Elem>(g: &Geom) -> bool {
    T::gathers(g.c_out) && enough_positions(g)
}

fn enough_positions(g: &Geom) -> bool {
    g.batch * g.ho() * g.wo() >= 64
}

/// dw on `gather_gemm`, vectorised over output channels: every (Cin, kh, kw) tap offset by
/// every output position of the batch, reduced in registers across the whole batch, where the
/// direct kernel's dot products over positions end in horizontal sums, which makes it the
/// faster of the two on V's and S's layers (docs/performance.md).
#[cfg(target_arch = "x86_64")]
fn weight_grad_gathered(g: &Geom, x: &[f32], grad: &[f32]) -> Vec<f32> {
    let (src, offsets, bases) = gathered_operands(g, x);
    let positions = g.ho() * g.wo();
    super::gather_gemm::weight_gradient(&src, &offsets, &bases, grad, g.c_out, positions, 1.)
}

/// The forward pass on `gather_gemm`: every output position of the batch by every (Cin, kh,
/// kw) tap offset.
#[cfg(target_arch = "x86_64")]
fn forward_gathered(g: &Geom, x: &[f32], w: &[f32]) -> Vec<f32> {
    use super::gather_gemm::{convolve, transposed};
    let (src, offsets, bases) = gathered_operands(g, x);
    let wt = transposed(w, g.c_out, g.c_in * g.taps(), 1.);
    convolve(&src, &offsets, &bases, &wt, g.c_out, g.ho() * g.wo())
}

/// `gather_gemm`'s operands for a convolution of `x`: the zero-padded batch, image after
/// image; each (Cin, kh, kw) tap's offset in a padded image, in the weight's order; and where
/// each output position (b, y, x) reads its (0, 0, 0) tap.
#[cfg(target_arch = "x86_64")]
fn gathered_operands(g: &Geom, x: &[f32]) -> (Vec<f32>, Vec<usize>, Vec<usize>) {
    let (hp, wp, ho, wo) = (g.hp(), g.wp(), g.ho(), g.wo());
    let (in_len, padded_len) = (g.c_in * g.h * g.w, g.c_in * hp * wp);
    let mut src = vec![0f32; g.batch * padded_len];
    src.par_chunks_mut(padded_len.max(1))
        .zip(x.par_chunks(in_len.max(1)))
        .for_each(|(dst, x)| {
            let mut one = Vec::new();
            pad_into(
                x,
                (g.c_in, g.h, g.w),
                (g.pad as isize, g.pad as isize),
                &mut one,
            );
            dst.copy_from_slice(&one);
        });
    let offsets = (0..g.c_in)
        .flat_map(|c| (0..g.kh).flat_map(move |i| (0..g.kw).map(move |j| (c * hp + i) * wp + j)))
        .collect();
    let bases = (0..g.batch)
        .flat_map(|b| (0..ho).flat_map(move |y| (0..wo).map(move |x| b * padded_len + y * wp + x)))
        .collect();
    (src, offsets, bases)
}

/// dw by the direct kernel: each thread pads its share of the images and spreads their
/// output gradients onto the padded-width grid (zeros in the wrapped columns), then every
/// weight is a dot product of a gradient row with a shifted source row, read in place; images
/// are taken a few at a time so that each tile of accumulators covers at least
/// [`DIRECT_DW_POSITIONS`] positions before its horizontal sums.
fn weight_grad_direct<T: Elem>(g: &Geom, x: &[T], grad: &[T]) -> Vec<T> {
    let (hp, wp, ho, wo) = (g.hp(), g.wp(), g.ho(), g.wo());
    let (in_len, g_len, k) = (g.c_in * g.h * g.w, g.c_out * ho * wo, g.c_in * g.taps());
    let (padded_len, len) = (g.c_in * hp * wp, (ho - 1) * wp + wo);
    let offsets: Vec<usize> = (0..g.c_in)
        .flat_map(|c| (0..g.kh).flat_map(move |i| (0..g.kw).map(move |j| (c * hp + i) * wp + j)))
        .collect();
    let per_group = weight_grad_group(len);
    let threads = rayon::current_num_threads().clamp(1, g.batch);
    let partials: Vec<Vec<T>> = (0..threads)
        .into_par_iter()
        .map(|t| {
            let images = g.batch * t / threads..g.batch * (t + 1) / threads;
            let n = images.len();
            let (mut src, mut wide, mut one) = (
                Vec::new(),
                vec![T::from_f64(0.); n * g.c_out * len],
                Vec::new(),
            );
            src.reserve(n * padded_len);
            for (i, b) in images.enumerate() {
                let pad = (g.pad as isize, g.pad as isize);
                pad_into(
                    &x[b * in_len..][..in_len],
                    (g.c_in, g.h, g.w),
                    pad,
                    &mut one,
                );
                src.extend_from_slice(&one);
                let dst = &mut wide[i * g.c_out * len..][..g.c_out * len];
                for (row, r) in grad[b * g_len..][..g_len].chunks_exact(wo).enumerate() {
                    let d = (row / ho) * len + (row % ho) * wp;
                    dst[d..d + wo].copy_from_slice(r);
                }
            }
            let mut dw = vec![T::from_f64(0.); g.c_out * k];
            let pairs: Vec<(usize, usize)> = (0..n)
                .map(|i| (i * padded_len, i * g.c_out * len))
                .collect();
            for group in pairs.chunks(per_group) {
                T::weight_grad_direct(&src, &offsets, &wide, group, (g.c_out, len, len), &mut dw);
            }
            dw
        })
        .collect();
    let mut dw = partials[0].clone();
    for part in &partials[1..] {
        dw.iter_mut().zip(part).for_each(|(a, &p)| *a += p);
    }
    dw
}

/// How many images of `len` positions (on the padded-width grid) each direct weight-gradient
/// call should take: enough positions (2048) to amortise the horizontal sums, which cost about
/// 8 of the kernel's 16-wide steps each.
pub(super) fn weight_grad_group(len: usize) -> usize {
    const POSITIONS: usize = 2048;
    POSITIONS.div_ceil(len.max(1)).max(1)
}

/// A direct-convolution kernel for f32 on AVX-512: the GEMM `dst = W * X` where row k of X is
/// `src[offsets[k]..]`, read straight from the padded image with vector loads. gemm would pack
/// X first, a copy that costs as much as the arithmetic when few output channels share each
/// input (V's small preset); here only the weight is repacked, once per call.
#[cfg(target_arch = "x86_64")]
pub(super) mod direct {
    use rayon::prelude::*;
    use std::arch::x86_64::*;

    /// A tile is ROWS output channels by VECS 16-wide vectors of positions: 24 accumulators,
    /// and per k, 3 loads and 8 broadcasts for 24 FMAs: the fastest of the shapes tried
    /// (docs/performance.md).
    const ROWS: usize = 8;
    const VECS: usize = 3;
    /// Positions per task: enough tasks to share out at batch 1.
    const CHUNK: usize = 16 * VECS * 4;
    /// Source rows per slab: 256 channels of a 3x3 kernel, the slab size that ran V's 64x64
    /// layers fastest (docs/performance.md).
    const KC: usize = 256 * 9;

    /// (rows, k) -> (rows / ROWS, k, ROWS), zero-padded to whole blocks of rows.
    pub fn pack(w: &[f32], rows: usize, k: usize) -> Vec<f32> {
        let mut out = vec![0.; rows.div_ceil(ROWS) * k * ROWS];
        for (r, row) in w.chunks_exact(k).take(rows).enumerate() {
            let block = &mut out[(r / ROWS) * k * ROWS..][..k * ROWS];
            for (kk, &v) in row.iter().enumerate() {
                block[kk * ROWS + r % ROWS] = v;
            }
        }
        out
    }

    /// `dst[r * dst_rs + n] = sum_k w[r, k] * src[offsets[k] + n]` for r < rows, n < len, with
    /// `packed` from [`pack`].
    pub fn correlate(
        src: &[f32],
        offsets: &[usize],
        packed: &[f32],
        (rows, ho, wo, ws): (usize, usize, usize, usize),
        dst: &mut [f32],
        dst_rs: usize,
        parallel: bool,
    ) {
        let (k, blocks) = (offsets.len(), rows.div_ceil(ROWS));
        // Source positions of the output grid's last row end here.
        let len = ho.saturating_sub(1) * ws + wo;
        assert!(wo <= ws, "output row wider than the source row");
        assert!(
            is_x86_feature_detected!("avx512f"),
            "direct conv needs AVX-512"
        );
        assert!(
            offsets.iter().all(|&o| o + len <= src.len()),
            "source too short"
        );
        assert!(
            packed.len() == blocks * k * ROWS,
            "weight not packed for {rows} x {k}"
        );
        assert!(
            rows == 0 || dst.len() >= (rows - 1) * dst_rs + ho * wo,
            "destination too short"
        );
        let (chunk, kc) = (CHUNK, KC);
        // Whole output rows per task.
        let per = (chunk / wo.max(1)).max(1);
        let chunks = ho.div_ceil(per);
        let dst = SharedMut(dst.as_mut_ptr());
        // A task is one chunk of positions for every row. Its source rows are taken `kc` at
        // a time, and each such slab (kc rows of about `chunk` values) is reused from the L2
        // cache by every block of output rows before the next slab is read; the partial sums
        // wait in `dst`.
        let task = |c: usize| {
            let ys = c * per..((c + 1) * per).min(ho);
            for k0 in (0..k).step_by(kc) {
                let k1 = (k0 + kc).min(k);
                for b in 0..blocks {
                    let w = &packed[(b * k + k0) * ROWS..(b * k + k1) * ROWS];
                    let rows = (rows - b * ROWS).min(ROWS);
                    // SAFETY: AVX-512 is present and every read is below offsets[k] +
                    // (ho - 1) * ws + wo <= src.len() (both asserted); task c reads and writes
                    // only its output rows ys, inside dst (asserted), so tasks never touch the
                    // same element.
                    unsafe {
                        rows_span(
                            src,
                            &offsets[k0..k1],
                            w,
                            rows,
                            (ys.clone(), ws, wo),
                            dst.at(b * ROWS * dst_rs),
                            dst_rs,
                            k0 > 0,
                        )
                    }
                }
            }
        };
        if parallel {
            (0..chunks).into_par_iter().for_each(task);
        } else {
            (0..chunks).for_each(task);
        }
    }

    /// Whether this CPU runs these kernels.
    pub fn available() -> bool {
        is_x86_feature_detected!("avx512f")
    }

    /// Rows of output gradient by offsets of source per weight-gradient tile: 24
    /// accumulators, and per 16 positions 4 + 6 loads for 24 fused multiply-adds.
    const DW_ROWS: usize = 4;
    const DW_TAPS: usize = 6;

    /// `dw[r * k + kk] += sum_(image, n < len) g[gi + r * g_rs + n] * src[si + offsets[kk] +
    /// n]` over `images` = [(si, gi)], k = offsets.len(), for r < rows.
    pub fn weight_grad(
        src: &[f32],
        offsets: &[usize],
        g: &[f32],
        images: &[(usize, usize)],
        (rows, len, g_rs): (usize, usize, usize),
        dw: &mut [f32],
    ) {
        let k = offsets.len();
        assert!(
            is_x86_feature_detected!("avx512f"),
            "direct conv needs AVX-512"
        );
        assert!(dw.len() == rows * k, "weight gradient of the wrong size");
        if rows == 0 || len == 0 {
            return;
        }
        for &(si, gi) in images {
            assert!(
                offsets.iter().all(|&o| si + o + len <= src.len()),
                "source too short"
            );
            assert!(
                gi + (rows - 1) * g_rs + len <= g.len(),
                "gradient too short"
            );
        }
        let (full_rows, full_taps) = (rows - rows % DW_ROWS, k - k % DW_TAPS);
        // A block of gradient rows stays in L1 while every block of offsets passes over it:
        // the source is re-read rows / 4 times, where the other order re-read the gradient
        // 9 Cin / 6 times, so this order is the faster on every V and S layer
        // (docs/performance.md).
        for r in (0..rows).step_by(DW_ROWS) {
            for kk in (0..k).step_by(DW_TAPS) {
                // SAFETY: AVX-512 is present, and every read is inside src and g (asserted
                // for every image, offset and row); the writes are to dw's (r.., kk..) block.
                unsafe {
                    if r < full_rows && kk < full_taps {
                        dot_tile::<DW_ROWS, DW_TAPS>(
                            src,
                            &offsets[kk..],
                            g,
                            images,
                            (r, len, g_rs),
                            dw,
                            kk,
                            k,
                        );
                    } else {
                        for r in r..(r + DW_ROWS).min(rows) {
                            for kk in kk..(kk + DW_TAPS).min(k) {
                                dot_tile::<1, 1>(
                                    src,
                                    &offsets[kk..],
                                    g,
                                    images,
                                    (r, len, g_rs),
                                    dw,
                                    kk,
                                    k,
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// One M x N block of [`weight_grad`]: rows r.., offsets `offsets[..N]`, at dw column kk.
    ///
    /// # Safety
    ///
    /// The CPU must support AVX-512F, and every read it makes must lie inside `src` and `g`:
    /// for each image `(s, gi)` of `images`, `src[s + offsets[j] ..][..len]` and
    /// `g[gi + (r + i) * g_rs ..][..len]` for `j < N`, `i < M` (the slices are read through
    /// raw pointers, unchecked). `dw[(r + i) * k + kk + j]` must be inside `dw`.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn dot_tile<const M: usize, const N: usize>(
        src: &[f32],
        offsets: &[usize],
        g: &[f32],
        images: &[(usize, usize)],
        (r, len, g_rs): (usize, usize, usize),
        dw: &mut [f32],
        kk: usize,
        k: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); N]; M];
        // One loop body for whole and partial vectors (masked loads cost the same on
        // AVX-512): a separate tail step spilled the accumulators once per image.
        let lanes = if len % 16 == 0 { 16 } else { len % 16 };
        let last = ((1u32 << lanes) - 1) as __mmask16;
        for &(si, gi) in images {
            let gp: [*const f32; M] = std::array::from_fn(|i| g.as_ptr().add(gi + (r + i) * g_rs));
            let sp: [*const f32; N] = std::array::from_fn(|j| src.as_ptr().add(si + offsets[j]));
            for n in (0..len).step_by(16) {
                let mask = if n + 16 <= len { 0xFFFF } else { last };
                let gv: [__m512; M] =
                    std::array::from_fn(|i| _mm512_maskz_loadu_ps(mask, gp[i].add(n)));
                for (j, &p) in sp.iter().enumerate() {
                    let sv = _mm512_maskz_loadu_ps(mask, p.add(n));
                    for (acc, &gv) in acc.iter_mut().zip(&gv) {
                        acc[j] = _mm512_fmadd_ps(gv, sv, acc[j]);
                    }
                }
            }
        }
        for (i, acc) in acc.iter().enumerate() {
            for (j, &a) in acc.iter().enumerate() {
                dw[(r + i) * k + kk + j] += _mm512_reduce_add_ps(a);
            }
        }
    }

    /// The output pointer, shared by tasks that write disjoint elements.
    #[derive(Clone, Copy)]
    struct SharedMut(*mut f32);
    // SAFETY: only used by `correlate`'s tasks, whose writes are disjoint.
    unsafe impl Send for SharedMut {}
    // SAFETY: as for `Send`: the tasks sharing it write disjoint elements.
    unsafe impl Sync for SharedMut {}
    impl SharedMut {
        fn at(self, offset: usize) -> *mut f32 {
            self.0.wrapping_add(offset)
        }
    }

    const _: () = assert!(VECS == 3, "rows_span dispatches on 1..=3 vectors");

    /// Output rows `ys` (each `wo` wide, read from source rows `ws` apart) in tiles of up to
    /// VECS vectors. A tile may span rows: narrow maps (16 wide: S's volume slices, V's 16x16
    /// layers) would otherwise get one vector per tile, 8 accumulators, and wait on loads.
    ///
    /// # Safety
    ///
    /// The CPU must support AVX-512F. Every source read, `src[offsets[k] + y * ws + x]` for
    /// `y` in `ys`, `x < wo`, must lie inside `src` (read unchecked), and the `rows` output rows
    /// at `dst + r * dst_rs`, positions `y * wo + x`, must be writable and touched by no other
    /// thread.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn rows_span(
        src: &[f32],
        offsets: &[usize],
        w: &[f32],
        rows: usize,
        (ys, ws, wo): (std::ops::Range<usize>, usize, usize),
        dst: *mut f32,
        dst_rs: usize,
        accumulate: bool,
    ) {
        let per_row = wo.div_ceil(16);
        // Vector i: (source offset, destination offset, lanes that hold positions).
        let vector = |i: usize| {
            let (y, v) = (ys.start + i / per_row, 16 * (i % per_row));
            let lanes = (wo - v).min(16) as u32;
            (
                y * ws + v,
                y * wo + v,
                (u32::MAX >> (32 - lanes)) as __mmask16,
            )
        };
        // In about equal tiles of whole vectors (4 = 2 + 2, not 3 + 1).
        let total = ys.len() * per_row;
        let tiles = total.div_ceil(VECS);
        let (s, d) = (src.as_ptr(), dst);
        for t in 0..tiles {
            let (v0, v1) = (total * t / tiles, total * (t + 1) / tiles);
            match v1 - v0 {
                1 => tile::<1>(
                    s,
                    offsets,
                    w,
                    std::array::from_fn(|v| vector(v0 + v)),
                    d,
                    dst_rs,
                    rows,
                    accumulate,
                ),
                2 => tile::<2>(
                    s,
                    offsets,
                    w,
                    std::array::from_fn(|v| vector(v0 + v)),
                    d,
                    dst_rs,
                    rows,
                    accumulate,
                ),
                _ => tile::<3>(
                    s,
                    offsets,
                    w,
                    std::array::from_fn(|v| vector(v0 + v)),
                    d,
                    dst_rs,
                    rows,
                    accumulate,
                ),
            }
        }
    }

    /// ROWS x V vectors of outputs: per k, V (masked) loads of the source and ROWS broadcasts
    /// of the weight feed ROWS * V fused multiply-adds. Vector v reads `src + offset + s_v` and
    /// writes `dst + r * dst_rs + d_v` under its mask, for `vectors[v] = (s_v, d_v, mask)`.
    /// With `accumulate` the tile adds onto what `dst` holds (a later slab of source rows).
    ///
    /// # Safety
    ///
    /// The CPU must support AVX-512F. For every vector `(s_v, d_v, mask)` and offset `o` of
    /// `offsets`, the lanes of `mask` at `src + o + s_v` must be readable, and those at
    /// `dst + r * dst_rs + d_v` for `r < rows` writable and touched by no other thread.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const V: usize>(
        src: *const f32,
        offsets: &[usize],
        w: &[f32],
        vectors: [(usize, usize, __mmask16); V],
        dst: *mut f32,
        dst_rs: usize,
        rows: usize,
        accumulate: bool,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; ROWS];
        if accumulate {
            for (r, acc) in acc.iter_mut().enumerate().take(rows) {
                for (a, &(_, dv, mask)) in acc.iter_mut().zip(&vectors) {
                    *a = _mm512_maskz_loadu_ps(mask, dst.add(r * dst_rs + dv));
                }
            }
        }
        for (wk, &o) in w.chunks_exact(ROWS).zip(offsets) {
            let p = src.add(o);
            let x: [__m512; V] = std::array::from_fn(|v| {
                let (sv, _, mask) = vectors[v];
                _mm512_maskz_loadu_ps(mask, p.add(sv))
            });
            for (acc, &wr) in acc.iter_mut().zip(wk) {
                let b = _mm512_set1_ps(wr);
                for (a, &x) in acc.iter_mut().zip(&x) {
                    *a = _mm512_fmadd_ps(b, x, *a);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate().take(rows) {
            for (&a, &(_, dv, mask)) in acc.iter().zip(&vectors) {
                _mm512_mask_storeu_ps(dst.add(r * dst_rs + dv), mask, a)
            }
        }
    }
}

/// Conv with equalized learning rate: the stored weight is N(0, 1) and is multiplied by
/// `sqrt(2 / fan_in)` at run time; bias starts at zero.
#[derive(Debug, Clone)]
pub struct EqualConv2d {
    weight: Tensor,
    bias: Tensor,
    scale: f64,
    padding: usize,
}

impl EqualConv2d {
    /// Tensor names `weight` (out_c, in_c, kernel, kernel) ~ N(0, 1) and `bias` (out_c) = 0.
    pub fn new(
        in_c: usize,
        out_c: usize,
        kernel: usize,
        padding: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if in_c == 0 || out_c == 0 || kernel == 0 {
            bail!("EqualConv2d: empty layer {in_c} -> {out_c}, kernel {kernel}")
        }
        let weight = vb.get_with_hints(
            (out_c, in_c, kernel, kernel),
            "weight",
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        let bias = vb.get_with_hints(out_c, "bias", Init::Const(0.))?;
        let scale = (2.0 / (in_c * kernel * kernel) as f64).sqrt();
        Ok(Self {
            weight,
            bias,
            scale,
            padding,
        })
    }

    /// The stored, unscaled weight.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// `sqrt(2 / fan_in)`.
    pub fn scale(&self) -> f64 {
        self.scale
    }

    pub fn padding(&self) -> usize {
        self.padding
    }

    /// The inference form: the scale folded into a detached copy of the weight, once, so a
    /// forward pass is just the convolution and the bias.
    pub fn folded(&self) -> Result<FoldedConv2d> {
        Ok(FoldedConv2d {
            weight: (self.weight.detach() * self.scale)?,
            bias: self.bias.detach(),
            padding: self.padding,
            winograd: None,
        })
    }
}

impl Module for EqualConv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        scaled_conv2d_with_bias(xs, &self.weight, self.scale, &self.bias, self.padding)
    }
}

impl super::ConvBeforeNorm for EqualConv2d {
    fn forward_before_norm(&self, xs: &Tensor) -> Result<Tensor> {
        scaled_conv2d(xs, &self.weight, self.scale, self.padding)
    }
}

/// An [`EqualConv2d`] frozen for inference (see [`EqualConv2d::folded`]); not differentiable
/// with respect to its parameters.
#[derive(Debug, Clone)]
pub struct FoldedConv2d {
    weight: Tensor,
    bias: Tensor,
    padding: usize,
    /// Set by [`FoldedConv2d::with_winograd`].
    winograd: Option<Winograd3x3>,
}

impl FoldedConv2d {
    /// Precomputes the Winograd F(2x2, 3x3) weights when this is a 3x3, padding-1 conv on the
    /// CPU with the channels for it to pay (see [`super::winograd`]), so that [`Self::conv`]
    /// can use them; otherwise a no-op. Worth it for weights that serve many calls: the
    /// transform reads the whole weight.
    pub fn with_winograd(mut self) -> Result<Self> {
        let suits = match self.weight.dims() {
            &[c_out, c_in, 3, 3] => self.padding == 1 && winograd::pays_off_for(c_in, c_out),
            _ => false,
        };
        if suits && self.weight.device().is_cpu() {
            self.winograd = Some(Winograd3x3::new(&self.weight)?);
        }
        Ok(self)
    }

    /// The convolution without the bias, by Winograd where it is set up and pays off.
    pub fn conv(&self, xs: &Tensor) -> Result<Tensor> {
        match &self.winograd {
            Some(w) if w.accepts(xs) => w.forward(xs),
            _ => conv2d(xs, &self.weight, self.padding),
        }
    }

    /// The effective weight, `scale * stored weight`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    pub fn padding(&self) -> usize {
        self.padding
    }
}

impl Module for FoldedConv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        match &self.winograd {
            Some(w) if w.accepts(xs) => {
                w.forward(xs)?
                    .broadcast_add(&self.bias.reshape((1, (), 1, 1))?)
            }
            _ => conv2d_with_bias(xs, &self.weight, &self.bias, self.padding),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::VarMap;

    /// Central differences of `f` at `x`, in f64.
    pub(crate) fn finite_diff(f: impl Fn(&[f64]) -> f64, x: &[f64], h: f64) -> Vec<f64> {
        let mut x = x.to_vec();
        (0..x.len())
            .map(|i| {
                let x0 = x[i];
                x[i] = x0 + h;
                let up = f(&x);
                x[i] = x0 - h;
                let down = f(&x);
                x[i] = x0;
                (up - down) / (2. * h)
            })
            .collect()
    }

    /// Max abs difference relative to the largest reference magnitude.
    pub(crate) fn assert_close(got: &[f64], want: &[f64], rtol: f64, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: length");
        let scale = want.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-30);
        let err = got
            .iter()
            .zip(want)
            .fold(0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            err <= rtol * scale,
            "{what}: max error {err:e} vs scale {scale:e} (rtol {rtol:e})"
        );
    }

    /// Deterministic values in [-1, 1) (a small LCG), so tests need no RNG state.
    pub(crate) fn values(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64) * 2. - 1.
            })
            .collect()
    }

    pub(crate) fn tensor(v: &[f64], shape: &[usize]) -> Tensor {
        Tensor::from_slice(v, shape, &Device::Cpu).unwrap()
    }

    pub(crate) fn flat(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    /// The definition: y[b,o,r,c] = sum_(i,kh,kw) w[o,i,kh,kw] * x[b,i,r+kh-p,c+kw-p] (zero outside).
    fn naive_conv(
        x: &[f64],
        xs: [usize; 4],
        w: &[f64],
        ws: [usize; 4],
        p: usize,
    ) -> (Vec<f64>, [usize; 4]) {
        let ([b, ci, h, wd], [co, _, kh, kw]) = (xs, ws);
        let (ho, wo) = (h + 2 * p + 1 - kh, wd + 2 * p + 1 - kw);
        let mut y = vec![0.; b * co * ho * wo];
        for n in 0..b {
            for o in 0..co {
                for r in 0..ho {
                    for c in 0..wo {
                        let mut acc = 0.;
                        for i in 0..ci {
                            for u in 0..kh {
                                for v in 0..kw {
                                    let (yy, xx) = (
                                        (r + u) as isize - p as isize,
                                        (c + v) as isize - p as isize,
                                    );
                                    if yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < wd
                                    {
                                        acc += w[((o * ci + i) * kh + u) * kw + v]
                                            * x[((n * ci + i) * h + yy as usize) * wd
                                                + xx as usize];
                                    }
                                }
                            }
                        }
                        y[((n * co + o) * ho + r) * wo + c] = acc;
                    }
                }
            }
        }
        (y, [b, co, ho, wo])
    }

    /// (kh, kw, padding) cases: 1x1, 3x3, 4x4, rectangular, and padding wider than the kernel.
    const CASES: [(usize, usize, usize); 8] = [
        (1, 1, 0),
        (1, 1, 1),
        (3, 3, 0),
        (3, 3, 1),
        (4, 4, 0),
        (4, 4, 1),
        (2, 3, 1),
        (3, 1, 2),
    ];

    pub(crate) fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(f)
    }

    const ALGOS: [Conv2dAlgo; 3] = [
        Conv2dAlgo::Explicit,
        Conv2dAlgo::Implicit,
        Conv2dAlgo::Direct,
    ];

    #[test]
    fn forward_matches_naive_loops() {
        // 4 output channels run gemm or the direct kernel; 32 run gather_gemm (f32) on the
        // explicit path.
        let (h, w) = (5, 7);
        for (case, &(kh, kw, p), (ci, co)) in CASES
            .iter()
            .enumerate()
            .flat_map(|(i, c)| [(3, 4), (3, 32)].map(|ch| (i, c, ch)))
        {
            // 1 thread: per-image gemms; 2 threads: whole images per thread; 3 threads with
            // B = 2: the gemm-parallel remainder.
            for (b, threads) in [(2, 1), (2, 2), (2, 3), (3, 2)] {
                let x = values(b * ci * h * w, case as u64);
                let wt = values(co * ci * kh * kw, 100 + case as u64);
                let (want, shape) = naive_conv(&x, [b, ci, h, w], &wt, [co, ci, kh, kw], p);
                for (dtype, algo) in [DType::F64, DType::F32]
                    .into_iter()
                    .flat_map(|d| ALGOS.map(|a| (d, a)))
                {
                    let xt = tensor(&x, &[b, ci, h, w]).to_dtype(dtype).unwrap();
                    let wt = tensor(&wt, &[co, ci, kh, kw]).to_dtype(dtype).unwrap();
                    let y = in_pool(threads, || conv2d_with_algo(&xt, &wt, p, algo)).unwrap();
                    let what =
                        format!("{dtype:?} {algo:?} {ci}->{co} {kh}x{kw} p{p} B{b} t{threads}");
                    assert_eq!(y.dims(), shape, "{what}");
                    let rtol = if dtype == DType::F64 { 1e-13 } else { 1e-5 };
                    assert_close(&flat(&y), &want, rtol, &what);
                }
            }
        }
    }

    #[test]
    fn direct_forward_matches_naive_loops_across_slabs_chunks_and_row_blocks() {
        // 260 * 9 source rows: two slabs; 10 output channels: a partial block of rows; a
        // 20x20 map: several chunks of positions, shared out at B = 1, per image at B = 2.
        let (ci, co, h, w, p) = (260, 10, 20, 20, 1);
        for (b, threads) in [(1, 2), (2, 2), (1, 1)] {
            let x = values(b * ci * h * w, 7);
            let wt = values(co * ci * 9, 8);
            let (want, shape) = naive_conv(&x, [b, ci, h, w], &wt, [co, ci, 3, 3], p);
            let xt = tensor(&x, &[b, ci, h, w]).to_dtype(DType::F32).unwrap();
            let wt = tensor(&wt, &[co, ci, 3, 3]).to_dtype(DType::F32).unwrap();
            for algo in [Conv2dAlgo::Direct, Conv2dAlgo::Auto] {
                let y = in_pool(threads, || conv2d_with_algo(&xt, &wt, p, algo)).unwrap();
                assert_eq!(y.dims(), shape);
                assert_close(&flat(&y), &want, 1e-5, &format!("{algo:?} B{b} t{threads}"));
            }
        }
    }

    #[test]
    fn f32_gradients_match_the_f64_explicit_path() {
        // f32 runs the AVX-512 kernels (where present): the input gradient as the flipped
        // convolution, the weight gradient as dot products for 7 output channels and on
        // gather_gemm (its tiles of 4, 2 and 1 vectors, the batch split by rows with 1 thread
        // and by positions with 2) for 64, 32 and 48, on the direct and the explicit paths;
        // 16 input channels take the explicit path's input gradient onto gather_gemm.
        // 7 output and 5 * taps source rows leave partial tiles; 13-wide rows and 3 images per
        // thread leave masked tails and groups; 1 thread and 3 images, or 2 threads and an
        // odd batch, split differently.
        let cases = [
            (3, 3, 1),
            (1, 1, 0),
            (4, 4, 0),
            (3, 3, 0),
            (3, 3, 2),
            (2, 3, 1),
        ];
        let (h, w) = (9, 13);
        let channels = [(5, 7), (5, 64), (3, 32), (4, 48), (16, 5)];
        let algos = [Conv2dAlgo::Direct, Conv2dAlgo::Explicit];
        for (case, (&(kh, kw, p), &(ci, co))) in cases
            .iter()
            .flat_map(|c| channels.iter().map(move |ch| (c, ch)))
            .enumerate()
        {
            for ((b, threads), algo) in [(3, 2), (3, 1), (6, 2)]
                .into_iter()
                .flat_map(|bt| algos.map(|a| (bt, a)))
            {
                let seed = 100 + 10 * case as u64 + b as u64;
                let (xs, ws) = ([b, ci, h, w], [co, ci, kh, kw]);
                let (ho, wo) = (h + 2 * p + 1 - kh, w + 2 * p + 1 - kw);
                let (x0, w0) = (
                    values(b * ci * h * w, seed),
                    values(co * ci * kh * kw, seed + 1),
                );
                let r = values(b * co * ho * wo, seed + 2);
                let grads = |dtype: DType, algo: Conv2dAlgo| {
                    let x = Var::from_tensor(&tensor(&x0, &xs).to_dtype(dtype).unwrap()).unwrap();
                    let wv = Var::from_tensor(&tensor(&w0, &ws).to_dtype(dtype).unwrap()).unwrap();
                    let r = tensor(&r, &[b, co, ho, wo]).to_dtype(dtype).unwrap();
                    let g = in_pool(threads, || {
                        conv2d_with_algo(&x, &wv, p, algo)?
                            .mul(&r)?
                            .sum_all()?
                            .backward()
                    })
                    .unwrap();
                    (flat(g.get(&x).unwrap()), flat(g.get(&wv).unwrap()))
                };
                let (want_x, want_w) = grads(DType::F64, Conv2dAlgo::Explicit);
                let (got_x, got_w) = grads(DType::F32, algo);
                let what = format!("{ci}->{co} {kh}x{kw} p{p} B{b} t{threads} {algo:?}");
                assert_close(&got_x, &want_x, 1e-5, &format!("dx {what}"));
                assert_close(&got_w, &want_w, 1e-5, &format!("dw {what}"));
            }
        }
    }

    #[test]
    fn strided_inputs_are_accepted() {
        let x = tensor(&values(2 * 3 * 4 * 5, 1), &[2, 3, 5, 4])
            .transpose(2, 3)
            .unwrap();
        let w = tensor(&values(2 * 3 * 9, 2), &[2, 3, 3, 3]);
        let want = x.contiguous().unwrap().conv2d(&w, 1, 1, 1, 1).unwrap();
        assert_close(
            &flat(&conv2d(&x, &w, 1).unwrap()),
            &flat(&want),
            1e-13,
            "transposed input",
        );
    }

    #[test]
    fn bad_shapes_are_errors() {
        let x = tensor(&values(2 * 3 * 4 * 4, 1), &[2, 3, 4, 4]);
        let w = |c, k| tensor(&values(2 * c * k * k, 2), &[2, c, k, k]);
        assert!(conv2d(&x, &w(2, 3), 1).is_err(), "channel mismatch");
        assert!(
            conv2d(&x, &w(3, 7), 1).is_err(),
            "kernel larger than the padded input"
        );
        assert!(
            conv2d(&x.flatten_all().unwrap(), &w(3, 3), 1).is_err(),
            "rank 1 input"
        );
    }

    #[test]
    fn empty_batch_gives_empty_output_and_zero_weight_gradient() {
        for algo in ALGOS {
            let x = var(&[], &[0, 3, 4, 4]);
            let w = var(&values(2 * 3 * 9, 2), &[2, 3, 3, 3]);
            let y = conv2d_with_algo(&x, &w, 1, algo).unwrap();
            assert_eq!(y.dims(), &[0, 2, 4, 4]);
            let grads = y.sum_all().unwrap().backward().unwrap();
            assert_eq!(
                flat(grads.get(&w).unwrap()),
                vec![0.; 2 * 3 * 9],
                "{algo:?}"
            );
        }
    }

    fn var(v: &[f64], shape: &[usize]) -> Var {
        Var::from_tensor(&tensor(v, shape)).unwrap()
    }

    #[test]
    fn first_gradients_match_finite_differences() {
        // B = 3: on 2 threads one image each, then the third with gemm's threads.
        let (b, ci, co, h, w) = (3, 2, 3, 4, 5);
        for ((case, &(kh, kw, p)), algo) in
            CASES.iter().enumerate().flat_map(|c| ALGOS.map(|a| (c, a)))
        {
            let (xs, ws) = ([b, ci, h, w], [co, ci, kh, kw]);
            let (x0, w0) = (
                values(b * ci * h * w, case as u64),
                values(co * ci * kh * kw, 7 + case as u64),
            );
            let (ho, wo) = (h + 2 * p + 1 - kh, w + 2 * p + 1 - kw);
            // A non-linear loss, so the gradients depend on where they are taken.
            let r = tensor(
                &values(b * co * ho * wo, 50 + case as u64),
                &[b, co, ho, wo],
            );
            let loss = |x: &Tensor, w: &Tensor| {
                let y = conv2d_with_algo(x, w, p, algo).unwrap();
                y.sqr().unwrap().mul(&r).unwrap().sum_all().unwrap()
            };
            let at = |x: &[f64], w: &[f64]| {
                loss(&tensor(x, &xs), &tensor(w, &ws))
                    .to_scalar::<f64>()
                    .unwrap()
            };
            let fd_x = finite_diff(|x| at(x, &w0), &x0, 1e-5);
            let fd_w = finite_diff(|w| at(&x0, w), &w0, 1e-5);
            for threads in [1, 2] {
                let (xv, wv) = (var(&x0, &xs), var(&w0, &ws));
                let grads = in_pool(threads, || loss(&xv, &wv).backward()).unwrap();
                let what = format!("{algo:?} {kh}x{kw} p{p} t{threads}");
                assert_close(
                    &flat(grads.get(&xv).unwrap()),
                    &fd_x,
                    1e-7,
                    &format!("dx {what}"),
                );
                assert_close(
                    &flat(grads.get(&wv).unwrap()),
                    &fd_w,
                    1e-7,
                    &format!("dw {what}"),
                );
            }
        }
    }

    /// Second order, the way WGAN-GP needs it: penalties on the norms of the first gradients,
    /// differentiated again with respect to both input and weight. Every op's backward is
    /// exercised: the input-gradient op's through `||dL/dx||^2`, the weight-gradient op's
    /// through `||dL/dw||^2`.
    #[test]
    fn second_gradients_match_finite_differences() {
        let (b, ci, co, h, w) = (2, 2, 2, 5, 4);
        let cases = [(3, 3, 1), (4, 4, 0), (2, 3, 1), (1, 1, 1)];
        for ((case, &(kh, kw, p)), algo) in
            cases.iter().enumerate().flat_map(|c| ALGOS.map(|a| (c, a)))
        {
            let (xs, ws) = ([b, ci, h, w], [co, ci, kh, kw]);
            let (x0, w0) = (
                values(b * ci * h * w, 20 + case as u64),
                values(co * ci * kh * kw, 30 + case as u64),
            );
            let (ho, wo) = (h + 2 * p + 1 - kh, w + 2 * p + 1 - kw);
            let r = tensor(
                &values(b * co * ho * wo, 40 + case as u64),
                &[b, co, ho, wo],
            );
            // penalty(x, w) = ||dL/dx||^2 + ||dL/dw||^2 with L = sum(r * conv(x, w)^2).
            let penalty = |x: &Var, w: &Var| -> Tensor {
                let y = conv2d_with_algo(x, w, p, algo).unwrap();
                let g = y
                    .sqr()
                    .unwrap()
                    .mul(&r)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                let gx = g.get(x).unwrap().sqr().unwrap().sum_all().unwrap();
                (gx + g.get(w).unwrap().sqr().unwrap().sum_all().unwrap()).unwrap()
            };
            let (xv, wv) = (var(&x0, &xs), var(&w0, &ws));
            let grads = penalty(&xv, &wv).backward().unwrap();
            let at = |x: &[f64], w: &[f64]| {
                penalty(&var(x, &xs), &var(w, &ws))
                    .to_scalar::<f64>()
                    .unwrap()
            };
            let fd_x = finite_diff(|x| at(x, &w0), &x0, 1e-5);
            let fd_w = finite_diff(|w| at(&x0, w), &w0, 1e-5);
            let what = format!("{algo:?} {kh}x{kw} p{p}");
            assert_close(
                &flat(grads.get(&xv).unwrap()),
                &fd_x,
                1e-7,
                &format!("d penalty / dx {what}"),
            );
            assert_close(
                &flat(grads.get(&wv).unwrap()),
                &fd_w,
                1e-7,
                &format!("d penalty / dw {what}"),
            );
        }
    }

    #[test]
    fn biased_conv_second_gradients_match_finite_differences() {
        let (b, ci, co, h, w, p) = (2, 2, 3, 4, 5, 1);
        let (xs, ws, bs) = ([b, ci, h, w], [co, ci, 3, 3], [co]);
        let (x0, w0, b0) = (
            values(b * ci * h * w, 61),
            values(co * ci * 9, 62),
            values(co, 63),
        );
        let r = tensor(&values(b * co * h * w, 64), &[b, co, h, w]);
        // The equalized-learning-rate scale inside the op: its forward against the scaled
        // weight's, then its gradients below.
        let scale = 0.7;
        let (xt, wt, bt) = (tensor(&x0, &xs), tensor(&w0, &ws), tensor(&b0, &bs));
        let want = conv2d_with_bias(&xt, &(&wt * scale).unwrap(), &bt, p).unwrap();
        let got = scaled_conv2d_with_bias(&xt, &wt, scale, &bt, p).unwrap();
        assert_close(&flat(&got), &flat(&want), 1e-14, "scaled forward");
        // penalty = ||dL/dx||^2 + ||dL/db||^2 with L = sum(r * conv(x, s w, bias)^2): the bias
        // reaches both through y, and dL/db through the channel sum.
        let penalty = |x: &Var, w: &Var, bias: &Var| -> Tensor {
            let y = scaled_conv2d_with_bias(x, w, scale, bias, p).unwrap();
            let loss = y.sqr().unwrap().mul(&r).unwrap().sum_all().unwrap();
            let g = loss.backward().unwrap();
            let gx = g.get(x).unwrap().sqr().unwrap().sum_all().unwrap();
            (gx + g.get(bias).unwrap().sqr().unwrap().sum_all().unwrap()).unwrap()
        };
        let (xv, wv, bv) = (var(&x0, &xs), var(&w0, &ws), var(&b0, &bs));
        let grads = penalty(&xv, &wv, &bv).backward().unwrap();
        let at = |x: &[f64], w: &[f64], bias: &[f64]| {
            penalty(&var(x, &xs), &var(w, &ws), &var(bias, &bs))
                .to_scalar::<f64>()
                .unwrap()
        };
        let checks = [
            (&xv, finite_diff(|x| at(x, &w0, &b0), &x0, 1e-5), "x"),
            (&wv, finite_diff(|w| at(&x0, w, &b0), &w0, 1e-5), "w"),
            (
                &bv,
                finite_diff(|bias| at(&x0, &w0, bias), &b0, 1e-5),
                "bias",
            ),
        ];
        for (v, fd, what) in checks {
            let got = flat(grads.get(v).unwrap());
            assert_close(&got, &fd, 1e-7, &format!("d penalty / d{what}"));
        }
    }

    #[test]
    fn equal_conv_scales_names_and_folds() {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu);
        let layer = EqualConv2d::new(3, 2, 3, 1, vb).unwrap();
        let names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
        assert!(
            names.contains(&"weight".into()) && names.contains(&"bias".into()),
            "{names:?}"
        );
        map.data().lock().unwrap()["bias"]
            .set(&tensor(&[0.5, -1.], &[2]))
            .unwrap();
        assert!((layer.scale() - (2f64 / 27.).sqrt()).abs() < 1e-15);

        let x = tensor(&values(2 * 3 * 4 * 5, 3), &[2, 3, 4, 5]);
        let w = flat(layer.weight())
            .iter()
            .map(|v| v * layer.scale())
            .collect::<Vec<_>>();
        let (y, shape) = naive_conv(&flat(&x), [2, 3, 4, 5], &w, [2, 3, 3, 3], 1);
        let plane = shape[2] * shape[3];
        let want: Vec<f64> = y
            .iter()
            .enumerate()
            .map(|(k, v)| v + [0.5, -1.][(k / plane) % 2])
            .collect();
        assert_close(
            &flat(&layer.forward(&x).unwrap()),
            &want,
            1e-13,
            "EqualConv2d",
        );
        assert_close(
            &flat(&layer.folded().unwrap().forward(&x).unwrap()),
            &want,
            1e-13,
            "folded",
        );
    }

    #[test]
    fn equal_conv_parameter_gradients_match_finite_differences() {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu);
        let layer = EqualConv2d::new(2, 3, 3, 1, vb).unwrap();
        let x = tensor(&values(2 * 2 * 3 * 4, 5), &[2, 2, 3, 4]);
        let r = tensor(&values(2 * 3 * 3 * 4, 6), &[2, 3, 3, 4]);
        let loss = |y: Tensor| y.sqr().unwrap().mul(&r).unwrap().sum_all().unwrap();
        let vars = map.data().lock().unwrap().clone();
        let grads = loss(layer.forward(&x).unwrap()).backward().unwrap();
        for name in ["weight", "bias"] {
            let v = &vars[name];
            let v0 = flat(v.as_tensor());
            let fd = finite_diff(
                |p| {
                    v.set(&tensor(p, v.dims())).unwrap();
                    loss(layer.forward(&x).unwrap()).to_scalar::<f64>().unwrap()
                },
                &v0,
                1e-5,
            );
            v.set(&tensor(&v0, v.dims())).unwrap();
            assert_close(&flat(grads.get(v).unwrap()), &fd, 1e-7, name);
        }
    }
}
