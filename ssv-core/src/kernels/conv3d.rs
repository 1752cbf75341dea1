//! 3D convolution (stride 1), for S's volume blocks
//! (supplementary Table 5; docs/method.md, "Networks").
//!
//! candle has no conv3d. A kd-deep 3D kernel sees, at output depth z, the input slices
//! z..z+kd; stacking those slices along the channel axis turns the 3D convolution into one 2D
//! convolution with `kd * Cin` input channels over every output slice: one [`conv2d`] call
//! with a kd-times deeper reduction instead of kd calls and kd - 1 sums of their outputs. It
//! inherits [`conv2d`]'s gradients (to any order).

use candle_core::{bail, Result, Tensor};

use super::conv2d::{conv2d, conv2d_with_bias};

/// (B, Cin, D, H, W) * (Cout, Cin, kd, kh, kw), zero padding `padding` on every side, stride 1
/// (PyTorch `F.conv3d` cross-correlation). Differentiable as far as [`conv2d`] is.
pub fn conv3d(xs: &Tensor, weight: &Tensor, padding: usize) -> Result<Tensor> {
    conv3d_impl(xs, weight, 1.0, None, padding)
}

/// [`conv3d`] plus `bias` (Cout) on every output channel, added by the 2D convolution op (see
/// [`conv2d_with_bias`]).
pub fn conv3d_with_bias(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    padding: usize,
) -> Result<Tensor> {
    conv3d_impl(xs, weight, 1.0, Some(bias), padding)
}

/// [`conv3d_with_bias`] with the weight `scale * weight`, the scale applied inside the op where
/// the direct kernels run (see conv2d's `scaled_conv2d_with_bias`).
pub fn scaled_conv3d_with_bias(
    xs: &Tensor,
    weight: &Tensor,
    scale: f64,
    bias: &Tensor,
    padding: usize,
) -> Result<Tensor> {
    conv3d_impl(xs, weight, scale, Some(bias), padding)
}

/// [`conv3d`] with the weight `scale * weight`, as [`scaled_conv3d_with_bias`] without a bias.
pub fn scaled_conv3d(xs: &Tensor, weight: &Tensor, scale: f64, padding: usize) -> Result<Tensor> {
    conv3d_impl(xs, weight, scale, None, padding)
}

fn conv3d_impl(
    xs: &Tensor,
    weight: &Tensor,
    scale: f64,
    bias: Option<&Tensor>,
    padding: usize,
) -> Result<Tensor> {
    let (b, cin, d, h, w) = xs.dims5()?;
    let (cout, wcin, kd, kh, kw) = weight.dims5()?;
    #[cfg(target_arch = "x86_64")]
    if super::direct3d::supports(xs, weight, padding) && wcin == cin {
        return super::direct3d::conv3d(xs, weight, scale, bias, padding);
    }
    let scaled;
    let weight = if scale == 1.0 {
        weight
    } else {
        scaled = (weight * scale)?;
        &scaled
    };
    if wcin != cin {
        bail!("conv3d: input has {cin} channels but the weight expects {wcin}");
    }
    let p2 = 2 * padding;
    if [kd, kh, kw].contains(&0) || kd > d + p2 || kh > h + p2 || kw > w + p2 {
        bail!(
            "conv3d: kernel {kd}x{kh}x{kw} is empty or exceeds the input {d}x{h}x{w} + 2x{padding}"
        );
    }
    let dout = d + p2 + 1 - kd;
    // Depth-major so that each depth tap is a slab of whole (Cin, H, W) slices.
    let xs = xs
        .pad_with_zeros(2, padding, padding)?
        .permute((0, 2, 1, 3, 4))?;
    let taps = (0..kd)
        .map(|dz| xs.narrow(1, dz, dout))
        .collect::<Result<Vec<_>>>()?;
    let stacked = Tensor::cat(&taps, 2)?.reshape((b * dout, kd * cin, h, w))?;
    // Channel index dz * Cin + ci on both sides.
    let weight = weight
        .permute((0, 2, 1, 3, 4))?
        .reshape((cout, kd * cin, kh, kw))?;
    // Output channel o of every slice is channel o of the volume, so the bias applies as is.
    let ys = match bias {
        Some(bias) => conv2d_with_bias(&stacked, &weight, bias, padding)?,
        None => conv2d(&stacked, &weight, padding)?,
    };
    let (_, _, hout, wout) = ys.dims4()?;
    ys.reshape((b, dout, cout, hout, wout))?
        .permute((0, 2, 1, 3, 4))?
        .contiguous()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Deterministic values in [-1, 1] that no two tests share by accident.
    fn values(n: usize, seed: f64) -> Vec<f64> {
        (0..n).map(|i| (i as f64 * 0.7548 + seed).sin()).collect()
    }

    fn tensor(shape: &[usize], seed: f64) -> Tensor {
        let n = shape.iter().product();
        Tensor::from_vec(values(n, seed), shape, &Device::Cpu).unwrap()
    }

    /// Cross-correlation with zero padding, straight from the definition.
    fn naive_conv3d(x: &Tensor, w: &Tensor, pad: usize) -> (Vec<usize>, Vec<f64>) {
        let (b, cin, d, h, wd) = x.dims5().unwrap();
        let (cout, _, kd, kh, kw) = w.dims5().unwrap();
        let xv = x.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let wv = w.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let (od, oh, ow) = (
            d + 2 * pad + 1 - kd,
            h + 2 * pad + 1 - kh,
            wd + 2 * pad + 1 - kw,
        );
        let mut out = vec![0.0; b * cout * od * oh * ow];
        let mut o = 0;
        for bi in 0..b {
            for co in 0..cout {
                for z in 0..od {
                    for y in 0..oh {
                        for xx in 0..ow {
                            let mut acc = 0.0;
                            for ci in 0..cin {
                                for (dz, dy, dx) in (0..kd).flat_map(|a| {
                                    (0..kh).flat_map(move |b| (0..kw).map(move |c| (a, b, c)))
                                }) {
                                    let (iz, iy, ix) = (z + dz, y + dy, xx + dx);
                                    if iz < pad || iy < pad || ix < pad {
                                        continue;
                                    }
                                    let (iz, iy, ix) = (iz - pad, iy - pad, ix - pad);
                                    if iz >= d || iy >= h || ix >= wd {
                                        continue;
                                    }
                                    let xi = (((bi * cin + ci) * d + iz) * h + iy) * wd + ix;
                                    let wi = (((co * cin + ci) * kd + dz) * kh + dy) * kw + dx;
                                    acc += xv[xi] * wv[wi];
                                }
                            }
                            out[o] = acc;
                            o += 1;
                        }
                    }
                }
            }
        }
        (vec![b, cout, od, oh, ow], out)
    }

    fn assert_close(got: &[f64], want: &[f64], tol: f64) {
        assert_eq!(got.len(), want.len());
        let scale = want.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol * scale,
                "entry {i}: got {g}, want {w} (scale {scale})"
            );
        }
    }

    #[test]
    fn matches_naive_loops() {
        // Odd, unequal sizes so that a swapped axis or an off-by-one in the padding shows.
        for (k, pad) in [(3, 1), (1, 0), (3, 0), (2, 1)] {
            let x = tensor(&[2, 3, 4, 5, 6], 0.3);
            let w = tensor(&[2, 3, k, k, k], 1.1);
            let y = conv3d(&x, &w, pad).unwrap();
            let (shape, want) = naive_conv3d(&x, &w, pad);
            assert_eq!(y.dims(), shape.as_slice(), "k={k} pad={pad}");
            assert_close(
                &y.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
                &want,
                1e-12,
            );
        }
    }

    /// d(sum(conv3d(x, w) * g)) by central differences in f64.
    fn numeric_grad(f: impl Fn(&Tensor) -> Tensor, at: &Tensor, g: &Tensor) -> Vec<f64> {
        let base = at.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let eps = 1e-5;
        let loss = |v: &[f64]| {
            let t = Tensor::from_slice(v, at.shape(), &Device::Cpu).unwrap();
            (f(&t) * g)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        (0..base.len())
            .map(|i| {
                let mut v = base.clone();
                v[i] += eps;
                let up = loss(&v);
                v[i] -= 2.0 * eps;
                (up - loss(&v)) / (2.0 * eps)
            })
            .collect()
    }

    #[test]
    fn gradients_match_finite_differences() {
        for (k, pad) in [(3, 1), (1, 0)] {
            let x = Var::from_tensor(&tensor(&[2, 2, 3, 4, 5], 0.7)).unwrap();
            let w = Var::from_tensor(&tensor(&[3, 2, k, k, k], 2.3)).unwrap();
            let y = conv3d(&x, &w, pad).unwrap();
            let g = tensor(y.dims(), 4.2);
            let grads = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
            let want_x = numeric_grad(|t| conv3d(t, &w, pad).unwrap(), &x, &g);
            let want_w = numeric_grad(|t| conv3d(&x, t, pad).unwrap(), &w, &g);
            let got_x = grads
                .get(&x)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            let got_w = grads
                .get(&w)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            assert_close(&got_x, &want_x, 1e-7);
            assert_close(&got_w, &want_w, 1e-7);
        }
    }

    #[test]
    fn rejects_bad_shapes() {
        let x = tensor(&[1, 2, 3, 3, 3], 0.0);
        assert!(
            conv3d(&x, &tensor(&[1, 3, 3, 3, 3], 0.0), 1).is_err(),
            "channel mismatch"
        );
        assert!(
            conv3d(&x, &tensor(&[1, 2, 5, 5, 5], 0.0), 0).is_err(),
            "kernel larger than input"
        );
        let empty = tensor(&[1, 2, 0, 1, 1], 0.0);
        assert!(conv3d(&x, &empty, 0).is_err(), "empty kernel");
        assert!(
            conv3d(
                &tensor(&[2, 3, 3, 3], 0.0),
                &tensor(&[1, 2, 1, 1, 1], 0.0),
                0
            )
            .is_err(),
            "4D input"
        );
    }
}
