//! A direct-convolution kernel for f32 on AVX-512: the GEMM `dst = W * X` where row k of X is
//! `src[offsets[k]..]`, read straight from the padded image with vector loads. gemm would pack
//! X first, a copy that costs as much as the arithmetic when few output channels share each
//! input (V's small preset); here only the weight is repacked, once per call.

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
pub(crate) fn pack(w: &[f32], rows: usize, k: usize) -> Vec<f32> {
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
pub(crate) fn correlate(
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
pub(crate) fn available() -> bool {
    is_x86_feature_detected!("avx512f")
}

/// Rows of output gradient by offsets of source per weight-gradient tile: 24
/// accumulators, and per 16 positions 4 + 6 loads for 24 fused multiply-adds.
const DW_ROWS: usize = 4;
const DW_TAPS: usize = 6;

/// `dw[r * k + kk] += sum_(image, n < len) g[gi + r * g_rs + n] * src[si + offsets[kk] +
/// n]` over `images` = [(si, gi)], k = offsets.len(), for r < rows.
pub(crate) fn weight_grad(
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
