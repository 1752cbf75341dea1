//! The records `ssv-infer predict` writes, one per image: JSON lines or CSV (RFC 4180).
//!
//! The top-level angles are the calibrated viewpoint when the checkpoint has a calibration
//! (docs/method.md, "Evaluation"), else the raw one; `raw` is always V's own frame. Angles are
//! in degrees.

use std::borrow::Cow;
use std::io::{self, Write};

use serde::Serialize;

use crate::crop::PixelBox;
use crate::predictor::{AngleOutputs, HeadOutputs, Prediction};
use crate::Viewpoint;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Format {
    /// One JSON object per line.
    #[default]
    Jsonl,
    /// A header row, then one row per image.
    Csv,
}

#[derive(Serialize)]
struct Degrees {
    azimuth_deg: f64,
    elevation_deg: f64,
    tilt_deg: f64,
}

impl From<Viewpoint> for Degrees {
    fn from(v: Viewpoint) -> Self {
        let [azimuth_deg, elevation_deg, tilt_deg] = v.to_deg();
        Self {
            azimuth_deg,
            elevation_deg,
            tilt_deg,
        }
    }
}

#[derive(Serialize)]
struct JsonRecord<'a> {
    path: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    id: Option<&'a str>,
    #[serde(rename = "box", skip_serializing_if = "Option::is_none")]
    bbox: Option<[f64; 4]>,
    #[serde(flatten)]
    viewpoint: Degrees,
    raw: Degrees,
    #[serde(skip_serializing_if = "Option::is_none")]
    head: Option<&'a HeadOutputs>,
}

/// Writes records in one format; the CSV header is written on creation.
#[derive(Debug)]
pub struct RecordWriter<W: Write> {
    out: W,
    format: Format,
    with_head: bool,
    style_dim: usize,
    boxes: bool,
}

/// The box a record is about (`predict --boxes`), and its id when the box file gives one.
#[derive(Debug, Clone, Copy)]
pub struct BoxRef<'a> {
    pub bbox: &'a PixelBox,
    pub id: Option<&'a str>,
}

impl<W: Write> RecordWriter<W> {
    /// `style_dim` is the model's style size: the number of CSV `style_*` columns; `boxes`
    /// adds the `id` and `box_*` columns; `header` writes the CSV header (not when continuing
    /// an earlier output).
    pub fn new(
        mut out: W,
        format: Format,
        (with_head, style_dim): (bool, usize),
        boxes: bool,
        header: bool,
    ) -> io::Result<Self> {
        if format == Format::Csv && header {
            writeln!(out, "{}", csv_header(with_head, style_dim, boxes).join(","))?;
        }
        Ok(Self {
            out,
            format,
            with_head,
            style_dim,
            boxes,
        })
    }

    /// One record; `bbox` is given when the writer was made for boxes.
    pub fn write(
        &mut self,
        path: &str,
        prediction: &Prediction,
        bbox: Option<BoxRef>,
    ) -> io::Result<()> {
        match self.format {
            Format::Jsonl => {
                let record = JsonRecord {
                    path,
                    id: bbox.and_then(|b| b.id),
                    bbox: bbox.map(|b| [b.bbox.x0, b.bbox.y0, b.bbox.x1, b.bbox.y1]),
                    viewpoint: prediction.viewpoint().into(),
                    raw: prediction.raw.into(),
                    head: self.with_head.then_some(&prediction.head),
                };
                serde_json::to_writer(&mut self.out, &record)?;
                writeln!(self.out)
            }
            Format::Csv => {
                let head = &prediction.head;
                if self.with_head && head.style.len() != self.style_dim {
                    return Err(io::Error::new(
                        io::ErrorKind::InvalidData,
                        format!(
                            "a style of {} values for {} columns",
                            head.style.len(),
                            self.style_dim
                        ),
                    ));
                }
                let mut row = vec![csv_field(path).into_owned()];
                if self.boxes {
                    let b = bbox.ok_or_else(|| {
                        io::Error::new(io::ErrorKind::InvalidData, "a record without its box")
                    })?;
                    row.push(csv_field(b.id.unwrap_or("")).into_owned());
                    let c = b.bbox;
                    row.extend([c.x0, c.y0, c.x1, c.y1].map(|v| v.to_string()));
                }
                let angles = prediction
                    .viewpoint()
                    .to_deg()
                    .into_iter()
                    .chain(prediction.raw.to_deg());
                row.extend(angles.map(|a| a.to_string()));
                if self.with_head {
                    row.push(head.score.to_string());
                    row.extend(head.style.iter().map(f32::to_string));
                    for angle in [&head.azimuth, &head.elevation, &head.tilt] {
                        row.extend(angle_values(angle).map(|v| v.to_string()));
                    }
                }
                writeln!(self.out, "{}", row.join(","))
            }
        }
    }

    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    pub fn into_inner(self) -> W {
        self.out
    }
}

fn angle_values(angle: &AngleOutputs) -> impl Iterator<Item = f32> + '_ {
    angle.log_ccss.iter().chain(&angle.sign_logits).copied()
}

/// The CSV columns: `path`, with boxes `id` and `box_{x0,y0,x1,y1}`, the viewpoint, `raw_*`,
/// and with head outputs `score`, `style_0..`, and per angle `{angle}_log_ccss_{0,1}`,
/// `{angle}_sign_logit_{0..3}`.
pub fn csv_header(with_head: bool, style_dim: usize, boxes: bool) -> Vec<String> {
    let angles = ["azimuth", "elevation", "tilt"];
    let mut header = vec!["path".to_string()];
    if boxes {
        header.extend(["id", "box_x0", "box_y0", "box_x1", "box_y1"].map(String::from));
    }
    header.extend(angles.map(|a| format!("{a}_deg")));
    header.extend(angles.map(|a| format!("raw_{a}_deg")));
    if with_head {
        header.push("score".into());
        header.extend((0..style_dim).map(|i| format!("style_{i}")));
        for a in angles {
            header.extend((0..2).map(|i| format!("{a}_log_ccss_{i}")));
            header.extend((0..4).map(|i| format!("{a}_sign_logit_{i}")));
        }
    }
    header
}

/// RFC 4180: a field holding a comma, a quote or a line break is quoted, quotes doubled.
pub fn csv_field(field: &str) -> Cow<'_, str> {
    if field.contains([',', '"', '\n', '\r']) {
        Cow::Owned(format!("\"{}\"", field.replace('"', "\"\"")))
    } else {
        Cow::Borrowed(field)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prediction(calibrated: bool) -> Prediction {
        let angle = |k: f32| AngleOutputs {
            log_ccss: [-0.1 * k, -2.0 * k],
            sign_logits: [k, -k, 0.5, 2.0],
        };
        Prediction {
            raw: Viewpoint::from_deg(10.0, -20.0, 30.0),
            calibrated: calibrated.then(|| Viewpoint::from_deg(11.0, -22.0, 33.0)),
            head: HeadOutputs {
                score: 0.25,
                style: vec![1.0, -0.5, 0.125],
                azimuth: angle(1.0),
                elevation: angle(2.0),
                tilt: angle(3.0),
            },
        }
    }

    fn lines(format: Format, with_head: bool, records: &[(&str, Prediction)]) -> Vec<String> {
        let mut w = RecordWriter::new(Vec::new(), format, (with_head, 3), false, true).unwrap();
        for (path, p) in records {
            w.write(path, p, None).unwrap();
        }
        String::from_utf8(w.into_inner())
            .unwrap()
            .lines()
            .map(String::from)
            .collect()
    }

    fn close(a: &serde_json::Value, b: f64) -> bool {
        (a.as_f64().unwrap() - b).abs() < 1e-9
    }

    #[test]
    fn json_lines_have_the_documented_keys_in_order() {
        let out = lines(
            Format::Jsonl,
            false,
            &[("a.png", prediction(false)), ("b.png", prediction(true))],
        );
        assert_eq!(out.len(), 2);
        let a: serde_json::Value = serde_json::from_str(&out[0]).unwrap();
        let keys: Vec<&str> = a.as_object().unwrap().keys().map(String::as_str).collect();
        // serde_json's map is sorted unless preserve_order: check the raw text's order instead
        assert_eq!(keys.len(), 5);
        let order: Vec<usize> = [
            "\"path\"",
            "\"azimuth_deg\"",
            "\"elevation_deg\"",
            "\"tilt_deg\"",
            "\"raw\"",
        ]
        .iter()
        .map(|k| out[0].find(k).unwrap())
        .collect();
        assert!(order.windows(2).all(|w| w[0] < w[1]), "{}", out[0]);
        assert_eq!(a["path"], "a.png");
        // uncalibrated: top level = raw
        assert!(close(&a["azimuth_deg"], 10.0) && close(&a["raw"]["azimuth_deg"], 10.0));
        assert!(close(&a["tilt_deg"], 30.0) && close(&a["raw"]["elevation_deg"], -20.0));
        let b: serde_json::Value = serde_json::from_str(&out[1]).unwrap();
        assert!(close(&b["elevation_deg"], -22.0) && close(&b["raw"]["elevation_deg"], -20.0));
        assert!(b.get("head").is_none());
    }

    #[test]
    fn json_head_outputs_are_complete() {
        let out = lines(Format::Jsonl, true, &[("x", prediction(false))]);
        let v: serde_json::Value = serde_json::from_str(&out[0]).unwrap();
        let head = &v["head"];
        assert_eq!(head["score"], 0.25);
        assert_eq!(head["style"], serde_json::json!([1.0, -0.5, 0.125]));
        // f32 values print in their shortest form (-0.2, not -0.20000000298023224)
        assert_eq!(
            head["elevation"]["log_ccss"],
            serde_json::json!([-0.2, -4.0])
        );
        assert_eq!(
            head["tilt"]["sign_logits"],
            serde_json::json!([3.0, -3.0, 0.5, 2.0])
        );
        // and it round-trips into the library type
        let back: HeadOutputs = serde_json::from_value(head.clone()).unwrap();
        assert_eq!(back, prediction(false).head);
    }

    #[test]
    fn csv_rows_match_the_header() {
        let out = lines(Format::Csv, false, &[("a,b \"c\".png", prediction(true))]);
        assert_eq!(out[0], "path,azimuth_deg,elevation_deg,tilt_deg,raw_azimuth_deg,raw_elevation_deg,raw_tilt_deg");
        assert!(
            out[1].starts_with("\"a,b \"\"c\"\".png\",11,"),
            "{}",
            out[1]
        );
        let values: Vec<f64> = out[1]
            .rsplitn(7, ',')
            .take(6)
            .map(|v| v.parse().unwrap())
            .collect();
        let expected = [30.0, -20.0, 10.0, 33.0, -22.0, 11.0]; // reversed
        for (v, e) in values.iter().zip(expected) {
            assert!((v - e).abs() < 1e-9, "{values:?}");
        }

        let out = lines(
            Format::Csv,
            true,
            &[("p", prediction(false)), ("q", prediction(false))],
        );
        assert_eq!(out.len(), 3);
        let header: Vec<&str> = out[0].split(',').collect();
        assert_eq!(header.len(), 7 + 1 + 3 + 3 * 6);
        assert_eq!(
            &header[7..12],
            [
                "score",
                "style_0",
                "style_1",
                "style_2",
                "azimuth_log_ccss_0"
            ]
        );
        assert_eq!(header.last(), Some(&"tilt_sign_logit_3"));
        let row: Vec<&str> = out[2].split(',').collect();
        assert_eq!(row.len(), header.len());
        let col = |name: &str| {
            row[header.iter().position(|h| *h == name).unwrap()]
                .parse::<f32>()
                .unwrap()
        };
        assert_eq!(col("score"), 0.25);
        assert_eq!(col("style_1"), -0.5);
        assert_eq!(col("elevation_log_ccss_1"), -4.0);
        assert_eq!(col("tilt_sign_logit_0"), 3.0);
    }

    #[test]
    fn csv_quoting() {
        assert_eq!(csv_field("plain.png"), "plain.png");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(csv_field("two\nlines"), "\"two\nlines\"");
    }
}
