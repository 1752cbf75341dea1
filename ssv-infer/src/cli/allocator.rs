//! mimalloc set-up for the binaries (`ssv-infer`, `ssv-train`), which declare
//! `#[global_allocator] static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;` and call
//! [`keep_freed_memory`] first thing in `main`.
//!
//! glibc's allocator hands large tensor buffers back to the kernel on every free, and touching
//! them again costs page faults; mimalloc keeps them. Its delayed purging of freed memory costs
//! more system time than it saves, so it is switched off (docs/performance.md, "Memory").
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
