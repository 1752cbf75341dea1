//! A GEMM whose left operand is gathered from a padded volume, vectorised over output
//! channels: `out[i, c] = sum_s src[fixed[i] + stream[s]] * b[s, c]`, for f32 on AVX-512.
//!
//! With `fixed` the output positions and `stream` the tap offsets this is a convolution's
//! forward pass (and, on the flipped kernel, its input gradient), `b` the transposed weight;
//! with `fixed` the tap offsets and `stream` the positions it is the weight gradient, `b` the
//! transposed output gradient. The direct kernels of `conv2d` put positions in the vector
//! lanes, one depth slice at a time, which leaves most lanes empty on S's 4^3 and 8^3 volumes
//! (a slice of 16 or 64 positions, rows of 4 or 8); channels fill every lane whatever the
//! volume, and any set of positions can share a tile, so no lane computes a padding column.

use rayon::prelude::*;
use std::arch::x86_64::*;

/// Stream steps per block: the block's `b` rows (STREAM x 16 VECS floats, up to 64 KB) stay
/// in L2 while every tile of a task passes over them.
const STREAM: usize = 256;

/// Whether [`gather_gemm`] takes `n` output channels: whole 16-wide vectors of them, on a CPU
/// with AVX-512.
pub(crate) fn supports(n: usize) -> bool {
    n > 0 && n.is_multiple_of(16) && is_x86_feature_detected!("avx512f")
}

/// `out[i * n + c] = sum_s src[fixed[i] + stream[s]] * b[s * n + c]` for i < fixed.len() and
/// c < n, which [`supports`] must accept.
pub(crate) fn gather_gemm(
    src: &[f32],
    fixed: &[usize],
    stream: &[usize],
    b: &[f32],
    n: usize,
) -> Vec<f32> {
    assert!(supports(n), "gather_gemm: {n} output channels");
    // Per stream step, VECS loads and ROWS broadcasts feed ROWS x VECS fused multiply-adds;
    // each shape is the fastest tried on S's layers, where more rows run out of registers
    // for the row pointers (docs/performance.md).
    match n % 64 {
        0 => tiles::<6, 4>(src, fixed, stream, b, n),
        32 => tiles::<8, 2>(src, fixed, stream, b, n),
        _ => tiles::<8, 1>(src, fixed, stream, b, n),
    }
}

/// A convolution's forward pass on [`gather_gemm`]: every output position (`bases`, image
/// after image, `positions` per image) by every tap (`offsets`), with `wt` the weight
/// transposed to (taps, n); the result channels first, (batch, n, positions).
pub(crate) fn convolve(
    src: &[f32],
    offsets: &[usize],
    bases: &[usize],
    wt: &[f32],
    n: usize,
    positions: usize,
) -> Vec<f32> {
    let out = gather_gemm(src, bases, offsets, wt, n);
    let image = (n * positions).max(1);
    let mut y = vec![0f32; out.len()];
    y.par_chunks_mut(image)
        .zip(out.par_chunks(image))
        .for_each(|(y, out)| transpose_into(out, positions, n, 1., y));
    y
}

/// A convolution's weight gradient on [`gather_gemm`], times `scale`: every tap (`offsets`) by
/// every output position (`bases`), from the output gradient `grad` (batch, n, positions);
/// the result (n, taps), the weight's layout.
pub(crate) fn weight_gradient(
    src: &[f32],
    offsets: &[usize],
    bases: &[usize],
    grad: &[f32],
    n: usize,
    positions: usize,
    scale: f32,
) -> Vec<f32> {
    let image = (n * positions).max(1);
    let mut gt = vec![0f32; grad.len()];
    gt.par_chunks_mut(image)
        .zip(grad.par_chunks(image))
        .for_each(|(gt, grad)| transpose_into(grad, n, positions, 1., gt));
    transposed(
        &gather_gemm(src, offsets, bases, &gt, n),
        offsets.len(),
        n,
        scale,
    )
}

/// [`gather_gemm`] in tiles of ROWS rows by VECS vectors of output channels.
fn tiles<const ROWS: usize, const VECS: usize>(
    src: &[f32],
    fixed: &[usize],
    stream: &[usize],
    b: &[f32],
    n: usize,
) -> Vec<f32> {
    assert!(b.len() >= stream.len() * n, "gather_gemm: b too short");
    let reach = fixed
        .iter()
        .max()
        .zip(stream.iter().max())
        .map(|(f, s)| f + s);
    assert!(
        reach.is_none_or(|r| r < src.len()),
        "gather_gemm: source too short"
    );
    let (m, rows) = (fixed.len(), fixed.len().div_ceil(ROWS) * ROWS);
    // The last tile repeats a valid row; its extra results are dropped.
    let mut fixed = fixed.to_vec();
    fixed.resize(rows, fixed.first().copied().unwrap_or(0));
    if rows == 0 {
        return Vec::new();
    }
    let threads = rayon::current_num_threads().max(1);
    let mut out = if stream.len() >= 2 * rows && threads > 1 {
        // A long stream (the weight gradient's positions, or a small map's taps): each
        // thread takes an equal share of it for every row, and the partial sums are added.
        // Shares of the rows would each re-read all of `b` and of the source, from memory
        // once they outgrow the caches. (Shares rounded up to whole blocks would leave
        // most of a short stream to one thread: 512 of 576 taps at 16x16.)
        let share = stream.len().div_ceil(threads);
        let partials: Vec<Vec<f32>> = stream
            .par_chunks(share)
            .enumerate()
            .map(|(i, stream)| {
                let mut out = vec![0f32; rows * n];
                rows_pass::<ROWS, VECS>(src, &fixed, stream, &b[i * share * n..], n, &mut out);
                out
            })
            .collect();
        let mut partials = partials.into_iter();
        let mut out = partials.next().unwrap_or_else(|| vec![0f32; rows * n]);
        for part in partials {
            out.par_chunks_mut(4096)
                .zip(part.par_chunks(4096))
                .for_each(|(o, p)| o.iter_mut().zip(p).for_each(|(o, &p)| *o += p));
        }
        out
    } else {
        // Tasks of whole tiles, a few per thread so that uneven cores even out.
        let mut out = vec![0f32; rows * n];
        let tiles = rows / ROWS;
        let tasks = (4 * threads).min(tiles).max(1);
        let per = tiles.div_ceil(tasks) * ROWS;
        out.par_chunks_mut(per * n)
            .zip(fixed.par_chunks(per))
            .for_each(|(out, fixed)| rows_pass::<ROWS, VECS>(src, fixed, stream, b, n, out));
        out
    };
    out.truncate(m * n);
    out
}

/// `out` (fixed.len() x n) = the gathered rows `fixed` times `b`, over all of `stream`, in
/// blocks of the stream whose `b` rows stay in the caches while every tile passes over them.
fn rows_pass<const ROWS: usize, const VECS: usize>(
    src: &[f32],
    fixed: &[usize],
    stream: &[usize],
    b: &[f32],
    n: usize,
    out: &mut [f32],
) {
    assert!(b.len() >= stream.len() * n && out.len() == fixed.len() * n);
    for (s0, stream) in stream
        .chunks(STREAM)
        .enumerate()
        .map(|(i, s)| (i * STREAM, s))
    {
        for c0 in (0..n).step_by(16 * VECS) {
            for (t, f) in fixed.chunks_exact(ROWS).enumerate() {
                let f: &[usize; ROWS] = f.try_into().expect("whole tiles");
                // SAFETY: AVX-512 is present (`supports`); every read is src[fixed + stream]
                // < src.len() (asserted by `tiles`) or b[(s0 + s) * n + c0 + ..16 VECS]
                // inside b (asserted), and the tile writes its own rows of `out`.
                unsafe {
                    tile::<ROWS, VECS>(
                        src.as_ptr(),
                        f,
                        stream,
                        b.as_ptr().add(s0 * n + c0),
                        n,
                        out.as_mut_ptr().add(t * ROWS * n + c0),
                        s0 > 0,
                    )
                }
            }
        }
    }
}

/// ROWS x (16 VECS) outputs at `out` (row stride n): per stream step, VECS loads of `b`
/// (row stride n) and ROWS broadcasts of the gathered source. With `accumulate` the tile adds
/// its block's sum onto what `out` holds (a later block of the stream). Each block starts
/// from zero rather than from `out`: a weight gradient's stream is every position of the
/// batch, and one running sum over all of it loses precision as the sum grows.
///
/// # Safety
///
/// The CPU must support AVX-512F. For every row `r` and stream step `s`, `src + fixed[r] +
/// stream[s]` must be readable, and so must the `16 * VECS` floats at `b + s * n`; the `ROWS`
/// rows of `16 * VECS` floats at `out + r * n` must be writable and touched by no other thread.
#[target_feature(enable = "avx512f")]
unsafe fn tile<const ROWS: usize, const VECS: usize>(
    src: *const f32,
    fixed: &[usize; ROWS],
    stream: &[usize],
    b: *const f32,
    n: usize,
    out: *mut f32,
    accumulate: bool,
) {
    let mut acc = [[_mm512_setzero_ps(); VECS]; ROWS];
    let p: [*const f32; ROWS] = std::array::from_fn(|r| src.add(fixed[r]));
    for (s, &o) in stream.iter().enumerate() {
        let bp = b.add(s * n);
        let bv: [__m512; VECS] = std::array::from_fn(|v| _mm512_loadu_ps(bp.add(16 * v)));
        for (acc, &p) in acc.iter_mut().zip(&p) {
            let a = _mm512_set1_ps(*p.add(o));
            for (acc, &bv) in acc.iter_mut().zip(&bv) {
                *acc = _mm512_fmadd_ps(a, bv, *acc);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        for (v, &a) in acc.iter().enumerate() {
            let o = out.add(r * n + 16 * v);
            let a = match accumulate {
                true => _mm512_add_ps(_mm512_loadu_ps(o), a),
                false => a,
            };
            _mm512_storeu_ps(o, a);
        }
    }
}

/// `scale` times the (rows, cols) matrix `src`, transposed: (cols, rows). Whole 16 x 16
/// blocks are transposed in registers, the edges element by element.
pub(crate) fn transposed(src: &[f32], rows: usize, cols: usize, scale: f32) -> Vec<f32> {
    let mut dst = vec![0f32; rows * cols];
    transpose_into(src, rows, cols, scale, &mut dst);
    dst
}

/// [`transposed`] into `dst`, which holds (cols, rows).
fn transpose_into(src: &[f32], rows: usize, cols: usize, scale: f32, dst: &mut [f32]) {
    assert!(src.len() >= rows * cols, "transpose: source too short");
    assert!(
        dst.len() == rows * cols,
        "transpose: destination of the wrong size"
    );
    if rows == 0 || cols == 0 {
        return;
    }
    let avx512 = is_x86_feature_detected!("avx512f");
    // Each task writes 16 whole rows of the result (16 source columns).
    dst.par_chunks_mut(16 * rows)
        .enumerate()
        .for_each(|(t, dst)| {
            let (c0, width) = (16 * t, dst.len() / rows);
            let whole = if avx512 && width == 16 {
                rows - rows % 16
            } else {
                0
            };
            for r0 in (0..whole).step_by(16) {
                // SAFETY: AVX-512 is present; rows r0..r0 + 16 and columns c0..c0 + 16 are inside
                // src (asserted), and dst holds 16 rows of `rows`.
                unsafe {
                    block16(
                        src.as_ptr().add(r0 * cols + c0),
                        cols,
                        dst.as_mut_ptr().add(r0),
                        rows,
                        scale,
                    )
                }
            }
            for r in whole..rows {
                for (i, &v) in src[r * cols + c0..][..width].iter().enumerate() {
                    dst[i * rows + r] = v * scale;
                }
            }
        });
}

/// One 16 x 16 block: `dst[i * dst_rs + j] = scale * src[j * src_rs + i]`, by 32- and 64-bit
/// interleaves within 128-bit lanes, then two rounds of lane shuffles.
///
/// # Safety
///
/// The CPU must support AVX-512F; the 16 rows of 16 floats at `src + i * src_rs` must be
/// readable, and the 16 rows of 16 floats at `dst + i * dst_rs` writable and touched by no
/// other thread.
#[target_feature(enable = "avx512f")]
unsafe fn block16(src: *const f32, src_rs: usize, dst: *mut f32, dst_rs: usize, scale: f32) {
    let s = _mm512_set1_ps(scale);
    let r: [__m512; 16] =
        std::array::from_fn(|i| _mm512_mul_ps(s, _mm512_loadu_ps(src.add(i * src_rs))));
    // a[2i], a[2i + 1]: rows 2i and 2i + 1 interleaved, (x0 y0 x1 y1) and (x2 y2 x3 y3) per lane.
    let a: [__m512; 16] = std::array::from_fn(|i| {
        let (x, y) = (r[i & !1], r[i | 1]);
        if i % 2 == 0 {
            _mm512_unpacklo_ps(x, y)
        } else {
            _mm512_unpackhi_ps(x, y)
        }
    });
    // b[4g + j], lane l: column 4l + j of rows 4g..4g + 4.
    let b: [__m512d; 16] = std::array::from_fn(|i| {
        let (g, j) = (i / 4, i % 4);
        let (x, y) = (
            _mm512_castps_pd(a[4 * g + j / 2]),
            _mm512_castps_pd(a[4 * g + 2 + j / 2]),
        );
        if j % 2 == 0 {
            _mm512_unpacklo_pd(x, y)
        } else {
            _mm512_unpackhi_pd(x, y)
        }
    });
    let b: [__m512; 16] = b.map(|v| _mm512_castpd_ps(v));
    for j in 0..4 {
        let c0 = _mm512_shuffle_f32x4::<0x44>(b[j], b[4 + j]);
        let c1 = _mm512_shuffle_f32x4::<0xEE>(b[j], b[4 + j]);
        let d0 = _mm512_shuffle_f32x4::<0x44>(b[8 + j], b[12 + j]);
        let d1 = _mm512_shuffle_f32x4::<0xEE>(b[8 + j], b[12 + j]);
        _mm512_storeu_ps(dst.add(j * dst_rs), _mm512_shuffle_f32x4::<0x88>(c0, d0));
        _mm512_storeu_ps(
            dst.add((4 + j) * dst_rs),
            _mm512_shuffle_f32x4::<0xDD>(c0, d0),
        );
        _mm512_storeu_ps(
            dst.add((8 + j) * dst_rs),
            _mm512_shuffle_f32x4::<0x88>(c1, d1),
        );
        _mm512_storeu_ps(
            dst.add((12 + j) * dst_rs),
            _mm512_shuffle_f32x4::<0xDD>(c1, d1),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transposes_every_shape_exactly() {
        for (rows, cols) in [(16, 16), (48, 32), (37, 16), (16, 21), (5, 3), (70, 45)] {
            let src: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
            let got = transposed(&src, rows, cols, 0.5);
            for r in 0..rows {
                for c in 0..cols {
                    assert_eq!(
                        got[c * rows + r],
                        0.5 * src[r * cols + c],
                        "{rows}x{cols} at ({r}, {c})"
                    );
                }
            }
        }
    }
}
