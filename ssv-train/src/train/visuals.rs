//! Pictures a person can look at: sample grids, viewpoint sweeps, loss curves.
//!
//! GAN losses say little about whether training works; looking at S's samples and at a sweep of
//! one viewpoint angle does. Every file is written atomically (to a temporary file beside it,
//! then renamed), so a viewer refreshing the picture while training runs, or a run killed
//! mid-write, never sees a half-written file.

use std::io::{Cursor, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

use candle_core::{DType, Device, Tensor};
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, ImageError, ImageFormat, Rgb, RgbImage};
use plotters::prelude::*;
use plotters::style::FontStyle;

/// The gap, in pixels, between the images of a grid.
pub const GRID_GAP: u32 = 2;
/// The gap's colour: white separates dark and mid-tone samples (faces, cars) clearly.
pub const GRID_GAP_COLOUR: Rgb<u8> = Rgb([255, 255, 255]);
/// Size of the loss plot, in pixels.
pub const PLOT_SIZE: (u32, u32) = (900, 500);

/// DejaVu Sans, bundled because plotters' `ab_glyph` text backend draws only fonts registered
/// with it, and a training machine may have no fonts installed (licence beside it in `assets/`).
static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// Why a picture could not be written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum VisualsError {
    #[error("{path}: cannot write")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: cannot encode the image")]
    Encode { path: PathBuf, source: ImageError },
    /// The images to draw were not a valid `(N, 3, H, W)` tensor.
    #[error("{path}: cannot read the images")]
    Tensor {
        path: PathBuf,
        source: candle_core::Error,
    },
    #[error("{path}: an animation needs at least one frame")]
    NoFrames { path: PathBuf },
    #[error("{path}: frame {index} is {got:?} pixels, frame 0 is {expected:?}")]
    FrameSize {
        path: PathBuf,
        index: usize,
        expected: (u32, u32),
        got: (u32, u32),
    },
    #[error("{path}: cannot draw the plot: {detail}")]
    Plot { path: PathBuf, detail: String },
}

/// Lays out `images` (`(N, 3, H, W)`, values in [-1, 1], clamped) in rows of `columns`, with
/// [`GRID_GAP`] pixels of [`GRID_GAP_COLOUR`] between them; the last row may be short.
///
/// A value `v` becomes the 8-bit `round((v + 1) * 127.5)`, the inverse of the loader's scaling.
pub fn image_grid(images: &Tensor, columns: usize) -> candle_core::Result<RgbImage> {
    let (n, channels, height, width) = images.dims4()?;
    if channels != 3 {
        candle_core::bail!("image_grid: expected 3 channels, got {channels}");
    }
    if n == 0 || columns == 0 || height == 0 || width == 0 {
        candle_core::bail!("image_grid: nothing to draw ({n} images, {columns} columns)");
    }
    let data: Vec<f32> = images
        .to_device(&Device::Cpu)?
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    let columns = columns.min(n);
    let rows = n.div_ceil(columns);
    let cell = |count: usize, side: usize| (count * side + (count - 1) * GRID_GAP as usize) as u32;
    let mut grid = RgbImage::from_pixel(cell(columns, width), cell(rows, height), GRID_GAP_COLOUR);
    let plane = height * width;
    for (i, image) in data.chunks_exact(3 * plane).enumerate() {
        let left = ((i % columns) * (width + GRID_GAP as usize)) as u32;
        let top = ((i / columns) * (height + GRID_GAP as usize)) as u32;
        for y in 0..height {
            for x in 0..width {
                let at = y * width + x;
                let px = [0, 1, 2].map(|c| to_u8(image[c * plane + at]));
                grid.put_pixel(left + x as u32, top + y as u32, Rgb(px));
            }
        }
    }
    Ok(grid)
}

/// `[-1, 1]` to `0..=255`; NaN becomes 0.
fn to_u8(v: f32) -> u8 {
    ((v.clamp(-1.0, 1.0) + 1.0) * 127.5).round() as u8
}

/// [`image_grid`], written to `path` as PNG.
pub fn save_grid(path: &Path, images: &Tensor, columns: usize) -> Result<(), VisualsError> {
    let grid = image_grid(images, columns).map_err(|source| VisualsError::Tensor {
        path: path.into(),
        source,
    })?;
    write_atomically(path, &encode_png(path, &grid)?)
}

/// Writes `frames` as an animated GIF that loops forever, each frame shown `delay_ms`
/// milliseconds (GIF stores hundredths of a second, and many viewers slow frames under 20 ms).
///
/// All frames must have the size of the first. Colours are reduced to each frame's 256-colour
/// palette (GIF's limit), which is plenty to judge a viewpoint sweep.
pub fn save_gif(path: &Path, frames: &[RgbImage], delay_ms: u32) -> Result<(), VisualsError> {
    let Some(first) = frames.first() else {
        return Err(VisualsError::NoFrames { path: path.into() });
    };
    if let Some((index, other)) = frames
        .iter()
        .enumerate()
        .find(|(_, f)| f.dimensions() != first.dimensions())
    {
        return Err(VisualsError::FrameSize {
            path: path.into(),
            index,
            expected: first.dimensions(),
            got: other.dimensions(),
        });
    }
    let encode_error = |source| VisualsError::Encode {
        path: path.into(),
        source,
    };
    let mut bytes = Vec::new();
    {
        // speed 10: the gif crate's recommended quantiser setting; 1 (the default of `new`) is
        // much slower for no visible gain on rendered samples (docs/performance.md)
        let mut encoder = GifEncoder::new_with_speed(&mut bytes, 10);
        encoder.set_repeat(Repeat::Infinite).map_err(encode_error)?;
        let delay = Delay::from_numer_denom_ms(delay_ms, 1);
        encoder
            .encode_frames(frames.iter().map(|f| {
                let rgba = image::DynamicImage::ImageRgb8(f.clone()).into_rgba8();
                Frame::from_parts(rgba, 0, 0, delay)
            }))
            .map_err(encode_error)?;
    }
    write_atomically(path, &bytes)
}

/// A named curve of `(step, value)` points.
pub type Series = (String, Vec<(f64, f64)>);

/// Plots the named `series` of `(step, value)` points as lines on one chart, [`PLOT_SIZE`]
/// pixels, with a legend, and writes it to `path` as PNG.
///
/// Non-finite points (a diverged loss) are left out rather than failing the plot, a series with
/// one point is drawn as a dot, and with no finite point at all the chart says "no data".
pub fn plot_losses(path: &Path, series: &[Series]) -> Result<(), VisualsError> {
    let plot_error = |detail: String| VisualsError::Plot {
        path: path.into(),
        detail,
    };
    register_font().map_err(plot_error)?;
    let finite: Vec<(&str, Vec<(f64, f64)>)> = series
        .iter()
        .map(|(name, points)| {
            let kept = points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect();
            (name.as_str(), kept)
        })
        .collect();
    let all = finite.iter().flat_map(|(_, points)| points.iter().copied());
    let (x_range, y_range) = match bounds(all.clone().map(|p| p.0)).zip(bounds(all.map(|p| p.1))) {
        Some((x, y)) => (x, pad(y)),
        None => ((0.0, 1.0), (0.0, 1.0)),
    };
    let (width, height) = PLOT_SIZE;
    let mut buffer = vec![0u8; width as usize * height as usize * 3];
    draw_plot(&mut buffer, &finite, x_range, y_range).map_err(plot_error)?;
    let image = RgbImage::from_raw(width, height, buffer).expect("buffer of the plot's size");
    write_atomically(path, &encode_png(path, &image)?)
}

/// Draws into an RGB buffer of [`PLOT_SIZE`]; errors as text (plotters' error type borrows the
/// backend's).
fn draw_plot(
    buffer: &mut [u8],
    series: &[(&str, Vec<(f64, f64)>)],
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> Result<(), String> {
    let text = |e: &dyn std::fmt::Display| e.to_string();
    let root = BitMapBackend::with_buffer(buffer, PLOT_SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| text(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption("training losses", ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| text(&e))?;
    // whole steps, unless the range is too short for them to tell the ticks apart
    let whole = |x: &f64| format!("{x:.0}");
    let mut mesh = chart.configure_mesh();
    if x1 - x0 >= 10.0 {
        mesh.x_label_formatter(&whole);
    }
    mesh.x_desc("step")
        .y_desc("loss")
        .draw()
        .map_err(|e| text(&e))?;
    for (i, (name, points)) in series.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        let style = colour.stroke_width(2);
        chart
            .draw_series(LineSeries::new(points.iter().copied(), style))
            .map_err(|e| text(&e))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        if points.len() == 1 {
            chart
                .draw_series(points.iter().map(|&p| Circle::new(p, 4, colour.filled())))
                .map_err(|e| text(&e))?;
        }
    }
    if series.iter().all(|(_, points)| points.is_empty()) {
        let (w, h) = PLOT_SIZE;
        root.draw(&Text::new(
            "no data",
            (w as i32 / 2 - 30, h as i32 / 2),
            ("sans-serif", 20),
        ))
        .map_err(|e| text(&e))?;
    }
    if !series.is_empty() {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| text(&e))?;
    }
    root.present().map_err(|e| text(&e))
}

/// Ten distinguishable line colours (matplotlib's `tab10`).
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// `(min, max)` of the values, widened to a non-empty range; `None` without values.
fn bounds(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if lo > hi {
        return None;
    }
    Some(match lo == hi {
        true => {
            let half = (lo.abs() * 0.1).max(1.0);
            (lo - half, hi + half)
        }
        false => (lo, hi),
    })
}

/// 5% headroom above and below, so curves do not run along the frame.
fn pad((lo, hi): (f64, f64)) -> (f64, f64) {
    let margin = (hi - lo) * 0.05;
    (lo - margin, hi + margin)
}

/// Registers [`FONT`] as plotters' "sans-serif", once per process.
fn register_font() -> Result<(), String> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
                .map_err(|_| "the bundled font DejaVuSans.ttf is invalid".to_string())
        })
        .clone()
}

fn encode_png(path: &Path, image: &RgbImage) -> Result<Vec<u8>, VisualsError> {
    let mut bytes = Cursor::new(Vec::new());
    image
        .write_to(&mut bytes, ImageFormat::Png)
        .map_err(|source| VisualsError::Encode {
            path: path.into(),
            source,
        })?;
    Ok(bytes.into_inner())
}

/// Writes `bytes` to a hidden temporary file in `path`'s folder, flushes it to disk and renames
/// it over `path` (atomic on one file system). The temporary name is unique per process and
/// call, so concurrent writers of the same picture cannot interleave.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), VisualsError> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let io_error = |source| VisualsError::Io {
        path: path.into(),
        source,
    };
    let name = path.file_name().ok_or_else(|| {
        io_error(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "the path has no file name",
        ))
    })?;
    let temp_name = format!(
        ".{}.{}-{}.tmp",
        name.to_string_lossy(),
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    );
    let temp = path.with_file_name(temp_name);
    let result = (|| {
        let mut file = std::fs::File::create(&temp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&temp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&temp);
    }
    result.map_err(io_error)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_widen_single_values_and_skip_nothing() {
        assert_eq!(bounds([].into_iter()), None);
        assert_eq!(bounds([2.0].into_iter()), Some((1.0, 3.0)));
        assert_eq!(bounds([50.0].into_iter()), Some((45.0, 55.0)));
        assert_eq!(bounds([3.0, -1.0, 2.0].into_iter()), Some((-1.0, 3.0)));
        assert_eq!(to_u8(-1.0), 0);
        assert_eq!(to_u8(1.0), 255);
        assert_eq!(to_u8(7.0), 255);
        assert_eq!(to_u8(0.0), 128);
        assert_eq!(to_u8(f32::NAN), 0);
    }
}
