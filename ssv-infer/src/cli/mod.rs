//! What the `ssv-infer` binary adds to the library: its output records, the overlays, the
//! checkpoint summary of `info`, the benchmark, and the allocator set-up that the binaries of
//! the workspace share. Built with the default `cli` feature; an application that embeds the
//! predictor leaves it out (`default-features = false`) and with it clap, indicatif, anyhow and
//! mimalloc.

#[cfg(feature = "mimalloc")]
pub mod allocator;
pub mod bench;
pub mod boxes;
pub mod help;
pub mod info;
pub mod output;
pub mod overlay;
pub mod resume;
