//! Scenes and boxes (`ssv-train synth --frame`): a scene shows the crop's object where its
//! placement says, and `boxes.csv` holds the object's tight box.

use nalgebra::Vector2;
use ssv_train::synth::raster::{render_mesh, Background};
use ssv_train::synth::{
    image_file, render_in, sample, write_collection, Category, Domain, Placement, SynthError,
    SynthOptions, BOXES_FILE, BOXES_HEADER,
};

fn options(n: usize, size: u32, frame: f64, out: &std::path::Path) -> SynthOptions {
    SynthOptions {
        category: Category::Head,
        domain: Domain::A,
        as_in_a: Vec::new(),
        n,
        size,
        frame,
        seed: 9,
        out: out.to_path_buf(),
        threads: Some(1),
        progress: false,
    }
}

/// The box in a `frame`-times-wider scene of `scene` pixels, from the crop's box in `crop`
/// pixels by hand: a crop pixel `c` is at `2 c / crop - 1` in the crop's normalized frame, at
/// `that / frame + offset` in the scene's, and at `(that + 1) scene / 2` in its pixels.
fn box_in_scene(crop_box: [f64; 4], crop: f64, scene: f64, p: &Placement) -> [f64; 4] {
    let to_scene =
        |c: f64, offset: f64| ((2.0 * c / crop - 1.0) / p.frame + offset + 1.0) * scene / 2.0;
    [
        to_scene(crop_box[0], p.offset.x),
        to_scene(crop_box[1], p.offset.y),
        to_scene(crop_box[2], p.offset.x),
        to_scene(crop_box[3], p.offset.y),
    ]
}

#[test]
fn a_scene_holds_the_crop_where_its_placement_says() {
    for category in Category::ALL {
        for index in 0..4 {
            let (viewpoint, style) = sample(category, 3, index);
            let placement = Placement::sample(2.5, 3, index);
            let reach = 1.0 - 1.0 / 2.5;
            assert!(
                placement.offset.x.abs() <= reach && placement.offset.y.abs() <= reach,
                "the crop leaves the scene: {placement:?}"
            );
            let (_, crop_box) = render_in(&style, &viewpoint, 64, &Placement::CROP);
            let (_, scene_box) = render_in(&style, &viewpoint, 160, &placement);
            let want = box_in_scene(crop_box, 64.0, 160.0, &placement);
            for (got, want) in scene_box.iter().zip(want) {
                assert!(
                    (got - want).abs() < 1e-9,
                    "{category} {index}: {scene_box:?} against {want:?}"
                );
            }
            // An object fills most of its crop: the box is neither a point nor much past the frame.
            let side = (crop_box[2] - crop_box[0]).max(crop_box[3] - crop_box[1]);
            assert!(
                (32.0..=70.0).contains(&side),
                "{category} {index}: side {side}"
            );
        }
    }
    // Different images sit at different places.
    assert_ne!(Placement::sample(2.5, 3, 0), Placement::sample(2.5, 3, 1));
    assert_eq!(Placement::sample(1.0, 3, 0), Placement::CROP);
}

#[test]
fn the_box_is_the_tight_box_of_the_drawn_object() {
    // The boxed part drawn alone over a uniform background: the pixels that differ from the
    // background are its own, and their extent must match the box to a pixel.
    for category in Category::ALL {
        for index in 0..3 {
            let (viewpoint, style) = sample(category, 5, index);
            let placement = Placement {
                frame: 2.0,
                offset: Vector2::new(0.3, -0.2),
            };
            let (_, [x0, y0, x1, y1]) = render_in(&style, &viewpoint, 128, &placement);
            let camera = style
                .camera(&viewpoint)
                .widened(placement.frame, placement.offset);
            let image = render_mesh(
                &style.boxed_mesh(),
                &camera,
                &style.lighting,
                &Background::uniform([0.0, 0.0, 1.0]),
                128,
                3,
            );
            let background = *image.get_pixel(0, 0);
            let (mut lo, mut hi) = ([u32::MAX; 2], [0u32; 2]);
            for (x, y, pixel) in image.enumerate_pixels() {
                let differs = pixel
                    .0
                    .iter()
                    .zip(background.0)
                    .any(|(a, b)| a.abs_diff(b) > 3);
                if differs {
                    lo = [lo[0].min(x), lo[1].min(y)];
                    hi = [hi[0].max(x), hi[1].max(y)];
                }
            }
            assert!(lo[0] <= hi[0], "{category} {index}: nothing drawn");
            // Pixel i covers [i, i + 1): the drawn pixels span [lo, hi + 1).
            let drawn = [
                lo[0] as f64,
                lo[1] as f64,
                hi[0] as f64 + 1.0,
                hi[1] as f64 + 1.0,
            ];
            for (got, want) in [x0, y0, x1, y1].iter().zip(drawn) {
                assert!(
                    (got - want).abs() <= 1.0,
                    "{category} {index}: box {:?} against drawn {drawn:?}",
                    [x0, y0, x1, y1]
                );
            }
        }
    }
}

#[test]
fn boxes_csv_lists_each_image_box() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("scenes");
    write_collection(&options(3, 40, 2.0, &dir)).unwrap();
    let text = std::fs::read_to_string(dir.join(BOXES_FILE)).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(BOXES_HEADER));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 3);
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row[0], image_file(i, 3));
        assert!(dir.join(row[0]).is_file());
        let values: Vec<f64> = row[1..].iter().map(|v| v.parse().unwrap()).collect();
        let (viewpoint, style) = sample(Category::Head, 9, i as u64);
        let (_, bounds) = render_in(&style, &viewpoint, 40, &Placement::sample(2.0, 9, i as u64));
        for (got, want) in values.iter().zip(bounds) {
            assert!(
                (got - want).abs() <= 0.005,
                "image {i}: {values:?} against {bounds:?}"
            );
        }
    }
}

#[test]
fn refuses_a_frame_narrower_than_the_crop() {
    let tmp = tempfile::tempdir().unwrap();
    for frame in [0.5, 9.0, f64::NAN] {
        match write_collection(&options(1, 16, frame, &tmp.path().join("x"))) {
            Err(SynthError::Options(message)) => assert!(message.contains("--frame"), "{message}"),
            other => panic!("frame {frame}: {other:?}"),
        }
    }
}
