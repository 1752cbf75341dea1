//! The convolution ops against naive loops and finite differences, to second order.

use super::*;
use crate::test_support::{assert_close, finite_diff, flat, in_pool, naive_conv, tensor, values};
use candle_core::Var;

/// (kh, kw, padding) cases: 1x1, 3x3, 4x4, rectangular, and padding wider than the kernel.
const CASES: [(usize, usize, usize); 8] = [
    (1, 1, 0),
    (1, 1, 1),
    (3, 3, 0),
    (3, 3, 1),
    (4, 4, 0),
    (4, 4, 1),
    (2, 3, 1),
    (3, 1, 2),
];

const ALGOS: [Conv2dAlgo; 3] = [
    Conv2dAlgo::Explicit,
    Conv2dAlgo::Implicit,
    Conv2dAlgo::Direct,
];

#[test]
fn forward_matches_naive_loops() {
    // 4 output channels run gemm or the direct kernel; 32 run gather_gemm (f32) on the
    // explicit path.
    let (h, w) = (5, 7);
    for (case, &(kh, kw, p), (ci, co)) in CASES
        .iter()
        .enumerate()
        .flat_map(|(i, c)| [(3, 4), (3, 32)].map(|ch| (i, c, ch)))
    {
        // 1 thread: per-image gemms; 2 threads: whole images per thread; 3 threads with
        // B = 2: the gemm-parallel remainder.
        for (b, threads) in [(2, 1), (2, 2), (2, 3), (3, 2)] {
            let x = values(b * ci * h * w, case as u64);
            let wt = values(co * ci * kh * kw, 100 + case as u64);
            let (want, shape) = naive_conv(&x, [b, ci, h, w], &wt, [co, ci, kh, kw], p);
            for (dtype, algo) in [DType::F64, DType::F32]
                .into_iter()
                .flat_map(|d| ALGOS.map(|a| (d, a)))
            {
                let xt = tensor(&x, &[b, ci, h, w]).to_dtype(dtype).unwrap();
                let wt = tensor(&wt, &[co, ci, kh, kw]).to_dtype(dtype).unwrap();
                let y = in_pool(threads, || conv2d_with_algo(&xt, &wt, p, algo)).unwrap();
                let what = format!("{dtype:?} {algo:?} {ci}->{co} {kh}x{kw} p{p} B{b} t{threads}");
                assert_eq!(y.dims(), shape, "{what}");
                let rtol = if dtype == DType::F64 { 1e-13 } else { 1e-5 };
                assert_close(&flat(&y), &want, rtol, &what);
            }
        }
    }
}

#[test]
fn one_position_convolutions_match_naive_loops() {
    // A kernel as large as the map (V's final convolution, 4x4 over 4x4): one output per
    // image, which the explicit path computes as dot products (up to 4 over the batch), 16
    // lanes and a tail (35 * 9 = 315 taps: 19 lanes' worth and 11); 8 images take gemm.
    let ci = 35;
    for k in [3, 4] {
        for (co, b, threads) in [(4, 1, 1), (32, 1, 2), (13, 3, 2), (32, 8, 2)] {
            let x = values(b * ci * k * k, 7);
            let wt = values(co * ci * k * k, 8);
            let (want, shape) = naive_conv(&x, [b, ci, k, k], &wt, [co, ci, k, k], 0);
            for dtype in [DType::F64, DType::F32] {
                let xt = tensor(&x, &[b, ci, k, k]).to_dtype(dtype).unwrap();
                let w = tensor(&wt, &[co, ci, k, k]).to_dtype(dtype).unwrap();
                let y = in_pool(threads, || conv2d(&xt, &w, 0)).unwrap();
                let what = format!("{dtype:?} {ci}->{co} {k}x{k} B{b} t{threads}");
                assert_eq!(y.dims(), shape, "{what}");
                let rtol = if dtype == DType::F64 { 1e-13 } else { 1e-5 };
                assert_close(&flat(&y), &want, rtol, &what);
            }
        }
    }
}

#[test]
fn small_map_convolutions_match_naive_loops() {
    // V's 3x3 convolution of a 4x4 map: at batch 1 its 16 positions take the narrow GEMM (f32
    // on AVX-512) in tasks of 48 output channels, here a whole task and a part; at batch 2
    // gemm.
    let (ci, co, k) = (21, 56, 4);
    for (b, threads) in [(1, 1), (1, 2), (2, 2)] {
        let x = values(b * ci * k * k, 9);
        let wt = values(co * ci * 9, 10);
        let (want, shape) = naive_conv(&x, [b, ci, k, k], &wt, [co, ci, 3, 3], 1);
        for dtype in [DType::F64, DType::F32] {
            let xt = tensor(&x, &[b, ci, k, k]).to_dtype(dtype).unwrap();
            let w = tensor(&wt, &[co, ci, 3, 3]).to_dtype(dtype).unwrap();
            let y = in_pool(threads, || conv2d(&xt, &w, 1)).unwrap();
            let what = format!("{dtype:?} B{b} t{threads}");
            assert_eq!(y.dims(), shape, "{what}");
            let rtol = if dtype == DType::F64 { 1e-13 } else { 1e-5 };
            assert_close(&flat(&y), &want, rtol, &what);
        }
    }
}

#[test]
fn direct_forward_matches_naive_loops_across_slabs_chunks_and_row_blocks() {
    // 260 * 9 source rows: two slabs; 10 output channels: a partial block of rows; a
    // 20x20 map: several chunks of positions, shared out at B = 1, per image at B = 2.
    let (ci, co, h, w, p) = (260, 10, 20, 20, 1);
    for (b, threads) in [(1, 2), (2, 2), (1, 1)] {
        let x = values(b * ci * h * w, 7);
        let wt = values(co * ci * 9, 8);
        let (want, shape) = naive_conv(&x, [b, ci, h, w], &wt, [co, ci, 3, 3], p);
        let xt = tensor(&x, &[b, ci, h, w]).to_dtype(DType::F32).unwrap();
        let wt = tensor(&wt, &[co, ci, 3, 3]).to_dtype(DType::F32).unwrap();
        for algo in [Conv2dAlgo::Direct, Conv2dAlgo::Auto] {
            let y = in_pool(threads, || conv2d_with_algo(&xt, &wt, p, algo)).unwrap();
            assert_eq!(y.dims(), shape);
            assert_close(&flat(&y), &want, 1e-5, &format!("{algo:?} B{b} t{threads}"));
        }
    }
}

#[test]
fn f32_gradients_match_the_f64_explicit_path() {
    // f32 runs the AVX-512 kernels (where present): the input gradient as the flipped
    // convolution, the weight gradient as dot products for 7 output channels and on
    // gather_gemm (its tiles of 4, 2 and 1 vectors, the batch split by rows with 1 thread
    // and by positions with 2) for 64, 32 and 48, on the direct and the explicit paths;
    // 16 input channels take the explicit path's input gradient onto gather_gemm.
    // 7 output and 5 * taps source rows leave partial tiles; 13-wide rows and 3 images per
    // thread leave masked tails and groups; 1 thread and 3 images, or 2 threads and an
    // odd batch, split differently.
    let cases = [
        (3, 3, 1),
        (1, 1, 0),
        (4, 4, 0),
        (3, 3, 0),
        (3, 3, 2),
        (2, 3, 1),
    ];
    let (h, w) = (9, 13);
    let channels = [(5, 7), (5, 64), (3, 32), (4, 48), (16, 5)];
    let algos = [Conv2dAlgo::Direct, Conv2dAlgo::Explicit];
    for (case, (&(kh, kw, p), &(ci, co))) in cases
        .iter()
        .flat_map(|c| channels.iter().map(move |ch| (c, ch)))
        .enumerate()
    {
        for ((b, threads), algo) in [(3, 2), (3, 1), (6, 2)]
            .into_iter()
            .flat_map(|bt| algos.map(|a| (bt, a)))
        {
            let seed = 100 + 10 * case as u64 + b as u64;
            let (xs, ws) = ([b, ci, h, w], [co, ci, kh, kw]);
            let (ho, wo) = (h + 2 * p + 1 - kh, w + 2 * p + 1 - kw);
            let (x0, w0) = (
                values(b * ci * h * w, seed),
                values(co * ci * kh * kw, seed + 1),
            );
            let r = values(b * co * ho * wo, seed + 2);
            let grads = |dtype: DType, algo: Conv2dAlgo| {
                let x = Var::from_tensor(&tensor(&x0, &xs).to_dtype(dtype).unwrap()).unwrap();
                let wv = Var::from_tensor(&tensor(&w0, &ws).to_dtype(dtype).unwrap()).unwrap();
                let r = tensor(&r, &[b, co, ho, wo]).to_dtype(dtype).unwrap();
                let g = in_pool(threads, || {
                    conv2d_with_algo(&x, &wv, p, algo)?
                        .mul(&r)?
                        .sum_all()?
                        .backward()
                })
                .unwrap();
                (flat(g.get(&x).unwrap()), flat(g.get(&wv).unwrap()))
            };
            let (want_x, want_w) = grads(DType::F64, Conv2dAlgo::Explicit);
            let (got_x, got_w) = grads(DType::F32, algo);
            let what = format!("{ci}->{co} {kh}x{kw} p{p} B{b} t{threads} {algo:?}");
            assert_close(&got_x, &want_x, 1e-5, &format!("dx {what}"));
            assert_close(&got_w, &want_w, 1e-5, &format!("dw {what}"));
        }
    }
}

/// A weight gradient sums over every position of the batch: 16 images of 32x32 here, 16,384
/// terms per weight (on gather_gemm with AVX-512). Summed in blocks of the stream it is within
/// 3.5e-7 of the largest element; one running sum over the whole stream drifted to 4.1e-6.
#[test]
fn long_weight_gradient_sums_keep_float_accuracy() {
    let (b, ci, co, h) = (16, 16, 32, 32);
    let (x0, w0, r0) = (
        values(b * ci * h * h, 7),
        values(co * ci * 9, 8),
        values(b * co * h * h, 9),
    );
    let grad = |dtype: DType, threads: usize| {
        let x = tensor(&x0, &[b, ci, h, h]).to_dtype(dtype).unwrap();
        let w = Var::from_tensor(&tensor(&w0, &[co, ci, 3, 3]).to_dtype(dtype).unwrap()).unwrap();
        let r = tensor(&r0, &[b, co, h, h]).to_dtype(dtype).unwrap();
        let g = in_pool(threads, || {
            conv2d(&x, &w, 1)?.mul(&r)?.sum_all()?.backward()
        })
        .unwrap();
        flat(g.get(&w).unwrap())
    };
    let want = grad(DType::F64, 1);
    for threads in [1, 2] {
        let what = format!("dw, {threads} thread(s)");
        assert_close(&grad(DType::F32, threads), &want, 1.5e-6, &what);
    }
}

#[test]
fn strided_inputs_are_accepted() {
    let x = tensor(&values(2 * 3 * 4 * 5, 1), &[2, 3, 5, 4])
        .transpose(2, 3)
        .unwrap();
    let w = tensor(&values(2 * 3 * 9, 2), &[2, 3, 3, 3]);
    let want = x.contiguous().unwrap().conv2d(&w, 1, 1, 1, 1).unwrap();
    assert_close(
        &flat(&conv2d(&x, &w, 1).unwrap()),
        &flat(&want),
        1e-13,
        "transposed input",
    );
}

#[test]
fn bad_shapes_are_errors() {
    let x = tensor(&values(2 * 3 * 4 * 4, 1), &[2, 3, 4, 4]);
    let w = |c, k| tensor(&values(2 * c * k * k, 2), &[2, c, k, k]);
    assert!(conv2d(&x, &w(2, 3), 1).is_err(), "channel mismatch");
    assert!(
        conv2d(&x, &w(3, 7), 1).is_err(),
        "kernel larger than the padded input"
    );
    assert!(
        conv2d(&x.flatten_all().unwrap(), &w(3, 3), 1).is_err(),
        "rank 1 input"
    );
}

#[test]
fn empty_batch_gives_empty_output_and_zero_weight_gradient() {
    for algo in ALGOS {
        let x = var(&[], &[0, 3, 4, 4]);
        let w = var(&values(2 * 3 * 9, 2), &[2, 3, 3, 3]);
        let y = conv2d_with_algo(&x, &w, 1, algo).unwrap();
        assert_eq!(y.dims(), &[0, 2, 4, 4]);
        let grads = y.sum_all().unwrap().backward().unwrap();
        assert_eq!(
            flat(grads.get(&w).unwrap()),
            vec![0.; 2 * 3 * 9],
            "{algo:?}"
        );
    }
}

fn var(v: &[f64], shape: &[usize]) -> Var {
    Var::from_tensor(&tensor(v, shape)).unwrap()
}

#[test]
fn first_gradients_match_finite_differences() {
    // B = 3: on 2 threads one image each, then the third with gemm's threads.
    let (b, ci, co, h, w) = (3, 2, 3, 4, 5);
    for ((case, &(kh, kw, p)), algo) in CASES.iter().enumerate().flat_map(|c| ALGOS.map(|a| (c, a)))
    {
        let (xs, ws) = ([b, ci, h, w], [co, ci, kh, kw]);
        let (x0, w0) = (
            values(b * ci * h * w, case as u64),
            values(co * ci * kh * kw, 7 + case as u64),
        );
        let (ho, wo) = (h + 2 * p + 1 - kh, w + 2 * p + 1 - kw);
        // A non-linear loss, so the gradients depend on where they are taken.
        let r = tensor(
            &values(b * co * ho * wo, 50 + case as u64),
            &[b, co, ho, wo],
        );
        let loss = |x: &Tensor, w: &Tensor| {
            let y = conv2d_with_algo(x, w, p, algo).unwrap();
            y.sqr().unwrap().mul(&r).unwrap().sum_all().unwrap()
        };
        let at = |x: &[f64], w: &[f64]| {
            loss(&tensor(x, &xs), &tensor(w, &ws))
                .to_scalar::<f64>()
                .unwrap()
        };
        let fd_x = finite_diff(|x| at(x, &w0), &x0, 1e-5);
        let fd_w = finite_diff(|w| at(&x0, w), &w0, 1e-5);
        for threads in [1, 2] {
            let (xv, wv) = (var(&x0, &xs), var(&w0, &ws));
            let grads = in_pool(threads, || loss(&xv, &wv).backward()).unwrap();
            let what = format!("{algo:?} {kh}x{kw} p{p} t{threads}");
            assert_close(
                &flat(grads.get(&xv).unwrap()),
                &fd_x,
                1e-7,
                &format!("dx {what}"),
            );
            assert_close(
                &flat(grads.get(&wv).unwrap()),
                &fd_w,
                1e-7,
                &format!("dw {what}"),
            );
        }
    }
}

/// Second order, the way WGAN-GP needs it: penalties on the norms of the first gradients,
/// differentiated again with respect to both input and weight. Every op's backward is
/// exercised: the input-gradient op's through `||dL/dx||^2`, the weight-gradient op's
/// through `||dL/dw||^2`.
#[test]
fn second_gradients_match_finite_differences() {
    let (b, ci, co, h, w) = (2, 2, 2, 5, 4);
    let cases = [(3, 3, 1), (4, 4, 0), (2, 3, 1), (1, 1, 1)];
    for ((case, &(kh, kw, p)), algo) in cases.iter().enumerate().flat_map(|c| ALGOS.map(|a| (c, a)))
    {
        let (xs, ws) = ([b, ci, h, w], [co, ci, kh, kw]);
        let (x0, w0) = (
            values(b * ci * h * w, 20 + case as u64),
            values(co * ci * kh * kw, 30 + case as u64),
        );
        let (ho, wo) = (h + 2 * p + 1 - kh, w + 2 * p + 1 - kw);
        let r = tensor(
            &values(b * co * ho * wo, 40 + case as u64),
            &[b, co, ho, wo],
        );
        // penalty(x, w) = ||dL/dx||^2 + ||dL/dw||^2 with L = sum(r * conv(x, w)^2).
        let penalty = |x: &Var, w: &Var| -> Tensor {
            let y = conv2d_with_algo(x, w, p, algo).unwrap();
            let g = y
                .sqr()
                .unwrap()
                .mul(&r)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gx = g.get(x).unwrap().sqr().unwrap().sum_all().unwrap();
            (gx + g.get(w).unwrap().sqr().unwrap().sum_all().unwrap()).unwrap()
        };
        let (xv, wv) = (var(&x0, &xs), var(&w0, &ws));
        let grads = penalty(&xv, &wv).backward().unwrap();
        let at = |x: &[f64], w: &[f64]| {
            penalty(&var(x, &xs), &var(w, &ws))
                .to_scalar::<f64>()
                .unwrap()
        };
        let fd_x = finite_diff(|x| at(x, &w0), &x0, 1e-5);
        let fd_w = finite_diff(|w| at(&x0, w), &w0, 1e-5);
        let what = format!("{algo:?} {kh}x{kw} p{p}");
        assert_close(
            &flat(grads.get(&xv).unwrap()),
            &fd_x,
            1e-7,
            &format!("d penalty / dx {what}"),
        );
        assert_close(
            &flat(grads.get(&wv).unwrap()),
            &fd_w,
            1e-7,
            &format!("d penalty / dw {what}"),
        );
    }
}

#[test]
fn biased_conv_second_gradients_match_finite_differences() {
    let (b, ci, co, h, w, p) = (2, 2, 3, 4, 5, 1);
    let (xs, ws, bs) = ([b, ci, h, w], [co, ci, 3, 3], [co]);
    let (x0, w0, b0) = (
        values(b * ci * h * w, 61),
        values(co * ci * 9, 62),
        values(co, 63),
    );
    let r = tensor(&values(b * co * h * w, 64), &[b, co, h, w]);
    // The equalized-learning-rate scale inside the op: its forward against the scaled
    // weight's, then its gradients below.
    let scale = 0.7;
    let (xt, wt, bt) = (tensor(&x0, &xs), tensor(&w0, &ws), tensor(&b0, &bs));
    let want = conv2d_with_bias(&xt, &(&wt * scale).unwrap(), &bt, p).unwrap();
    let got = scaled_conv2d_with_bias(&xt, &wt, scale, &bt, p).unwrap();
    assert_close(&flat(&got), &flat(&want), 1e-14, "scaled forward");
    // penalty = ||dL/dx||^2 + ||dL/db||^2 with L = sum(r * conv(x, s w, bias)^2): the bias
    // reaches both through y, and dL/db through the channel sum.
    let penalty = |x: &Var, w: &Var, bias: &Var| -> Tensor {
        let y = scaled_conv2d_with_bias(x, w, scale, bias, p).unwrap();
        let loss = y.sqr().unwrap().mul(&r).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let gx = g.get(x).unwrap().sqr().unwrap().sum_all().unwrap();
        (gx + g.get(bias).unwrap().sqr().unwrap().sum_all().unwrap()).unwrap()
    };
    let (xv, wv, bv) = (var(&x0, &xs), var(&w0, &ws), var(&b0, &bs));
    let grads = penalty(&xv, &wv, &bv).backward().unwrap();
    let at = |x: &[f64], w: &[f64], bias: &[f64]| {
        penalty(&var(x, &xs), &var(w, &ws), &var(bias, &bs))
            .to_scalar::<f64>()
            .unwrap()
    };
    let checks = [
        (&xv, finite_diff(|x| at(x, &w0, &b0), &x0, 1e-5), "x"),
        (&wv, finite_diff(|w| at(&x0, w, &b0), &w0, 1e-5), "w"),
        (
            &bv,
            finite_diff(|bias| at(&x0, &w0, bias), &b0, 1e-5),
            "bias",
        ),
    ];
    for (v, fd, what) in checks {
        let got = flat(grads.get(v).unwrap());
        assert_close(&got, &fd, 1e-7, &format!("d penalty / d{what}"));
    }
}
