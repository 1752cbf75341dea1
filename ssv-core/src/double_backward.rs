//! Gradients of gradients, behind one door. The gradient penalties of the adversarial game
//! (WGAN-GP's and R1) differentiate `grad_x c(x)` once more with respect to V's weights. Three
//! things must line up for that to be exact, and this module lines them up:
//!
//! - candle drops the graph of every gradient it computes unless `CANDLE_GRAD_DO_NOT_DETACH`
//!   is set, and each thread reads the variable once, at its first backward pass. [`enable`]
//!   sets it and checks on a fresh thread that a second derivative comes out right.
//! - The fused instance-norm kernels' backward is not differentiable; inside
//!   [`differentiable`] it is built from composed candle ops instead.
//! - [`input_gradient`] skips the convolutions' weight gradients, which an inner backward
//!   whose only use is the input's gradient does not need.
//!
//! Every inner backward runs on a thread of its own, started after the variable is set, so it
//! keeps its graph whatever the calling thread latched. The calling thread's own backward
//! passes (the parameter gradients) never need theirs: [`enable`] latches it to drop them,
//! which keeps a training step's peak memory far lower (docs/performance.md, "Memory").

use std::sync::OnceLock;

use candle_core::{bail, Result, Tensor, Var};

use crate::kernels::{fused, partials};

/// The environment variable candle reads, per thread, to keep the graph of gradients.
const KEEP_GRAPH: &str = "CANDLE_GRAD_DO_NOT_DETACH";

fn keep_graph_is_set() -> bool {
    std::env::var(KEEP_GRAPH).is_ok_and(|v| !v.is_empty() && v != "0")
}

/// Sets up gradients of gradients for this process and checks them, once; later calls return
/// the first call's outcome. [`differentiable`] and [`input_gradient`] call it themselves, and
/// `ssv_train::Trainer::new` calls it before any backward pass.
///
/// If the process has not asked candle to keep gradients' graphs, the calling thread is first
/// latched to drop them (its backward passes then keep no graph of themselves, which is what
/// parameter gradients want), and the variable is set for the threads started afterwards.
/// The variable is set with [`std::env::set_var`]: call this before starting threads that read
/// the environment through the C library.
///
/// Errors if a second derivative computed on a fresh thread is wrong, that is if this version
/// of candle no longer keeps the graph of gradients as asked.
pub fn enable() -> Result<()> {
    static OUTCOME: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    let outcome = OUTCOME.get_or_init(|| {
        let keep = keep_graph_is_set();
        if !keep {
            drop_graphs_on_this_thread().map_err(|e| e.to_string())?;
        }
        // Before the variable is set, so that their threads latch what this one did.
        let pools = start_part_pools().map_err(|e| e.to_string())?;
        let _ = PART_POOLS.set(pools);
        if !keep {
            std::env::set_var(KEEP_GRAPH, "1");
        }
        check_second_derivative().map_err(|e| e.to_string())
    });
    match outcome {
        Ok(()) => Ok(()),
        Err(reason) => bail!("gradients of gradients are unavailable: {reason}"),
    }
}

static PART_POOLS: OnceLock<Vec<rayon::ThreadPool>> = OnceLock::new();

/// One-thread rayon pools, as many as the machine has cores (at least 8), whose threads drop the graphs of
/// their gradients as the thread that first called [`enable`] does: the parts of a batch split
/// over cores compute their parameter gradients there (`ssv_train`'s `Trainer::set_parts`).
/// A thread latches candle's choice at its first backward pass, and only threads started
/// before [`enable`] sets the variable can latch "drop", so [`enable`] starts them. Keeping
/// the graphs instead would hold every intermediate gradient to the end of each backward pass,
/// three to four times a step's memory.
pub fn part_pools() -> Result<&'static [rayon::ThreadPool]> {
    enable()?;
    match PART_POOLS.get() {
        Some(pools) => Ok(pools),
        None => bail!("the part pools were not started"),
    }
}

/// Starts [`part_pools`]' pools and waits until each thread has latched.
fn start_part_pools() -> Result<Vec<rayon::ThreadPool>> {
    let cores = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .max(8);
    let (latched, wait) = std::sync::mpsc::channel::<std::result::Result<(), String>>();
    let pools = (0..cores)
        .map(|rank| {
            let latched = latched.clone();
            rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .thread_name(move |_| format!("ssv-part-{rank}"))
                .start_handler(move |_| {
                    let _ = latched.send(drop_graphs_on_this_thread().map_err(|e| e.to_string()));
                })
                .build()
                .map_err(candle_core::Error::wrap)
        })
        .collect::<Result<Vec<_>>>()?;
    for _ in 0..cores {
        match wait.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => bail!("a part thread could not latch: {e}"),
            Err(e) => bail!("a part thread did not start: {e}"),
        }
    }
    Ok(pools)
}

/// Runs `f` on a fresh thread whose backward passes keep their graph and on which the fused
/// ops' gradients are differentiable, and returns its result: the inner backward of a
/// gradient penalty, whose gradients are differentiated again on the calling thread.
///
/// Inside a rayon pool of its own (a part of a split batch runs on a one-thread pool), the
/// fresh thread gets a pool of that size, so that the inner backward stays on the part's cores.
pub fn differentiable<R: Send>(f: impl FnOnce() -> Result<R> + Send) -> Result<R> {
    enable()?;
    if rayon::current_thread_index().is_some() {
        // A pool's new worker is a fresh thread: it reads the variable as `enable` left it.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(rayon::current_num_threads())
            .build()
            .map_err(candle_core::Error::wrap)?;
        return pool.install(|| fused::with_differentiable_gradients(f));
    }
    std::thread::scope(|s| {
        s.spawn(|| fused::with_differentiable_gradients(f))
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
    })
}

/// The gradient of `loss` with respect to `input`, keeping its own graph so that it can be
/// differentiated again (a gradient penalty's `grad_x c`). The convolutions skip their weight
/// gradients in this backward, a third of its convolution work; the input's is exact.
pub fn input_gradient(loss: &Tensor, input: &Tensor) -> Result<Tensor> {
    let grads = differentiable(|| partials::with_input_gradients_only(|| loss.backward()))?;
    match grads.get(input) {
        Some(grad) => Ok(grad.clone()),
        None => bail!("the loss does not depend on the input"),
    }
}

/// Latches candle's graph-dropping backward on the calling thread (a no-op on a thread that
/// already ran a backward pass).
fn drop_graphs_on_this_thread() -> Result<()> {
    let x = Var::new(&[1f32], &candle_core::Device::Cpu)?;
    x.as_tensor().sqr()?.sum_all()?.backward()?;
    Ok(())
}

/// `d/dx (d/dx x^4) = 12 x^2` at `x = 2` on a fresh thread, through a chain of two ops: a
/// backward that drops the graph of the inner gradient at the middle node gives 16, not 48.
fn check_second_derivative() -> Result<()> {
    let x = Var::new(&[2f64], &candle_core::Device::Cpu)?;
    let first = std::thread::scope(|s| {
        s.spawn(|| -> Result<Tensor> {
            let grads = x.as_tensor().sqr()?.sqr()?.sum_all()?.backward()?;
            match grads.get(x.as_tensor()) {
                Some(g) => Ok(g.clone()),
                None => bail!("no first derivative"),
            }
        })
        .join()
        .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
    })?;
    let second = match first.sum_all()?.backward()?.get(x.as_tensor()) {
        Some(g) => g.to_vec1::<f64>()?[0],
        None => 0.0,
    };
    if (second - 48.0).abs() > 1e-9 {
        bail!(
            "candle gave {second} for a second derivative of 48 with {KEEP_GRAPH}={:?}",
            std::env::var(KEEP_GRAPH).unwrap_or_default()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// `sum(grad_x sum(w x^3)^2) = sum(9 w^2 x^4)`, whose gradient to `x` is `36 w^2 x^3` and
    /// to `w` is `18 w x^4`: the shape of a gradient penalty, by hand.
    #[test]
    fn input_gradient_can_be_differentiated_again() {
        let x = Var::new(&[1.5f64, -0.5, 2.0], &Device::Cpu).unwrap();
        let w = Var::new(&[0.3f64, 2.0, -1.0], &Device::Cpu).unwrap();
        let loss = x
            .as_tensor()
            .powf(3.0)
            .unwrap()
            .mul(w.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap();
        let g = input_gradient(&loss, x.as_tensor()).unwrap();
        assert!(g.track_op(), "the input gradient lost its graph");
        let grads = g.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let got_x = grads.get(x.as_tensor()).unwrap().to_vec1::<f64>().unwrap();
        let got_w = grads.get(w.as_tensor()).unwrap().to_vec1::<f64>().unwrap();
        for (i, (&xi, &wi)) in [1.5f64, -0.5, 2.0]
            .iter()
            .zip(&[0.3f64, 2.0, -1.0])
            .enumerate()
        {
            let (want_x, want_w) = (36.0 * wi * wi * xi.powi(3), 18.0 * wi * xi.powi(4));
            assert!(
                (got_x[i] - want_x).abs() < 1e-9,
                "x[{i}]: {} vs {want_x}",
                got_x[i]
            );
            assert!(
                (got_w[i] - want_w).abs() < 1e-9,
                "w[{i}]: {} vs {want_w}",
                got_w[i]
            );
        }
    }

    #[test]
    fn input_gradient_refuses_an_unrelated_input() {
        let x = Var::new(&[1f64], &Device::Cpu).unwrap();
        let other = Tensor::zeros(1, DType::F64, &Device::Cpu).unwrap();
        let loss = x.as_tensor().sqr().unwrap().sum_all().unwrap();
        let err = input_gradient(&loss, &other).unwrap_err().to_string();
        assert!(err.contains("does not depend on the input"), "{err}");
    }
}
