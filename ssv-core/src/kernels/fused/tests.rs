//! The fused kernels against the composed candle ops, finite differences and naive loops.

use super::*;
use crate::layers::EqualConv2d;
use crate::test_support::{assert_close, finite_diff, flat, tensor, values};
use candle_core::{Device, Module, Var};
use candle_nn::{VarBuilder, VarMap};

/// Two-pass mean and biased variance per plane, then the leaky ReLU, in f64.
fn naive(x: &[f64], plane: usize) -> Vec<f64> {
    x.chunks(plane)
        .flat_map(|p| {
            let n = p.len() as f64;
            let mean = p.iter().sum::<f64>() / n;
            let var = p.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
            p.iter().map(move |v| {
                let z = (v - mean) / (var + 1e-5).sqrt();
                if z > 0. {
                    z
                } else {
                    0.2 * z
                }
            })
        })
        .collect()
}

#[test]
fn instance_norm_leaky_relu_matches_naive() {
    // 2D maps with an odd plane (tail lanes), a 3D volume, 1x1 planes (zero variance), and
    // an offset far larger than the spread (cancellation in the one-pass variance).
    let cases: [(&[usize], f64); 4] = [
        (&[2, 3, 5, 7], 0.),
        (&[1, 2, 3, 4, 5], 0.),
        (&[2, 4, 1, 1], 0.),
        (&[1, 2, 16, 16], 1e3),
    ];
    for (shape, offset) in cases {
        let n = shape.iter().product::<usize>();
        let x: Vec<f64> = values(n, n as u64).iter().map(|v| v + offset).collect();
        let want = naive(&x, shape[2..].iter().product());
        for dtype in [DType::F64, DType::F32] {
            let xt = tensor(&x, shape).to_dtype(dtype).unwrap();
            let got = instance_norm_leaky_relu(&xt).unwrap();
            assert_eq!(got.dims(), shape);
            // f32 cannot hold the offset case's inputs to better than 6e-5 of their spread.
            let rtol = match (dtype, offset > 0.) {
                (DType::F64, _) => 1e-10,
                (_, false) => 1e-5,
                (_, true) => 1e-3,
            };
            assert_close(
                &flat(&got),
                &want,
                rtol,
                &format!("{dtype:?} {shape:?} +{offset}"),
            );
        }
    }
    assert!(
        instance_norm_leaky_relu(&tensor(&[1., 2.], &[1, 2])).is_err(),
        "rank 2"
    );
}

/// `sum(c * f(x))` and its gradient with respect to `x`, by autograd.
fn weighted_grad(f: fn(&Tensor) -> Result<Tensor>, x: &Var, c: &Tensor) -> Tensor {
    let loss = f(x.as_tensor()).unwrap().mul(c).unwrap().sum_all().unwrap();
    loss.backward().unwrap().get(x.as_tensor()).unwrap().clone()
}

fn composed(x: &Tensor) -> Result<Tensor> {
    leaky_relu(&instance_norm(x)?)
}

#[test]
fn fused_gradient_matches_finite_differences_and_the_composed_ops() {
    let shape = [2, 3, 5, 7];
    let n: usize = shape.iter().product();
    let (x0, c) = (values(n, 11), tensor(&values(n, 12), &shape));
    let x = Var::from_tensor(&tensor(&x0, &shape)).unwrap();
    let got = flat(&weighted_grad(instance_norm_leaky_relu, &x, &c));
    assert_close(
        &got,
        &flat(&weighted_grad(composed, &x, &c)),
        1e-10,
        "composed",
    );
    let f = |v: &[f64]| {
        let y = naive(v, 35);
        y.iter().zip(flat(&c)).map(|(y, c)| y * c).sum::<f64>()
    };
    assert_close(&got, &finite_diff(f, &x0, 1e-6), 1e-6, "finite differences");
    // f32: the same kernel, single precision.
    let x32 = Var::from_tensor(&x.as_tensor().to_dtype(DType::F32).unwrap()).unwrap();
    let c32 = c.to_dtype(DType::F32).unwrap();
    let g32 = flat(&weighted_grad(instance_norm_leaky_relu, &x32, &c32));
    assert_close(&g32, &got, 1e-5, "f32");
}

/// `sum(grad_x sum(c * f(x))^2)`, differentiated with respect to `x` once more: the shape
/// of the WGAN-GP penalty.
fn penalty_grad(f: fn(&Tensor) -> Result<Tensor>, x: &Var, c: &Tensor) -> Result<Tensor> {
    let g = crate::double_backward::differentiable(|| {
        let loss = f(x.as_tensor())?.mul(c)?.sum_all()?;
        Ok::<_, candle_core::Error>(loss.backward()?.get(x.as_tensor()).unwrap().clone())
    })?;
    let grads = g.sqr()?.sum_all()?.backward()?;
    Ok(grads.get(x.as_tensor()).unwrap().clone())
}

/// The penalty's second backward reaches the weights through the upstream gradient `g`
/// too: `sum(grad_x <c w, f(x)>^2)` differentiated to `x` and to `w`, fused against
/// composed (f64), and the fused f32 kernel against the f64 one.
#[test]
fn double_backward_reaches_the_upstream_gradient() {
    let shape = [2, 3, 5, 4];
    let n: usize = shape.iter().product();
    let c = tensor(&values(n, 23), &shape);
    let run = |f: fn(&Tensor) -> Result<Tensor>, dtype: DType| {
        let x = Var::from_tensor(&tensor(&values(n, 24), &shape).to_dtype(dtype).unwrap()).unwrap();
        let w = Var::from_tensor(&tensor(&values(n, 25), &shape).to_dtype(dtype).unwrap()).unwrap();
        let c = c.to_dtype(dtype).unwrap();
        let g = crate::double_backward::differentiable(|| {
            let loss = f(x.as_tensor())?.mul(&c.mul(w.as_tensor())?)?.sum_all()?;
            Ok::<_, candle_core::Error>(loss.backward()?.get(x.as_tensor()).unwrap().clone())
        })
        .unwrap();
        let grads = g.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let get = |v: &Var| flat(grads.get(v.as_tensor()).unwrap());
        (get(&x), get(&w))
    };
    let (want_x, want_w) = run(composed, DType::F64);
    let (got_x, got_w) = run(instance_norm_leaky_relu, DType::F64);
    assert_close(&got_x, &want_x, 1e-10, "d penalty / dx");
    assert_close(&got_w, &want_w, 1e-10, "d penalty / dw");
    let (x32, w32) = run(instance_norm_leaky_relu, DType::F32);
    assert_close(&x32, &got_x, 1e-4, "f32 d penalty / dx");
    assert_close(&w32, &got_w, 1e-4, "f32 d penalty / dw");
}

#[test]
fn double_backward_is_exact_inside_differentiable_gradients_and_refused_outside() {
    let shape = [2, 2, 4, 3];
    let n: usize = shape.iter().product();
    let x = Var::from_tensor(&tensor(&values(n, 21), &shape)).unwrap();
    let c = tensor(&values(n, 22), &shape);
    let got = penalty_grad(instance_norm_leaky_relu, &x, &c).unwrap();
    let want = penalty_grad(composed, &x, &c).unwrap();
    assert_close(&flat(&got), &flat(&want), 1e-10, "double backward");
    // Outside, on a thread that keeps gradients' graphs (started after `penalty_grad` set
    // them up), the fused gradient kernel's result cannot be differentiated: an error, not
    // a silently missing term.
    let refused = std::thread::scope(|s| {
        s.spawn(|| {
            let loss = instance_norm_leaky_relu(x.as_tensor())
                .unwrap()
                .mul(&c)
                .unwrap()
                .sum_all()
                .unwrap();
            let g = loss.backward().unwrap().get(x.as_tensor()).unwrap().clone();
            assert!(g.track_op(), "the gradient lost its graph");
            g.sqr().unwrap().sum_all().unwrap().backward().is_err()
        })
        .join()
        .unwrap()
    });
    assert!(
        refused,
        "differentiating the fused gradient outside was not refused"
    );
}

#[test]
fn conv_block_matches_composed_ops() {
    let map = VarMap::new();
    let conv = EqualConv2d::new(
        3,
        4,
        3,
        1,
        VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu),
    )
    .unwrap();
    // A non-zero bias, which the fused block must be right to drop.
    map.data().lock().unwrap()["bias"]
        .set(&tensor(&[1., -2., 3., 0.5], &[4]))
        .unwrap();
    let x = tensor(&values(2 * 3 * 6 * 5, 4), &[2, 3, 6, 5]);
    let want = naive(&flat(&conv.forward(&x).unwrap()), 30);
    let got = conv
        .folded()
        .unwrap()
        .forward_instance_norm_leaky_relu(&x)
        .unwrap();
    assert_eq!(got.dims(), &[2, 4, 6, 5]);
    assert_close(&flat(&got), &want, 1e-10, "conv block");
}

/// Forward and every first-order gradient of the fused AdaIN + LReLU against the composed
/// ops' autograd (f64 and f32), and gamma's and beta's against finite differences.
#[test]
fn adain_leaky_relu_matches_the_composed_ops_and_finite_differences() {
    let shape = [2, 3, 4, 5];
    let n: usize = shape.iter().product();
    let x = Var::from_tensor(&tensor(&values(n, 31), &shape)).unwrap();
    // Gammas around 1 and of both signs, betas that put many outputs on either side of 0.
    let gamma =
        Var::from_tensor(&tensor(&values(6, 32), &[2, 3]).affine(1.5, 0.3).unwrap()).unwrap();
    let beta = Var::from_tensor(&tensor(&values(6, 33), &[2, 3])).unwrap();
    let c = tensor(&values(n, 34), &shape);
    let run = |fused: bool, dtype: DType| {
        let [x, g, b] = [&x, &gamma, &beta]
            .map(|v| Var::from_tensor(&v.as_tensor().to_dtype(dtype).unwrap()).unwrap());
        let y = if fused {
            adain_leaky_relu(&x, &g, &b)
        } else {
            composed_adain_leaky_relu(&x, &g, &b)
        }
        .unwrap();
        let grads = y
            .mul(&c.to_dtype(dtype).unwrap())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let d = |v: &Var| {
            flat(
                &grads
                    .get(v.as_tensor())
                    .unwrap()
                    .to_dtype(DType::F64)
                    .unwrap(),
            )
        };
        [flat(&y.to_dtype(DType::F64).unwrap()), d(&x), d(&g), d(&b)]
    };
    let want = run(false, DType::F64);
    for (dtype, rtol) in [(DType::F64, 1e-10), (DType::F32, 1e-5)] {
        for (what, (got, want)) in ["y", "dx", "dgamma", "dbeta"]
            .iter()
            .zip(run(true, dtype).iter().zip(&want))
        {
            assert_close(got, want, rtol, &format!("{dtype:?} {what}"));
        }
    }
    let loss = |g: &[f64], b: &[f64]| {
        let y = composed_adain_leaky_relu(x.as_tensor(), &tensor(g, &[2, 3]), &tensor(b, &[2, 3]))
            .unwrap();
        y.mul(&c)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let (g0, b0) = (flat(gamma.as_tensor()), flat(beta.as_tensor()));
    assert_close(
        &want[2],
        &finite_diff(|g| loss(g, &b0), &g0, 1e-6),
        1e-6,
        "dgamma fd",
    );
    assert_close(
        &want[3],
        &finite_diff(|b| loss(&g0, b), &b0, 1e-6),
        1e-6,
        "dbeta fd",
    );
}

#[test]
fn adain_double_backward_is_exact_inside_differentiable_gradients() {
    let shape = [2, 2, 3, 3];
    let n: usize = shape.iter().product();
    let x = Var::from_tensor(&tensor(&values(n, 41), &shape)).unwrap();
    let gamma = tensor(&values(4, 42), &[2, 2]).affine(1.5, 0.3).unwrap();
    let beta = tensor(&values(4, 43), &[2, 2]);
    let c = tensor(&values(n, 44), &shape);
    let penalty = |fused: bool| {
        let g = crate::double_backward::differentiable(|| {
            let y = if fused {
                adain_leaky_relu(x.as_tensor(), &gamma, &beta)?
            } else {
                composed_adain_leaky_relu(x.as_tensor(), &gamma, &beta)?
            };
            let grads = y.mul(&c)?.sum_all()?.backward()?;
            Ok(grads.get(x.as_tensor()).unwrap().clone())
        })
        .unwrap();
        let grads = g.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        flat(grads.get(x.as_tensor()).unwrap())
    };
    assert_close(&penalty(true), &penalty(false), 1e-10, "double backward");
}
