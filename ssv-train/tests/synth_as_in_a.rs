//! `synth --domain b --as-in-a ...`: domain B with some of its differences from A taken back
//! from A, each alone, the others left as B drew them.

use std::process::Command;

use ssv_train::synth::sensor::Sensor;
use ssv_train::synth::{
    render, sample_in, sample_mixed, Category, Difference, Domain, Shape, Style,
};

/// A's light: from above the camera, in the `x = 0` plane, white.
fn is_as_in_a(light: &ssv_train::synth::raster::Lighting) -> bool {
    light.direction.x == 0.0 && light.colour == [1.0; 3] && light.direction.z < 0.0
}

#[test]
fn each_difference_is_taken_back_alone() {
    for i in 0..24 {
        let (v, b) = sample_in(Category::Head, Domain::B, 5, i);
        let take = |d: Difference| {
            let (w, style) = sample_mixed(Category::Head, Domain::B, &[d], 5, i);
            assert_eq!(v.to_deg(), w.to_deg(), "the viewpoint is B's");
            style
        };

        let light = take(Difference::Light);
        assert!(is_as_in_a(&light.lighting), "{:?}", light.lighting);
        assert_eq!(
            Style {
                lighting: b.lighting,
                ..light
            },
            b
        );

        let sensor = take(Difference::Sensor);
        assert_eq!(sensor.sensor, Sensor::NONE);
        assert_eq!(
            Style {
                sensor: b.sensor,
                ..sensor
            },
            b
        );

        let background = take(Difference::Background);
        assert!(background.background.texture.is_none());
        assert_eq!(
            Style {
                background: b.background,
                ..background
            },
            b
        );

        let framing = take(Difference::Framing);
        assert_eq!(framing.lens, None);
        assert!((0.95..1.05).contains(&framing.crop_scale));
        assert!(framing.crop_shift.x.abs() < 0.06 && framing.crop_shift.y.abs() < 0.06);
        assert_eq!(
            Style {
                crop_scale: b.crop_scale,
                crop_shift: b.crop_shift,
                lens: b.lens,
                ..framing
            },
            b
        );

        let head = take(Difference::Head);
        assert!(matches!(head.shape, Shape::Head(_)));
        assert!(matches!(b.shape, Shape::SmoothHead(_)));
        assert_eq!(
            Style {
                shape: b.shape.clone(),
                ..head
            },
            b
        );

        // The A style the differences come from does not depend on which are asked for.
        let (_, both) = sample_mixed(
            Category::Head,
            Domain::B,
            &[Difference::Light, Difference::Sensor],
            5,
            i,
        );
        assert_eq!(both.lighting, light.lighting);
        assert_eq!(both.sensor, Sensor::NONE);
    }
}

#[test]
fn the_command_renders_them_and_refuses_them_outside_domain_b() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("b-light-a");
    let synth = |domain: &str, out: &std::path::Path, as_in_a: &str| {
        Command::new(env!("CARGO_BIN_EXE_ssv-train"))
            .args(["synth", "--category", "head", "--domain", domain])
            .args([
                "--as-in-a",
                as_in_a,
                "--n",
                "3",
                "--size",
                "16",
                "--seed",
                "4",
            ])
            .args(["--threads", "1", "--out"])
            .arg(out)
            .output()
            .unwrap()
    };
    let run = synth("b", &out, "light,sensor");
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let taken = [Difference::Light, Difference::Sensor];
    let (v, style) = sample_mixed(Category::Head, Domain::B, &taken, 4, 2);
    let written = image::open(out.join("images/00002.png")).unwrap().to_rgb8();
    assert_eq!(written, render(&style, &v, 16));

    let refused = synth("a", &tmp.path().join("a"), "light");
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--domain b"));
    let unknown = synth("b", &tmp.path().join("c"), "hair");
    assert_eq!(unknown.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&unknown.stderr).contains("light, background"));
}
