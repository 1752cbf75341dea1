//! Workspace-level tests that run no binary live in `tests/`; this crate has no library code.
