//! Lambertian shading in the camera's frame, for an S that lights its images itself
//! (`SConfig::shading`; docs/method.md, "Shading").
//!
//! S's rotation is its only path from the viewpoint to the image, so without this the shading
//! of a collection lit from varied directions has to live in the rotating volume, where it
//! turns with the head. Here S draws an albedo and a depth map instead, and a light that
//! depends on the style only (so on nothing the viewpoint sets) shades them.

use candle_core::{Result, Tensor, D};

/// Shades images: `albedo` (B, 3, H, W) in S's output range (-1 black, 1 white), `depth`
/// (B, 1, H, W) in pixels along the camera's axis (larger: further away), `light` (B, 3) the
/// unnormalized direction towards the light in camera space (x right, y down, z away from the
/// camera, so a light from the camera's side has z < 0), `ambient` (B, 1) in [0, 1].
///
/// Each pixel's normal comes from the depth's central differences (the edges repeated), and
/// its shade is `ambient + (1 - ambient) * max(0, n . l)`; the image is
/// `(albedo + 1) * shade - 1`, so a fully lit pixel shows its albedo.
pub fn lambert(
    albedo: &Tensor,
    depth: &Tensor,
    light: &Tensor,
    ambient: &Tensor,
) -> Result<Tensor> {
    let (b, _, h, w) = depth.dims4()?;
    let gx = central_difference(depth, 3)?;
    let gy = central_difference(depth, 2)?;
    // n = (gx, gy, -1) / |.|
    let inv_norm = ((gx.sqr()? + gy.sqr()?)? + 1.0)?.sqrt()?.recip()?;
    let l = light.broadcast_div(&light.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?)?;
    let l = l.reshape((b, 3, 1, 1))?;
    let (lx, ly, lz) = (l.narrow(1, 0, 1)?, l.narrow(1, 1, 1)?, l.narrow(1, 2, 1)?);
    let dot =
        ((gx.broadcast_mul(&lx)? + gy.broadcast_mul(&ly)?)? - lz.broadcast_as((b, 1, h, w))?)?;
    let lambert = (dot * inv_norm)?.relu()?;
    let ambient = ambient.reshape((b, 1, 1, 1))?;
    let shade = ambient.broadcast_add(&lambert.broadcast_mul(&(1.0 - &ambient)?)?)?;
    (albedo + 1.0)?.broadcast_mul(&shade)? - 1.0
}

/// `(x[i + 1] - x[i - 1]) / 2` along `dim` (2: rows, 3: columns), the edge values repeated
/// beyond the edges (so an edge pixel gets half its one-sided difference).
fn central_difference(xs: &Tensor, dim: usize) -> Result<Tensor> {
    let n = xs.dim(dim)?;
    let first = xs.narrow(dim, 0, 1)?;
    let last = xs.narrow(dim, n - 1, 1)?;
    let padded = Tensor::cat(&[&first, xs, &last], dim)?;
    (padded.narrow(dim, 2, n)? - padded.narrow(dim, 0, n)?)? * 0.5
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    const CPU: Device = Device::Cpu;

    /// A plane whose depth grows by `sx` per column and `sy` per row, lit from `light`: every
    /// interior pixel has the normal (sx, sy, -1) / |.|, so its shade is known by hand.
    #[test]
    fn a_tilted_plane_is_shaded_by_hand() {
        let (h, w) = (5, 6);
        let (sx, sy) = (0.5f32, -0.25f32);
        let depth: Vec<f32> = (0..h)
            .flat_map(|y| (0..w).map(move |x| sx * x as f32 + sy * y as f32))
            .collect();
        let depth = Tensor::from_vec(depth, (1, 1, h, w), &CPU).unwrap();
        let albedo = Tensor::full(0.2f32, (1, 3, h, w), &CPU).unwrap();
        let light = [0.3f32, -0.4, -1.0];
        let l = Tensor::new(&[light], &CPU).unwrap();
        let ambient = Tensor::new(&[[0.25f32]], &CPU).unwrap();
        let out = lambert(&albedo, &depth, &l, &ambient).unwrap();

        let n = [sx, sy, -1.0];
        let norm = |v: [f32; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let dot = (n[0] * light[0] + n[1] * light[1] + n[2] * light[2]) / (norm(n) * norm(light));
        let expected = 1.2 * (0.25 + 0.75 * dot.max(0.0)) - 1.0;
        let out = out.squeeze(0).unwrap().to_vec3::<f32>().unwrap();
        for channel in &out {
            for row in &channel[1..h - 1] {
                for &v in &row[1..w - 1] {
                    assert!((v - expected).abs() < 1e-5, "{v} against {expected}");
                }
            }
        }
    }

    /// A light from behind the surface leaves only the ambient light.
    #[test]
    fn a_light_from_behind_leaves_the_ambient() {
        let depth = Tensor::zeros((1, 1, 3, 3), candle_core::DType::F32, &CPU).unwrap();
        let albedo = Tensor::full(1.0f32, (1, 3, 3, 3), &CPU).unwrap();
        let l = Tensor::new(&[[0.0f32, 0.0, 1.0]], &CPU).unwrap();
        let ambient = Tensor::new(&[[0.3f32]], &CPU).unwrap();
        let out = lambert(&albedo, &depth, &l, &ambient).unwrap();
        let out = out.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(
            out.iter().all(|v| (v - (2.0 * 0.3 - 1.0)).abs() < 1e-6),
            "{out:?}"
        );
    }

    /// Mirroring the albedo and depth and negating the light's x mirrors the image: what S's
    /// flip consistency relies on.
    #[test]
    fn the_mirror_image_is_lit_by_the_mirrored_light() {
        let (b, h, w) = (2, 4, 5);
        let albedo = Tensor::randn(0f32, 1.0, (b, 3, h, w), &CPU).unwrap();
        let depth = Tensor::randn(0f32, 1.0, (b, 1, h, w), &CPU).unwrap();
        let light = Tensor::new(&[[0.5f32, -0.2, -1.0], [-0.7, 0.1, -0.6]], &CPU).unwrap();
        let mirrored = (light.clone()
            * Tensor::new(&[[-1f32, 1.0, 1.0]], &CPU)
                .unwrap()
                .broadcast_as((b, 3))
                .unwrap())
        .unwrap();
        let ambient = Tensor::new(&[[0.2f32], [0.4]], &CPU).unwrap();
        let flip = |t: &Tensor| t.flip(&[3]).unwrap();
        let direct = flip(&lambert(&albedo, &depth, &light, &ambient).unwrap());
        let of_mirror = lambert(&flip(&albedo), &flip(&depth), &mirrored, &ambient).unwrap();
        let diff = (direct - of_mirror)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
    }

    /// The gradient reaches the albedo, the depth, the light and the ambient term (finite
    /// differences on the sum of the image).
    #[test]
    fn gradients_match_finite_differences() {
        let (h, w) = (4, 4);
        let albedo = candle_core::Var::randn(0f32, 0.5, (1, 3, h, w), &CPU).unwrap();
        let depth = candle_core::Var::randn(0f32, 0.5, (1, 1, h, w), &CPU).unwrap();
        let light = candle_core::Var::new(&[[0.4f32, -0.3, -1.0]], &CPU).unwrap();
        let ambient = candle_core::Var::new(&[[0.3f32]], &CPU).unwrap();
        let f = || {
            lambert(&albedo, &depth, &light, &ambient)
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let grads = f().backward().unwrap();
        for var in [&albedo, &depth, &light, &ambient] {
            let g = grads
                .get(var)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let values = var.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for i in [0, values.len() / 2, values.len() - 1] {
                let eps = 1e-2f32;
                let at = |d: f32| {
                    let mut v = values.clone();
                    v[i] += d;
                    var.set(&Tensor::from_vec(v, var.shape(), &CPU).unwrap())
                        .unwrap();
                    f().to_scalar::<f32>().unwrap()
                };
                let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
                var.set(&Tensor::from_vec(values.clone(), var.shape(), &CPU).unwrap())
                    .unwrap();
                assert!(
                    (numeric - g[i]).abs() < 2e-2 * (1.0 + numeric.abs()),
                    "{i}: {numeric} against {}",
                    g[i]
                );
            }
        }
    }
}
