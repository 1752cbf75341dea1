//! Safe image decoding and V's input preprocessing (docs/method.md, "Networks": RGB at V's
//! resolution, values in [-1, 1]).
//!
//! Preprocessing, in order:
//! 1. **Centre crop** to the largest square, `side = min(w, h)` at offset
//!    `((w - side) / 2, (h - side) / 2)` (integer division: an odd margin leaves the extra
//!    pixel on the right / bottom). V was trained on tightly cropped square images; squashing
//!    a non-square image would distort the very geometry it estimates.
//! 2. **RGB**: gray is replicated, 16-bit and float images are rounded to 8 bits, palettes and
//!    CMYK JPEGs are expanded by the decoder, and **alpha is composited over black** (each colour
//!    is multiplied by its opacity). Compositing before resizing keeps the arbitrary colours of
//!    fully transparent pixels from bleeding into their neighbours.
//! 3. **Resize** to `resolution x resolution` with a triangle (bilinear) filter whose support
//!    widens with the scale factor, so large downscales average every source pixel instead of
//!    aliasing. An image already at V's resolution is used as is.
//! 4. **Scale** each 8-bit value `x` to `x / 127.5 - 1` (0 -> -1, 255 -> 1 exactly).

use std::borrow::Cow;
use std::io::Cursor;
use std::path::Path;

use candle_core::{Device, Tensor};
use image::imageops::FilterType;
use image::metadata::Orientation;
use image::{
    DynamicImage, GenericImageView, ImageDecoder, ImageError, ImageFormat, ImageReader, Limits,
    RgbImage,
};

use crate::error::{ImageErrorKind, InferError};

/// Largest width or height decoded.
///
/// ```
/// assert_eq!(ssv_infer::preprocess::limits().max_image_width, Some(ssv_infer::preprocess::MAX_SIDE));
/// ```
pub const MAX_SIDE: u32 = 16384;
/// Largest decoded image, in bytes; a decompression bomb hits this before any allocation.
///
/// ```
/// use ssv_infer::preprocess::{limits, MAX_DECODED_BYTES};
/// assert_eq!(limits().max_alloc, Some(MAX_DECODED_BYTES));
/// ```
pub const MAX_DECODED_BYTES: u64 = 512 << 20;
/// Largest file read (compressed images are smaller than their decoded size).
///
/// ```
/// use ssv_infer::preprocess::{MAX_DECODED_BYTES, MAX_FILE_BYTES};
/// // A file may be larger than the image it decodes to (metadata, an embedded video).
/// assert!(MAX_FILE_BYTES > MAX_DECODED_BYTES);
/// ```
pub const MAX_FILE_BYTES: u64 = 1 << 30;

/// The decoder limits [`load_image`] applies.
///
/// ```
/// let limits = ssv_infer::preprocess::limits();
/// assert_eq!(limits.max_image_height, Some(ssv_infer::preprocess::MAX_SIDE));
/// ```
pub fn limits() -> Limits {
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_SIDE);
    limits.max_image_height = Some(MAX_SIDE);
    limits.max_alloc = Some(MAX_DECODED_BYTES);
    limits
}

/// Reads and decodes an image file of any format the `image` crate knows, chosen by content,
/// not by extension, within [`limits`]; EXIF orientation is applied. Errors name the file.
///
/// ```
/// use ssv_infer::{preprocess::load_image, ImageErrorKind, InferError};
/// let image = load_image("assets/samples/00000.png").unwrap();
/// assert_eq!((image.width(), image.height()), (64, 64));
/// match load_image("Cargo.toml") {
///     Err(InferError::Image { kind, .. }) => assert_eq!(kind, ImageErrorKind::NotAnImage),
///     other => panic!("{other:?}"),
/// }
/// ```
pub fn load_image(path: impl AsRef<Path>) -> std::result::Result<DynamicImage, InferError> {
    let path = path.as_ref();
    let io_error = |e: std::io::Error| InferError::image(path, ImageErrorKind::Io, e);
    let len = std::fs::metadata(path).map_err(io_error)?.len();
    if len > MAX_FILE_BYTES {
        return Err(InferError::image(
            path,
            ImageErrorKind::TooLarge,
            format!("the file has {len} bytes, over the {MAX_FILE_BYTES} byte limit"),
        ));
    }
    decode_image(&std::fs::read(path).map_err(io_error)?, path)
}

/// As [`load_image`] on a file's bytes; `path` names the image in errors (and its extension
/// identifies TGA, the one format without a signature).
///
/// ```
/// use std::path::Path;
/// use ssv_infer::preprocess::decode_image;
/// let bytes = std::fs::read("assets/samples/00000.png").unwrap();
/// assert!(decode_image(&bytes, Path::new("00000.png")).is_ok());
/// let err = decode_image(&bytes[..bytes.len() / 2], Path::new("half.png")).unwrap_err();
/// assert!(err.to_string().starts_with("half.png: "), "{err}");
/// ```
pub fn decode_image(bytes: &[u8], path: &Path) -> std::result::Result<DynamicImage, InferError> {
    let fail = |kind, detail: String| InferError::image(path, kind, detail);
    if bytes.is_empty() {
        return Err(fail(ImageErrorKind::NotAnImage, "the file is empty".into()));
    }
    let format = match image::guess_format(bytes) {
        Ok(format) => format,
        Err(_) if ImageFormat::from_path(path).ok() == Some(ImageFormat::Tga) => ImageFormat::Tga,
        Err(_) => {
            return Err(fail(
                ImageErrorKind::NotAnImage,
                "its content matches no known image format".into(),
            ))
        }
    };
    let classify = |e: ImageError| {
        let (kind, detail) = classify_error(e);
        fail(kind, format!("{format:?}: {detail}"))
    };
    if format == ImageFormat::Jpeg && !jpeg_is_complete(bytes) {
        return Err(fail(
            ImageErrorKind::Corrupt,
            "Jpeg: the file ends before its end-of-image marker (truncated)".into(),
        ));
    }
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    let mut limits = limits();
    reader.limits(limits.clone());
    let mut decoder = reader.into_decoder().map_err(classify)?;
    // `into_decoder` checks the dimensions only; the buffer size is checked here, before the
    // decoder allocates it.
    limits.reserve(decoder.total_bytes()).map_err(classify)?;
    let orientation = decoder.orientation().unwrap_or(Orientation::NoTransforms);
    let mut image = DynamicImage::from_decoder(decoder).map_err(classify)?;
    image.apply_orientation(orientation);
    Ok(image)
}

/// A marker at `i` ends a scan's entropy-coded data: `FF` then anything but the stuffing byte
/// `00`, a restart marker `D0`-`D7`, or another fill byte `FF`.
fn ends_entropy_data(bytes: &[u8], i: usize) -> bool {
    bytes[i] == 0xFF && !matches!(bytes[i + 1], 0x00 | 0xD0..=0xD7 | 0xFF)
}

/// Whether a JPEG's marker segments run to an end-of-image marker (EOI, `FF D9`).
///
/// Segments are skipped by their length (so an EXIF thumbnail's own EOI does not count), and the
/// entropy-coded data after each start-of-scan is searched for the next marker (`FF` followed
/// by anything but the stuffing byte `00` or a restart marker `D0`-`D7`). Data after the EOI
/// (e.g. the video of a "motion photo") is ignored.
///
/// ```
/// use ssv_infer::preprocess::jpeg_is_complete;
/// // Start of image, a 1-byte comment segment, end of image.
/// assert!(jpeg_is_complete(&[0xFF, 0xD8, 0xFF, 0xFE, 0x00, 0x03, b'x', 0xFF, 0xD9]));
/// // The same file cut inside the comment.
/// assert!(!jpeg_is_complete(&[0xFF, 0xD8, 0xFF, 0xFE, 0x00, 0x03]));
/// ```
pub fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let mut i = 2; // after SOI
    loop {
        // the next marker, skipping anything before it and any fill bytes `FF FF ...`
        while i + 1 < bytes.len() && !(bytes[i] == 0xFF && bytes[i + 1] != 0xFF) {
            i += 1;
        }
        let Some(&marker) = bytes.get(i + 1) else {
            return false;
        };
        match marker {
            0xD9 => return true,
            // markers without a segment
            0x00 | 0x01 | 0xD0..=0xD8 => i += 2,
            _ => {
                let Some(length) = bytes.get(i + 2..i + 4) else {
                    return false;
                };
                i += 2 + usize::from(u16::from_be_bytes([length[0], length[1]]));
                if marker == 0xDA {
                    while i + 1 < bytes.len() && !ends_entropy_data(bytes, i) {
                        i += 1;
                    }
                }
            }
        }
    }
}

fn classify_error(e: ImageError) -> (ImageErrorKind, String) {
    let kind = match &e {
        ImageError::Limits(_) => ImageErrorKind::TooLarge,
        ImageError::Unsupported(_) => ImageErrorKind::Unsupported,
        ImageError::IoError(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => {
            return (
                ImageErrorKind::Corrupt,
                "the file ends early (truncated)".into(),
            )
        }
        ImageError::IoError(_) => ImageErrorKind::Io,
        ImageError::Decoding(_) | ImageError::Parameter(_) | ImageError::Encoding(_) => {
            ImageErrorKind::Corrupt
        }
    };
    (kind, e.to_string())
}

/// The centre square of an image: `(x, y, side)`.
///
/// ```
/// use ssv_infer::preprocess::centre_square;
/// assert_eq!(centre_square(640, 480), (80, 0, 480));
/// // An odd margin leaves the extra pixel at the bottom.
/// assert_eq!(centre_square(3, 6), (0, 1, 3));
/// ```
pub fn centre_square(width: u32, height: u32) -> (u32, u32, u32) {
    let side = width.min(height);
    ((width - side) / 2, (height - side) / 2, side)
}

/// Steps 1-3 of the module doc: the 8-bit RGB image V sees, `resolution` pixels square.
///
/// ```
/// let photo = image::DynamicImage::new_rgb8(640, 480);
/// let prepared = ssv_infer::preprocess::prepare(&photo, 32).unwrap();
/// assert_eq!(prepared.dimensions(), (32, 32));
/// assert!(ssv_infer::preprocess::prepare(&photo, 0).is_err());
/// ```
pub fn prepare(image: &DynamicImage, resolution: u32) -> std::result::Result<RgbImage, InferError> {
    let (width, height) = image.dimensions();
    if width == 0 || height == 0 || resolution == 0 {
        return Err(InferError::Input(format!(
            "cannot prepare a {width}x{height} image at {resolution} px"
        )));
    }
    let (x, y, side) = centre_square(width, height);
    let square = match width == height {
        true => Cow::Borrowed(image),
        false => Cow::Owned(image.crop_imm(x, y, side, side)),
    };
    let rgb = to_rgb8_over_black(&square);
    Ok(match side == resolution {
        true => rgb,
        false => image::imageops::resize(&rgb, resolution, resolution, FilterType::Triangle),
    })
}

/// 8-bit RGB with alpha composited over black (step 2 of the module doc).
///
/// ```
/// use image::{DynamicImage, Rgba, RgbaImage};
/// // Half-transparent: every colour at about half its value.
/// let pixel = RgbaImage::from_pixel(1, 1, Rgba([200, 100, 50, 128]));
/// let rgb = ssv_infer::preprocess::to_rgb8_over_black(&DynamicImage::ImageRgba8(pixel));
/// assert_eq!(rgb.get_pixel(0, 0).0, [100, 50, 25]);
/// ```
pub fn to_rgb8_over_black(image: &DynamicImage) -> RgbImage {
    if !image.color().has_alpha() {
        return image.to_rgb8();
    }
    let rgba = image.to_rgba32f();
    let mut rgb = RgbImage::new(rgba.width(), rgba.height());
    for (out, px) in rgb.pixels_mut().zip(rgba.pixels()) {
        let alpha = px[3].clamp(0.0, 1.0);
        for c in 0..3 {
            out[c] = (px[c].clamp(0.0, 1.0) * alpha * 255.0).round() as u8;
        }
    }
    rgb
}

/// Step 4: a batch of equally sized RGB images as a (B, 3, H, W) f32 tensor in [-1, 1].
///
/// ```
/// use image::{Rgb, RgbImage};
/// let white = RgbImage::from_pixel(2, 2, Rgb([255, 255, 255]));
/// let black = RgbImage::new(2, 2);
/// let t = ssv_infer::preprocess::to_tensor(&[white, black], &candle_core::Device::Cpu).unwrap();
/// assert_eq!(t.dims(), &[2, 3, 2, 2]);
/// let values: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
/// assert!(values[..12].iter().all(|&v| v == 1.0) && values[12..].iter().all(|&v| v == -1.0));
/// ```
pub fn to_tensor(images: &[RgbImage], device: &Device) -> std::result::Result<Tensor, InferError> {
    let Some(first) = images.first() else {
        return Err(InferError::Input("to_tensor: no images".into()));
    };
    let (width, height) = first.dimensions();
    if let Some(other) = images.iter().find(|i| i.dimensions() != (width, height)) {
        return Err(InferError::Input(format!(
            "to_tensor: images differ in size ({width}x{height} and {}x{})",
            other.width(),
            other.height()
        )));
    }
    // rounded once from f64, so every value is the f32 nearest to x / 127.5 - 1
    let scaled: [f32; 256] = std::array::from_fn(|x| (x as f64 / 127.5 - 1.0) as f32);
    let plane = (width * height) as usize;
    let mut data = Vec::with_capacity(images.len() * 3 * plane);
    for image in images {
        for c in 0..3 {
            data.extend(
                image.as_raw()[c..]
                    .iter()
                    .step_by(3)
                    .map(|&x| scaled[usize::from(x)]),
            );
        }
    }
    Ok(Tensor::from_vec(
        data,
        (images.len(), 3, height as usize, width as usize),
        device,
    )?)
}

#[cfg(test)]
mod tests {
    use image::RgbImage;

    #[test]
    fn a_truncated_jpeg_is_refused_not_filled_with_gray() {
        let image = image::DynamicImage::ImageRgb8(RgbImage::from_fn(32, 32, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 8) as u8, 90])
        }));
        let mut jpeg = std::io::Cursor::new(Vec::new());
        image.write_to(&mut jpeg, image::ImageFormat::Jpeg).unwrap();
        let jpeg = jpeg.into_inner();
        let path = std::path::Path::new("cut.jpg");
        assert!(super::decode_image(&jpeg, path).is_ok());
        let err = super::decode_image(&jpeg[..jpeg.len() * 2 / 3], path)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("cut.jpg") && err.contains("truncated"),
            "{err}"
        );
    }

    #[test]
    fn jpeg_completeness_follows_the_markers() {
        let image = image::DynamicImage::ImageRgb8(RgbImage::from_fn(24, 16, |x, y| {
            image::Rgb([(x * 10) as u8, (y * 15) as u8, (x * y) as u8])
        }));
        let mut jpeg = std::io::Cursor::new(Vec::new());
        image.write_to(&mut jpeg, image::ImageFormat::Jpeg).unwrap();
        let jpeg = jpeg.into_inner();
        assert!(super::jpeg_is_complete(&jpeg));
        // trailing data after EOI (a motion photo's video) is fine
        let mut trailer = jpeg.clone();
        trailer.extend_from_slice(b"ftypmp42 and more bytes \xFF\x00");
        assert!(super::jpeg_is_complete(&trailer));
        for cut in [4, jpeg.len() / 3, jpeg.len() / 2, jpeg.len() - 1] {
            assert!(!super::jpeg_is_complete(&jpeg[..cut]), "cut at {cut}");
        }
        // an EOI inside a segment (an EXIF thumbnail) is not the image's end
        let mut app1 = jpeg[..2].to_vec();
        app1.extend_from_slice(&[0xFF, 0xE1, 0, 6, 0xFF, 0xD9, 0xFF, 0xD9]);
        app1.extend_from_slice(&jpeg[2..jpeg.len() / 2]);
        assert!(!super::jpeg_is_complete(&app1));
    }

    use super::*;
    use image::{
        GrayAlphaImage, GrayImage, ImageBuffer, Luma, LumaA, Rgb, Rgb32FImage, Rgba, RgbaImage,
    };

    fn encode(image: &DynamicImage, format: ImageFormat) -> Vec<u8> {
        let mut bytes = Cursor::new(Vec::new());
        image.write_to(&mut bytes, format).unwrap();
        bytes.into_inner()
    }

    fn decode(bytes: &[u8], name: &str) -> std::result::Result<DynamicImage, InferError> {
        decode_image(bytes, Path::new(name))
    }

    fn kind_of(result: std::result::Result<DynamicImage, InferError>) -> ImageErrorKind {
        match result {
            Err(InferError::Image { kind, .. }) => kind,
            other => panic!("expected an image error, got {other:?}"),
        }
    }

    /// A pattern with every channel distinct, to catch channel swaps and orientation errors.
    fn pattern(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            Rgb([
                (x * 37 % 256) as u8,
                (y * 53 % 256) as u8,
                ((x + y) * 11 % 256) as u8,
            ])
        })
    }

    #[test]
    fn every_pixel_format_becomes_the_expected_rgb() {
        let (w, h) = (5, 3);
        let rgb = pattern(w, h);
        let gray = GrayImage::from_fn(w, h, |x, y| Luma([(x * 40 + y) as u8]));
        let cases: Vec<(DynamicImage, RgbImage)> = vec![
            (DynamicImage::ImageRgb8(rgb.clone()), rgb.clone()),
            (
                DynamicImage::ImageLuma8(gray.clone()),
                RgbImage::from_fn(w, h, |x, y| Rgb([gray.get_pixel(x, y)[0]; 3])),
            ),
            // Alpha 0, 51 (= 0.2) and 255: black, a fifth of the colour, and the colour.
            (
                DynamicImage::ImageRgba8(RgbaImage::from_fn(w, h, |x, y| {
                    let p = rgb.get_pixel(x, y);
                    Rgba([p[0], p[1], p[2], [0, 51, 255][(x % 3) as usize]])
                })),
                RgbImage::from_fn(w, h, |x, y| {
                    let p = rgb.get_pixel(x, y);
                    let a = [0.0, 0.2, 1.0][(x % 3) as usize];
                    Rgb(p.0.map(|c| (f64::from(c) * a).round() as u8))
                }),
            ),
            (
                DynamicImage::ImageLumaA8(GrayAlphaImage::from_fn(w, h, |x, y| {
                    LumaA([gray.get_pixel(x, y)[0], if y == 0 { 0 } else { 255 }])
                })),
                RgbImage::from_fn(w, h, |x, y| {
                    Rgb([if y == 0 { 0 } else { gray.get_pixel(x, y)[0] }; 3])
                }),
            ),
            // 16 bits: v * 257 is the exact 16-bit image of the 8-bit value v.
            (
                DynamicImage::ImageRgb16(ImageBuffer::from_fn(w, h, |x, y| {
                    Rgb(rgb.get_pixel(x, y).0.map(|c| u16::from(c) * 257))
                })),
                rgb.clone(),
            ),
            (
                DynamicImage::ImageRgba16(ImageBuffer::from_fn(w, h, |x, y| {
                    let p = rgb.get_pixel(x, y).0.map(|c| u16::from(c) * 257);
                    Rgba([p[0], p[1], p[2], 65535])
                })),
                rgb.clone(),
            ),
            (
                DynamicImage::ImageLuma16(ImageBuffer::from_fn(w, h, |x, y| {
                    Luma([u16::from(gray.get_pixel(x, y)[0]) * 257])
                })),
                RgbImage::from_fn(w, h, |x, y| Rgb([gray.get_pixel(x, y)[0]; 3])),
            ),
            // Float images: [0, 1] maps to [0, 255]; out-of-range values are clamped.
            (
                DynamicImage::ImageRgb32F(Rgb32FImage::from_fn(w, h, |x, _| {
                    Rgb([x as f32 / 4.0, -0.5, 2.0])
                })),
                RgbImage::from_fn(w, h, |x, _| {
                    Rgb([(x as f64 / 4.0 * 255.0).round() as u8, 0, 255])
                }),
            ),
        ];
        for (i, (input, expected)) in cases.iter().enumerate() {
            let got = to_rgb8_over_black(input);
            assert_eq!(got, *expected, "case {i}: {:?}", input.color());
            // and `prepare` at the image's own (square-cropped) size goes through the same path
            let (x, y, s) = centre_square(w, h);
            let cropped = image::imageops::crop_imm(expected, x, y, s, s).to_image();
            assert_eq!(prepare(input, s).unwrap(), cropped, "case {i}");
        }
    }

    #[test]
    fn encoded_files_of_each_format_decode_to_the_same_pixels() {
        let rgb = pattern(12, 9);
        let lossless = [
            ImageFormat::Png,
            ImageFormat::Bmp,
            ImageFormat::Tiff,
            ImageFormat::WebP,
            ImageFormat::Tga,
        ];
        for format in lossless {
            let bytes = encode(&DynamicImage::ImageRgb8(rgb.clone()), format);
            let name = format!("x.{}", format.extensions_str()[0]);
            let back = decode(&bytes, &name).unwrap_or_else(|e| panic!("{format:?}: {e}"));
            assert_eq!(to_rgb8_over_black(&back), rgb, "{format:?}");
        }
        // 16-bit gray PNG and gray+alpha PNG
        let g16 = DynamicImage::ImageLuma16(ImageBuffer::from_fn(4, 4, |x, y| {
            Luma([(x * 4 + y) as u16 * 4000])
        }));
        assert_eq!(
            decode(&encode(&g16, ImageFormat::Png), "a.png").unwrap(),
            g16
        );
        let ga = DynamicImage::ImageLumaA8(GrayAlphaImage::from_fn(4, 4, |x, y| {
            LumaA([(x * 60) as u8, (y * 80) as u8])
        }));
        assert_eq!(decode(&encode(&ga, ImageFormat::Png), "a.png").unwrap(), ga);
        // GIF is palettised: a four-colour image survives exactly.
        let four = RgbImage::from_fn(8, 8, |x, y| {
            [
                Rgb([255, 0, 0]),
                Rgb([0, 255, 0]),
                Rgb([0, 0, 255]),
                Rgb([255, 255, 255]),
            ][((x / 4) * 2 + y / 4) as usize]
        });
        let back = decode(
            &encode(&DynamicImage::ImageRgb8(four.clone()), ImageFormat::Gif),
            "a.gif",
        )
        .unwrap();
        assert_eq!(to_rgb8_over_black(&back), four);
        // JPEG is lossy: close, not equal.
        let smooth = RgbImage::from_fn(16, 16, |x, y| Rgb([(x * 8) as u8, (y * 8) as u8, 128]));
        let back = decode(
            &encode(&DynamicImage::ImageRgb8(smooth.clone()), ImageFormat::Jpeg),
            "a.jpg",
        )
        .unwrap();
        let err = max_abs_diff(&to_rgb8_over_black(&back), &smooth);
        assert!(err <= 12, "{err}");
    }

    fn max_abs_diff(a: &RgbImage, b: &RgbImage) -> u8 {
        assert_eq!(a.dimensions(), b.dimensions());
        a.as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(x, y)| x.abs_diff(*y))
            .max()
            .unwrap()
    }

    #[test]
    fn palette_png_is_expanded() {
        // A hand-built 2x1 indexed PNG with palette [red, blue]: pixels 0 and 1.
        let mut bytes = Cursor::new(Vec::new());
        {
            let mut enc = png::Encoder::new(&mut bytes, 2, 1);
            enc.set_color(png::ColorType::Indexed);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_palette(vec![255, 0, 0, 0, 0, 255]);
            let mut w = enc.write_header().unwrap();
            w.write_image_data(&[0, 1]).unwrap();
        }
        let img = decode(bytes.get_ref(), "p.png").unwrap();
        assert_eq!(to_rgb8_over_black(&img).as_raw(), &[255, 0, 0, 0, 0, 255]);
    }

    #[test]
    fn cmyk_jpeg_decodes_to_rgb() {
        // Quadrants of pure cyan, magenta and yellow ink and of no ink (white paper).
        let inks = [
            [255u8, 0, 0, 0],
            [0, 255, 0, 0],
            [0, 0, 255, 0],
            [0, 0, 0, 0],
        ];
        let rgb = [
            [0u8, 255, 255],
            [255, 0, 255],
            [255, 255, 0],
            [255, 255, 255],
        ];
        let side = 32u16;
        let quadrant = |x: u16, y: u16| usize::from(y / 16) * 2 + usize::from(x / 16);
        let mut cmyk = Vec::new();
        for y in 0..side {
            for x in 0..side {
                cmyk.extend_from_slice(&inks[quadrant(x, y)]);
            }
        }
        let mut bytes = Vec::new();
        jpeg_encoder::Encoder::new(&mut bytes, 100)
            .encode(&cmyk, side, side, jpeg_encoder::ColorType::Cmyk)
            .unwrap();
        let img = to_rgb8_over_black(&decode(&bytes, "c.jpg").unwrap());
        assert_eq!(img.dimensions(), (32, 32));
        for (x, y) in [(8u16, 8u16), (24, 8), (8, 24), (24, 24)] {
            let p = img.get_pixel(x.into(), y.into());
            let expected = rgb[quadrant(x, y)];
            let err =
                p.0.iter()
                    .zip(expected)
                    .map(|(a, b)| a.abs_diff(b))
                    .max()
                    .unwrap();
            assert!(err <= 8, "({x}, {y}): {p:?}, expected {expected:?}");
        }
    }

    #[test]
    fn corrupt_truncated_foreign_and_empty_files_are_errors_that_name_the_file() {
        let png = encode(&DynamicImage::ImageRgb8(pattern(40, 40)), ImageFormat::Png);
        let truncated = &png[..png.len() / 2];
        let mut corrupt = png.clone();
        for b in &mut corrupt[60..200] {
            *b ^= 0x5a;
        }
        assert_eq!(kind_of(decode(truncated, "t.png")), ImageErrorKind::Corrupt);
        assert_eq!(kind_of(decode(&corrupt, "c.png")), ImageErrorKind::Corrupt);
        assert_eq!(
            kind_of(decode(b"hello, this is text", "text.jpg")),
            ImageErrorKind::NotAnImage
        );
        assert_eq!(
            kind_of(decode(&[], "empty.png")),
            ImageErrorKind::NotAnImage
        );
        // a JPEG signature and nothing else
        assert_eq!(
            kind_of(decode(&[0xFF, 0xD8, 0xFF, 0xE0, 0, 16], "j.jpg")),
            ImageErrorKind::Corrupt
        );
        let msg = decode(truncated, "dir/t.png").unwrap_err().to_string();
        assert!(
            msg.starts_with("dir/t.png: corrupt or truncated image"),
            "{msg}"
        );

        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.png");
        let err = load_image(&missing).unwrap_err();
        assert!(matches!(
            err,
            InferError::Image {
                kind: ImageErrorKind::Io,
                ..
            }
        ));
        assert!(err.to_string().contains("missing.png"), "{err}");
        let folder = load_image(dir.path()).unwrap_err();
        assert!(
            matches!(
                folder,
                InferError::Image {
                    kind: ImageErrorKind::Io,
                    ..
                }
            ),
            "{folder}"
        );
    }

    /// A 30000 x 30000 gray PNG header (a decompression bomb: a few hundred bytes claiming
    /// 900 MB) and a 10000 x 10000 RGBA one (within the side limit, over the byte limit).
    #[test]
    fn oversized_images_are_refused_before_decoding() {
        for (side, color) in [
            (30000, png::ColorType::Grayscale),
            (12000, png::ColorType::Rgba),
        ] {
            let mut bytes = Cursor::new(Vec::new());
            let mut enc = png::Encoder::new(&mut bytes, side, side);
            enc.set_color(color);
            let mut w = enc.write_header().unwrap();
            // a valid zlib stream of nothing: the header reads, the data would be missing
            w.write_chunk(
                png::chunk::IDAT,
                &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
            )
            .unwrap();
            drop(w.finish());
            let err = decode(bytes.get_ref(), "bomb.png").unwrap_err();
            assert!(
                matches!(
                    err,
                    InferError::Image {
                        kind: ImageErrorKind::TooLarge,
                        ..
                    }
                ),
                "{side}: {err}"
            );
        }
    }

    #[test]
    fn exif_orientation_is_applied() {
        // JPEG with an EXIF APP1 segment saying "rotate 90 clockwise" (orientation 6): a 4x2
        // image comes out 2x4.
        let jpeg = encode(&DynamicImage::ImageRgb8(pattern(32, 16)), ImageFormat::Jpeg);
        let exif: &[u8] = &[
            b'E', b'x', b'i', b'f', 0, 0, // header
            b'M', b'M', 0, 42, 0, 0, 0, 8, // big-endian TIFF, IFD at 8
            0, 1, // one entry
            0x01, 0x12, 0, 3, 0, 0, 0, 1, 0, 6, 0, 0, // Orientation, SHORT, 1, value 6
            0, 0, 0, 0, // no next IFD
        ];
        let mut with_exif = jpeg[..2].to_vec();
        with_exif.extend_from_slice(&[0xFF, 0xE1]);
        with_exif.extend_from_slice(&((exif.len() + 2) as u16).to_be_bytes());
        with_exif.extend_from_slice(exif);
        with_exif.extend_from_slice(&jpeg[2..]);
        assert_eq!(decode(&jpeg, "a.jpg").unwrap().dimensions(), (32, 16));
        assert_eq!(decode(&with_exif, "a.jpg").unwrap().dimensions(), (16, 32));
    }

    #[test]
    fn crop_keeps_the_centre_square() {
        // 9 x 5 landscape: the square is columns 2..7; 5 x 8 portrait: rows 1..6.
        assert_eq!(centre_square(9, 5), (2, 0, 5));
        assert_eq!(centre_square(5, 8), (0, 1, 5));
        assert_eq!(centre_square(6, 6), (0, 0, 6));
        // Mark the square's border in a landscape image with red outside it; the prepared
        // image must contain no red and keep the marked centre pixel in the middle.
        let (w, h) = (9, 5);
        let img = RgbImage::from_fn(w, h, |x, _| {
            if (2..7).contains(&x) {
                Rgb([0, 100, 0])
            } else {
                Rgb([255, 0, 0])
            }
        });
        let mut img = img;
        img.put_pixel(4, 2, Rgb([0, 0, 250]));
        let out = prepare(&DynamicImage::ImageRgb8(img.clone()), 5).unwrap();
        assert_eq!(out.dimensions(), (5, 5));
        assert!(out.pixels().all(|p| p[0] == 0), "red leaked into the crop");
        assert_eq!(out.get_pixel(2, 2), &Rgb([0, 0, 250]));
        // Portrait, rotated: same content, same result.
        let portrait = image::imageops::rotate90(&img);
        let out_p = prepare(&DynamicImage::ImageRgb8(portrait), 5).unwrap();
        assert_eq!(out_p, image::imageops::rotate90(&out));
    }

    #[test]
    fn resizing_downscales_a_uniform_square_to_the_same_colour_and_averages_detail() {
        // Large square -> 8 px: a uniform image stays uniform; a fine checkerboard averages to
        // mid-gray (aliasing would give black or white blocks).
        let uniform = RgbImage::from_pixel(200, 200, Rgb([10, 200, 77]));
        let out = prepare(&DynamicImage::ImageRgb8(uniform), 8).unwrap();
        assert!(out.pixels().all(|p| *p == Rgb([10, 200, 77])));
        let checker = RgbImage::from_fn(256, 256, |x, y| {
            Rgb([if (x + y) % 2 == 0 { 0 } else { 255 }; 3])
        });
        let out = prepare(&DynamicImage::ImageRgb8(checker), 8).unwrap();
        assert!(
            out.pixels().all(|p| p[0].abs_diff(128) <= 2),
            "{:?}",
            out.get_pixel(0, 0)
        );
    }

    #[test]
    fn an_image_at_model_resolution_passes_through_exactly() {
        let img = pattern(16, 16);
        let out = prepare(&DynamicImage::ImageRgb8(img.clone()), 16).unwrap();
        assert_eq!(out, img);
        assert!(prepare(&DynamicImage::new_rgb8(0, 4), 16).is_err());
    }

    #[test]
    fn tensor_layout_and_value_range() {
        // Pixel (x, y) of image b, channel c must land at [b, c, y, x] as v / 127.5 - 1.
        let a = pattern(3, 2);
        let b = RgbImage::from_fn(3, 2, |x, y| Rgb([0, 255, (x * 10 + y) as u8]));
        let t = to_tensor(&[a.clone(), b.clone()], &Device::Cpu).unwrap();
        assert_eq!(t.dims(), [2, 3, 2, 3]);
        let data: Vec<Vec<Vec<Vec<f32>>>> = (0..2)
            .map(|i| t.get(i).unwrap().to_vec3::<f32>().unwrap())
            .collect();
        for (i, img) in [&a, &b].into_iter().enumerate() {
            for (x, y, p) in img.enumerate_pixels() {
                for c in 0..3 {
                    let expected = (f64::from(p[c]) / 127.5 - 1.0) as f32;
                    assert_eq!(data[i][c][y as usize][x as usize], expected);
                }
            }
        }
        let all: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        assert!(all.iter().all(|v| (-1.0..=1.0).contains(v)));
        assert!(all.contains(&-1.0) && all.contains(&1.0));
        let mismatched = to_tensor(&[a, pattern(2, 2)], &Device::Cpu).unwrap_err();
        assert!(
            mismatched.to_string().contains("differ in size"),
            "{mismatched}"
        );
        assert!(to_tensor(&[], &Device::Cpu).is_err());
    }
}
