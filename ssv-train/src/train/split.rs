//! Data parallelism inside one training step: the batch split into parts, each part's losses
//! and gradients computed on a core of its own, the gradients summed in rank order.
//!
//! Every loss of the step is a mean of per-image terms, so part `p` of `n_p` rows weights its
//! losses by `n_p / B` and the parts' gradients add up to the unsplit batch's. The minibatch
//! stddev channel, which couples the batch, is summed across the parts by
//! [`ssv_core::collective`]. Each part runs on a one-thread rayon pool, so the kernels inside it
//! run serially and the parts do not compete for one pool.

use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use candle_core::backprop::GradStore;
use candle_nn::VarMap;
use ssv_core::collective::{self, Group};

use crate::error::{Result, TrainError};

/// One-thread pools, one per part ([`ssv_core::double_backward::part_pools`]).
pub(crate) struct Split {
    pools: &'static [rayon::ThreadPool],
}

impl Split {
    pub fn new(parts: usize) -> Result<Self> {
        let all = ssv_core::double_backward::part_pools()?;
        if parts > all.len() {
            return Err(TrainError::Config(format!(
                "{parts} parts: at most {} (one per core, or 8)",
                all.len()
            )));
        }
        Ok(Self {
            pools: &all[..parts],
        })
    }

    pub fn parts(&self) -> usize {
        self.pools.len()
    }

    /// `f(rank)` for ranks `0..parts` (at most [`Self::parts`]), each on its own pool as a
    /// member of one [`Group`]. A part that fails releases the others; the error returned is
    /// the first part's to fail, not the others' "another part failed".
    pub fn run<R: Send>(
        &self,
        parts: usize,
        f: impl Fn(usize) -> Result<R> + Sync,
    ) -> Result<Vec<R>> {
        // Every split shares the process's part pools: two at once could each hold a pool the
        // other's parts wait for.
        static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());
        let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
        let parts = parts.clamp(1, self.parts());
        let group = Group::new(parts);
        let first_failure = AtomicUsize::new(usize::MAX);
        let results: Vec<Result<R>> = std::thread::scope(|s| {
            let handles: Vec<_> = self.pools[..parts]
                .iter()
                .enumerate()
                .map(|(rank, pool)| {
                    let (group, f, first_failure) = (&group, &f, &first_failure);
                    s.spawn(move || {
                        pool.install(|| {
                            // Releases the others if this part panics, before unwinding further.
                            let guard = AbortOnDrop(group);
                            let result = collective::as_member(group.member(rank), || f(rank));
                            std::mem::forget(guard);
                            if result.is_err() {
                                let _ = first_failure.compare_exchange(
                                    usize::MAX,
                                    rank,
                                    Ordering::SeqCst,
                                    Ordering::SeqCst,
                                );
                                group.abort();
                            }
                            result
                        })
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                .collect()
        });
        let failed = first_failure.load(Ordering::SeqCst);
        let mut ok = Vec::with_capacity(parts);
        let mut first_error = None;
        for (rank, result) in results.into_iter().enumerate() {
            match result {
                Ok(r) => ok.push(r),
                Err(e) if rank == failed => return Err(e),
                Err(e) => first_error = first_error.or(Some(e)),
            }
        }
        match first_error {
            Some(e) => Err(e),
            None => Ok(ok),
        }
    }
}

struct AbortOnDrop<'a>(&'a Group);

impl Drop for AbortOnDrop<'_> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// `n` items in `parts` contiguous ranges whose lengths differ by at most one (the first ones
/// longer); never an empty range, so fewer ranges when `n < parts`.
pub(crate) fn ranges(n: usize, parts: usize) -> Vec<Range<usize>> {
    even_ranges(n, parts.clamp(1, n.max(1)))
}

/// `n` items in exactly `parts` contiguous ranges whose lengths differ by at most one (the
/// first ones longer), empty ones last when `n < parts`.
pub(crate) fn even_ranges(n: usize, parts: usize) -> Vec<Range<usize>> {
    let (base, extra) = (n / parts.max(1), n % parts.max(1));
    let mut start = 0;
    (0..parts)
        .map(|p| {
            let len = base + usize::from(p < extra);
            let range = start..start + len;
            start += len;
            range
        })
        .collect()
}

/// The sum of the parts' gradients of `vars`, detached (a part's gradients may carry their
/// graph: its thread keeps the graphs of gradients, which the optimiser must not chain).
pub(crate) fn sum_gradients(stores: &[GradStore], vars: &VarMap) -> Result<GradStore> {
    let mut sum = GradStore::default();
    let data = vars.data().lock().expect("VarMap lock poisoned");
    for var in data.values() {
        let mut total: Option<candle_core::Tensor> = None;
        for store in stores {
            if let Some(g) = store.get(var.as_tensor()) {
                let g = g.detach();
                total = Some(match total {
                    None => g,
                    Some(t) => (t + g)?,
                });
            }
        }
        if let Some(total) = total {
            sum.insert(var.as_tensor(), total);
        }
    }
    Ok(sum)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_cover_every_item_once() {
        for n in 1..12 {
            for parts in 1..6 {
                let r = ranges(n, parts);
                assert_eq!(r.len(), parts.min(n));
                assert_eq!(r[0].start, 0);
                assert_eq!(r.last().unwrap().end, n);
                for w in r.windows(2) {
                    assert_eq!(w[0].end, w[1].start);
                }
                let lens: Vec<usize> = r.iter().map(|r| r.len()).collect();
                assert!(lens.iter().max().unwrap() - lens.iter().min().unwrap() <= 1);
                assert!(lens.iter().all(|&l| l > 0));
            }
        }
    }

    #[test]
    fn even_ranges_give_every_part_a_range() {
        assert_eq!(even_ranges(3, 2), vec![0..2, 2..3]);
        assert_eq!(even_ranges(2, 4), vec![0..1, 1..2, 2..2, 2..2]);
        assert_eq!(even_ranges(0, 2), vec![0..0, 0..0]);
    }

    #[test]
    fn the_first_failure_is_the_error() {
        let split = Split::new(3).unwrap();
        let err = split
            .run(3, |rank| {
                if rank == 2 {
                    return Err(TrainError::Config("part 2 failed first".into()));
                }
                let x = candle_core::Tensor::new(&[1f32], &candle_core::Device::Cpu)?;
                collective::current().unwrap().all_reduce_sum(&x)?;
                Ok(())
            })
            .unwrap_err();
        assert!(err.to_string().contains("part 2 failed first"), "{err}");
    }

    #[test]
    fn each_part_runs_on_one_thread_of_its_own() {
        let split = Split::new(2).unwrap();
        let seen = split
            .run(2, |_| {
                Ok((
                    rayon::current_num_threads(),
                    std::thread::current().name().map(String::from),
                ))
            })
            .unwrap();
        assert_eq!(seen[0], (1, Some("ssv-part-0".into())));
        assert_eq!(seen[1], (1, Some("ssv-part-1".into())));
    }
}
