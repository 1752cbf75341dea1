//! Scoped thread-local switches: how the kernels learn, for one backward pass on one thread,
//! what that pass's gradients will be used for.

use std::cell::Cell;
use std::thread::LocalKey;

/// Runs `f` with the thread-local `flag` set, restoring its previous value afterwards (also
/// on a panic), so that such scopes nest.
pub(crate) fn with_flag_set<R>(flag: &'static LocalKey<Cell<bool>>, f: impl FnOnce() -> R) -> R {
    struct Reset(&'static LocalKey<Cell<bool>>, bool);
    impl Drop for Reset {
        fn drop(&mut self) {
            self.0.with(|d| d.set(self.1));
        }
    }
    let _reset = Reset(flag, flag.with(|d| d.replace(true)));
    f()
}
