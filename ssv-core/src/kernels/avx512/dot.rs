//! The dot product of two f32 slices on AVX-512, for V's final 4x4 convolution at batch 1: one
//! output position per image, so each output is a weight row (4,096 long) against the image's
//! column, and the 4 MB weight streams through once per pass.

use std::arch::x86_64::*;

use crate::kernels::elem::portable_dot;

/// `sum_i a[i] b[i]` over the shorter of the two: on AVX-512 where the CPU has it, else the
/// portable loop.
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    if !is_x86_feature_detected!("avx512f") {
        return portable_dot(a, b);
    }
    let n = a.len().min(b.len());
    // SAFETY: AVX-512F is present (checked above); both pointers are valid for n floats.
    unsafe { dot_n(a.as_ptr(), b.as_ptr(), n) }
}

/// Four running sums of 16 lanes, so that consecutive fused multiply-adds do not wait on each
/// other, then a masked tail and one horizontal sum.
///
/// # Safety
///
/// The CPU must support AVX-512F, and `a` and `b` must be readable for `n` floats.
#[target_feature(enable = "avx512f")]
unsafe fn dot_n(a: *const f32, b: *const f32, n: usize) -> f32 {
    let mut acc = [_mm512_setzero_ps(); 4];
    let mut i = 0;
    while i + 64 <= n {
        for (v, acc) in acc.iter_mut().enumerate() {
            let (x, y) = (a.add(i + 16 * v), b.add(i + 16 * v));
            *acc = _mm512_fmadd_ps(_mm512_loadu_ps(x), _mm512_loadu_ps(y), *acc);
        }
        i += 64;
    }
    while i < n {
        let mask = ((1u32 << (n - i).min(16)) - 1) as __mmask16;
        let (x, y) = (
            _mm512_maskz_loadu_ps(mask, a.add(i)),
            _mm512_maskz_loadu_ps(mask, b.add(i)),
        );
        acc[0] = _mm512_fmadd_ps(x, y, acc[0]);
        i += 16;
    }
    let sum = _mm512_add_ps(_mm512_add_ps(acc[0], acc[1]), _mm512_add_ps(acc[2], acc[3]));
    _mm512_reduce_add_ps(sum)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::values;

    /// Against f64 sums, at lengths that exercise the 64-wide loop, the 16-wide tail and a
    /// partial vector (and none of them); on a CPU without AVX-512, the portable loop's.
    #[test]
    fn dots_match_f64_sums() {
        for n in [0, 1, 15, 16, 17, 63, 64, 65, 100, 4096, 4097] {
            let a: Vec<f32> = values(n, 1).into_iter().map(|v| v as f32).collect();
            let b: Vec<f32> = values(n + 3, 2).into_iter().map(|v| v as f32).collect();
            let terms = a.iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64);
            let (want, size) = terms.fold((0., 0.), |(s, z), t| (s + t, z + t.abs()));
            let got = dot(&a, &b) as f64;
            assert!(
                (got - want).abs() <= 1e-6 * (1. + size),
                "n = {n}: {got} against {want}"
            );
        }
    }
}
