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
//! The `ssv-infer` binary (`src/main.rs`) is a thin command line over this library.
//!
//! An application should set `RAYON_NUM_THREADS` (or call
//! [`threads::pin_rayon_thread_count`] first thing in `main`): without it candle re-reads
//! `/proc/cpuinfo` on every matrix product, about 40 us each, a few per prediction.

#[cfg(feature = "mimalloc")]
pub mod allocator;
pub mod bench;
pub mod error;
pub mod info;
pub mod inputs;
pub mod macs;
pub mod output;
pub mod overlay;
pub mod pipeline;
pub mod predictor;
pub mod preprocess;
pub mod threads;

pub use error::{ImageErrorKind, InferError};
pub use predictor::{AngleOutputs, HeadOutputs, Prediction, Predictor};
pub use ssv_core::Viewpoint;
