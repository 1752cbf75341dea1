//! Test helpers shared by the kernels' and layers' unit tests: finite differences, a
//! tolerance check, deterministic values, a naive convolution, and tensors from and to f64.

use candle_core::{DType, Device, Tensor};

mod lcg;

/// Deterministic values in [-1, 1) (see [`lcg`]).
pub use lcg::uniform_values as values;

/// Central differences of `f` at `x`, in f64.
pub fn finite_diff(f: impl Fn(&[f64]) -> f64, x: &[f64], h: f64) -> Vec<f64> {
    let mut x = x.to_vec();
    (0..x.len())
        .map(|i| {
            let x0 = x[i];
            x[i] = x0 + h;
            let up = f(&x);
            x[i] = x0 - h;
            let down = f(&x);
            x[i] = x0;
            (up - down) / (2. * h)
        })
        .collect()
}

/// Max abs difference relative to the largest reference magnitude.
pub fn assert_close(got: &[f64], want: &[f64], rtol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-30);
    let err = got
        .iter()
        .zip(want)
        .fold(0f64, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        err <= rtol * scale,
        "{what}: max error {err:e} vs scale {scale:e} (rtol {rtol:e})"
    );
}

pub fn tensor(v: &[f64], shape: &[usize]) -> Tensor {
    Tensor::from_slice(v, shape, &Device::Cpu).unwrap()
}

pub fn flat(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

pub fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

/// The definition: y[b,o,r,c] = sum_(i,kh,kw) w[o,i,kh,kw] * x[b,i,r+kh-p,c+kw-p] (zero outside).
pub fn naive_conv(
    x: &[f64],
    xs: [usize; 4],
    w: &[f64],
    ws: [usize; 4],
    p: usize,
) -> (Vec<f64>, [usize; 4]) {
    let ([b, ci, h, wd], [co, _, kh, kw]) = (xs, ws);
    let (ho, wo) = (h + 2 * p + 1 - kh, wd + 2 * p + 1 - kw);
    let mut y = vec![0.; b * co * ho * wo];
    for n in 0..b {
        for o in 0..co {
            for r in 0..ho {
                for c in 0..wo {
                    let mut acc = 0.;
                    for i in 0..ci {
                        for u in 0..kh {
                            for v in 0..kw {
                                let (yy, xx) =
                                    ((r + u) as isize - p as isize, (c + v) as isize - p as isize);
                                if yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < wd {
                                    acc += w[((o * ci + i) * kh + u) * kw + v]
                                        * x[((n * ci + i) * h + yy as usize) * wd + xx as usize];
                                }
                            }
                        }
                    }
                    y[((n * co + o) * ho + r) * wo + c] = acc;
                }
            }
        }
    }
    (y, [b, co, ho, wo])
}
