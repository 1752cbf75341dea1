//! The dataset, loader and pictures against real files in temporary folders.

use std::io::Cursor;
use std::path::Path;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use image::{
    DynamicImage, GrayImage, ImageBuffer, ImageFormat, Luma, Rgb, RgbImage, Rgba, RgbaImage,
};
use ssv_train::data::{rgb_to_chw, Batch, DataError, ImageFolder, Loader};
use ssv_train::visuals::{image_grid, plot_losses, save_gif, save_grid, VisualsError};

const RES: u32 = 16;

fn gradient(w: u32, h: u32, k: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        Rgb([
            (x * 6 + k) as u8,
            (y * 8) as u8,
            ((x + y) * 3 + 50 * k) as u8,
        ])
    })
}

fn encode(image: &DynamicImage, format: ImageFormat) -> Vec<u8> {
    let mut bytes = Cursor::new(Vec::new());
    image.write_to(&mut bytes, format).unwrap();
    bytes.into_inner()
}

fn write(dir: &Path, name: &str, bytes: &[u8]) {
    let path = dir.join(name);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, bytes).unwrap();
}

/// A JPEG whose header is whole but whose scan data stops halfway.
fn truncated_jpeg() -> Vec<u8> {
    let noisy = RgbImage::from_fn(64, 48, |x, y| {
        Rgb([(x * 31 + y * 17) as u8, (x * y) as u8, (x ^ y) as u8 * 5])
    });
    let jpeg = encode(&DynamicImage::ImageRgb8(noisy), ImageFormat::Jpeg);
    jpeg[..jpeg.len() / 2].to_vec()
}

/// Seven good images in assorted formats and pixel types, a truncated JPEG (passes the header
/// check, fails at decode), a garbage `.png` (fails the header check), and files that are not
/// candidates at all (`notes.txt`, a hidden PNG).
fn mixed_folder(dir: &Path) {
    let rgb = |k| DynamicImage::ImageRgb8(gradient(40, 30, k));
    write(dir, "a.png", &encode(&rgb(0), ImageFormat::Png));
    write(dir, "b.jpg", &encode(&rgb(1), ImageFormat::Jpeg));
    let rgb16 = ImageBuffer::from_fn(40, 30, |x, y| {
        Rgb([(x * 1500) as u16, (y * 2000) as u16, 7])
    });
    write(
        dir,
        "sub/c.PNG",
        &encode(&DynamicImage::ImageRgb16(rgb16), ImageFormat::Png),
    );
    let gray = GrayImage::from_fn(30, 40, |x, y| Luma([(x * 5 + y) as u8]));
    write(
        dir,
        "sub/deeper/d.png",
        &encode(&DynamicImage::ImageLuma8(gray), ImageFormat::Png),
    );
    let rgba = RgbaImage::from_fn(40, 30, |x, y| Rgba([200, x as u8, y as u8, (x * 6) as u8]));
    write(
        dir,
        "e.png",
        &encode(&DynamicImage::ImageRgba8(rgba), ImageFormat::Png),
    );
    write(dir, "f.bmp", &encode(&rgb(2), ImageFormat::Bmp));
    write(dir, "g.webp", &encode(&rgb(3), ImageFormat::WebP));
    write(dir, "trunc.jpg", &truncated_jpeg());
    write(dir, "bad.png", b"\x89PNG but then nothing sensible at all");
    write(dir, "notes.txt", b"not an image");
    write(dir, ".hidden.png", &encode(&rgb(4), ImageFormat::Png));
}

/// `n` PNGs, each a uniform colour whose red value (`20 * i + 10`) identifies it.
fn uniform_folder(dir: &Path, n: u32) {
    for i in 0..n {
        let image = RgbImage::from_pixel(20, 20, Rgb([(20 * i + 10) as u8, 0, 255]));
        write(
            dir,
            &format!("{i:02}.png"),
            &encode(&DynamicImage::ImageRgb8(image), ImageFormat::Png),
        );
    }
}

fn read_batches(loader: &mut Loader, count: usize) -> Vec<Batch> {
    (0..count).map(|_| loader.next_batch().unwrap()).collect()
}

#[test]
fn open_lists_candidates_sorted_and_skips_bad_headers() {
    let dir = tempfile::tempdir().unwrap();
    mixed_folder(dir.path());
    let folder = ImageFolder::open(dir.path(), RES).unwrap();
    let names: Vec<String> = folder
        .paths()
        .iter()
        .map(|p| {
            p.strip_prefix(dir.path())
                .unwrap()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    assert_eq!(
        names,
        [
            "a.png",
            "b.jpg",
            "e.png",
            "f.bmp",
            "g.webp",
            "sub/c.PNG",
            "sub/deeper/d.png",
            "trunc.jpg"
        ]
    );
    assert_eq!(folder.len(), 8);
    assert!(!folder.is_empty());
    assert_eq!(folder.skipped(), 1, "bad.png");
    assert_eq!(folder.resolution(), RES);
}

#[test]
fn missing_empty_and_all_bad_folders_are_errors_naming_the_folder() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope");
    let err = ImageFolder::open(&missing, RES).unwrap_err();
    assert!(matches!(err, DataError::Folder { .. }), "{err}");
    assert!(err.to_string().contains("nope"), "{err}");

    let bad = dir.path().join("bad");
    write(&bad, "bad.png", b"garbage garbage garbage");
    write(&bad, "fake.jpg", b"this is text");
    write(&bad, "notes.txt", b"text");
    let err = ImageFolder::open(&bad, RES).unwrap_err();
    assert!(
        matches!(err, DataError::NoImages { skipped: 2, .. }),
        "{err}"
    );
    assert!(err.to_string().starts_with(&bad.display().to_string()));

    let err = ImageFolder::open(&bad.join("bad.png"), RES).unwrap_err();
    assert!(matches!(err, DataError::NotAFolder { .. }), "{err}");
    uniform_folder(&dir.path().join("ok"), 1);
    let err = ImageFolder::open(&dir.path().join("ok"), 0).unwrap_err();
    assert!(matches!(err, DataError::Resolution { .. }), "{err}");
}

#[test]
fn batches_are_chw_in_range_with_an_exact_mirror() {
    let dir = tempfile::tempdir().unwrap();
    mixed_folder(dir.path());
    let folder = Arc::new(ImageFolder::open(dir.path(), RES).unwrap());
    let mut loader = Loader::new(folder, 5, 7, 0, 2);
    let r = RES as usize;
    let size = 3 * r * r;
    for step in 0..3 {
        let batch = loader.next_batch().unwrap();
        assert_eq!(batch.step, step);
        assert_eq!((batch.batch_size, batch.resolution), (5, r));
        assert_eq!(batch.images.len(), 5 * size);
        assert_eq!(batch.mirrored.len(), 5 * size);
        assert!(batch.images.iter().all(|v| (-1.0..=1.0).contains(v)));
        for b in 0..5 {
            for c in 0..3 {
                for y in 0..r {
                    for x in 0..r {
                        let at = |x: usize| b * size + c * r * r + y * r + x;
                        assert_eq!(batch.mirrored[at(x)], batch.images[at(r - 1 - x)]);
                    }
                }
            }
        }
        let (images, mirrored) = batch.tensors(&Device::Cpu).unwrap();
        assert_eq!(images.dims(), [5, 3, r, r]);
        assert_eq!(mirrored.dims(), [5, 3, r, r]);
        assert_eq!(
            images.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            batch.images
        );
        let flipped = mirrored.flip(&[3]).unwrap();
        let diff = (flipped - &images)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
    }
}

#[test]
fn a_batch_holds_ssv_infers_preprocessing_of_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let image = gradient(40, 30, 0);
    write(
        dir.path(),
        "only.png",
        &encode(&DynamicImage::ImageRgb8(image), ImageFormat::Png),
    );
    let folder = Arc::new(ImageFolder::open(dir.path(), RES).unwrap());
    let mut loader = Loader::new(folder, 2, 0, 0, 1);
    let batch = loader.next_batch().unwrap();
    let decoded = ssv_infer::preprocess::load_image(dir.path().join("only.png")).unwrap();
    let prepared = ssv_infer::preprocess::prepare(&decoded, RES).unwrap();
    let mut expected = vec![0.0; 3 * (RES * RES) as usize];
    rgb_to_chw(&prepared, &mut expected);
    assert_eq!(&batch.images[..expected.len()], &expected[..]);
    assert_eq!(&batch.images[expected.len()..], &expected[..]);
}

#[test]
fn resuming_at_a_step_gives_the_batches_of_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    mixed_folder(dir.path());
    let open = || Arc::new(ImageFolder::open(dir.path(), RES).unwrap());
    // batch 3 of 8 images: batches straddle epochs, and the truncated file is met in both runs
    let full = read_batches(&mut Loader::new(open(), 3, 42, 0, 2), 6);
    let resumed = read_batches(&mut Loader::new(open(), 3, 42, 3, 0), 3);
    assert_eq!(full[3..], resumed[..]);
    assert_eq!(resumed[0].step, 3);
    // a different seed gives different batches
    let other = read_batches(&mut Loader::new(open(), 3, 43, 0, 2), 6);
    assert_ne!(full, other);
}

#[test]
fn each_epoch_visits_every_image_once() {
    let dir = tempfile::tempdir().unwrap();
    let n = 6;
    uniform_folder(dir.path(), n);
    let folder = Arc::new(ImageFolder::open(dir.path(), 4).unwrap());
    let size = 3 * 4 * 4;
    // 3 batches of 4 = two epochs of 6
    let batches = read_batches(&mut Loader::new(folder, 4, 9, 0, 1), 3);
    let ids: Vec<u32> = batches
        .iter()
        .flat_map(|b| b.images.chunks(size).map(|image| image[0]))
        .map(|red| (((red + 1.0) * 127.5).round() as u32 - 10) / 20)
        .collect();
    let mut orders = Vec::new();
    for epoch in ids.chunks(n as usize) {
        let mut sorted = epoch.to_vec();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..n).collect::<Vec<_>>(), "epoch {epoch:?}");
        orders.push(epoch.to_vec());
    }
    assert_ne!(orders[0], orders[1], "each epoch is shuffled anew");
}

#[test]
fn a_file_failing_at_decode_is_counted_once_and_replaced_by_the_next() {
    let dir = tempfile::tempdir().unwrap();
    uniform_folder(dir.path(), 2); // 00.png, 01.png
    write(dir.path(), "02-trunc.jpg", &truncated_jpeg());
    let folder = Arc::new(ImageFolder::open(dir.path(), 4).unwrap());
    assert_eq!((folder.len(), folder.skipped()), (3, 0));
    let size = 3 * 4 * 4;
    // batch 3 covers each file once per step, so the truncated one is met at every step
    let mut loader = Loader::new(Arc::clone(&folder), 3, 1, 0, 0);
    for _ in 0..4 {
        let batch = loader.next_batch().unwrap();
        let reds: Vec<f32> = batch.images.chunks(size).map(|i| i[0]).collect();
        // index 2 is replaced by the next readable index, wrapping: 0 (red 10 -> -0.92)
        let first = (10.0f64 / 127.5 - 1.0) as f32;
        assert_eq!(reds.iter().filter(|&&r| r == first).count(), 2, "{reds:?}");
        assert_eq!(folder.skipped(), 1);
    }
}

#[test]
fn a_folder_whose_every_file_fails_at_decode_stops_the_loader_with_an_error() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), "x.jpg", &truncated_jpeg());
    write(dir.path(), "y.jpg", &truncated_jpeg());
    let folder = Arc::new(ImageFolder::open(dir.path(), RES).unwrap());
    let mut loader = Loader::new(Arc::clone(&folder), 1, 0, 0, 2);
    let err = loader.next_batch().unwrap_err();
    assert!(
        matches!(err, DataError::AllFailed { count: 2, .. }),
        "{err}"
    );
    assert!(err.to_string().contains(&dir.path().display().to_string()));
    assert_eq!(folder.skipped(), 2);
    let again = loader.next_batch().unwrap_err();
    assert!(matches!(again, DataError::LoaderStopped { .. }), "{again}");
}

#[test]
fn dropping_a_loader_stops_its_thread() {
    let dir = tempfile::tempdir().unwrap();
    uniform_folder(dir.path(), 3);
    let folder = Arc::new(ImageFolder::open(dir.path(), 4).unwrap());
    // never read: the thread is blocked on a full channel
    drop(Loader::new(Arc::clone(&folder), 2, 0, 0, 1));
    // read a little, with a rendezvous channel
    let mut loader = Loader::new(Arc::clone(&folder), 2, 0, 0, 0);
    loader.next_batch().unwrap();
    drop(loader);
    // both threads have ended: only this test's reference to the folder is left
    assert_eq!(Arc::strong_count(&folder), 1);
}

#[test]
fn grid_layout_gap_and_pixel_values() {
    // 5 images of 4 x 4 in 3 columns: 2 rows, 3*4 + 2*2 by 2*4 + 2 pixels
    let n = 5;
    let values: Vec<f32> = (0..n * 3 * 16)
        .map(|i| {
            let (image, c) = (i / 48, i % 48 / 16);
            [-1.0, 0.0, 1.0, 2.0, -0.5][image] * [1.0, 0.5, -1.0][c]
        })
        .collect();
    let images = Tensor::from_vec(values, (n, 3, 4, 4), &Device::Cpu).unwrap();
    let grid = image_grid(&images, 3).unwrap();
    assert_eq!(grid.dimensions(), (16, 10));
    assert_eq!(grid.get_pixel(0, 0), &Rgb([0, 64, 255])); // image 0: -1, -0.5, 1
    assert_eq!(grid.get_pixel(4, 0), &Rgb([255, 255, 255])); // gap
    assert_eq!(grid.get_pixel(13, 3), &Rgb([255, 191, 0])); // image 2: 1, 0.5, -1
    assert_eq!(grid.get_pixel(7, 9), &Rgb([64, 96, 191])); // image 4, row 1 column 1: -0.5, -0.25, 0.5
    assert_eq!(grid.get_pixel(0, 6), &Rgb([255, 255, 0])); // image 3: 2, 1, -2, clamped
    assert_eq!(grid.get_pixel(13, 7), &Rgb([255, 255, 255])); // no sixth image
    assert!(image_grid(&images, 0).is_err());

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("grid.png");
    save_grid(&path, &images, 3).unwrap();
    let back = image::open(&path).unwrap().to_rgb8();
    assert_eq!(back, grid);
    let leftovers = std::fs::read_dir(dir.path()).unwrap().count();
    assert_eq!(leftovers, 1, "the temporary file was renamed");
    let err = save_grid(&dir.path().join("no/such/dir.png"), &images, 3).unwrap_err();
    assert!(matches!(err, VisualsError::Io { .. }), "{err}");
    assert!(err.to_string().contains("dir.png"), "{err}");
}

#[test]
fn gif_is_animated_and_loops() {
    use image::AnimationDecoder;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sweep.gif");
    let frames: Vec<RgbImage> = [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]
        .into_iter()
        .map(|c| RgbImage::from_pixel(12, 10, Rgb(c)))
        .collect();
    save_gif(&path, &frames, 100).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert!(
        bytes.windows(11).any(|w| w == b"NETSCAPE2.0"),
        "the loop extension is present"
    );
    let decoded = image::codecs::gif::GifDecoder::new(Cursor::new(bytes))
        .unwrap()
        .into_frames()
        .collect_frames()
        .unwrap();
    assert_eq!(decoded.len(), 4);
    for (frame, original) in decoded.iter().zip(&frames) {
        assert_eq!(frame.buffer().dimensions(), (12, 10));
        let p = frame.buffer().get_pixel(5, 5);
        assert_eq!([p[0], p[1], p[2]], original.get_pixel(5, 5).0);
        assert_eq!(frame.delay().numer_denom_ms(), (100, 1));
    }
    assert!(matches!(
        save_gif(&path, &[], 100),
        Err(VisualsError::NoFrames { .. })
    ));
    let mixed = [frames[0].clone(), RgbImage::new(3, 3)];
    assert!(matches!(
        save_gif(&path, &mixed, 100),
        Err(VisualsError::FrameSize { index: 1, .. })
    ));
}

#[test]
fn loss_plots_are_pngs_of_the_right_size_whatever_the_data() {
    let dir = tempfile::tempdir().unwrap();
    let curve: Vec<(f64, f64)> = (0..200)
        .map(|s| (s as f64 * 10.0, 2.0 * (-(s as f64) / 50.0).exp()))
        .collect();
    let mut noisy = curve.iter().map(|&(x, y)| (x, -y)).collect::<Vec<_>>();
    noisy[10].1 = f64::NAN;
    noisy[20].1 = f64::INFINITY;
    noisy[30].0 = f64::NAN;
    type Series = (String, Vec<(f64, f64)>);
    let cases: Vec<(&str, Vec<Series>)> = vec![
        (
            "two.png",
            vec![("L_dis".into(), curve.clone()), ("L_adv".into(), noisy)],
        ),
        ("empty.png", vec![]),
        ("no-points.png", vec![("L_sym".into(), vec![])]),
        ("one.png", vec![("L_imc".into(), vec![(5.0, 0.25)])]),
        (
            "nan.png",
            vec![("L_fc".into(), vec![(0.0, f64::NAN), (1.0, f64::NAN)])],
        ),
    ];
    for (name, series) in cases {
        let path = dir.path().join(name);
        plot_losses(&path, &series).unwrap_or_else(|e| panic!("{name}: {e}"));
        let image = image::open(&path).unwrap().to_rgb8();
        assert_eq!(image.dimensions(), (900, 500), "{name}");
        // the caption and axes at least: not a blank canvas
        let dark = image.pixels().filter(|p| p[0] < 100).count();
        assert!(dark > 500, "{name}: {dark} dark pixels");
    }
}
