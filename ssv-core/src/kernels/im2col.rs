//! The explicit layout's column matrix: im2col over the whole batch, and its adjoint col2im.

use rayon::prelude::*;

use super::elem::Elem;
use super::geom::Geom;

/// Calls `f(column offset, input offset, len)` for every contiguous run that im2col copies
/// from the (b, ci) input plane into channel ci's kh*kw rows of the column matrix: row
/// (ci, i, j), column (b, r, c) holds x[b, ci, r + i - p, c + j - p] (zero outside). Column
/// offsets are relative to channel ci's rows, input offsets to the plane.
pub(crate) fn patch_runs(g: &Geom, b: usize, mut f: impl FnMut(usize, usize, usize)) {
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

pub(crate) fn im2col<T: Elem>(g: &Geom, x: &[T]) -> Vec<T> {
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
pub(crate) fn col2im<T: Elem>(g: &Geom, col: &[T]) -> Vec<T> {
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
