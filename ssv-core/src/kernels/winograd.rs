//! Winograd F(2x2, 3x3) convolution for V's inference graph (docs/method.md, "Networks": the
//! 3x3, padding 1 convolutions of supplementary Table 4, which hold nearly all of V's
//! multiply-adds).
//!
//! Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks" (CVPR 2016): a 2x2 tile
//! of a 3x3 correlation is `A^T [(G g G^T) ⊙ (B^T d B)] A` over the 4x4 input tile `d` around
//! it. Over all tiles and channels that is 16 independent GEMMs `M_k = U_k V_k` (`U_k` the
//! transformed weights, Cout x Cin; `V_k` the transformed input tiles, Cin x tiles): 16
//! multiply-adds per 4 outputs and input channel where direct convolution needs 36, so 2.25x
//! fewer. Direct convolution already runs at GEMM speed here (see [`super::conv2d`]), so this
//! is the remaining way to go faster on a CPU whose GEMM is at its limit. The transforms are
//! additions, subtractions and halvings: in f32 the result differs from direct convolution by
//! rounding only (tested against it, and V's outputs against the reference implementation).
//!
//! Inference only: no backward (training keeps [`super::conv2d::conv2d`], differentiable to
//! any order). The transformed weights take 16/9 of the weight's memory.

use std::sync::Arc;

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gemm::{gemm_threads, matmul, View};

/// Transformed-input and GEMM-output buffers are sized for this many floats per chunk of
/// tiles (16 MiB): large enough for GEMMs hundreds of columns wide, small enough to stay
/// near the cache.
const CHUNK_FLOATS: usize = 1 << 22;

/// Below this many output pixels over the batch the GEMMs are too thin (16 columns or fewer
/// per image at 8x8) and the transformed weights, 16/9 the size of the plain ones, cost more
/// to stream than the saved multiply-adds gain. The value is where Winograd starts to beat
/// direct convolution on the official V's layers (docs/performance.md).
pub const MIN_PIXELS: usize = 256;

/// Whether a layer has the channels for Winograd to pay: the transforms cost O(channels) per
/// tile against the GEMMs' O(Cin * Cout), and for few channels the scalar transforms and the
/// narrow, memory-bound GEMMs lose: with fewer than 128 input or 256 output channels
/// Winograd gains nothing over direct convolution (docs/performance.md).
pub fn pays_off_for(c_in: usize, c_out: usize) -> bool {
    c_in >= 128 && c_out >= 256
}

/// A 3x3 convolution (zero padding 1, stride 1) with its weights pre-transformed for
/// Winograd F(2x2, 3x3). Cheap to clone.
#[derive(Debug, Clone)]
pub struct Winograd3x3 {
    /// (16, Cout, Cin): `G g G^T` of every (co, ci) kernel, element k = 4i + j of the 4x4
    /// transform first, so that each of the 16 GEMMs reads one dense matrix.
    u: Arc<Vec<f32>>,
    c_out: usize,
    c_in: usize,
}

impl Winograd3x3 {
    /// From a (Cout, Cin, 3, 3) weight on any device (transformed in f64 on the host).
    pub fn new(weight: &Tensor) -> Result<Self> {
        let (c_out, c_in, kh, kw) = weight.dims4()?;
        if (kh, kw) != (3, 3) {
            bail!("winograd: 3x3 kernel expected, got {kh}x{kw}")
        }
        let w = weight
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        let n = c_out * c_in;
        let mut u = vec![0f32; 16 * n];
        for (kernel, g) in w.chunks_exact(9).enumerate() {
            for (k, v) in transform_weight(g).into_iter().enumerate() {
                u[k * n + kernel] = v as f32;
            }
        }
        Ok(Self {
            u: Arc::new(u),
            c_out,
            c_in,
        })
    }

    /// Whether [`Self::forward`] runs on `xs` and is worth it: f32 (B, Cin, H, W) on the
    /// CPU with at least [`MIN_PIXELS`] pixels over the batch.
    pub fn accepts(&self, xs: &Tensor) -> bool {
        matches!(xs.dims(), &[b, c, h, w] if c == self.c_in && b * h * w >= MIN_PIXELS)
            && xs.device().is_cpu()
            && xs.dtype() == DType::F32
    }

    /// The correlation of `xs` (B, Cin, H, W), f32 on the CPU, with the kernel, zero padding
    /// 1: (B, Cout, H, W). No bias. Not differentiable (a backward pass fails).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        xs.contiguous()?.apply_op1(self.clone())
    }

    /// One chunk of tiles at a time: transform the input tiles (channels in parallel), 16
    /// GEMMs, transform back into the output planes (planes in parallel).
    fn run(&self, x: &[f32], (batch, h, w): (usize, usize, usize), chunk: usize) -> Vec<f32> {
        let (c_in, c_out, plane) = (self.c_in, self.c_out, h * w);
        let tiles_w = w.div_ceil(2);
        let per_image = h.div_ceil(2) * tiles_w;
        let tiles = batch * per_image;
        let chunk = chunk.clamp(1, tiles.max(1));
        let (in_stride, out_stride) = (16 * chunk, 16 * chunk);
        let mut out = vec![0f32; batch * c_out * plane];
        let mut v = vec![0f32; c_in * in_stride];
        let mut m = vec![0f32; c_out * out_stride];
        // Tile p's top-left output pixel within its image.
        let origin = |p: usize| {
            let t = p % per_image;
            (2 * (t / tiles_w), 2 * (t % tiles_w))
        };
        for p0 in (0..tiles).step_by(chunk) {
            let n = chunk.min(tiles - p0);
            v.par_chunks_mut(in_stride)
                .enumerate()
                .for_each(|(ci, vc)| {
                    for (j, p) in (p0..p0 + n).enumerate() {
                        let src = &x[((p / per_image) * c_in + ci) * plane..][..plane];
                        let d = transform_input(load_tile(src, (h, w), origin(p)));
                        for (k, d) in d.into_iter().enumerate() {
                            vc[k * chunk + j] = d;
                        }
                    }
                });
            for k in 0..16 {
                matmul(
                    (&mut m, View::dense(k * chunk, c_out, n, out_stride)),
                    (&self.u, View::dense(k * c_out * c_in, c_out, c_in, c_in)),
                    (&v, View::dense(k * chunk, c_in, n, in_stride)),
                    false,
                    gemm_threads(),
                );
            }
            let (b0, b1) = (p0 / per_image, (p0 + n - 1) / per_image + 1);
            out[b0 * c_out * plane..b1 * c_out * plane]
                .par_chunks_mut(plane)
                .enumerate()
                .for_each(|(i, y)| {
                    let (b, co) = (b0 + i / c_out, i % c_out);
                    let mc = &m[co * out_stride..][..out_stride];
                    let first = (b * per_image).max(p0);
                    let last = ((b + 1) * per_image).min(p0 + n);
                    for p in first..last {
                        let j = p - p0;
                        let tile = std::array::from_fn(|k| mc[k * chunk + j]);
                        store_tile(y, (h, w), origin(p), transform_output(tile));
                    }
                });
        }
        out
    }
}

impl CustomOp1 for Winograd3x3 {
    fn name(&self) -> &'static str {
        "ssv-winograd-conv3x3"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (Some((start, end)), &[b, c, h, w]) = (layout.contiguous_offsets(), layout.dims())
        else {
            bail!(
                "{}: contiguous (B, C, H, W) input expected, got {:?}",
                self.name(),
                layout.dims()
            )
        };
        if c != self.c_in {
            bail!(
                "{}: {} input channels expected, got {c}",
                self.name(),
                self.c_in
            )
        }
        let CpuStorage::F32(x) = storage else {
            bail!("{}: f32 expected, got {:?}", self.name(), storage.dtype())
        };
        // One hand-over to the thread pool for the whole op (see conv2d's `ConvOp::run`).
        let chunk = CHUNK_FLOATS / (16 * self.c_in.max(self.c_out));
        let out = rayon::scope(|_| self.run(&x[start..end], (b, h, w), chunk));
        Ok((CpuStorage::F32(out), (b, self.c_out, h, w).into()))
    }
}

/// `G g G^T` for a row-major 3x3 kernel `g`, with `G = [1 0 0; 1/2 1/2 1/2; 1/2 -1/2 1/2;
/// 0 0 1]`; row-major 4x4.
fn transform_weight(g: &[f64]) -> [f64; 16] {
    let col = |a: f64, b: f64, c: f64| [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
    // Gg: column j of g mapped through G.
    let gg: [[f64; 4]; 3] = std::array::from_fn(|j| col(g[j], g[3 + j], g[6 + j]));
    let mut t = [0f64; 16];
    for i in 0..4 {
        for (j, v) in col(gg[0][i], gg[1][i], gg[2][i]).into_iter().enumerate() {
            t[4 * i + j] = v;
        }
    }
    t
}

/// `B^T d B` for a row-major 4x4 tile, with `B^T = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]`.
fn transform_input(d: [f32; 16]) -> [f32; 16] {
    let bt = |a: f32, b: f32, c: f32, d: f32| [a - c, b + c, c - b, b - d];
    let mut r = [0f32; 16];
    for j in 0..4 {
        for (i, v) in bt(d[j], d[4 + j], d[8 + j], d[12 + j])
            .into_iter()
            .enumerate()
        {
            r[4 * i + j] = v;
        }
    }
    let mut t = [0f32; 16];
    for i in 0..4 {
        let row = bt(r[4 * i], r[4 * i + 1], r[4 * i + 2], r[4 * i + 3]);
        t[4 * i..4 * i + 4].copy_from_slice(&row);
    }
    t
}

/// `A^T m A` for a row-major 4x4 tile, with `A^T = [1 1 1 0; 0 1 -1 -1]`: the 2x2 outputs.
fn transform_output(m: [f32; 16]) -> [f32; 4] {
    let at = |a: f32, b: f32, c: f32, d: f32| [a + b + c, b - c - d];
    let s: [[f32; 2]; 4] = std::array::from_fn(|j| at(m[j], m[4 + j], m[8 + j], m[12 + j]));
    let [y00, y01] = at(s[0][0], s[1][0], s[2][0], s[3][0]);
    let [y10, y11] = at(s[0][1], s[1][1], s[2][1], s[3][1]);
    [y00, y01, y10, y11]
}

/// The 4x4 input tile whose top-left is `(y0 - 1, x0 - 1)` in `src` (h, w), zero outside.
fn load_tile(src: &[f32], (h, w): (usize, usize), (y0, x0): (usize, usize)) -> [f32; 16] {
    let mut d = [0f32; 16];
    if y0 >= 1 && x0 >= 1 && y0 + 3 <= h && x0 + 3 <= w {
        for (r, row) in d.chunks_exact_mut(4).enumerate() {
            row.copy_from_slice(&src[(y0 - 1 + r) * w + x0 - 1..][..4]);
        }
        return d;
    }
    for r in 0..4 {
        let Some(y) = (y0 + r).checked_sub(1).filter(|&y| y < h) else {
            continue;
        };
        for c in 0..4 {
            if let Some(x) = (x0 + c).checked_sub(1).filter(|&x| x < w) {
                d[4 * r + c] = src[y * w + x];
            }
        }
    }
    d
}

/// Writes the 2x2 outputs at `(y0, x0)` of `dst` (h, w), dropping those past an odd edge.
fn store_tile(dst: &mut [f32], (h, w): (usize, usize), (y0, x0): (usize, usize), o: [f32; 4]) {
    for r in 0..2.min(h - y0) {
        for c in 0..2.min(w - x0) {
            dst[(y0 + r) * w + x0 + c] = o[2 * r + c];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{assert_close, values};
    use candle_core::Device;

    /// Naive f64 correlation with zero padding 1, the independent reference.
    fn naive(
        x: &[f64],
        w: &[f64],
        (b, ci, co, h, wd): (usize, usize, usize, usize, usize),
    ) -> Vec<f64> {
        let mut y = vec![0.; b * co * h * wd];
        for n in 0..b {
            for o in 0..co {
                for r in 0..h {
                    for c in 0..wd {
                        let mut s = 0.;
                        for i in 0..ci {
                            for kr in 0..3 {
                                for kc in 0..3 {
                                    let (yy, xx) = (r + kr, c + kc);
                                    if yy >= 1 && xx >= 1 && yy - 1 < h && xx - 1 < wd {
                                        s += x[((n * ci + i) * h + yy - 1) * wd + xx - 1]
                                            * w[((o * ci + i) * 3 + kr) * 3 + kc];
                                    }
                                }
                            }
                        }
                        y[((n * co + o) * h + r) * wd + c] = s;
                    }
                }
            }
        }
        y
    }

    #[test]
    fn transforms_of_one_tile_match_the_direct_correlation() {
        // One 4x4 tile, one kernel: the 2x2 "valid" outputs by hand.
        let d: Vec<f64> = (0..16).map(|v| v as f64 * 0.5 - 3.).collect();
        let g = [1., -2., 0.5, 3., 0., -1., 0.25, 2., -0.5];
        let u = transform_weight(&g);
        let v = transform_input(std::array::from_fn(|k| d[k] as f32));
        let y = transform_output(std::array::from_fn(|k| u[k] as f32 * v[k]));
        for (i, &got) in y.iter().enumerate() {
            let (r, c) = (i / 2, i % 2);
            let want: f64 = (0..9).map(|k| g[k] * d[(r + k / 3) * 4 + c + k % 3]).sum();
            assert!(
                (got as f64 - want).abs() < 1e-5,
                "output {i}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn matches_naive_correlation_on_odd_and_even_sizes_and_batches() {
        // Odd sizes exercise the dropped half-tiles; a tiny chunk exercises chunks that
        // start and end inside an image.
        for &(b, ci, co, h, w) in &[
            (1, 3, 4, 8, 8),
            (3, 5, 2, 7, 9),
            (2, 4, 6, 1, 12),
            (1, 2, 3, 13, 2),
        ] {
            let x = values(b * ci * h * w, 1);
            let k = values(co * ci * 9, 2);
            let xt = Tensor::from_vec(
                x.iter().map(|&v| v as f32).collect(),
                (b, ci, h, w),
                &Device::Cpu,
            )
            .unwrap();
            let kt = Tensor::from_vec(k.clone(), (co, ci, 3, 3), &Device::Cpu).unwrap();
            let wg = Winograd3x3::new(&kt).unwrap();
            let want = naive(&x, &k, (b, ci, co, h, w));
            let got = wg.forward(&xt).unwrap();
            assert_eq!(got.dims(), &[b, co, h, w]);
            let got: Vec<f64> = got
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .into_iter()
                .map(f64::from)
                .collect();
            assert_close(&got, &want, 1e-5, &format!("{:?}", (b, ci, co, h, w)));
            let xf: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            for chunk in [1, 5] {
                let got: Vec<f64> = wg
                    .run(&xf, (b, h, w), chunk)
                    .into_iter()
                    .map(f64::from)
                    .collect();
                assert_close(
                    &got,
                    &want,
                    1e-5,
                    &format!("{:?} chunk {chunk}", (b, ci, co, h, w)),
                );
            }
        }
    }
}
