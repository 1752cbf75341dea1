//! Errors of the predictor library: every one names the file it is about.

use std::fmt;
use std::path::PathBuf;

use ssv_core::CheckpointError;

/// Why an image could not be read.
///
/// ```
/// use ssv_infer::{preprocess::load_image, ImageErrorKind, InferError};
/// let err = load_image("Cargo.toml").unwrap_err();
/// assert!(matches!(err, InferError::Image { kind: ImageErrorKind::NotAnImage, .. }));
/// assert_eq!(ImageErrorKind::NotAnImage.to_string(), "not an image");
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageErrorKind {
    /// The file could not be opened or read.
    Io,
    /// The content matches no image format (e.g. a text file named `.jpg`).
    NotAnImage,
    /// A recognised format, or a feature of one, that this build cannot decode.
    Unsupported,
    /// The header or the data is damaged, or the file ends early.
    Corrupt,
    /// Over the size limits of [`crate::preprocess::limits`] (a decompression bomb, or just huge).
    TooLarge,
}

impl fmt::Display for ImageErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Io => "cannot read",
            Self::NotAnImage => "not an image",
            Self::Unsupported => "unsupported image",
            Self::Corrupt => "corrupt or truncated image",
            Self::TooLarge => "image too large",
        })
    }
}

/// Every error of the library's public functions. Each names what it is about: the file when
/// there is one, else the input.
///
/// ```
/// use ssv_infer::{InferError, Predictor};
/// match Predictor::load("no-such-model.safetensors") {
///     Err(InferError::Checkpoint(e)) => assert!(e.to_string().contains("no-such-model")),
///     other => panic!("{other:?}"),
/// }
/// let predictor = Predictor::load("assets/heads-mini.safetensors").unwrap();
/// let err = predictor.predict_rgb8(&[0; 5], 2, 2).unwrap_err();
/// assert!(matches!(err, InferError::Input(_)), "{err}");
/// ```
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    /// The checkpoint could not be read or does not match its config (the error names the file).
    /// (Boxed: it is large, and image errors are the common case.)
    #[error(transparent)]
    Checkpoint(Box<CheckpointError>),
    /// The checkpoint was read but V could not be built from it.
    #[error("{path}: cannot build the viewpoint network")]
    Model {
        path: PathBuf,
        source: candle_core::Error,
    },
    #[error("{path}: {kind}: {detail}")]
    Image {
        path: PathBuf,
        kind: ImageErrorKind,
        detail: String,
    },
    /// A checkpoint in memory holds no viewpoint network that can be built.
    #[error("cannot build the viewpoint network: {0}")]
    Network(candle_core::Error),
    /// The image was read but V failed on it (or on its batch).
    #[error("{path}: prediction failed: {detail}")]
    Prediction { path: PathBuf, detail: String },
    /// An in-memory image, buffer or tensor that V cannot take: the wrong size or shape.
    #[error("invalid input: {0}")]
    Input(String),
    /// A file could not be written (an exported model).
    #[error("{path}: cannot write")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    /// V failed on an in-memory image or batch.
    #[error("prediction failed: {0}")]
    Inference(candle_core::Error),
}

impl From<candle_core::Error> for InferError {
    fn from(e: candle_core::Error) -> Self {
        Self::Inference(e)
    }
}

impl From<CheckpointError> for InferError {
    fn from(e: CheckpointError) -> Self {
        Self::Checkpoint(Box::new(e))
    }
}

impl InferError {
    pub(crate) fn image(
        path: impl Into<PathBuf>,
        kind: ImageErrorKind,
        detail: impl fmt::Display,
    ) -> Self {
        Self::Image {
            path: path.into(),
            kind,
            detail: detail.to_string(),
        }
    }

    pub(crate) fn prediction(path: impl Into<PathBuf>, detail: impl fmt::Display) -> Self {
        Self::Prediction {
            path: path.into(),
            detail: detail.to_string(),
        }
    }
}

/// `error` and its causes as one line, `message: cause: ...` (what anyhow's `{:#}` prints).
/// The errors of these crates leave their source out of their own message, so each cause
/// appears once.
///
/// ```
/// use ssv_infer::error::error_chain;
///
/// let err = ssv_infer::Predictor::load("missing.safetensors").unwrap_err();
/// let line = error_chain(&err);
/// assert!(line.starts_with("missing.safetensors: cannot read the checkpoint: "), "{line}");
/// ```
pub fn error_chain(error: &(dyn std::error::Error + 'static)) -> String {
    let mut line = error.to_string();
    let mut cause = error.source();
    while let Some(e) = cause {
        line.push_str(": ");
        line.push_str(&e.to_string());
        cause = e.source();
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every error of the library whose `source()` is set leaves it out of its own message.
    #[test]
    fn messages_do_not_repeat_their_source() {
        let io = || std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let errors: Vec<Box<dyn std::error::Error>> = vec![
            Box::new(InferError::Model {
                path: "m.safetensors".into(),
                source: candle_core::Error::Msg("bad shape".into()),
            }),
            Box::new(InferError::from(CheckpointError::Io {
                path: "m.safetensors".into(),
                source: io(),
            })),
            Box::new(CheckpointError::Write {
                path: "m.safetensors".into(),
                source: io(),
            }),
        ];
        for e in &errors {
            let source = e.source().expect("a source").to_string();
            assert!(!e.to_string().contains(&source), "{e} repeats {source}");
        }
    }

    #[test]
    fn the_chain_names_each_cause_once() {
        let err = InferError::from(CheckpointError::Io {
            path: "m.safetensors".into(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        });
        assert_eq!(
            error_chain(&err),
            "m.safetensors: cannot read the checkpoint: no such file"
        );
    }
}
