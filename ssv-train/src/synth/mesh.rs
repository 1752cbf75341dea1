//! Triangle meshes with a material per triangle, and the primitives the objects are built of:
//! ellipsoids, boxes, cylinders and extruded convex polygons.
//!
//! Every primitive is wound counter-clockwise seen from outside (the cross product of its
//! edges points along the outward normal, which the rasteriser's back-face culling relies on).
//! Mirror symmetry about `x = 0` is exact: parts off the plane are built once and
//! [`Mesh::mirror_x`]ed, and parts centred on the plane choose each quad's diagonal by the side
//! of the plane it lies on ([`surface`]), so that the triangulation itself is symmetric (two
//! triangulations of a curved quad are different surfaces, and their silhouettes would differ
//! by a fraction of a pixel between a render and its flip).

use nalgebra::{Matrix3, Vector3};

pub type Vec3 = Vector3<f64>;

/// How a triangle reflects light (see [`super::raster`] for the shading model). Colours are
/// display RGB in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    pub color: [f32; 3],
    /// Weight of the Blinn-Phong highlight (0: matte).
    pub specular: f32,
    pub shininess: f32,
    /// Light of its own, as a fraction of `color` added whatever the lighting (lamps).
    pub emission: f32,
}

impl Material {
    pub const fn matte(color: [f32; 3]) -> Self {
        Self {
            color,
            specular: 0.0,
            shininess: 1.0,
            emission: 0.0,
        }
    }

    pub const fn shiny(color: [f32; 3], specular: f32, shininess: f32) -> Self {
        Self {
            color,
            specular,
            shininess,
            emission: 0.0,
        }
    }

    pub const fn lamp(color: [f32; 3], emission: f32) -> Self {
        Self {
            color,
            specular: 0.3,
            shininess: 20.0,
            emission,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vertex {
    pub position: Vec3,
    /// Unit normal used for shading (interpolated over the triangle).
    pub normal: Vec3,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangle {
    pub vertices: [u32; 3],
    pub material: Material,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<Vertex>,
    pub triangles: Vec<Triangle>,
}

impl Mesh {
    pub fn new() -> Self {
        Self::default()
    }

    fn vertex(&mut self, position: Vec3, normal: Vec3) -> u32 {
        let index = self.vertices.len() as u32;
        self.vertices.push(Vertex {
            position,
            normal: normal.normalize(),
        });
        index
    }

    fn triangle(&mut self, vertices: [u32; 3], material: Material) {
        self.triangles.push(Triangle { vertices, material });
    }

    /// Adds the triangle wound to agree with its corners' normals; drops it if degenerate.
    fn oriented_triangle(&mut self, [a, b, c]: [u32; 3], material: Material) {
        let [pa, pb, pc] = [a, b, c].map(|i| self.vertices[i as usize]);
        let geometric = (pb.position - pa.position).cross(&(pc.position - pa.position));
        if geometric.norm() <= 1e-14 {
            return;
        }
        if geometric.dot(&(pa.normal + pb.normal + pc.normal)) >= 0.0 {
            self.triangle([a, b, c], material);
        } else {
            self.triangle([a, c, b], material);
        }
    }

    /// A flat convex cap through `rim` (in order around it) with `normal`: a fan from its
    /// centroid.
    fn cap(&mut self, rim: impl Iterator<Item = Vec3>, normal: Vec3, material: Material) {
        let rim: Vec<u32> = rim.map(|p| self.vertex(p, normal)).collect();
        let centroid = rim
            .iter()
            .map(|&i| self.vertices[i as usize].position)
            .sum::<Vec3>()
            / rim.len() as f64;
        let centre = self.vertex(centroid, normal);
        for k in 0..rim.len() {
            self.oriented_triangle([centre, rim[k], rim[(k + 1) % rim.len()]], material);
        }
    }

    /// Moves every vertex by `f` and recomputes smooth normals ([`Mesh::smooth_normals`]).
    pub fn warped(mut self, f: impl Fn(Vec3) -> Vec3) -> Mesh {
        for v in &mut self.vertices {
            v.position = f(v.position);
        }
        self.smooth_normals();
        self
    }

    /// Sets each vertex normal to the area-weighted mean of the normals of the triangles
    /// around its position (vertices at the same position, such as a sphere's pole, share
    /// one), for a surface without creases.
    pub fn smooth_normals(&mut self) {
        let mut sums = vec![Vec3::zeros(); self.vertices.len()];
        for t in &self.triangles {
            let [a, b, c] = t.vertices.map(|i| self.vertices[i as usize].position);
            let n = (b - a).cross(&(c - a));
            for i in t.vertices {
                sums[i as usize] += n;
            }
        }
        // Vertices at one position pool their sums: sort by position, sum each run.
        let mut order: Vec<([u64; 3], u32)> = self
            .vertices
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let p = v.position;
                ([p.x.to_bits(), p.y.to_bits(), p.z.to_bits()], i as u32)
            })
            .collect();
        order.sort_unstable();
        for run in order.chunk_by(|a, b| a.0 == b.0) {
            let total: Vec3 = run.iter().map(|&(_, i)| sums[i as usize]).sum();
            if let Some(n) = total.try_normalize(1e-30) {
                for &(_, i) in run {
                    self.vertices[i as usize].normal = n;
                }
            }
        }
    }

    /// Appends `other`.
    pub fn extend(&mut self, other: &Mesh) {
        let offset = self.vertices.len() as u32;
        self.vertices.extend_from_slice(&other.vertices);
        self.triangles
            .extend(other.triangles.iter().map(|t| Triangle {
                vertices: t.vertices.map(|v| v + offset),
                material: t.material,
            }));
    }

    /// The mirror image about the plane `x = 0` (winding reversed so it stays outward).
    pub fn mirror_x(&self) -> Mesh {
        let flip = |v: Vec3| Vec3::new(-v.x, v.y, v.z);
        Mesh {
            vertices: self
                .vertices
                .iter()
                .map(|v| Vertex {
                    position: flip(v.position),
                    normal: flip(v.normal),
                })
                .collect(),
            triangles: self
                .triangles
                .iter()
                .map(|t| Triangle {
                    vertices: [t.vertices[0], t.vertices[2], t.vertices[1]],
                    material: t.material,
                })
                .collect(),
        }
    }

    /// Appends `part` and its mirror image: a pair of parts symmetric about `x = 0`.
    pub fn extend_mirrored(&mut self, part: &Mesh) {
        self.extend(part);
        self.extend(&part.mirror_x());
    }

    /// Rotates by `rotation` about the origin, then translates by `offset`.
    pub fn transformed(mut self, rotation: &Matrix3<f64>, offset: Vec3) -> Mesh {
        for v in &mut self.vertices {
            v.position = rotation * v.position + offset;
            v.normal = rotation * v.normal;
        }
        self
    }

    /// The largest distance of a vertex from the origin.
    pub fn radius(&self) -> f64 {
        self.vertices
            .iter()
            .map(|v| v.position.norm())
            .fold(0.0, f64::max)
    }
}

/// A rotation about the x axis by `angle` radians (`y` towards `z`).
pub fn rotation_x(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// A rotation about the y axis by `angle` radians (`z` towards `x`).
pub fn rotation_y(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

/// A rotation about the z axis by `angle` radians (`x` towards `y`).
pub fn rotation_z(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// A surface from a `rows x cols` grid of `(position, normal)` samples `at(row, col)`, the quad
/// between rows `r, r + 1` and columns `c, c + 1` coloured `material(r, c)`; with `wrap_cols`
/// the last column joins the first. Each triangle is wound to agree with its corners' normals
/// (degenerate ones, as at a pole, are dropped).
///
/// A quad's diagonal is chosen by the sign of its centre's `x`, so a grid whose mirror image
/// about `x = 0` is itself with one index reversed triangulates symmetrically, as long as no
/// quad straddles the plane (make `x = 0` a grid line).
pub fn surface(
    rows: u32,
    cols: u32,
    wrap_cols: bool,
    mut at: impl FnMut(u32, u32) -> (Vec3, Vec3),
    mut material: impl FnMut(u32, u32) -> Material,
) -> Mesh {
    let mut mesh = Mesh::new();
    for r in 0..rows {
        for c in 0..cols {
            let (p, n) = at(r, c);
            mesh.vertex(p, n);
        }
    }
    let index = |r: u32, c: u32| r * cols + if wrap_cols { c % cols } else { c };
    let quad_cols = if wrap_cols {
        cols
    } else {
        cols.saturating_sub(1)
    };
    for r in 0..rows.saturating_sub(1) {
        for c in 0..quad_cols {
            let [a, b, cc, d] = [
                index(r, c),
                index(r, c + 1),
                index(r + 1, c + 1),
                index(r + 1, c),
            ];
            let centre_x: f64 = [a, b, cc, d]
                .iter()
                .map(|&i| mesh.vertices[i as usize].position.x)
                .sum();
            let tris = if centre_x >= 0.0 {
                [[a, b, cc], [a, cc, d]]
            } else {
                [[a, b, d], [b, cc, d]]
            };
            let m = material(r, c);
            for t in tris {
                mesh.oriented_triangle(t, m);
            }
        }
    }
    mesh
}

/// An ellipsoid with semi-axes `radii` along the axes of `rotation`, centred at `centre`;
/// `material(direction)` colours each triangle by the unit direction (in the ellipsoid's own
/// frame, before scaling) of its centre. `segments` around the pole axis is rounded up to a
/// multiple of 4, so that the grid is symmetric about both `x = 0` and `z = 0`.
pub fn ellipsoid(
    centre: Vec3,
    radii: Vec3,
    rotation: &Matrix3<f64>,
    segments: u32,
    material: impl Fn(Vec3) -> Material,
) -> Mesh {
    let around = segments.div_ceil(4).max(1) * 4;
    let rings = (around / 2).max(4);
    // Poles on the y axis, longitude from +x towards +z: x = 0 is a grid line (a quarter and
    // three quarters of the way round) because the columns are a multiple of 4.
    let dir = |r: u32, c: u32| {
        let theta = std::f64::consts::PI * r as f64 / rings as f64;
        let phi = std::f64::consts::TAU * c as f64 / around as f64;
        Vec3::new(
            theta.sin() * phi.cos(),
            -theta.cos(),
            theta.sin() * phi.sin(),
        )
    };
    surface(
        rings + 1,
        around,
        true,
        |r, c| {
            let d = dir(r, c);
            (
                rotation * d.component_mul(&radii) + centre,
                rotation * d.component_div(&radii),
            )
        },
        |r, c| material((dir(r, c) + dir(r + 1, c + 1)).normalize()),
    )
}

/// An axis-aligned box (flat shaded) from `min` to `max`, then rotated by `rotation` about
/// `pivot`; `material(face_normal)` colours each face by its outward normal in the box's frame.
pub fn cuboid(
    min: Vec3,
    max: Vec3,
    rotation: &Matrix3<f64>,
    pivot: Vec3,
    material: impl Fn(Vec3) -> Material,
) -> Mesh {
    let mut mesh = Mesh::new();
    let corner = |i: usize| {
        Vec3::new(
            if i & 1 == 0 { min.x } else { max.x },
            if i & 2 == 0 { min.y } else { max.y },
            if i & 4 == 0 { min.z } else { max.z },
        )
    };
    // Each face's corners, counter-clockwise seen from outside, and its normal.
    let faces: [([usize; 4], Vec3); 6] = [
        ([0, 4, 6, 2], -Vec3::x()),
        ([1, 3, 7, 5], Vec3::x()),
        ([0, 1, 5, 4], -Vec3::y()),
        ([2, 6, 7, 3], Vec3::y()),
        ([0, 2, 3, 1], -Vec3::z()),
        ([4, 5, 7, 6], Vec3::z()),
    ];
    for (corners, normal) in faces {
        let m = material(normal);
        let n = rotation * normal;
        let ids = corners.map(|c| mesh.vertex(rotation * (corner(c) - pivot) + pivot, n));
        mesh.triangle([ids[0], ids[1], ids[2]], m);
        mesh.triangle([ids[0], ids[2], ids[3]], m);
    }
    mesh
}

/// A closed cylinder along the x axis from `x[0]` to `x[1]` with radius `radius` around the
/// line through `(., axis[0], axis[1])` (y, z); smooth sides, flat caps, one material.
pub fn cylinder_x(
    x: [f64; 2],
    axis: [f64; 2],
    radius: f64,
    segments: u32,
    material: Material,
) -> Mesh {
    let n = segments.max(3);
    let ring = |c: u32| {
        let phi = std::f64::consts::TAU * c as f64 / n as f64;
        Vec3::new(0.0, phi.cos(), phi.sin())
    };
    let at = |x: f64, c: u32| Vec3::new(x, axis[0], axis[1]) + ring(c) * radius;
    let mut mesh = surface(
        2,
        n,
        true,
        |r, c| (at(x[r as usize], c), ring(c)),
        |_, _| material,
    );
    for (end, normal) in [(x[0], -Vec3::x()), (x[1], Vec3::x())] {
        mesh.cap((0..n).map(|c| at(end, c)), normal, material);
    }
    mesh
}

/// A closed cylinder along the y axis from `y[0]` to `y[1]`, elliptic with semi-axes
/// `radii` (x, z) around the line through `(axis[0], ., axis[1])` (x, z). `segments` is
/// rounded up to a multiple of 4 so that one centred on `x = 0` triangulates symmetrically.
pub fn cylinder_y(
    y: [f64; 2],
    axis: [f64; 2],
    radii: [f64; 2],
    segments: u32,
    material: Material,
) -> Mesh {
    let n = segments.div_ceil(4).max(1) * 4;
    let ring = |c: u32| {
        let phi = std::f64::consts::TAU * c as f64 / n as f64;
        (phi.cos(), phi.sin())
    };
    let at = |y: f64, c: u32| {
        let (cx, sz) = ring(c);
        Vec3::new(axis[0] + radii[0] * cx, y, axis[1] + radii[1] * sz)
    };
    let mut mesh = surface(
        2,
        n,
        true,
        |r, c| {
            let (cx, sz) = ring(c);
            (
                at(y[r as usize], c),
                Vec3::new(cx / radii[0], 0.0, sz / radii[1]),
            )
        },
        |_, _| material,
    );
    // The cap fans straddle x = 0, but they are flat: how they are split does not matter.
    for (end, normal) in [(y[0], -Vec3::y()), (y[1], Vec3::y())] {
        mesh.cap((0..n).map(|c| at(end, c)), normal, material);
    }
    mesh
}

/// Twice the signed area of a polygon of `(z, y)` points, positive when it turns from +y
/// towards +z (then a fan of it faces +x).
fn orientation(points: &[(f64, f64)]) -> f64 {
    let n = points.len();
    (0..n)
        .map(|i| {
            let ((z0, y0), (z1, y1)) = (points[i], points[(i + 1) % n]);
            y0 * z1 - z0 * y1
        })
        .sum()
}

/// A convex polygon of `(z, y)` points (either winding) extruded along x from `-half_width`
/// to `+half_width` (flat shaded, symmetric about `x = 0`). `side_material(i)` colours the
/// strip from point `i` to `i + 1`; `cap` the two end faces.
pub fn prism_x(
    profile: &[(f64, f64)],
    half_width: f64,
    side_material: impl Fn(usize) -> Material,
    cap: Material,
) -> Mesh {
    let mut mesh = Mesh::new();
    let n = profile.len();
    let reversed = orientation(profile) < 0.0;
    // Point i of the profile turned to face +x; strip i still runs between the caller's
    // points i and i + 1.
    let point = |i: usize, x: f64| {
        let (z, y) = profile[i % n];
        Vec3::new(x, y, z)
    };
    for i in 0..n {
        // With the profile turning from +y to +z, outward is edge x (+x).
        let (i0, i1) = if reversed { (i + 1, i) } else { (i, i + 1) };
        let edge = point(i1, 0.0) - point(i0, 0.0);
        let normal = edge.cross(&Vec3::x());
        if normal.norm() < 1e-12 {
            continue;
        }
        let ids = [
            mesh.vertex(point(i0, -half_width), normal),
            mesh.vertex(point(i1, -half_width), normal),
            mesh.vertex(point(i1, half_width), normal),
            mesh.vertex(point(i0, half_width), normal),
        ];
        let m = side_material(i);
        mesh.triangle([ids[0], ids[1], ids[2]], m);
        mesh.triangle([ids[0], ids[2], ids[3]], m);
    }
    let cap_face = polygon_x(profile, half_width, cap);
    mesh.extend(&cap_face);
    mesh.extend(&cap_face.mirror_x());
    mesh
}

/// A flat convex polygon of `(z, y)` points (either winding) at `x`, facing `+x` (a cap, or a
/// decal such as a side window placed just outside a surface).
pub fn polygon_x(points: &[(f64, f64)], x: f64, material: Material) -> Mesh {
    let mut mesh = Mesh::new();
    let mut ids: Vec<u32> = points
        .iter()
        .map(|&(z, y)| mesh.vertex(Vec3::new(x, y, z), Vec3::x()))
        .collect();
    if orientation(points) < 0.0 {
        ids.reverse();
    }
    for i in 1..ids.len().saturating_sub(1) {
        mesh.triangle([ids[0], ids[i], ids[i + 1]], material);
    }
    mesh
}

#[cfg(test)]
mod tests {
    use super::*;

    const GREY: Material = Material::matte([0.5, 0.5, 0.5]);

    /// Every triangle's winding agrees with its shading normals (outward), which back-face
    /// culling relies on.
    fn assert_outward(mesh: &Mesh, what: &str) {
        assert!(!mesh.triangles.is_empty(), "{what}: no triangles");
        for (k, t) in mesh.triangles.iter().enumerate() {
            let [a, b, c] = t.vertices.map(|i| mesh.vertices[i as usize]);
            let geometric = (b.position - a.position).cross(&(c.position - a.position));
            let shading = a.normal + b.normal + c.normal;
            assert!(
                geometric.dot(&shading) > 0.0,
                "{what}: triangle {k} is wound inwards"
            );
        }
    }

    /// Whether the mesh equals its mirror image as a set of triangles (up to rounding).
    fn is_symmetric(mesh: &Mesh) -> bool {
        let key = |m: &Mesh, t: &Triangle| {
            let mut corners: Vec<[i64; 3]> = t
                .vertices
                .iter()
                .map(|&i| {
                    let p = m.vertices[i as usize].position * 1e6;
                    [p.x.round() as i64, p.y.round() as i64, p.z.round() as i64]
                })
                .collect();
            corners.sort();
            corners
        };
        let mirror = mesh.mirror_x();
        let mut a: Vec<_> = mesh.triangles.iter().map(|t| key(mesh, t)).collect();
        let mut b: Vec<_> = mirror.triangles.iter().map(|t| key(&mirror, t)).collect();
        a.sort();
        b.sort();
        a == b
    }

    #[test]
    fn primitives_are_wound_outwards() {
        let tilt = rotation_x(0.3) * rotation_y(0.2);
        assert_outward(
            &ellipsoid(Vec3::zeros(), Vec3::new(1.0, 2.0, 0.5), &tilt, 12, |_| GREY),
            "ellipsoid",
        );
        assert_outward(
            &cuboid(
                -Vec3::repeat(1.0),
                Vec3::new(1.0, 2.0, 3.0),
                &tilt,
                Vec3::zeros(),
                |_| GREY,
            ),
            "cuboid",
        );
        assert_outward(
            &cylinder_x([0.2, 0.5], [0.1, -0.3], 0.4, 10, GREY),
            "cylinder_x",
        );
        assert_outward(
            &cylinder_y([-1.0, 1.0], [0.0, 0.2], [0.4, 0.3], 10, GREY),
            "cylinder_y",
        );
        let profile = [(-1.0, 0.0), (1.0, 0.0), (0.8, -0.5), (-0.9, -0.4)];
        assert_outward(&prism_x(&profile, 0.5, |_| GREY, GREY), "prism_x");
        assert_outward(&polygon_x(&profile, 0.6, GREY), "polygon_x");
        assert_outward(
            &polygon_x(&profile, 0.6, GREY).mirror_x(),
            "mirrored polygon_x",
        );
    }

    #[test]
    fn centred_primitives_triangulate_symmetrically() {
        let nod = rotation_x(0.4);
        let head = ellipsoid(
            Vec3::new(0.0, 0.1, -0.2),
            Vec3::new(0.7, 0.9, 0.8),
            &nod,
            14,
            |_| GREY,
        );
        assert!(is_symmetric(&head), "ellipsoid");
        assert!(
            is_symmetric(&cylinder_y([0.0, 1.0], [0.0, 0.1], [0.4, 0.3], 10, GREY)),
            "cylinder_y"
        );
        let mut pair = Mesh::new();
        pair.extend_mirrored(&cylinder_x([0.3, 0.5], [0.0, 0.0], 0.2, 9, GREY));
        assert!(is_symmetric(&pair), "mirrored pair");
        // The check can fail: a roll about z breaks the symmetry.
        let rolled = head.clone().transformed(&rotation_z(0.3), Vec3::zeros());
        assert!(!is_symmetric(&rolled), "rolled ellipsoid");
    }
}
