//! The element types the convolution kernels run on, and the fast paths each type has on this
//! CPU (the AVX-512 ones are bound to f32 in `avx512`).

use candle_core::WithDType;

use super::gemm::View;
use super::geom::Geom;

/// The element types gemm runs on.
pub(crate) trait Elem: WithDType {
    /// Whether [`Elem::correlate_direct`] has a kernel for this type on this CPU.
    fn has_direct() -> bool {
        false
    }

    /// Weights (rows, k) in the direct kernel's layout.
    fn pack_direct(_w: &[Self], _rows: usize, _k: usize) -> Vec<Self> {
        unreachable!("no direct kernel")
    }

    /// `dst[r, n] = sum_k w[r, k] * src[offsets[k] + n]` for r < rows, n < len.
    #[allow(clippy::too_many_arguments)]
    fn correlate_direct(
        _src: &[Self],
        _offsets: &[usize],
        _packed: &[Self],
        _shape: (usize, usize, usize, usize),
        _dst: &mut [Self],
        _dst_rs: usize,
        _parallel: bool,
    ) {
        unreachable!("no direct kernel")
    }

    /// `sum_i a[i] b[i]` over the shorter of the two.
    fn dot(a: &[Self], b: &[Self]) -> Self {
        portable_dot(a, b)
    }

    /// Whether [`Elem::narrow_gemm`] takes a right operand of `cols` columns on this CPU.
    fn multiplies_narrow(_cols: usize) -> bool {
        false
    }

    /// `dst = lhs * rhs` on one thread, vectorised over `rhs`'s few columns, where
    /// [`Elem::multiplies_narrow`].
    fn narrow_gemm(_dst: (&mut [Self], View), _lhs: (&[Self], View), _rhs: (&[Self], View)) {
        unreachable!("no narrow gemm")
    }

    /// Whether `gather_gemm` runs this type's convolutions with `c_out` output channels on
    /// this CPU (whole vectors of them).
    fn gathers(_c_out: usize) -> bool {
        false
    }

    /// The weight (`c_out`, Cin kh kw) laid out for [`Elem::forward_gathered`] (transposed).
    fn gathered_weight(_w: &[Self], _c_out: usize) -> Vec<Self> {
        unreachable!("no gather_gemm")
    }

    /// The forward pass on `gather_gemm` ([`forward_gathered`]), where [`Elem::gathers`], on
    /// the weight from [`Elem::gathered_weight`].
    fn forward_gathered(_g: &Geom, _x: &[Self], _wt: &[Self]) -> Vec<Self> {
        unreachable!("no gather_gemm")
    }

    /// The weight gradient on `gather_gemm` ([`weight_grad_gathered`]), where
    /// [`Elem::gathers`].
    fn weight_grad_gathered(_g: &Geom, _x: &[Self], _grad: &[Self]) -> Vec<Self> {
        unreachable!("no gather_gemm")
    }

    /// `dw[r, k] += sum_(image, n) g_image[r, n] * src_image[offsets[k] + n]` for r < rows,
    /// n < len, over `images` = (source offset, gradient offset) pairs, the gradient's rows
    /// `g_rs` apart.
    fn weight_grad_direct(
        _src: &[Self],
        _offsets: &[usize],
        _g: &[Self],
        _images: &[(usize, usize)],
        _shape: (usize, usize, usize),
        _dw: &mut [Self],
    ) {
        unreachable!("no direct kernel")
    }
}

impl Elem for f64 {}

/// Without x86-64 there are no AVX-512 kernels: f32 takes the generic paths.
#[cfg(not(target_arch = "x86_64"))]
impl Elem for f32 {}

/// `sum_i a[i] b[i]` in 16 running sums, which the compiler keeps in vector registers.
pub(crate) fn portable_dot<T: Elem>(a: &[T], b: &[T]) -> T {
    let zero = T::from_f64(0.);
    let mut lanes = [zero; 16];
    let (a16, b16) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail = a16
        .remainder()
        .iter()
        .zip(b16.remainder())
        .fold(zero, |s, (&x, &y)| s + x * y);
    for (a, b) in a16.zip(b16) {
        for ((l, &x), &y) in lanes.iter_mut().zip(a).zip(b) {
            *l += x * y;
        }
    }
    lanes.iter().fold(tail, |s, &l| s + l)
}
