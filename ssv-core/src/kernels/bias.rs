//! Per-channel bias and its gradient, the sum of the output gradient over every axis but the
//! channel axis (1) of a (B, C, spatial...) map.
//!
//! candle's `broadcast_add` records a broadcast whose backward is `sum_keepdim` over
//! (0, 2, 3...), a strided single-threaded reduction and a visible share of a training
//! iteration (docs/performance.md). [`channel_sum`] reads each (b, c) plane once,
//! contiguously, with the channels in parallel; the convolutions add their bias in place (see
//! `add_in_place`) and use it for the bias gradient.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

/// Adds `bias[c]` to every element of channel `c` of the contiguous (B, C, plane) map `ys`.
pub(crate) fn add_in_place<T: WithDType>(ys: &mut [T], bias: &[T], plane: usize) {
    if plane == 0 || bias.is_empty() {
        return;
    }
    let channels = bias.len();
    ys.par_chunks_mut(plane).enumerate().for_each(|(i, ys)| {
        let b = bias[i % channels];
        ys.iter_mut().for_each(|y| *y += b);
    });
}

/// `xs` (B, C, spatial...) summed over every axis but 1: (C). Differentiable (its gradient
/// broadcasts back).
pub fn channel_sum(xs: &Tensor) -> Result<Tensor> {
    if xs.rank() < 2 {
        bail!(
            "channel_sum: expected (B, C, spatial...), got {:?}",
            xs.dims()
        )
    }
    if xs.device().is_cpu() && matches!(xs.dtype(), DType::F32 | DType::F64) {
        xs.contiguous()?.apply_op1(ChannelSum)
    } else {
        let dims: Vec<usize> = (0..xs.rank()).filter(|&d| d != 1).collect();
        xs.sum(dims)
    }
}

struct ChannelSum;

impl CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "ssv-channel-sum"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            bail!("{}: input must be contiguous", self.name())
        };
        let dims = layout.dims();
        let (channels, plane) = (dims[1], dims[2..].iter().product::<usize>());
        let out = match storage {
            CpuStorage::F32(x) => CpuStorage::F32(sums(&x[start..end], channels, plane)),
            CpuStorage::F64(x) => CpuStorage::F64(sums(&x[start..end], channels, plane)),
            _ => bail!(
                "{}: f32 or f64 expected, got {:?}",
                self.name(),
                storage.dtype()
            ),
        };
        Ok((out, channels.into()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let mut shape = vec![1; arg.rank()];
        shape[1] = arg.dim(1)?;
        grad.reshape(shape)?.broadcast_as(arg.shape()).map(Some)
    }
}

fn sums<T: WithDType>(x: &[T], channels: usize, plane: usize) -> Vec<T> {
    let stride = channels * plane;
    let batch = x.len().checked_div(stride).unwrap_or(0);
    (0..channels)
        .into_par_iter()
        .map(|c| {
            (0..batch).fold(T::zero(), |acc, b| {
                let start = b * stride + c * plane;
                acc + plane_sum(&x[start..start + plane])
            })
        })
        .collect()
}

/// Sixteen interleaved partial sums: they vectorise, and each adds up a sixteenth of the
/// plane, which also keeps the rounding error below a single running sum's.
fn plane_sum<T: WithDType>(x: &[T]) -> T {
    const LANES: usize = 16;
    let mut acc = [T::zero(); LANES];
    let chunks = x.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (a, &v) in acc.iter_mut().zip(chunk) {
            *a += v;
        }
    }
    let head = acc.iter().fold(T::zero(), |s, &a| s + a);
    tail.iter().fold(head, |s, &v| s + v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{assert_close, flat, tensor, values};
    use candle_core::Var;

    #[test]
    fn channel_sum_matches_a_loop_for_every_rank_and_odd_sizes() {
        for shape in [
            vec![3, 5],
            vec![2, 3, 7],
            vec![2, 4, 5, 3],
            vec![3, 2, 2, 3, 17],
        ] {
            let n: usize = shape.iter().product();
            let v = values(n, 7);
            let (c, plane) = (shape[1], shape[2..].iter().product::<usize>());
            let mut want = vec![0f64; c];
            for (i, x) in v.iter().enumerate() {
                want[(i / plane) % c] += x;
            }
            for dtype in [DType::F64, DType::F32] {
                let xs = tensor(&v, &shape).to_dtype(dtype).unwrap();
                let got = flat(&channel_sum(&xs).unwrap());
                let tol = if dtype == DType::F64 { 1e-14 } else { 1e-6 };
                assert_close(&got, &want, tol, &format!("{shape:?} {dtype:?}"));
            }
        }
    }

    #[test]
    fn add_in_place_adds_each_channel_its_bias() {
        let (b, c, plane) = (2, 3, 5);
        let mut ys = values(b * c * plane, 3);
        let bias = [1.0, -2.0, 0.5];
        let want: Vec<f64> = ys
            .iter()
            .enumerate()
            .map(|(i, y)| y + bias[(i / plane) % c])
            .collect();
        add_in_place(&mut ys, &bias, plane);
        assert_close(&ys, &want, 1e-15, "bias");
    }

    #[test]
    fn channel_sum_gradient_broadcasts_back_and_differentiates_again() {
        let xs = Var::from_tensor(&tensor(&values(2 * 3 * 4, 1), &[2, 3, 4])).unwrap();
        let w = tensor(&[1.0, -3.0, 2.0], &[3]);
        // d/dx <w, channel_sum(x)^2> = 2 w_c s_c for every element of channel c.
        let s = channel_sum(&xs).unwrap();
        let loss = (s.sqr().unwrap() * &w).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let got = flat(grads.get(&xs).unwrap());
        let sv = flat(&s);
        let want: Vec<f64> = (0..24)
            .map(|i| 2. * [1.0, -3.0, 2.0][(i / 4) % 3] * sv[(i / 4) % 3])
            .collect();
        assert_close(&got, &want, 1e-14, "gradient");
        // Second order: the sum of that gradient is 2 w_c * 8 s_c summed; its gradient to x is
        // 2 w_c * 8 everywhere in channel c.
        let inner = grads.get(&xs).unwrap().sum_all().unwrap();
        let second = flat(inner.backward().unwrap().get(&xs).unwrap());
        let want: Vec<f64> = (0..24)
            .map(|i| 16. * [1.0, -3.0, 2.0][(i / 4) % 3])
            .collect();
        assert_close(&second, &want, 1e-14, "second order");
    }
}
