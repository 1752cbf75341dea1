//! S's 3D convolutions (stride 1, cubic kernel; docs/method.md, "Networks") on the direct
//! AVX-512 kernels of `avx512::direct`, for f32 on the CPU: [`super::conv3d`] routes here when
//! [`supports`] says so.
//!
//! In a zero-padded (Cin, Dp, Hp, Wp) volume, output (z, y, x) reads tap (ci, dz, dy, dx) at
//! `z Hp Wp + y Wp + x + ((ci Dp + dz) Hp + dy) Wp + dx`: a per-tap offset plus a base on the
//! slice's padded-width grid, which is exactly what the 2D direct kernel computes, one output
//! depth slice at a time. The stacked-taps formulation in `conv3d` builds a (kd Cin)-channel
//! copy of every volume and permutes it back, a large part of the convolution's own cost on
//! S's 16^3 volumes (docs/performance.md); this reads the padded volume in place.
//!
//! Forward, input gradient and weight gradient are the partials of one trilinear form, each
//! a custom op whose backward is expressed through the other two (as in conv2d), so the
//! gradients are exact to any order.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::avx512::direct;
use super::avx512::gather_gemm::{self, transposed};
use super::bias::add_in_place;
use super::drivers::weight_grad_group;
use super::layout::flipped_kernel;
use super::partials::{biased_backward, Kind};

/// Whether [`conv3d`] takes this convolution: f32 on a CPU with AVX-512, a cubic kernel and
/// padding below its size (the input gradient pads by `k - 1 - p`).
pub(super) fn supports(xs: &Tensor, weight: &Tensor, padding: usize) -> bool {
    let cubic = matches!(weight.dims(), &[_, _, k, kh, kw] if k == kh && k == kw && padding < k);
    cubic
        && xs.device().is_cpu()
        && weight.device().is_cpu()
        && xs.dtype() == DType::F32
        && weight.dtype() == DType::F32
        && direct::available()
}

/// (B, Cin, D, H, W) * scale (Cout, Cin, k, k, k) (+ bias (Cout)), zero padding `padding`,
/// for inputs [`supports`] accepts; the scale is applied inside the op (see conv2d's
/// `scaled_conv2d_with_bias`).
pub(super) fn conv3d(
    xs: &Tensor,
    weight: &Tensor,
    scale: f64,
    bias: Option<&Tensor>,
    padding: usize,
) -> Result<Tensor> {
    let op = Conv3dOp {
        kind: Kind::Forward,
        padding,
        scale,
    };
    let (xs, weight) = (xs.contiguous()?, weight.contiguous()?);
    match bias {
        Some(bias) => xs.apply_op3(&weight, &bias.contiguous()?, BiasedConv3d(op)),
        None => xs.apply_op2(&weight, op),
    }
}

/// Sizes of one convolution, from the operands of any of its three kinds.
#[derive(Debug, Clone, Copy)]
struct Geom {
    batch: usize,
    c_in: usize,
    c_out: usize,
    /// Input volume (D, H, W).
    size: [usize; 3],
    k: usize,
    pad: usize,
}

impl Geom {
    fn padded(&self) -> [usize; 3] {
        self.size.map(|s| s + 2 * self.pad)
    }
    fn out(&self) -> [usize; 3] {
        self.padded().map(|s| s + 1 - self.k)
    }
    fn taps(&self) -> usize {
        self.k.pow(3)
    }

    fn new(kind: Kind, a: &[usize], b: &[usize], pad: usize) -> Result<Self> {
        let (&[a0, a1, a2, a3, a4], &[b0, b1, b2, b3, b4]) = (a, b) else {
            bail!("conv3d: rank-5 operands expected, got {a:?} and {b:?}")
        };
        let grown = |o: usize, k: usize| (o + k).checked_sub(1 + 2 * pad);
        let (batch, c_in, c_out, size, k) = match kind {
            // (x, w)
            Kind::Forward => (a0, a1, b0, [a2, a3, a4], b2),
            // (g, w): the input is the output grown by k - 1 - 2p.
            Kind::InputGrad => {
                let size = [a2, a3, a4].map(|o| grown(o, b2));
                let [Some(d), Some(h), Some(w)] = size else {
                    bail!("conv3d input grad: gradient {a:?} too small for kernel {b:?}")
                };
                (a0, b1, a1, [d, h, w], b2)
            }
            // (x, g): the kernel is what the input has beyond the output.
            Kind::WeightGrad => (
                a0,
                a1,
                b1,
                [a2, a3, a4],
                (a2 + 2 * pad + 1).saturating_sub(b2),
            ),
        };
        let g = Self {
            batch,
            c_in,
            c_out,
            size,
            k,
            pad,
        };
        let consistent = match kind {
            Kind::Forward => b1 == a1 && b3 == k && b4 == k,
            Kind::InputGrad => b0 == a1,
            Kind::WeightGrad => b0 == a0 && g.out() == [b2, b3, b4],
        };
        if !consistent || k == 0 || pad >= k || g.padded().iter().any(|&s| s < k) {
            bail!("conv3d {kind:?}: inconsistent operands {a:?} and {b:?} for padding {pad}")
        }
        Ok(g)
    }

    /// Source offsets of every (ci, dz, dy, dx) tap in a padded volume, in the weight's order.
    fn offsets(&self) -> Vec<usize> {
        let ([dp, hp, wp], k) = (self.padded(), self.k);
        (0..self.c_in)
            .flat_map(|c| {
                (0..k).flat_map(move |dz| {
                    (0..k).flat_map(move |dy| {
                        (0..k).map(move |dx| ((c * dp + dz) * hp + dy) * wp + dx)
                    })
                })
            })
            .collect()
    }

    /// The input gradient's geometry: a convolution of the output gradient, padded by
    /// `k - 1 - p`, with the flipped kernel whose channels trade places.
    fn adjoint(&self) -> Self {
        Self {
            c_in: self.c_out,
            c_out: self.c_in,
            size: self.out(),
            pad: self.k - 1 - self.pad,
            ..*self
        }
    }
}

/// Zero-pads one (c, d, h, w) volume by `p` on every side into `dst`.
fn pad_volume(src: &[f32], c: usize, size: [usize; 3], p: usize, dst: &mut Vec<f32>) {
    dst.clear();
    dst.resize(c * size.map(|s| s + 2 * p).iter().product::<usize>(), 0.);
    pad_volume_into(src, size, p, dst);
}

/// [`pad_volume`] into a zeroed slice of the padded size.
fn pad_volume_into(src: &[f32], [d, h, w]: [usize; 3], p: usize, dst: &mut [f32]) {
    let (dp, hp, wp) = (d + 2 * p, h + 2 * p, w + 2 * p);
    for (plane, rows) in src.chunks_exact(h * w).enumerate() {
        let (ch, z) = (plane / d, plane % d);
        for (y, row) in rows.chunks_exact(w).enumerate() {
            let at = ((ch * dp + z + p) * hp + y + p) * wp + p;
            dst[at..at + w].copy_from_slice(row);
        }
    }
}

/// Whether a convolution takes `gather_gemm` rather than the direct kernels: its output
/// channels fill whole vectors, and, for the forward kernel (which the input gradient also
/// runs), its rows are too narrow (under 16) to fill the direct kernels' position lanes. The
/// weight gradient takes it at every size: its dot products over positions finish in
/// horizontal sums, where the gathered GEMM accumulates across the whole batch in registers,
/// which makes it the faster on every S layer (docs/performance.md).
fn takes_gather(g: &Geom, kind: Kind) -> bool {
    let narrow = g.out()[2] < 16;
    gather_gemm::supports(g.c_out) && (narrow || matches!(kind, Kind::WeightGrad))
}

/// Every image zero-padded by `p` into one buffer, image after image.
fn pad_batch(x: &[f32], g: &Geom) -> Vec<f32> {
    let in_len = g.c_in * g.size.iter().product::<usize>();
    let volume = g.c_in * g.padded().iter().product::<usize>();
    let mut out = vec![0f32; g.batch * volume];
    out.par_chunks_mut(volume.max(1))
        .zip(x.par_chunks(in_len.max(1)))
        .for_each(|(dst, src)| pad_volume_into(src, g.size, g.pad, dst));
    out
}

/// Where each output position (b, z, y, x) of the batch reads its (0, 0, 0, 0) tap in
/// [`pad_batch`]'s buffer.
fn position_bases(g: &Geom) -> Vec<usize> {
    let ([_, hp, wp], [od, oh, ow]) = (g.padded(), g.out());
    let volume = g.c_in * g.padded().iter().product::<usize>();
    let mut bases = Vec::with_capacity(g.batch * od * oh * ow);
    for b in 0..g.batch {
        for z in 0..od {
            for y in 0..oh {
                bases.extend((0..ow).map(|x| b * volume + (z * hp + y) * wp + x));
            }
        }
    }
    bases
}

/// The forward on `gather_gemm`, from the transposed weight (Cin k^3, Cout).
fn forward_gather(g: &Geom, x: &[f32], wt: &[f32]) -> Vec<f32> {
    let positions = g.out().iter().product();
    let (src, bases) = (pad_batch(x, g), position_bases(g));
    gather_gemm::convolve(&src, &g.offsets(), &bases, wt, g.c_out, positions)
}

/// The weight gradient on `gather_gemm`, times `scale`.
fn weight_grad_gather(g: &Geom, x: &[f32], grad: &[f32], scale: f32) -> Vec<f32> {
    let positions = g.out().iter().product();
    let (src, bases) = (pad_batch(x, g), position_bases(g));
    gather_gemm::weight_gradient(&src, &g.offsets(), &bases, grad, g.c_out, positions, scale)
}

/// The convolution of `x` with `scale * w`.
fn forward(g: &Geom, x: &[f32], w: &[f32], scale: f32) -> Vec<f32> {
    let k = g.c_in * g.taps();
    if takes_gather(g, Kind::Forward) {
        return forward_gather(g, x, &transposed(w, g.c_out, k, scale));
    }
    let scaled: Vec<f32>;
    let w = if scale == 1. {
        w
    } else {
        scaled = w.iter().map(|&v| v * scale).collect();
        &scaled
    };
    let ([d, h, wd], [_, hp, wp], [od, oh, ow]) = (g.size, g.padded(), g.out());
    let (in_len, out_len, slice) = (g.c_in * d * h * wd, g.c_out * od * oh * ow, oh * ow);
    let (offsets, packed) = (g.offsets(), direct::pack(w, g.c_out, g.c_in * g.taps()));
    // Narrow slices fill more vector lanes on the padded-width grid, wrapped columns included
    // (see conv2d's direct path).
    let len = (oh - 1) * wp + ow;
    let wide = len.div_ceil(16) < oh * ow.div_ceil(16);
    let threads = rayon::current_num_threads().max(1);
    // Images in parallel; a batch smaller than the pool shares out each slice instead.
    let split_slices = g.batch < threads;
    let mut y = vec![0f32; g.batch * out_len];
    let image = |(x, y): (&[f32], &mut [f32])| {
        let (mut padded, mut scratch) = (Vec::new(), Vec::new());
        pad_volume(x, g.c_in, g.size, g.pad, &mut padded);
        for z in 0..od {
            let src = &padded[z * hp * wp..];
            if wide {
                scratch.resize(g.c_out * len, 0.);
                let shape = (g.c_out, 1, len, len);
                direct::correlate(
                    src,
                    &offsets,
                    &packed,
                    shape,
                    &mut scratch,
                    len,
                    split_slices,
                );
                for (co, rows) in scratch.chunks_exact(len).enumerate() {
                    let out = &mut y[(co * od + z) * slice..][..slice];
                    for (r, o) in out.chunks_exact_mut(ow).enumerate() {
                        o.copy_from_slice(&rows[r * wp..r * wp + ow]);
                    }
                }
            } else {
                let shape = (g.c_out, oh, ow, wp);
                let dst = &mut y[z * slice..];
                direct::correlate(src, &offsets, &packed, shape, dst, od * slice, split_slices);
            }
        }
    };
    x.par_chunks(in_len)
        .zip(y.par_chunks_mut(out_len))
        .for_each(image);
    y
}

/// The gradient of `<grad, conv(x, scale * w)>` to x: the forward of the adjoint geometry on
/// the flipped kernel, whose channels trade places.
fn input_grad(g: &Geom, grad: &[f32], w: &[f32], scale: f32) -> Vec<f32> {
    let (taps, adjoint) = (g.taps(), g.adjoint());
    if takes_gather(&adjoint, Kind::Forward) {
        // Straight to the transposed flipped kernel: row (o, t), column i.
        let mut wt = vec![0f32; w.len()];
        wt.par_chunks_mut(taps * g.c_in)
            .zip(w.par_chunks(g.c_in * taps))
            .for_each(|(wt, filters)| {
                for (i, tap) in filters.chunks_exact(taps).enumerate() {
                    for (t, &v) in tap.iter().enumerate() {
                        wt[(taps - 1 - t) * g.c_in + i] = v * scale;
                    }
                }
            });
        return forward_gather(&adjoint, grad, &wt);
    }
    let flipped = flipped_kernel(w, g.c_out, g.c_in, taps);
    forward(&adjoint, grad, &flipped, scale)
}

/// Each thread pads its share of the volumes and spreads their output-gradient slices onto
/// the padded-width grid; every (b, z) slice is then one "image" of conv2d's direct weight
/// gradient, with the 3D tap offsets.
fn weight_grad(g: &Geom, x: &[f32], grad: &[f32], scale: f32) -> Vec<f32> {
    if takes_gather(g, Kind::WeightGrad) {
        return weight_grad_gather(g, x, grad, scale);
    }
    let ([d, h, wd], [dp, hp, wp], [od, oh, ow]) = (g.size, g.padded(), g.out());
    let (in_len, out_len, volume) = (
        g.c_in * d * h * wd,
        g.c_out * od * oh * ow,
        g.c_in * dp * hp * wp,
    );
    let (offsets, k) = (g.offsets(), g.c_in * g.taps());
    let len = (oh - 1) * wp + ow;
    let per_group = weight_grad_group(len);
    let threads = rayon::current_num_threads().clamp(1, g.batch);
    let partials: Vec<Vec<f32>> = (0..threads)
        .into_par_iter()
        .map(|t| {
            let images = g.batch * t / threads..g.batch * (t + 1) / threads;
            let n = images.len();
            let (mut src, mut one) = (Vec::with_capacity(n * volume), Vec::new());
            let mut wide = vec![0f32; n * od * g.c_out * len];
            for (i, b) in images.enumerate() {
                pad_volume(&x[b * in_len..][..in_len], g.c_in, g.size, g.pad, &mut one);
                src.extend_from_slice(&one);
                let gb = &grad[b * out_len..][..out_len];
                for (plane, rows) in gb.chunks_exact(oh * ow).enumerate() {
                    let (co, z) = (plane / od, plane % od);
                    let at = ((i * od + z) * g.c_out + co) * len;
                    for (r, row) in rows.chunks_exact(ow).enumerate() {
                        wide[at + r * wp..][..ow].copy_from_slice(row);
                    }
                }
            }
            let slices: Vec<(usize, usize)> = (0..n * od)
                .map(|s| ((s / od) * volume + (s % od) * hp * wp, s * g.c_out * len))
                .collect();
            let mut dw = vec![0f32; g.c_out * k];
            for group in slices.chunks(per_group) {
                direct::weight_grad(&src, &offsets, &wide, group, (g.c_out, len, len), &mut dw);
            }
            dw
        })
        .collect();
    let mut dw = partials[0].clone();
    for part in &partials[1..] {
        dw.iter_mut().zip(part).for_each(|(a, &p)| *a += p);
    }
    if scale != 1. {
        dw.iter_mut().for_each(|v| *v *= scale);
    }
    dw
}

#[derive(Debug, Clone, Copy)]
struct Conv3dOp {
    kind: Kind,
    padding: usize,
    /// The weight's factor: every kind computes its partial of `scale * T(x, w, g)`.
    scale: f64,
}

impl Conv3dOp {
    fn sibling(&self, kind: Kind) -> Self {
        Self { kind, ..*self }
    }

    fn apply(self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        a.contiguous()?.apply_op2(&b.contiguous()?, self)
    }

    fn run(&self, l1: &Layout, a: &[f32], l2: &Layout, b: &[f32]) -> Result<(Vec<f32>, Shape)> {
        let g = Geom::new(self.kind, l1.dims(), l2.dims(), self.padding)?;
        let ([d, h, w], [od, oh, ow]) = (g.size, g.out());
        let (a, b) = (contiguous(a, l1)?, contiguous(b, l2)?);
        let (scale, k) = (self.scale as f32, g.k);
        // One hand-over to the thread pool for the whole op (see conv2d's `ConvOp::run`).
        Ok(rayon::scope(|_| match self.kind {
            Kind::Forward => (
                forward(&g, a, b, scale),
                (g.batch, g.c_out, od, oh, ow).into(),
            ),
            Kind::InputGrad => (
                input_grad(&g, a, b, scale),
                (g.batch, g.c_in, d, h, w).into(),
            ),
            Kind::WeightGrad => (
                weight_grad(&g, a, b, scale),
                (g.c_out, g.c_in, k, k, k).into(),
            ),
        }))
    }
}

fn contiguous<'a>(data: &'a [f32], layout: &Layout) -> Result<&'a [f32]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("conv3d: operands must be contiguous"),
    }
}

fn f32_storage<'a>(name: &str, s: &'a CpuStorage) -> Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => Ok(v),
        other => bail!("{name}: f32 operands expected, got {:?}", other.dtype()),
    }
}

impl CustomOp2 for Conv3dOp {
    fn name(&self) -> &'static str {
        match self.kind {
            Kind::Forward => "ssv-conv3d",
            Kind::InputGrad => "ssv-conv3d-input-grad",
            Kind::WeightGrad => "ssv-conv3d-weight-grad",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (f32_storage(self.name(), s1)?, f32_storage(self.name(), s2)?);
        let (out, shape) = self.run(l1, a, l2, b)?;
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        self.kind
            .backward(a, b, grad, &|kind, l, r| self.sibling(kind).apply(l, r))
    }
}

/// The forward convolution with a bias added to its output in place.
struct BiasedConv3d(Conv3dOp);

impl CustomOp3 for BiasedConv3d {
    fn name(&self) -> &'static str {
        "ssv-conv3d-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (f32_storage(self.name(), s1)?, f32_storage(self.name(), s2)?);
        let bias = contiguous(f32_storage(self.name(), s3)?, l3)?;
        let (mut out, shape) = self.0.run(l1, a, l2, b)?;
        if bias.len() != shape.dims()[1] {
            bail!(
                "conv3d: bias of {} for {} output channels",
                bias.len(),
                shape.dims()[1]
            )
        }
        let plane = shape.dims()[2..].iter().product();
        add_in_place(&mut out, bias, plane);
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        biased_backward(&self.0, (x, w, bias), res, grad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conv3d::{conv3d as conv3d_any, scaled_conv3d_with_bias};
    use crate::test_support::{assert_close, flat, in_pool, tensor, values};
    use candle_core::Var;

    /// The direct path (f32) against the stacked-taps formulation in f64 (itself checked
    /// against naive loops and finite differences in `conv3d`): outputs, first gradients with
    /// a bias, and the gradients of a gradient norm (second order).
    #[test]
    fn matches_the_stacked_formulation_to_second_order() {
        if !direct::available() {
            eprintln!("no AVX-512: the direct 3D path is not compiled in use here");
            return;
        }
        // Narrow slices (the padded-width grid), 17-wide rows (masked tails), k = 1 and 2.
        let cases = [
            ([3, 5, 7], 3, 1),
            ([4, 6, 17], 3, 1),
            ([3, 4, 5], 3, 0),
            ([2, 3, 4], 1, 0),
            ([3, 3, 4], 2, 1),
        ];
        // 5 -> 7 channels run on the direct kernels; 16 -> 64 and 32 -> 48 on gather_gemm
        // (its tiles of 4, 2 and 1 vectors) wherever a kernel supports their channels.
        let channels = [(5, 7), (16, 64), (32, 48)];
        for (case, (&(size, k, p), &(ci, co))) in cases
            .iter()
            .flat_map(|c| channels.iter().map(move |ch| (c, ch)))
            .enumerate()
        {
            for (b, threads) in [(1, 2), (3, 2), (3, 1)] {
                let seed = 200 + 10 * case as u64 + b as u64;
                let xs = [b, ci, size[0], size[1], size[2]];
                let ws = [co, ci, k, k, k];
                let out = size.map(|s| s + 2 * p + 1 - k);
                let (x0, w0, b0) = (
                    values(xs.iter().product(), seed),
                    values(ws.iter().product(), seed + 1),
                    values(co, seed + 2),
                );
                let r = values(b * co * out.iter().product::<usize>(), seed + 3);
                let run = |dtype: DType| {
                    let var = |v: &[f64], shape: &[usize]| {
                        Var::from_tensor(&tensor(v, shape).to_dtype(dtype).unwrap()).unwrap()
                    };
                    let (x, w, bias) = (var(&x0, &xs), var(&w0, &ws), var(&b0, &[co]));
                    let r = tensor(&r, &[b, co, out[0], out[1], out[2]])
                        .to_dtype(dtype)
                        .unwrap();
                    in_pool(threads, || {
                        // The equalized-LR scale: inside the op on the direct path, a scaled
                        // weight on the stacked one.
                        let y = scaled_conv3d_with_bias(&x, &w, 0.7, &bias, p)?;
                        let g = y.mul(&r)?.sum_all()?.backward()?;
                        let (gx, gw, gb) = (
                            g.get(&x).unwrap(),
                            g.get(&w).unwrap(),
                            g.get(&bias).unwrap(),
                        );
                        // penalty = ||d <r, conv(x, w)^2> / dx||^2, differentiated to x and w.
                        let y2 = conv3d_any(&x, &w, p)?;
                        let inner = y2.sqr()?.mul(&r)?.sum_all()?.backward()?;
                        let penalty = inner.get(&x).unwrap().sqr()?.sum_all()?;
                        let second = penalty.backward()?;
                        let (sx, sw) = (second.get(&x).unwrap(), second.get(&w).unwrap());
                        candle_core::Result::Ok([&y, gx, gw, gb, sx, sw].map(flat))
                    })
                    .unwrap()
                };
                let x32 = tensor(&x0, &xs).to_dtype(DType::F32).unwrap();
                let w32 = tensor(&w0, &ws).to_dtype(DType::F32).unwrap();
                assert!(
                    supports(&x32, &w32, p),
                    "the f32 case must take the direct path"
                );
                let (want, got) = (run(DType::F64), run(DType::F32));
                let names = ["y", "dx", "dw", "dbias", "d penalty/dx", "d penalty/dw"];
                for ((got, want), name) in got.iter().zip(&want).zip(names) {
                    let tol = if name.starts_with("d penalty") {
                        1e-4
                    } else {
                        1e-5
                    };
                    assert_close(
                        got,
                        want,
                        tol,
                        &format!("{name} {ci}->{co} {size:?} k{k} p{p} B{b} t{threads}"),
                    );
                }
            }
        }
    }

    #[test]
    fn inconsistent_operands_are_errors() {
        let x = Tensor::zeros((1, 2, 3, 3, 3), DType::F32, &candle_core::Device::Cpu).unwrap();
        let w = Tensor::zeros((4, 3, 3, 3, 3), DType::F32, &candle_core::Device::Cpu).unwrap();
        assert!(Geom::new(Kind::Forward, x.dims(), w.dims(), 1).is_err());
        let g = Tensor::zeros((1, 4, 9, 3, 3), DType::F32, &candle_core::Device::Cpu).unwrap();
        assert!(Geom::new(Kind::WeightGrad, x.dims(), g.dims(), 1).is_err());
    }
}
