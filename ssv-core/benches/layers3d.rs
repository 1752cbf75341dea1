//! Speed of S's 3D layers on the CPU, each beside a reference run in the same process:
//! conv3d (depth taps stacked into one conv2d) vs the sum of one conv2d per depth tap;
//! trilinear x2 custom-op stencils vs the same stencil composed from candle ops; and
//! rotate_volume's fused kernel vs its composition of candle ops, at S's sizes.
//!
//! `cargo bench -p ssv-core --bench layers3d [-- conv3d|trilinear|rotate]`: medians of repeats.

use std::time::Instant;

use candle_core::{Device, Result, Tensor, Var};
use ssv_core::layers::conv2d::conv2d;
use ssv_core::layers::conv3d::conv3d;
use ssv_core::layers::rotate::{rotate_volume, rotate_volume_with_ops};
use ssv_core::layers::trilinear::{upsample2x, upsample2x_with_ops};

const REPS: usize = 9;

/// Median wall time of `f` over `REPS` runs after one warm-up, in ms.
fn median_ms(mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut ms = (0..REPS)
        .map(|_| {
            let t = Instant::now();
            f().map(|()| t.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<Result<Vec<_>>>()?;
    ms.sort_by(f64::total_cmp);
    Ok(ms[REPS / 2])
}

/// Times an implementation and then its reference on the same inputs.
fn compare(
    label: &str,
    new: impl FnMut() -> Result<()>,
    reference: impl FnMut() -> Result<()>,
) -> Result<()> {
    let (new, reference) = (median_ms(new)?, median_ms(reference)?);
    println!(
        "  {label:<18} {new:>9.2} ms   reference {reference:>9.2} ms   speed-up {:>5.2}x",
        reference / new
    );
    Ok(())
}

/// Runs `f` on `x` and back-propagates a fixed random cotangent.
fn forward_backward(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Var, g: &Tensor) -> Result<()> {
    (f(x)? * g)?.sum_all()?.backward().map(drop)
}

/// The straightforward formulation: one conv2d per depth tap, summed.
fn conv3d_per_tap(xs: &Tensor, weight: &Tensor, padding: usize) -> Result<Tensor> {
    let (b, cin, d, h, w) = xs.dims5()?;
    let (cout, _, k, _, _) = weight.dims5()?;
    let xs = xs.pad_with_zeros(2, padding, padding)?;
    let dout = d + 2 * padding + 1 - k;
    let mut acc: Option<Tensor> = None;
    for dz in 0..k {
        let slab =
            xs.narrow(2, dz, dout)?
                .permute((0, 2, 1, 3, 4))?
                .reshape((b * dout, cin, h, w))?;
        let y = conv2d(
            &slab,
            &weight.narrow(2, dz, 1)?.squeeze(2)?.contiguous()?,
            padding,
        )?;
        acc = Some(match acc {
            None => y,
            Some(a) => (a + y)?,
        });
    }
    let y = acc.expect("k >= 1");
    let (_, _, ho, wo) = y.dims4()?;
    y.reshape((b, dout, cout, ho, wo))?
        .permute((0, 2, 1, 3, 4))?
        .contiguous()
}

fn bench_conv3d(dev: &Device) -> Result<()> {
    let (b, c, n) = (4, 64, 16);
    println!(
        "conv3d ({b},{c},{n},{n},{n}) * ({c},{c},3,3,3), pad 1: stacked taps vs per-tap conv2d sum"
    );
    let x = Var::from_tensor(&Tensor::randn(0f32, 1., (b, c, n, n, n), dev)?)?;
    let w = Var::from_tensor(&Tensor::randn(0f32, 0.05, (c, c, 3, 3, 3), dev)?)?;
    let g = Tensor::randn(0f32, 1., (b, c, n, n, n), dev)?;
    compare(
        "forward",
        || conv3d(&x, &w, 1).map(drop),
        || conv3d_per_tap(&x, &w, 1).map(drop),
    )?;
    compare(
        "forward+backward",
        || forward_backward(|t| conv3d(t, &w, 1), &x, &g),
        || forward_backward(|t| conv3d_per_tap(t, &w, 1), &x, &g),
    )
}

fn bench_trilinear(dev: &Device) -> Result<()> {
    for (c, n) in [(512, 4), (512, 8)] {
        println!(
            "trilinear x2 (8,{c},{n},{n},{n}) -> {}^3: stencil custom ops vs composed candle ops",
            2 * n
        );
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (8, c, n, n, n), dev)?)?;
        let g = Tensor::randn(0f32, 1., (8, c, 2 * n, 2 * n, 2 * n), dev)?;
        compare(
            "forward",
            || upsample2x(&x).map(drop),
            || upsample2x_with_ops(&x).map(drop),
        )?;
        compare(
            "forward+backward",
            || forward_backward(upsample2x, &x, &g),
            || forward_backward(upsample2x_with_ops, &x, &g),
        )?;
    }
    Ok(())
}

fn bench_rotate(dev: &Device) -> Result<()> {
    for c in [64, 256] {
        println!("rotate_volume (8,{c},16,16,16), grads to volume and angles: fused vs candle ops");
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (8, c, 16, 16, 16), dev)?)?;
        let g = Tensor::randn(0f32, 1., (8, c, 16, 16, 16), dev)?;
        let angles = Var::from_tensor(&Tensor::randn(0f32, 1., (8, 1, 1), dev)?)?;
        // R_az(a), built from the angle so that the backward reaches it as in training.
        let r_az = |a: &Tensor| -> Result<Tensor> {
            let (cos, sin) = (a.cos()?, a.sin()?);
            let (one, zero) = (cos.ones_like()?, cos.zeros_like()?);
            let rows = [
                [&cos, &zero, &sin],
                [&zero, &one, &zero],
                [&sin.neg()?, &zero, &cos],
            ];
            let rows = rows
                .iter()
                .map(|row| Tensor::cat(row, 2))
                .collect::<Result<Vec<_>>>()?;
            Tensor::cat(&rows, 1)
        };
        compare(
            "forward",
            || rotate_volume(&x, &r_az(&angles)?).map(drop),
            || rotate_volume_with_ops(&x, &r_az(&angles)?).map(drop),
        )?;
        compare(
            "forward+backward",
            || forward_backward(|t| rotate_volume(t, &r_az(&angles)?), &x, &g),
            || forward_backward(|t| rotate_volume_with_ops(t, &r_az(&angles)?), &x, &g),
        )?;
    }
    Ok(())
}

fn main() -> Result<()> {
    let dev = Device::Cpu;
    let only = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let run = |name: &str| only.as_deref().is_none_or(|o| o == name);
    if run("conv3d") {
        bench_conv3d(&dev)?;
    }
    if run("trilinear") {
        bench_trilinear(&dev)?;
    }
    if run("rotate") {
        bench_rotate(&dev)?;
    }
    Ok(())
}
