//! The sizes of one stride-1 2D convolution, read and checked from the operands of any of its
//! three partials.

use candle_core::{bail, Result};

/// Sizes of one convolution, whichever of its three tensors they were read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Geom {
    pub(crate) batch: usize,
    pub(crate) c_in: usize,
    pub(crate) c_out: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) kh: usize,
    pub(crate) kw: usize,
    pub(crate) pad: usize,
}

impl Geom {
    pub(crate) fn hp(&self) -> usize {
        self.h + 2 * self.pad
    }
    pub(crate) fn wp(&self) -> usize {
        self.w + 2 * self.pad
    }
    pub(crate) fn ho(&self) -> usize {
        self.hp() + 1 - self.kh
    }
    pub(crate) fn wo(&self) -> usize {
        self.wp() + 1 - self.kw
    }
    pub(crate) fn taps(&self) -> usize {
        self.kh * self.kw
    }

    pub(crate) fn checked(self) -> Result<Self> {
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
    pub(crate) fn forward(x: &[usize], w: &[usize], pad: usize) -> Result<Self> {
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
    pub(crate) fn input_grad(g: &[usize], w: &[usize], pad: usize) -> Result<Self> {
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
    pub(crate) fn weight_grad(x: &[usize], g: &[usize], pad: usize) -> Result<Self> {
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
