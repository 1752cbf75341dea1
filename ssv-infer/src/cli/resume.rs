//! Large collections: `predict --shard K/N` takes the K-th of N contiguous slices of the input
//! list, so that a job array (Slurm, Kubernetes Jobs, GNU parallel) spreads a collection over
//! machines with no coordinator; `--skip-existing OUT` leaves out the paths an earlier run
//! already recorded in OUT, so that an interrupted run continues where it stopped.

use std::collections::HashSet;
use std::ops::Range;
use std::path::Path;
use std::str::FromStr;

/// The K-th (from 1) of N slices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let parse = |part: &str| part.trim().parse::<usize>().ok();
        match s.split_once('/').map(|(k, n)| (parse(k), parse(n))) {
            Some((Some(index), Some(count))) if (1..=count).contains(&index) => {
                Ok(Self { index, count })
            }
            _ => Err(format!(
                "expected K/N with 1 <= K <= N (e.g. 3/8), got `{s}`"
            )),
        }
    }
}

impl Shard {
    /// This shard's indices into a list of `len` items: shards 1..=N in order cover `0..len`
    /// exactly once, in contiguous runs whose sizes differ by at most one.
    pub fn range(&self, len: usize) -> Range<usize> {
        (self.index - 1) * len / self.count..self.index * len / self.count
    }
}

/// The paths recorded in an earlier `predict` output, JSON lines or CSV (told apart by the
/// first line: CSV starts with its `path,` header). A missing file records nothing. A last
/// line cut short by an interrupted run (a JSON line that does not parse; any CSV row without
/// its newline) is not counted, and a line that is no record is ignored; both are reported.
pub fn recorded_paths(file: &Path) -> Result<Recorded, String> {
    let text = match std::fs::read_to_string(file) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Recorded::default()),
        Err(e) => return Err(format!("{}: {e}", file.display())),
    };
    let csv = text.starts_with("path,");
    let complete = text.is_empty() || text.ends_with('\n');
    let last_line = text.lines().count();
    let mut recorded = Recorded {
        csv,
        needs_newline: !complete,
        ..Recorded::default()
    };
    if csv {
        let mut reader = csv::ReaderBuilder::new()
            .flexible(true)
            .from_reader(text.as_bytes());
        for record in reader.records() {
            let (line, path) = match record {
                Ok(r) => (
                    r.position().map_or(0, |p| p.line() as usize),
                    r.get(0).filter(|p| !p.is_empty()).map(str::to_string),
                ),
                Err(e) => (e.position().map_or(0, |p| p.line() as usize), None),
            };
            match path {
                // Any CSV row without its newline may have lost fields.
                _ if line == last_line && !complete => recorded.cut_short = true,
                Some(path) => {
                    recorded.paths.insert(path);
                }
                None => recorded.ignored_lines.push(line),
            }
        }
        return Ok(recorded);
    }
    for (i, line) in text.lines().enumerate() {
        let path = serde_json::from_str::<serde_json::Value>(line)
            .ok()
            .and_then(|v| v.get("path")?.as_str().map(str::to_string));
        match path {
            Some(path) => {
                recorded.paths.insert(path);
            }
            None if i + 1 == last_line && !complete => recorded.cut_short = true,
            None if line.trim().is_empty() => {}
            None => recorded.ignored_lines.push(i + 1),
        }
    }
    Ok(recorded)
}

/// What an earlier output holds.
#[derive(Debug, Default)]
pub struct Recorded {
    pub paths: HashSet<String>,
    /// The output is CSV (so a continuation writes no second header).
    pub csv: bool,
    /// Its last line was cut short and is not counted.
    pub cut_short: bool,
    /// It does not end with a newline: a continuation starts with one, so that its first record
    /// gets a line of its own.
    pub needs_newline: bool,
    /// Lines (from 1) that are no record of `predict`.
    pub ignored_lines: Vec<usize>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_every_index_once_in_order() {
        for len in [0, 1, 7, 10, 101] {
            for count in 1..=8 {
                let covered: Vec<usize> = (1..=count)
                    .flat_map(|index| Shard { index, count }.range(len))
                    .collect();
                assert_eq!(covered, (0..len).collect::<Vec<_>>(), "{len} in {count}");
            }
        }
        assert_eq!("2/3".parse(), Ok(Shard { index: 2, count: 3 }));
        for bad in ["0/3", "4/3", "3", "a/b", "1/0"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn recorded_paths_of_json_lines_and_csv_with_a_cut_last_line() {
        let dir = tempfile::tempdir().unwrap();
        let jsonl = dir.path().join("out.jsonl");
        std::fs::write(
            &jsonl,
            "{\"path\":\"a.png\",\"azimuth_deg\":1}\n{\"path\":\"b.p",
        )
        .unwrap();
        let r = recorded_paths(&jsonl).unwrap();
        assert_eq!(r.paths, HashSet::from(["a.png".to_string()]));
        assert!(r.cut_short && r.needs_newline && !r.csv);

        let csv = dir.path().join("out.csv");
        std::fs::write(&csv, "path,azimuth_deg\n\"x, \"\"y\"\".png\",1\nz.png,2\n").unwrap();
        let r = recorded_paths(&csv).unwrap();
        let want = HashSet::from(["x, \"y\".png".to_string(), "z.png".to_string()]);
        assert_eq!(r.paths, want);
        assert!(r.csv && !r.cut_short);

        std::fs::write(
            &jsonl,
            "{\"path\":\"a.png\"}\nnot json\n{\"path\":\"c.png\"}",
        )
        .unwrap();
        let r = recorded_paths(&jsonl).unwrap();
        assert_eq!(r.ignored_lines, [2]);
        // A JSON line that parses is whole, newline or not; a continuation starts a new line.
        assert_eq!(r.paths.len(), 2);
        assert!(!r.cut_short && r.needs_newline);
        assert!(recorded_paths(&dir.path().join("missing.jsonl"))
            .unwrap()
            .paths
            .is_empty());
    }
}
