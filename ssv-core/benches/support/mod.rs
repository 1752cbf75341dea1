//! What every bench of this crate shares: the allocator of the binaries.
//!
//! The benches time kernels as `ssv-train` and `ssv-infer` run them, so they allocate through
//! mimalloc set up as those binaries set it up (`ssv_infer::cli::allocator`). Under glibc's
//! allocator each large buffer is handed back to the kernel when freed and faulted in again on
//! the next call, which made some batch-8 layers look twice as slow as they run in training.
use libmimalloc_sys::{mi_option_set, mi_option_t};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay`, as in `ssv_infer::cli::allocator` (whose test checks the index).
const PURGE_DELAY: mi_option_t = 15;

/// Freed memory stays with the process, as in the binaries. Call it first thing in `main`.
pub fn keep_freed_memory() {
    // SAFETY: mimalloc's options are plain integers; setting one is not thread-safe, and this
    // runs first thing in `main`, before any other thread exists.
    unsafe { mi_option_set(PURGE_DELAY, -1) }
}
