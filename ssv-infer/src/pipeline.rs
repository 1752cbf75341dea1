//! Predicting on many image files: decoding and preprocessing run in parallel on the rayon
//! pool, V runs on whole batches, and results come back in input order, one batch at a time
//! (so a caller can stream them). A file that fails is reported in its place; the rest of its
//! batch is still predicted.

use image::{DynamicImage, RgbImage};
use rayon::prelude::*;

use crate::error::InferError;
use crate::inputs::Input;
use crate::preprocess::load_image;
use crate::{Prediction, Predictor};

/// A successfully predicted file.
///
/// ```
/// use ssv_infer::{inputs::collect, pipeline::predict_files, Predictor};
/// let predictor = Predictor::load("assets/heads-mini.safetensors").unwrap();
/// let (inputs, _) = collect(&["assets/samples".into()], false);
/// let mut predicted = 0;
/// for batch in predict_files(&predictor, &inputs, 4, false) {
///     for outcome in batch {
///         assert!(outcome.unwrap().image.is_none(), "images are kept only when asked for");
///         predicted += 1;
///     }
/// }
/// assert_eq!(predicted, inputs.len());
/// ```
#[derive(Debug, Clone)]
pub struct Predicted {
    pub prediction: Prediction,
    /// The decoded image at its original size, when asked for (e.g. for overlays).
    pub image: Option<DynamicImage>,
}

/// One file's result: its prediction, or the error that names it.
///
/// ```
/// use ssv_infer::{inputs::Input, pipeline::predict_files, Predictor};
/// let predictor = Predictor::load("assets/heads-mini.safetensors").unwrap();
/// let input = Input { path: "Cargo.toml".into(), relative: "Cargo.toml".into() };
/// let outcomes: Vec<_> = predict_files(&predictor, &[input], 1, false).flatten().collect();
/// assert!(outcomes[0].as_ref().unwrap_err().to_string().starts_with("Cargo.toml: "));
/// ```
pub type Outcome = Result<Predicted, InferError>;

/// Batches of outcomes for `inputs.chunks(batch_size)`, in order.
///
/// ```
/// use ssv_infer::{inputs::collect, pipeline::predict_files, Predictor};
/// let predictor = Predictor::load("assets/heads-mini.safetensors").unwrap();
/// let (inputs, _) = collect(&["assets/samples".into()], false);
/// let mut predicted = 0;
/// for batch in predict_files(&predictor, &inputs, 2, false) {
///     for outcome in batch {
///         assert!(outcome.unwrap().image.is_none(), "images are kept only when asked for");
///         predicted += 1;
///     }
/// }
/// assert_eq!(predicted, inputs.len());
/// ```
pub fn predict_files<'a>(
    predictor: &'a Predictor,
    inputs: &'a [Input],
    batch_size: usize,
    keep_images: bool,
) -> impl Iterator<Item = Vec<Outcome>> + 'a {
    inputs
        .chunks(batch_size.max(1))
        .map(move |chunk| predict_chunk(predictor, chunk, keep_images))
}

fn predict_chunk(predictor: &Predictor, chunk: &[Input], keep_images: bool) -> Vec<Outcome> {
    let decoded: Vec<Result<(RgbImage, Option<DynamicImage>), InferError>> = chunk
        .par_iter()
        .map(|input| {
            let image = load_image(&input.path)?;
            let prepared = predictor
                .prepare(&image)
                .map_err(|e| InferError::prediction(&input.path, e))?;
            Ok((prepared, keep_images.then_some(image)))
        })
        .collect();
    let mut prepared = Vec::with_capacity(decoded.len());
    let slots: Vec<Result<Option<DynamicImage>, InferError>> = decoded
        .into_iter()
        .map(|d| {
            d.map(|(p, image)| {
                prepared.push(p);
                image
            })
        })
        .collect();
    let mut predictions = match predictor.predict_prepared(&prepared) {
        Ok(p) => Ok(p.into_iter()),
        Err(e) => Err(e.to_string()),
    };
    slots
        .into_iter()
        .zip(chunk)
        .map(|(slot, input)| {
            let image = slot?;
            match &mut predictions {
                Ok(it) => it
                    .next()
                    .map(|prediction| Predicted { prediction, image })
                    .ok_or_else(|| {
                        InferError::prediction(&input.path, "V returned too few predictions")
                    }),
                Err(e) => Err(InferError::prediction(&input.path, e)),
            }
        })
        .collect()
}
