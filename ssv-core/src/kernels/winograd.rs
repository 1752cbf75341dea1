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

use std::cell::Cell;
use std::sync::Arc;

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use gemm::Parallelism;

use super::elem::Elem;
use super::gemm::{matmul, View};

/// Transformed-input and GEMM-output buffers are sized for this many floats per chunk of
/// tiles (16 MiB): large enough for GEMMs hundreds of columns wide, small enough to stay
/// near the cache.
const CHUNK_FLOATS: usize = 1 << 22;

/// Below this many output pixels over the batch (a single 4x4 map) the 16 GEMMs are a few
/// columns wide and the transformed weights, 16/9 the size of the plain ones, cost more to
/// stream than the saved multiply-adds gain; from one 8x8 map on Winograd wins
/// (docs/performance.md).
pub const MIN_PIXELS: usize = 64;

/// Whether a layer has the channels for Winograd to pay: the transforms cost O(channels) per
/// tile against the GEMMs' O(Cin * Cout), and for few channels the shallow, memory-bound GEMMs
/// lose to the direct kernel: with fewer than 128 input or 256 output channels Winograd gains
/// nothing over direct convolution (docs/performance.md).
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

    /// One chunk of whole tile rows at a time (at least `chunk` tiles, rounded up to rows):
    /// transform the input tiles (channels in parallel), the 16 GEMMs (in parallel, one thread
    /// each), transform back into the output planes (planes in parallel).
    fn run(&self, x: &[f32], (batch, h, w): (usize, usize, usize), chunk: usize) -> Vec<f32> {
        let (c_in, c_out, plane) = (self.c_in, self.c_out, h * w);
        let (tiles_h, tiles_w) = (h.div_ceil(2), w.div_ceil(2));
        let rows = batch * tiles_h;
        let rows_per_chunk = chunk.div_ceil(tiles_w).clamp(1, rows.max(1));
        let chunk = rows_per_chunk * tiles_w;
        // v: (Cin, 16, chunk), so that a channel's transform writes one block; m: (16, Cout,
        // chunk), so that each GEMM writes one block of its own.
        let mut work = WORKSPACE.take();
        let [v, m] = &mut work;
        for (buf, len) in [(&mut *v, c_in * 16 * chunk), (&mut *m, 16 * c_out * chunk)] {
            buf.resize(buf.len().max(len), 0.);
        }
        let (v, m) = (&mut v[..c_in * 16 * chunk], &mut m[..16 * c_out * chunk]);
        let mut out = vec![0f32; batch * c_out * plane];
        for r0 in (0..rows).step_by(rows_per_chunk) {
            let r1 = (r0 + rows_per_chunk).min(rows);
            let n = (r1 - r0) * tiles_w;
            v.par_chunks_mut(16 * chunk).enumerate().for_each_init(
                || RowScratch::new(tiles_w),
                |rows_in, (ci, vc)| {
                    for r in r0..r1 {
                        let (b, ty) = (r / tiles_h, r % tiles_h);
                        let src = &x[(b * c_in + ci) * plane..][..plane];
                        rows_in.transform_input_row(src, (h, w), ty);
                        let j0 = (r - r0) * tiles_w;
                        for (k, t) in rows_in.t.chunks_exact(tiles_w).enumerate() {
                            vc[k * chunk + j0..][..tiles_w].copy_from_slice(t);
                        }
                    }
                },
            );
            m.par_chunks_mut(c_out * chunk)
                .enumerate()
                .for_each(|(k, mk)| {
                    product(
                        (mk, View::dense(0, c_out, n, chunk)),
                        (&self.u, View::dense(k * c_out * c_in, c_out, c_in, c_in)),
                        (v, View::dense(k * chunk, c_in, n, 16 * chunk)),
                    );
                });
            let (b0, b1) = (r0 / tiles_h, (r1 - 1) / tiles_h + 1);
            out[b0 * c_out * plane..b1 * c_out * plane]
                .par_chunks_mut(plane)
                .enumerate()
                .for_each_init(
                    || RowScratch::new(tiles_w),
                    |rows_out, (i, y)| {
                        let (b, co) = (b0 + i / c_out, i % c_out);
                        for r in (b * tiles_h).max(r0)..((b + 1) * tiles_h).min(r1) {
                            let j0 = (r - r0) * tiles_w;
                            for (k, t) in rows_out.t.chunks_exact_mut(tiles_w).enumerate() {
                                t.copy_from_slice(&m[(k * c_out + co) * chunk + j0..][..tiles_w]);
                            }
                            rows_out.transform_output_row(y, (h, w), r % tiles_h);
                        }
                    },
                );
        }
        WORKSPACE.set(work);
        out
    }
}

/// One of the 16 GEMMs, on one thread: by the narrow GEMM when the chunk has few tiles (batch
/// 1 on small maps) and the CPU has one, else by gemm.
fn product(dst: (&mut [f32], View), lhs: (&[f32], View), rhs: (&[f32], View)) {
    match f32::multiplies_narrow(rhs.1.cols) {
        true => f32::narrow_gemm(dst, lhs, rhs),
        false => matmul(dst, lhs, rhs, false, Parallelism::None),
    }
}

thread_local! {
    /// The transformed inputs and the GEMMs' outputs of the last op run on this thread, kept
    /// for the next: allocating them afresh costs a page fault per 4 KiB, which on narrow
    /// layers at batch 1 took longer than the GEMMs. Taken out while in use, so that an op
    /// started on this thread while another waits (work stealing) gets fresh buffers.
    static WORKSPACE: Cell<[Vec<f32>; 2]> = const { Cell::new([Vec::new(), Vec::new()]) };
}

/// The transforms of one row of tiles at a time, as loops over the row's tiles (contiguous
/// slices, which the compiler vectorises) instead of tile by tile: the scalar per-tile
/// transforms cost more than Winograd saved on narrow layers. Buffers are reused across rows.
struct RowScratch {
    tiles_w: usize,
    /// Per input row (4), its zero-padded columns split in two: `[0][t]` is padded column `2t`,
    /// `[1][t]` column `2t + 1` (padded column `c` is image column `c - 1`); `tiles_w + 1` each.
    d: [[Vec<f32>; 2]; 4],
    /// `B^T d` down the columns, split the same way.
    q: [[Vec<f32>; 2]; 4],
    /// (16, tiles_w): element k = 4i + j of every tile's 4x4 transform, in or out.
    t: Vec<f32>,
    /// `A^T m` down the columns: `s[i][j][t]` for output row i and column j of tile t.
    s: [[Vec<f32>; 4]; 2],
}

/// `B^T`'s rows applied to (a, b, c, d): `[1 0 -1 0], [0 1 1 0], [0 -1 1 0], [0 1 0 -1]`.
#[inline(always)]
fn bt(a: f32, b: f32, c: f32, d: f32) -> [f32; 4] {
    [a - c, b + c, c - b, b - d]
}

/// `A^T`'s rows applied to (a, b, c, d): `[1 1 1 0], [0 1 -1 -1]`.
#[inline(always)]
fn at(a: f32, b: f32, c: f32, d: f32) -> [f32; 2] {
    [a + b + c, b - c - d]
}

impl RowScratch {
    fn new(tiles_w: usize) -> Self {
        let v = |n: usize| vec![0f32; n];
        Self {
            tiles_w,
            d: std::array::from_fn(|_| [v(tiles_w + 1), v(tiles_w + 1)]),
            q: std::array::from_fn(|_| [v(tiles_w + 1), v(tiles_w + 1)]),
            t: v(16 * tiles_w),
            s: std::array::from_fn(|_| std::array::from_fn(|_| v(tiles_w))),
        }
    }

    /// `B^T d B` of every 4x4 input tile of tile row `ty` of `src` (h, w), into `self.t`.
    fn transform_input_row(&mut self, src: &[f32], (h, w): (usize, usize), ty: usize) {
        let tw = self.tiles_w;
        // Image rows 2ty - 1 .. 2ty + 2, zero outside. Image columns (2t, 2t + 1) are padded
        // columns (2t + 1, 2t + 2).
        for (r, [even, odd]) in self.d.iter_mut().enumerate() {
            even.fill(0.);
            odd.fill(0.);
            let Some(y) = (2 * ty + r).checked_sub(1).filter(|&y| y < h) else {
                continue;
            };
            let row = &src[y * w..][..w];
            let pairs = row.chunks_exact(2);
            if let [last] = pairs.remainder() {
                odd[w / 2] = *last;
            }
            for ((pair, o), e) in pairs.zip(odd.iter_mut()).zip(even[1..].iter_mut()) {
                *o = pair[0];
                *e = pair[1];
            }
        }
        for half in 0..2 {
            let [q0, q1, q2, q3] = self.q.each_mut().map(|q| &mut q[half][..]);
            let [d0, d1, d2, d3] = self.d.each_ref().map(|d| &d[half][..]);
            for t in 0..=tw {
                [q0[t], q1[t], q2[t], q3[t]] = bt(d0[t], d1[t], d2[t], d3[t]);
            }
        }
        // Across each tile's padded columns 2t .. 2t + 3: (even[t], odd[t], even[t+1], odd[t+1]).
        for (i, [even, odd]) in self.q.iter().enumerate() {
            let (t0, rest) = self.t[4 * i * tw..(4 * i + 4) * tw].split_at_mut(tw);
            let (t1, rest) = rest.split_at_mut(tw);
            let (t2, t3) = rest.split_at_mut(tw);
            for t in 0..tw {
                [t0[t], t1[t], t2[t], t3[t]] = bt(even[t], odd[t], even[t + 1], odd[t + 1]);
            }
        }
    }

    /// `A^T m A` of every tile of tile row `ty` (its 4x4 products in `self.t`), written into
    /// output rows `2ty` and `2ty + 1` of `dst` (h, w), dropping those past an odd edge.
    fn transform_output_row(&mut self, dst: &mut [f32], (h, w): (usize, usize), ty: usize) {
        let tw = self.tiles_w;
        let m: [&[f32]; 16] = std::array::from_fn(|k| &self.t[k * tw..][..tw]);
        let [s0, s1] = &mut self.s;
        for j in 0..4 {
            let (m0, m1, m2, m3) = (m[j], m[4 + j], m[8 + j], m[12 + j]);
            for t in 0..tw {
                [s0[j][t], s1[j][t]] = at(m0[t], m1[t], m2[t], m3[t]);
            }
        }
        for (i, [c0, c1, c2, c3]) in self.s.iter().enumerate() {
            let y = 2 * ty + i;
            if y >= h {
                break;
            }
            let row = &mut dst[y * w..][..w];
            let mut pairs = row.chunks_exact_mut(2);
            for (t, pair) in pairs.by_ref().enumerate() {
                [pair[0], pair[1]] = at(c0[t], c1[t], c2[t], c3[t]);
            }
            if let [last] = pairs.into_remainder() {
                *last = at(c0[tw - 1], c1[tw - 1], c2[tw - 1], c3[tw - 1])[0];
            }
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{assert_close, values};
    use candle_core::Device;

    // The per-tile transforms, written as the matrices read: the reference for the row-wise
    // ones of `RowScratch`.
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
