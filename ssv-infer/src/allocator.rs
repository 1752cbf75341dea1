//! mimalloc set-up for the binaries (`ssv-infer`, `ssv-train`), which declare
//! `#[global_allocator] static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;` and call
//! [`keep_freed_memory`] first thing in `main`.
//!
//! glibc's allocator hands large tensor buffers back to the kernel on every free (above 32 MiB
//! no `mallopt` threshold can stop it: im2col buffers are that big), and touching them again
//! costs page faults; mimalloc keeps them. Measured on this project's 2-core machine, shared, with
//! `ssv-infer --threads 1 bench --preset small --batch-size 8 --seconds 1`, 10 alternating runs
//! of each build, medians (CPU s = the process's CPU time over the batches it ran; --threads 1
//! keeps rayon's idle spinning out of it):
//!   glibc               227.4 ms/batch, 0.240 CPU s/batch (0.016 system), 41790 minor faults
//!   mimalloc as shipped 235.9 ms/batch, 0.284 CPU s/batch (0.046 system),  3780 minor faults
//!   mimalloc, no purge  226.9 ms/batch, 0.231 CPU s/batch (0.006 system),   338 minor faults
//! With candle's own (slow) conv the faults are a few percent of the time; the faster the
//! convolutions get, the larger their share. mimalloc's delayed purging of freed memory costs
//! more system time than it saves, so it is switched off.
use libmimalloc_sys::{mi_option_set, mi_option_t};

/// `mi_option_purge_delay`: its position in mimalloc's `mi_option_e` (`mimalloc.h`), which
/// the bindings do not name. The test below checks it by its distinctive default (1000 ms
/// in mimalloc v3's `options.c`).
const PURGE_DELAY: mi_option_t = 15;

/// Freed memory stays with the process for reuse instead of going back to the OS.
pub fn keep_freed_memory() {
    // SAFETY: mimalloc's options are plain integers; setting one is not thread-safe, and
    // this runs first thing in `main`, before any other thread exists.
    unsafe { mi_option_set(PURGE_DELAY, -1) }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_purge_delay_option_has_its_documented_default() {
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            // SAFETY: reads an integer option.
            let delay = unsafe { libmimalloc_sys::mi_option_get(super::PURGE_DELAY) };
            assert_eq!(delay, 1000, "mimalloc's option order changed");
        }
    }
}
