//! Rotation matrices from viewpoints and the geodesic distance (docs/method.md, "Angles and
//! rotations"; paper Sec. 4 and 5: S rotates its 3D features by `R(v)`, errors are geodesic
//! distances, full-circle categories are calibrated by a best rotation alignment).
//!
//! Convention: `R = R_az(a) R_el(e) R_ct(t)` with
//! `R_az = [[c,0,s],[0,1,0],[-s,0,c]]` (about y), `R_el = [[1,0,0],[0,c,-s],[0,s,c]]` (about x)
//! and `R_ct = [[c,-s,0],[s,c,0],[0,0,1]]` (about z). Multiplied out:
//!
//! ```text
//! [ ca ct + sa se st   -ca st + sa se ct   sa ce ]
//! [ ce st               ce ct              -se    ]
//! [-sa ct + ca se st    sa st + ca se ct   ca ce ]
//! ```

use candle_core::{bail, Result, Tensor, D};
use nalgebra::Matrix3;

use crate::Viewpoint;

/// `R_az(a) R_el(e) R_ct(t)`.
pub fn rotation_matrix(v: &Viewpoint) -> Matrix3<f64> {
    let (sa, ca) = v.azimuth.sin_cos();
    let (se, ce) = v.elevation.sin_cos();
    let (st, ct) = v.tilt.sin_cos();
    let r_az = Matrix3::new(ca, 0.0, sa, 0.0, 1.0, 0.0, -sa, 0.0, ca);
    let r_el = Matrix3::new(1.0, 0.0, 0.0, 0.0, ce, -se, 0.0, se, ce);
    let r_ct = Matrix3::new(ct, -st, 0.0, st, ct, 0.0, 0.0, 0.0, 1.0);
    r_az * r_el * r_ct
}

/// Below this `|cos e|` the matrix is treated as gimbal locked. Away from the lock the angles
/// come from entries scaled by `cos e`, so rounding errors `eps` grow to `eps / |cos e|`; at
/// the lock the dropped terms are `O(|cos e|)`: `sqrt(f64::EPSILON)` balances the two.
const GIMBAL_LOCK: f64 = 1.5e-8;

/// The inverse of [`rotation_matrix`] for a rotation matrix: azimuth and tilt in `(-pi, pi]`,
/// elevation in `[-pi/2, pi/2]`. At gimbal lock (`e = +-pi/2`, where only `a - t` or `a + t`
/// is determined) the tilt is set to 0 and the whole in-plane rotation goes to the azimuth.
pub fn viewpoint_from_matrix(r: &Matrix3<f64>) -> Viewpoint {
    let cos_e = r[(1, 0)].hypot(r[(1, 1)]);
    let elevation = (-r[(1, 2)]).atan2(cos_e);
    if cos_e < GIMBAL_LOCK {
        // With t = 0 the first column is (ca, 0, -sa) whatever e is.
        Viewpoint::new((-r[(2, 0)]).atan2(r[(0, 0)]), elevation, 0.0)
    } else {
        Viewpoint::new(
            r[(0, 2)].atan2(r[(2, 2)]),
            elevation,
            r[(1, 0)].atan2(r[(1, 1)]),
        )
    }
}

/// The rotation angle of `r1^T r2` in radians, in `[0, pi]` (docs/method.md, "Angles and
/// rotations"): `||log(r1^T r2)||_F / sqrt(2)`.
///
/// Computed as `atan2(sin, cos)` from the skew and trace parts of `r1^T r2`: `acos` of the
/// trace alone would need a clamp for slightly non-orthonormal inputs and loses half the digits
/// near 0 (an angle of 1e-9 would read as 0 or 2e-8).
pub fn geodesic_distance(r1: &Matrix3<f64>, r2: &Matrix3<f64>) -> f64 {
    let m = r1.transpose() * r2;
    let cos = 0.5 * (m.trace() - 1.0);
    let sin = 0.5 * (m - m.transpose()).norm() / std::f64::consts::SQRT_2;
    sin.atan2(cos)
}

/// [`geodesic_distance`] between the rotations of two viewpoints.
pub fn geodesic_distance_viewpoints(v1: &Viewpoint, v2: &Viewpoint) -> f64 {
    geodesic_distance(&rotation_matrix(v1), &rotation_matrix(v2))
}

/// (B, 3, 3) rotation matrices from (B, 3) cosines and sines of (azimuth, elevation, tilt);
/// differentiable w.r.t. both, so gradients reach the viewpoint heads
/// ([`crate::viewpoint::ViewpointHeads::cos_sin`]).
pub fn rotation_matrices_from_cos_sin(cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let (b, three) = cos.dims2()?;
    if three != 3 || sin.dims() != cos.dims() {
        bail!(
            "rotation matrices: expected cos and sin (B, 3), got {:?} and {:?}",
            cos.shape(),
            sin.shape()
        )
    }
    let zero = Tensor::zeros((b, 1), cos.dtype(), cos.device())?;
    let one = Tensor::ones((b, 1), cos.dtype(), cos.device())?;
    let column = |t: &Tensor, k: usize| t.narrow(D::Minus1, k, 1);
    let (ca, ce, ct) = (column(cos, 0)?, column(cos, 1)?, column(cos, 2)?);
    let (sa, se, st) = (column(sin, 0)?, column(sin, 1)?, column(sin, 2)?);
    let matrix = |entries: [&Tensor; 9]| Tensor::cat(&entries, 1)?.reshape((b, 3, 3));
    let r_az = matrix([&ca, &zero, &sa, &zero, &one, &zero, &sa.neg()?, &zero, &ca])?;
    let r_el = matrix([&one, &zero, &zero, &zero, &ce, &se.neg()?, &zero, &se, &ce])?;
    let r_ct = matrix([&ct, &st.neg()?, &zero, &st, &ct, &zero, &zero, &zero, &one])?;
    r_az.matmul(&r_el)?.matmul(&r_ct)
}

/// (B, 3, 3) rotation matrices from (B, 3) angles in radians (azimuth, elevation, tilt).
pub fn rotation_matrices(angles: &Tensor) -> Result<Tensor> {
    rotation_matrices_from_cos_sin(&angles.cos()?, &angles.sin()?)
}

/// The rotation `Q` minimising `sum_i ||Q pred_i - gt_i||_F^2` (orthogonal Procrustes / Kabsch
/// on `M = sum_i gt_i pred_i^T`: `Q = U diag(1, 1, det(U V^T)) V^T` from `M = U S V^T`), used to
/// calibrate V's frame to a dataset's for full-circle categories.
///
/// Pairs are zipped, so items beyond the shorter slice are ignored; no pairs give the identity,
/// non-finite inputs a NaN matrix.
pub fn best_rotation_alignment(pred: &[Matrix3<f64>], gt: &[Matrix3<f64>]) -> Matrix3<f64> {
    if pred.is_empty() || gt.is_empty() {
        return Matrix3::identity();
    }
    let m: Matrix3<f64> = pred.iter().zip(gt).map(|(p, g)| g * p.transpose()).sum();
    if !m.iter().all(|x| x.is_finite()) {
        return Matrix3::from_element(f64::NAN);
    }
    // A 3x3 SVD converges in a handful of sweeps; the cap only guards against a hang.
    let Some(svd) = m.try_svd(true, true, f64::EPSILON, 1000) else {
        return Matrix3::from_element(f64::NAN);
    };
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Matrix3::from_element(f64::NAN);
    };
    let d = (u * v_t).determinant().signum();
    u * Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, d)) * v_t
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use nalgebra::{Rotation3, Unit, Vector3};
    use std::f64::consts::{FRAC_PI_2, PI};

    const DEV: Device = Device::Cpu;

    /// Deterministic uniform samples in `[lo, hi)` (splitmix64), so failures reproduce.
    fn uniform(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Result<Tensor> {
        let mut state = seed;
        let n = shape.iter().product();
        let data: Vec<f64> = (0..n)
            .map(|_| {
                state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                z ^= z >> 31;
                lo + (hi - lo) * (z >> 11) as f64 / (1u64 << 53) as f64
            })
            .collect();
        Tensor::from_vec(data, shape, &DEV)
    }

    fn max_diff(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
        (a - b).abs().max()
    }

    /// `n` viewpoints with azimuth and tilt in (-pi, pi), elevation in (-pi/2, pi/2).
    fn random_viewpoints(n: usize, seed: u64) -> Result<Vec<Viewpoint>> {
        let u = uniform(&[n, 3], seed, -1.0, 1.0)?.to_vec2::<f64>()?;
        Ok(u.iter()
            .map(|r| Viewpoint::new(PI * r[0], FRAC_PI_2 * r[1], PI * r[2]))
            .collect())
    }

    fn axis_angle(axis: [f64; 3], angle: f64) -> Matrix3<f64> {
        let axis = Unit::new_normalize(Vector3::from(axis));
        *Rotation3::from_axis_angle(&axis, angle).matrix()
    }

    /// Autograd gradient of the scalar `f` at `x` against central differences (all f64).
    fn check_gradient(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Tensor, tol: f64) -> Result<()> {
        let var = Var::from_tensor(x)?;
        let grads = f(var.as_tensor())?.backward()?;
        let analytic = grads
            .get(var.as_tensor())
            .expect("no gradient")
            .flatten_all()?;
        let analytic = analytic.to_vec1::<f64>()?;
        let x0 = x.flatten_all()?.to_vec1::<f64>()?;
        let eval = |i: usize, h: f64| -> Result<f64> {
            let mut xs = x0.clone();
            xs[i] += h;
            f(&Tensor::from_vec(xs, x.shape(), x.device())?)?.to_scalar::<f64>()
        };
        let h = 1e-6;
        for (i, g) in analytic.iter().enumerate() {
            let numeric = (eval(i, h)? - eval(i, -h)?) / (2.0 * h);
            let tol = tol * (1.0 + g.abs().max(numeric.abs()));
            assert!(
                (g - numeric).abs() <= tol,
                "d/dx[{i}]: autograd {g}, finite differences {numeric}"
            );
        }
        Ok(())
    }

    #[test]
    fn elementary_rotations_on_hand_values() {
        let (c, s) = (0.75f64.sqrt(), 0.5);
        let deg30 = 30f64.to_radians();
        let r_az = Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c);
        let r_el = Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c);
        let r_ct = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
        assert!(max_diff(&rotation_matrix(&Viewpoint::new(deg30, 0.0, 0.0)), &r_az) < 1e-15);
        assert!(max_diff(&rotation_matrix(&Viewpoint::new(0.0, deg30, 0.0)), &r_el) < 1e-15);
        assert!(max_diff(&rotation_matrix(&Viewpoint::new(0.0, 0.0, deg30)), &r_ct) < 1e-15);
        // Azimuth turns about y: a quarter turn sends x to -z.
        let quarter = rotation_matrix(&Viewpoint::new(FRAC_PI_2, 0.0, 0.0));
        assert!((quarter * Vector3::x() - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-15);
    }

    #[test]
    fn composition_matches_the_closed_form() -> Result<()> {
        for v in random_viewpoints(50, 1)? {
            let (sa, ca) = v.azimuth.sin_cos();
            let (se, ce) = v.elevation.sin_cos();
            let (st, ct) = v.tilt.sin_cos();
            #[rustfmt::skip]
            let want = Matrix3::new(
                ca * ct + sa * se * st, -ca * st + sa * se * ct, sa * ce,
                ce * st, ce * ct, -se,
                -sa * ct + ca * se * st, sa * st + ca * se * ct, ca * ce,
            );
            let r = rotation_matrix(&v);
            assert!(max_diff(&r, &want) < 1e-15);
            assert!(max_diff(&(r.transpose() * r), &Matrix3::identity()) < 1e-14);
            assert!((r.determinant() - 1.0).abs() < 1e-14);
        }
        Ok(())
    }

    #[test]
    fn tensor_matches_host() -> Result<()> {
        let vps = random_viewpoints(8, 2)?;
        let angles: Vec<f64> = vps.iter().flat_map(Viewpoint::as_array).collect();
        let angles = Tensor::from_vec(angles, (8, 3), &DEV)?;
        let r = rotation_matrices(&angles)?.to_vec3::<f64>()?;
        for (got, v) in r.iter().zip(&vps) {
            let want = rotation_matrix(v);
            for i in 0..3 {
                for j in 0..3 {
                    assert!((got[i][j] - want[(i, j)]).abs() < 1e-15);
                }
            }
        }
        let f32_angles = angles.to_dtype(candle_core::DType::F32)?;
        assert_eq!(rotation_matrices(&f32_angles)?.dims(), [8, 3, 3]);
        Ok(())
    }

    #[test]
    fn matrix_viewpoint_round_trip() -> Result<()> {
        for v in random_viewpoints(200, 3)? {
            let r = rotation_matrix(&v);
            let back = viewpoint_from_matrix(&r);
            assert!(
                max_diff(&rotation_matrix(&back), &r) < 1e-13,
                "{v:?} -> {back:?}"
            );
            for (a, b) in v.as_array().iter().zip(back.as_array()) {
                assert!((a - b).abs() < 1e-12, "{v:?} -> {back:?}");
            }
        }
        // Gimbal lock: only a -+ t is determined; tilt goes to 0 and the matrix is kept.
        for (e, a, t) in [
            (FRAC_PI_2, 0.4, -1.1),
            (-FRAC_PI_2, 2.5, 1.9),
            (FRAC_PI_2, -3.0, 3.0),
        ] {
            let r = rotation_matrix(&Viewpoint::new(a, e, t));
            let back = viewpoint_from_matrix(&r);
            assert_eq!(back.tilt, 0.0);
            assert!((back.elevation - e).abs() < 1e-15);
            assert!(max_diff(&rotation_matrix(&back), &r) < 1e-14, "{back:?}");
        }
        // Near the lock the matrix survives on both sides of the threshold.
        for gap in [1e-6, 1e-8, 1.4e-8, 1.6e-8, 1e-9, 1e-11] {
            let r = rotation_matrix(&Viewpoint::new(0.7, FRAC_PI_2 - gap, -2.2));
            let err = max_diff(&rotation_matrix(&viewpoint_from_matrix(&r)), &r);
            assert!(err < 3e-8, "gap {gap}: {err}");
        }
        Ok(())
    }

    #[test]
    fn geodesic_distance_of_known_rotations() -> Result<()> {
        let id = Matrix3::identity();
        for a in [0.0, 1e-9, 0.3, -1.2, 2.0, PI - 1e-9, PI] {
            for v in [
                Viewpoint::new(a, 0.0, 0.0),
                Viewpoint::new(0.0, a, 0.0),
                Viewpoint::new(0.0, 0.0, a),
            ] {
                let d = geodesic_distance(&id, &rotation_matrix(&v));
                assert!(
                    (d - a.abs()).abs() < 1e-15 * (1.0 + a.abs()) + 2e-16,
                    "{v:?}: {d}"
                );
            }
        }
        // Against nalgebra's axis-angle rotations, composed with an arbitrary base rotation on
        // either side, and symmetric.
        let bases = random_viewpoints(20, 4)?;
        for (i, base) in bases.iter().enumerate() {
            let base = rotation_matrix(base);
            let angle = 3.1 * (i as f64 + 0.5) / bases.len() as f64;
            let q = axis_angle([1.0, -2.0, 0.5 + i as f64], angle);
            assert!((geodesic_distance(&base, &(base * q)) - angle).abs() < 1e-13);
            assert!((geodesic_distance(&(q * base), &base) - angle).abs() < 1e-13);
        }
        let (v1, v2) = (
            Viewpoint::from_deg(10.0, 20.0, 30.0),
            Viewpoint::from_deg(-40.0, 5.0, 0.0),
        );
        let d12 = geodesic_distance_viewpoints(&v1, &v2);
        assert!((d12 - geodesic_distance_viewpoints(&v2, &v1)).abs() < 1e-15);
        // Slightly non-orthonormal input stays finite and in range.
        let d = geodesic_distance(&id, &(id * (1.0 + 1e-7)));
        assert!(d.is_finite() && (0.0..1e-6).contains(&d));
        let d = geodesic_distance(
            &id,
            &(rotation_matrix(&Viewpoint::new(PI, 0.0, 0.0)) * 1.001),
        );
        assert!((d - PI).abs() < 1e-12);
        Ok(())
    }

    #[test]
    fn alignment_recovers_a_known_rotation() -> Result<()> {
        let q = axis_angle([0.3, 1.0, -0.4], 2.7);
        let pred: Vec<Matrix3<f64>> = random_viewpoints(30, 5)?
            .iter()
            .map(rotation_matrix)
            .collect();
        let gt: Vec<Matrix3<f64>> = pred.iter().map(|p| q * p).collect();
        assert!(max_diff(&best_rotation_alignment(&pred, &gt), &q) < 1e-12);

        // With noise the answer is a rotation and no nearby rotation does better.
        let noise = random_viewpoints(30, 6)?;
        let noisy: Vec<Matrix3<f64>> = gt
            .iter()
            .zip(&noise)
            .map(|(g, n)| {
                g * rotation_matrix(&Viewpoint::from_array(n.as_array().map(|x| 0.2 * x)))
            })
            .collect();
        let best = best_rotation_alignment(&pred, &noisy);
        assert!(max_diff(&(best.transpose() * best), &Matrix3::identity()) < 1e-13);
        assert!((best.determinant() - 1.0).abs() < 1e-13);
        let cost = |m: &Matrix3<f64>| -> f64 {
            pred.iter()
                .zip(&noisy)
                .map(|(p, g)| (m * p - g).norm_squared())
                .sum()
        };
        for axis in [
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 1.0, -1.0],
        ] {
            for step in [1e-3, -1e-3] {
                assert!(cost(&(best * axis_angle(axis, step))) > cost(&best));
            }
        }

        // A reflection in the data still gives a proper rotation.
        let reflected: Vec<Matrix3<f64>> = gt.iter().map(|g| -g).collect();
        let r = best_rotation_alignment(&pred, &reflected);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        assert_eq!(best_rotation_alignment(&[], &[]), Matrix3::identity());
        assert!(
            best_rotation_alignment(&[Matrix3::from_element(f64::NAN)], &gt[..1])[(0, 0)].is_nan()
        );
        Ok(())
    }

    #[test]
    fn tensor_gradients_match_finite_differences() -> Result<()> {
        let w = uniform(&[2, 3, 3], 100, -1.0, 1.0)?;
        let angles = uniform(&[2, 3], 101, -3.0, 3.0)?;
        check_gradient(|x| (rotation_matrices(x)? * &w)?.sum_all(), &angles, 1e-8)?;
        // cos and sin as independent inputs (V's heads give them separately).
        let (cos, sin) = (angles.cos()?, angles.sin()?);
        check_gradient(
            |c| (rotation_matrices_from_cos_sin(c, &sin)? * &w)?.sum_all(),
            &cos,
            1e-8,
        )?;
        check_gradient(
            |s| (rotation_matrices_from_cos_sin(&cos, s)? * &w)?.sum_all(),
            &sin,
            1e-8,
        )
    }

    #[test]
    fn bad_shapes_are_errors() -> Result<()> {
        let x = Tensor::zeros((2, 3), candle_core::DType::F32, &DEV)?;
        assert!(rotation_matrices_from_cos_sin(&x, &x.narrow(0, 0, 1)?).is_err());
        assert!(rotation_matrices(&Tensor::zeros((2, 2), candle_core::DType::F32, &DEV)?).is_err());
        assert!(rotation_matrices(&Tensor::zeros(3, candle_core::DType::F32, &DEV)?).is_err());
        Ok(())
    }
}
