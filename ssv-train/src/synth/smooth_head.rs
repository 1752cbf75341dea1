//! Domain B's head (docs/synthetic-data.md, "Two head domains"): one smooth parametric
//! surface, where domain A's head is built of separate parts. The surface is an ellipsoid
//! whose radius is displaced by Gaussian bumps (nose, brows, eye sockets, cheeks, lips, chin,
//! ears), its jaw tapered and its crown widened, and painted by region (skin, hair, eyes,
//! brows, lips, nostrils, beard). Accessories: long hair, beards, glasses, hats.
//!
//! Canonical frame (see [`super`]): the head's centre at the origin, the face towards `-z`,
//! the top towards `-y`, the subject's left ear at `+x`, every part symmetric about `x = 0`.
//! The surface is parametrised by the angle `theta` from the top and the angle `phi` around
//! the vertical axis from the front (`+x` at `phi = 90` degrees); a feature's place is given
//! as `(h, v)`: `h = phi` and `v = theta - 90` degrees (positive below the equator).

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::Matrix3;
use rand::Rng;

use super::mesh::{cylinder_x, cylinder_y, ellipsoid, rotation_x, rotation_y, surface};
use super::mesh::{Material, Mesh, Vec3};
use super::{jitter, lerp3, pick, random_colour};

/// Shape, colours and accessories of one head.
#[derive(Debug, Clone, PartialEq)]
pub struct SmoothHeadStyle {
    /// Semi-axes (x, y, z) of the surface before its bumps.
    pub semi_axes: Vec3,
    /// Narrowing of the lower half towards the chin, and widening of the crown.
    pub jaw: f64,
    pub crown: f64,
    /// Bump heights, as fractions of the radius.
    pub nose: f64,
    pub nose_width: f64,
    pub brow: f64,
    pub cheek: f64,
    pub chin: f64,
    pub ear: f64,
    /// The eyes' `(h, v)`, radians: half their angular spacing, and their height.
    pub eye: (f64, f64),
    pub skin: [f32; 3],
    pub hair: [f32; 3],
    pub iris: [f32; 3],
    pub lips: [f32; 3],
    pub shirt: [f32; 3],
    /// The hairline's `theta` (radians) above the forehead, at the sides and at the back;
    /// `None` for a bald head.
    pub hairline: Option<[f64; 3]>,
    /// Hair thickness, as a fraction of the radius.
    pub hair_volume: f64,
    pub long_hair: bool,
    pub beard: Beard,
    pub glasses: Option<Glasses>,
    pub hat: Option<Hat>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Beard {
    None,
    Moustache,
    Full,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Glasses {
    /// Rim radius and thickness.
    pub radius: f64,
    pub thickness: f64,
    pub frame: [f32; 3],
    /// Sunglasses: dark lenses over the eyes.
    pub dark_lenses: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HatKind {
    /// A knitted dome over the top of the head.
    Beanie,
    /// A cylinder crown with a wide flat brim all round.
    Brimmed,
    /// A dome with a visor over the forehead.
    Cap,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hat {
    pub kind: HatKind,
    pub colour: [f32; 3],
}

const HAIR_COLOURS: [[f32; 3]; 8] = [
    [0.06, 0.05, 0.04],
    [0.16, 0.11, 0.07],
    [0.33, 0.22, 0.13],
    [0.55, 0.40, 0.22],
    [0.90, 0.80, 0.55],
    [0.70, 0.30, 0.12],
    [0.78, 0.78, 0.76],
    [0.45, 0.42, 0.40],
];

const IRIS_COLOURS: [[f32; 3]; 5] = [
    [0.20, 0.12, 0.06],
    [0.08, 0.06, 0.04],
    [0.30, 0.48, 0.70],
    [0.35, 0.45, 0.28],
    [0.45, 0.45, 0.50],
];

const FRAMES: [[f32; 3]; 5] = [
    [0.04, 0.04, 0.04],
    [0.35, 0.20, 0.10],
    [0.70, 0.70, 0.72],
    [0.70, 0.10, 0.10],
    [0.10, 0.20, 0.60],
];

/// Rows (from the top pole to the bottom one) and columns (around) of the surface's grid; the
/// columns are a multiple of 4 so that `x = 0` is a grid line, as [`surface`] needs.
const ROWS: u32 = 72;
const COLS: u32 = 112;

fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// `angle` wrapped into `(-pi, pi]`.
fn wrap(angle: f64) -> f64 {
    let a = angle.rem_euclid(TAU);
    if a > PI {
        a - TAU
    } else {
        a
    }
}

/// A Gaussian bump at `(h0, v0)` with widths `(wh, wv)` (radians; `h` distances shrink
/// towards the poles as on a sphere).
fn bump(h: f64, v: f64, (h0, v0): (f64, f64), (wh, wv): (f64, f64)) -> f64 {
    let dh = wrap(h - h0) * v.cos() / wh;
    let dv = (v - v0) / wv;
    (-0.5 * (dh * dh + dv * dv)).exp()
}

/// A pair of bumps at `(+-h0, v0)`.
fn bumps(h: f64, v: f64, (h0, v0): (f64, f64), widths: (f64, f64)) -> f64 {
    bump(h, v, (h0, v0), widths) + bump(h, v, (-h0, v0), widths)
}

impl SmoothHeadStyle {
    pub fn sample(rng: &mut impl Rng) -> Self {
        let skin = lerp3(
            [0.97, 0.84, 0.74],
            [0.30, 0.20, 0.14],
            rng.random_range(0.0..1.0),
        );
        let skin = jitter(rng, skin, 0.05);
        // Natural hair colours, a few dyed; unlike domain A, blond on fair skin stays.
        let hair = if rng.random_bool(0.12) {
            random_colour(rng)
        } else {
            let natural = pick(rng, &HAIR_COLOURS);
            jitter(rng, natural, 0.04)
        };
        let hairline = if rng.random_bool(0.1) {
            None
        } else {
            Some([
                rng.random_range(30.0f64..55.0).to_radians(),
                rng.random_range(72.0f64..88.0).to_radians(),
                rng.random_range(120.0f64..150.0).to_radians(),
            ])
        };
        let beard = match rng.random_range(0.0..1.0) {
            x if x < 0.2 => Beard::Full,
            x if x < 0.32 => Beard::Moustache,
            _ => Beard::None,
        };
        let glasses = rng.random_bool(0.35).then(|| Glasses {
            radius: rng.random_range(0.10..0.13),
            thickness: rng.random_range(0.014..0.024),
            frame: pick(rng, &FRAMES),
            dark_lenses: rng.random_bool(0.35),
        });
        let hat = rng.random_bool(0.3).then(|| Hat {
            kind: pick(rng, &[HatKind::Beanie, HatKind::Brimmed, HatKind::Cap]),
            colour: random_colour(rng),
        });
        Self {
            semi_axes: Vec3::new(
                rng.random_range(0.64..0.80),
                rng.random_range(0.88..1.04),
                rng.random_range(0.80..0.95),
            ),
            jaw: rng.random_range(0.05..0.25),
            crown: rng.random_range(0.0..0.08),
            nose: rng.random_range(0.12..0.22),
            nose_width: rng.random_range(0.8..1.3),
            brow: rng.random_range(0.03..0.07),
            cheek: rng.random_range(0.0..0.05),
            chin: rng.random_range(0.03..0.08),
            ear: rng.random_range(0.12..0.18),
            eye: (
                rng.random_range(16.0f64..21.0).to_radians(),
                rng.random_range(-7.0f64..-2.0).to_radians(),
            ),
            skin,
            hair,
            iris: pick(rng, &IRIS_COLOURS),
            lips: lerp3(skin, [0.65, 0.25, 0.28], rng.random_range(0.3..0.7)),
            shirt: random_colour(rng),
            hairline,
            hair_volume: rng.random_range(0.03..0.12),
            long_hair: hairline.is_some() && rng.random_bool(0.4),
            beard,
            glasses,
            hat,
        }
    }

    /// The hair on the scalp and the long hair behind it: one material.
    fn hair_material(&self) -> Material {
        Material::shiny(self.hair, 0.15, 8.0)
    }

    /// The hairline's `theta` at `phi`, through its values at the front, the sides and the back.
    fn hair_edge(&self, phi: f64) -> Option<f64> {
        let [front, side, back] = self.hairline?;
        let c = phi.cos();
        Some(if c >= 0.0 {
            side + (front - side) * c
        } else {
            side + (back - side) * -c
        })
    }

    /// The face's relief at `(h, v)`, as a fraction of the radius.
    fn relief(&self, h: f64, v: f64) -> f64 {
        let (eh, ev) = self.eye;
        self.nose * bump(h, v, (0.0, 0.10), (0.085 * self.nose_width, 0.20))
            + 0.45 * self.nose * bump(h, v, (0.0, 0.22), (0.10 * self.nose_width, 0.07))
            + self.brow * bumps(h, v, (0.33, ev - 0.16), (0.20, 0.06))
            - 0.035 * bumps(h, v, (eh, ev), (0.12, 0.08))
            + self.cheek * bumps(h, v, (0.55, 0.18), (0.20, 0.15))
            + 0.04 * bump(h, v, (0.0, 0.53), (0.16, 0.06))
            + self.chin * bump(h, v, (0.0, 0.85), (0.20, 0.12))
            + self.ear * bumps(h, v, (FRAC_PI_2, 0.05), (0.09, 0.20))
    }

    /// How far hair and beard stand off the skin at `(theta, phi)`.
    fn lift(&self, theta: f64, phi: f64) -> f64 {
        let v = theta - FRAC_PI_2;
        let hair = self.hair_edge(phi).map_or(0.0, |edge| {
            self.hair_volume * smoothstep((edge - theta) / 0.15)
        });
        let beard = match self.beard {
            Beard::Full => {
                0.03 * smoothstep((v - 0.36) / 0.08) * smoothstep((1.25 - wrap(phi).abs()) / 0.15)
            }
            _ => 0.0,
        };
        hair + beard
    }

    /// The surface point at `(theta, phi)`.
    fn point(&self, theta: f64, phi: f64) -> Vec3 {
        let d = Vec3::new(
            theta.sin() * phi.sin(),
            -theta.cos(),
            -theta.sin() * phi.cos(),
        );
        let r = 1.0 + self.relief(wrap(phi), theta - FRAC_PI_2) + self.lift(theta, phi);
        let p = d.component_mul(&self.semi_axes) * r;
        let t = (p.y / self.semi_axes.y).clamp(-1.0, 1.0);
        let widen = if t > 0.0 {
            1.0 - self.jaw * t * t
        } else {
            1.0 + self.crown * t * t
        };
        Vec3::new(p.x * widen, p.y, p.z)
    }

    /// The colour of the surface around `(theta, phi)`.
    fn paint(&self, theta: f64, phi: f64) -> Material {
        let (h, v) = (wrap(phi), theta - FRAC_PI_2);
        let (eh, ev) = self.eye;
        let skin = Material::shiny(self.skin, 0.12, 10.0);
        if self.hair_edge(phi).is_some_and(|edge| theta < edge) {
            return self.hair_material();
        }
        let side = h.abs();
        let (dh, dv) = ((side - eh) * v.cos(), v - ev);
        let iris = (dh * dh + dv * dv).sqrt();
        if iris < 0.02 {
            return Material::shiny([0.02, 0.02, 0.02], 0.6, 40.0);
        }
        if iris < 0.045 {
            return Material::shiny(self.iris, 0.5, 40.0);
        }
        if (dh / 0.11).powi(2) + (dv / 0.05).powi(2) <= 1.0 {
            return Material::shiny([0.93, 0.93, 0.90], 0.4, 30.0);
        }
        if (eh - 0.13..eh + 0.16).contains(&side) && (ev - 0.20..ev - 0.12).contains(&v) {
            return Material::matte(lerp3(self.hair, [0.03, 0.02, 0.02], 0.4));
        }
        if (h * v.cos() / 0.20).powi(2) + ((v - 0.53) / 0.07).powi(2) <= 1.0 {
            return Material::shiny(self.lips, 0.25, 20.0);
        }
        if ((side - 0.06).powi(2) + (v - 0.27).powi(2)).sqrt() < 0.035 {
            return Material::matte(lerp3(self.skin, [0.0; 3], 0.75));
        }
        let beard = match self.beard {
            Beard::Full => v > 0.36 && v < 1.3 && side < 1.25,
            Beard::Moustache => (0.40..0.49).contains(&v) && side < 0.28,
            Beard::None => false,
        };
        if beard {
            return Material::matte(self.hair);
        }
        skin
    }

    /// The head alone, without the neck and shoulders: what a detector's box holds.
    pub fn head(&self) -> Mesh {
        // Columns past the half-way mark use negative angles, so that mirrored columns get
        // exactly mirrored coordinates (sin(-x) == -sin(x) in floating point).
        let phi = |c: u32| {
            let c = c % COLS;
            let k = if c <= COLS / 2 {
                f64::from(c)
            } else {
                f64::from(c) - f64::from(COLS)
            };
            TAU * k / f64::from(COLS)
        };
        let theta = |r: u32| PI * f64::from(r) / f64::from(ROWS);
        let mut head = surface(
            ROWS + 1,
            COLS,
            true,
            |r, c| {
                let p = self.point(theta(r), phi(c));
                // A radial normal only orients the triangles; smooth_normals replaces it.
                (p, p.try_normalize(1e-12).unwrap_or(-Vec3::y()))
            },
            |r, c| {
                let mid = |a: f64, b: f64| 0.5 * (a + b);
                let (p0, p1) = (phi(c), phi(c + 1));
                // The quad across phi = pi has p0 = pi and p1 = -pi + step.
                let p1 = if p1 < p0 { p1 + TAU } else { p1 };
                self.paint(mid(theta(r), theta(r + 1)), mid(p0, p1))
            },
        );
        head.smooth_normals();

        let mut mesh = head;
        let s = self.semi_axes;
        let none = Matrix3::identity();
        let hair = self.hair_material();
        if self.long_hair {
            mesh.extend(&ellipsoid(
                Vec3::new(0.0, 0.50, 0.28 * s.z),
                Vec3::new(0.95 * s.x, 0.80, 0.62 * s.z),
                &none,
                24,
                |_| hair,
            ));
            let lock = ellipsoid(
                Vec3::new(0.80 * s.x, 0.35, 0.05),
                Vec3::new(0.16, 0.55, 0.35),
                &none,
                16,
                |_| hair,
            );
            mesh.extend_mirrored(&lock);
        }
        if let Some(glasses) = &self.glasses {
            mesh.extend(&self.glasses(glasses));
        }
        if let Some(hat) = &self.hat {
            mesh.extend(&self.hat(hat));
        }
        mesh
    }

    /// The neck and shoulders, which run out of the frame below the head.
    pub fn neck_and_shoulders(&self) -> Mesh {
        let none = nalgebra::Matrix3::identity();
        let mut mesh = Mesh::new();
        mesh.extend(&cylinder_y(
            [0.5 * self.semi_axes.y, 1.4],
            [0.0, 0.10],
            [0.30, 0.32],
            20,
            Material::shiny(lerp3(self.skin, [0.0; 3], 0.1), 0.1, 10.0),
        ));
        mesh.extend(&ellipsoid(
            Vec3::new(0.0, 1.70, 0.15),
            Vec3::new(1.20, 0.52, 0.48),
            &none,
            24,
            |_| Material::matte(self.shirt),
        ));
        mesh
    }

    fn glasses(&self, glasses: &Glasses) -> Mesh {
        let (eh, ev) = self.eye;
        let eye = self.point(FRAC_PI_2 + ev, eh);
        let (radius, t) = (glasses.radius, glasses.thickness);
        let centre = Vec3::new(eye.x, eye.y, eye.z - 0.06);
        let frame = Material::shiny(glasses.frame, 0.4, 30.0);
        let mut side = torus(centre, radius, t, frame);
        if glasses.dark_lenses {
            side.extend(&ellipsoid(
                centre,
                Vec3::new(radius, 0.9 * radius, 0.008),
                &Matrix3::identity(),
                16,
                |_| Material::shiny([0.05, 0.05, 0.07], 0.8, 50.0),
            ));
        }
        // The arm: from the rim's outer edge back to above the ear.
        let start = centre + Vec3::new(radius, 0.0, 0.0);
        let end = Vec3::new(self.semi_axes.x * 1.02, centre.y, 0.05);
        let along = end - start;
        let yaw = along.x.atan2(along.z);
        side.extend(&ellipsoid(
            0.5 * (start + end),
            Vec3::new(t, t, 0.5 * along.norm()),
            &rotation_y(yaw),
            8,
            |_| frame,
        ));
        let mut mesh = Mesh::new();
        mesh.extend_mirrored(&side);
        // The bridge rests on the nose, in front of the rims.
        let inner = centre.x - radius;
        let nose = self.point(FRAC_PI_2 + ev - 0.02, 0.0);
        mesh.extend(&cylinder_x(
            [-inner, inner],
            [nose.y, nose.z.min(centre.z) - t],
            t,
            8,
            frame,
        ));
        mesh
    }

    fn hat(&self, hat: &Hat) -> Mesh {
        let s = self.semi_axes;
        let cloth = Material::matte(hat.colour);
        let none = Matrix3::identity();
        // Below its widest line, the dome lies inside the head above the brows, so only the
        // part over the hair shows.
        let dome = || {
            ellipsoid(
                Vec3::new(0.0, -0.45 * s.y, 0.05),
                Vec3::new(1.04 * s.x * (1.0 + self.crown), 0.62 * s.y, 1.04 * s.z),
                &none,
                32,
                |_| cloth,
            )
        };
        match hat.kind {
            HatKind::Beanie => dome(),
            HatKind::Cap => {
                let mut mesh = dome();
                mesh.extend(&ellipsoid(
                    Vec3::new(0.0, -0.40 * s.y, -0.98 * s.z),
                    Vec3::new(0.40, 0.035, 0.30),
                    &rotation_x(-0.15),
                    20,
                    |_| cloth,
                ));
                mesh
            }
            HatKind::Brimmed => {
                let mut mesh = cylinder_y(
                    [-1.15 * s.y, -0.55 * s.y],
                    [0.0, 0.0],
                    [0.92 * s.x * (1.0 + self.crown), 0.92 * s.z],
                    28,
                    cloth,
                );
                mesh.extend(&cylinder_y(
                    [-0.58 * s.y, -0.55 * s.y],
                    [0.0, 0.0],
                    [1.45 * s.x, 1.40 * s.z],
                    32,
                    cloth,
                ));
                mesh
            }
        }
    }
}

/// A ring of tube radius `tube` and radius `radius` about `centre`, in the plane facing the
/// camera (`z` constant).
fn torus(centre: Vec3, radius: f64, tube: f64, material: Material) -> Mesh {
    let (around, across) = (24, 8);
    let mut ring = surface(
        across + 1,
        around,
        true,
        |r, c| {
            let u = TAU * f64::from(r) / f64::from(across);
            let w = TAU * f64::from(c) / f64::from(around);
            let normal = Vec3::new(u.cos() * w.cos(), u.cos() * w.sin(), u.sin());
            let p = centre + Vec3::new(w.cos(), w.sin(), 0.0) * radius + normal * tube;
            (p, normal)
        },
        |_, _| material,
    );
    ring.smooth_normals();
    ring
}
