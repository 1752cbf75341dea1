//! 2D convolutions on `gather_gemm`: the padded batch, every tap's offset and every output
//! position's base, and the forward pass and weight gradient on them.

use rayon::prelude::*;

use super::gather_gemm;
use crate::kernels::geom::Geom;
use crate::kernels::layout::pad_into;

/// dw on `gather_gemm`, vectorised over output channels: every (Cin, kh, kw) tap offset by
/// every output position of the batch, reduced in registers across the whole batch, where the
/// direct kernel's dot products over positions end in horizontal sums, which makes it the
/// faster of the two on V's and S's layers (docs/performance.md).
pub(crate) fn weight_grad(g: &Geom, x: &[f32], grad: &[f32]) -> Vec<f32> {
    let (src, offsets, bases) = gathered_operands(g, x);
    let positions = g.ho() * g.wo();
    gather_gemm::weight_gradient(&src, &offsets, &bases, grad, g.c_out, positions, 1.)
}

/// The forward pass on `gather_gemm`: every output position of the batch by every (Cin, kh,
/// kw) tap offset, with `wt` the weight transposed to (Cin kh kw, Cout).
pub(crate) fn forward(g: &Geom, x: &[f32], wt: &[f32]) -> Vec<f32> {
    assert_eq!(wt.len(), g.c_out * g.c_in * g.taps(), "gathered weight");
    let (src, offsets, bases) = gathered_operands(g, x);
    gather_gemm::convolve(&src, &offsets, &bases, wt, g.c_out, g.ho() * g.wo())
}

/// `gather_gemm`'s operands for a convolution of `x`: the zero-padded batch, image after
/// image; each (Cin, kh, kw) tap's offset in a padded image, in the weight's order; and where
/// each output position (b, y, x) reads its (0, 0, 0) tap.
pub(crate) fn gathered_operands(g: &Geom, x: &[f32]) -> (Vec<f32>, Vec<usize>, Vec<usize>) {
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
