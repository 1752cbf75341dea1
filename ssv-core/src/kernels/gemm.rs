//! The GEMM every convolution path ends in: a bounds-checked wrapper around the `gemm` crate
//! on strided views, and its threading.

use gemm::Parallelism;

use super::elem::Elem;

/// A strided matrix inside a slice: element (r, c) at `offset + r * rs + c * cs`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct View {
    pub(crate) offset: usize,
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
}

impl View {
    pub(crate) fn dense(offset: usize, rows: usize, cols: usize, rs: usize) -> Self {
        Self {
            offset,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }
    pub(crate) fn t(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }
    pub(crate) fn fits(&self, len: usize) -> bool {
        self.rows == 0
            || self.cols == 0
            || self.offset + (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < len
    }
}

/// Panics unless the views make a product `dst = lhs * rhs` and each lies inside its slice (of
/// the length given): the check that keeps a raw kernel's reads and writes in bounds.
pub(crate) fn check_product(
    what: &str,
    (d, dv): (usize, View),
    (l, lv): (usize, View),
    (r, rv): (usize, View),
) {
    assert!(
        dv.rows == lv.rows && lv.cols == rv.rows && rv.cols == dv.cols,
        "{what} shapes {dv:?} {lv:?} {rv:?}"
    );
    assert!(
        dv.fits(d) && lv.fits(l) && rv.fits(r),
        "{what} view out of bounds"
    );
}

/// `dst = lhs * rhs`, or `dst += lhs * rhs` when `accumulate`. Each view is checked against its
/// slice, which is what keeps the raw gemm call in bounds.
pub(crate) fn matmul<T: Elem>(
    dst: (&mut [T], View),
    lhs: (&[T], View),
    rhs: (&[T], View),
    accumulate: bool,
    par: Parallelism,
) {
    let ((d, dv), (l, lv), (r, rv)) = (dst, lhs, rhs);
    check_product("gemm", (d.len(), dv), (l.len(), lv), (r.len(), rv));
    let (one, zero) = (T::from_f64(1.), T::from_f64(0.));
    // SAFETY: all three views lie inside their slices (checked above), `dst` is borrowed
    // mutably and so overlaps neither operand, and `Elem` admits only f32 and f64.
    unsafe {
        gemm::gemm(
            dv.rows,
            dv.cols,
            lv.cols,
            d.as_mut_ptr().add(dv.offset),
            dv.cs as isize,
            dv.rs as isize,
            accumulate,
            l.as_ptr().add(lv.offset),
            lv.cs as isize,
            lv.rs as isize,
            r.as_ptr().add(rv.offset),
            rv.cs as isize,
            rv.rs as isize,
            if accumulate { one } else { zero },
            one,
            false,
            false,
            false,
            par,
        )
    }
}

/// gemm's own threading, for work that is not split by image.
pub(crate) fn gemm_threads() -> Parallelism {
    match rayon::current_num_threads() {
        0 | 1 => Parallelism::None,
        n => Parallelism::Rayon(n),
    }
}
