//! Implicit GEMM: each kernel tap's product with a strided view of the padded image, with no
//! im2col copy, image by image over the thread pool.

use gemm::Parallelism;
use rayon::prelude::*;

use super::elem::Elem;
use super::gemm::{gemm_threads, matmul, View};
use super::geom::Geom;
use super::layout::pad_into;

/// Per-thread work buffers, reused from image to image.
pub(crate) struct Scratch<T> {
    pub(crate) padded: Vec<T>,
    pub(crate) wide: Vec<T>,
}

impl<T> Default for Scratch<T> {
    fn default() -> Self {
        Self {
            padded: Vec::new(),
            wide: Vec::new(),
        }
    }
}

/// Kernel taps as matrices: tap `(i, j)` is `views[i * kw + j]` into `weight`.
pub(crate) struct Taps<'a, T> {
    pub(crate) weight: &'a [T],
    pub(crate) views: Vec<View>,
    pub(crate) kh: usize,
    pub(crate) kw: usize,
}

impl<'a, T> Taps<'a, T> {
    /// W_(i,j) (Cout x Cin) of a tap-major weight (see [`tap_major`]).
    pub(crate) fn forward(g: &Geom, tap_major: &'a [T]) -> Self {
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
    pub(crate) fn adjoint(g: &Geom, tap_major: &'a [T]) -> Self {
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

/// The product of one image's kernel taps with its padded source: `engine(src, (hs, ws),
/// dst, dst_rs, len)` fills the first `len` columns of each row of `dst`, on the padded-width
/// grid.
pub(crate) type Engine<'a, T> = dyn Fn(&[T], (usize, usize), &mut [T], usize, usize) + Sync + 'a;

/// One image of `out (rows, hs-kh+1, ws-kw+1) = sum_(i,j) tap(i,j) * shift_(i,j)(pad(src))`,
/// `src` being (channels, h, w): pads, lets `engine` compute on the padded-width grid, and
/// drops the wrapped-around columns.
pub(crate) fn correlate_image<T: Elem>(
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
pub(crate) fn tap_gemms<'a, T: Elem>(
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
pub(crate) struct Split {
    pub(crate) threads: usize,
    pub(crate) bulk: usize,
}

impl Split {
    pub(crate) fn new(batch: usize) -> Self {
        let threads = rayon::current_num_threads().max(1);
        Self {
            threads,
            bulk: batch - batch % threads,
        }
    }
    pub(crate) fn per_thread(&self) -> usize {
        self.bulk / self.threads
    }
}

/// Runs `f(image_in, image_out, scratch, parallelism)` for every image of the batch.
pub(crate) fn per_image<T: Elem>(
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
