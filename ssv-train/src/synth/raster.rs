//! A small software rasteriser: orthographic or perspective camera, z-buffer, back-face
//! culling, Lambert + ambient + Blinn-Phong highlights (Schlick's cheap power) with
//! interpolated normals, anti-aliasing by supersampling and a box filter, over a gradient
//! background with an optional procedural texture.
//!
//! Camera space is the space of S's output volume (docs/method.md, "Angles and rotations"): a
//! canonical point `p` lies at `q = R^T p` with `R = R_az(a) R_el(e) R_ct(t)`; `q.x` runs over
//! the image width left to right, `q.y` over its height top to bottom, both in [-1, 1] across
//! the frame (after the crop's scale and shift), and `q.z` is depth: the camera sits at
//! `z = -inf` looking towards `+z`, so the nearest surface has the smallest `z`.

use image::RgbImage;
use nalgebra::{Matrix3, Vector2};
use ssv_core::rotation::rotation_matrix;
use ssv_core::Viewpoint;

use super::mesh::{Mesh, Vec3};

/// The crop: where a canonical point lands in the frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// `R^T`, canonical to camera space.
    pub to_camera: Matrix3<f64>,
    /// Canonical length from the frame's centre to its edge.
    pub half_extent: f64,
    /// Where the canonical origin lands, in normalized frame coordinates.
    pub shift: Vector2<f64>,
    /// `None`: orthographic. `Some(d)`: a pinhole at distance `d` (in frame half-widths) in
    /// front of the object's centre; the plane through the centre keeps the orthographic
    /// scale, nearer parts grow. `d` must exceed the object's radius in the same units.
    pub distance: Option<f64>,
}

impl Camera {
    /// An orthographic camera.
    pub fn new(viewpoint: &Viewpoint, half_extent: f64, shift: Vector2<f64>) -> Self {
        Self {
            to_camera: rotation_matrix(viewpoint).transpose(),
            half_extent,
            shift,
            distance: None,
        }
    }

    /// The same crop seen through a pinhole at `distance` frame half-widths.
    pub fn with_distance(self, distance: Option<f64>) -> Self {
        Self { distance, ..self }
    }

    /// Normalized frame coordinates `(x, y)` in [-1, 1] (x right, y down) and a depth key `z`
    /// (smaller is nearer) of the canonical point `p`. Orthographic: `z` is the depth in frame
    /// units. Perspective: `z = depth / (d + depth)`, which orders points as depth does and,
    /// unlike depth, is affine over a projected triangle, so the z-buffer interpolates it exactly.
    pub fn project(&self, p: &Vec3) -> Vec3 {
        let q = self.to_camera * p / self.half_extent;
        match self.distance {
            None => Vec3::new(q.x + self.shift.x, q.y + self.shift.y, q.z),
            Some(d) => {
                let k = d / (d + q.z);
                Vec3::new(
                    q.x * k + self.shift.x,
                    q.y * k + self.shift.y,
                    q.z / (d + q.z),
                )
            }
        }
    }

    /// The same view in a frame `frame` times wider, its centre moved to `offset` (normalized
    /// coordinates of the wider frame): every point lands at `q / frame + offset`, where `q` is
    /// where it lands in this frame. The pinhole keeps its place in canonical units, so the
    /// perspective is unchanged.
    pub fn widened(self, frame: f64, offset: Vector2<f64>) -> Self {
        Self {
            half_extent: self.half_extent * frame,
            shift: self.shift / frame + offset,
            distance: self.distance.map(|d| d / frame),
            ..self
        }
    }

    /// The tightest box `[x0, y0, x1, y1]`, in continuous pixels of a `size`-pixel image, around
    /// everything of `mesh` in view: the box of its projected vertices, since every triangle
    /// lies inside the hull of its corners.
    pub fn bounds(&self, mesh: &Mesh, size: u32) -> [f64; 4] {
        mesh.vertices.iter().fold(
            [
                f64::INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::NEG_INFINITY,
            ],
            |[x0, y0, x1, y1], v| {
                let (x, y) = self.pixel(&v.position, size);
                [x0.min(x), y0.min(y), x1.max(x), y1.max(y)]
            },
        )
    }

    /// The continuous pixel position `(column, row)` of `p` in a `size`-pixel image (pixel
    /// `(i, j)` covers `[i, i + 1) x [j, j + 1)`).
    pub fn pixel(&self, p: &Vec3, size: u32) -> (f64, f64) {
        let q = self.project(p);
        let s = size as f64;
        ((q.x + 1.0) * 0.5 * s, (q.y + 1.0) * 0.5 * s)
    }
}

/// One directional light plus ambient light, fixed to the camera (as in a photograph).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Unit vector from the surface towards the light, in camera space (`z < 0`: from the
    /// camera's side).
    pub direction: Vec3,
    pub intensity: f32,
    pub ambient: f32,
    /// The light's colour, multiplying its diffuse and highlight terms (white: `[1.0; 3]`).
    pub colour: [f32; 3],
}

/// A linear gradient from `from` to `to` along `direction` (normalized frame coordinates),
/// reaching the end colours at the frame's edges, optionally under a [`Texture`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Background {
    pub from: [f32; 3],
    pub to: [f32; 3],
    pub direction: Vector2<f64>,
    pub texture: Option<Texture>,
}

/// Blotches of `colour` over the gradient: two octaves of value noise with `cells` lattice
/// cells across the frame, mixed in by up to `amount` (clutter behind the object, as in
/// photographs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Texture {
    pub colour: [f32; 3],
    pub cells: f64,
    pub amount: f32,
    pub seed: u64,
}

impl Background {
    pub fn uniform(color: [f32; 3]) -> Self {
        Self {
            from: color,
            to: color,
            direction: Vector2::new(0.0, 1.0),
            texture: None,
        }
    }

    fn at(&self, x: f64, y: f64) -> [f32; 3] {
        let t = (0.5 + 0.5 * (self.direction.x * x + self.direction.y * y)).clamp(0.0, 1.0) as f32;
        let base = std::array::from_fn(|c| self.from[c] + (self.to[c] - self.from[c]) * t);
        match &self.texture {
            None => base,
            Some(texture) => {
                let w = texture.amount * texture.noise(x, y);
                std::array::from_fn(|c| base[c] + (texture.colour[c] - base[c]) * w)
            }
        }
    }
}

impl Texture {
    /// Fractal value noise in [0, 1] at normalized frame coordinates `(x, y)`.
    fn noise(&self, x: f64, y: f64) -> f32 {
        let (u, v) = ((x + 1.0) * 0.5 * self.cells, (y + 1.0) * 0.5 * self.cells);
        let coarse = value_noise(u, v, self.seed);
        let fine = value_noise(2.0 * u, 2.0 * v, self.seed ^ 0x9e37_79b9_7f4a_7c15);
        ((2.0 * coarse + fine) / 3.0) as f32
    }
}

/// Smoothly interpolated lattice values in [0, 1], one per integer point from a hash.
fn value_noise(u: f64, v: f64, seed: u64) -> f64 {
    let (i, j) = (u.floor(), v.floor());
    let smooth = |t: f64| t * t * (3.0 - 2.0 * t);
    let (fu, fv) = (smooth(u - i), smooth(v - j));
    let at = |di: i64, dj: i64| lattice(i as i64 + di, j as i64 + dj, seed);
    let top = at(0, 0) + (at(1, 0) - at(0, 0)) * fu;
    let bottom = at(0, 1) + (at(1, 1) - at(0, 1)) * fu;
    top + (bottom - top) * fv
}

/// A uniform value in [0, 1) for a lattice point: SplitMix64's finaliser of its coordinates.
fn lattice(i: i64, j: i64, seed: u64) -> f64 {
    let mut z = seed
        .wrapping_add((i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15))
        .wrapping_add((j as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// A vertex after projection: sample-grid position, depth, camera-space normal.
#[derive(Clone, Copy)]
struct Projected {
    x: f32,
    y: f32,
    z: f32,
    normal: [f32; 3],
}

/// Renders `mesh` into a `size x size` image, each pixel the mean of `supersample^2` samples.
pub fn render_mesh(
    mesh: &Mesh,
    camera: &Camera,
    lighting: &Lighting,
    background: &Background,
    size: u32,
    supersample: u32,
) -> RgbImage {
    let ss = supersample.max(1);
    let n = (size * ss) as usize;
    let scale = 0.5 * n as f64;
    let mut color = Vec::with_capacity(n * n);
    for row in 0..n {
        let y = (row as f64 + 0.5) / scale - 1.0;
        for col in 0..n {
            let x = (col as f64 + 0.5) / scale - 1.0;
            color.push(background.at(x, y));
        }
    }
    let mut depth = vec![f32::INFINITY; n * n];

    let projected: Vec<Projected> = mesh
        .vertices
        .iter()
        .map(|v| {
            let q = camera.project(&v.position);
            let normal = camera.to_camera * v.normal;
            Projected {
                x: ((q.x + 1.0) * scale) as f32,
                y: ((q.y + 1.0) * scale) as f32,
                z: q.z as f32,
                normal: [normal.x as f32, normal.y as f32, normal.z as f32],
            }
        })
        .collect();
    let light = lighting.direction.normalize();
    let light = [light.x as f32, light.y as f32, light.z as f32];
    // Blinn's half vector between the light and the direction to the camera, (0, 0, -1).
    let half = lighting.direction.normalize() - Vec3::z();
    let half = if half.norm() > 1e-9 {
        half.normalize()
    } else {
        -Vec3::z()
    };
    let half = [half.x as f32, half.y as f32, half.z as f32];

    for tri in &mesh.triangles {
        let [mut a, mut b, c] = tri.vertices.map(|i| projected[i as usize]);
        // x right, y down, z away from the camera is right-handed, so a face whose outward
        // normal points at the camera (n.z < 0) has a negative signed area on the screen.
        let mut area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
        if area >= 0.0 || !area.is_finite() {
            continue;
        }
        // Wind it positively so that "inside" is "all edge functions >= 0".
        std::mem::swap(&mut a, &mut b);
        area = -area;
        let min_x = a.x.min(b.x).min(c.x);
        let max_x = a.x.max(b.x).max(c.x);
        let min_y = a.y.min(b.y).min(c.y);
        let max_y = a.y.max(b.y).max(c.y);
        // Samples at pixel centres: column i is at i + 0.5.
        let col0 = (min_x - 0.5).ceil().max(0.0) as usize;
        let col1 = ((max_x - 0.5).floor() as isize).min(n as isize - 1);
        let row0 = (min_y - 0.5).ceil().max(0.0) as usize;
        let row1 = ((max_y - 0.5).floor() as isize).min(n as isize - 1);
        if col1 < col0 as isize || row1 < row0 as isize {
            continue;
        }
        let inv_area = 1.0 / area;
        let m = &tri.material;
        // Edge functions as w = ex * x + ey * y + e0, pre-scaled to barycentric weights: the
        // weight of a corner is the (normalized) edge function of the opposite edge.
        let coefficients = |p: &Projected, q: &Projected| {
            let (ex, ey) = (-(q.y - p.y) * inv_area, (q.x - p.x) * inv_area);
            (ex, ey, -(ex * p.x + ey * p.y))
        };
        let ea = coefficients(&b, &c);
        let eb = coefficients(&c, &a);
        let ec = coefficients(&a, &b);
        for row in row0..=row1 as usize {
            let y = row as f32 + 0.5;
            let (ra, rb, rc) = (ea.1 * y + ea.2, eb.1 * y + eb.2, ec.1 * y + ec.2);
            for col in col0..=col1 as usize {
                let x = col as f32 + 0.5;
                let wa = ea.0 * x + ra;
                let wb = eb.0 * x + rb;
                let wc = ec.0 * x + rc;
                if wa < 0.0 || wb < 0.0 || wc < 0.0 {
                    continue;
                }
                let z = wa * a.z + wb * b.z + wc * c.z;
                let idx = row * n + col;
                if z >= depth[idx] {
                    continue;
                }
                depth[idx] = z;
                let mut nrm: [f32; 3] =
                    std::array::from_fn(|k| wa * a.normal[k] + wb * b.normal[k] + wc * c.normal[k]);
                let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
                if len > 0.0 {
                    nrm.iter_mut().for_each(|v| *v /= len);
                }
                let dot = |u: &[f32; 3]| nrm[0] * u[0] + nrm[1] * u[1] + nrm[2] * u[2];
                let diffuse = lighting.intensity * dot(&light).max(0.0);
                let highlight = if m.specular > 0.0 && diffuse > 0.0 {
                    // Schlick's approximation of cos^shininess: t / (n - n t + t).
                    let t = dot(&half).max(0.0);
                    m.specular * lighting.intensity * t / (m.shininess * (1.0 - t) + t)
                } else {
                    0.0
                };
                let tint = lighting.colour;
                color[idx] = std::array::from_fn(|k| {
                    let shade = lighting.ambient + diffuse * tint[k] + m.emission;
                    m.color[k] * shade + highlight * tint[k]
                });
            }
        }
    }

    let inv = 1.0 / (ss * ss) as f32;
    let ss = ss as usize;
    RgbImage::from_fn(size, size, |px, py| {
        let mut sum = [0.0f32; 3];
        for dy in 0..ss {
            let row = py as usize * ss + dy;
            for dx in 0..ss {
                let c = color[row * n + px as usize * ss + dx];
                for k in 0..3 {
                    sum[k] += c[k].clamp(0.0, 1.0);
                }
            }
        }
        image::Rgb(sum.map(|v| (v * inv * 255.0).round() as u8))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::mesh::{Material, Triangle, Vertex};

    const WHITE: Material = Material::matte([1.0, 1.0, 1.0]);

    /// A square in the plane `z = depth` from `(x0, y0)` to `(x1, y1)` (canonical units),
    /// facing the camera (-z) or, with `away`, facing +z.
    fn square(x0: f64, y0: f64, x1: f64, y1: f64, depth: f64, away: bool, m: Material) -> Mesh {
        let normal = if away { Vec3::z() } else { -Vec3::z() };
        let vertices = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
            .map(|(x, y)| Vertex {
                position: Vec3::new(x, y, depth),
                normal,
            })
            .to_vec();
        // Seen from -z with y down, (x0,y0) -> (x1,y0) -> (x1,y1) turns clockwise on screen
        // and its cross product points along +z: that winding faces away.
        let tris = if away {
            [[0, 1, 2], [0, 2, 3]]
        } else {
            [[0, 2, 1], [0, 3, 2]]
        };
        Mesh {
            vertices,
            triangles: tris
                .map(|vertices| Triangle {
                    vertices,
                    material: m,
                })
                .to_vec(),
        }
    }

    fn flat_light() -> Lighting {
        Lighting {
            direction: -Vec3::z(),
            intensity: 0.0,
            ambient: 1.0,
            colour: [1.0; 3],
        }
    }

    fn draw(mesh: &Mesh, size: u32, ss: u32) -> RgbImage {
        let camera = Camera::new(&Viewpoint::default(), 1.0, Vector2::zeros());
        let black = Background::uniform([0.0, 0.0, 0.0]);
        render_mesh(mesh, &camera, &flat_light(), &black, size, ss)
    }

    #[test]
    fn a_square_covers_the_pixels_it_should() {
        // [-0.5, 0.5]^2 in an 8-pixel frame of half-extent 1 is pixels 2..6 exactly.
        let img = draw(&square(-0.5, -0.5, 0.5, 0.5, 0.0, false, WHITE), 8, 1);
        for (x, y, p) in img.enumerate_pixels() {
            let inside = (2..6).contains(&x) && (2..6).contains(&y);
            assert_eq!(
                p.0,
                if inside { [255; 3] } else { [0; 3] },
                "pixel ({x}, {y})"
            );
        }
    }

    #[test]
    fn back_faces_are_culled() {
        let img = draw(&square(-0.5, -0.5, 0.5, 0.5, 0.0, true, WHITE), 8, 2);
        assert!(img.pixels().all(|p| p.0 == [0; 3]));
    }

    #[test]
    fn supersampling_averages_partial_coverage() {
        // The left edge at pixel 2.5: with 2 x 2 samples, column 2 is half covered.
        let img = draw(&square(-0.375, -0.5, 0.5, 0.5, 0.0, false, WHITE), 8, 2);
        assert_eq!(img.get_pixel(2, 3).0, [128; 3]);
        assert_eq!(img.get_pixel(3, 3).0, [255; 3]);
        assert_eq!(img.get_pixel(1, 3).0, [0; 3]);
    }

    #[test]
    fn the_nearest_surface_wins_whatever_the_order() {
        let red = Material::matte([1.0, 0.0, 0.0]);
        let green = Material::matte([0.0, 1.0, 0.0]);
        // The camera is at z = -inf: the smaller z is in front.
        let mut near_first = square(-0.5, -0.5, 0.5, 0.5, -0.2, false, red);
        near_first.extend(&square(-0.8, -0.8, 0.8, 0.8, 0.3, false, green));
        let mut far_first = square(-0.8, -0.8, 0.8, 0.8, 0.3, false, green);
        far_first.extend(&square(-0.5, -0.5, 0.5, 0.5, -0.2, false, red));
        for mesh in [near_first, far_first] {
            let img = draw(&mesh, 10, 1);
            assert_eq!(img.get_pixel(5, 5).0, [255, 0, 0]);
            assert_eq!(img.get_pixel(1, 5).0, [0, 255, 0]);
        }
    }

    #[test]
    fn lambert_and_ambient_shading() {
        // Light from 60 degrees off the normal: ambient 0.2 + 0.6 * cos 60 = 0.5.
        let camera = Camera::new(&Viewpoint::default(), 1.0, Vector2::zeros());
        let light = Lighting {
            direction: Vec3::new(3f64.sqrt() / 2.0, 0.0, -0.5),
            intensity: 0.6,
            ambient: 0.2,
            colour: [1.0; 3],
        };
        let black = Background::uniform([0.0, 0.0, 0.0]);
        let img = render_mesh(
            &square(-0.5, -0.5, 0.5, 0.5, 0.0, false, WHITE),
            &camera,
            &light,
            &black,
            8,
            1,
        );
        assert_eq!(img.get_pixel(4, 4).0, [128; 3]);
    }

    #[test]
    fn gradient_backgrounds_run_from_one_colour_to_the_other() {
        let background = Background {
            from: [0.0, 0.0, 0.0],
            to: [1.0, 1.0, 1.0],
            direction: Vector2::new(1.0, 0.0),
            texture: None,
        };
        let camera = Camera::new(&Viewpoint::default(), 1.0, Vector2::zeros());
        let img = render_mesh(&Mesh::new(), &camera, &flat_light(), &background, 4, 1);
        // Pixel centres at x = -0.75, -0.25, 0.25, 0.75: t = 0.125 ... 0.875.
        let row: Vec<u8> = (0..4).map(|x| img.get_pixel(x, 0)[0]).collect();
        assert_eq!(row, [32, 96, 159, 223]);
    }

    #[test]
    fn perspective_magnifies_what_is_nearer_by_hand() {
        let camera = Camera::new(&Viewpoint::default(), 2.0, Vector2::new(0.1, 0.0))
            .with_distance(Some(3.0));
        // p = (1, -0.5, -1.5) canonical: q = (0.5, -0.25, -0.75) in frame units, k = 3 / 2.25.
        let q = camera.project(&Vec3::new(1.0, -0.5, -1.5));
        let k = 3.0 / 2.25;
        assert!((q.x - (0.5 * k + 0.1)).abs() < 1e-12);
        assert!((q.y + 0.25 * k).abs() < 1e-12);
        assert!((q.z - (-0.75 / 2.25)).abs() < 1e-12);
        // The centre plane keeps the orthographic scale; the depth key keeps depth's order.
        let centre = camera.project(&Vec3::new(1.0, 0.0, 0.0));
        assert!((centre.x - 0.6).abs() < 1e-12 && centre.z == 0.0);
        let far = camera.project(&Vec3::new(0.0, 0.0, 1.0));
        assert!(q.z < centre.z && centre.z < far.z);
    }

    #[test]
    fn under_perspective_a_nearer_square_looks_larger_and_wins() {
        let red = Material::matte([1.0, 0.0, 0.0]);
        let camera =
            Camera::new(&Viewpoint::default(), 1.0, Vector2::zeros()).with_distance(Some(2.0));
        let black = Background::uniform([0.0, 0.0, 0.0]);
        // The same square at depth 0 spans pixels 4..12 of 16; at depth -0.4 (nearer), it is
        // scaled by 2 / 1.6 and spans 3..13.
        let width = |depth: f64| {
            let img = render_mesh(
                &square(-0.5, -0.5, 0.5, 0.5, depth, false, WHITE),
                &camera,
                &flat_light(),
                &black,
                16,
                1,
            );
            (0..16).filter(|&x| img.get_pixel(x, 8)[0] > 128).count()
        };
        assert_eq!(width(0.0), 8);
        assert_eq!(width(-0.4), 10);
        let mut mesh = square(-0.8, -0.8, 0.8, 0.8, 0.3, false, WHITE);
        mesh.extend(&square(-0.3, -0.3, 0.3, 0.3, -0.3, false, red));
        let img = render_mesh(&mesh, &camera, &flat_light(), &black, 16, 1);
        assert_eq!(img.get_pixel(8, 8).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(2, 8).0, [255, 255, 255]);
    }

    #[test]
    fn texture_noise_is_a_deterministic_field_in_the_unit_range() {
        let texture = Texture {
            colour: [1.0, 1.0, 1.0],
            cells: 5.0,
            amount: 1.0,
            seed: 7,
        };
        let samples: Vec<f32> = (0..400)
            .map(|i| texture.noise(-1.0 + 0.005 * i as f64, 0.3 - 0.004 * i as f64))
            .collect();
        assert!(samples.iter().all(|v| (0.0..=1.0).contains(v)));
        let spread = samples.iter().cloned().fold(f32::NEG_INFINITY, f32::max)
            - samples.iter().cloned().fold(f32::INFINITY, f32::min);
        assert!(spread > 0.3, "a flat texture: spread {spread}");
        // Continuous: neighbouring samples are close.
        assert!(samples.windows(2).all(|w| (w[0] - w[1]).abs() < 0.1));
        let other = Texture { seed: 8, ..texture };
        assert_eq!(texture.noise(0.2, 0.4), texture.noise(0.2, 0.4));
        assert_ne!(texture.noise(0.2, 0.4), other.noise(0.2, 0.4));
        // With no amount, the background is its gradient.
        let plain = Background::uniform([0.2, 0.4, 0.6]);
        let faint = Background {
            texture: Some(Texture {
                amount: 0.0,
                ..texture
            }),
            ..plain
        };
        assert_eq!(faint.at(0.1, 0.2), plain.at(0.1, 0.2));
        let strong = Background {
            texture: Some(texture),
            ..plain
        };
        assert_ne!(strong.at(0.1, 0.2), plain.at(0.1, 0.2));
    }
}
