//! Errors of the predictor library: every one names the file it is about.

use std::fmt;
use std::path::PathBuf;

use ssv_core::CheckpointError;

/// Why an image could not be read.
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
#[derive(Debug, thiserror::Error)]
pub enum InferError {
    /// The checkpoint could not be read or does not match its config (the error names the file).
    /// (Boxed: it is large, and image errors are the common case.)
    #[error(transparent)]
    Checkpoint(Box<CheckpointError>),
    /// The checkpoint was read but V could not be built from it.
    #[error("{path}: cannot build the viewpoint network: {source}")]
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

/// `error` and its causes as one line, `message: cause: ...`, leaving out each cause that the
/// text before it already says: the typed errors of these crates name their source in their
/// own message, so the plain chain (anyhow's `{:#}`) would print it twice.
pub fn error_chain(error: &(dyn std::error::Error + 'static)) -> String {
    let mut line = error.to_string();
    let mut cause = error.source();
    while let Some(e) = cause {
        let text = e.to_string();
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = e.source();
    }
    line
}

#[cfg(test)]
mod error_chain_tests {
    use super::error_chain;

    #[derive(Debug, thiserror::Error)]
    #[error("{path}: {source}")]
    struct Named {
        path: String,
        source: std::io::Error,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("loading the model")]
    struct Outer(#[source] Named);

    #[test]
    fn a_cause_already_in_the_message_is_not_repeated() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let named = Named {
            path: "m.safetensors".into(),
            source: io,
        };
        assert_eq!(error_chain(&named), "m.safetensors: no such file");
        // A cause the message does not say is kept.
        assert_eq!(
            error_chain(&Outer(Named {
                path: "m.safetensors".into(),
                source: std::io::Error::other("denied"),
            })),
            "loading the model: m.safetensors: denied"
        );
    }
}
