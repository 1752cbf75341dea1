//! `predict --boxes FILE`: the objects to predict on, as boxes in larger images. FILE is CSV
//! with a header naming the columns `path,x0,y0,x1,y1` and optionally `id` (in any order), or
//! JSON lines with the same fields (told apart by the extension `.jsonl`, `.ndjson` or `.json`,
//! else by a first character `{`). Coordinates are pixels (see [`crate::crop::PixelBox`]);
//! relative paths are relative to FILE's folder. An image may have several boxes.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::crop::PixelBox;

/// One box of the file.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxEntry {
    /// Its line in the file (from 1; the CSV header is line 1).
    pub line: usize,
    pub path: PathBuf,
    pub bbox: PixelBox,
    pub id: Option<String>,
}

/// The file's boxes, and its lines that hold no valid box with why.
#[derive(Debug, Default)]
pub struct BoxFile {
    pub entries: Vec<BoxEntry>,
    pub errors: Vec<(usize, String)>,
}

#[derive(Deserialize)]
struct Row {
    path: String,
    x0: Field,
    y0: Field,
    x1: Field,
    y1: Field,
    #[serde(default)]
    id: Option<Field>,
}

/// A value as written (CSV fields are text; JSON may hold numbers or strings).
#[derive(Deserialize)]
#[serde(untagged)]
enum Field {
    Number(f64),
    Text(String),
}

impl Field {
    fn number(&self, name: &str) -> Result<f64, String> {
        match self {
            Field::Number(v) => Ok(*v),
            Field::Text(t) => t
                .trim()
                .parse()
                .map_err(|_| format!("{name} `{t}` is not a number")),
        }
    }

    fn text(&self) -> String {
        match self {
            Field::Number(v) => v.to_string(),
            Field::Text(t) => t.clone(),
        }
    }
}

/// Reads FILE. An error only when the file cannot be read or its CSV header lacks a column;
/// a bad line is one entry of [`BoxFile::errors`].
pub fn read(file: &Path) -> Result<BoxFile, String> {
    let text = std::fs::read_to_string(file).map_err(|e| format!("{}: {e}", file.display()))?;
    let base = file.parent().unwrap_or(Path::new(""));
    let extension = file.extension().and_then(|e| e.to_str()).unwrap_or("");
    let jsonl =
        matches!(extension, "jsonl" | "ndjson" | "json") || text.trim_start().starts_with('{');
    let rows: Vec<(usize, Result<Row, String>)> = match jsonl {
        true => text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| (i + 1, serde_json::from_str(l).map_err(|e| e.to_string())))
            .collect(),
        false => {
            let mut reader = csv::ReaderBuilder::new()
                .trim(csv::Trim::All)
                .from_reader(text.as_bytes());
            let headers = reader
                .headers()
                .map_err(|e| format!("{}:1: {e}", file.display()))?
                .clone();
            for column in ["path", "x0", "y0", "x1", "y1"] {
                if !headers.iter().any(|h| h == column) {
                    return Err(format!(
                        "{}:1: the header has no `{column}` column (expected path,x0,y0,x1,y1[,id])",
                        file.display()
                    ));
                }
            }
            reader
                .records()
                .map(|record| {
                    let line = record
                        .as_ref()
                        .ok()
                        .and_then(|r| r.position())
                        .map_or(0, |p| p.line() as usize);
                    let row = record
                        .map_err(|e| e.to_string())
                        .and_then(|r| r.deserialize(Some(&headers)).map_err(|e| e.to_string()));
                    (line, row)
                })
                .collect()
        }
    };
    let mut boxes = BoxFile::default();
    for (line, row) in rows {
        match row.and_then(|r| entry(r, line, base)) {
            Ok(e) => boxes.entries.push(e),
            Err(reason) => boxes.errors.push((line, reason)),
        }
    }
    Ok(boxes)
}

fn entry(row: Row, line: usize, base: &Path) -> Result<BoxEntry, String> {
    let bbox = PixelBox::new(
        row.x0.number("x0")?,
        row.y0.number("y0")?,
        row.x1.number("x1")?,
        row.y1.number("y1")?,
    )
    .map_err(|e| e.to_string())?;
    Ok(BoxEntry {
        line,
        path: base.join(&row.path),
        bbox,
        id: row.id.map(|f| f.text()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_and_json_lines_give_the_same_boxes_and_name_bad_lines() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("boxes.csv");
        std::fs::write(
            &csv,
            "id,path,x0,y0,x1,y1\nface-1,a.jpg,10,20,50,60\n2,sub/b.png,0,0,8,8\n\
             3,a.jpg,5,5,5,9\n4,a.jpg,x,0,1,1\n",
        )
        .unwrap();
        let jsonl = dir.path().join("boxes.jsonl");
        std::fs::write(
            &jsonl,
            "{\"path\":\"a.jpg\",\"x0\":10,\"y0\":20,\"x1\":50,\"y1\":60,\"id\":\"face-1\"}\n\
             {\"path\":\"sub/b.png\",\"x0\":0,\"y0\":0,\"x1\":8,\"y1\":8,\"id\":2}\n\
             {\"path\":\"a.jpg\",\"x0\":5,\"y0\":5,\"x1\":5,\"y1\":9}\n\
             {\"path\":\"a.jpg\",\"x0\":\"x\",\"y0\":0,\"x1\":1,\"y1\":1}\n",
        )
        .unwrap();
        for (file, first_line) in [(&csv, 2), (&jsonl, 1)] {
            let boxes = read(file).unwrap();
            assert_eq!(boxes.entries.len(), 2, "{file:?}");
            let a = &boxes.entries[0];
            assert_eq!(a.line, first_line);
            assert_eq!(a.path, dir.path().join("a.jpg"));
            assert_eq!(a.bbox, PixelBox::new(10.0, 20.0, 50.0, 60.0).unwrap());
            assert_eq!(a.id.as_deref(), Some("face-1"));
            assert_eq!(boxes.entries[1].id.as_deref(), Some("2"));
            let lines: Vec<usize> = boxes.errors.iter().map(|(l, _)| *l).collect();
            assert_eq!(
                lines,
                [first_line + 2, first_line + 3],
                "{:?}",
                boxes.errors
            );
            assert!(boxes.errors[0].1.contains("x1 > x0"), "{:?}", boxes.errors);
            assert!(
                boxes.errors[1].1.contains("x0 `x` is not a number"),
                "{:?}",
                boxes.errors
            );
        }
        let no_y1 = dir.path().join("bad.csv");
        std::fs::write(&no_y1, "path,x0,y0,x1\na.jpg,1,2,3\n").unwrap();
        let err = read(&no_y1).unwrap_err();
        assert!(
            err.ends_with(
                "bad.csv:1: the header has no `y1` column (expected path,x0,y0,x1,y1[,id])"
            ),
            "{err}"
        );
    }
}
