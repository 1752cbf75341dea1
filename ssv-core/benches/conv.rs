//! Convolution speed on the shapes of V (docs/method.md, "Networks"): `ssv_core`'s implicit-GEMM conv2d
//! against candle's built-in conv2d and against a plain candle matmul of the same FLOPs, all
//! timed in the same run, variants interleaved repeat by repeat so that a noisy host slows them
//! alike. Prints medians of the repeats.
//!
//! `cargo bench -p ssv-core --bench conv [-- SECTION...]`, sections: `gemm`, `layers`, `algo`,
//! `batch16`, `train`, `train-mini16` (batch 8 and 4), `wgrad`, `wgrad-official`, `backward`, `fused`, `cpu` (CPU time per official layer, batch 1 and 16), `net`
//! (all of them by default), `net1` (`net` at batch 1).

mod support;

use candle_core::{Device, Result, Tensor, Var};
use ssv_core::kernels::conv2d::{conv2d, conv2d_with_algo, Conv2dAlgo};
use ssv_core::kernels::fused::instance_norm_leaky_relu;
use ssv_core::kernels::winograd::Winograd3x3;
use ssv_core::layers::leaky_relu;
use ssv_core::layers::norm::instance_norm;
use std::time::Instant;

/// One conv layer: (Cin, Cout, kernel, padding, H = W).
type Layer = (usize, usize, usize, usize, usize);

/// The released V after its 128^2 stem (docs/method.md, "Networks"): ~21 GMACs.
const OFFICIAL: [Layer; 11] = [
    (3, 256, 1, 0, 64),
    (256, 512, 3, 1, 64),
    (512, 512, 3, 1, 64),
    (512, 512, 3, 1, 32),
    (512, 512, 3, 1, 32),
    (512, 512, 3, 1, 16),
    (512, 512, 3, 1, 16),
    (512, 512, 3, 1, 8),
    (512, 512, 3, 1, 8),
    (513, 512, 3, 1, 4),
    (512, 512, 4, 0, 4),
];

/// The `small` preset: 64 px, stem 32, blocks 32, 64, 128, 256, final 256 (~0.26 GMACs).
const SMALL: [Layer; 11] = [
    (3, 32, 1, 0, 64),
    (32, 32, 3, 1, 64),
    (32, 32, 3, 1, 64),
    (32, 64, 3, 1, 32),
    (64, 64, 3, 1, 32),
    (64, 128, 3, 1, 16),
    (128, 128, 3, 1, 16),
    (128, 256, 3, 1, 8),
    (256, 256, 3, 1, 8),
    (257, 256, 3, 1, 4),
    (256, 256, 4, 0, 4),
];

/// The `mini-16` preset's V (32 px): stem 16, blocks 32, 64, 128, final 128. A training step
/// split over two cores runs these on 4 images per part, the whole step on 8.
const MINI16: [Layer; 9] = [
    (3, 16, 1, 0, 32),
    (16, 32, 3, 1, 32),
    (32, 32, 3, 1, 32),
    (32, 64, 3, 1, 16),
    (64, 64, 3, 1, 16),
    (64, 128, 3, 1, 8),
    (128, 128, 3, 1, 8),
    (129, 128, 3, 1, 4),
    (128, 128, 4, 0, 4),
];

fn macs(&(ci, co, k, p, h): &Layer) -> f64 {
    let o = h + 2 * p + 1 - k;
    (ci * co * k * k * o * o) as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Times every variant once per repeat, in turn, after one warm-up call each; returns the
/// median wall-clock seconds of each.
fn race(reps: usize, variants: &mut [&mut dyn FnMut() -> Result<()>]) -> Result<Vec<f64>> {
    Ok(race_cpu(reps, variants)?
        .into_iter()
        .map(|(wall, _)| wall)
        .collect())
}

/// As [`race`], with the median CPU seconds of all the process's threads next to each wall
/// time: on a shared host, `threads * wall / cpu` below 1 says how much of the machine a
/// variant did not get.
fn race_cpu(
    reps: usize,
    variants: &mut [&mut dyn FnMut() -> Result<()>],
) -> Result<Vec<(f64, f64)>> {
    let mut times = vec![(Vec::with_capacity(reps), Vec::with_capacity(reps)); variants.len()];
    for f in variants.iter_mut() {
        f()?;
    }
    for _ in 0..reps {
        for (f, (wall, cpu)) in variants.iter_mut().zip(&mut times) {
            let (start, cpu0) = (Instant::now(), cpu_seconds());
            f()?;
            wall.push(start.elapsed().as_secs_f64());
            cpu.push(cpu_seconds() - cpu0);
        }
    }
    Ok(times
        .into_iter()
        .map(|(w, c)| (median(w), median(c)))
        .collect())
}

/// On-CPU time of every thread of this process (Linux schedstat, nanoseconds); NaN elsewhere.
fn cpu_seconds() -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return f64::NAN;
    };
    let ns: u64 = tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .sum();
    ns as f64 * 1e-9
}

/// Repeats so that one variant runs for roughly `budget` seconds, at least 5.
fn reps_for(flops: f64, budget: f64) -> usize {
    ((budget * 150e9 / flops) as usize).clamp(5, 200)
}

fn randn(shape: &[usize]) -> Result<Tensor> {
    Tensor::randn(0f32, 1., shape, &Device::Cpu)
}

/// CPU ops run synchronously: the result only has to be kept from being optimised away.
fn sync(t: &Tensor) -> Result<()> {
    std::hint::black_box(t);
    Ok(())
}

fn layer_table(title: &str, layers: &[Layer], batch: usize, budget: f64) -> Result<()> {
    println!("\n## {title}, batch {batch}: forward ms (GFLOP/s)");
    println!(
        "| Cin->Cout k p @HxW | ssv conv2d | candle conv2d | matmul same FLOPs | ssv / matmul | ssv / candle |"
    );
    println!("|---|---|---|---|---|---|");
    let (mut ours_total, mut builtin_total, mut mm_total, mut flops_total) = (0., 0., 0., 0.);
    for l @ &(ci, co, k, p, h) in layers {
        let flops = 2. * macs(l) * batch as f64;
        let x = randn(&[batch, ci, h, h])?;
        let w = randn(&[co, ci, k, k])?;
        let o = h + 2 * p + 1 - k;
        // The conv as one GEMM: (Cout x Cin*k*k) * (Cin*k*k x B*Ho*Wo).
        let a = randn(&[co, ci * k * k])?;
        let b = randn(&[ci * k * k, batch * o * o])?;
        let t = race(
            reps_for(flops, budget),
            &mut [
                &mut || sync(&conv2d(&x, &w, p)?),
                &mut || sync(&x.conv2d(&w, p, 1, 1, 1)?),
                &mut || sync(&a.matmul(&b)?),
            ],
        )?;
        let g = |s: f64| flops / s / 1e9;
        println!(
            "| {ci}->{co} {k}x{k} p{p} @{h} | {:.2} ({:.0}) | {:.2} ({:.0}) | {:.2} ({:.0}) | {:.2} | {:.2} |",
            t[0] * 1e3,
            g(t[0]),
            t[1] * 1e3,
            g(t[1]),
            t[2] * 1e3,
            g(t[2]),
            t[2] / t[0],
            t[1] / t[0],
        );
        ours_total += t[0];
        builtin_total += t[1];
        mm_total += t[2];
        flops_total += flops;
    }
    println!(
        "| all layers | {:.1} ({:.0}) | {:.1} ({:.0}) | {:.1} ({:.0}) | {:.2} | {:.2} |",
        ours_total * 1e3,
        flops_total / ours_total / 1e9,
        builtin_total * 1e3,
        flops_total / builtin_total / 1e9,
        mm_total * 1e3,
        flops_total / mm_total / 1e9,
        mm_total / ours_total,
        builtin_total / ours_total,
    );
    Ok(())
}

/// The FMA throughput of all rayon threads: 16 independent chains of 512-bit (else 256-bit)
/// fused multiply-adds per thread, the ceiling any f32 GEMM can reach on this machine.
fn peak_gflops() -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        /// # Safety
        ///
        /// The CPU must support AVX-512F.
        #[target_feature(enable = "avx512f")]
        unsafe fn chains512(iters: usize) -> f32 {
            let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
            let mut acc = [_mm512_set1_ps(1.); 16];
            for _ in 0..iters {
                for v in acc.iter_mut() {
                    *v = _mm512_fmadd_ps(*v, a, b);
                }
            }
            acc.iter().map(|&v| _mm512_reduce_add_ps(v)).sum()
        }
        if is_x86_feature_detected!("avx512f") {
            use rayon::prelude::*;
            let (iters, threads) = (20_000_000, rayon::current_num_threads());
            let t = race(
                5,
                &mut [&mut || {
                    let s: f32 = (0..threads)
                        .into_par_iter()
                        // SAFETY: AVX-512F was detected just above.
                        .map(|_| unsafe { chains512(iters) })
                        .sum();
                    std::hint::black_box(s);
                    Ok(())
                }],
            )
            .expect("no fallible work");
            return (threads * iters * 16 * 16 * 2) as f64 / t[0] / 1e9;
        }
    }
    f64::NAN
}

/// What gemm itself reaches on the implicit path's per-tap GEMMs and on the explicit path's
/// single GEMM for V's largest layers, next to a square 2048^3 matmul and the FMA peak.
fn gemm_table() -> Result<()> {
    println!(
        "\n## gemm on V's shapes vs the machine (GFLOP/s, {} threads)",
        rayon::current_num_threads()
    );
    println!("| GEMM (M x K x N) | what | GFLOP/s | of FMA peak |");
    println!("|---|---|---|---|");
    let peak = peak_gflops();
    println!("| FMA peak | 16 chains of 512-bit FMAs per thread | {peak:.0} | 1.00 |");
    let shapes: [(usize, usize, usize, &str); 5] = [
        (2048, 2048, 2048, "square"),
        (512, 512, 4222, "implicit tap, 512->512 @64"),
        (512, 256, 4222, "implicit tap, 256->512 @64"),
        (512, 4608, 4096, "explicit, 512->512 @64"),
        (512, 4608, 1024, "explicit, 512->512 @32"),
    ];
    for (m, k, n, what) in shapes {
        let (a, b) = (randn(&[m, k])?, randn(&[k, n])?);
        let flops = 2. * (m * k * n) as f64;
        let t = race(reps_for(flops, 1.), &mut [&mut || sync(&a.matmul(&b)?)])?[0];
        println!(
            "| {m} x {k} x {n} | {what} | {:.0} | {:.2} |",
            flops / t / 1e9,
            flops / t / 1e9 / peak
        );
    }
    Ok(())
}

/// The two CPU layouts side by side, to place [`Conv2dAlgo::Auto`]'s switch.
fn algo_table(title: &str, layers: &[Layer], batch: usize, budget: f64) -> Result<()> {
    println!("\n## {title}, batch {batch}: explicit im2col vs implicit forward, ms");
    println!("| Cin->Cout k p @HxW | B*Ho*Wo (auto: explicit up to 1024) | explicit | implicit |");
    println!("|---|---|---|---|");
    for l @ &(ci, co, k, p, h) in layers {
        let x = randn(&[batch, ci, h, h])?;
        let w = randn(&[co, ci, k, k])?;
        let o = h + 2 * p + 1 - k;
        let t = race(
            reps_for(2. * macs(l) * batch as f64, budget),
            &mut [
                &mut || sync(&conv2d_with_algo(&x, &w, p, Conv2dAlgo::Explicit)?),
                &mut || sync(&conv2d_with_algo(&x, &w, p, Conv2dAlgo::Implicit)?),
            ],
        )?;
        let columns = batch * o * o;
        println!(
            "| {ci}->{co} {k}x{k} p{p} @{h} | {columns} | {:.2} | {:.2} |",
            t[0] * 1e3,
            t[1] * 1e3
        );
    }
    Ok(())
}

/// S's 3D convolutions (`small`, supplementary Table 5) as the 2D convolutions that conv3d
/// runs: the three depth taps stacked on the channels, every depth slice an image.
const SMALL_S3D: [Layer; 5] = [
    (3 * 128, 64, 3, 1, 8),
    (3 * 64, 64, 3, 1, 8),
    (3 * 64, 32, 3, 1, 16),
    (3 * 32, 32, 3, 1, 16),
    (3 * 32, 16, 3, 1, 16),
];

/// Training cost per layer: forward, and forward + both gradients, per algorithm, with the
/// GFLOP/s of the whole step (3x the forward's FLOPs).
fn train_table(title: &str, layers: &[Layer], batch: usize) -> Result<()> {
    println!("\n## {title}, batch {batch}: forward / forward+backward ms (step GFLOP/s)");
    println!("| Cin->Cout k p @HxW | explicit | implicit | direct (auto beyond 1024 columns) |");
    println!("|---|---|---|---|");
    for l @ &(ci, co, k, p, h) in layers {
        let x = Var::from_tensor(&randn(&[batch, ci, h, h])?)?;
        let w = Var::from_tensor(&randn(&[co, ci, k, k])?)?;
        let o = h + 2 * p + 1 - k;
        let r = randn(&[batch, co, o, o])?;
        let algos = [
            Conv2dAlgo::Explicit,
            Conv2dAlgo::Implicit,
            Conv2dAlgo::Direct,
        ];
        let flops = 2. * macs(l) * batch as f64;
        let mut cells = Vec::new();
        for algo in algos {
            let step = || -> Result<()> {
                let y = conv2d_with_algo(&x, &w, p, algo)?;
                let grads = y.mul(&r)?.sum_all()?.backward()?;
                sync(grads.get(&x).expect("dx"))?;
                sync(grads.get(&w).expect("dw"))
            };
            let t = race(
                reps_for(3. * flops, 0.3),
                &mut [
                    &mut || sync(&conv2d_with_algo(&x, &w, p, algo)?),
                    &mut || step(),
                ],
            )?;
            cells.push(format!(
                "{:.2} / {:.2} ({:.0})",
                t[0] * 1e3,
                t[1] * 1e3,
                3. * flops / t[1] / 1e9
            ));
        }
        println!("| {ci}->{co} {k}x{k} p{p} @{h} | {} |", cells.join(" | "));
    }
    Ok(())
}

/// The weight gradient alone of each 3x3 layer of a V at batch 8, the part the V step and
/// the gradient-penalty step run most.
fn wgrad_table(title: &str, layers: &[Layer], reps: usize) -> Result<()> {
    let b = 8;
    println!("\n## {title}, batch {b}: weight gradient alone, ms (GFLOP/s)");
    println!("| Cin->Cout @HxW | dw |");
    println!("|---|---|");
    for l @ &(ci, co, k, p, h) in layers.iter().filter(|l| l.2 == 3) {
        let x = randn(&[b, ci, h, h])?;
        let w = Var::from_tensor(&randn(&[co, ci, k, k])?)?;
        // Only the weight is a variable: the backward runs its gradient (and the sum's own
        // backward, a fill of the output's size).
        let loss = conv2d(&x, w.as_tensor(), p)?.sum_all()?;
        let flops = 2. * macs(l) * b as f64;
        let t = race(
            reps_for(flops, 0.3).max(reps),
            &mut [&mut || sync(loss.backward()?.get(&w).expect("dw"))],
        )?[0];
        println!(
            "| {ci}->{co} @{h} | {:.2} ({:.0}) |",
            t * 1e3,
            flops / t / 1e9
        );
    }
    Ok(())
}

fn backward_table() -> Result<()> {
    println!("\n## forward + backward (dx and dw), batch 8, 64->128 3x3 p1 @64x64: ms");
    let (b, ci, co, h) = (8, 64, 128, 64);
    let x = Var::from_tensor(&randn(&[b, ci, h, h])?)?;
    let w = Var::from_tensor(&randn(&[co, ci, 3, 3])?)?;
    let r = randn(&[b, co, h, h])?;
    let step = |conv: &dyn Fn() -> Result<Tensor>| -> Result<()> {
        let grads = conv()?.mul(&r)?.sum_all()?.backward()?;
        sync(grads.get(&x).expect("dx"))?;
        sync(grads.get(&w).expect("dw"))
    };
    let t = race(
        7,
        &mut [
            &mut || sync(&conv2d(&x, &w, 1)?),
            &mut || sync(&x.conv2d(&w, 1, 1, 1, 1)?),
            &mut || step(&|| conv2d(&x, &w, 1)),
            &mut || step(&|| x.conv2d(&w, 1, 1, 1, 1)),
        ],
    )?;
    let flops = 2. * (b * ci * co * 9 * h * h) as f64;
    println!("| | ssv conv2d | candle conv2d | speed-up |");
    println!("|---|---|---|---|");
    println!(
        "| forward | {:.1} ({:.0} GFLOP/s) | {:.1} ({:.0} GFLOP/s) | {:.2}x |",
        t[0] * 1e3,
        flops / t[0] / 1e9,
        t[1] * 1e3,
        flops / t[1] / 1e9,
        t[1] / t[0]
    );
    println!(
        "| forward + backward | {:.1} ({:.0} GFLOP/s) | {:.1} ({:.0} GFLOP/s) | {:.2}x |",
        t[2] * 1e3,
        3. * flops / t[2] / 1e9,
        t[3] * 1e3,
        3. * flops / t[3] / 1e9,
        t[3] / t[2]
    );
    Ok(())
}

fn fused_table() -> Result<()> {
    println!("\n## instance norm + leaky ReLU: ms");
    println!("| shape | fused | composed candle ops | speed-up |");
    println!("|---|---|---|---|");
    for shape in [
        [1, 512, 64, 64],
        [1, 512, 8, 8],
        [16, 512, 32, 32],
        [1, 32, 64, 64],
        [8, 128, 16, 16],
    ] {
        let x = randn(&shape)?;
        let t = race(
            20,
            &mut [&mut || sync(&instance_norm_leaky_relu(&x)?), &mut || {
                sync(&leaky_relu(&instance_norm(&x)?)?)
            }],
        )?;
        println!(
            "| {shape:?} | {:.3} | {:.3} | {:.1}x |",
            t[0] * 1e3,
            t[1] * 1e3,
            t[1] / t[0]
        );
    }
    Ok(())
}

/// V's backbone as a chain of the layers above: conv -> IN -> LReLU, x0.5 average pooling
/// where the resolution halves, LReLU alone after the last conv (the heads are negligible).
fn backbone(layers: &[Layer], weights: &[Tensor], x: &Tensor) -> Result<Tensor> {
    let mut xs = x.clone();
    for (i, (&(_, _, _, p, h), w)) in layers.iter().zip(weights).enumerate() {
        if xs.dim(2)? != h {
            xs = xs.avg_pool2d(2)?;
        }
        if xs.dim(1)? + 1 == w.dim(1)? {
            let (b, _, hh, ww) = xs.dims4()?;
            xs = Tensor::cat(
                &[&xs, &Tensor::full(1e-4f32, (b, 1, hh, ww), xs.device())?],
                1,
            )?;
        }
        let y = conv2d(&xs, w, p)?;
        xs = if i + 1 == layers.len() {
            leaky_relu(&y)?
        } else {
            instance_norm_leaky_relu(&y)?
        };
    }
    Ok(xs)
}

fn net_table(batch_one_only: bool) -> Result<()> {
    let threads = rayon::current_num_threads() as f64;
    println!("\n## backbone images/s (conv + fused IN/LReLU + pooling)");
    println!("| net | batch | ms per batch | images/s | GFLOP/s | CPU s per image | images/s on {threads} idle cores (CPU-time estimate) |");
    println!("|---|---|---|---|---|---|---|");
    for (name, layers, batches) in [("official", &OFFICIAL, [1, 16]), ("small", &SMALL, [1, 8])] {
        let weights: Vec<Tensor> = layers
            .iter()
            .map(|&(ci, co, k, _, _)| randn(&[co, ci, k, k]))
            .collect::<Result<_>>()?;
        let flops = 2. * layers.iter().map(macs).sum::<f64>();
        for batch in batches.into_iter().filter(|&b| b == 1 || !batch_one_only) {
            let x = randn(&[batch, 3, 64, 64])?;
            let (t, cpu) = race_cpu(
                reps_for(flops * batch as f64, 3.),
                &mut [&mut || sync(&backbone(layers, &weights, &x)?)],
            )?[0];
            let b = batch as f64;
            println!(
                "| {name} | {batch} | {:.1} | {:.1} | {:.0} | {:.3} | {:.1} |",
                t * 1e3,
                b / t,
                flops * b / t / 1e9,
                cpu / b,
                threads * b / cpu
            );
        }
    }
    Ok(())
}

/// Per layer (the stem excepted), CPU seconds (all threads, schedstat) of the conv as `Auto` runs it, of
/// the direct kernel, of Winograd F(2x2, 3x3) (3x3 layers), and of one matmul of the same
/// FLOPs: robust to a loaded host.
fn cpu_table(title: &str, layers: &[Layer], batch: usize) -> Result<()> {
    println!("\n## {title}, batch {batch}: CPU ms (GFLOP per CPU s)");
    println!("| layer | conv (auto) | direct | winograd | matmul | auto/matmul | winograd/auto |");
    println!("|---|---|---|---|---|---|---|");
    let (mut tc, mut tf, mut tw, mut tm) = (0., 0., 0., 0.);
    for l @ &(ci, co, k, p, h) in &layers[1..] {
        let flops = 2. * macs(l) * batch as f64;
        let x = randn(&[batch, ci, h, h])?;
        let w = randn(&[co, ci, k, k])?;
        let o = h + 2 * p + 1 - k;
        let a = randn(&[co, ci * k * k])?;
        let b = randn(&[ci * k * k, batch * o * o])?;
        let wino = (k == 3).then(|| Winograd3x3::new(&w)).transpose()?;
        let t = race_cpu(
            reps_for(flops, 0.5),
            &mut [
                &mut || sync(&conv2d(&x, &w, p)?),
                &mut || sync(&conv2d_with_algo(&x, &w, p, Conv2dAlgo::Direct)?),
                &mut || match &wino {
                    Some(wino) => sync(&wino.forward(&x)?),
                    None => sync(&conv2d(&x, &w, p)?),
                },
                &mut || sync(&a.matmul(&b)?),
            ],
        )?;
        // GFLOP per CPU second of the direct algorithm's FLOPs, whatever algorithm ran.
        let g = |s: f64| flops / s / 1e9;
        println!(
            "| {ci}->{co} {k}x{k} @{h} | {:.1} ({:.0}) | {:.1} ({:.0}) | {:.1} ({:.0}) | {:.1} ({:.0}) | {:.2} | {:.2} |",
            t[0].1 * 1e3,
            g(t[0].1),
            t[1].1 * 1e3,
            g(t[1].1),
            t[2].1 * 1e3,
            g(t[2].1),
            t[3].1 * 1e3,
            g(t[3].1),
            t[0].1 / t[3].1,
            t[2].1 / t[0].1,
        );
        tc += t[0].1;
        tf += t[1].1;
        tw += t[2].1;
        tm += t[3].1;
    }
    println!(
        "| all | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} |",
        tc * 1e3,
        tf * 1e3,
        tw * 1e3,
        tm * 1e3,
        tc / tm,
        tw / tc
    );
    Ok(())
}

fn main() -> Result<()> {
    support::keep_freed_memory();
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let run = |s: &str| {
        (args.is_empty() && !["net1", "wgrad-official"].contains(&s)) || args.iter().any(|a| a == s)
    };
    println!("rayon threads: {}", rayon::current_num_threads());
    let big = randn(&[2048, 2048])?;
    let t = race(5, &mut [&mut || sync(&big.matmul(&big)?)])?[0];
    println!(
        "reference: candle matmul 2048^3 {:.0} GFLOP/s",
        2. * 2048f64.powi(3) / t / 1e9
    );
    if run("gemm") {
        gemm_table()?;
    }
    if run("layers") {
        layer_table("official V", &OFFICIAL, 1, 1.)?;
        layer_table("small V", &SMALL, 1, 0.5)?;
        layer_table("small V", &SMALL, 8, 0.5)?;
    }
    if run("algo") {
        algo_table("official V", &OFFICIAL, 1, 0.5)?;
        algo_table("small V", &SMALL, 1, 0.3)?;
        algo_table("small V", &SMALL, 8, 0.3)?;
        algo_table("official V", &OFFICIAL[3..], 16, 0.5)?;
    }
    if run("batch16") {
        layer_table("official V", &OFFICIAL, 16, 1.)?;
    }
    if run("train") {
        train_table("small V", &SMALL, 8)?;
        train_table("small S, 3D convs as stacked 2D", &SMALL_S3D, 8 * 16)?;
    }
    if run("train-mini16") {
        train_table("mini-16 V", &MINI16, 8)?;
        train_table("mini-16 V", &MINI16, 4)?;
    }
    if run("wgrad") {
        wgrad_table("small V", &SMALL, 9)?;
    }
    if run("wgrad-official") {
        wgrad_table("official V", &OFFICIAL, 5)?;
    }
    if run("backward") {
        backward_table()?;
    }
    if run("fused") {
        fused_table()?;
    }
    if run("cpu") {
        cpu_table("official V", &OFFICIAL, 1)?;
        cpu_table("official V", &OFFICIAL, 16)?;
        cpu_table("small V", &SMALL, 1)?;
        cpu_table("small V", &SMALL, 16)?;
    }
    if run("net") || run("net1") {
        net_table(!run("net"))?;
    }
    Ok(())
}
