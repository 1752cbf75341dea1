//! Image-folder dataset with prefetching loader.
//!
//! SSV trains from an unlabeled folder of images of one category (paper Sec. 3;
//! docs/method.md, "Losses"); each training step needs a batch of them at the networks'
//! resolution and the same batch mirrored (the flip-consistency and symmetry terms compare the
//! two).
//!
//! * [`ImageFolder`] lists the images once, with a cheap header check so that obvious non-images
//!   are dropped before training starts rather than mid-run.
//! * [`Loader`] decodes batches on a background thread, a few steps ahead of the trainer, with
//!   the files of each batch decoded in parallel. Decoding and preprocessing are ssv-infer's
//!   ([`ssv_infer::preprocess`]), so training sees exactly the crop, alpha handling and resize
//!   that inference applies, including its refusal of truncated JPEGs.
//!
//! **Determinism.** The batch of step `k` depends only on the seed and `k` (and on which files
//! fail to decode, which is a property of the files): sample `s = k * batch_size + i` is
//! position `s % n` of epoch `s / n`'s permutation ([`epoch_permutation`]). A run resumed at
//! step `k` therefore sees exactly the batches an uninterrupted run would have seen, without
//! storing any loader state in the checkpoint.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;

use candle_core::{Device, Tensor};
use image::{ImageReader, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use ssv_infer::preprocess::{load_image, prepare};

/// Extensions (any case) of the files a dataset folder contributes. Narrower than ssv-infer's
/// list: GIF (possibly animated) and TIFF (often multi-page or scientific) are rarely training
/// photos, and a file without one of these names (labels, READMEs) is simply not a candidate.
pub const DATASET_EXTENSIONS: [&str; 5] = ["jpg", "jpeg", "png", "webp", "bmp"];

/// Why the dataset or its loader failed. Every variant names the folder or the file.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The dataset folder does not exist or cannot be read.
    #[error("{path}: cannot read the dataset folder")]
    Folder {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The dataset path exists but is not a folder.
    #[error("{path}: not a folder")]
    NotAFolder { path: PathBuf },
    /// The folder holds no file that passed the header check.
    #[error(
        "{path}: no readable image (.jpg, .jpeg, .png, .webp or .bmp, searched recursively; \
         {skipped} file(s) skipped)"
    )]
    NoImages { path: PathBuf, skipped: usize },
    /// Images cannot be prepared at a zero resolution.
    #[error("{path}: the image resolution must be positive, got {resolution}")]
    Resolution { path: PathBuf, resolution: u32 },
    /// One file failed to decode or prepare; the loader reports it as a warning and replaces it.
    #[error("{path}: {detail}")]
    Image { path: PathBuf, detail: String },
    /// Every file of the folder failed at full decode, so no batch can be made.
    #[error("{path}: none of the {count} images could be decoded")]
    AllFailed { path: PathBuf, count: usize },
    /// The loader's thread is gone: it stopped after an earlier error, or panicked.
    #[error("{path}: the loader stopped: {reason}")]
    LoaderStopped { path: PathBuf, reason: String },
}

/// The images of a folder (recursively), in sorted path order.
///
/// Shared by reference ([`Arc`]) between loaders: the bad-file memory and the skip count are
/// atomics, so a file found corrupt by one loader is skipped, and counted, once.
#[derive(Debug)]
pub struct ImageFolder {
    dir: PathBuf,
    paths: Vec<PathBuf>,
    resolution: u32,
    skipped: AtomicUsize,
    /// `bad[i]`: `paths[i]` failed at full decode (and was warned about and counted).
    bad: Vec<AtomicBool>,
}

impl ImageFolder {
    /// Lists the images under `dir`, to be prepared at `resolution` pixels square.
    ///
    /// Candidates are files with a [`DATASET_EXTENSIONS`] extension found recursively (hidden
    /// entries skipped and folder links not followed, as in [`ssv_infer::inputs`]). Each
    /// candidate's header is read (in parallel; no pixel is decoded), and files that are not
    /// images or whose header is damaged are skipped with a `warning: PATH: reason` line on
    /// stderr and counted in [`ImageFolder::skipped`]. A missing folder, or one left with no
    /// image, is an error naming the folder.
    pub fn open(dir: &Path, resolution: u32) -> Result<ImageFolder, DataError> {
        let meta = std::fs::metadata(dir).map_err(|source| DataError::Folder {
            path: dir.into(),
            source,
        })?;
        if !meta.is_dir() {
            return Err(DataError::NotAFolder { path: dir.into() });
        }
        if resolution == 0 {
            return Err(DataError::Resolution {
                path: dir.into(),
                resolution,
            });
        }
        let (inputs, errors) = ssv_infer::inputs::collect(&[dir.to_path_buf()], true);
        if let Some(root_error) = errors.iter().find(|e| e.path == dir) {
            return Err(DataError::Folder {
                path: dir.into(),
                source: std::io::Error::new(root_error.error.kind(), root_error.error.to_string()),
            });
        }
        for e in &errors {
            eprintln!("warning: {}: cannot read: {}", e.path.display(), e.error);
        }
        let candidates: Vec<PathBuf> = inputs
            .into_iter()
            .map(|input| input.path)
            .filter(|p| has_dataset_extension(p))
            .collect();
        let checks: Vec<Result<(), String>> =
            candidates.par_iter().map(|p| check_header(p)).collect();
        let mut paths = Vec::with_capacity(candidates.len());
        let mut skipped = 0;
        for (path, check) in candidates.into_iter().zip(checks) {
            match check {
                Ok(()) => paths.push(path),
                Err(reason) => {
                    eprintln!("warning: {}: {reason}", path.display());
                    skipped += 1;
                }
            }
        }
        if paths.is_empty() {
            return Err(DataError::NoImages {
                path: dir.into(),
                skipped,
            });
        }
        Ok(ImageFolder {
            dir: dir.into(),
            bad: paths.iter().map(|_| AtomicBool::new(false)).collect(),
            paths,
            resolution,
            skipped: AtomicUsize::new(skipped),
        })
    }

    /// The number of images that passed the header check.
    pub fn len(&self) -> usize {
        self.paths.len()
    }

    pub fn is_empty(&self) -> bool {
        self.paths.is_empty()
    }

    /// The images, sorted; a sample index is a position in this list.
    pub fn paths(&self) -> &[PathBuf] {
        &self.paths
    }

    /// Files skipped so far: at [`ImageFolder::open`], and since then by loaders at full decode.
    pub fn skipped(&self) -> usize {
        self.skipped.load(Ordering::Relaxed)
    }

    /// The side, in pixels, of the square images the loader produces.
    pub fn resolution(&self) -> u32 {
        self.resolution
    }

    /// The folder that was opened.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// `n` of the images (all if there are fewer) chosen at random by stream `seed`, in the
    /// folder's order, as CHW batches of at most `batch`: the scoring commands (`kid`, `critic`)
    /// draw the same images for a seed on every machine.
    pub fn sampled_batches(
        &self,
        n: usize,
        seed: u64,
        batch: usize,
        device: &Device,
    ) -> crate::error::Result<Vec<Tensor>> {
        let count = n.min(self.len());
        let mut chosen =
            rand::seq::index::sample(&mut ChaCha8Rng::seed_from_u64(seed), self.len(), count)
                .into_vec();
        chosen.sort_unstable();
        let r = self.resolution as usize;
        chosen
            .chunks(batch)
            .map(|indices| {
                let mut values = vec![0f32; indices.len() * 3 * r * r];
                for (&i, out) in indices.iter().zip(values.chunks_exact_mut(3 * r * r)) {
                    rgb_to_chw(&self.load_or_next(i)?, out);
                }
                Ok(Tensor::from_vec(values, (indices.len(), 3, r, r), device)?)
            })
            .collect()
    }

    /// Decodes and prepares image `index`, or, if it fails, the next one that decodes (wrapping).
    ///
    /// A file that fails is warned about once, counted and remembered, so later batches skip it
    /// without trying again. The replacement depends only on which files are bad, so it is the
    /// same in every run.
    pub(crate) fn load_or_next(&self, index: usize) -> Result<RgbImage, DataError> {
        let n = self.paths.len();
        for offset in 0..n {
            let i = (index + offset) % n;
            if self.bad[i].load(Ordering::Relaxed) {
                continue;
            }
            match self.load(i) {
                Ok(image) => return Ok(image),
                Err(e) => {
                    // `swap`: two threads may fail on the same file at once; one warns.
                    if !self.bad[i].swap(true, Ordering::Relaxed) {
                        self.skipped.fetch_add(1, Ordering::Relaxed);
                        eprintln!("warning: {e}");
                    }
                }
            }
        }
        Err(DataError::AllFailed {
            path: self.dir.clone(),
            count: n,
        })
    }

    /// Decodes with ssv-infer's bounded decoder, which also refuses truncated JPEGs (the JPEG
    /// decoder fills a truncated file's missing rows with gray instead of failing, and a
    /// half-gray face is a bad training image that no loss would flag).
    fn load(&self, index: usize) -> Result<RgbImage, DataError> {
        let path = &self.paths[index];
        let fail = |detail: String| DataError::Image {
            path: path.clone(),
            detail,
        };
        let image = load_image(path).map_err(|e| match e {
            ssv_infer::InferError::Image { kind, detail, .. } => fail(format!("{kind}: {detail}")),
            other => fail(other.to_string()),
        })?;
        prepare(&image, self.resolution).map_err(|e| fail(e.to_string()))
    }
}

fn has_dataset_extension(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| DATASET_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)))
}

/// Reads only the header: the format (by content, not by name) and the dimensions.
fn check_header(path: &Path) -> Result<(), String> {
    let reader = ImageReader::open(path)
        .map_err(|e| format!("cannot read: {e}"))?
        .with_guessed_format()
        .map_err(|e| format!("cannot read: {e}"))?;
    if reader.format().is_none() {
        return Err("not an image: its content matches no known image format".into());
    }
    match reader.into_dimensions() {
        Ok((0, _) | (_, 0)) => Err("the image has no pixels".into()),
        Ok(_) => Ok(()),
        Err(e) => Err(format!("corrupt or unsupported image header: {e}")),
    }
}

/// Epoch `epoch`'s order of the `n` images: a Fisher-Yates shuffle driven by a ChaCha8 stream
/// seeded with `seed`, stream number `epoch`. Every epoch visits every image once, in an order
/// that is independent of the other epochs and reproducible on any platform.
pub fn epoch_permutation(seed: u64, epoch: u64, n: usize) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(epoch);
    let mut order: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = rng.random_range(0..=i);
        order.swap(i, j);
    }
    order
}

/// One training batch: the images and their mirror images, ready for V and S.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// The training step this batch belongs to.
    pub step: u64,
    /// `(batch_size, 3, resolution, resolution)` values in [-1, 1] (`x / 127.5 - 1`), batch-major,
    /// each image channel-major (CHW).
    pub images: Vec<f32>,
    /// The same images flipped left to right, same layout.
    pub mirrored: Vec<f32>,
    pub batch_size: usize,
    pub resolution: usize,
}

impl Batch {
    /// `(images, mirrored)` as `(B, 3, R, R)` f32 tensors on `device`.
    pub fn tensors(&self, device: &Device) -> candle_core::Result<(Tensor, Tensor)> {
        let shape = (self.batch_size, 3, self.resolution, self.resolution);
        Ok((
            Tensor::from_slice(&self.images, shape, device)?,
            Tensor::from_slice(&self.mirrored, shape, device)?,
        ))
    }
}

/// Writes `image` into `out` as CHW f32 values `x / 127.5 - 1` (0 -> -1, 255 -> 1 exactly), the
/// scaling V and S expect (docs/method.md, "Networks").
///
/// Panics if `out.len()` is not `3 * width * height`.
pub fn rgb_to_chw(image: &RgbImage, out: &mut [f32]) {
    let plane = image.width() as usize * image.height() as usize;
    assert_eq!(out.len(), 3 * plane, "rgb_to_chw: output size mismatch");
    // rounded once from f64, so every value is the f32 nearest to x / 127.5 - 1
    let scaled: [f32; 256] = std::array::from_fn(|x| (x as f64 / 127.5 - 1.0) as f32);
    for (c, channel) in out.chunks_exact_mut(plane).enumerate() {
        let values = image.as_raw()[c..].iter().step_by(3);
        for (o, &x) in channel.iter_mut().zip(values) {
            *o = scaled[usize::from(x)];
        }
    }
}

/// Writes the left-right mirror of CHW image `image` (rows of `width` values) into `out`.
fn mirror_chw(image: &[f32], out: &mut [f32], width: usize) {
    for (row, out_row) in image.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
        for (o, v) in out_row.iter_mut().zip(row.iter().rev()) {
            *o = *v;
        }
    }
}

/// Decodes batches of an [`ImageFolder`] ahead of the trainer, on a background thread.
///
/// Up to `prefetch` finished batches wait in a bounded channel, so memory stays bounded when the
/// trainer is slower than decoding. Dropping the loader stops the thread (after at most the
/// batch it is decoding) and waits for it.
pub struct Loader {
    folder: Arc<ImageFolder>,
    batch_size: usize,
    receiver: Option<Receiver<Result<Batch, DataError>>>,
    thread: Option<JoinHandle<()>>,
}

impl Loader {
    /// Starts producing the batches of steps `start_step, start_step + 1, ...` (see the module
    /// doc for how a step's images are chosen).
    ///
    /// Panics if `batch_size` is 0 (a caller's bug, not a data problem).
    pub fn new(
        folder: Arc<ImageFolder>,
        batch_size: usize,
        seed: u64,
        start_step: u64,
        prefetch: usize,
    ) -> Loader {
        assert!(batch_size > 0, "Loader::new: batch_size must be positive");
        let (sender, receiver) = std::sync::mpsc::sync_channel(prefetch);
        let worker = Arc::clone(&folder);
        let thread = std::thread::Builder::new()
            .name("ssv-data-loader".into())
            .spawn(move || produce(&worker, batch_size, seed, start_step, &sender))
            .expect("cannot spawn the data loader thread");
        Loader {
            folder,
            batch_size,
            receiver: Some(receiver),
            thread: Some(thread),
        }
    }

    /// The next step's batch. After an error the loader is stopped, and every later call
    /// returns [`DataError::LoaderStopped`].
    pub fn next_batch(&mut self) -> Result<Batch, DataError> {
        let received = match &self.receiver {
            Some(receiver) => receiver.recv().ok(),
            None => None,
        };
        if let Some(result) = received {
            return result;
        }
        let reason = match self.thread.take().map(JoinHandle::join) {
            Some(Err(panic)) => {
                let message = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                format!("its thread panicked: {message}")
            }
            _ => "after an earlier error".into(),
        };
        Err(DataError::LoaderStopped {
            path: self.folder.dir.clone(),
            reason,
        })
    }

    pub fn folder(&self) -> &Arc<ImageFolder> {
        &self.folder
    }

    pub fn batch_size(&self) -> usize {
        self.batch_size
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // Dropping the receiver first makes a send blocked on a full channel return an error,
        // so the thread ends and the join cannot hang.
        drop(self.receiver.take());
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// The loader thread: batches in step order until the receiver is gone or an error is sent.
fn produce(
    folder: &ImageFolder,
    batch_size: usize,
    seed: u64,
    start_step: u64,
    sender: &SyncSender<Result<Batch, DataError>>,
) {
    let n = folder.len() as u64;
    // A batch spans at most a few epochs; keep the one last used.
    let mut cached: Option<(u64, Vec<usize>)> = None;
    for step in start_step.. {
        let indices: Vec<usize> = (0..batch_size as u64)
            .map(|i| {
                let s = step * batch_size as u64 + i;
                let epoch = s / n;
                if cached.as_ref().is_none_or(|(e, _)| *e != epoch) {
                    cached = Some((epoch, epoch_permutation(seed, epoch, n as usize)));
                }
                cached.as_ref().expect("just filled").1[(s % n) as usize]
            })
            .collect();
        let batch = make_batch(folder, step, &indices);
        let failed = batch.is_err();
        if sender.send(batch).is_err() || failed {
            return;
        }
    }
}

fn make_batch(folder: &ImageFolder, step: u64, indices: &[usize]) -> Result<Batch, DataError> {
    let resolution = folder.resolution as usize;
    let size = 3 * resolution * resolution;
    let mut images = vec![0.0; indices.len() * size];
    let mut mirrored = vec![0.0; indices.len() * size];
    images
        .par_chunks_mut(size)
        .zip(mirrored.par_chunks_mut(size))
        .zip(indices.par_iter())
        .try_for_each(|((image, mirror), &index)| {
            let rgb = folder.load_or_next(index)?;
            rgb_to_chw(&rgb, image);
            mirror_chw(image, mirror, resolution);
            Ok::<(), DataError>(())
        })?;
    Ok(Batch {
        step,
        images,
        mirrored,
        batch_size: indices.len(),
        resolution,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn permutations_are_permutations_and_differ_between_epochs() {
        for n in [1, 2, 7, 100] {
            let mut p = epoch_permutation(3, 0, n);
            p.sort_unstable();
            assert_eq!(p, (0..n).collect::<Vec<_>>());
        }
        assert_eq!(epoch_permutation(3, 5, 50), epoch_permutation(3, 5, 50));
        assert_ne!(epoch_permutation(3, 0, 50), epoch_permutation(3, 1, 50));
        assert_ne!(epoch_permutation(3, 0, 50), epoch_permutation(4, 0, 50));
        assert!(epoch_permutation(0, 0, 0).is_empty());
    }

    #[test]
    fn chw_layout_scaling_and_mirror() {
        let image = RgbImage::from_fn(3, 2, |x, y| image::Rgb([(x * 100) as u8, y as u8, 255]));
        let mut chw = vec![0.0; 18];
        rgb_to_chw(&image, &mut chw);
        let at = |c: usize, y: usize, x: usize| chw[c * 6 + y * 3 + x];
        assert_eq!(at(0, 0, 0), -1.0);
        assert_eq!(at(0, 1, 2), (200.0f64 / 127.5 - 1.0) as f32);
        assert_eq!(at(1, 1, 0), (1.0f64 / 127.5 - 1.0) as f32);
        assert_eq!(at(2, 0, 1), 1.0);
        let mut flipped = vec![0.0; 18];
        mirror_chw(&chw, &mut flipped, 3);
        for c in 0..3 {
            for y in 0..2 {
                for x in 0..3 {
                    assert_eq!(flipped[c * 6 + y * 3 + x], at(c, y, 2 - x));
                }
            }
        }
    }
}
