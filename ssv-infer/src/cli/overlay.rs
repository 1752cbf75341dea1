//! Pose overlays as in the paper's Figure 7: the three object axes drawn from the image's
//! centre, x red, y green, z blue.
//!
//! Projection convention: axis `k` of the object is column `k` of `R(v)` (docs/method.md,
//! "Angles and rotations"), expressed in camera coordinates `x` right, `y` down, `z` away from
//! the viewer, the order of S's volume (`x` over W, `y` over H, `z` over D, the camera looking
//! along D). Orthographic projection drops `z`: the axis ends at
//! `centre + L * (R[0][k], R[1][k])` pixels, with `L = 0.4 * min(width, height)`. So at `v = 0`
//! x points right, y points down and z, pointing into the picture, is a dot. Axes are drawn
//! farthest first, so nearer ones stay on top.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use image::{DynamicImage, Rgb, RgbImage};
use ssv_core::rotation::rotation_matrix;

use crate::crop::PixelBox;
use crate::inputs::Input;
use crate::preprocess::to_rgb8_over_black;
use crate::Viewpoint;

pub const AXIS_COLOURS: [Rgb<u8>; 3] = [Rgb([230, 25, 25]), Rgb([25, 200, 25]), Rgb([30, 60, 240])];

/// Each axis's camera-frame direction `[x, y, z]` (a column of `R(v)`).
pub fn axes(viewpoint: &Viewpoint) -> [[f64; 3]; 3] {
    let r = rotation_matrix(viewpoint);
    [0, 1, 2].map(|k| [r[(0, k)], r[(1, k)], r[(2, k)]])
}

/// The image (alpha over black, 8-bit RGB, original size) with the axes drawn on it.
pub fn draw_axes(image: &DynamicImage, viewpoint: &Viewpoint) -> RgbImage {
    let mut canvas = to_rgb8_over_black(image);
    let (w, h) = canvas.dimensions();
    let side = f64::from(w.min(h));
    let centre = (f64::from(w) / 2.0, f64::from(h) / 2.0);
    draw_axes_at(&mut canvas, viewpoint, centre, side);
    canvas
}

/// The whole image with the object's box outlined (white) and the axes drawn at its centre,
/// sized to it (`predict --boxes`).
pub fn draw_box_axes(image: &DynamicImage, viewpoint: &Viewpoint, bbox: &PixelBox) -> RgbImage {
    let mut canvas = to_rgb8_over_black(image);
    let side = (bbox.x1 - bbox.x0).max(bbox.y1 - bbox.y0);
    let radius = (side / 150.0).max(1.0);
    let corners = [
        (bbox.x0, bbox.y0),
        (bbox.x1, bbox.y0),
        (bbox.x1, bbox.y1),
        (bbox.x0, bbox.y1),
    ];
    for k in 0..4 {
        let white = Rgb([255, 255, 255]);
        draw_segment(&mut canvas, corners[k], corners[(k + 1) % 4], radius, white);
    }
    let centre = ((bbox.x0 + bbox.x1) / 2.0, (bbox.y0 + bbox.y1) / 2.0);
    draw_axes_at(&mut canvas, viewpoint, centre, side);
    canvas
}

/// The three axes from `centre`, each `0.4 side` long, the farthest first.
fn draw_axes_at(canvas: &mut RgbImage, viewpoint: &Viewpoint, centre: (f64, f64), side: f64) {
    let length = 0.4 * side;
    let radius = (side / 100.0).max(1.0);
    let axes = axes(viewpoint);
    let mut order = [0, 1, 2];
    order.sort_by(|&a, &b| axes[b][2].total_cmp(&axes[a][2]));
    for k in order {
        let end = (
            centre.0 + length * axes[k][0],
            centre.1 + length * axes[k][1],
        );
        draw_segment(canvas, centre, end, radius, AXIS_COLOURS[k]);
    }
}

/// Draws the axes on `image` and writes it to `path` as PNG, creating its folder.
pub fn save(image: &DynamicImage, viewpoint: &Viewpoint, path: &Path) -> image::ImageResult<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)?;
    }
    draw_axes(image, viewpoint).save_with_format(path, image::ImageFormat::Png)
}

/// Paints every pixel whose centre lies within `radius` of the segment `a`-`b` (a thick line
/// with round caps). Pixel `(x, y)` covers `[x, x + 1) x [y, y + 1)`.
pub fn draw_segment(
    canvas: &mut RgbImage,
    a: (f64, f64),
    b: (f64, f64),
    radius: f64,
    colour: Rgb<u8>,
) {
    let (w, h) = canvas.dimensions();
    if w == 0 || h == 0 {
        return;
    }
    let range = |lo: f64, hi: f64, n: u32| {
        let first = (lo - radius - 0.5).floor().max(0.0) as u32;
        let last = ((hi + radius - 0.5).ceil().max(0.0) as u32).min(n - 1);
        first..=last
    };
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    for y in range(a.1.min(b.1), a.1.max(b.1), h) {
        for x in range(a.0.min(b.0), a.0.max(b.0), w) {
            let (px, py) = (f64::from(x) + 0.5 - a.0, f64::from(y) + 0.5 - a.1);
            let t = if len2 > 0.0 {
                ((px * dx + py * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (ex, ey) = (px - t * dx, py - t * dy);
            if ex * ex + ey * ey <= radius * radius {
                canvas.put_pixel(x, y, colour);
            }
        }
    }
}

/// Where each input's overlay goes under `dir`: its relative path with a `.png` extension. A
/// name already taken (by an earlier input, as `x.jpg` and `x.png` would be, or by an input
/// file itself, so no input is overwritten) gets `-2`, `-3`, ... before the extension.
pub fn overlay_paths(inputs: &[Input], dir: &Path) -> Vec<PathBuf> {
    let absolute = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let mut taken: HashSet<PathBuf> = inputs.iter().map(|i| absolute(&i.path)).collect();
    inputs
        .iter()
        .map(|input| {
            let base = dir.join(&input.relative).with_extension("png");
            let stem = base
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let candidate = |n: usize| match n {
                1 => base.clone(),
                n => base.with_file_name(format!("{stem}-{n}.png")),
            };
            let path = (1..)
                .map(candidate)
                .find(|p| !taken.contains(&absolute(p)))
                .expect("an unbounded range has a free name");
            taken.insert(absolute(&path));
            path
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thick_segment_covers_the_pixels_within_its_radius() {
        let mut canvas = RgbImage::new(20, 10);
        let red = Rgb([255, 0, 0]);
        draw_segment(&mut canvas, (2.0, 5.0), (17.0, 5.0), 1.5, red);
        for (x, y, p) in canvas.enumerate_pixels() {
            // naive reference: distance from the pixel centre to the horizontal segment
            let (cx, cy) = (x as f64 + 0.5, y as f64 + 0.5);
            let nearest_x = cx.clamp(2.0, 17.0);
            let d = ((cx - nearest_x).powi(2) + (cy - 5.0).powi(2)).sqrt();
            assert_eq!(*p == red, d <= 1.5, "pixel ({x}, {y}) at distance {d}");
        }
        // off-canvas parts are clipped, not a panic
        draw_segment(&mut canvas, (-50.0, -50.0), (100.0, 100.0), 3.0, red);
        assert_eq!(canvas.get_pixel(0, 0), &red);
    }

    #[test]
    fn axes_follow_the_projection_convention() {
        // v = 0: x right, y down, z into the picture (a dot).
        let img = DynamicImage::new_rgb8(100, 60);
        let out = draw_axes(&img, &Viewpoint::default());
        let (cx, cy) = (50, 30);
        let l = 24; // 0.4 * 60
        assert_eq!(out.get_pixel(cx + l - 2, cy), &AXIS_COLOURS[0]);
        assert_eq!(out.get_pixel(cx, cy + l - 2), &AXIS_COLOURS[1]);
        assert_eq!(out.get_pixel(cx - 10, cy), &Rgb([0, 0, 0]));
        assert_eq!(out.get_pixel(cx, cy - 10), &Rgb([0, 0, 0]));
        // the z axis (drawn first, farthest) is hidden under the others at the centre
        assert!(!out.pixels().any(|p| *p == AXIS_COLOURS[2]));

        // Azimuth 90 degrees: R_az maps x to -z (away... towards the viewer) and z to +x:
        // the blue axis points right and the red one is the dot.
        let vp = Viewpoint::from_deg(90.0, 0.0, 0.0);
        let a = axes(&vp);
        assert!(
            (a[2][0] - 1.0).abs() < 1e-12 && (a[0][2] + 1.0).abs() < 1e-12,
            "{a:?}"
        );
        let out = draw_axes(&img, &vp);
        assert_eq!(out.get_pixel(cx + l - 2, cy), &AXIS_COLOURS[2]);
        // red points at the viewer (z = -1), so it is drawn last, on top of the centre
        assert_eq!(out.get_pixel(cx, cy), &AXIS_COLOURS[0]);
    }

    #[test]
    fn overlay_names_never_collide_nor_overwrite_an_input() {
        let dir = Path::new("/out");
        let input = |path: &str, rel: &str| Input {
            path: path.into(),
            relative: rel.into(),
        };
        let inputs = [
            input("/d/a.jpg", "a.jpg"),
            input("/d/a.png", "a.png"),
            input("/e/a.jpg", "a.jpg"),
            input("/d/sub/b.tif", "sub/b.tif"),
            input("/out/c.png", "c.png"),
        ];
        let paths = overlay_paths(&inputs, dir);
        let expected = [
            "/out/a.png",
            "/out/a-2.png",
            "/out/a-3.png",
            "/out/sub/b.png",
            "/out/c-2.png",
        ];
        assert_eq!(paths, expected.map(PathBuf::from));
    }
}
