//! Differentiable rigid rotation of S's 16^3 feature volume (SPEC section 3, step 2 of
//! section 4): PyTorch `affine_grid(theta = [R | 0], size, align_corners=False)` followed by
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
//! The integer corner is the floor of the position (no gradient); the gradient reaches the
//! rotation through the fractional interpolation weights, and the volume through eight gathers
//! on a channels-last copy of it.

use candle_core::{bail, DType, Result, Tensor, D};

/// Rotates `volume` (B, C, D, H, W) by `rotation` (B, 3, 3): every output voxel at normalized
/// (x, y, z) samples the input at `R (x, y, z)` trilinearly with zeros outside (PyTorch
/// `affine_grid` + `grid_sample`, align_corners = false). Differentiable w.r.t. both inputs.
pub fn rotate_volume(volume: &Tensor, rotation: &Tensor) -> Result<Tensor> {
    let (b, c, d, h, w) = volume.dims5()?;
    let dims = rotation.dims();
    if dims != [b, 3, 3] {
        bail!("rotate_volume: rotation must be ({b}, 3, 3) for a batch of {b}, got {dims:?}");
    }
    if [b, c, d, h, w].contains(&0) {
        bail!("rotate_volume: empty volume {:?}", volume.dims());
    }
    let (dtype, dev) = (volume.dtype(), volume.device());
    let n = d * h * w;

    // Source positions in voxel units, (B, N, 3) with columns (ix, iy, iz): unnormalizing is
    // affine, i = x' * size / 2 + (size - 1) / 2, so fold it into the grid and the rotation.
    let grid = normalized_grid(d, h, w)?.to_dtype(dtype)?.to_device(dev)?;
    let sizes = [w as f64, h as f64, d as f64];
    let half = Tensor::new(&sizes.map(|s| s / 2.0), dev)?.to_dtype(dtype)?;
    let centre = Tensor::new(&sizes.map(|s| (s - 1.0) / 2.0), dev)?.to_dtype(dtype)?;
    let pos = grid
        .broadcast_matmul(&rotation.to_dtype(dtype)?.transpose(1, 2)?)?
        .broadcast_mul(&half)?
        .broadcast_add(&centre)?;
    let floor = pos.detach().floor()?;
    let frac = (&pos - &floor)?;

    // Per axis and per corner offset (0 or 1): the integer coordinate clamped into the volume
    // (exact in i64 whatever the float type), and the linear weight with the out-of-range mask
    // folded in, so that a corner outside the volume weighs zero.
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

    /// SPEC section 3: R_az(a) R_el(e) R_ct(t).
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
        let (b, c, d, h, w) = volume.dims5().unwrap();
        let v = to_vec(volume);
        let mut out = vec![0.0; v.len()];
        let mut closest = f64::INFINITY;
        for bi in 0..b {
            let r = rs[bi];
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

    fn assert_close(got: &[f64], want: &[f64], tol: f64) {
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol * w.abs().max(1.0),
                "entry {i}: got {g}, want {w}"
            );
        }
    }

    const IDENTITY: [[f64; 3]; 3] = [[1., 0., 0.], [0., 1., 0.], [0., 0., 1.]];

    #[test]
    fn identity_returns_the_volume() {
        let volume = tensor(&[2, 3, 3, 4, 5], 0.2);
        let rs = batch(&[IDENTITY, IDENTITY]);
        for dtype in [DType::F64, DType::F32] {
            let got = rotate_volume(
                &volume.to_dtype(dtype).unwrap(),
                &rs.to_dtype(dtype).unwrap(),
            )
            .unwrap();
            assert_eq!(got.dims(), volume.dims());
            assert_close(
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
        let got = rotate_volume(
            &volume,
            &batch(&[rotation(std::f64::consts::FRAC_PI_2, 0.0, 0.0)]),
        )
        .unwrap();
        let flipped = volume
            .flip(&[2])
            .unwrap()
            .transpose(2, 4)
            .unwrap()
            .contiguous()
            .unwrap();
        let v = to_vec(&volume);
        let by_index: Vec<f64> = (0..2 * n * n * n)
            .map(|i| {
                let (c, d, h, w) = (i / (n * n * n), i / (n * n) % n, i / n % n, i % n);
                v[((c * n + (n - 1 - w)) * n + h) * n + d]
            })
            .collect();
        assert_close(&to_vec(&flipped), &by_index, 0.0);
        assert_close(&to_vec(&got), &by_index, 1e-12);
    }

    #[test]
    fn generic_rotation_matches_naive_grid_sample() {
        // Unequal sizes catch swapped axes; the second matrix is not orthogonal and samples
        // well outside the volume, the third is a plain permutation-like turn.
        let volume = tensor(&[3, 2, 3, 4, 5], 0.8);
        let scaled = rotation(-1.1, 0.9, 2.0).map(|row| row.map(|v| 1.3 * v));
        let rs = [rotation(0.7, -0.4, 0.3), scaled, rotation(2.5, 0.2, -1.2)];
        let (want, _) = naive_rotate(&volume, &rs);
        let got = rotate_volume(&volume, &batch(&rs)).unwrap();
        assert_close(&to_vec(&got), &want, 1e-13);
        let got32 = rotate_volume(
            &volume.to_dtype(DType::F32).unwrap(),
            &batch(&rs).to_dtype(DType::F32).unwrap(),
        )
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap();
        assert_close(&to_vec(&got32), &want, 1e-5);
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
        let loss = |v: &Tensor, r: &Tensor| {
            (rotate_volume(v, r).unwrap() * &g)
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let grads = loss(&volume, &matrix).backward().unwrap();
        let scalar = |t: Tensor| t.to_scalar::<f64>().unwrap();
        let want_volume = numeric_grad(|v| scalar(loss(v, &matrix)), &volume, 1e-5);
        let want_matrix = numeric_grad(|r| scalar(loss(&volume, r)), &matrix, 1e-7);
        assert_close(&to_vec(grads.get(&volume).unwrap()), &want_volume, 1e-8);
        assert_close(&to_vec(grads.get(&matrix).unwrap()), &want_matrix, 1e-6);
    }

    #[test]
    fn rejects_bad_shapes() {
        let volume = tensor(&[2, 1, 2, 2, 2], 0.0);
        assert!(
            rotate_volume(&volume, &batch(&[IDENTITY])).is_err(),
            "batch mismatch"
        );
        assert!(
            rotate_volume(&volume, &tensor(&[2, 3, 4], 0.0)).is_err(),
            "not 3x3"
        );
        assert!(
            rotate_volume(&tensor(&[2, 2, 2, 2], 0.0), &batch(&[IDENTITY, IDENTITY])).is_err(),
            "4D"
        );
    }
}
