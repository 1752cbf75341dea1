//! Thread-count set-up for the binaries (`ssv-infer`, `ssv-train`), called first thing in
//! `main`.
//!
//! candle asks for its thread count on every matrix product (`candle_core::utils::
//! get_num_threads`). Without `RAYON_NUM_THREADS` it counts the physical cores anew each time,
//! by reading `/proc/cpuinfo`, on the calling thread while the pool waits: a cost a training
//! iteration notices (docs/performance.md, "Threads"). candle has no other way to be told the
//! count. The number of threads that run is rayon's: the global pool, or the pool a caller
//! installs (`rayon::ThreadPool::install`).

use std::ffi::OsString;

/// The `RAYON_NUM_THREADS` to set given its current value: none if the user chose one, else
/// rayon's own default, the available parallelism, so that the pool is the size it would have
/// been.
///
/// ```
/// use ssv_infer::threads::rayon_thread_count;
/// assert_eq!(rayon_thread_count(Some("3".into())), None);
/// assert!(rayon_thread_count(None).unwrap().parse::<usize>().unwrap() >= 1);
/// ```
pub fn rayon_thread_count(current: Option<OsString>) -> Option<String> {
    match current {
        Some(_) => None,
        None => Some(
            std::thread::available_parallelism()
                .map_or(1, |n| n.get())
                .to_string(),
        ),
    }
}

/// Sets `RAYON_NUM_THREADS` as [`rayon_thread_count`] says. Call it before any other thread
/// exists: it changes the environment.
///
/// ```
/// ssv_infer::threads::pin_rayon_thread_count();
/// assert!(std::env::var("RAYON_NUM_THREADS").is_ok());
/// ```
pub fn pin_rayon_thread_count() {
    if let Some(n) = rayon_thread_count(std::env::var_os("RAYON_NUM_THREADS")) {
        std::env::set_var("RAYON_NUM_THREADS", n);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chosen_count_is_kept_and_an_unset_one_is_rayons_default() {
        assert_eq!(rayon_thread_count(Some("3".into())), None);
        let default = std::thread::available_parallelism().unwrap().get();
        assert_eq!(rayon_thread_count(None), Some(default.to_string()));
        // rayon's global pool, started without the variable in this test binary, has that size.
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            assert_eq!(rayon::current_num_threads(), default);
        }
    }
}
