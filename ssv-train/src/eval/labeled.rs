//! Labeled folders: images with ground-truth viewpoints, for calibration and evaluation (paper
//! Sec. 5; docs/method.md, "Evaluation").
//!
//! A labeled folder `DIR` holds `DIR/labels.csv` beside its images:
//!
//! ```text
//! file,azimuth_deg,elevation_deg,tilt_deg
//! images/00000.png,12.5,-3.0,1.25
//! ```
//!
//! `file` is relative to `DIR`; angles are in degrees, in the convention of
//! [`ssv_core::rotation`]. The four columns are found by name (any order; other columns are
//! ignored). Fields may be quoted as RFC 4180 says (a file name with a comma), a UTF-8 byte-order
//! mark and blank lines are accepted. Reading checks everything that can be checked without
//! decoding an image, and names the file and line of each problem: a missing header, a bad
//! number, an image that does not exist, a file listed twice. Decoding happens later, batch by
//! batch ([`prepared_batches`]); an image that fails then is reported and skipped, not fatal.
//!
//! The `csv` crate reads the file rather than a hand-written split on commas: names written by
//! Python's `csv` module or pandas are quoted when they hold commas or quotes, and its records
//! carry the line they start on, which every error here reports.

use std::collections::HashMap;
use std::path::{Component, Path, PathBuf};

use image::RgbImage;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use ssv_core::Viewpoint;
use ssv_infer::preprocess::{load_image, prepare};

/// The labels' file name inside a labeled folder.
pub const LABELS_FILE: &str = "labels.csv";

/// The columns `labels.csv` must have.
pub const COLUMNS: [&str; 4] = ["file", "azimuth_deg", "elevation_deg", "tilt_deg"];

/// What is wrong with a labeled folder. Every variant names `labels.csv` (and its line) or the
/// image.
#[derive(Debug, thiserror::Error)]
pub enum LabelsError {
    #[error("{path}: cannot read the labels (a labeled folder holds `labels.csv` with the header `file,azimuth_deg,elevation_deg,tilt_deg`)")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: line {line}: {reason}")]
    Csv {
        path: PathBuf,
        line: u64,
        reason: String,
    },
    #[error("{path}: line {line}: missing header: the first line must name the columns `file,azimuth_deg,elevation_deg,tilt_deg`, found `{found}`")]
    Header {
        path: PathBuf,
        line: u64,
        found: String,
    },
    #[error("{path}: line {line}: expected {expected} fields as in the header, found {found}")]
    FieldCount {
        path: PathBuf,
        line: u64,
        expected: usize,
        found: usize,
    },
    #[error("{path}: line {line}: {column} `{value}` is not a finite number")]
    Number {
        path: PathBuf,
        line: u64,
        column: &'static str,
        value: String,
    },
    #[error("{path}: line {line}: file `{file}`: {reason}")]
    BadName {
        path: PathBuf,
        line: u64,
        file: String,
        reason: &'static str,
    },
    #[error("{path}: line {line}: image `{file}` does not exist ({image})")]
    MissingImage {
        path: PathBuf,
        line: u64,
        file: String,
        image: PathBuf,
    },
    #[error("{path}: line {line}: `{file}` is listed twice (first on line {first_line})")]
    Duplicate {
        path: PathBuf,
        line: u64,
        file: String,
        first_line: u64,
    },
    #[error("{path}: no labeled images (only a header)")]
    Empty { path: PathBuf },
    #[error("{path}: {requested} images asked for, but it lists only {available}")]
    TooFew {
        path: PathBuf,
        requested: usize,
        available: usize,
    },
}

/// One labeled image.
#[derive(Debug, Clone, PartialEq)]
pub struct LabeledImage {
    /// The name as in `labels.csv`, normalised ([`normalise_name`]): the key calibration
    /// records and evaluation excludes by.
    pub file: String,
    /// `DIR/file`.
    pub path: PathBuf,
    /// The ground-truth viewpoint.
    pub truth: Viewpoint,
    /// Line of `labels.csv` it was read from.
    pub line: u64,
}

/// A labeled folder's images, in the order of `labels.csv`.
#[derive(Debug, Clone)]
pub struct LabeledFolder {
    pub dir: PathBuf,
    /// `DIR/labels.csv`.
    pub labels: PathBuf,
    pub images: Vec<LabeledImage>,
}

/// `file` with `.` components dropped and `/` as separator; `None` for an absolute name, one
/// that leaves the folder (`..`) or an empty one.
pub fn normalise_name(file: &str) -> Option<String> {
    let mut parts = Vec::new();
    for component in Path::new(file).components() {
        match component {
            Component::Normal(part) => parts.push(part.to_str()?),
            Component::CurDir => {}
            Component::ParentDir | Component::RootDir | Component::Prefix(_) => return None,
        }
    }
    (!parts.is_empty()).then(|| parts.join("/"))
}

impl LabeledFolder {
    /// Reads and checks `dir/labels.csv` (see the module documentation).
    pub fn read(dir: impl AsRef<Path>) -> Result<Self, LabelsError> {
        let dir = dir.as_ref().to_path_buf();
        let labels = dir.join(LABELS_FILE);
        let bytes = std::fs::read(&labels).map_err(|source| LabelsError::Read {
            path: labels.clone(),
            source,
        })?;
        let images = parse(&bytes, &labels, &dir)?;
        Ok(Self {
            dir,
            labels,
            images,
        })
    }

    pub fn len(&self) -> usize {
        self.images.len()
    }

    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }

    /// `n` distinct indices into [`Self::images`] drawn uniformly with `seed` (ChaCha8), in
    /// increasing order: calibration and the baseline draw the same images for the same `n`
    /// and seed.
    pub fn choose(&self, n: usize, seed: u64) -> Result<Vec<usize>, LabelsError> {
        choose_indices(self.len(), n, seed).ok_or_else(|| LabelsError::TooFew {
            path: self.labels.clone(),
            requested: n,
            available: self.len(),
        })
    }
}

/// `n` distinct indices below `count`, seeded, sorted; `None` when `n > count`.
pub fn choose_indices(count: usize, n: usize, seed: u64) -> Option<Vec<usize>> {
    if n > count {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut chosen = rand::seq::index::sample(&mut rng, count, n).into_vec();
    chosen.sort_unstable();
    Some(chosen)
}

fn parse(bytes: &[u8], labels: &Path, dir: &Path) -> Result<Vec<LabeledImage>, LabelsError> {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(bytes);
    let csv_error = |e: csv::Error| LabelsError::Csv {
        path: labels.into(),
        line: e.position().map_or(0, |p| line_at(bytes, p.byte())),
        reason: e.to_string(),
    };
    let mut records = reader.records();
    let (header, header_line) = match records.next() {
        Some(record) => {
            let record = record.map_err(csv_error)?;
            let line = line_of(&record, bytes);
            (record, line)
        }
        None => {
            return Err(LabelsError::Header {
                path: labels.into(),
                line: 1,
                found: String::new(),
            })
        }
    };
    let column = |name: &str| header.iter().position(|h| h == name);
    let (Some(file_col), Some(a_col), Some(e_col), Some(t_col)) = (
        column(COLUMNS[0]),
        column(COLUMNS[1]),
        column(COLUMNS[2]),
        column(COLUMNS[3]),
    ) else {
        return Err(LabelsError::Header {
            path: labels.into(),
            line: header_line,
            found: header.iter().collect::<Vec<_>>().join(","),
        });
    };

    let mut images = Vec::new();
    let mut seen: HashMap<String, u64> = HashMap::new();
    for record in records {
        let record = record.map_err(csv_error)?;
        let line = line_of(&record, bytes);
        if record.iter().all(str::is_empty) {
            continue;
        }
        if record.len() != header.len() {
            return Err(LabelsError::FieldCount {
                path: labels.into(),
                line,
                expected: header.len(),
                found: record.len(),
            });
        }
        let raw_name = &record[file_col];
        let bad_name = |reason| LabelsError::BadName {
            path: labels.into(),
            line,
            file: raw_name.into(),
            reason,
        };
        let file = normalise_name(raw_name).ok_or_else(|| {
            bad_name("must be a relative path inside the labeled folder (not empty, absolute or with `..`)")
        })?;
        let number = |col: usize, column: &'static str| {
            let value = &record[col];
            value
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| LabelsError::Number {
                    path: labels.into(),
                    line,
                    column,
                    value: value.into(),
                })
        };
        let truth = Viewpoint::from_deg(
            number(a_col, COLUMNS[1])?,
            number(e_col, COLUMNS[2])?,
            number(t_col, COLUMNS[3])?,
        );
        if let Some(&first_line) = seen.get(&file) {
            return Err(LabelsError::Duplicate {
                path: labels.into(),
                line,
                file,
                first_line,
            });
        }
        let path = dir.join(&file);
        if !path.is_file() {
            return Err(LabelsError::MissingImage {
                path: labels.into(),
                line,
                file,
                image: path,
            });
        }
        seen.insert(file.clone(), line);
        images.push(LabeledImage {
            file,
            path,
            truth,
            line,
        });
    }
    if images.is_empty() {
        return Err(LabelsError::Empty {
            path: labels.into(),
        });
    }
    Ok(images)
}

/// The line a record starts on. The reader's own line count is that of where it began
/// looking for the record, before the blank lines and the `\n` of a CRLF it skipped.
fn line_of(record: &csv::StringRecord, bytes: &[u8]) -> u64 {
    record.position().map_or(0, |p| line_at(bytes, p.byte()))
}

/// The 1-based line of the first byte at or after `offset` that is not a line break.
fn line_at(bytes: &[u8], offset: u64) -> u64 {
    let offset = (offset as usize).min(bytes.len());
    let mut line = 1 + bytes[..offset].iter().filter(|&&b| b == b'\n').count() as u64;
    for &b in bytes[offset..]
        .iter()
        .take_while(|&&b| b == b'\n' || b == b'\r')
    {
        line += u64::from(b == b'\n');
    }
    line
}

/// An image that could not be decoded or prepared: skipped with a warning.
#[derive(Debug, Clone, PartialEq)]
pub struct Skipped {
    pub path: PathBuf,
    pub reason: String,
}

/// Up to `batch_size` images of a folder decoded and prepared at V's resolution.
#[derive(Debug)]
pub struct PreparedBatch {
    /// Indices into [`LabeledFolder::images`] of `images`, in order.
    pub indices: Vec<usize>,
    pub images: Vec<RgbImage>,
    pub skipped: Vec<Skipped>,
}

/// The images `indices` of `folder`, decoded in parallel ([`ssv_infer::preprocess`]: the crop,
/// alpha handling and resize of inference) one batch at a time.
pub fn prepared_batches<'a>(
    folder: &'a LabeledFolder,
    indices: &'a [usize],
    resolution: u32,
    batch_size: usize,
) -> impl Iterator<Item = PreparedBatch> + 'a {
    indices.chunks(batch_size.max(1)).map(move |chunk| {
        let decoded: Vec<(usize, Result<RgbImage, String>)> = chunk
            .par_iter()
            .map(|&i| {
                let path = &folder.images[i].path;
                // The decoder's errors start with the path, which `Skipped` holds already.
                let prefix = format!("{}: ", path.display());
                let prepared = load_image(path)
                    .map_err(|e| {
                        let e = e.to_string();
                        e.strip_prefix(&prefix).map_or(e.clone(), str::to_owned)
                    })
                    .and_then(|image| prepare(&image, resolution).map_err(|e| e.to_string()));
                (i, prepared)
            })
            .collect();
        let mut batch = PreparedBatch {
            indices: Vec::with_capacity(chunk.len()),
            images: Vec::with_capacity(chunk.len()),
            skipped: Vec::new(),
        };
        for (i, result) in decoded {
            match result {
                Ok(image) => {
                    batch.indices.push(i);
                    batch.images.push(image);
                }
                Err(reason) => batch.skipped.push(Skipped {
                    path: folder.images[i].path.clone(),
                    reason,
                }),
            }
        }
        batch
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn folder_with(labels: &str, files: &[&str]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for f in files {
            let path = dir.path().join(f);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            RgbImage::from_pixel(8, 8, image::Rgb([10, 200, 30]))
                .save(&path)
                .unwrap();
        }
        std::fs::write(dir.path().join(LABELS_FILE), labels).unwrap();
        dir
    }

    fn error_of(labels: &str, files: &[&str]) -> String {
        let dir = folder_with(labels, files);
        LabeledFolder::read(dir.path()).unwrap_err().to_string()
    }

    #[test]
    fn reads_names_angles_and_lines() {
        let dir = folder_with(
            "\u{feff}file,azimuth_deg,elevation_deg,tilt_deg\r\n\
             images/00000.png, 12.5,-3,1e1\r\n\
             \r\n\
             \"./images/a,b.png\",-170,45.5,0\r\n",
            &["images/00000.png", "images/a,b.png"],
        );
        let folder = LabeledFolder::read(dir.path()).unwrap();
        assert_eq!(folder.len(), 2);
        let [a, b] = [&folder.images[0], &folder.images[1]];
        assert_eq!((a.file.as_str(), a.line), ("images/00000.png", 2));
        assert_eq!((b.file.as_str(), b.line), ("images/a,b.png", 4));
        assert_eq!(a.path, dir.path().join("images/00000.png"));
        let close = |x: [f64; 3], y: [f64; 3]| x.iter().zip(y).all(|(p, q)| (p - q).abs() < 1e-12);
        assert!(close(a.truth.to_deg(), [12.5, -3.0, 10.0]));
        assert!(close(b.truth.to_deg(), [-170.0, 45.5, 0.0]));
    }

    #[test]
    fn columns_are_found_by_name_and_extra_ones_ignored() {
        let dir = folder_with(
            "tilt_deg,subject,file,elevation_deg,azimuth_deg\n3,s01,x.png,2,1\n",
            &["x.png"],
        );
        let folder = LabeledFolder::read(dir.path()).unwrap();
        let [a, e, t] = folder.images[0].truth.to_deg();
        assert!((a - 1.0).abs() < 1e-12 && (e - 2.0).abs() < 1e-12 && (t - 3.0).abs() < 1e-12);
    }

    #[test]
    fn errors_name_the_file_the_line_and_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let missing = LabeledFolder::read(dir.path()).unwrap_err().to_string();
        assert!(
            missing.contains("labels.csv") && missing.contains("cannot read"),
            "{missing}"
        );

        let header = error_of("x.png,1,2,3\n", &["x.png"]);
        assert!(
            header.contains("labels.csv: line 1: missing header"),
            "{header}"
        );
        let empty_file = error_of("", &[]);
        assert!(empty_file.contains("missing header"), "{empty_file}");

        let h = "file,azimuth_deg,elevation_deg,tilt_deg\n";
        let number = error_of(
            &format!("{h}x.png,1,2,3\ny.png,1,abc,3\n"),
            &["x.png", "y.png"],
        );
        assert!(
            number.contains("labels.csv: line 3: elevation_deg `abc` is not a finite number"),
            "{number}"
        );
        let nan = error_of(&format!("{h}x.png,NaN,2,3\n"), &["x.png"]);
        assert!(nan.contains("line 2: azimuth_deg `NaN`"), "{nan}");

        let count = error_of(&format!("{h}x.png,1,2\n"), &["x.png"]);
        assert!(
            count.contains("line 2: expected 4 fields as in the header, found 3"),
            "{count}"
        );

        let image = error_of(
            &format!("{h}x.png,1,2,3\nimages/gone.png,1,2,3\n"),
            &["x.png"],
        );
        assert!(
            image.contains("line 3: image `images/gone.png` does not exist"),
            "{image}"
        );

        let twice = error_of(&format!("{h}x.png,1,2,3\n./x.png,4,5,6\n"), &["x.png"]);
        assert!(
            twice.contains("line 3: `x.png` is listed twice (first on line 2)"),
            "{twice}"
        );

        let outside = error_of(&format!("{h}../x.png,1,2,3\n"), &[]);
        assert!(
            outside.contains("line 2: file `../x.png`: must be a relative path"),
            "{outside}"
        );

        let only_header = error_of(h, &[]);
        assert!(only_header.contains("no labeled images"), "{only_header}");

        let quote = error_of(&format!("{h}\"x.png,1,2,3\n"), &["x.png"]);
        assert!(quote.contains("labels.csv: line 2"), "{quote}");
    }

    #[test]
    fn names_are_normalised() {
        assert_eq!(normalise_name("./a/./b.png").as_deref(), Some("a/b.png"));
        assert_eq!(normalise_name("a//b.png").as_deref(), Some("a/b.png"));
        assert_eq!(normalise_name("/etc/x.png"), None);
        assert_eq!(normalise_name("a/../b.png"), None);
        assert_eq!(normalise_name("."), None);
        assert_eq!(normalise_name(""), None);
    }

    #[test]
    fn seeded_choice_is_deterministic_distinct_and_sorted() {
        let a = choose_indices(500, 100, 7).unwrap();
        assert_eq!(a, choose_indices(500, 100, 7).unwrap());
        assert_ne!(a, choose_indices(500, 100, 8).unwrap());
        assert_eq!(a.len(), 100);
        assert!(a.windows(2).all(|w| w[0] < w[1]) && *a.last().unwrap() < 500);
        // The whole set when n == count; too many is refused.
        assert_eq!(choose_indices(5, 5, 1).unwrap(), [0, 1, 2, 3, 4]);
        assert_eq!(choose_indices(5, 6, 1), None);
        assert!(choose_indices(5, 0, 1).unwrap().is_empty());
    }

    #[test]
    fn too_many_asked_for_names_the_labels() {
        let dir = folder_with(
            "file,azimuth_deg,elevation_deg,tilt_deg\nx.png,1,2,3\n",
            &["x.png"],
        );
        let folder = LabeledFolder::read(dir.path()).unwrap();
        let e = folder.choose(100, 0).unwrap_err().to_string();
        assert!(
            e.contains("labels.csv: 100 images asked for, but it lists only 1"),
            "{e}"
        );
    }

    #[test]
    fn unreadable_images_are_skipped_by_name() {
        let dir = folder_with(
            "file,azimuth_deg,elevation_deg,tilt_deg\na.png,1,2,3\nbroken.png,0,0,0\nc.png,4,5,6\n",
            &["a.png", "c.png"],
        );
        std::fs::write(dir.path().join("broken.png"), b"not a png").unwrap();
        let folder = LabeledFolder::read(dir.path()).unwrap();
        let batches: Vec<PreparedBatch> = prepared_batches(&folder, &[0, 1, 2], 4, 2).collect();
        assert_eq!(batches.len(), 2);
        assert_eq!(batches[0].indices, [0]);
        assert_eq!(batches[1].indices, [2]);
        assert_eq!(batches[0].skipped.len(), 1);
        assert!(batches[0].skipped[0].path.ends_with("broken.png"));
        let reason = &batches[0].skipped[0].reason;
        assert!(reason.starts_with("not an image"), "{reason}");
        assert!(batches[1].images.iter().all(|i| i.dimensions() == (4, 4)));
    }
}
