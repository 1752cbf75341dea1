//! A procedural human head: a skull narrowing to the jaw, hair over the top and back, eyes
//! with irises and pupils, eyebrows, nose, lips, ears, neck and shoulders.
//!
//! Canonical frame (see [`super`]): the head's centre at the origin, the face towards `-z`,
//! the top of the head towards `-y`, the subject's left ear at `+x`. Every part is symmetric
//! about `x = 0`. The skull is about 0.75 x 0.95 x 0.85 (half-width, half-height, half-depth).

use rand::Rng;

use super::mesh::{cuboid, cylinder_y, ellipsoid, rotation_x, rotation_y, rotation_z, surface};
use super::mesh::{Material, Mesh, Vec3};
use super::{jitter, lerp3, pick};

/// Shape and colours of one head.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadStyle {
    /// Skull semi-axes (x, y, z).
    pub skull: Vec3,
    /// How much narrower the face gets towards the jaw (fraction of the skull's width).
    pub jaw_taper: f64,
    /// How far the chin reaches down.
    pub chin: f64,
    pub skin: [f32; 3],
    pub hair: [f32; 3],
    pub iris: [f32; 3],
    pub lips: [f32; 3],
    pub shirt: [f32; 3],
    /// Hair thickness over the skull (fraction of its size).
    pub hair_volume: f64,
    /// Angle from the face's centre to the hairline above the forehead, at the temples and
    /// down the back (radians; pi is the back of the head).
    pub hairline: [f64; 3],
    /// Hair falling down the back of the neck.
    pub long_hair: bool,
    /// Half the distance between the eyes, and their height (y, negative is up).
    pub eye_spacing: f64,
    pub eye_height: f64,
    pub eye_size: f64,
    pub nose_length: f64,
    pub nose_width: f64,
    pub nose_protrusion: f64,
    pub mouth_width: f64,
    pub ear_size: f64,
}

const SKIN_TONES: [[f32; 3]; 6] = [
    [0.96, 0.80, 0.69],
    [0.92, 0.72, 0.58],
    [0.84, 0.62, 0.47],
    [0.72, 0.52, 0.38],
    [0.55, 0.38, 0.26],
    [0.38, 0.26, 0.18],
];

const HAIR_COLOURS: [[f32; 3]; 7] = [
    [0.08, 0.06, 0.05],
    [0.20, 0.13, 0.08],
    [0.38, 0.25, 0.14],
    [0.62, 0.46, 0.26],
    [0.85, 0.72, 0.45],
    [0.55, 0.22, 0.10],
    [0.60, 0.60, 0.60],
];

const IRIS_COLOURS: [[f32; 3]; 4] = [
    [0.25, 0.15, 0.08],
    [0.12, 0.08, 0.05],
    [0.25, 0.40, 0.60],
    [0.30, 0.42, 0.25],
];

impl HeadStyle {
    pub fn sample(rng: &mut impl Rng) -> Self {
        let (tone0, tone1) = (pick(rng, &SKIN_TONES), pick(rng, &SKIN_TONES));
        let skin = jitter(rng, lerp3(tone0, tone1, 0.5), 0.04);
        // Hair that stands out from the skin, so that the back of the head looks unlike the
        // face (blond on fair skin is redrawn, a few times at most).
        let mut hair = pick(rng, &HAIR_COLOURS);
        for _ in 0..8 {
            let distance: f32 = (0..3)
                .map(|k| (hair[k] - skin[k]).powi(2))
                .sum::<f32>()
                .sqrt();
            if distance >= 0.3 {
                break;
            }
            hair = pick(rng, &HAIR_COLOURS);
        }
        let hair = jitter(rng, hair, 0.04);
        let lips = lerp3(skin, [0.60, 0.18, 0.20], rng.random_range(0.5..0.8));
        let shirt = [
            rng.random_range(0.1..0.9),
            rng.random_range(0.1..0.9),
            rng.random_range(0.1..0.9),
        ];
        Self {
            skull: Vec3::new(
                rng.random_range(0.68..0.78),
                rng.random_range(0.88..0.98),
                rng.random_range(0.80..0.90),
            ),
            jaw_taper: rng.random_range(0.12..0.30),
            chin: rng.random_range(0.0..0.10),
            skin,
            hair,
            iris: pick(rng, &IRIS_COLOURS),
            lips,
            shirt,
            hair_volume: rng.random_range(0.03..0.12),
            hairline: [
                rng.random_range(32.0f64..62.0).to_radians(),
                rng.random_range(106.0f64..116.0).to_radians(),
                rng.random_range(125.0f64..150.0).to_radians(),
            ],
            long_hair: rng.random_bool(0.35),
            eye_spacing: rng.random_range(0.22..0.29),
            eye_height: rng.random_range(-0.16..-0.06),
            eye_size: rng.random_range(0.85..1.15),
            nose_length: rng.random_range(0.85..1.2),
            nose_width: rng.random_range(0.8..1.25),
            nose_protrusion: rng.random_range(0.8..1.3),
            mouth_width: rng.random_range(0.8..1.2),
            ear_size: rng.random_range(0.85..1.15),
        }
    }

    /// The skull's shape from its ellipsoid: narrower towards the jaw, the chin drawn down.
    fn skull_warp(&self, p: Vec3) -> Vec3 {
        let s = self.skull;
        let t = (p.y / s.y).clamp(0.0, 1.0);
        let front = (-p.z / s.z).max(0.0);
        let x = p.x * (1.0 - self.jaw_taper * t * t);
        let y = p.y + self.chin * t * t * front * front;
        let z = if p.z > 0.0 {
            p.z * (1.0 - 0.3 * self.jaw_taper * t * t)
        } else {
            p.z
        };
        Vec3::new(x, y, z)
    }

    /// The front of the skull (its `z`, negative) at `(x, y)` (ignoring the chin).
    fn face_z(&self, x: f64, y: f64) -> f64 {
        let s = self.skull;
        let t = (y / s.y).clamp(0.0, 1.0);
        let x = x / (1.0 - self.jaw_taper * t * t);
        let u = 1.0 - (x / s.x).powi(2) - (y / s.y).powi(2);
        -s.z * u.max(0.0).sqrt()
    }

    /// The hair: a shell over the skull from the hairline to the back of the head, in polar
    /// coordinates about the face's axis (-z) so that its edge is a smooth grid line.
    fn hair(&self, material: Material) -> Mesh {
        let (rows, cols) = (20, 48);
        let [top, temples, back] = self.hairline;
        // The hairline's angle from the face's centre, at angle psi around it (0 above the
        // face, pi below): a cosine through the three given angles.
        let mid = temples;
        let up = temples - top;
        let down = back - temples;
        let edge = |psi: f64| {
            let c = psi.cos();
            if c >= 0.0 {
                mid - up * c
            } else {
                mid - down * c
            }
        };
        let s = self.skull;
        let v = self.hair_volume;
        let shell = surface(
            rows + 1,
            cols,
            true,
            |r, c| {
                let psi = std::f64::consts::TAU * c as f64 / cols as f64;
                let f = r as f64 / rows as f64;
                let theta = edge(psi) + (std::f64::consts::PI - edge(psi)) * f;
                let d = Vec3::new(
                    theta.sin() * psi.sin(),
                    -theta.sin() * psi.cos(),
                    -theta.cos(),
                );
                // Thin at the hairline, full volume a little way in.
                let ramp = (f / 0.2).min(1.0);
                let k = 0.012 + v * ramp * ramp * (3.0 - 2.0 * ramp);
                (d.component_mul(&s) * (1.0 + k), d.component_div(&s))
            },
            |_, _| material,
        );
        shell.warped(|p| self.skull_warp(p))
    }

    /// The head alone, without the neck and shoulders: what a detector's box holds.
    pub fn head(&self) -> Mesh {
        let s = self.skull;
        let skin = Material::shiny(self.skin, 0.12, 12.0);
        let hair = Material::shiny(self.hair, 0.15, 8.0);
        // Brows and lashes darker than the hair, as on real faces, so that the eyes read as a
        // dark band even at 32 px (where a white eye is one pixel).
        let brows = Material::matte(lerp3(self.hair, [0.05, 0.04, 0.03], 0.55));
        let lashes = Material::matte([0.06, 0.04, 0.03]);
        let none = nalgebra::Matrix3::identity();
        let mut mesh = Mesh::new();

        mesh.extend(
            &ellipsoid(Vec3::zeros(), s, &none, 48, |_| skin).warped(|p| self.skull_warp(p)),
        );
        mesh.extend(&self.hair(hair));
        if self.long_hair {
            let v = self.hair_volume;
            mesh.extend(&ellipsoid(
                Vec3::new(0.0, 0.45, 0.34),
                Vec3::new(s.x * (0.85 + v), 0.72, s.z * 0.5),
                &none,
                24,
                |_| hair,
            ));
        }

        // Eyes, eyebrows and ears: built on the +x side and mirrored.
        let mut side = Mesh::new();
        let (ex, ey) = (self.eye_spacing, self.eye_height);
        let er = 0.095 * self.eye_size;
        let ez = self.face_z(ex, ey) + 0.55 * er;
        side.extend(&ellipsoid(
            Vec3::new(ex, ey, ez),
            Vec3::new(1.4 * er, 0.85 * er, er),
            &none,
            16,
            |_| Material::shiny([0.95, 0.95, 0.93], 0.4, 30.0),
        ));
        side.extend(&ellipsoid(
            Vec3::new(ex, ey, ez - 0.82 * er),
            Vec3::new(0.7 * er, 0.7 * er, 0.3 * er),
            &none,
            12,
            |d| {
                // The pupil: the middle of the iris's front.
                if d.z < -0.93 {
                    Material::shiny([0.02, 0.02, 0.02], 0.6, 40.0)
                } else {
                    Material::shiny(self.iris, 0.5, 40.0)
                }
            },
        ));
        // The upper lid's lashes: a dark line along the top of the eye.
        side.extend(&ellipsoid(
            Vec3::new(ex, ey - 0.6 * er, ez - 0.35 * er),
            Vec3::new(1.45 * er, 0.3 * er, 0.7 * er),
            &none,
            12,
            |_| lashes,
        ));
        let by = ey - 0.17 * self.eye_size;
        side.extend(&ellipsoid(
            Vec3::new(ex + 0.01, by, self.face_z(ex, by) + 0.01),
            Vec3::new(0.15, 0.042, 0.05),
            &rotation_z(-0.12),
            12,
            |_| brows,
        ));
        let ear = self.ear_size;
        side.extend(&ellipsoid(
            Vec3::new(s.x - 0.02, 0.06, 0.02),
            Vec3::new(0.06, 0.17 * ear, 0.11 * ear),
            &rotation_y(-0.35),
            16,
            |_| skin,
        ));
        mesh.extend_mirrored(&side);

        // Nose: a ridge down the middle and a rounder tip.
        let (nl, nw, np) = (self.nose_length, self.nose_width, self.nose_protrusion);
        let ny = 0.06;
        mesh.extend(&ellipsoid(
            Vec3::new(0.0, ny, self.face_z(0.0, ny) + 0.02),
            Vec3::new(0.065 * nw, 0.19 * nl, 0.11 * np),
            &rotation_x(0.25),
            16,
            |_| skin,
        ));
        let tip_y = ny + 0.15 * nl;
        let tip_z = self.face_z(0.0, tip_y) - 0.06 * np;
        mesh.extend(&ellipsoid(
            Vec3::new(0.0, tip_y, tip_z),
            Vec3::new(0.085 * nw, 0.06, 0.07),
            &none,
            16,
            |_| skin,
        ));
        // Nostrils under the tip: dark, so that a face seen from below shows them.
        let nostril = Material::matte(lerp3(self.skin, [0.0, 0.0, 0.0], 0.75));
        let mut nostrils = Mesh::new();
        nostrils.extend(&ellipsoid(
            Vec3::new(0.045 * nw, tip_y + 0.05, tip_z + 0.01),
            Vec3::new(0.042, 0.022, 0.04),
            &none,
            10,
            |_| nostril,
        ));
        mesh.extend_mirrored(&nostrils);

        // Lips: upper and lower, with a dark line between.
        let my = 0.43 + 0.5 * self.chin;
        let mz = self.face_z(0.0, my).min(-0.55) + 0.02;
        let mw = 0.19 * self.mouth_width;
        let lips = Material::shiny(self.lips, 0.25, 20.0);
        mesh.extend(&ellipsoid(
            Vec3::new(0.0, my - 0.025, mz),
            Vec3::new(mw, 0.03, 0.05),
            &none,
            16,
            |_| lips,
        ));
        mesh.extend(&ellipsoid(
            Vec3::new(0.0, my + 0.03, mz + 0.005),
            Vec3::new(0.9 * mw, 0.035, 0.05),
            &none,
            16,
            |_| lips,
        ));
        mesh.extend(&cuboid(
            Vec3::new(-0.95 * mw, my - 0.014, mz - 0.035),
            Vec3::new(0.95 * mw, my + 0.014, mz + 0.02),
            &none,
            Vec3::zeros(),
            |_| Material::matte([0.18, 0.05, 0.05]),
        ));

        mesh
    }

    /// The neck and shoulders, which run out of the frame below the head.
    pub fn neck_and_shoulders(&self) -> Mesh {
        let none = nalgebra::Matrix3::identity();
        let mut mesh = Mesh::new();
        mesh.extend(&cylinder_y(
            [0.45, 1.35],
            [0.0, 0.12],
            [0.36, 0.36],
            20,
            Material::shiny(lerp3(self.skin, [0.0, 0.0, 0.0], 0.08), 0.1, 10.0),
        ));
        mesh.extend(&ellipsoid(
            Vec3::new(0.0, 1.75, 0.15),
            Vec3::new(1.25, 0.55, 0.55),
            &none,
            24,
            |_| Material::matte(self.shirt),
        ));
        mesh
    }
}
