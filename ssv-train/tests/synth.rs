//! The synthetic collections (`ssv_train::synth`, `ssv-train synth`): mirror symmetry of the
//! renders, the angle convention, front against back, determinism, the labels file, the
//! command's refusals, and what sets head domain B apart from A.

use std::path::Path;
use std::process::Command;

use image::RgbImage;
use nalgebra::Vector2;
use ssv_core::rotation::rotation_matrix;
use ssv_core::Viewpoint;
use ssv_train::synth::mesh::{ellipsoid, Material, Mesh, Vec3};
use ssv_train::synth::raster::{render_mesh, Background, Camera, Lighting};
use ssv_train::synth::{
    read_labels, render, sample, sample_in, write_collection, Category, Domain, Factors, Shape,
    SynthError, SynthOptions, FACTORS_FILE, FACTORS_HEADER, LABELS_HEADER,
};

/// Every renderer: both categories of domain A, and domain B's heads.
const SOURCES: [(Category, Domain); 3] = [
    (Category::Head, Domain::A),
    (Category::Car, Domain::A),
    (Category::Head, Domain::B),
];

fn options(category: Category, n: usize, size: u32, seed: u64, out: &Path) -> SynthOptions {
    SynthOptions {
        category,
        domain: Domain::A,
        as_in_a: Vec::new(),
        n,
        size,
        frame: 1.0,
        seed,
        out: out.to_path_buf(),
        threads: Some(1),
        progress: false,
    }
}

fn mirrored(img: &RgbImage) -> RgbImage {
    image::imageops::flip_horizontal(img)
}

fn max_abs_diff(a: &RgbImage, b: &RgbImage) -> u8 {
    a.as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| x.abs_diff(*y))
        .max()
        .unwrap()
}

fn mean_abs_diff(a: &RgbImage, b: &RgbImage) -> f64 {
    let sum: u64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| x.abs_diff(*y) as u64)
        .sum();
    sum as f64 / a.as_raw().len() as f64
}

/// The flip check: with a symmetric light, no crop shift and a plain background, the mirror
/// image of the render of `(a, e, t)` is the render of `(-a, e, -t)`.
#[test]
fn flipped_render_is_the_render_of_the_flipped_viewpoint() {
    let views = [
        (30.0, 10.0, 5.0),
        (-65.0, -25.0, 20.0),
        (80.0, 35.0, -28.0),
        (150.0, -20.0, 8.0),
    ];
    for (category, domain) in SOURCES {
        for index in 0..2 {
            let style = sample_in(category, domain, 7, index).1.symmetric();
            for (a, e, t) in views {
                let v = Viewpoint::from_deg(a, e, t);
                let direct = render(&style, &v, 40);
                let flipped = render(&style, &v.flip(), 40);
                let diff = max_abs_diff(&mirrored(&direct), &flipped);
                assert!(
                    diff <= 2,
                    "{category} {domain} style {index} at ({a}, {e}, {t}): max difference {diff}/255"
                );
                // And the check can fail: the unflipped render is not its own mirror image.
                assert!(
                    mean_abs_diff(&direct, &flipped) > 2.0,
                    "{category} at ({a}, {e}, {t}) looks symmetric"
                );
            }
        }
    }
}

/// Normal renders are not mirror-symmetric: the background and the crop shift break it (the
/// collection is not made of flip pairs).
#[test]
fn styles_break_image_symmetry() {
    let (v, style) = sample(Category::Head, 3, 0);
    let direct = render(&style, &v, 32);
    let flipped = render(&style, &v.flip(), 32);
    assert!(max_abs_diff(&mirrored(&direct), &flipped) > 10);
}

/// A grey ball with a red emissive marker on its surface at canonical `p`: the marker is
/// drawn where `R^T p` says, and hidden when `R^T p` points away from the camera (which sits
/// at `z = -inf`).
#[test]
fn a_marker_lands_where_r_transpose_p_predicts() {
    let direction = Vec3::new(0.45, -0.35, -0.82).normalize();
    let marker = direction * 0.9;
    let mut mesh = ellipsoid(
        Vec3::zeros(),
        Vec3::repeat(0.8),
        &nalgebra::Matrix3::identity(),
        24,
        |_| Material::matte([0.5, 0.5, 0.5]),
    );
    mesh.extend(&ellipsoid(
        marker,
        Vec3::repeat(0.1),
        &nalgebra::Matrix3::identity(),
        12,
        |_| Material::lamp([1.0, 0.0, 0.0], 1.0),
    ));
    let lighting = Lighting {
        direction: -Vec3::z(),
        intensity: 0.5,
        ambient: 0.3,
        colour: [1.0; 3],
    };
    let background = Background::uniform([0.0, 0.0, 0.0]);
    let size = 64;
    let is_red = |p: &image::Rgb<u8>| p[0] > 120 && p[1] < 40 && p[2] < 40;
    let mut seen = 0;
    let mut hidden = 0;
    for (a, e, t) in [
        (0.0, 0.0, 0.0),
        (90.0, 0.0, 0.0),
        (-30.0, 0.0, 0.0),
        (0.0, 40.0, 0.0),
        (0.0, -40.0, 0.0),
        (0.0, 0.0, 60.0),
        (25.0, -20.0, 35.0),
        (150.0, 0.0, 0.0),
        (-160.0, 30.0, 10.0),
    ] {
        let v = Viewpoint::from_deg(a, e, t);
        let camera = Camera::new(&v, 1.1, Vector2::new(0.05, -0.04));
        let img = render_mesh(&mesh, &camera, &lighting, &background, size, 3);
        let q = rotation_matrix(&v).transpose() * direction;
        let (mut n, mut sx, mut sy) = (0.0, 0.0, 0.0);
        for (x, y, p) in img.enumerate_pixels() {
            if is_red(p) {
                n += 1.0;
                sx += x as f64 + 0.5;
                sy += y as f64 + 0.5;
            }
        }
        // Hidden only when wholly behind the ball's silhouette: |q_xy| * 0.9 + 0.1 < 0.8.
        if q.z < -0.4 {
            seen += 1;
            assert!(
                n > 3.0,
                "({a}, {e}, {t}): marker facing the camera not drawn"
            );
            let (px, py) = camera.pixel(&marker, size);
            // The pixel position by hand: q = R^T p / half_extent + shift, x right, y down.
            let by_hand = rotation_matrix(&v).transpose() * marker / 1.1;
            let hx = (by_hand.x + 0.05 + 1.0) * 0.5 * size as f64;
            let hy = (by_hand.y - 0.04 + 1.0) * 0.5 * size as f64;
            assert!((px - hx).abs() < 1e-9 && (py - hy).abs() < 1e-9);
            let (cx, cy) = (sx / n, sy / n);
            assert!(
                (cx - px).abs() < 1.0 && (cy - py).abs() < 1.0,
                "({a}, {e}, {t}): marker at ({cx:.2}, {cy:.2}), predicted ({px:.2}, {py:.2})"
            );
        } else if q.z > 0.7 {
            hidden += 1;
            assert_eq!(n, 0.0, "({a}, {e}, {t}): marker behind the ball is drawn");
        }
    }
    assert!(seen >= 5 && hidden >= 2, "seen {seen}, hidden {hidden}");
}

/// The documented turns, seen on the lips (coloured uniquely): positive azimuth swings the
/// face to the image's right, positive elevation moves it up, positive tilt turns the head
/// counter-clockwise (the chin moves right, the top of the head left).
#[test]
fn documented_turns_of_a_head() {
    let (_, mut style) = sample(Category::Head, 0, 0);
    style = style.symmetric();
    style.background = Background::uniform([0.0, 0.0, 0.0]);
    style.lighting = Lighting {
        direction: -Vec3::z(),
        intensity: 0.0,
        ambient: 1.0,
        colour: [1.0; 3],
    };
    let Shape::Head(head) = &mut style.shape else {
        unreachable!()
    };
    head.skin = [1.0, 0.0, 0.0];
    head.lips = [0.0, 1.0, 0.0];
    head.hair = [0.0, 0.0, 1.0];
    let size = 96;
    let centroid = |v: Viewpoint, want: fn(&image::Rgb<u8>) -> bool| {
        let img = render(&style, &v, size);
        let (mut n, mut sx, mut sy) = (0.0, 0.0, 0.0);
        for (x, y, p) in img.enumerate_pixels() {
            if want(p) {
                n += 1.0;
                sx += x as f64;
                sy += y as f64;
            }
        }
        assert!(n > 3.0, "{:?}: {n} pixels", v.to_deg());
        (sx / n, sy / n)
    };
    let lips = |p: &image::Rgb<u8>| p[1] > 160 && p[0] < 90 && p[2] < 60;
    let hair = |p: &image::Rgb<u8>| p[2] > 160 && p[0] < 90 && p[1] < 60;
    let deg = Viewpoint::from_deg;
    let (x0, y0) = centroid(deg(0.0, 0.0, 0.0), lips);
    assert!((x0 - 47.5).abs() < 1.0, "front view: lips at x {x0}");
    let (x, _) = centroid(deg(50.0, 0.0, 0.0), lips);
    assert!(x > x0 + 10.0, "azimuth +50: lips at x {x}, front {x0}");
    let (_, y) = centroid(deg(0.0, 35.0, 0.0), lips);
    assert!(y < y0 - 10.0, "elevation +35: lips at y {y}, front {y0}");
    let (_, y) = centroid(deg(0.0, -35.0, 0.0), lips);
    assert!(y > y0 + 4.0, "elevation -35: lips at y {y}, front {y0}");
    let (x, _) = centroid(deg(0.0, 0.0, 30.0), lips);
    assert!(x > x0 + 4.0, "tilt +30: lips at x {x}, front {x0}");
    let (hx0, _) = centroid(deg(0.0, 0.0, 0.0), hair);
    let (hx, _) = centroid(deg(0.0, 0.0, 30.0), hair);
    assert!(hx < hx0 - 4.0, "tilt +30: hair at x {hx}, was {hx0}");
}

/// Tail lights are at the back: none at the front view, on the left at azimuth +120 (the
/// back swings left), on the right at -120.
#[test]
fn tail_lights_follow_the_convention() {
    let (_, mut style) = sample(Category::Car, 0, 1);
    style = style.symmetric();
    style.background = Background::uniform([0.0, 0.6, 0.0]);
    let Shape::Car(car) = &mut style.shape else {
        unreachable!()
    };
    car.paint = [0.2, 0.3, 0.9];
    car.head_light = [1.0, 1.0, 1.0];
    let size = 64;
    let red = |v: Viewpoint| {
        let img = render(&style, &v, size);
        let (mut n, mut sx) = (0.0, 0.0);
        for (x, _, p) in img.enumerate_pixels() {
            if p[0] > 150 && p[1] < 70 && p[2] < 70 {
                n += 1.0;
                sx += x as f64 + 0.5;
            }
        }
        (n, if n > 0.0 { sx / n } else { f64::NAN })
    };
    let centre = size as f64 / 2.0;
    assert_eq!(red(Viewpoint::from_deg(0.0, -10.0, 0.0)).0, 0.0);
    let (n, x) = red(Viewpoint::from_deg(120.0, -10.0, 0.0));
    assert!(
        n > 4.0 && x < centre - 5.0,
        "azimuth +120: {n} red pixels at x {x}"
    );
    let (n, x) = red(Viewpoint::from_deg(-120.0, -10.0, 0.0));
    assert!(
        n > 4.0 && x > centre + 5.0,
        "azimuth -120: {n} red pixels at x {x}"
    );
    assert!(red(Viewpoint::from_deg(180.0, -10.0, 0.0)).0 > 8.0);
}

/// Front and back views differ a lot (the viewpoint is recoverable over the whole range):
/// the mean difference over the object's pixels, against the back and its mirror image. In
/// domain B a bald head with a beard the colour of its skin comes close, as in photographs,
/// so there each style need only differ by 8 and the mean by 15.
#[test]
fn front_and_back_are_distinguishable() {
    for (category, domain) in SOURCES {
        let (each, mean) = match domain {
            Domain::A => (15.0, 15.0),
            Domain::B => (8.0, 15.0),
        };
        let mut total = 0.0;
        for index in 0..6 {
            let (_, style) = sample_in(category, domain, 11, index);
            let style = style.symmetric();
            let ground = style.background.from.map(|c| (c * 255.0).round() as i32);
            let size = 48;
            let front = render(&style, &Viewpoint::from_deg(0.0, 0.0, 0.0), size);
            let back = render(&style, &Viewpoint::from_deg(180.0, 0.0, 0.0), size);
            let object_diff = |a: &RgbImage, b: &RgbImage| {
                let is_object =
                    |p: &image::Rgb<u8>| (0..3).any(|k| (p[k] as i32 - ground[k]).abs() > 8);
                let (mut n, mut sum) = (0.0, 0.0);
                for (pa, pb) in a.pixels().zip(b.pixels()) {
                    if is_object(pa) || is_object(pb) {
                        n += 3.0;
                        sum += (0..3).map(|k| pa[k].abs_diff(pb[k]) as f64).sum::<f64>();
                    }
                }
                sum / n
            };
            let d = object_diff(&front, &back).min(object_diff(&mirrored(&front), &back));
            assert!(
                d > each,
                "{category} {domain} style {index}: front and back differ by {d:.1}/255 on the object"
            );
            total += d;
        }
        assert!(
            total / 6.0 > mean,
            "{category} {domain}: front and back differ by {:.1}/255 on average",
            total / 6.0
        );
    }
}

fn folder_bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files = Vec::new();
    for sub in ["", "images"] {
        for entry in std::fs::read_dir(dir.join(sub)).unwrap() {
            let path = entry.unwrap().path();
            if path.is_file() {
                let name = path.strip_prefix(dir).unwrap().display().to_string();
                files.push((name, std::fs::read(&path).unwrap()));
            }
        }
    }
    files.sort();
    files
}

#[test]
fn collections_are_deterministic_for_a_seed_and_any_thread_count() {
    for domain in Domain::ALL {
        let tmp = tempfile::tempdir().unwrap();
        let dirs: Vec<_> = ["a", "b", "c"].iter().map(|d| tmp.path().join(d)).collect();
        let head = |n, seed, dir: &Path, threads| SynthOptions {
            domain,
            threads: Some(threads),
            ..options(Category::Head, n, 24, seed, dir)
        };
        write_collection(&head(6, 5, &dirs[0], 1)).unwrap();
        write_collection(&head(6, 5, &dirs[1], 2)).unwrap();
        write_collection(&head(6, 6, &dirs[2], 1)).unwrap();
        let (a, b, c) = (
            folder_bytes(&dirs[0]),
            folder_bytes(&dirs[1]),
            folder_bytes(&dirs[2]),
        );
        assert_eq!(
            a.len(),
            9,
            "6 images, labels.csv, factors.csv and boxes.csv"
        );
        assert!(
            a == b,
            "domain {domain}: 1 and 2 threads wrote different collections"
        );
        for ((name, x), (_, y)) in a.iter().zip(&c) {
            assert_ne!(
                x, y,
                "domain {domain}: {name} is the same for seeds 5 and 6"
            );
        }
        // Image i does not depend on n.
        let fewer = tmp.path().join("fewer");
        write_collection(&head(2, 5, &fewer, 1)).unwrap();
        assert_eq!(
            std::fs::read(fewer.join("images/00001.png")).unwrap(),
            std::fs::read(dirs[0].join("images/00001.png")).unwrap(),
            "domain {domain}"
        );
    }
}

#[test]
fn factors_list_each_image_style() {
    let tmp = tempfile::tempdir().unwrap();
    for category in Category::ALL {
        let dir = tmp.path().join(category.name());
        write_collection(&options(category, 5, 16, 4, &dir)).unwrap();
        let text = std::fs::read_to_string(dir.join(FACTORS_FILE)).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(FACTORS_HEADER));
        assert_eq!(
            FACTORS_HEADER.split(',').count(),
            1 + std::mem::size_of::<Factors>() / std::mem::size_of::<f64>(),
            "a name for every factor"
        );
        let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
        assert_eq!(rows.len(), 5);
        for (i, row) in rows.iter().enumerate() {
            assert_eq!(row[0], format!("images/{i:05}.png"));
            let values: Vec<f64> = row[1..].iter().map(|v| v.parse().unwrap()).collect();
            let (_, style) = sample(category, 4, i as u64);
            assert_eq!(values, style.factors(), "{category} image {i}");
            assert_eq!(values[5], style.crop_scale);
            assert_eq!(
                [values[6], values[7]],
                [style.crop_shift.x, style.crop_shift.y]
            );
        }
        let names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(
            names.iter().all(|n| !n.starts_with('.')),
            "temporary files left: {names:?}"
        );
    }
}

#[test]
fn labels_round_trip_and_lie_in_range() {
    let tmp = tempfile::tempdir().unwrap();
    for (category, domain) in SOURCES {
        let dir = tmp.path().join(format!("{category}-{domain}"));
        let options = SynthOptions {
            domain,
            ..options(category, 12, 16, 3, &dir)
        };
        let report = write_collection(&options).unwrap();
        assert_eq!(report.images, 12);
        let text = std::fs::read_to_string(dir.join("labels.csv")).unwrap();
        assert_eq!(text.lines().next(), Some(LABELS_HEADER));
        let labels = read_labels(&report.labels).unwrap();
        assert_eq!(labels.len(), 12);
        let range = category.viewpoint_range();
        for (i, label) in labels.iter().enumerate() {
            assert_eq!(label.file, format!("images/{i:05}.png"));
            let img = image::open(dir.join(&label.file)).unwrap();
            assert_eq!((img.width(), img.height()), (16, 16));
            let (used, _) = sample_in(category, domain, 3, i as u64);
            for (k, (got, want)) in label
                .viewpoint
                .as_array()
                .iter()
                .zip(used.as_array())
                .enumerate()
            {
                assert!((got - want).abs() < 1e-12, "{category} {i} angle {k}");
            }
            let v = label.viewpoint;
            for ((name, [lo, hi]), value) in range.named().iter().zip(v.as_array()) {
                assert!(
                    value > lo - 1e-12 && value <= hi + 1e-12,
                    "{category} {i}: {name} {value} outside ({lo}, {hi}]"
                );
            }
        }
    }
}

#[test]
fn viewpoints_cover_the_documented_ranges() {
    let deg = |category, index| sample(category, 1, index).0.to_deg();
    let heads: Vec<[f64; 3]> = (0..400).map(|i| deg(Category::Head, i)).collect();
    let cars: Vec<[f64; 3]> = (0..400).map(|i| deg(Category::Car, i)).collect();
    let span = |views: &[[f64; 3]], k: usize| {
        let lo = views.iter().map(|v| v[k]).fold(f64::INFINITY, f64::min);
        let hi = views.iter().map(|v| v[k]).fold(f64::NEG_INFINITY, f64::max);
        (lo, hi)
    };
    let near = |(lo, hi): (f64, f64), (want_lo, want_hi): (f64, f64)| {
        lo >= want_lo && hi <= want_hi && lo < want_lo + 5.0 && hi > want_hi - 5.0
    };
    assert!(near(span(&heads, 0), (-80.0, 80.0)));
    assert!(near(span(&heads, 1), (-40.0, 40.0)));
    assert!(near(span(&heads, 2), (-30.0, 30.0)));
    assert!(near(span(&cars, 0), (-180.0, 180.0)));
    assert!(near(span(&cars, 1), (-35.0, 5.0)));
    assert!(near(span(&cars, 2), (-10.0, 10.0)));
    // Domain B keeps A's ranges: image i of a seed is seen from the same viewpoint in both.
    for i in 0..400 {
        let b = sample_in(Category::Head, Domain::B, 1, i).0.to_deg();
        assert_eq!(b, heads[i as usize], "image {i}");
    }
}

#[test]
fn refuses_bad_options_and_used_folders() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("c");
    let bad = |o: SynthOptions| matches!(write_collection(&o), Err(SynthError::Options(_)));
    assert!(bad(options(Category::Car, 0, 16, 0, &dir)));
    assert!(bad(options(Category::Car, 1, 15, 0, &dir)));
    let mut zero_threads = options(Category::Car, 1, 16, 0, &dir);
    zero_threads.threads = Some(0);
    assert!(bad(zero_threads));
    assert!(!dir.exists(), "nothing is written for bad options");

    // An empty existing folder, or one with an empty images/, is fine.
    std::fs::create_dir_all(dir.join("images")).unwrap();
    write_collection(&options(Category::Car, 2, 16, 0, &dir)).unwrap();
    let used = write_collection(&options(Category::Car, 2, 16, 0, &dir));
    assert!(
        matches!(used, Err(SynthError::OutputInUse { .. })),
        "{used:?}"
    );
    // An unfinished collection (images, no labels) is refused too.
    std::fs::remove_file(dir.join("labels.csv")).unwrap();
    let unfinished = write_collection(&options(Category::Car, 2, 16, 0, &dir));
    assert!(
        matches!(unfinished, Err(SynthError::OutputInUse { .. })),
        "{unfinished:?}"
    );
}

#[test]
fn read_labels_reports_the_bad_line() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("labels.csv");
    std::fs::write(
        &path,
        format!("{LABELS_HEADER}\nimages/00000.png,1,2,3\nimages/00001.png,1,x,3\n"),
    )
    .unwrap();
    match read_labels(&path) {
        Err(SynthError::Labels { line, .. }) => assert_eq!(line, 3),
        other => panic!("{other:?}"),
    }
    std::fs::write(&path, "file,a,e,t\n").unwrap();
    assert!(matches!(
        read_labels(&path),
        Err(SynthError::Labels { line: 1, .. })
    ));
}

#[test]
fn the_command_writes_a_collection_and_refuses_to_overwrite_it() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cars");
    let run = || {
        Command::new(env!("CARGO_BIN_EXE_ssv-train"))
            .args([
                "synth",
                "--category",
                "car",
                "--n",
                "3",
                "--size",
                "16",
                "--seed",
                "2",
            ])
            .arg("--out")
            .arg(&out)
            .args(["--threads", "1"])
            .output()
            .unwrap()
    };
    let first = run();
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let labels = read_labels(&out.join("labels.csv")).unwrap();
    assert_eq!(labels.len(), 3);
    assert_eq!(std::fs::read(out.join("images/00002.png")).unwrap(), {
        let (v, style) = sample(Category::Car, 2, 2);
        let mut png = std::io::Cursor::new(Vec::new());
        render(&style, &v, 16)
            .write_to(&mut png, image::ImageFormat::Png)
            .unwrap();
        png.into_inner()
    });
    let second = run();
    assert!(!second.status.success());
    let message = String::from_utf8_lossy(&second.stderr);
    assert!(message.contains("already holds labels.csv"), "{message}");
    let unknown = Command::new(env!("CARGO_BIN_EXE_ssv-train"))
        .args(["synth", "--category", "bus", "--n", "1", "--out"])
        .arg(tmp.path().join("bus"))
        .output()
        .unwrap();
    assert!(!unknown.status.success());
    assert!(String::from_utf8_lossy(&unknown.stderr).contains("head or car"));
}

/// Every renderer's style keeps its object mirror-symmetric about x = 0.
#[test]
fn objects_are_mirror_symmetric() {
    for (category, domain) in SOURCES {
        for index in 0..8 {
            let mesh: Mesh = sample_in(category, domain, 9, index).1.mesh();
            let mirror = mesh.mirror_x();
            let key = |m: &Mesh| {
                let mut corners: Vec<[i64; 3]> = m
                    .vertices
                    .iter()
                    .map(|v| {
                        let p = v.position * 1e6;
                        [p.x.round() as i64, p.y.round() as i64, p.z.round() as i64]
                    })
                    .collect();
                corners.sort();
                corners
            };
            assert!(
                key(&mesh) == key(&mirror),
                "{category} {domain} style {index}"
            );
        }
    }
}

/// What sets domain B apart, drawn as documented in docs/synthetic-data.md: over 400 styles,
/// accessories at about their rates, lights from varied directions and colours, textured
/// backgrounds, a looser perspective crop and sensor effects; domain A has none of these.
#[test]
fn domain_b_draws_what_sets_it_apart_from_a() {
    use ssv_train::synth::smooth_head::Beard;
    let n = 400;
    let styles: Vec<_> = (0..n)
        .map(|i| sample_in(Category::Head, Domain::B, 2, i).1)
        .collect();
    let rate = |f: &dyn Fn(&ssv_train::synth::Style) -> bool| {
        styles.iter().filter(|s| f(s)).count() as f64 / n as f64
    };
    let head = |s: &ssv_train::synth::Style| match &s.shape {
        Shape::SmoothHead(h) => h.clone(),
        other => panic!("domain B drew {other:?}"),
    };
    let near = |got: f64, want: f64| (got - want).abs() < 0.08;
    assert!(near(rate(&|s| head(s).glasses.is_some()), 0.35));
    assert!(near(rate(&|s| head(s).hat.is_some()), 0.30));
    assert!(near(rate(&|s| head(s).beard == Beard::Full), 0.20));
    assert!(near(rate(&|s| head(s).hairline.is_none()), 0.10));
    assert!(near(rate(&|s| head(s).long_hair), 0.36));
    assert!(near(rate(&|s| s.background.texture.is_some()), 0.85));
    assert!(near(rate(&|s| s.sensor.jpeg_quality.is_some()), 0.70));
    assert!(near(rate(&|s| s.sensor.blur > 0.0), 0.70));
    assert!(rate(&|s| s.lighting.direction.x.abs() > 0.5) > 0.3);
    assert!(rate(&|s| s.lighting.colour[0] - s.lighting.colour[2] > 0.1) > 0.12);
    assert!(rate(&|s| s.lighting.colour[2] - s.lighting.colour[0] > 0.1) > 0.12);
    assert!(styles
        .iter()
        .all(|s| s.lens.is_some_and(|d| (2.2..4.5).contains(&d))));
    assert!(styles.iter().all(|s| (0.80..0.95).contains(&s.crop_scale)));

    for i in 0..100 {
        let a = sample(Category::Head, 2, i).1;
        assert!(matches!(a.shape, Shape::Head(_)));
        assert_eq!((a.lens, a.background.texture), (None, None));
        assert_eq!(a.sensor, ssv_train::synth::sensor::Sensor::NONE);
        assert_eq!(a.lighting.direction.x, 0.0);
        assert_eq!(a.lighting.colour, [1.0; 3]);
    }
}

/// The same viewpoint in both domains gives images far apart: B is not A with noise.
#[test]
fn the_domains_render_the_same_viewpoint_differently() {
    let mut total = 0.0;
    for i in 0..8 {
        let (v, a) = sample_in(Category::Head, Domain::A, 4, i);
        let (w, b) = sample_in(Category::Head, Domain::B, 4, i);
        assert_eq!(v.to_deg(), w.to_deg());
        total += mean_abs_diff(&render(&a, &v, 32), &render(&b, &v, 32));
    }
    assert!(total / 8.0 > 25.0, "mean difference {}/255", total / 8.0);
}

#[test]
fn domain_b_exists_for_heads_only() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("cars-b");
    let cars_b = SynthOptions {
        domain: Domain::B,
        ..options(Category::Car, 2, 16, 0, &dir)
    };
    match write_collection(&cars_b) {
        Err(SynthError::Options(message)) => {
            assert!(message.contains("heads only"), "{message}")
        }
        other => panic!("{other:?}"),
    }
    assert!(!dir.exists());
    let out = tmp.path().join("heads-b");
    let run = Command::new(env!("CARGO_BIN_EXE_ssv-train"))
        .args(["synth", "--category", "head", "--domain", "b", "--n", "2"])
        .args(["--size", "16", "--seed", "3", "--threads", "1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let (v, style) = sample_in(Category::Head, Domain::B, 3, 1);
    let written = image::open(out.join("images/00001.png")).unwrap().to_rgb8();
    assert_eq!(written, render(&style, &v, 16));
    let unknown = Command::new(env!("CARGO_BIN_EXE_ssv-train"))
        .args([
            "synth",
            "--category",
            "head",
            "--domain",
            "c",
            "--n",
            "1",
            "--out",
        ])
        .arg(tmp.path().join("c"))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&unknown.stderr).contains("a or b"));
}
