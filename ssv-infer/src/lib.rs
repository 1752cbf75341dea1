//! # ssv-infer
//!
//! Viewpoint prediction with a trained SSV viewpoint network V (paper Sec. 3 and 5;
//! docs/method.md): decode any image, crop and resize it the way V was trained, run V's
//! batch-invariant inference graph, decode its heads into Euler angles and apply the
//! checkpoint's calibration (docs/method.md, "Evaluation").
//!
//! ```no_run
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! use ssv_infer::{preprocess::load_image, Predictor};
//! let predictor = Predictor::load("face.safetensors")?;
//! let image = load_image("photo.jpg")?;
//! let [azimuth, elevation, tilt] = predictor.predict(&image)?.viewpoint().to_deg();
//! println!("{azimuth:.1} {elevation:.1} {tilt:.1}");
//! # Ok(()) }
//! ```
//!
//! Every public function returns [`InferError`], which names the file (or the input) it is
//! about. [`Predictor`] is `Send + Sync`: load it once and share it between threads.
//!
//! The `ssv-infer` binary (`src/main.rs`) is a thin command line over this library, built from
//! the `cli` module of the default `cli` feature. An application that embeds the predictor
//! depends on `ssv-infer` with `default-features = false`, which leaves out the command line's
//! argument parsing, progress bars and allocator; `examples/embed.rs` shows it end to end.
//!
//! An application should set `RAYON_NUM_THREADS` (or call
//! [`threads::pin_rayon_thread_count`] first thing in `main`): without it candle counts the
//! cores anew, from `/proc/cpuinfo`, on every matrix product (docs/performance.md).

/// The `ssv-infer` binary's implementation, public only for `src/main.rs` (and the `ssv-train`
/// binary's shared help checks); not part of the library's API.
#[cfg(feature = "cli")]
#[doc(hidden)]
pub mod cli;
pub mod crop;
pub mod error;
#[cfg(feature = "onnx")]
pub mod export;
pub mod inputs;
pub mod pipeline;
pub mod predictor;
pub mod preprocess;
pub mod threads;

pub use error::{ImageErrorKind, InferError};
pub use predictor::{AngleOutputs, HeadOutputs, Prediction, Predictor};
pub use ssv_core::Viewpoint;
