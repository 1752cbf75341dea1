//! A single-threaded f32 GEMM for a right operand of few columns, vectorised over those
//! columns: Winograd's 16 products at batch 1, where an 8x8 map has 16 tiles, and V's 3x3
//! convolution of a 4x4 map, 16 positions. gemm's kernels put the left operand's rows in the
//! vector lanes and cover 6 columns per pass, so a 16-column product reads the left operand
//! (the weights, far larger than the rest) three times, from beyond the caches; here every
//! weight is read once and broadcast against all 16 columns, held in one register.

use std::arch::x86_64::*;

use crate::kernels::gemm::{check_product, View};

/// The widest right operand taken, one 8x8 map's Winograd tiles or one 4x4 map's positions:
/// at 64 columns (a 16x16 map) gemm's packed kernels were already 1.4-1.7x faster on the
/// official V's 512-channel layers (docs/performance.md).
const MAX_COLUMNS: usize = 16;

/// Whether [`narrow_gemm`] takes a right operand of `cols` columns on this CPU.
pub(crate) fn supports(cols: usize) -> bool {
    cols <= MAX_COLUMNS && is_x86_feature_detected!("avx512f")
}

/// `dst = lhs * rhs` on one thread; `rhs` and `dst` must have unit column stride, and the
/// CPU AVX-512 and `rhs` at most 16 columns ([`supports`]).
pub(crate) fn narrow_gemm(dst: (&mut [f32], View), lhs: (&[f32], View), rhs: (&[f32], View)) {
    let ((d, dv), (l, lv), (r, rv)) = (dst, lhs, rhs);
    check_product("narrow gemm", (d.len(), dv), (l.len(), lv), (r.len(), rv));
    assert!(
        dv.cs == 1 && rv.cs == 1 && rv.cols <= MAX_COLUMNS && is_x86_feature_detected!("avx512f"),
        "narrow gemm: unit column strides and at most {MAX_COLUMNS} columns"
    );
    let (m, n, k) = (dv.rows, dv.cols, lv.cols);
    if m == 0 || n == 0 {
        return;
    }
    let mask = ((1u32 << n) - 1) as __mmask16;
    let mut i0 = 0;
    while i0 < m {
        let block = (
            d.as_mut_ptr().wrapping_add(dv.offset + i0 * dv.rs),
            l.as_ptr().wrapping_add(lv.offset + i0 * lv.rs),
            r.as_ptr().wrapping_add(rv.offset),
        );
        let strides = (dv.rs, lv.rs, lv.cs, rv.rs);
        // SAFETY: AVX-512F is present (asserted above). The block's ROWS <= m - i0 rows (by the
        // match) of dst and lhs lie inside the checked views: rows below m, reduction steps
        // below k, and only the mask's columns (below n) loaded or stored. dst is borrowed
        // mutably, so no other thread writes it.
        i0 += unsafe {
            match m - i0 {
                24.. => block_rows::<24>(block, strides, k, mask),
                16.. => block_rows::<16>(block, strides, k, mask),
                8.. => block_rows::<8>(block, strides, k, mask),
                _ => block_rows::<1>(block, strides, k, mask),
            }
        };
    }
}

/// ROWS rows of `dst` over the columns of `mask`: per reduction step one load of
/// `rhs`'s row and ROWS broadcasts of `lhs`, into ROWS accumulators. Returns ROWS.
/// (Prefetching assumes unit or small column strides of `lhs`, as a row-major weight has.)
///
/// # Safety
///
/// The CPU must support AVX-512F. For r < ROWS, p < k and the columns set in `mask`:
/// `lhs + r * lhs_rs + p * lhs_cs` and `rhs + p * rhs_rs + column` must be readable and
/// `dst + r * dst_rs + column` writable, by no other thread.
#[target_feature(enable = "avx512f")]
unsafe fn block_rows<const ROWS: usize>(
    (dst, lhs, rhs): (*mut f32, *const f32, *const f32),
    (dst_rs, lhs_rs, lhs_cs, rhs_rs): (usize, usize, usize, usize),
    k: usize,
    mask: __mmask16,
) -> usize {
    let mut acc = [_mm512_setzero_ps(); ROWS];
    for p in 0..k {
        // The weights stream from beyond L2, ROWS rows at once, which the hardware
        // prefetchers do not all follow: ask for each row's cache line 64 steps ahead (a hint,
        // so a line past the end costs nothing and faults nothing).
        if p % 16 == 0 {
            for r in 0..ROWS {
                let ahead = lhs.wrapping_add(r * lhs_rs + (p + 64) * lhs_cs);
                _mm_prefetch::<_MM_HINT_T0>(ahead.cast());
            }
        }
        let b = _mm512_maskz_loadu_ps(mask, rhs.add(p * rhs_rs));
        let a = lhs.add(p * lhs_cs);
        for (r, acc) in acc.iter_mut().enumerate() {
            *acc = _mm512_fmadd_ps(_mm512_set1_ps(*a.add(r * lhs_rs)), b, *acc);
        }
    }
    for (r, &acc) in acc.iter().enumerate() {
        _mm512_mask_storeu_ps(dst.add(r * dst_rs), mask, acc);
    }
    ROWS
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::values;

    /// Against a plain triple loop in f64, on views that start inside their slices and have
    /// row strides wider than their rows, with a guard row before and after the output, so
    /// that a read or write outside a view (or a dropped tail row or column) shows; the left
    /// operand row-major and, as a transposed view, column-major.
    #[test]
    fn products_match_naive_loops() {
        if !is_x86_feature_detected!("avx512f") {
            assert!(!supports(1));
            return;
        }
        let values =
            |len, seed| -> Vec<f32> { values(len, seed).into_iter().map(|v| v as f32).collect() };
        for (m, n, k) in [
            (256, 16, 128),
            (37, 5, 3),
            (24, 16, 9),
            (9, 11, 33),
            (50, 16, 2313),
            (1, 1, 1),
        ] {
            for transposed in [false, true] {
                let (a, lhs) = match transposed {
                    false => (values(2 + m * (k + 3), 1), View::dense(2, m, k, k + 3)),
                    true => (values(2 + k * (m + 1), 1), View::dense(2, k, m, m + 1).t()),
                };
                let (ldb, ldc) = (n + 5, n + 2);
                let b = values(3 + k * ldb, 2);
                let mut c = vec![f32::NAN; (m + 2) * ldc];
                narrow_gemm(
                    (&mut c, View::dense(ldc, m, n, ldc)),
                    (&a, lhs),
                    (&b, View::dense(3, k, n, ldb)),
                );
                let what = format!("{m}x{n}x{k}, transposed lhs {transposed}");
                for (row, c) in c.chunks_exact(ldc).enumerate() {
                    for (j, &got) in c.iter().enumerate() {
                        if !(1..=m).contains(&row) || j >= n {
                            assert!(got.is_nan(), "{what}: wrote outside at ({row}, {j})");
                            continue;
                        }
                        let i = row - 1;
                        let terms = (0..k).map(|p| {
                            a[lhs.offset + i * lhs.rs + p * lhs.cs] as f64
                                * b[3 + p * ldb + j] as f64
                        });
                        let (want, size) =
                            terms.fold((0., 0.), |(s, z), t: f64| (s + t, z + t.abs()));
                        // f32 rounding grows with the terms' magnitudes; a lost term (typically
                        // 0.1-0.3) would be hundreds of times this.
                        assert!(
                            (got as f64 - want).abs() <= 1e-6 * (1. + size),
                            "{what} at ({i}, {j}): {got} against {want}"
                        );
                    }
                }
            }
        }
    }
}
