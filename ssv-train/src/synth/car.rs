//! A procedural car: a body and a cabin (extruded side profiles), glass windshield, rear and
//! side windows, four wheels with hubs, head lights and a grille at the front, red tail lights
//! and a number plate at the back, bumpers and wing mirrors.
//!
//! Canonical frame (see [`super`]): the car's centre at the origin, its front towards `-z`,
//! its roof towards `-y`, its left side (the driver's left) at `+x`. Length 2 (`z` from -1 to
//! 1), half-width about 0.4-0.48, height 0.55-0.85, vertically centred. Every part is
//! symmetric about `x = 0`.

use nalgebra::Matrix3;
use rand::Rng;

use super::mesh::{cuboid, cylinder_x, polygon_x, prism_x, Material, Mesh, Vec3};
use super::{jitter, pick};

/// Shape and colours of one car. Heights are above the ground; `z` runs from the front (-1)
/// to the back (+1).
#[derive(Debug, Clone, PartialEq)]
pub struct CarStyle {
    pub half_width: f64,
    /// Roof height.
    pub height: f64,
    pub ground_clearance: f64,
    /// Height of the waist line (top of the bonnet and boot, bottom of the windows).
    pub belt: f64,
    /// Height of the front edge of the bonnet.
    pub nose: f64,
    /// `z` of the windshield's foot and top, the rear window's top and foot.
    pub windshield: [f64; 2],
    pub rear_window: [f64; 2],
    /// Cabin half-width as a fraction of the body's.
    pub cabin_width: f64,
    pub wheel_radius: f64,
    /// `z` of the front and rear axles.
    pub axles: [f64; 2],
    pub paint: [f32; 3],
    pub head_light: [f32; 3],
    pub hub: [f32; 3],
}

const PAINTS: [[f32; 3]; 10] = [
    [0.92, 0.92, 0.92],
    [0.08, 0.08, 0.09],
    [0.62, 0.63, 0.65],
    [0.35, 0.36, 0.38],
    [0.72, 0.08, 0.08],
    [0.10, 0.22, 0.55],
    [0.30, 0.55, 0.85],
    [0.12, 0.38, 0.18],
    [0.90, 0.75, 0.15],
    [0.55, 0.30, 0.12],
];

const GLASS: Material = Material::shiny([0.10, 0.13, 0.18], 0.9, 40.0);
const TYRE: Material = Material::matte([0.07, 0.07, 0.07]);
const TRIM: Material = Material::shiny([0.12, 0.12, 0.13], 0.2, 10.0);
const TAIL_LIGHT: Material = Material::lamp([0.85, 0.06, 0.05], 0.6);

impl CarStyle {
    pub fn sample(rng: &mut impl Rng) -> Self {
        let height: f64 = rng.random_range(0.55..0.85);
        let ground_clearance = rng.random_range(0.08..0.14) * height / 0.65;
        let belt = height * rng.random_range(0.55..0.64);
        let ws0 = rng.random_range(-0.50..-0.25);
        let ws1 = ws0 + rng.random_range(0.28..0.45);
        let rw0 = rng.random_range(0.30..0.70_f64).max(ws1 + 0.3);
        // Short rear windows are saloons, long ones reach the tail (hatchbacks, estates).
        let rw1 = (rw0 + rng.random_range(0.12..0.45)).min(0.98);
        let wheel_radius = rng.random_range(0.15..0.20) * (height / 0.65).sqrt();
        let paint = pick(rng, &PAINTS);
        let paint = jitter(rng, paint, 0.05);
        Self {
            half_width: rng.random_range(0.40..0.48),
            height,
            ground_clearance,
            belt,
            nose: belt - rng.random_range(0.04..0.10),
            windshield: [ws0, ws1],
            rear_window: [rw0, rw1],
            cabin_width: rng.random_range(0.84..0.92),
            wheel_radius,
            axles: [-rng.random_range(0.60..0.70), rng.random_range(0.58..0.70)],
            paint,
            head_light: if rng.random_bool(0.6) {
                [1.0, 1.0, 0.96]
            } else {
                [1.0, 0.90, 0.62]
            },
            hub: jitter(rng, [0.70, 0.71, 0.73], 0.08),
        }
    }

    /// The car as a mesh in its canonical frame.
    pub fn mesh(&self) -> Mesh {
        let w = self.half_width;
        let top = 0.5 * self.height;
        // Canonical y of a height above the ground (y points down).
        let y = |h: f64| top - h;
        let (gc, belt, roof) = (self.ground_clearance, self.belt, self.height);
        let paint = Material::shiny(self.paint, 0.5, 25.0);
        let none = Matrix3::identity();
        let mut mesh = Mesh::new();

        // Body: bonnet, boot, a slightly raked nose and tail, chamfered underneath.
        let [ws0, ws1] = self.windshield;
        let [rw0, rw1] = self.rear_window;
        let body = [
            (-0.95, y(gc)),
            (-1.0, y(gc + 0.06)),
            (-0.98, y(self.nose)),
            (-0.85, y(self.nose + 0.3 * (belt - self.nose))),
            (ws0, y(belt)),
            (rw1.min(0.95), y(belt)),
            (1.0, y(belt - 0.03)),
            (1.0, y(gc + 0.06)),
            (0.95, y(gc)),
        ];
        // The strips under the bumpers and the floor are dark.
        mesh.extend(&prism_x(
            &body,
            w,
            |i| if matches!(i, 0 | 7 | 8) { TRIM } else { paint },
            paint,
        ));

        // Cabin: windshield, roof, rear window; paint on the sides with glass over it.
        let wc = w * self.cabin_width;
        let cabin = [
            (ws0, y(belt)),
            (ws1, y(roof)),
            (rw0, y(roof)),
            (rw1, y(belt)),
        ];
        mesh.extend(&prism_x(
            &cabin,
            wc,
            |i| match i {
                0 | 2 => GLASS,
                _ => paint,
            },
            paint,
        ));
        let (hb, ht) = (belt + 0.025, roof - 0.03);
        let at = |z0: f64, z1: f64, h: f64| z0 + (z1 - z0) * (h - belt) / (roof - belt);
        let pillar = 0.5 * (ws1 + rw0);
        let inset = 0.035;
        let mut side = Mesh::new();
        side.extend(&polygon_x(
            &[
                (at(ws0, ws1, hb) + inset, y(hb)),
                (at(ws0, ws1, ht) + inset, y(ht)),
                (pillar - 0.02, y(ht)),
                (pillar - 0.02, y(hb)),
            ],
            wc + 0.004,
            GLASS,
        ));
        side.extend(&polygon_x(
            &[
                (pillar + 0.02, y(hb)),
                (pillar + 0.02, y(ht)),
                (at(rw1, rw0, ht) - inset, y(ht)),
                (at(rw1, rw0, hb) - inset, y(hb)),
            ],
            wc + 0.004,
            GLASS,
        ));

        // Wheels: dark tyres standing out a little from the body, with a hub on the outside.
        let r = self.wheel_radius;
        for z in self.axles {
            side.extend(&cylinder_x([w - 0.11, w + 0.012], [y(r), z], r, 24, TYRE));
            let hub = Material::shiny(self.hub, 0.6, 30.0);
            side.extend(&cylinder_x(
                [w + 0.012, w + 0.02],
                [y(r), z],
                0.6 * r,
                20,
                hub,
            ));
        }

        // Lights, wrapping round the corners, and mirrors: one side (mirrored below).
        let lamp = Material::lamp(self.head_light, 0.9);
        let (n0, n1) = (self.nose - 0.11, self.nose - 0.015);
        side.extend(&cuboid(
            Vec3::new(0.42 * w, y(n1), -1.0),
            Vec3::new(w + 0.004, y(n0), -0.90),
            &none,
            Vec3::zeros(),
            |_| lamp,
        ));
        side.extend(&cuboid(
            Vec3::new(0.40 * w, y(belt - 0.03), 0.92),
            Vec3::new(w + 0.004, y(belt - 0.15), 1.008),
            &none,
            Vec3::zeros(),
            |_| TAIL_LIGHT,
        ));
        side.extend(&cuboid(
            Vec3::new(wc, y(belt + 0.09), ws0 + 0.06),
            Vec3::new(w + 0.07, y(belt + 0.03), ws0 + 0.13),
            &none,
            Vec3::zeros(),
            |_| paint,
        ));
        mesh.extend_mirrored(&side);

        // The grille between the head lights and an air intake under it (dark), a bumper in
        // the paint at the back with the white number plate.
        mesh.extend(&cuboid(
            Vec3::new(-0.40 * w, y(n1), -1.0),
            Vec3::new(0.40 * w, y(gc + 0.12), -0.95),
            &none,
            Vec3::zeros(),
            |_| TRIM,
        ));
        mesh.extend(&cuboid(
            Vec3::new(-w - 0.01, y(gc + 0.1), -1.03),
            Vec3::new(w + 0.01, y(gc + 0.02), -0.9),
            &none,
            Vec3::zeros(),
            |_| TRIM,
        ));
        mesh.extend(&cuboid(
            Vec3::new(-w - 0.01, y(gc + 0.1), 0.9),
            Vec3::new(w + 0.01, y(gc + 0.02), 1.03),
            &none,
            Vec3::zeros(),
            |_| paint,
        ));
        mesh.extend(&cuboid(
            Vec3::new(-0.14, y(gc + 0.24), 0.95),
            Vec3::new(0.14, y(gc + 0.14), 1.012),
            &none,
            Vec3::zeros(),
            |_| Material::matte([0.95, 0.95, 0.88]),
        ));
        mesh
    }
}
