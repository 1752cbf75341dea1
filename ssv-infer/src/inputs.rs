//! Turning the command line's PATHs into the list of images to predict on.
//!
//! A file is taken as given, whatever its name. A folder contributes the files in it whose
//! extension (any case) is in [`IMAGE_EXTENSIONS`], sorted by path; hidden entries (names
//! starting with `.`, e.g. macOS `._x.jpg` forks) are skipped, and with `recursive` its
//! sub-folders are searched too (symbolic links to folders are not followed, so a link cycle
//! cannot loop). The order of the PATHs is kept.

use std::io;
use std::path::{Path, PathBuf};

/// Extensions that mark an image file inside a folder.
///
/// ```
/// assert!(ssv_infer::inputs::IMAGE_EXTENSIONS.contains(&"png"));
/// ```
pub const IMAGE_EXTENSIONS: [&str; 8] = ["jpg", "jpeg", "png", "webp", "bmp", "gif", "tif", "tiff"];

/// One image to predict on.
///
/// ```
/// let (inputs, _) = ssv_infer::inputs::collect(&["assets/samples".into()], false);
/// assert_eq!(inputs[0].path, std::path::Path::new("assets/samples/00000.png"));
/// assert_eq!(inputs[0].relative, std::path::Path::new("00000.png"));
/// ```
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Input {
    pub path: PathBuf,
    /// Its path relative to the folder it was found in (its file name when given directly):
    /// overlays are written under this name.
    pub relative: PathBuf,
}

/// A PATH (or an entry below it) that could not be read.
///
/// ```
/// let (inputs, errors) = ssv_infer::inputs::collect(&["no-such-folder".into()], false);
/// assert!(inputs.is_empty());
/// assert_eq!(errors[0].path, std::path::Path::new("no-such-folder"));
/// assert_eq!(errors[0].error.kind(), std::io::ErrorKind::NotFound);
/// ```
#[derive(Debug)]
pub struct InputError {
    pub path: PathBuf,
    pub error: io::Error,
}

/// Whether `path`'s extension, in any case, is one of [`IMAGE_EXTENSIONS`].
///
/// ```
/// use std::path::Path;
/// use ssv_infer::inputs::is_image_name;
/// assert!(is_image_name(Path::new("faces/A.JPG")));
/// assert!(!is_image_name(Path::new("notes.txt")));
/// ```
pub fn is_image_name(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)))
}

/// The images named by `paths`, and the paths that could not be read.
///
/// ```
/// use ssv_infer::inputs::collect;
/// let (inputs, errors) = collect(&["assets/samples".into(), "Cargo.toml".into()], false);
/// // The folder's images sorted by path, then the file as given, whatever its name.
/// assert_eq!(inputs.last().unwrap().relative, std::path::Path::new("Cargo.toml"));
/// assert!(inputs.len() > 1 && errors.is_empty());
/// ```
pub fn collect(paths: &[PathBuf], recursive: bool) -> (Vec<Input>, Vec<InputError>) {
    let mut inputs = Vec::new();
    let mut errors = Vec::new();
    for path in paths {
        match std::fs::metadata(path) {
            Ok(meta) if meta.is_dir() => {
                let mut found = Vec::new();
                scan(path, recursive, &mut found, &mut errors);
                found.sort();
                inputs.extend(found.into_iter().map(|p| {
                    Input {
                        relative: p
                            .strip_prefix(path)
                            .map_or_else(|_| p.clone(), Path::to_path_buf),
                        path: p,
                    }
                }));
            }
            Ok(_) => inputs.push(Input {
                relative: path.file_name().map_or_else(|| path.clone(), PathBuf::from),
                path: path.clone(),
            }),
            Err(error) => errors.push(InputError {
                path: path.clone(),
                error,
            }),
        }
    }
    (inputs, errors)
}

fn scan(dir: &Path, recursive: bool, found: &mut Vec<PathBuf>, errors: &mut Vec<InputError>) {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(error) => {
            return errors.push(InputError {
                path: dir.into(),
                error,
            })
        }
    };
    for entry in entries {
        let entry = match entry {
            Ok(entry) => entry,
            Err(error) => {
                errors.push(InputError {
                    path: dir.into(),
                    error,
                });
                continue;
            }
        };
        if entry.file_name().to_string_lossy().starts_with('.') {
            continue;
        }
        let path = entry.path();
        match entry.file_type() {
            Ok(t) if t.is_dir() => {
                if recursive {
                    scan(&path, recursive, found, errors);
                }
            }
            // `path.is_file()` follows a symbolic link to a file
            Ok(_) if is_image_name(&path) && path.is_file() => found.push(path),
            Ok(_) => {}
            Err(error) => errors.push(InputError { path, error }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folders_are_filtered_sorted_and_searched_recursively_on_request() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        for name in [
            "b.png",
            "a.JPG",
            "c.txt",
            ".hidden.png",
            "sub/z.webp",
            "sub/deeper/y.tiff",
            "d.gif",
        ] {
            let p = root.join(name);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, b"x").unwrap();
        }
        let names = |inputs: &[Input]| -> Vec<String> {
            inputs
                .iter()
                .map(|i| i.relative.to_string_lossy().into_owned())
                .collect()
        };
        let (flat, errors) = collect(&[root.to_path_buf()], false);
        assert!(errors.is_empty());
        assert_eq!(names(&flat), ["a.JPG", "b.png", "d.gif"]);
        assert_eq!(flat[0].path, root.join("a.JPG"));

        let (deep, _) = collect(&[root.to_path_buf()], true);
        assert_eq!(
            names(&deep),
            ["a.JPG", "b.png", "d.gif", "sub/deeper/y.tiff", "sub/z.webp"]
        );

        // explicit files are kept whatever their name, in command-line order, with errors apart
        let args = [
            root.join("c.txt"),
            root.join("missing.png"),
            root.join("sub"),
        ];
        let (inputs, errors) = collect(&args, false);
        assert_eq!(names(&inputs), ["c.txt", "z.webp"]);
        assert_eq!(errors.len(), 1);
        assert_eq!(errors[0].path, root.join("missing.png"));
        assert_eq!(errors[0].error.kind(), io::ErrorKind::NotFound);
    }
}
