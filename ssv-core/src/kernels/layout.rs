//! Copies between the layouts the kernels want: zero padding, the batch and channel axes
//! swapped, and the weight rearranged tap-major or flipped for the adjoint.

use std::borrow::Cow;

use super::elem::Elem;
use super::geom::Geom;

/// Zero-pads (c, h, w) by `ph` rows and `pw` columns on each side into `dst`; negative amounts
/// crop instead. Returns the new (h, w).
pub(crate) fn pad_into<T: Elem>(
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

/// (Cout, Cin, kh, kw) -> (kh, kw, Cout, Cin): each tap's matrix contiguous, so that packing it
/// for gemm reads whole cache lines instead of one value in kh * kw.
pub(crate) fn tap_major<T: Elem>(g: &Geom, w: &[T]) -> Vec<T> {
    let taps = g.taps();
    (0..taps)
        .flat_map(|t| w[t..].iter().step_by(taps).copied())
        .collect()
}

/// (a, b, s) -> (b, a, s), between the batch-major layout of tensors and the channel-major
/// one of the explicit GEMM's columns.
pub(crate) fn swap_outer<T: Elem>(v: &[T], (a, b, s): (usize, usize, usize)) -> Cow<'_, [T]> {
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

/// The kernel of a stride-1 convolution's adjoint: (Cout, Cin, taps) -> (Cin, Cout, taps)
/// with the taps in reverse order (2D here, 3D in `direct3d`).
pub(crate) fn flipped_kernel<T: Elem>(w: &[T], c_out: usize, c_in: usize, taps: usize) -> Vec<T> {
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
