//! Speed of S's 3D layers on the CPU, each beside a reference run in the same process:
//! conv3d (the direct 3D kernels for f32 with AVX-512, else depth taps stacked into one
//! conv2d) vs the sum of one conv2d per depth tap;
//! trilinear x2 as one custom op vs the same stencils composed from candle ops; and
//! rotate_volume's fused kernel vs its composition of candle ops, at S's sizes.
//!
//! `cargo bench -p ssv-core --bench layers3d [-- conv3d|trilinear|rotate|s-layers|s-layers-mini16]`: medians
//! of alternating repeats; the backward is timed on its own, on a graph built once.
//! `s-layers` times the forward, input gradient and weight gradient of each of the `small`
//! preset's 3D convolutions at batch 8 on their own, the figures that
//! `scripts/torch_yardstick.py --layers` gives for PyTorch; `s-layers-mini16` the same for
//! `mini-16` at batch 8 and 4 (a training step split over two cores runs parts of 4).

mod support;

use std::time::Instant;

use candle_core::{Device, Result, Tensor, Var};
use ssv_core::kernels::conv2d::conv2d;
use ssv_core::kernels::conv3d::conv3d;
use ssv_core::layers::rotate::{rotate_volume, rotate_volume_with_ops};
use ssv_core::layers::trilinear::{upsample2x, upsample2x_with_ops};

const REPS: usize = 9;

fn elapsed_ms(f: &mut impl FnMut() -> Result<()>) -> Result<f64> {
    let t = Instant::now();
    f()?;
    Ok(t.elapsed().as_secs_f64() * 1e3)
}

fn median(mut ms: Vec<f64>) -> f64 {
    ms.sort_by(f64::total_cmp);
    ms[ms.len() / 2]
}

/// Median time of `f` after one warm-up.
fn median_of(mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let ms = (0..REPS).map(|_| elapsed_ms(&mut f));
    Ok(median(ms.collect::<Result<_>>()?))
}

/// Times an implementation and its reference on the same inputs, alternating runs so that
/// drifting load on the shared host hits both alike; medians after one warm-up each.
fn compare(
    label: &str,
    mut new: impl FnMut() -> Result<()>,
    mut reference: impl FnMut() -> Result<()>,
) -> Result<()> {
    new()?;
    reference()?;
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for _ in 0..REPS {
        a.push(elapsed_ms(&mut new)?);
        b.push(elapsed_ms(&mut reference)?);
    }
    let (new, reference) = (median(a), median(b));
    println!(
        "  {label:<9} {new:>9.2} ms   reference {reference:>9.2} ms   speed-up {:>5.2}x",
        reference / new
    );
    Ok(())
}

/// Forward times, then backward times of `sum(out * g)` on a graph built once per side.
fn compare_op(
    new: impl Fn() -> Result<Tensor>,
    reference: impl Fn() -> Result<Tensor>,
    g: &Tensor,
) -> Result<()> {
    compare("forward", || new().map(drop), || reference().map(drop))?;
    let (loss_new, loss_ref) = ((new()? * g)?.sum_all()?, (reference()? * g)?.sum_all()?);
    compare(
        "backward",
        || loss_new.backward().map(drop),
        || loss_ref.backward().map(drop),
    )?;
    // candle's own backward of the loss (zero-filled accumulators, a broadcast add) is in both.
    let out = Var::from_tensor(&new()?)?;
    let harness = (out.as_tensor() * g)?.sum_all()?;
    let ms = median_of(|| harness.backward().map(drop))?;
    println!("  (of which the backward of sum(out * g) itself: {ms:.2} ms)");
    Ok(())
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
    // S's 16^3 stage at a small channel count, and its 4^3 stage at full width.
    for (b, c, n) in [(4, 64, 16), (8, 512, 4)] {
        println!("conv3d ({b},{c},{n},{n},{n}) * ({c},{c},3,3,3), pad 1: conv3d vs per-tap sum");
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (b, c, n, n, n), dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 0.05, (c, c, 3, 3, 3), dev)?)?;
        let g = Tensor::randn(0f32, 1., (b, c, n, n, n), dev)?;
        compare_op(|| conv3d(&x, &w, 1), || conv3d_per_tap(&x, &w, 1), &g)?;
    }
    Ok(())
}

/// S's 3D convolutions in the `small` preset, (Cin, Cout, side).
const SMALL_S_CONV3D: [(usize, usize, usize); 7] = [
    (128, 128, 4),
    (128, 64, 8),
    (64, 64, 8),
    (64, 32, 16),
    (32, 32, 16),
    (32, 16, 16),
    (16, 16, 16),
];

/// S's 3D convolutions in the `mini-16` preset, (Cin, Cout, side): the blocks', then the two
/// after the rotation.
const MINI16_S_CONV3D: [(usize, usize, usize); 7] = [
    (64, 64, 4),
    (64, 32, 8),
    (32, 32, 8),
    (32, 8, 16),
    (8, 8, 16),
    (8, 8, 16),
    (8, 8, 16),
];

fn bench_s_layers(
    dev: &Device,
    preset: &str,
    layers: &[(usize, usize, usize)],
    b: usize,
) -> Result<()> {
    println!("{preset} S's conv3d layers, batch {b}, k 3, pad 1: ms (GFLOP/s), each part alone");
    println!("| Cin->Cout @side | forward | input grad | weight grad |");
    println!("|---|---|---|---|");
    for &(ci, co, n) in layers {
        let x = Tensor::randn(0f32, 1., (b, ci, n, n, n), dev)?;
        let w = Tensor::randn(0f32, 0.05, (co, ci, 3, 3, 3), dev)?;
        let (xv, wv) = (Var::from_tensor(&x)?, Var::from_tensor(&w)?);
        let flop = 2.0 * (b * ci * co * 27 * n * n * n) as f64;
        let forward = median_of(|| conv3d(&x, &w, 1).map(drop))?;
        // Only x, or only w, is a variable: the backward computes that one gradient (and
        // the sum's own backward, a fill of the output's size).
        let dx_loss = conv3d(xv.as_tensor(), &w, 1)?.sum_all()?;
        let dx = median_of(|| dx_loss.backward().map(drop))?;
        let dw_loss = conv3d(&x, wv.as_tensor(), 1)?.sum_all()?;
        let dw = median_of(|| dw_loss.backward().map(drop))?;
        let cell = |ms: f64| format!("{ms:.2} ({:.0})", flop / ms / 1e6);
        println!(
            "| {ci}->{co} @{n} | {} | {} | {} |",
            cell(forward),
            cell(dx),
            cell(dw)
        );
    }
    Ok(())
}

fn bench_trilinear(dev: &Device) -> Result<()> {
    for (c, n) in [(512, 4), (512, 8)] {
        let m = 2 * n;
        println!("trilinear x2 (8,{c},{n},{n},{n}) -> {m}^3: fused custom op vs candle ops");
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (8, c, n, n, n), dev)?)?;
        let g = Tensor::randn(0f32, 1., (8, c, m, m, m), dev)?;
        compare_op(|| upsample2x(&x), || upsample2x_with_ops(&x), &g)?;
    }
    Ok(())
}

/// R_az(a) for angles (B, 1, 1), so that the backward reaches the angles as in training.
fn r_az(a: &Tensor) -> Result<Tensor> {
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
}

fn bench_rotate(dev: &Device) -> Result<()> {
    for c in [64, 256] {
        println!("rotate_volume (8,{c},16,16,16), grads to volume and angles: fused vs candle ops");
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (8, c, 16, 16, 16), dev)?)?;
        let g = Tensor::randn(0f32, 1., (8, c, 16, 16, 16), dev)?;
        let angles = Var::from_tensor(&Tensor::randn(0f32, 1., (8, 1, 1), dev)?)?;
        compare_op(
            || rotate_volume(&x, &r_az(&angles)?),
            || rotate_volume_with_ops(&x, &r_az(&angles)?),
            &g,
        )?;
    }
    Ok(())
}

fn main() -> Result<()> {
    support::keep_freed_memory();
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
    if run("s-layers") {
        bench_s_layers(&dev, "small", &SMALL_S_CONV3D, 8)?;
    }
    if run("s-layers-mini16") {
        for b in [8, 4] {
            bench_s_layers(&dev, "mini-16", &MINI16_S_CONV3D, b)?;
        }
    }
    Ok(())
}
