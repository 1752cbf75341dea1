//! Keeping a rayon pool's threads awake through a pass of many short parallel ops.
//!
//! A worker that finds no work spins briefly, then sleeps until new work wakes it. V's
//! inference pass at batch 1 is dozens of ops of about a hundred microseconds each, and at
//! the end of each op the thread that finishes its share first falls asleep; the wake-ups
//! then cost about a quarter of the pass on two threads (docs/performance.md).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Until the returned guard drops, every other thread of the scope's pool runs a job that
/// takes the pool's pending work as it appears and spins between jobs, instead of sleeping.
/// The spinning threads run any of the pool's work, so nothing waits on them.
pub fn keep_pool_awake<'scope>(scope: &rayon::Scope<'scope>) -> Awake {
    let done = Arc::new(AtomicBool::new(false));
    let origin = rayon::current_thread_index();
    if rayon::current_num_threads() > 1 {
        let flag = Arc::clone(&done);
        scope.spawn_broadcast(move |_, ctx| {
            // The thread running the pass, should it pick up its own copy, must not spin
            // on itself.
            if Some(ctx.index()) == origin {
                return;
            }
            while !flag.load(Ordering::Acquire) {
                if rayon::yield_now() != Some(rayon::Yield::Executed) {
                    std::hint::spin_loop();
                }
            }
        });
    }
    Awake(done)
}

/// Lets the threads of [`keep_pool_awake`] go back to sleeping when dropped, also when the
/// pass fails or panics.
#[must_use = "the pool's threads spin until this is dropped"]
pub struct Awake(Arc<AtomicBool>);

impl Drop for Awake {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn the_pass_runs_its_parallel_work_and_the_scope_ends() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let threads_used = pool.install(|| {
            rayon::scope(|s| {
                let _awake = keep_pool_awake(s);
                let seen = std::sync::Mutex::new(std::collections::BTreeSet::new());
                let sum: usize = (0..200_000usize)
                    .into_par_iter()
                    .with_min_len(1000)
                    .map(|i| {
                        seen.lock().unwrap().insert(rayon::current_thread_index());
                        i
                    })
                    .sum();
                assert_eq!(sum, 200_000 * 199_999 / 2);
                let n = seen.lock().unwrap().len();
                n
            })
        });
        assert!(
            threads_used >= 2,
            "the awake threads take shares of the work"
        );
    }

    #[test]
    fn a_failing_pass_releases_the_threads() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let finished = AtomicUsize::new(0);
        let result = pool.install(|| {
            rayon::scope(|s| {
                let _awake = keep_pool_awake(s);
                finished.fetch_add(1, Ordering::SeqCst);
                Err::<(), _>("failed")
            })
        });
        assert_eq!(
            (result, finished.load(Ordering::SeqCst)),
            (Err("failed"), 1)
        );
    }

    #[test]
    fn nested_and_concurrent_passes_finish() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let total: u64 = pool.install(|| {
            (0..8u64)
                .into_par_iter()
                .map(|k| {
                    rayon::scope(|s| {
                        let _awake = keep_pool_awake(s);
                        (0..10_000u64).into_par_iter().map(|i| i * k).sum::<u64>()
                    })
                })
                .sum()
        });
        assert_eq!(total, (0..8).sum::<u64>() * (10_000 * 9_999 / 2));
    }
}
