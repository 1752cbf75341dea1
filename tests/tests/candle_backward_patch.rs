//! The workspace builds candle-core from `vendor/candle-core`, whose backward pass stores a
//! tensor's first gradient instead of adding it to zeros (vendor/README.md). These tests fail if
//! the patch stops being used (a version bump makes cargo ignore it, with only a warning) or
//! changes a gradient.

use candle_core::{Device, Tensor, Var};

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn the_first_gradient_is_stored_not_added_to_zeros() {
    let x = Var::new(&[1f32, 2., 3.], &Device::Cpu).unwrap();
    let y = Var::new(&[4f32, 5., 6.], &Device::Cpu).unwrap();
    let grads = (x.as_tensor() + y.as_tensor())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let (gx, gy) = (grads.get(&x).unwrap(), grads.get(&y).unwrap());
    // Both operands of the add receive the incoming gradient itself; upstream candle gives each
    // a fresh sum of zeros and that gradient.
    assert_eq!(gx.id(), gy.id());
    assert_eq!(values(gx), [1., 1., 1.]);
}

#[test]
fn fan_out_gradients_sum_with_their_signs() {
    // f(x) = sum(x^2 - x - 3 (-x) + 0 exp(x)), x used four times through add, sub, neg and
    // mul: df/dx = 2x - 1 + 3 + 0.
    let x = Var::new(&[0.5f32, -2., 3.], &Device::Cpu).unwrap();
    let t = x.as_tensor();
    let zero = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
    let f = ((t.sqr().unwrap() - t).unwrap() - (t.neg().unwrap() * 3.).unwrap())
        .unwrap()
        .add(&(t.exp().unwrap() * &zero).unwrap())
        .unwrap()
        .sum_all()
        .unwrap();
    let grad = f.backward().unwrap();
    let expected: Vec<f32> = [0.5f32, -2., 3.].iter().map(|x| 2. * x + 2.).collect();
    assert_eq!(values(grad.get(&x).unwrap()), expected);
}

#[test]
fn a_first_gradient_that_is_subtracted_is_negated() {
    // d/dy of sum(x - y) is -1 everywhere: the subtracted operand's first gradient.
    let x = Var::new(&[1f32, 2.], &Device::Cpu).unwrap();
    let y = Var::new(&[3f32, 4.], &Device::Cpu).unwrap();
    let grads = (x.as_tensor() - y.as_tensor())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert_eq!(values(grads.get(&x).unwrap()), [1., 1.]);
    assert_eq!(values(grads.get(&y).unwrap()), [-1., -1.]);
}

#[test]
fn a_strided_first_gradient_is_stored_contiguous() {
    // The gradient of a transpose's input is a transposed view; it is stored as the contiguous
    // tensor upstream's add into zeros made, which the kernels reading it expect.
    let x = Var::new(&[[1f32, 2., 3.], [4., 5., 6.]], &Device::Cpu).unwrap();
    let c = Tensor::new(&[[1f32, 10.], [100., 1000.], [1e4, 1e5]], &Device::Cpu).unwrap();
    let grads = (x.as_tensor().t().unwrap() * &c)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let gx = grads.get(&x).unwrap();
    assert!(gx.is_contiguous());
    assert_eq!(values(gx), [1., 100., 1e4, 10., 1000., 1e5]);
}
