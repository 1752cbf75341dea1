//! Keeping a rayon pool's threads awake through a pass of many short parallel ops.
//!
//! A worker that finds no work spins briefly, then sleeps until new work wakes it. V's
//! inference pass at batch 1 is dozens of ops of about a hundred microseconds each, and at
//! the end of each op the thread that finishes its share first falls asleep; the wake-ups
//! then cost about a tenth of the pass on two threads (docs/performance.md).
//!
//! A spinning thread holds whatever lies below it on its stack until it stops, so it must
//! never wait for work buried there. Two rules keep it from that: a thread that is running a
//! pass, or spinning for one, does not spin for another (two passes on one pool would
//! otherwise each spin on top of the other, for ever); and a spinner that has found no work
//! for [`MAX_IDLE`] stops, which bounds the stall when a thread picks up a spinner inside a
//! job that the pass it spins for is waiting on. The pass's scope ends only when every
//! spinner has returned, and a spinner may first finish a job it took up (another caller's
//! work on the same pool), so concurrent callers can delay one another as rayon's own work
//! stealing does. The spinning threads keep their cores busy for the pass: on a machine
//! whose cores other processes need, they take time from them.

use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long a spinner looks for work in vain before it stops: longer than the serial gaps
/// between the ops of a pass (tens of microseconds), short enough that a spinner stacked on
/// work its pass needs holds it up only briefly.
const MAX_IDLE: Duration = Duration::from_millis(1);

thread_local! {
    /// Whether this thread is running a pass (as the thread that started it) or spinning.
    static BUSY: Cell<bool> = const { Cell::new(false) };
}

/// Until the returned guard drops, every other thread of the scope's pool runs a job that
/// takes the pool's pending work as it appears and spins between jobs, instead of sleeping.
/// Call it on the thread that runs the pass, inside the pass's scope.
pub fn keep_pool_awake<'scope>(scope: &rayon::Scope<'scope>) -> Awake {
    let done = Arc::new(AtomicBool::new(false));
    if rayon::current_num_threads() > 1 {
        let flag = Arc::clone(&done);
        scope.spawn_broadcast(move |_, _| {
            // The pass's own thread, a thread running another pass, or one already spinning.
            if BUSY.get() {
                return;
            }
            let _busy = Marked::new();
            let mut idle_since: Option<Instant> = None;
            while !flag.load(Ordering::Acquire) {
                if rayon::yield_now() == Some(rayon::Yield::Executed) {
                    idle_since = None;
                    continue;
                }
                if idle_since.get_or_insert_with(Instant::now).elapsed() > MAX_IDLE {
                    return;
                }
                std::hint::spin_loop();
            }
        });
    }
    Awake {
        done,
        _busy: Marked::new(),
    }
}

/// Lets the threads of [`keep_pool_awake`] go back to sleeping when dropped, also when the
/// pass fails or panics.
#[must_use = "the pool's threads spin until this is dropped"]
pub struct Awake {
    done: Arc<AtomicBool>,
    _busy: Marked,
}

impl Drop for Awake {
    fn drop(&mut self) {
        self.done.store(true, Ordering::Release);
    }
}

/// [`BUSY`] set on this thread while alive, then put back as it was. Not `Send`: it must
/// drop on the thread that made it.
struct Marked {
    was: bool,
    _not_send: std::marker::PhantomData<*const ()>,
}

impl Marked {
    fn new() -> Self {
        Self {
            was: BUSY.replace(true),
            _not_send: std::marker::PhantomData,
        }
    }
}

impl Drop for Marked {
    fn drop(&mut self) {
        BUSY.set(self.was);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;
    use std::sync::atomic::AtomicUsize;

    /// A pass of many short parallel ops, as V's is.
    fn pass(k: u64) -> u64 {
        rayon::scope(|s| {
            let _awake = keep_pool_awake(s);
            (0..20)
                .map(|_| {
                    (0..20_000usize)
                        .into_par_iter()
                        .with_min_len(500)
                        .map(|i| i as u64 * k)
                        .sum::<u64>()
                })
                .sum()
        })
    }

    #[test]
    fn the_pass_runs_its_parallel_work_and_the_scope_ends() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        assert_eq!(pool.install(|| pass(3)), 20 * 3 * (20_000 * 19_999 / 2));
        // The thread that ran the pass is not left marked.
        assert!(!pool.install(|| BUSY.get()));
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

    /// Passes started at once from several threads on one pool, and passes nested in
    /// another pass's parallel work: without the busy mark each pass's spinner could run on
    /// top of the other pass, and neither would finish (it hung within seconds before).
    #[test]
    fn concurrent_and_nested_passes_finish() {
        let pool = Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(2)
                .build()
                .unwrap(),
        );
        let one = 20 * (20_000 * 19_999 / 2);
        let callers: Vec<_> = (0..3u64)
            .map(|c| {
                let pool = Arc::clone(&pool);
                std::thread::spawn(move || {
                    for _ in 0..300 {
                        let (got, want) = match c {
                            0 => (
                                pool.install(|| (0..4u64).into_par_iter().map(pass).sum::<u64>()),
                                6 * one,
                            ),
                            _ => (pool.install(|| pass(c)), c * one),
                        };
                        assert_eq!(got, want, "caller {c}");
                    }
                })
            })
            .collect();
        for h in callers {
            h.join().unwrap();
        }
    }
}
