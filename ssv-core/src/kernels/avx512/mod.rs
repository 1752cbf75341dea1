//! The AVX-512 kernels (f32, x86-64; each checks the CPU at run time): the direct convolution
//! and its weight gradient, `gather_gemm`, which vectorises over output channels,
//! `narrow_gemm`, which vectorises over a narrow right operand's columns, and a dot product.
//! Binding them to f32's [`Elem`] hooks is what makes the drivers use them.

pub(crate) mod direct;
mod dot;
pub(crate) mod gather_gemm;
mod gathered;
pub(crate) mod narrow_gemm;

use super::elem::Elem;
use super::gemm::View;
use super::geom::Geom;

impl Elem for f32 {
    fn has_direct() -> bool {
        is_x86_feature_detected!("avx512f")
    }

    fn pack_direct(w: &[f32], rows: usize, k: usize) -> Vec<f32> {
        direct::pack(w, rows, k)
    }

    fn correlate_direct(
        src: &[f32],
        offsets: &[usize],
        packed: &[f32],
        shape: (usize, usize, usize, usize),
        dst: &mut [f32],
        dst_rs: usize,
        parallel: bool,
    ) {
        direct::correlate(src, offsets, packed, shape, dst, dst_rs, parallel)
    }

    fn dot(a: &[f32], b: &[f32]) -> f32 {
        dot::dot(a, b)
    }

    fn multiplies_narrow(cols: usize) -> bool {
        narrow_gemm::supports(cols)
    }

    fn narrow_gemm(dst: (&mut [f32], View), lhs: (&[f32], View), rhs: (&[f32], View)) {
        narrow_gemm::narrow_gemm(dst, lhs, rhs)
    }

    fn gathers(c_out: usize) -> bool {
        gather_gemm::supports(c_out)
    }

    fn gathered_weight(w: &[f32], c_out: usize) -> Vec<f32> {
        gather_gemm::transposed(w, c_out, w.len() / c_out, 1.)
    }

    fn forward_gathered(g: &Geom, x: &[f32], wt: &[f32]) -> Vec<f32> {
        gathered::forward(g, x, wt)
    }

    fn weight_grad_gathered(g: &Geom, x: &[f32], grad: &[f32]) -> Vec<f32> {
        gathered::weight_grad(g, x, grad)
    }

    fn weight_grad_direct(
        src: &[f32],
        offsets: &[usize],
        g: &[f32],
        images: &[(usize, usize)],
        shape: (usize, usize, usize),
        dw: &mut [f32],
    ) {
        direct::weight_grad(src, offsets, g, images, shape, dw)
    }
}
