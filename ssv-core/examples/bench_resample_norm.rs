//! Benchmarks `layers::bilinear` and `layers::norm` against the obvious candle compositions,
//! side by side in one run: forward, forward + backward, and the double backward of a
//! gradient penalty. Variants run interleaved, round after round; medians are printed.
//!
//! `cargo run -p ssv-core --release --example bench_resample_norm [rounds] [title filter]`

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Result, Tensor, Var, D};
use candle_nn::VarBuilder;
use ssv_core::layers::{bilinear, norm};

type Op = Box<dyn Fn(&Tensor) -> Result<Tensor>>;

/// Bilinear x2 from shifted, edge-padded slices (a pure candle composition).
fn upsample_slices(xs: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = xs.dims4()?;
    let along = |x: &Tensor, dim: usize, n: usize| -> Result<Tensor> {
        let quarter = (x.pad_with_same(dim, 1, 1)? * 0.25)?;
        let x75 = (x * 0.75)?;
        let even = (&x75 + quarter.narrow(dim, 0, n)?)?;
        let odd = (&x75 + quarter.narrow(dim, 2, n)?)?;
        Tensor::stack(&[even, odd], dim + 1)
    };
    let x = along(xs, 3, w)?.reshape((b, c, h, 2 * w))?;
    along(&x, 2, h)?.reshape((b, c, 2 * h, 2 * w))
}

/// PyTorch's 1D bilinear x2 matrix (n, 2n).
fn upsample_matrix(n: usize) -> Result<Tensor> {
    let mut m = vec![0f32; n * 2 * n];
    for o in 0..2 * n {
        let src = ((o as f64 + 0.5) / 2.0 - 0.5).max(0.0);
        let i0 = src.floor() as usize;
        let i1 = (i0 + 1).min(n - 1);
        let frac = (src - i0 as f64) as f32;
        m[i0 * 2 * n + o] += 1.0 - frac;
        m[i1 * 2 * n + o] += frac;
    }
    Tensor::from_vec(m, (n, 2 * n), &Device::Cpu)
}

/// Bilinear x2 as two matmuls with constant matrices.
fn upsample_matmul(xs: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = xs.dims4()?;
    let cols = upsample_matrix(w)?;
    let rows = upsample_matrix(h)?.t()?.contiguous()?;
    let x = xs.reshape((b * c * h, w))?.matmul(&cols)?;
    rows.broadcast_matmul(&x.reshape((b * c, h, 2 * w))?)?
        .reshape((b, c, 2 * h, 2 * w))
}

/// 2x2 average pooling from reshapes, narrows and a sum (a pure candle composition).
fn downsample_reshape(xs: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = xs.dims4()?;
    let x = xs.reshape((b, c, h / 2, 2 * w))?;
    let rows = (x.narrow(3, 0, w)? + x.narrow(3, w, w)?)?;
    rows.reshape((b, c, h / 2, w / 2, 2))?.sum(D::Minus1)? * 0.25
}

/// The skeleton's instance norm (division by the broadcast std).
fn instance_norm_div(xs: &Tensor) -> Result<Tensor> {
    let (b, c) = (xs.dim(0)?, xs.dim(1)?);
    let flat = xs.reshape((b, c, ()))?;
    let centered = flat.broadcast_sub(&flat.mean_keepdim(D::Minus1)?)?;
    let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
    centered
        .broadcast_div(&(var + norm::EPS)?.sqrt()?)?
        .reshape(xs.shape())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
}

enum Pass {
    Forward,
    Backward,
    /// `sum(v * d/dx sum(u * f(x)^2))` differentiated w.r.t. x: a gradient penalty's pattern.
    Double,
}

fn run(op: &Op, x: &Var, u: &Tensor, v: &Tensor, pass: &Pass) -> Result<()> {
    match pass {
        Pass::Forward => drop(op(x.as_tensor())?),
        Pass::Backward => drop((op(x.as_tensor())? * u)?.sum_all()?.backward()?),
        Pass::Double => {
            let grads = (op(x.as_tensor())?.sqr()? * u)?.sum_all()?.backward()?;
            let g = grads.get(x.as_tensor()).expect("gradient");
            drop((g * v)?.sum_all()?.backward()?)
        }
    }
    Ok(())
}

fn bench(
    title: &str,
    shape: &[usize],
    variants: Vec<(&str, Op)>,
    passes: &[Pass],
    rounds: usize,
) -> Result<()> {
    if std::env::args()
        .nth(2)
        .is_some_and(|filter| !title.contains(&filter))
    {
        return Ok(());
    }
    let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, shape, &Device::Cpu)?)?;
    let reference = variants[0].1(x.as_tensor())?;
    let u = Tensor::randn(0f32, 1.0, reference.shape(), &Device::Cpu)?;
    let v = Tensor::randn(0f32, 1.0, shape, &Device::Cpu)?;
    println!("\n{title} {shape:?} -> {:?}", reference.dims());
    for (name, op) in &variants[1..] {
        println!(
            "  {name:<28} max |diff| vs {}: {:.2e}",
            variants[0].0,
            max_diff(&op(x.as_tensor())?, &reference)?
        );
    }
    for pass in passes {
        let mut times = vec![Vec::new(); variants.len()];
        for round in 0..=rounds {
            for (k, (_, op)) in variants.iter().enumerate() {
                let start = Instant::now();
                run(op, &x, &u, &v, pass)?;
                if round > 0 {
                    times[k].push(start.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        let label = match pass {
            Pass::Forward => "forward",
            Pass::Backward => "forward + backward",
            Pass::Double => "double backward",
        };
        for ((name, _), t) in variants.iter().zip(times) {
            println!("  {label:<20} {name:<28} {:9.2} ms", median(t));
        }
    }
    Ok(())
}

fn main() -> Result<()> {
    let rounds = std::env::args()
        .nth(1)
        .and_then(|r| r.parse().ok())
        .unwrap_or(9);
    let all = [Pass::Forward, Pass::Backward, Pass::Double];
    bench(
        "upsample2x",
        &[8, 256, 32, 32],
        vec![
            ("ssv upsample2x", Box::new(bilinear::upsample2x)),
            ("slices composition", Box::new(upsample_slices)),
            ("matmul composition", Box::new(upsample_matmul)),
        ],
        &all,
        rounds,
    )?;
    bench(
        "upsample2x (candle's kernel has no backward)",
        &[8, 256, 32, 32],
        vec![
            ("ssv upsample2x", Box::new(bilinear::upsample2x)),
            (
                "candle upsample_bilinear2d",
                Box::new(|x: &Tensor| x.upsample_bilinear2d(64, 64, false)),
            ),
        ],
        &[Pass::Forward],
        rounds,
    )?;
    bench(
        "downsample2x",
        &[8, 128, 64, 64],
        vec![
            ("ssv downsample2x", Box::new(bilinear::downsample2x)),
            ("candle avg_pool2d", Box::new(|x: &Tensor| x.avg_pool2d(2))),
            ("reshape composition", Box::new(downsample_reshape)),
        ],
        &all,
        rounds,
    )?;
    bench(
        "instance_norm",
        &[8, 256, 32, 32],
        vec![
            ("ssv instance_norm", Box::new(norm::instance_norm)),
            ("divide by std", Box::new(instance_norm_div)),
        ],
        &all,
        rounds,
    )?;
    // The same style layer for both AdaIN variants, so their outputs agree.
    let (channels, style_dim) = (256, 64);
    let weight = Tensor::randn(0f32, 1.0, (2 * channels, style_dim), &Device::Cpu)?;
    let bias = Tensor::randn(0f32, 1.0, 2 * channels, &Device::Cpu)?;
    let tensors = HashMap::from([
        ("style.weight".to_string(), weight.clone()),
        ("style.bias".to_string(), bias.clone()),
    ]);
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    let adain = norm::AdaIn::new(channels, style_dim, vb)?;
    let style = Tensor::randn(0f32, 1.0, (8, style_dim), &Device::Cpu)?;
    let style2 = style.clone();
    let unfused = move |x: &Tensor| -> Result<Tensor> {
        let scaled = (&weight * (2.0 / style_dim as f64).sqrt())?;
        let gb = style2.matmul(&scaled.t()?)?.broadcast_add(&bias)?;
        let gamma = gb.narrow(1, 0, channels)?.reshape((8, channels, 1, 1))?;
        let beta = gb
            .narrow(1, channels, channels)?
            .reshape((8, channels, 1, 1))?;
        norm::instance_norm(x)?
            .broadcast_mul(&gamma)?
            .broadcast_add(&beta)
    };
    bench(
        "AdaIN",
        &[8, 256, 32, 32],
        vec![
            (
                "ssv AdaIn",
                Box::new(move |x: &Tensor| adain.forward(x, &style)),
            ),
            ("instance_norm * gamma + beta", Box::new(unfused)),
        ],
        &[Pass::Forward, Pass::Backward],
        rounds,
    )?;
    Ok(())
}
