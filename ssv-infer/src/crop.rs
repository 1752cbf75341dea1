//! V's input from an object's box in a larger image (a photo, a camera frame), after the
//! paper's protocol: a square around the box's centre, enlarged by a margin, resized to V's
//! resolution. [`crate::preprocess::prepare`] is the same for an image that is already a tight
//! crop (its centre square).
//!
//! Where the square leaves the image it is filled with the nearest edge pixel, never by moving
//! the square (which would move the object off-centre, and V reads the viewpoint from where the
//! object's parts lie). Edge pixels rather than a constant: V was trained on crops that are
//! image all the way to their border, and a flat band with a sharp edge is a structure it never
//! saw, where repeated edge pixels continue the local colours.

use image::imageops::FilterType;
use image::{DynamicImage, RgbImage};
use serde::{Deserialize, Serialize};

use crate::error::InferError;
use crate::preprocess::to_rgb8_over_black;

/// An object's box in pixel coordinates: `[x0, x1) x [y0, y1)`, `(0, 0)` the top-left corner of
/// the top-left pixel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PixelBox {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
}

impl PixelBox {
    /// The box, after checking that its coordinates are finite and its sides positive.
    ///
    /// ```
    /// use ssv_infer::crop::PixelBox;
    /// assert!(PixelBox::new(10.0, 20.0, 50.0, 40.0).is_ok());
    /// assert!(PixelBox::new(10.0, 20.0, 10.0, 40.0).is_err());
    /// ```
    pub fn new(x0: f64, y0: f64, x1: f64, y1: f64) -> Result<Self, InferError> {
        if ![x0, y0, x1, y1].iter().all(|v| v.is_finite()) {
            return Err(InferError::Input(format!(
                "box ({x0}, {y0}, {x1}, {y1}): a coordinate is not a finite number"
            )));
        }
        if x1 <= x0 || y1 <= y0 {
            return Err(InferError::Input(format!(
                "box ({x0}, {y0}, {x1}, {y1}): needs x1 > x0 and y1 > y0"
            )));
        }
        Ok(Self { x0, y0, x1, y1 })
    }

    /// The square crop around the box with `margin` (0.25: a side 25% longer than the box's
    /// longer side): its top-left corner and side in whole pixels, `(x, y, side)`. The side is
    /// `max(w, h) * (1 + margin)` rounded, at least 1, and the square is centred on the box's
    /// centre to the nearest pixel.
    ///
    /// ```
    /// use ssv_infer::crop::PixelBox;
    /// // A 40 x 20 box centred on (30, 30): a 40-pixel square at 10% margin is 44.
    /// let b = PixelBox::new(10.0, 20.0, 50.0, 40.0).unwrap();
    /// assert_eq!(b.square(0.1), (8, 8, 44));
    /// ```
    pub fn square(&self, margin: f64) -> (i64, i64, u32) {
        let side = ((self.x1 - self.x0).max(self.y1 - self.y0) * (1.0 + margin))
            .round()
            .max(1.0);
        let (cx, cy) = ((self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0);
        let corner = |c: f64| (c - side / 2.0).round() as i64;
        (corner(cx), corner(cy), side as u32)
    }
}

/// The RGB image V sees for the object in `bbox`: the square of [`PixelBox::square`], filled
/// with edge pixels where it leaves the image, resized to `resolution` with the triangle filter
/// of [`crate::preprocess::prepare`]. An error when the box lies entirely outside the image.
///
/// ```
/// use image::{DynamicImage, Rgb, RgbImage};
/// use ssv_infer::crop::{prepare_box, PixelBox};
/// let photo = DynamicImage::ImageRgb8(RgbImage::from_pixel(640, 480, Rgb([9, 9, 9])));
/// let face = PixelBox::new(300.0, 200.0, 364.0, 264.0).unwrap();
/// assert_eq!(prepare_box(&photo, &face, 0.0, 32).unwrap().dimensions(), (32, 32));
/// let elsewhere = PixelBox::new(700.0, 0.0, 720.0, 20.0).unwrap();
/// assert!(prepare_box(&photo, &elsewhere, 0.0, 32).is_err());
/// ```
pub fn prepare_box(
    image: &DynamicImage,
    bbox: &PixelBox,
    margin: f64,
    resolution: u32,
) -> Result<RgbImage, InferError> {
    let (w, h) = (image.width(), image.height());
    let outside = bbox.x1 <= 0.0 || bbox.y1 <= 0.0 || bbox.x0 >= w as f64 || bbox.y0 >= h as f64;
    if outside || w == 0 || h == 0 {
        return Err(InferError::Input(format!(
            "box ({}, {}, {}, {}) lies outside the {w}x{h} image",
            bbox.x0, bbox.y0, bbox.x1, bbox.y1
        )));
    }
    if resolution == 0 || !margin.is_finite() || margin <= -1.0 {
        return Err(InferError::Input(format!(
            "cannot crop at {resolution} px with margin {margin}"
        )));
    }
    let (x, y, side) = bbox.square(margin);
    let rgb = to_rgb8_over_black(image);
    let clamp = |v: i64, n: u32| v.clamp(0, i64::from(n) - 1) as u32;
    let square = RgbImage::from_fn(side, side, |i, j| {
        *rgb.get_pixel(clamp(x + i64::from(i), w), clamp(y + i64::from(j), h))
    });
    Ok(match side == resolution {
        true => square,
        false => image::imageops::resize(&square, resolution, resolution, FilterType::Triangle),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    /// A 6 x 4 image whose pixel (x, y) is (10 x, 10 y, 7).
    fn grid() -> DynamicImage {
        DynamicImage::ImageRgb8(RgbImage::from_fn(6, 4, |x, y| {
            Rgb([10 * x as u8, 10 * y as u8, 7])
        }))
    }

    #[test]
    fn a_box_inside_the_image_crops_its_square_unchanged() {
        // 2 x 2 box at (1, 1): the square is the box itself at margin 0.
        let b = PixelBox::new(1.0, 1.0, 3.0, 3.0).unwrap();
        assert_eq!(b.square(0.0), (1, 1, 2));
        let crop = prepare_box(&grid(), &b, 0.0, 2).unwrap();
        let pixels: Vec<[u8; 3]> = crop.pixels().map(|p| p.0).collect();
        assert_eq!(pixels, [[10, 10, 7], [20, 10, 7], [10, 20, 7], [20, 20, 7]]);
        // A wide box gives a square on its longer side, centred: 4 x 2 at (1, 1) -> x 1..5,
        // y 0..4.
        let wide = PixelBox::new(1.0, 1.0, 5.0, 3.0).unwrap();
        assert_eq!(wide.square(0.0), (1, 0, 4));
    }

    #[test]
    fn at_the_border_the_square_repeats_the_edge_pixels_and_stays_centred() {
        // A 2 x 2 box at the top-left corner with 100% margin: a 4-pixel square from (-1, -1).
        let b = PixelBox::new(0.0, 0.0, 2.0, 2.0).unwrap();
        assert_eq!(b.square(1.0), (-1, -1, 4));
        let crop = prepare_box(&grid(), &b, 1.0, 4).unwrap();
        // Row -1 and column -1 repeat row 0 and column 0.
        assert_eq!(crop.get_pixel(0, 0).0, [0, 0, 7]);
        assert_eq!(crop.get_pixel(1, 0).0, [0, 0, 7]);
        assert_eq!(crop.get_pixel(0, 1).0, [0, 0, 7]);
        assert_eq!(crop.get_pixel(1, 1).0, [0, 0, 7]);
        assert_eq!(crop.get_pixel(2, 1).0, [10, 0, 7]);
        assert_eq!(crop.get_pixel(3, 3).0, [20, 20, 7]);
        // Past the bottom-right corner: (5, 3) is repeated.
        let corner = PixelBox::new(5.0, 3.0, 6.0, 4.0).unwrap();
        let crop = prepare_box(&grid(), &corner, 2.0, 3).unwrap();
        assert_eq!(corner.square(2.0), (4, 2, 3));
        assert_eq!(crop.get_pixel(2, 2).0, [50, 30, 7]);
        assert_eq!(crop.get_pixel(0, 0).0, [40, 20, 7]);
    }

    #[test]
    fn a_box_outside_the_image_or_inverted_is_an_error() {
        for (x0, y0, x1, y1) in [
            (6.0, 0.0, 8.0, 2.0),
            (-3.0, 0.0, 0.0, 2.0),
            (0.0, 4.0, 2.0, 5.0),
        ] {
            let b = PixelBox::new(x0, y0, x1, y1).unwrap();
            let err = prepare_box(&grid(), &b, 0.0, 2).unwrap_err();
            assert!(err.to_string().contains("outside the 6x4 image"), "{err}");
        }
        assert!(PixelBox::new(2.0, 0.0, 1.0, 2.0).is_err());
        assert!(PixelBox::new(0.0, 0.0, f64::NAN, 2.0).is_err());
    }

    /// An object pasted into a larger scene, cropped by its box, is exactly the tight crop.
    #[test]
    fn a_pasted_object_cropped_by_its_box_is_the_object() {
        let object = RgbImage::from_fn(20, 20, |x, y| Rgb([(x * 12) as u8, (y * 12) as u8, 99]));
        let mut scene = RgbImage::from_pixel(100, 70, Rgb([3, 200, 3]));
        image::imageops::replace(&mut scene, &object, 37, 11);
        let b = PixelBox::new(37.0, 11.0, 57.0, 31.0).unwrap();
        let scene = DynamicImage::ImageRgb8(scene);
        let from_box = prepare_box(&scene, &b, 0.0, 16).unwrap();
        let tight = crate::preprocess::prepare(&DynamicImage::ImageRgb8(object), 16).unwrap();
        assert_eq!(from_box, tight);
    }
}
