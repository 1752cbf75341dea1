//! Predicting on many image files: decoding and preprocessing run in parallel on the rayon
//! pool, V runs on whole batches, and results come back in input order, one batch at a time
//! (so a caller can stream them). A file that fails is reported in its place; the rest of its
//! batch is still predicted.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use image::{DynamicImage, RgbImage};
use rayon::prelude::*;

use crate::crop::{self, PixelBox};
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
    let decoded: Vec<Decoded> = chunk
        .par_iter()
        .map(|input| {
            let image = load_image(&input.path)?;
            let prepared = predictor
                .prepare(&image)
                .map_err(|e| InferError::prediction(&input.path, e))?;
            Ok((prepared, keep_images.then_some(image)))
        })
        .collect();
    let paths: Vec<&Path> = chunk.iter().map(|i| i.path.as_path()).collect();
    predict_decoded(predictor, decoded, &paths)
}

/// An item's image as V reads it, and the decoded image when it is kept.
type Decoded = Result<(RgbImage, Option<DynamicImage>), InferError>;

/// One batch of V on the items that decoded; the others keep their errors, in place.
fn predict_decoded(predictor: &Predictor, decoded: Vec<Decoded>, paths: &[&Path]) -> Vec<Outcome> {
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
        .zip(paths)
        .map(|(slot, path)| {
            let image = slot?;
            match &mut predictions {
                Ok(it) => it
                    .next()
                    .map(|prediction| Predicted { prediction, image })
                    .ok_or_else(|| InferError::prediction(path, "V returned too few predictions")),
                Err(e) => Err(InferError::prediction(path, e)),
            }
        })
        .collect()
}

/// As [`predict_files`] for objects given by their boxes in larger images: each `(image,
/// box)` is cropped as [`crate::crop::prepare_box`] does with `margin`. An image with several
/// boxes in one batch is decoded once.
///
/// ```
/// use ssv_infer::{crop::PixelBox, pipeline::predict_boxes, Predictor};
/// let predictor = Predictor::load("assets/heads-mini.safetensors").unwrap();
/// let image = std::path::PathBuf::from("assets/samples/00000.png");
/// let boxes = [
///     (image.clone(), PixelBox::new(0.0, 0.0, 64.0, 64.0).unwrap()),
///     (image, PixelBox::new(100.0, 100.0, 120.0, 120.0).unwrap()),
/// ];
/// let outcomes: Vec<_> = predict_boxes(&predictor, &boxes, 0.0, 8, false).flatten().collect();
/// // The whole 64 x 64 image as its box predicts as the image itself; the second box is
/// // outside it.
/// let whole = predictor.predict(&ssv_infer::preprocess::load_image(&boxes[0].0).unwrap());
/// assert_eq!(outcomes[0].as_ref().unwrap().prediction, whole.unwrap());
/// assert!(outcomes[1].is_err());
/// ```
pub fn predict_boxes<'a>(
    predictor: &'a Predictor,
    boxes: &'a [(PathBuf, PixelBox)],
    margin: f64,
    batch_size: usize,
    keep_images: bool,
) -> impl Iterator<Item = Vec<Outcome>> + 'a {
    boxes.chunks(batch_size.max(1)).map(move |chunk| {
        let mut unique: Vec<&Path> = chunk.iter().map(|(p, _)| p.as_path()).collect();
        unique.sort();
        unique.dedup();
        let images: HashMap<&Path, Result<DynamicImage, InferError>> =
            unique.into_par_iter().map(|p| (p, load_image(p))).collect();
        let resolution = predictor.resolution();
        let decoded: Vec<Decoded> = chunk
            .par_iter()
            .map(|(path, bbox)| {
                let image = images[path.as_path()].as_ref().map_err(|e| match e {
                    InferError::Image { path, kind, detail } => InferError::Image {
                        path: path.clone(),
                        kind: *kind,
                        detail: detail.clone(),
                    },
                    other => InferError::prediction(path, other),
                })?;
                let prepared = crop::prepare_box(image, bbox, margin, resolution)
                    .map_err(|e| InferError::prediction(path, e))?;
                Ok((prepared, keep_images.then(|| image.clone())))
            })
            .collect();
        let paths: Vec<&Path> = chunk.iter().map(|(p, _)| p.as_path()).collect();
        predict_decoded(predictor, decoded, &paths)
    })
}
