//! What the convolution ops share: which partial of the trilinear form
//! `T(x, w, g) = <conv(x, w), g>` an op computes, and how each partial's backward is the other
//! two, so that gradients are exact to any order (conv2d's ops and direct3d's).

use candle_core::{CustomOp2, Result, Tensor};
use std::cell::Cell;

use super::bias::channel_sum;
use super::flag::with_flag_set;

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

/// The gradient `f` of the weight or bias `t` for the incoming gradient `grad`, or zeros inside
/// [`with_input_gradients_only`] (candle's backward needs a gradient for every tracked input).
///
/// A variable's gradient is computed from the forward activations, so it would keep their
/// graph alive; when `grad` carries no graph (candle's detaching backward) it is detached, as
/// candle's own ops leave it.
pub(crate) fn parameter_gradient(
    t: &Tensor,
    grad: &Tensor,
    f: &dyn Fn() -> Result<Tensor>,
) -> Result<Tensor> {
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

/// Which partial of the trilinear form `T(x, w, g) = <conv(x, w), g>` a convolution op
/// computes (conv2d's and direct3d's ops share it).
#[derive(Debug, Clone, Copy)]
pub(crate) enum Kind {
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
    pub(crate) fn backward(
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
pub(crate) fn biased_backward(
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
