//! The SSV losses, one function per term, named as in the paper (Sec. 3-4; docs/method.md,
//! "Losses").
//!
//! V step: [`l_dis`] (WGAN with drift and gradient penalty) or [`l_dis_logistic`] with
//! [`r1_penalty`], [`l_sv`], [`l_imc`], [`l_sym`]. S step: [`l_adv`] or [`l_adv_logistic`],
//! [`l_sv_pair`], [`l_fc`]. Each returns an unweighted scalar (or a pair of
//! scalars for the style and viewpoint parts); the weights of [`crate::config::LossWeights`]
//! are applied by the trainer so that every term can be logged on its own scale.

use candle_core::{Result, Tensor, Var};
use ssv_core::double_backward;
use ssv_core::viewpoint::{viewpoint_loss, ViewpointTargets};
use ssv_core::{VOutput, ViewpointNet};

use crate::perceptual::Perceptual;

/// Keeps the norm's gradient finite where the critic's input gradient vanishes.
const NORM_EPS: f64 = 1e-12;

/// The two parts of a self-supervised style-and-viewpoint loss.
#[derive(Debug, Clone)]
pub struct StyleViewpoint {
    /// Mean squared error between the style code and V's estimate of it.
    pub style: Tensor,
    /// Eq. 2 between the viewpoint and V's estimate, summed over the angles.
    pub viewpoint: Tensor,
}

/// The parts of `L_dis`, unweighted.
#[derive(Debug, Clone)]
pub struct DisTerms {
    /// `-mean(c_real) + mean(c_fake)`.
    pub wasserstein: Tensor,
    /// `mean(c_real^2)`: keeps the critic's values from drifting (the released code's term).
    pub drift: Tensor,
    /// `mean((||grad_x c(x_hat)|| - 1)^2)`; `None` on a step that skips it (see
    /// [`crate::config::TrainConfig::gradient_penalty_every`]).
    pub gradient_penalty: Option<Tensor>,
}

/// `L_dis`: V as the WGAN critic of real images against S's images.
///
/// `fake` must not need gradients (S is frozen in the V step); `eps` (B,) in [0, 1] places the
/// penalty's interpolates `x_hat = eps * real + (1 - eps) * fake`; without `eps` the penalty
/// is skipped.
pub fn l_dis(
    v: &ViewpointNet,
    c_real: &Tensor,
    c_fake: &Tensor,
    real: &Tensor,
    fake: &Tensor,
    eps: Option<&Tensor>,
) -> Result<DisTerms> {
    Ok(DisTerms {
        wasserstein: (c_fake.mean_all()? - c_real.mean_all()?)?,
        drift: c_real.sqr()?.mean_all()?,
        gradient_penalty: eps
            .map(|eps| gradient_penalty(v, real, fake, eps))
            .transpose()?,
    })
}

/// WGAN-GP's penalty (Gulrajani et al. 2017): its gradient with respect to V's weights goes
/// through `grad_x c`, a double backward, whose inner backward
/// [`ssv_core::double_backward::input_gradient`] sets up and checks.
pub fn gradient_penalty(
    v: &ViewpointNet,
    real: &Tensor,
    fake: &Tensor,
    eps: &Tensor,
) -> Result<Tensor> {
    let b = real.dim(0)?;
    let eps = eps.reshape((b, 1, 1, 1))?.to_dtype(real.dtype())?;
    let x_hat = (fake.detach() + real.detach().sub(&fake.detach())?.broadcast_mul(&eps)?)?;
    let norm = (critic_input_gradient_sq_norms(v, &x_hat)? + NORM_EPS)?.sqrt()?;
    (norm - 1.0)?.sqr()?.mean_all()
}

/// R1 (Mescheder et al. 2018): `mean ||grad_x c(x)||^2` over real images `x`, the penalty of
/// StyleGAN2's logistic game (weighted `gamma / 2` by the trainer). Like
/// [`gradient_penalty`], its weight gradient is a double backward through
/// [`ssv_core::double_backward::input_gradient`].
pub fn r1_penalty(v: &ViewpointNet, real: &Tensor) -> Result<Tensor> {
    critic_input_gradient_sq_norms(v, &real.detach())?.mean_all()
}

/// (B,) `||grad_x c(x)||^2` per image, differentiable with respect to V's weights.
fn critic_input_gradient_sq_norms(v: &ViewpointNet, x: &Tensor) -> Result<Tensor> {
    let x = Var::from_tensor(x)?;
    let score = v.forward(x.as_tensor())?.score;
    let grad = double_backward::input_gradient(&score.sum_all()?, x.as_tensor())?;
    grad.sqr()?.flatten_from(1)?.sum(1)
}

/// `softplus(x) = ln(1 + e^x)`, written `max(x, 0) + ln(1 + e^-|x|)` so that it neither
/// overflows for large `x` nor loses its value for very negative `x`.
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?
}

/// The logistic critic loss, `mean softplus(-c_real) + mean softplus(c_fake)`: the negative
/// log-likelihood of telling real (c > 0) from synthetic (c < 0) with `sigmoid(c)`.
pub fn l_dis_logistic(c_real: &Tensor, c_fake: &Tensor) -> Result<Tensor> {
    softplus(&c_real.neg()?)?.mean_all()? + softplus(c_fake)?.mean_all()?
}

/// S's non-saturating logistic loss, `mean softplus(-c(S(v, z)))`: its gradient stays large
/// where the critic confidently rejects S's images, unlike the minimax `-softplus(c)`.
pub fn l_adv_logistic(c_fake: &Tensor) -> Result<Tensor> {
    softplus(&c_fake.neg()?)?.mean_all()
}

/// Mean squared error between two style codes (B, style_dim).
fn style_mse(estimate: &Tensor, target: &Tensor) -> Result<Tensor> {
    estimate.sub(target)?.sqr()?.mean_all()
}

/// `L_sv`: V's estimate of the style and viewpoint S rendered image `I_s = S(v_s, z_s)` from.
pub fn l_sv(out: &VOutput, style: &Tensor, targets: &ViewpointTargets) -> Result<StyleViewpoint> {
    Ok(StyleViewpoint {
        style: style_mse(&out.style, style)?,
        viewpoint: viewpoint_loss(&out.heads, targets)?,
    })
}

/// `L_sv,pair`: [`l_sv`] on the triple batch `(z0, v0), (z0, v1), (z1, v0)` of
/// [`crate::sampling::PairBatch`], which makes S keep style and viewpoint apart: changing one
/// factor must leave V's estimate of the other unchanged.
pub fn l_sv_pair(
    out: &VOutput,
    style: &Tensor,
    targets: &ViewpointTargets,
) -> Result<StyleViewpoint> {
    l_sv(out, style, targets)
}

/// `L_imc`: `mean(1 - cos(Phi(I), Phi(I_hat)))` between real images and S's reconstructions of
/// them from V's estimates.
pub fn l_imc(phi: &dyn Perceptual, real: &Tensor, reconstructed: &Tensor) -> Result<Tensor> {
    let a = phi.features(real)?.flatten_from(1)?;
    let b = phi.features(reconstructed)?.flatten_from(1)?;
    let dot = (&a * &b)?.sum(1)?;
    let norms = (a.sqr()?.sum(1)?.sqrt()? * b.sqr()?.sum(1)?.sqrt()?)?;
    let cos = (dot / (norms + NORM_EPS)?)?;
    cos.affine(-1.0, 1.0)?.mean_all()
}

/// `L_sym`: V's estimate for the mirror image `flip(I)` against its estimate for `I`, flipped
/// and detached (azimuth and tilt negated). `with_style` adds the paper's
/// `||z_hat - z_hat*||^2` (the released code leaves it out).
pub fn l_sym(out: &VOutput, out_mirrored: &VOutput, with_style: bool) -> Result<Tensor> {
    let targets = out.heads.flipped_targets_detached()?;
    let viewpoint = viewpoint_loss(&out_mirrored.heads, &targets)?;
    match with_style {
        true => viewpoint + style_mse(&out_mirrored.style, &out.style.detach())?,
        false => Ok(viewpoint),
    }
}

/// `L_adv`: S's generator loss against the critic V, `-mean(c(S(v, z)))`.
pub fn l_adv(c_fake: &Tensor) -> Result<Tensor> {
    c_fake.mean_all()?.neg()
}

/// `L_fc`: smooth L1 between `S(v*, z)` and the mirrored, detached `S(v, z)`, with
/// `v* = (-a, e, -t)`: a mirror-symmetric object seen from the mirrored viewpoint looks like
/// the mirror image.
pub fn l_fc(flipped_view: &Tensor, images: &Tensor) -> Result<Tensor> {
    smooth_l1(flipped_view, &flip_horizontal(images)?.detach())
}

/// Horizontal mirror of (B, C, H, W) images.
pub fn flip_horizontal(images: &Tensor) -> Result<Tensor> {
    images.contiguous()?.flip(&[3])
}

/// Huber loss with threshold 1 (PyTorch's `smooth_l1_loss`), averaged over all elements.
pub fn smooth_l1(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let abs = a.sub(b)?.abs()?;
    let quadratic = abs.clamp(0.0, 1.0)?;
    // |d| < 1: 0.5 d^2; otherwise 0.5 + (|d| - 1) = |d| - 0.5.
    ((quadratic.sqr()? * 0.5)? + (abs - &quadratic)?)?.mean_all()
}
