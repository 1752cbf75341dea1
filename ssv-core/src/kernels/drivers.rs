//! The CPU drivers of the three partials of a 2D convolution (forward, input gradient, weight
//! gradient): each picks the kernels for its path (explicit im2col, implicit GEMM, direct,
//! gathered) and lays the operands out for them.

use gemm::Parallelism;
use rayon::prelude::*;

use super::elem::Elem;
use super::gemm::{gemm_threads, matmul, View};
use super::geom::Geom;
use super::im2col::{col2im, im2col};
use super::implicit::{correlate_image, per_image, tap_gemms, Scratch, Split, Taps};
use super::layout::{flipped_kernel, pad_into, swap_outer, tap_major};

/// [`Conv2dAlgo`] resolved for one op.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Path {
    Explicit,
    Implicit,
    Direct,
}

/// [`Conv2dAlgo::Auto`]'s switch, in output pixels over the whole batch. Below it the kh*kw
/// per-image GEMMs of the implicit path are too thin to pay for their calls, and one GEMM with
/// K = Cin*kh*kw over all images (using the weight in its own layout) wins; above it the
/// im2col copy, 1 / (2 Cout) of the work, no longer pays for itself. The value is where the
/// two layouts change places on V's shapes (docs/performance.md).
pub(crate) const EXPLICIT_MAX_COLUMNS: usize = 1024;

/// The path [`Conv2dAlgo::Auto`] takes for a convolution.
pub(crate) fn auto_path<T: Elem>(g: &Geom) -> Path {
    // A 1x1 unpadded conv already is one GEMM on the input as it lies.
    let pointwise = g.taps() == 1 && g.pad == 0;
    if !pointwise && g.batch * g.ho() * g.wo() <= EXPLICIT_MAX_COLUMNS {
        Path::Explicit
    } else if !pointwise && T::has_direct() {
        // Large maps: the direct kernel reads the padded image in place, where gemm would
        // pack each tap's shifted copy of it first.
        Path::Direct
    } else {
        Path::Implicit
    }
}

/// Whether the forward pass on [`Conv2dAlgo::Auto`] runs on `gather_gemm`.
pub(crate) fn auto_forward_gathers<T: Elem>(g: &Geom) -> bool {
    auto_path::<T>(g) == Path::Explicit && gathers::<T>(g)
}

/// Input channels up to which an unpadded 1x1 convolution runs as [`pointwise_from_few`].
const FEW_CHANNELS: usize = 4;

/// An unpadded 1x1 convolution as `y[b, o] = sum_i w[o, i] x[b, i]` over whole rows of
/// pixels, each (image, output channel) row a task.
fn pointwise_from_few<T: Elem>(g: &Geom, x: &[T], w: &[T]) -> Vec<T> {
    let spatial = g.h * g.w;
    let mut y = vec![T::from_f64(0.); g.batch * g.c_out * spatial];
    y.par_chunks_mut(spatial.max(1))
        .enumerate()
        .for_each(|(row, y)| {
            let (b, o) = (row / g.c_out, row % g.c_out);
            for i in 0..g.c_in {
                let wi = w[o * g.c_in + i];
                let xi = &x[(b * g.c_in + i) * spatial..][..spatial];
                y.iter_mut().zip(xi).for_each(|(y, &x)| *y += wi * x);
            }
        });
    y
}

/// Output positions over the batch up to which the explicit path takes one dot product per
/// output instead of a GEMM.
const FEW_COLUMNS: usize = 4;

/// Output channels per task of the explicit path's narrow GEMM: two of its 24-row blocks, a
/// few tasks per thread on V's 256 and 512 channels.
const NARROW_ROWS: usize = 48;

pub(crate) fn forward_cpu<T: Elem>(g: &Geom, x: &[T], w: &[T], path: Path) -> Vec<T> {
    let (spatial, k) = (g.ho() * g.wo(), g.c_in * g.taps());
    let pad = (g.pad as isize, g.pad as isize);
    let (shape, kernel) = ((g.c_in, g.h, g.w), (g.c_out, g.kh, g.kw));
    match path {
        // Small maps: gather_gemm fills its vectors with output channels where gemm would
        // pack an im2col copy of every tap.
        Path::Explicit if gathers::<T>(g) => {
            T::forward_gathered(g, x, &T::gathered_weight(w, g.c_out))
        }
        // V's final 4x4 convolution: one output position per image, so each output is the
        // dot product of a weight row with the image's column, which gemm computes on one
        // thread.
        Path::Explicit if g.batch * spatial <= FEW_COLUMNS => {
            let n = g.batch * spatial;
            let col = swap_outer(&im2col(g, x), (k, n, 1)).into_owned();
            let mut y = vec![T::from_f64(0.); g.c_out * n];
            y.par_chunks_mut(n * 8).enumerate().for_each(|(t, y)| {
                for (r, y) in y.chunks_exact_mut(n).enumerate() {
                    let w = &w[(t * 8 + r) * k..][..k];
                    for (y, col) in y.iter_mut().zip(col.chunks_exact(k)) {
                        *y = T::dot(w, col);
                    }
                }
            });
            swap_outer(&y, (g.c_out, g.batch, spatial)).into_owned()
        }
        // V's 3x3 convolution of a 4x4 map at batch 1: gemm would read the large weight several
        // times over for a product this narrow; the narrow GEMM reads it once, in row blocks
        // shared among the threads.
        Path::Explicit if T::multiplies_narrow(g.batch * spatial) => {
            let n = g.batch * spatial;
            let (col, mut y) = (im2col(g, x), vec![T::from_f64(0.); g.c_out * n]);
            y.par_chunks_mut(NARROW_ROWS * n)
                .enumerate()
                .for_each(|(t, y)| {
                    let rows = y.len() / n;
                    let dst = (y, View::dense(0, rows, n, n));
                    let lhs = (w, View::dense(t * NARROW_ROWS * k, rows, k, k));
                    T::narrow_gemm(dst, lhs, (&col[..], View::dense(0, k, n, n)));
                });
            swap_outer(&y, (g.c_out, g.batch, spatial)).into_owned()
        }
        Path::Explicit => {
            let n = g.batch * spatial;
            let (col, mut y) = (im2col(g, x), vec![T::from_f64(0.); g.c_out * n]);
            let dst = (&mut y[..], View::dense(0, g.c_out, n, n));
            let lhs = (w, View::dense(0, g.c_out, k, k));
            let rhs = (&col[..], View::dense(0, k, n, n));
            matmul(dst, lhs, rhs, false, gemm_threads());
            swap_outer(&y, (g.c_out, g.batch, spatial)).into_owned()
        }
        // V's stem: a pointwise conv from the 3 colour channels is a few multiply-adds per
        // output, where gemm, packing for a deep reduction, would spend several times that.
        Path::Implicit if g.taps() == 1 && g.pad == 0 && g.c_in <= FEW_CHANNELS => {
            pointwise_from_few(g, x, w)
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
pub(crate) fn input_grad_cpu<T: Elem>(g: &Geom, grad: &[T], w: &[T], path: Path) -> Vec<T> {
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
pub(crate) fn weight_grad_cpu<T: Elem>(g: &Geom, x: &[T], grad: &[T], path: Path) -> Vec<T> {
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

/// Whether a convolution runs on `gather_gemm`: its output channels fill whole vectors, and
/// the batch has enough output positions (64) to share out in tiles and to pay for the
/// transposes: V's final 4x4 convolution (one position per image) is slower on it than on
/// gemm (docs/performance.md).
pub(crate) fn gathers<T: Elem>(g: &Geom) -> bool {
    T::gathers(g.c_out) && enough_positions(g)
}

pub(crate) fn enough_positions(g: &Geom) -> bool {
    g.batch * g.ho() * g.wo() >= 64
}

/// dw by the direct kernel: each thread pads its share of the images and spreads their
/// output gradients onto the padded-width grid (zeros in the wrapped columns), then every
/// weight is a dot product of a gradient row with a shifted source row, read in place; images
/// are taken a few at a time so that each tile of accumulators covers at least
/// [`DIRECT_DW_POSITIONS`] positions before its horizontal sums.
pub(crate) fn weight_grad_direct<T: Elem>(g: &Geom, x: &[T], grad: &[T]) -> Vec<T> {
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
pub(crate) fn weight_grad_group(len: usize) -> usize {
    const POSITIONS: usize = 2048;
    POSITIONS.div_ceil(len.max(1)).max(1)
}
