//! Differentiable rigid rotation of S's 16^3 feature volume, between its styled 3D blocks and
//! its unstyled 3D convs (docs/method.md, "Angles and rotations"): PyTorch
//! `affine_grid(theta = [R | 0], size, align_corners=False)` followed by
//! `grid_sample(mode="bilinear", padding_mode="zeros", align_corners=False)`.
//!
//! Convention. Output voxel (d, h, w) of a (D, H, W) volume sits at the normalized coordinates
//! `x = (2w + 1) / W - 1`, `y = (2h + 1) / H - 1`, `z = (2d + 1) / D - 1` (x runs over W, y over
//! H, z over D, voxel centres, each in (-1, 1)). It takes the value of the input at
//! `(x', y', z') = R (x, y, z)`, i.e. at the continuous voxel position
//! `ix = ((x' + 1) W - 1) / 2`, `iy = ((y' + 1) H - 1) / 2`, `iz = ((z' + 1) D - 1) / 2`,
//! interpolated trilinearly from the eight surrounding voxels; corners outside the volume count
//! as zero. So R maps output positions to input positions: the content moves by R^T.
//!
//! The sample positions are a matrix product with R, so the gradient reaches R (and the angles
//! behind it) through them. The sampling itself, with the integer corner at the floor of the
//! position and differentiable fractional weights, is a fused CPU custom op for f32 and f64
//! (one gather pass forward, one scatter pass per input backward); elsewhere it is composed
//! from candle ops: eight `index_select`s on a channels-last copy of the volume.

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, WithDType, D,
};
use rayon::prelude::*;

/// Rotates `volume` (B, C, D, H, W) by `rotation` (B, 3, 3): every output voxel at normalized
/// (x, y, z) samples the input at `R (x, y, z)` trilinearly with zeros outside (PyTorch
/// `affine_grid` + `grid_sample`, align_corners = false). Differentiable w.r.t. both inputs.
pub fn rotate_volume(volume: &Tensor, rotation: &Tensor) -> Result<Tensor> {
    let pos = sample_positions(volume, rotation)?;
    if volume.device().is_cpu() && matches!(volume.dtype(), DType::F32 | DType::F64) {
        volume.contiguous()?.apply_op2(&pos, GridSample)
    } else {
        sample_with_ops(volume, &pos)
    }
}

/// [`rotate_volume`] composed from candle ops (any device and float type); what
/// [`rotate_volume`] runs where the fused kernel does not.
pub fn rotate_volume_with_ops(volume: &Tensor, rotation: &Tensor) -> Result<Tensor> {
    sample_with_ops(volume, &sample_positions(volume, rotation)?)
}

/// Source positions in voxel units, (B, D * H * W, 3) with columns (ix, iy, iz), contiguous.
fn sample_positions(volume: &Tensor, rotation: &Tensor) -> Result<Tensor> {
    let (b, c, d, h, w) = volume.dims5()?;
    let dims = rotation.dims();
    if dims != [b, 3, 3] {
        bail!("rotate_volume: rotation must be ({b}, 3, 3) for a batch of {b}, got {dims:?}");
    }
    if [b, c, d, h, w].contains(&0) {
        bail!("rotate_volume: empty volume {:?}", volume.dims());
    }
    let (dtype, dev) = (volume.dtype(), volume.device());
    // Unnormalizing is affine per axis, i = x' * size / 2 + (size - 1) / 2.
    let sizes = [w, h, d].map(|s| s as f64);
    let half = Tensor::new(&sizes.map(|s| s / 2.0), dev)?.to_dtype(dtype)?;
    let centre = Tensor::new(&sizes.map(|s| (s - 1.0) / 2.0), dev)?.to_dtype(dtype)?;
    normalized_grid(d, h, w)?
        .to_dtype(dtype)?
        .to_device(dev)?
        .broadcast_matmul(&rotation.to_dtype(dtype)?.transpose(1, 2)?)?
        .broadcast_mul(&half)?
        .broadcast_add(&centre)?
        .contiguous()
}

/// Voxel-centre coordinates (x, y, z) in (-1, 1) for every (d, h, w) in row-major order, (N, 3).
fn normalized_grid(d: usize, h: usize, w: usize) -> Result<Tensor> {
    let centre = |i: usize, size: usize| (2 * i + 1) as f64 / size as f64 - 1.0;
    let mut grid = Vec::with_capacity(d * h * w * 3);
    for z in 0..d {
        for y in 0..h {
            for x in 0..w {
                grid.extend([centre(x, w), centre(y, h), centre(z, d)]);
            }
        }
    }
    Tensor::from_vec(grid, (d * h * w, 3), &candle_core::Device::Cpu)
}

/// Trilinear sampling of `volume` at `pos` (B, N, 3) from differentiable candle ops.
fn sample_with_ops(volume: &Tensor, pos: &Tensor) -> Result<Tensor> {
    let (b, c, d, h, w) = volume.dims5()?;
    let (dtype, dev, n) = (volume.dtype(), volume.device(), d * h * w);
    let floor = pos.detach().floor()?;
    let frac = (pos - &floor)?;

    // Per axis and per corner offset (0 or 1): the integer coordinate clamped into the volume
    // (exact in i64 whatever the float type), and the linear weight with the out-of-range mask
    // folded in, so that a corner outside the volume weighs zero.
    let sizes = [w, h, d];
    let axis = |a: usize| -> Result<[(Tensor, Tensor); 2]> {
        let lo = floor.narrow(D::Minus1, a, 1)?.to_dtype(DType::I64)?;
        let t = frac.narrow(D::Minus1, a, 1)?;
        let max = sizes[a] as i64 - 1;
        let corner = |offset: f64, weight: Tensor| -> Result<(Tensor, Tensor)> {
            let at = (&lo + offset)?;
            let inside = at.ge(0i64)?.mul(&at.le(max)?)?.to_dtype(dtype)?;
            Ok((at.clamp(0i64, max)?, (weight * inside)?))
        };
        Ok([corner(0.0, t.affine(-1.0, 1.0)?)?, corner(1.0, t)?])
    };
    let [xs, ys, zs] = [axis(0)?, axis(1)?, axis(2)?];

    // Rows of the channels-last volume (B * D * H * W, C); batch b starts at row b * N.
    let rows = volume.permute((0, 2, 3, 4, 1))?.reshape((b * n, c))?;
    let first_row = (Tensor::arange(0i64, b as i64, dev)? * n as f64)?.reshape((b, 1, 1))?;
    let mut out: Option<Tensor> = None;
    for (iz, wz) in &zs {
        let plane = (iz * (h * w) as f64)?.broadcast_add(&first_row)?;
        for (iy, wy) in &ys {
            let line = (&plane + (iy * w as f64)?)?;
            let wzy = (wz * wy)?;
            for (ix, wx) in &xs {
                let index = (&line + ix)?.flatten_all()?;
                let weight = (&wzy * wx)?.reshape((b * n, 1))?;
                let term = rows.index_select(&index, 0)?.broadcast_mul(&weight)?;
                out = Some(match out {
                    None => term,
                    Some(acc) => (acc + term)?,
                });
            }
        }
    }
    let out = out.expect("eight corners");
    out.reshape((b, d, h, w, c))?
        .permute((0, 4, 1, 2, 3))?
        .contiguous()
}

/// The eight trilinear corners of one sample position: flat voxel offsets in a (D, H, W)
/// plane, weights (zero for corners outside the volume, whose offset is then 0) and the
/// weights' gradients w.r.t. the position (ix, iy, iz).
struct Corners {
    offset: [usize; 8],
    weight: [f64; 8],
    grad: [[f64; 3]; 8],
}

impl Corners {
    fn new(pos: &[f64; 3], (d, h, w): (usize, usize, usize)) -> Self {
        // Per axis: (coordinate, weight, d weight / d position) of the lower and upper corner.
        let axis = |p: f64, size: usize| -> [(usize, f64, f64); 2] {
            let lo = p.floor();
            let t = p - lo;
            let tap = |at: f64, weight: f64, slope: f64| {
                if at >= 0.0 && at < size as f64 {
                    (at as usize, weight, slope)
                } else {
                    (0, 0.0, 0.0)
                }
            };
            [tap(lo, 1.0 - t, -1.0), tap(lo + 1.0, t, 1.0)]
        };
        let (xs, ys, zs) = (axis(pos[0], w), axis(pos[1], h), axis(pos[2], d));
        let mut corners = Self {
            offset: [0; 8],
            weight: [0.0; 8],
            grad: [[0.0; 3]; 8],
        };
        for k in 0..8 {
            let ((x, wx, sx), (y, wy, sy), (z, wz, sz)) = (xs[k & 1], ys[(k >> 1) & 1], zs[k >> 2]);
            corners.offset[k] = (z * h + y) * w + x;
            corners.weight[k] = wx * wy * wz;
            corners.grad[k] = [sx * wy * wz, wx * sy * wz, wx * wy * sz];
        }
        corners
    }

    /// The interpolated value of one channel plane.
    fn sample<T: WithDType>(&self, plane: &[T]) -> f64 {
        (0..8)
            .map(|k| self.weight[k] * plane[self.offset[k]].to_f64())
            .sum()
    }
}

/// Batch size, channels and spatial size shared by the grid-sample operands, checked.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    batch: usize,
    channels: usize,
    dims: (usize, usize, usize),
}

impl Geometry {
    /// From a volume-shaped operand (B, C, D, H, W) and the positions (B, D * H * W, 3).
    fn new(volume: &Layout, pos: &Layout) -> Result<Self> {
        let (batch, channels, d, h, w) = volume.shape().dims5()?;
        if pos.dims() != [batch, d * h * w, 3] {
            bail!(
                "rotate_volume: positions {:?} do not fit volume {:?}",
                pos.dims(),
                volume.dims()
            );
        }
        Ok(Self {
            batch,
            channels,
            dims: (d, h, w),
        })
    }

    fn voxels(&self) -> usize {
        self.dims.0 * self.dims.1 * self.dims.2
    }

    /// The corners of every sample of batch item `b`.
    fn corners<T: WithDType>(&self, pos: &[T], b: usize) -> Vec<Corners> {
        let n = self.voxels();
        pos[b * n * 3..(b + 1) * n * 3]
            .par_chunks(3)
            .map(|p| Corners::new(&[p[0].to_f64(), p[1].to_f64(), p[2].to_f64()], self.dims))
            .collect()
    }

    /// The channel planes of batch item `b` in a volume-shaped buffer.
    fn planes(&self, b: usize) -> std::ops::Range<usize> {
        let len = self.channels * self.voxels();
        b * len..(b + 1) * len
    }
}

fn contiguous<'a, T: WithDType>(storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [T]> {
    let Some((start, end)) = layout.contiguous_offsets() else {
        bail!("rotate_volume: grid-sample operands must be contiguous");
    };
    Ok(&T::cpu_storage_as_slice(storage)?[start..end])
}

/// Runs a kernel generic over the float type `$t` on f32 or f64 storage.
macro_rules! float_kernel {
    ($dtype:expr, $t:ident => $kernel:expr) => {
        match $dtype {
            DType::F32 => {
                type $t = f32;
                CpuStorage::F32($kernel)
            }
            DType::F64 => {
                type $t = f64;
                CpuStorage::F64($kernel)
            }
            dt => bail!("rotate_volume: the fused kernel has no {dt:?} version"),
        }
    };
}

/// Samples `volume` (B, C, D, H, W) at `pos` (B, D * H * W, 3), voxel units.
struct GridSample;

impl GridSample {
    fn run<T: WithDType>(vol: &[T], pos: &[T], geo: Geometry) -> Vec<T> {
        let mut out = vec![T::zero(); vol.len()];
        for b in 0..geo.batch {
            let corners = geo.corners(pos, b);
            out[geo.planes(b)]
                .par_chunks_mut(geo.voxels())
                .zip(vol[geo.planes(b)].par_chunks(geo.voxels()))
                .for_each(|(out, plane)| {
                    for (o, corners) in out.iter_mut().zip(&corners) {
                        *o = T::from_f64(corners.sample(plane));
                    }
                });
        }
        out
    }
}

impl CustomOp2 for GridSample {
    fn name(&self) -> &'static str {
        "grid-sample-3d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let geo = Geometry::new(l1, l2)?;
        let out = float_kernel!(s1.dtype(), T => Self::run::<T>(
            contiguous(s1, l1)?,
            contiguous(s2, l2)?,
            geo,
        ));
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        volume: &Tensor,
        pos: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // candle asks for both gradients even when an input is a constant (a sampled viewpoint
        // in S's step): skip the pass nobody reads.
        let grad = grad.contiguous()?;
        let grad_volume = volume.track_op().then(|| pos.apply_op2(&grad, VolumeGrad));
        let grad_pos = pos
            .track_op()
            .then(|| volume.apply_op3(pos, &grad, PositionGrad));
        Ok((grad_volume.transpose()?, grad_pos.transpose()?))
    }
}

/// d loss / d volume from (pos, d loss / d out): every output scattered back onto its corners.
/// First order only: its backward is left unsupported, so a second derivative fails loudly.
struct VolumeGrad;

impl VolumeGrad {
    fn run<T: WithDType>(pos: &[T], grad: &[T], geo: Geometry) -> Vec<T> {
        let mut out = vec![T::zero(); grad.len()];
        for b in 0..geo.batch {
            let corners = geo.corners(pos, b);
            out[geo.planes(b)]
                .par_chunks_mut(geo.voxels())
                .zip(grad[geo.planes(b)].par_chunks(geo.voxels()))
                .for_each(|(plane, grad)| {
                    for (g, corners) in grad.iter().zip(&corners) {
                        let g = g.to_f64();
                        for k in 0..8 {
                            plane[corners.offset[k]] += T::from_f64(corners.weight[k] * g);
                        }
                    }
                });
        }
        out
    }
}

impl CustomOp2 for VolumeGrad {
    fn name(&self) -> &'static str {
        "grid-sample-3d-volume-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let geo = Geometry::new(l2, l1)?;
        let out = float_kernel!(s2.dtype(), T => Self::run::<T>(
            contiguous(s1, l1)?,
            contiguous(s2, l2)?,
            geo,
        ));
        Ok((out, l2.shape().clone()))
    }
}

/// d loss / d pos from (volume, pos, d loss / d out): the chain rule through the corner weights.
/// First order only, as [`VolumeGrad`].
struct PositionGrad;

impl PositionGrad {
    /// Samples per parallel work item: each walks all C channel planes for its samples.
    const CHUNK: usize = 256;

    fn run<T: WithDType>(vol: &[T], pos: &[T], grad: &[T], geo: Geometry) -> Vec<T> {
        let n = geo.voxels();
        let mut out = vec![T::zero(); pos.len()];
        for b in 0..geo.batch {
            let corners = geo.corners(pos, b);
            let (vol, grad) = (&vol[geo.planes(b)], &grad[geo.planes(b)]);
            out[b * n * 3..(b + 1) * n * 3]
                .par_chunks_mut(3 * Self::CHUNK)
                .zip(corners.par_chunks(Self::CHUNK))
                .enumerate()
                .for_each(|(chunk, (out, corners))| {
                    let samples = chunk * Self::CHUNK..chunk * Self::CHUNK + corners.len();
                    let mut acc = vec![[0.0f64; 3]; corners.len()];
                    for c in 0..geo.channels {
                        let plane = &vol[c * n..(c + 1) * n];
                        let grad = &grad[c * n..(c + 1) * n][samples.clone()];
                        for ((acc, corners), g) in acc.iter_mut().zip(corners).zip(grad) {
                            let g = g.to_f64();
                            for k in 0..8 {
                                let v = g * plane[corners.offset[k]].to_f64();
                                for (a, s) in acc.iter_mut().zip(corners.grad[k]) {
                                    *a += s * v;
                                }
                            }
                        }
                    }
                    for (out, acc) in out.chunks_mut(3).zip(acc) {
                        for (o, a) in out.iter_mut().zip(acc) {
                            *o = T::from_f64(a);
                        }
                    }
                });
        }
        out
    }
}

impl CustomOp3 for PositionGrad {
    fn name(&self) -> &'static str {
        "grid-sample-3d-position-grad"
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
        let geo = Geometry::new(l1, l2)?;
        if l3.dims() != l1.dims() {
            bail!(
                "rotate_volume: gradient {:?} does not fit volume {:?}",
                l3.dims(),
                l1.dims()
            );
        }
        let (vol, pos, grad) = (s1, s2, s3);
        let out = float_kernel!(vol.dtype(), T => Self::run::<T>(
            contiguous(vol, l1)?,
            contiguous(pos, l2)?,
            contiguous(grad, l3)?,
            geo,
        ));
        Ok((out, l2.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn tensor(shape: &[usize], seed: f64) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7548 + seed).sin()).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn to_vec(t: &Tensor) -> Vec<f64> {
        t.flatten_all().unwrap().to_vec1::<f64>().unwrap()
    }

    fn matmul3(a: [[f64; 3]; 3], b: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
        std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
    }

    /// R_az(a) R_el(e) R_ct(t) (docs/method.md, "Angles and rotations").
    fn rotation(a: f64, e: f64, t: f64) -> [[f64; 3]; 3] {
        let (ca, sa, ce, se, ct, st) = (a.cos(), a.sin(), e.cos(), e.sin(), t.cos(), t.sin());
        let az = [[ca, 0., sa], [0., 1., 0.], [-sa, 0., ca]];
        let el = [[1., 0., 0.], [0., ce, -se], [0., se, ce]];
        let ct_ = [[ct, -st, 0.], [st, ct, 0.], [0., 0., 1.]];
        matmul3(matmul3(az, el), ct_)
    }

    fn batch(rs: &[[[f64; 3]; 3]]) -> Tensor {
        let v: Vec<f64> = rs.iter().flatten().flatten().copied().collect();
        Tensor::from_vec(v, (rs.len(), 3, 3), &Device::Cpu).unwrap()
    }

    /// affine_grid + grid_sample (align_corners = false, zeros padding) written out in f64.
    /// Also returns how close any sample position came to an integer (a kink of the map).
    fn naive_rotate(volume: &Tensor, rs: &[[[f64; 3]; 3]]) -> (Vec<f64>, f64) {
        let (_, c, d, h, w) = volume.dims5().unwrap();
        let v = to_vec(volume);
        let mut out = vec![0.0; v.len()];
        let mut closest = f64::INFINITY;
        for (bi, r) in rs.iter().enumerate() {
            for (od, oh, ow) in
                (0..d).flat_map(|z| (0..h).flat_map(move |y| (0..w).map(move |x| (z, y, x))))
            {
                let p = [
                    (2 * ow + 1) as f64 / w as f64 - 1.0,
                    (2 * oh + 1) as f64 / h as f64 - 1.0,
                    (2 * od + 1) as f64 / d as f64 - 1.0,
                ];
                let q: [f64; 3] = std::array::from_fn(|i| (0..3).map(|k| r[i][k] * p[k]).sum());
                let size = [w, h, d];
                let pos: [f64; 3] =
                    std::array::from_fn(|i| ((q[i] + 1.0) * size[i] as f64 - 1.0) / 2.0);
                for p in pos {
                    closest = closest.min((p - p.round()).abs());
                }
                let base = pos.map(|p| p.floor());
                for corner in 0..8 {
                    let off = [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1];
                    let mut weight = 1.0;
                    let mut idx = [0usize; 3];
                    for i in 0..3 {
                        let at = base[i] + off[i] as f64;
                        let t = pos[i] - base[i];
                        weight *= if off[i] == 1 { t } else { 1.0 - t };
                        if at < 0.0 || at >= size[i] as f64 {
                            weight = 0.0;
                        } else {
                            idx[i] = at as usize;
                        }
                    }
                    if weight == 0.0 {
                        continue;
                    }
                    for ci in 0..c {
                        let src = (((bi * c + ci) * d + idx[2]) * h + idx[1]) * w + idx[0];
                        let dst = (((bi * c + ci) * d + od) * h + oh) * w + ow;
                        out[dst] += weight * v[src];
                    }
                }
            }
        }
        (out, closest)
    }

    fn assert_close(what: &str, got: &[f64], want: &[f64], tol: f64) {
        assert_eq!(got.len(), want.len(), "{what}");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol * w.abs().max(1.0),
                "{what}, entry {i}: got {g}, want {w}"
            );
        }
    }

    const IDENTITY: [[f64; 3]; 3] = [[1., 0., 0.], [0., 1., 0.], [0., 0., 1.]];

    type Rotate = fn(&Tensor, &Tensor) -> Result<Tensor>;
    /// The fused CPU kernel and the composition of candle ops that other devices run.
    const PATHS: [(&str, Rotate); 2] = [("fused", rotate_volume), ("ops", rotate_volume_with_ops)];

    #[test]
    fn identity_returns_the_volume() {
        let volume = tensor(&[2, 3, 3, 4, 5], 0.2);
        let rs = batch(&[IDENTITY, IDENTITY]);
        for ((path, rotate), dtype) in PATHS
            .into_iter()
            .flat_map(|p| [(p, DType::F64), (p, DType::F32)])
        {
            let got = rotate(
                &volume.to_dtype(dtype).unwrap(),
                &rs.to_dtype(dtype).unwrap(),
            )
            .unwrap();
            assert_eq!(got.dims(), volume.dims(), "{path}");
            assert_close(
                path,
                &to_vec(&got.to_dtype(DType::F64).unwrap()),
                &to_vec(&volume),
                1e-6,
            );
        }
    }

    #[test]
    fn quarter_azimuth_turn_permutes_depth_and_width() {
        // R_az(pi/2) (x, y, z) = (z, y, -x): output (d, h, w) reads input x' = z, i.e. column
        // w' = d, and z' = -x, i.e. slice d' = n - 1 - w. So out[d, h, w] = in[n - 1 - w, h, d]:
        // flip the volume along D, then swap the D and W axes.
        let n = 4;
        let volume = tensor(&[1, 2, n, n, n], 0.5);
        let v = to_vec(&volume);
        let by_index: Vec<f64> = (0..2 * n * n * n)
            .map(|i| {
                let (c, d, h, w) = (i / (n * n * n), i / (n * n) % n, i / n % n, i % n);
                v[((c * n + (n - 1 - w)) * n + h) * n + d]
            })
            .collect();
        let flipped = volume
            .flip(&[2])
            .unwrap()
            .transpose(2, 4)
            .unwrap()
            .contiguous()
            .unwrap();
        assert_close("flip", &to_vec(&flipped), &by_index, 0.0);
        let quarter = batch(&[rotation(std::f64::consts::FRAC_PI_2, 0.0, 0.0)]);
        for (path, rotate) in PATHS {
            let got = rotate(&volume, &quarter).unwrap();
            assert!(
                to_vec(&got)
                    .iter()
                    .zip(&by_index)
                    .all(|(g, w)| (g - w).abs() < 1e-12),
                "{path}"
            );
        }
    }

    #[test]
    fn generic_rotation_matches_naive_grid_sample() {
        // Unequal sizes catch swapped axes; the second matrix is not orthogonal and samples
        // well outside the volume.
        let volume = tensor(&[3, 2, 3, 4, 5], 0.8);
        let scaled = rotation(-1.1, 0.9, 2.0).map(|row| row.map(|v| 1.3 * v));
        let rs = [rotation(0.7, -0.4, 0.3), scaled, rotation(2.5, 0.2, -1.2)];
        let (want, _) = naive_rotate(&volume, &rs);
        let f32 = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        for (path, rotate) in PATHS {
            let got = rotate(&volume, &batch(&rs)).unwrap();
            assert_close(path, &to_vec(&got), &want, 1e-13);
            let got32 = rotate(&f32(&volume), &f32(&batch(&rs))).unwrap();
            assert_close(
                path,
                &to_vec(&got32.to_dtype(DType::F64).unwrap()),
                &want,
                1e-5,
            );
        }
    }

    /// Gradient of `loss(x)` by central differences in f64.
    fn numeric_grad(loss: impl Fn(&Tensor) -> f64, at: &Tensor, eps: f64) -> Vec<f64> {
        let base = to_vec(at);
        let eval = |v: &[f64]| loss(&Tensor::from_slice(v, at.shape(), &Device::Cpu).unwrap());
        (0..base.len())
            .map(|i| {
                let mut v = base.clone();
                v[i] += eps;
                let up = eval(&v);
                v[i] -= 2.0 * eps;
                (up - eval(&v)) / (2.0 * eps)
            })
            .collect()
    }

    #[test]
    fn gradients_match_finite_differences() {
        // The second rotation sends part of the grid outside the volume, so the masked
        // corners are exercised too.
        let rs = [rotation(0.7, -0.4, 0.3), rotation(-2.2, 0.5, 1.0)];
        let volume = Var::from_tensor(&tensor(&[2, 2, 3, 4, 5], 1.4)).unwrap();
        let (_, closest) = naive_rotate(&volume, &rs);
        // Finite differences of a piecewise-smooth map are only valid away from its kinks.
        assert!(
            closest > 1e-3,
            "a sample lies {closest} from a voxel boundary; pick other angles"
        );
        let matrix = Var::from_tensor(&batch(&rs)).unwrap();
        let g = tensor(volume.dims(), 3.3);
        for (path, rotate) in PATHS {
            let loss =
                |v: &Tensor, r: &Tensor| (rotate(v, r).unwrap() * &g).unwrap().sum_all().unwrap();
            let grads = loss(&volume, &matrix).backward().unwrap();
            let scalar = |t: Tensor| t.to_scalar::<f64>().unwrap();
            let want_volume = numeric_grad(|v| scalar(loss(v, &matrix)), &volume, 1e-5);
            let want_matrix = numeric_grad(|r| scalar(loss(&volume, r)), &matrix, 1e-7);
            assert_close(
                path,
                &to_vec(grads.get(&volume).unwrap()),
                &want_volume,
                1e-8,
            );
            assert_close(
                path,
                &to_vec(grads.get(&matrix).unwrap()),
                &want_matrix,
                1e-6,
            );
        }
    }

    #[test]
    fn gradient_reaches_the_tracked_input_when_the_other_is_constant() {
        let (volume, matrix) = (
            tensor(&[1, 2, 3, 4, 5], 0.9),
            batch(&[rotation(0.4, 0.3, -0.2)]),
        );
        let g = tensor(volume.dims(), 2.1);
        let grad_of = |v: &Tensor, r: &Tensor, wrt: &Var| {
            let loss = (rotate_volume(v, r).unwrap() * &g)
                .unwrap()
                .sum_all()
                .unwrap();
            to_vec(loss.backward().unwrap().get(wrt).unwrap())
        };
        let (vv, rv) = (
            Var::from_tensor(&volume).unwrap(),
            Var::from_tensor(&matrix).unwrap(),
        );
        let (both_v, both_r) = (grad_of(&vv, &rv, &vv), grad_of(&vv, &rv, &rv));
        assert_close("volume only", &grad_of(&vv, &matrix, &vv), &both_v, 1e-15);
        assert_close("rotation only", &grad_of(&volume, &rv, &rv), &both_r, 1e-15);
    }

    #[test]
    fn fused_second_derivative_fails_loudly() {
        let volume = Var::from_tensor(&tensor(&[1, 1, 2, 3, 4], 0.3)).unwrap();
        let matrix = Var::from_tensor(&batch(&[rotation(0.3, 0.2, 0.1)])).unwrap();
        let out = rotate_volume(&volume, &matrix)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        let grad = out.backward().unwrap().get(&matrix).unwrap().clone();
        assert!(grad.sqr().unwrap().sum_all().unwrap().backward().is_err());
    }

    #[test]
    fn rejects_bad_shapes() {
        let volume = tensor(&[2, 1, 2, 2, 2], 0.0);
        for (path, rotate) in PATHS {
            assert!(
                rotate(&volume, &batch(&[IDENTITY])).is_err(),
                "{path}: batch mismatch"
            );
            assert!(
                rotate(&volume, &tensor(&[2, 3, 4], 0.0)).is_err(),
                "{path}: not 3x3"
            );
            let flat = tensor(&[2, 2, 2, 2], 0.0);
            assert!(
                rotate(&flat, &batch(&[IDENTITY, IDENTITY])).is_err(),
                "{path}: 4D"
            );
        }
    }
}
