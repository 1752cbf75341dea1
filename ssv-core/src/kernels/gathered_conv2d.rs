//! A 2D convolution whose weight is laid out once for the gathered GEMM, for V's inference
//! graph (docs/method.md, "Networks": the 3x3 convolutions of supplementary Table 4 on maps of
//! 32x32 and below at small batches).
//!
//! `conv2d` transposes the weight on every call that takes the gathered path (see
//! `drivers::forward_cpu`), a pass over the weight that at batch 1 costs a noticeable part of
//! those layers' time (docs/performance.md, "Batch 1 on one core"); a frozen V serves
//! thousands of calls with one weight. The result is the same op on the same kernel, so it
//! equals `conv2d`'s exactly.

use std::sync::Arc;

use candle_core::{bail, CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};

use super::drivers::auto_forward_gathers;
use super::elem::Elem;
use super::geom::Geom;

/// A convolution's weight (f32, on the CPU) in the gathered GEMM's layout. Cheap to clone.
#[derive(Debug, Clone)]
pub struct GatheredConv2d {
    wt: Arc<Vec<f32>>,
    /// (Cout, Cin, kh, kw).
    dims: [usize; 4],
    padding: usize,
}

impl GatheredConv2d {
    /// Whether `conv2d` would run the forward pass of `xs` with `weight` on the gathered GEMM:
    /// f32 on the CPU, a CPU with the kernel, and a map small enough for it.
    pub fn takes(xs: &Tensor, weight: &Tensor, padding: usize) -> bool {
        let on_cpu_f32 = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
        on_cpu_f32(xs)
            && on_cpu_f32(weight)
            && Geom::forward(xs.dims(), weight.dims(), padding)
                .is_ok_and(|g| auto_forward_gathers::<f32>(&g))
    }

    /// From a (Cout, Cin, kh, kw) f32 weight on the CPU, for inputs that [`Self::takes`].
    pub fn new(weight: &Tensor, padding: usize) -> Result<Self> {
        let (c_out, c_in, kh, kw) = weight.dims4()?;
        let w = weight
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        if !f32::gathers(c_out) {
            bail!("gathered conv2d: no gathered GEMM for {c_out} output channels on this CPU")
        }
        Ok(Self {
            wt: Arc::new(f32::gathered_weight(&w, c_out)),
            dims: [c_out, c_in, kh, kw],
            padding,
        })
    }

    /// The convolution of `xs` (B, Cin, H, W) with the weight, no bias; `xs` must be one that
    /// [`Self::takes`]. Not differentiable.
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        xs.contiguous()?.apply_op1(self.clone())
    }
}

impl CustomOp1 for GatheredConv2d {
    fn name(&self) -> &'static str {
        "ssv-gathered-conv2d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = Geom::forward(layout.dims(), &self.dims, self.padding)?;
        let (CpuStorage::F32(x), Some((start, end))) = (storage, layout.contiguous_offsets())
        else {
            bail!("{}: contiguous f32 input expected", self.name())
        };
        if !auto_forward_gathers::<f32>(&g) {
            bail!(
                "{}: input {:?} does not take the gathered path",
                self.name(),
                layout.dims()
            )
        }
        // One hand-over to the thread pool for the whole op (see conv2d's `ConvOp::run`).
        let out = rayon::scope(|_| f32::forward_gathered(&g, &x[start..end], &self.wt));
        Ok((
            CpuStorage::F32(out),
            (g.batch, g.c_out, g.ho(), g.wo()).into(),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conv2d::conv2d;
    use crate::test_support::{tensor, values};

    #[test]
    fn equals_conv2d_where_it_takes_the_input() {
        let w = tensor(&values(32 * 16 * 9, 1), &[32, 16, 3, 3])
            .to_dtype(DType::F32)
            .unwrap();
        let small = tensor(&values(2 * 16 * 8 * 8, 2), &[2, 16, 8, 8])
            .to_dtype(DType::F32)
            .unwrap();
        if !f32::gathers(32) {
            assert!(!GatheredConv2d::takes(&small, &w, 1));
            return;
        }
        assert!(GatheredConv2d::takes(&small, &w, 1));
        let got = GatheredConv2d::new(&w, 1).unwrap().forward(&small).unwrap();
        let want = conv2d(&small, &w, 1).unwrap();
        assert_eq!(got.dims(), want.dims());
        let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap();
        assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.);
        // A 64x64 map takes the direct kernel; 15 output channels fill no vector; f64 and a
        // 1x1 kernel (a plain GEMM) take other paths.
        let large = Tensor::zeros((1, 16, 64, 64), DType::F32, small.device()).unwrap();
        assert!(!GatheredConv2d::takes(&large, &w, 1));
        assert!(!GatheredConv2d::takes(
            &small,
            &w.narrow(0, 0, 15).unwrap(),
            1
        ));
        let f64s = (
            small.to_dtype(DType::F64).unwrap(),
            w.to_dtype(DType::F64).unwrap(),
        );
        assert!(!GatheredConv2d::takes(&f64s.0, &f64s.1, 1));
        let pointwise = w.narrow(2, 0, 1).unwrap().narrow(3, 0, 1).unwrap();
        assert!(!GatheredConv2d::takes(&small, &pointwise, 0));
    }
}
