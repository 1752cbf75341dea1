//! Normalisations: instance norm, PixelNorm, minibatch stddev (docs/method.md, "Networks";
//! supplementary Tables 4 and 5); AdaIN is [`super::adain`].
//!
//! All are compositions of differentiable candle ops, so they can be differentiated twice
//! (instance norm and minibatch stddev sit inside V, under the WGAN-GP double backward).
//! Instance norm is defined with the fused kernels it falls back to
//! ([`crate::kernels::composed`]) and re-exported here.

use candle_core::{bail, Result, Tensor, D};

use crate::collective;

pub use crate::kernels::composed::{instance_norm, EPS};

/// PixelNorm: `z / sqrt(mean(z^2) + 1e-8)` along the feature axis of (B, N).
pub fn pixel_norm(zs: &Tensor) -> Result<Tensor> {
    let inv_rms = (zs.sqr()?.mean_keepdim(D::Minus1)? + 1e-8)?
        .sqrt()?
        .recip()?;
    zs.broadcast_mul(&inv_rms)
}

/// Added to the variance inside the minibatch stddev's root; with `per_sample` the channel is
/// `sqrt(STDDEV_EPS)` everywhere.
pub const STDDEV_EPS: f64 = 1e-8;

/// Appends the minibatch-stddev channel to (B, C, H, W): the mean over (C, H, W) of the
/// per-position standard deviation across the batch (biased, + 1e-8 inside the root).
/// `per_sample` computes it as for a batch of one, so outputs do not depend on batch mates.
pub fn minibatch_stddev(xs: &Tensor, per_sample: bool) -> Result<Tensor> {
    let (b, _c, h, w) = xs.dims4()?;
    if b == 0 {
        bail!("minibatch stddev: empty batch")
    }
    let std = if per_sample {
        // A batch of one has zero variance.
        Tensor::ones((b, 1, h, w), xs.dtype(), xs.device())?.affine(STDDEV_EPS.sqrt(), 0.0)?
    } else {
        let std = match collective::current() {
            None => {
                let centered = xs.broadcast_sub(&xs.mean_keepdim(0)?)?;
                (centered.sqr()?.mean_keepdim(0)? + STDDEV_EPS)?
                    .sqrt()?
                    .mean_all()?
            }
            Some(part) => split_batch_std(xs, &part)?,
        };
        // `cat` is fast only on contiguous pieces; this one is small.
        std.reshape((1, 1, 1, 1))?
            .broadcast_as((b, 1, h, w))?
            .contiguous()?
    };
    Tensor::cat(&[&xs.contiguous()?, &std], 1)
}

/// The stddev statistic of a batch split over a [`collective::Group`], `xs` being this part's
/// rows: the two passes of the unsplit statistic (the mean, then the squared deviations), each
/// summed over the parts, so value and gradient are the whole batch's.
fn split_batch_std(xs: &Tensor, part: &collective::Member) -> Result<Tensor> {
    let rows = Tensor::new(&[xs.dim(0)? as f64], xs.device())?;
    let n = part.all_reduce_sum(&rows)?.to_vec1::<f64>()?[0];
    let mean = (part.all_reduce_sum(&xs.sum_keepdim(0)?)? / n)?;
    let centered = xs.broadcast_sub(&mean)?;
    let var = (part.all_reduce_sum(&centered.sqr()?.sum_keepdim(0)?)? / n)?;
    (var + STDDEV_EPS)?.sqrt()?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::AdaIn;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarBuilder;
    use candle_nn::VarMap;
    use std::collections::HashMap;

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

    fn values(t: &Tensor) -> Result<Vec<f64>> {
        t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()
    }

    fn max_abs_diff(a: &Tensor, b: &[f64]) -> Result<f64> {
        let a = values(a)?;
        assert_eq!(a.len(), b.len());
        Ok(a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max))
    }

    /// Instance norm of each of `planes` contiguous groups of `n` values, in f64 loops.
    fn naive_instance_norm(x: &[f64], n: usize) -> Vec<f64> {
        x.chunks(n)
            .flat_map(|p| {
                let mean = p.iter().sum::<f64>() / n as f64;
                let var = p.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
                p.iter().map(move |v| (v - mean) / (var + EPS).sqrt())
            })
            .collect()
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
        let h = 1e-5;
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

    /// `sum(w * f(x))`, a scalar whose gradient probes every output of `f`.
    fn weighted<'a>(
        f: impl Fn(&Tensor) -> Result<Tensor> + 'a,
        w: &'a Tensor,
    ) -> impl Fn(&Tensor) -> Result<Tensor> + 'a {
        move |x| (f(x)? * w)?.sum_all()
    }

    /// `x -> sum(v * d/dx sum(u * f(x)))`: differentiating it is a double backward through `f`.
    fn gradient_probe<'a>(
        f: impl Fn(&Tensor) -> Result<Tensor> + 'a,
        u: &'a Tensor,
        v: &'a Tensor,
    ) -> impl Fn(&Tensor) -> Result<Tensor> + 'a {
        move |x| {
            let x = Var::from_tensor(x)?;
            let grads = (f(x.as_tensor())? * u)?.sum_all()?.backward()?;
            (grads.get(x.as_tensor()).expect("no gradient") * v)?.sum_all()
        }
    }

    /// An AdaIn over `weight`, `bias` as given (a builder that only reads).
    fn adain_from(weight: &Tensor, bias: &Tensor) -> Result<AdaIn> {
        let (two_c, style_dim) = weight.dims2()?;
        let tensors = HashMap::from([
            ("style.weight".to_string(), weight.clone()),
            ("style.bias".to_string(), bias.clone()),
        ]);
        AdaIn::new(
            two_c / 2,
            style_dim,
            VarBuilder::from_tensors(tensors, DType::F64, &DEV),
        )
    }

    #[test]
    fn instance_norm_matches_naive() -> Result<()> {
        for (k, shape) in [vec![2, 3, 4, 5], vec![2, 3, 2, 3, 4], vec![1, 2, 1, 1]]
            .into_iter()
            .enumerate()
        {
            let x = uniform(&shape, k as u64, -3.0, 5.0)?;
            let want = naive_instance_norm(&values(&x)?, shape[2..].iter().product());
            let got = instance_norm(&x)?;
            assert_eq!(got.dims(), shape.as_slice());
            assert!(max_abs_diff(&got, &want)? < 1e-13);
            assert!(max_abs_diff(&instance_norm(&x.to_dtype(DType::F32)?)?, &want)? < 1e-5);
        }
        // A constant channel maps to 0 (eps keeps the division finite).
        let constant = Tensor::full(7f64, (1, 1, 3, 3), &DEV)?;
        assert!(max_abs_diff(&instance_norm(&constant)?, &[0.0; 9])? < 1e-12);
        Ok(())
    }

    #[test]
    fn pixel_norm_matches_naive() -> Result<()> {
        let z = uniform(&[3, 7], 1, -2.0, 2.0)?;
        let want: Vec<f64> = values(&z)?
            .chunks(7)
            .flat_map(|r| {
                let rms = (r.iter().map(|v| v * v).sum::<f64>() / 7.0 + 1e-8).sqrt();
                r.iter().map(move |v| v / rms).collect::<Vec<_>>()
            })
            .collect();
        assert!(max_abs_diff(&pixel_norm(&z)?, &want)? < 1e-14);
        Ok(())
    }

    /// Split over 3 threads as a collective group, the stddev channel and the gradient of a
    /// weighted sum of it (f64) equal the whole batch's to 1e-12.
    #[test]
    fn split_minibatch_stddev_matches_the_whole_batch() -> Result<()> {
        let x = uniform(&[7, 3, 2, 2], 17, -1.0, 1.0)?;
        let w = uniform(&[7, 4, 2, 2], 18, -1.0, 1.0)?;
        let gradient = |x: &Tensor, w: &Tensor| -> Result<(Vec<f64>, Vec<f64>)> {
            let x = Var::from_tensor(x)?;
            let out = minibatch_stddev(x.as_tensor(), false)?;
            let grads = (out.clone() * w)?.sum_all()?.backward()?;
            Ok((values(&out)?, values(grads.get(x.as_tensor()).unwrap())?))
        };
        let (whole_out, whole_grad) = gradient(&x, &w)?;
        let rows = [(0, 3), (3, 2), (5, 2)];
        let group = collective::Group::new(rows.len());
        let parts: Vec<Result<(Vec<f64>, Vec<f64>)>> = std::thread::scope(|s| {
            let handles: Vec<_> = rows
                .iter()
                .enumerate()
                .map(|(rank, &(start, len))| {
                    let (group, x, w) = (&group, &x, &w);
                    s.spawn(move || {
                        collective::as_member(group.member(rank), || {
                            gradient(&x.narrow(0, start, len)?, &w.narrow(0, start, len)?)
                        })
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let (mut out, mut grad) = (Vec::new(), Vec::new());
        for part in parts {
            let (o, g) = part?;
            out.extend(o);
            grad.extend(g);
        }
        for (got, want) in [(&out, &whole_out), (&grad, &whole_grad)] {
            let worst = got
                .iter()
                .zip(want)
                .fold(0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(worst < 1e-12, "differs by {worst}");
        }
        Ok(())
    }

    #[test]
    fn minibatch_stddev_matches_naive() -> Result<()> {
        let (b, c, h, w) = (3, 2, 3, 4);
        let x = uniform(&[b, c, h, w], 2, -1.0, 2.0)?;
        let xv = values(&x)?;
        let per = c * h * w;
        let mut mean_std = 0.0;
        for j in 0..per {
            let col: Vec<f64> = (0..b).map(|i| xv[i * per + j]).collect();
            let mean = col.iter().sum::<f64>() / b as f64;
            let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / b as f64;
            mean_std += (var + 1e-8).sqrt() / per as f64;
        }
        let out = minibatch_stddev(&x, false)?;
        assert_eq!(out.dims(), [b, c + 1, h, w]);
        assert!(max_abs_diff(&out.narrow(1, 0, c)?, &xv)? == 0.0);
        assert!(max_abs_diff(&out.narrow(1, c, 1)?, &vec![mean_std; b * h * w])? < 1e-15);

        // Per sample: the batch-of-one value, for every sample, whoever its batch mates are.
        let alone = minibatch_stddev(&x, true)?;
        assert!(max_abs_diff(&alone.narrow(1, c, 1)?, &vec![1e-4; b * h * w])? < 1e-18);
        for i in 0..b {
            let one = x.narrow(0, i, 1)?;
            let want = values(&minibatch_stddev(&one, false)?)?;
            assert!(max_abs_diff(&alone.narrow(0, i, 1)?, &want)? < 1e-18);
            assert!(max_abs_diff(&minibatch_stddev(&one, true)?, &want)? < 1e-18);
        }
        Ok(())
    }

    #[test]
    fn adain_starts_as_instance_norm() -> Result<()> {
        let (c, style_dim) = (3, 5);
        let mut varmap = VarMap::new();
        let adain = AdaIn::new(
            c,
            style_dim,
            VarBuilder::from_varmap(&varmap, DType::F64, &DEV).pp("ada"),
        )?;
        {
            let vars = varmap.data().lock().unwrap();
            let mut names: Vec<&String> = vars.keys().collect();
            names.sort();
            assert_eq!(names, ["ada.style.bias", "ada.style.weight"]);
            assert_eq!(vars["ada.style.weight"].dims(), [2 * c, style_dim]);
            // The stored variable itself holds gamma = 1, beta = 0 (so it is saved and trained).
            assert_eq!(
                values(vars["ada.style.bias"].as_tensor())?,
                [1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
            );
        }
        let x = uniform(&[2, c, 4, 4], 3, -1.0, 1.0)?;
        let zero_style = Tensor::zeros((2, style_dim), DType::F64, &DEV)?;
        let want = values(&instance_norm(&x)?)?;
        assert!(max_abs_diff(&adain.forward(&x, &zero_style)?, &want)? < 1e-15);

        // A bias already in the map (trained, or loaded) is not reset.
        varmap.set_one(
            "ada.style.bias",
            Tensor::new(&[2.0f64, 2., 2., 1., 1., 1.], &DEV)?,
        )?;
        let again = AdaIn::new(
            c,
            style_dim,
            VarBuilder::from_varmap(&varmap, DType::F64, &DEV).pp("ada"),
        )?;
        let shifted: Vec<f64> = want.iter().map(|v| 2.0 * v + 1.0).collect();
        assert!(max_abs_diff(&again.forward(&x, &zero_style)?, &shifted)? < 1e-14);
        Ok(())
    }

    #[test]
    fn adain_matches_naive() -> Result<()> {
        let (c, style_dim) = (2, 3);
        let weight = uniform(&[2 * c, style_dim], 4, -1.0, 1.0)?;
        let bias = uniform(&[2 * c], 5, -1.0, 1.0)?;
        let adain = adain_from(&weight, &bias)?;
        let (wv, bv) = (weight.to_vec2::<f64>()?, values(&bias)?);
        let scale = (2.0 / style_dim as f64).sqrt();
        for (k, shape) in [vec![2, c, 3, 4], vec![2, c, 2, 2, 3]]
            .into_iter()
            .enumerate()
        {
            let x = uniform(&shape, 6 + k as u64, -2.0, 2.0)?;
            let style = uniform(&[2, style_dim], 8 + k as u64, -1.0, 1.0)?;
            let sv = style.to_vec2::<f64>()?;
            let n: usize = shape[2..].iter().product();
            let normed = naive_instance_norm(&values(&x)?, n);
            let mut want = Vec::with_capacity(normed.len());
            for (p, plane) in normed.chunks(n).enumerate() {
                let (i, ch) = (p / c, p % c);
                let affine = |o: usize| {
                    bv[o]
                        + (0..style_dim)
                            .map(|j| sv[i][j] * wv[o][j] * scale)
                            .sum::<f64>()
                };
                let (gamma, beta) = (affine(ch), affine(c + ch));
                want.extend(plane.iter().map(|v| gamma * v + beta));
            }
            assert!(max_abs_diff(&adain.forward(&x, &style)?, &want)? < 1e-13);
        }
        Ok(())
    }

    #[test]
    fn gradients_match_finite_differences() -> Result<()> {
        let x4 = uniform(&[2, 2, 3, 3], 10, -1.0, 1.0)?;
        let x5 = uniform(&[1, 2, 2, 2, 3], 11, -1.0, 1.0)?;
        check_gradient(
            weighted(instance_norm, &uniform(x4.dims(), 12, -1.0, 1.0)?),
            &x4,
            1e-7,
        )?;
        check_gradient(
            weighted(instance_norm, &uniform(x5.dims(), 13, -1.0, 1.0)?),
            &x5,
            1e-7,
        )?;
        let z = uniform(&[2, 5], 14, -1.0, 1.0)?;
        check_gradient(
            weighted(pixel_norm, &uniform(&[2, 5], 15, -1.0, 1.0)?),
            &z,
            1e-7,
        )?;
        let w_std = uniform(&[2, 3, 3, 3], 16, -1.0, 1.0)?;
        check_gradient(weighted(|x| minibatch_stddev(x, false), &w_std), &x4, 1e-7)?;
        check_gradient(weighted(|x| minibatch_stddev(x, true), &w_std), &x4, 1e-7)
    }

    #[test]
    fn adain_gradients_match_finite_differences() -> Result<()> {
        let (c, style_dim) = (2, 3);
        let weight = uniform(&[2 * c, style_dim], 20, -1.0, 1.0)?;
        let bias = uniform(&[2 * c], 21, -1.0, 1.0)?;
        let x = uniform(&[2, c, 2, 3], 22, -1.0, 1.0)?;
        let style = uniform(&[2, style_dim], 23, -1.0, 1.0)?;
        let w_out = uniform(&[2, c, 2, 3], 24, -1.0, 1.0)?;
        let out = |weight: &Tensor, bias: &Tensor, x: &Tensor, style: &Tensor| -> Result<Tensor> {
            (adain_from(weight, bias)?.forward(x, style)? * &w_out)?.sum_all()
        };
        check_gradient(|t| out(&weight, &bias, t, &style), &x, 1e-7)?;
        check_gradient(|t| out(&weight, &bias, &x, t), &style, 1e-7)?;
        check_gradient(|t| out(t, &bias, &x, &style), &weight, 1e-7)?;
        check_gradient(|t| out(&weight, t, &x, &style), &bias, 1e-7)
    }

    #[test]
    fn double_backward_matches_finite_differences() -> Result<()> {
        let x = uniform(&[2, 2, 2, 3], 30, -1.0, 1.0)?;
        let (u, v) = (
            uniform(&[2, 2, 2, 3], 31, -1.0, 1.0)?,
            uniform(&[2, 2, 2, 3], 32, -1.0, 1.0)?,
        );
        check_gradient(gradient_probe(instance_norm, &u, &v), &x, 1e-6)?;
        let x5 = uniform(&[1, 2, 2, 2, 2], 33, -1.0, 1.0)?;
        let (u5, v5) = (
            uniform(x5.dims(), 34, -1.0, 1.0)?,
            uniform(x5.dims(), 35, -1.0, 1.0)?,
        );
        check_gradient(gradient_probe(instance_norm, &u5, &v5), &x5, 1e-6)?;
        let u_std = uniform(&[2, 3, 2, 3], 36, -1.0, 1.0)?;
        check_gradient(
            gradient_probe(|x| minibatch_stddev(x, false), &u_std, &v),
            &x,
            1e-6,
        )
    }

    #[test]
    fn bad_shapes_are_errors() -> Result<()> {
        assert!(instance_norm(&uniform(&[2, 3], 40, 0.0, 1.0)?).is_err());
        assert!(instance_norm(&Tensor::zeros((1, 2, 0, 3), DType::F64, &DEV)?).is_err());
        assert!(minibatch_stddev(&uniform(&[2, 3, 4], 41, 0.0, 1.0)?, false).is_err());
        let adain = adain_from(
            &uniform(&[4, 3], 42, 0.0, 1.0)?,
            &uniform(&[4], 43, 0.0, 1.0)?,
        )?;
        let x = uniform(&[2, 2, 3, 3], 44, 0.0, 1.0)?;
        assert!(adain.forward(&x, &uniform(&[2, 3], 45, 0.0, 1.0)?).is_ok());
        assert!(adain
            .forward(
                &uniform(&[2, 3, 3, 3], 46, 0.0, 1.0)?,
                &uniform(&[2, 3], 47, 0.0, 1.0)?
            )
            .is_err());
        assert!(adain.forward(&x, &uniform(&[1, 3], 48, 0.0, 1.0)?).is_err());
        assert!(adain.forward(&x, &uniform(&[2, 4], 49, 0.0, 1.0)?).is_err());
        Ok(())
    }
}
