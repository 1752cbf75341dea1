//! Labeled synthetic image collections: procedural heads and cars rendered in software at
//! known viewpoints (`ssv-train synth`; docs/synthetic-data.md).
//!
//! Each image is one object of a [`Category`] with a random [`Style`] (proportions, colours,
//! lighting, background, a small crop jitter) seen from a random [`Viewpoint`] uniform in the
//! category's range, tightly cropped: the frame is a fixed canonical size per category, so the
//! object fills most of it at every viewpoint.
//!
//! Heads come from two [`Domain`]s, as a source and a target collection do: `a` (the
//! default), a head of parts under one light from above the camera, and `b`, another head
//! geometry ([`smooth_head`]) with accessories, lit from varied directions in varied colours,
//! over textured backgrounds, framed more loosely through a perspective lens, and degraded by
//! a camera's blur, noise and JPEG ([`sensor`]). Both keep the angle convention and ranges.
//!
//! # Angle convention (docs/method.md, "Angles and rotations")
//! S renders its canonical volume so that the output voxel at normalized `q = (x, y, z)` (x
//! over the image width left to right, y over its height *top to bottom*, z the depth the
//! camera looks along) samples the volume at `R q`, `R = R_az(a) R_el(e) R_ct(t)`
//! ([`ssv_core::rotation::rotation_matrix`]). A canonical point `p` therefore appears at
//! `q = R^T p`, and that is exactly what [`raster`] draws, orthographically: the camera sits at
//! `z = -inf` looking towards `+z`, so the nearest surface is the one with the smallest `z`.
//!
//! Canonical frame of both categories: the object's front (face, bonnet) towards `-z`, its
//! top towards `-y`, mirror-symmetric about `x = 0`; the viewpoint (0, 0, 0) shows the
//! upright front with the object's own left side (`+x`) on the image's right. From there:
//! - positive azimuth turns the object about its vertical axis so that its front swings
//!   towards the image's right (a face at +90 looks right, in profile; 180 shows the back);
//! - positive elevation pitches the front upwards: the camera looks from *below* (a face looks
//!   up, a car shows its underside); looking down on an object is negative elevation;
//! - positive tilt turns the image of the object counter-clockwise (its top moves left).
//!
//! Flipping an image horizontally gives the viewpoint `(-a, e, -t)` ([`Viewpoint::flip`]): the
//! objects are symmetric, and with a light in the `x = 0` plane, no crop shift and a background
//! without a horizontal gradient ([`Style::symmetric`]) the flipped render equals the render of
//! the flipped viewpoint.
//!
//! # Determinism
//! Image `i` of a collection with seed `s` draws its viewpoint, then its style, from the
//! ChaCha8 stream `i` of seed `s` ([`sample`]), so a collection does not depend on the number
//! of threads, and image `i` does not depend on `n`.

pub mod as_in_a;
pub mod car;
pub mod head;
pub mod mesh;
pub mod raster;
pub mod sensor;
pub mod smooth_head;

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Instant;

use image::RgbImage;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use ssv_core::checkpoint::write_atomic;
use ssv_core::Viewpoint;

use crate::config::ViewpointRange;
pub use as_in_a::Difference;
use car::CarStyle;
use head::HeadStyle;
use mesh::{Mesh, Vec3};
use raster::{Background, Camera, Lighting, Texture};
use sensor::Sensor;
use smooth_head::SmoothHeadStyle;

/// Samples per pixel side: each pixel is the mean of `SUPERSAMPLE^2` samples.
pub const SUPERSAMPLE: u32 = 3;

/// The largest `--size`: renders are held in memory at `SUPERSAMPLE^2` samples a pixel.
pub const MAX_SIZE: u32 = 4096;

/// The file of labels, in the collection's folder.
pub const LABELS_FILE: &str = "labels.csv";
pub const LABELS_HEADER: &str = "file,azimuth_deg,elevation_deg,tilt_deg";

/// The file of nuisance factors ([`Style::factors`]), in the collection's folder: what each
/// image's style drew, so that a model's predictions can be checked for following something
/// other than the viewpoint (`scripts/python/nuisance.py`).
pub const FACTORS_FILE: &str = "factors.csv";
pub const FACTORS_HEADER: &str = "file,light_intensity,ambient,background_luma,\
background_ramp_x,background_ramp_y,crop_scale,shift_x,shift_y,object_luma,detail_luma";

/// One row of `factors.csv` after its `file`, in the order of [`FACTORS_HEADER`].
pub type Factors = [f64; 10];

/// The file of the objects' tight boxes in pixels ([`render_in`]), in the collection's folder,
/// in the form `ssv-infer predict --boxes` reads.
pub const BOXES_FILE: &str = "boxes.csv";
pub const BOXES_HEADER: &str = "path,x0,y0,x1,y1";

/// The largest `--frame`.
pub const MAX_FRAME: f64 = 8.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Category {
    Head,
    Car,
}

impl Category {
    pub const ALL: [Category; 2] = [Category::Head, Category::Car];

    pub fn name(self) -> &'static str {
        match self {
            Category::Head => "head",
            Category::Car => "car",
        }
    }

    /// The range viewpoints are drawn from, uniformly, in radians: heads azimuth +-80 deg,
    /// elevation +-40, tilt +-30; cars the full azimuth circle `(-180, 180]`, elevation from 35
    /// deg looking down to 5 deg looking up (`[-35, 5]` in this convention, where looking down
    /// is negative), tilt +-10.
    pub fn viewpoint_range(self) -> ViewpointRange {
        let deg = |lo: f64, hi: f64| [lo.to_radians(), hi.to_radians()];
        match self {
            Category::Head => ViewpointRange {
                azimuth: deg(-80.0, 80.0),
                elevation: deg(-40.0, 40.0),
                tilt: deg(-30.0, 30.0),
            },
            Category::Car => ViewpointRange {
                azimuth: deg(-180.0, 180.0),
                elevation: deg(-35.0, 5.0),
                tilt: deg(-10.0, 10.0),
            },
        }
    }

    /// Canonical distance from the frame's centre to its edge (before the crop jitter): about
    /// the radius of the object's bounding sphere (for heads without the neck and shoulders),
    /// so that the object fills most of the frame and is hardly ever cut.
    pub fn half_extent(self) -> f64 {
        match self {
            Category::Head => 1.12,
            Category::Car => 1.12,
        }
    }
}

impl fmt::Display for Category {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Category {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Category::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| format!("unknown category {s:?} (head or car)"))
    }
}

/// Where a collection's images come from: two renderers of one category, differing as a
/// source collection and a target one do (docs/synthetic-data.md, "Two head domains").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Domain {
    #[default]
    A,
    B,
}

impl Domain {
    pub const ALL: [Domain; 2] = [Domain::A, Domain::B];

    pub fn name(self) -> &'static str {
        match self {
            Domain::A => "a",
            Domain::B => "b",
        }
    }

    /// Whether this domain has a renderer for `category` (domain B is heads only).
    pub fn has(self, category: Category) -> bool {
        self == Domain::A || category == Category::Head
    }
}

impl fmt::Display for Domain {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Domain {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Domain::ALL
            .into_iter()
            .find(|d| d.name() == s)
            .ok_or_else(|| format!("unknown domain {s:?} (a or b)"))
    }
}

/// The object of one image.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    Head(HeadStyle),
    Car(CarStyle),
    /// Domain B's head.
    SmoothHead(SmoothHeadStyle),
}

/// Everything random about an image except its viewpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct Style {
    pub shape: Shape,
    pub lighting: Lighting,
    pub background: Background,
    /// Object size relative to the category's frame (1: [`Category::half_extent`]).
    pub crop_scale: f64,
    /// Where the object's centre lands, in normalized frame coordinates ([-1, 1] across).
    pub crop_shift: Vector2<f64>,
    /// The pinhole's distance in frame half-widths ([`Camera::distance`]); `None`:
    /// orthographic, as S renders.
    pub lens: Option<f64>,
    /// What the camera does to the render afterwards.
    pub sensor: Sensor,
}

impl Style {
    /// A random style: shape and colours, a light of random strength from above the camera, a
    /// background of one or two colours, object size +-5%, shift +-3% of the width.
    pub fn sample(category: Category, rng: &mut impl Rng) -> Self {
        let shape = match category {
            Category::Head => Shape::Head(HeadStyle::sample(rng)),
            Category::Car => Shape::Car(CarStyle::sample(rng)),
        };
        // One light, above the camera, in every image; only its strength and the ambient
        // light vary. A light whose direction varies is a pose cue S cannot imitate in a CPU
        // budget: S bakes its shading into the rotating volume, so V learns "lit side = turned
        // side", and on collections lit from the side at random V's azimuth followed the
        // light (correlation 0.87-0.90 with a light up to 70 degrees aside, 0.56-0.60 with
        // 23), not the head. See docs/results.md.
        let direction = Vec3::new(0.0, -0.3, -1.0).normalize();
        let lighting = Lighting {
            direction,
            intensity: rng.random_range(0.55..0.95),
            ambient: rng.random_range(0.20..0.45),
            colour: [1.0; 3],
        };
        let from = random_colour(rng);
        let to = if rng.random_bool(0.3) {
            from
        } else {
            random_colour(rng)
        };
        let angle = rng.random_range(0.0..std::f64::consts::TAU);
        let background = Background {
            from,
            to,
            direction: Vector2::new(angle.cos(), angle.sin()),
            texture: None,
        };
        Self {
            shape,
            lighting,
            background,
            crop_scale: rng.random_range(0.95..1.05),
            crop_shift: Vector2::new(rng.random_range(-0.06..0.06), rng.random_range(-0.06..0.06)),
            lens: None,
            sensor: Sensor::NONE,
        }
    }

    /// A random style of domain B's heads: a [`SmoothHeadStyle`]; one light from up to 75
    /// degrees aside and from 50 degrees above to 20 below the camera, tinted from warm to
    /// cool; a gradient background under blotches of another colour (most images); the head
    /// at 80-95% of domain A's size, shifted up to 10% of the width; a pinhole 2.2-4.5
    /// half-widths away; blur up to 2.5% of the width, noise up to 0.04 and JPEG at quality
    /// 20-90, each in 70% of the images.
    pub fn sample_b(rng: &mut impl Rng) -> Self {
        let shape = Shape::SmoothHead(SmoothHeadStyle::sample(rng));
        let yaw = rng.random_range(-75.0f64..75.0).to_radians();
        let pitch = rng.random_range(-50.0f64..20.0).to_radians();
        let tint = lerp3(
            [1.0, 0.82, 0.62],
            [0.70, 0.82, 1.0],
            rng.random_range(0.0..1.0),
        );
        let lighting = Lighting {
            direction: Vec3::new(
                yaw.sin() * pitch.cos(),
                pitch.sin(),
                -yaw.cos() * pitch.cos(),
            ),
            intensity: rng.random_range(0.5..1.0),
            ambient: rng.random_range(0.15..0.40),
            colour: lerp3(tint, [1.0; 3], rng.random_range(0.0..0.6)),
        };
        let from = random_colour(rng);
        let to = random_colour(rng);
        let angle = rng.random_range(0.0..std::f64::consts::TAU);
        let texture = rng.random_bool(0.85).then(|| Texture {
            colour: random_colour(rng),
            cells: rng.random_range(2.0..9.0),
            amount: rng.random_range(0.4..1.0),
            seed: rng.random(),
        });
        let background = Background {
            from,
            to,
            direction: Vector2::new(angle.cos(), angle.sin()),
            texture,
        };
        let crop_scale = rng.random_range(0.80..0.95);
        let crop_shift = Vector2::new(rng.random_range(-0.10..0.10), rng.random_range(-0.10..0.10));
        let lens = Some(rng.random_range(2.2..4.5));
        let blur = if rng.random_bool(0.7) {
            rng.random_range(0.0..0.025)
        } else {
            0.0
        };
        let noise = if rng.random_bool(0.7) {
            rng.random_range(0.0..0.04)
        } else {
            0.0
        };
        let noise_seed = rng.random();
        let jpeg_quality = rng.random_bool(0.7).then(|| rng.random_range(20..=90));
        Self {
            shape,
            lighting,
            background,
            crop_scale,
            crop_shift,
            lens,
            sensor: Sensor {
                blur,
                noise,
                noise_seed,
                jpeg_quality,
            },
        }
    }

    /// The numbers of [`FACTORS_HEADER`] after `file`: light intensity and ambient; the
    /// background's mean luma and its luma change from one side to the other along x and y;
    /// crop scale and shift (x right, y down, in normalized frame units); the luma of the
    /// object's main colour (skin, paint) and of its detail (hair, hubs).
    pub fn factors(&self) -> Factors {
        let luma = |c: [f32; 3]| {
            0.299 * f64::from(c[0]) + 0.587 * f64::from(c[1]) + 0.114 * f64::from(c[2])
        };
        let b = &self.background;
        let ramp = luma(b.to) - luma(b.from);
        let (object, detail) = match &self.shape {
            Shape::Head(h) => (h.skin, h.hair),
            Shape::SmoothHead(h) => (h.skin, h.hair),
            Shape::Car(c) => (c.paint, c.hub),
        };
        [
            f64::from(self.lighting.intensity),
            f64::from(self.lighting.ambient),
            (luma(b.from) + luma(b.to)) / 2.0,
            ramp * b.direction.x,
            ramp * b.direction.y,
            self.crop_scale,
            self.crop_shift.x,
            self.crop_shift.y,
            luma(object),
            luma(detail),
        ]
    }

    pub fn category(&self) -> Category {
        match self.shape {
            Shape::Head(_) | Shape::SmoothHead(_) => Category::Head,
            Shape::Car(_) => Category::Car,
        }
    }

    /// The same object under a mirror-symmetric setting: the light moved into the `x = 0`
    /// plane of the camera, no crop shift, a uniform background, no noise or JPEG (blur and the
    /// lens stay). Its renders of `(a, e, t)` and `(-a, e, -t)` are mirror images of each other.
    pub fn symmetric(&self) -> Self {
        let d = self.lighting.direction;
        let direction = Vec3::new(0.0, d.y, d.z)
            .try_normalize(1e-9)
            .unwrap_or(-Vec3::z());
        Self {
            shape: self.shape.clone(),
            lighting: Lighting {
                direction,
                ..self.lighting
            },
            background: Background::uniform(self.background.from),
            crop_scale: self.crop_scale,
            crop_shift: Vector2::zeros(),
            lens: self.lens,
            sensor: self.sensor.symmetric(),
        }
    }

    /// The object as a triangle mesh in its canonical frame.
    pub fn mesh(&self) -> Mesh {
        let (mut mesh, rest) = self.parts();
        mesh.extend(&rest);
        mesh
    }

    /// The part of the object a detector's box holds: a head without its neck and shoulders
    /// (which run out of the frame), a whole car.
    pub fn boxed_mesh(&self) -> Mesh {
        self.parts().0
    }

    /// The object's mesh in two parts: the boxed part ([`Style::boxed_mesh`]) and the rest.
    fn parts(&self) -> (Mesh, Mesh) {
        match &self.shape {
            Shape::Head(h) => (h.head(), h.neck_and_shoulders()),
            Shape::SmoothHead(h) => (h.head(), h.neck_and_shoulders()),
            Shape::Car(c) => (c.mesh(), Mesh::new()),
        }
    }

    /// The crop of this style seen from `viewpoint`.
    pub fn camera(&self, viewpoint: &Viewpoint) -> Camera {
        Camera::new(
            viewpoint,
            self.category().half_extent() / self.crop_scale,
            self.crop_shift,
        )
        .with_distance(self.lens)
    }
}

/// A viewpoint uniform in the category's range ([`Category::viewpoint_range`]), each angle in
/// `(lo, hi]`.
pub fn sample_viewpoint(category: Category, rng: &mut impl Rng) -> Viewpoint {
    let range = category.viewpoint_range();
    let mut draw = |[lo, hi]: [f64; 2]| hi - (hi - lo) * rng.random::<f64>();
    let azimuth = draw(range.azimuth);
    let elevation = draw(range.elevation);
    let tilt = draw(range.tilt);
    Viewpoint::new(azimuth, elevation, tilt)
}

/// The viewpoint and style of image `index` of a domain A collection with `seed`
/// ([`sample_in`]).
pub fn sample(category: Category, seed: u64, index: u64) -> (Viewpoint, Style) {
    sample_in(category, Domain::A, seed, index)
}

/// The viewpoint and style of image `index` of a `domain` collection with `seed`: drawn in
/// that order from ChaCha8 stream `index` of `seed`. Domain B exists for heads only; asked for
/// cars, this draws domain A's.
pub fn sample_in(category: Category, domain: Domain, seed: u64, index: u64) -> (Viewpoint, Style) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index);
    let viewpoint = sample_viewpoint(category, &mut rng);
    let style = if domain == Domain::B && category == Category::Head {
        Style::sample_b(&mut rng)
    } else {
        Style::sample(category, &mut rng)
    };
    (viewpoint, style)
}

/// [`sample_in`], with `as_in_a`, B's differences from A that are taken back from A
/// ([`Style::as_in_a`]); the viewpoint is the same.
pub fn sample_mixed(
    category: Category,
    domain: Domain,
    as_in_a: &[Difference],
    seed: u64,
    index: u64,
) -> (Viewpoint, Style) {
    let (viewpoint, style) = sample_in(category, domain, seed, index);
    (viewpoint, style.as_in_a(as_in_a, seed, index))
}

/// Renders `style`'s object seen from `viewpoint` into a `size x size` image.
pub fn render(style: &Style, viewpoint: &Viewpoint, size: u32) -> RgbImage {
    render_in(style, viewpoint, size, &Placement::CROP).0
}

/// Renders `style`'s object seen from `viewpoint` into a `size x size` scene placed as
/// `placement` says, with the tight box `[x0, y0, x1, y1]` of its boxed part
/// ([`Style::boxed_mesh`]) in the scene's pixels.
pub fn render_in(
    style: &Style,
    viewpoint: &Viewpoint,
    size: u32,
    placement: &Placement,
) -> (RgbImage, [f64; 4]) {
    let camera = style
        .camera(viewpoint)
        .widened(placement.frame, placement.offset);
    // One build of the mesh: the box is the boxed part's, the render the whole object's.
    let (mut mesh, rest) = style.parts();
    let bounds = camera.bounds(&mesh, size);
    mesh.extend(&rest);
    let image = raster::render_mesh(
        &mesh,
        &camera,
        &style.lighting,
        &style.background,
        size,
        SUPERSAMPLE,
    );
    (style.sensor.apply(image), bounds)
}

/// Where the object's crop sits in a wider scene: the scene is `frame` times the crop's width,
/// and the crop's centre is at `offset` (normalized scene coordinates, [-1, 1] across). Scenes
/// stand for photographs in which a detector found the object: `predict --boxes` is measured on
/// them (docs/synthetic-data.md, "Scenes and boxes").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    pub frame: f64,
    pub offset: Vector2<f64>,
}

impl Placement {
    /// The training crop itself.
    pub const CROP: Placement = Placement {
        frame: 1.0,
        offset: Vector2::new(0.0, 0.0),
    };

    /// Image `index`'s place in a `frame`-times-wider scene of a collection with `seed`: the
    /// crop's centre uniform over the positions that keep the whole crop in the scene. It is
    /// drawn from its own ChaCha8 stream, so a scene shows the same object and viewpoint as
    /// the crop of the same seed and index.
    pub fn sample(frame: f64, seed: u64, index: u64) -> Self {
        if frame <= 1.0 {
            return Self::CROP;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ PLACEMENT_SEED);
        rng.set_stream(index);
        let reach = 1.0 - 1.0 / frame;
        let mut draw = || rng.random_range(-reach..=reach);
        let offset = Vector2::new(draw(), draw());
        Self { frame, offset }
    }
}

/// Mixed into a collection's seed for the placements' streams, to keep them apart from the
/// objects' own.
const PLACEMENT_SEED: u64 = 0x5ce9_e5ce_9e5c_e9e5;

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("synth: {0}")]
    Options(String),
    #[error("{path}: already holds {what}; give a new or empty folder")]
    OutputInUse { path: PathBuf, what: &'static str },
    #[error("{path}: cannot read or write")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: cannot encode the image")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("the thread pool cannot be built")]
    Threads(#[from] rayon::ThreadPoolBuildError),
    #[error("{path}:{line}: {reason}")]
    Labels {
        path: PathBuf,
        line: usize,
        reason: String,
    },
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What `ssv-train synth` makes.
#[derive(Debug, Clone)]
pub struct SynthOptions {
    pub category: Category,
    pub domain: Domain,
    /// Domain B's differences from A that this collection takes back from A (none: B as it
    /// is); domain B only.
    pub as_in_a: Vec<Difference>,
    /// Number of images.
    pub n: usize,
    /// Image side in pixels.
    pub size: u32,
    /// How many times wider than the training crop each image's frame is: 1 renders the crops
    /// V trains on; more renders scenes with the object somewhere in them ([`Placement`]).
    pub frame: f64,
    pub seed: u64,
    /// The collection's folder: `images/00000.png ...` and `labels.csv` go in it.
    pub out: PathBuf,
    /// Rendering threads (all cores when `None`).
    pub threads: Option<usize>,
    /// Show a progress bar on stderr.
    pub progress: bool,
}

#[derive(Debug, Clone)]
pub struct SynthReport {
    pub images: usize,
    pub labels: PathBuf,
    pub seconds: f64,
}

/// One row of `labels.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct Label {
    /// Relative to the collection's folder, e.g. `images/00000.png`.
    pub file: String,
    pub viewpoint: Viewpoint,
}

/// The file name of image `index` in a collection of `n` (at least five digits).
pub fn image_file(index: usize, n: usize) -> String {
    let digits = n.saturating_sub(1).to_string().len().max(5);
    format!("images/{index:0digits$}.png")
}

/// Renders the collection `options` describes into `options.out`. `labels.csv` is written
/// last (under a temporary name, then renamed), so a folder without it is unfinished.
pub fn write_collection(options: &SynthOptions) -> Result<SynthReport, SynthError> {
    if options.n == 0 {
        return Err(SynthError::Options("--n must be at least 1".into()));
    }
    if !(16..=MAX_SIZE).contains(&options.size) {
        return Err(SynthError::Options(format!(
            "--size must be from 16 to {MAX_SIZE}, got {}",
            options.size
        )));
    }
    if !options.domain.has(options.category) {
        return Err(SynthError::Options(format!(
            "domain {} exists for heads only, not {}s",
            options.domain, options.category
        )));
    }
    if !options.as_in_a.is_empty() && options.domain != Domain::B {
        return Err(SynthError::Options(
            "--as-in-a takes domain B's differences back from A: it needs --domain b".into(),
        ));
    }
    if options.threads == Some(0) {
        return Err(SynthError::Options("--threads must be at least 1".into()));
    }
    if !(1.0..=MAX_FRAME).contains(&options.frame) {
        return Err(SynthError::Options(format!(
            "--frame must be from 1 to {MAX_FRAME}, got {}",
            options.frame
        )));
    }
    let out = &options.out;
    let labels = out.join(LABELS_FILE);
    if labels.exists() {
        return Err(SynthError::OutputInUse {
            path: out.clone(),
            what: LABELS_FILE,
        });
    }
    let images = out.join("images");
    if images.exists() {
        let mut entries = std::fs::read_dir(&images).map_err(io_error(&images))?;
        if entries.next().is_some() {
            return Err(SynthError::OutputInUse {
                path: out.clone(),
                what: "images/ (an unfinished collection?)",
            });
        }
    }
    std::fs::create_dir_all(&images).map_err(io_error(&images))?;

    let start = Instant::now();
    let bar = if options.progress {
        let bar = ProgressBar::new(options.n as u64);
        bar.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} images {per_sec} ETA {eta}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar
    } else {
        ProgressBar::hidden()
    };
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(t) = options.threads {
        pool = pool.num_threads(t);
    }
    let pool = pool.build()?;
    let (category, domain, as_in_a) = (options.category, options.domain, &options.as_in_a);
    let (n, size, seed, frame) = (options.n, options.size, options.seed, options.frame);
    let rendered: Vec<(Label, Factors, [f64; 4])> = pool.install(|| {
        (0..n)
            .into_par_iter()
            .map(|i| {
                let (viewpoint, style) = sample_mixed(category, domain, as_in_a, seed, i as u64);
                let placement = Placement::sample(frame, seed, i as u64);
                let file = image_file(i, n);
                let path = out.join(&file);
                let (image, bounds) = render_in(&style, &viewpoint, size, &placement);
                image
                    .save_with_format(&path, image::ImageFormat::Png)
                    .map_err(|source| SynthError::Image { path, source })?;
                bar.inc(1);
                Ok((Label { file, viewpoint }, style.factors(), bounds))
            })
            .collect::<Result<_, SynthError>>()
    })?;
    bar.finish_and_clear();
    let mut text = String::with_capacity(64 * (n + 1));
    text.push_str(BOXES_HEADER);
    text.push('\n');
    for (row, _, [x0, y0, x1, y1]) in &rendered {
        text.push_str(&format!("{},{x0:.2},{y0:.2},{x1:.2},{y1:.2}\n", row.file));
    }
    let boxes_file = out.join(BOXES_FILE);
    write_atomic(&boxes_file, text.as_bytes()).map_err(io_error(&boxes_file))?;

    let mut text = String::with_capacity(96 * (n + 1));
    text.push_str(FACTORS_HEADER);
    text.push('\n');
    for (row, values, _) in &rendered {
        text.push_str(&row.file);
        for v in values {
            text.push_str(&format!(",{v}"));
        }
        text.push('\n');
    }
    let factors_file = out.join(FACTORS_FILE);
    write_atomic(&factors_file, text.as_bytes()).map_err(io_error(&factors_file))?;

    let mut text = String::with_capacity(64 * (n + 1));
    text.push_str(LABELS_HEADER);
    text.push('\n');
    for (row, _, _) in &rendered {
        let [a, e, t] = row.viewpoint.to_deg();
        text.push_str(&format!("{},{a},{e},{t}\n", row.file));
    }
    write_atomic(&labels, text.as_bytes()).map_err(io_error(&labels))?;
    Ok(SynthReport {
        images: n,
        labels,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Reads a `labels.csv` written by [`write_collection`].
pub fn read_labels(path: &Path) -> Result<Vec<Label>, SynthError> {
    let text = std::fs::read_to_string(path).map_err(io_error(path))?;
    let bad = |line: usize, reason: String| SynthError::Labels {
        path: path.to_path_buf(),
        line,
        reason,
    };
    let mut lines = text.lines();
    match lines.next() {
        Some(h) if h.trim() == LABELS_HEADER => {}
        other => {
            return Err(bad(
                1,
                format!("expected the header {LABELS_HEADER:?}, got {other:?}"),
            ))
        }
    }
    lines
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(k, l)| {
            let fields: Vec<&str> = l.trim().split(',').collect();
            let [file, a, e, t] = fields[..] else {
                return Err(bad(
                    k + 2,
                    format!("expected 4 fields, got {}", fields.len()),
                ));
            };
            let deg = |s: &str| {
                s.parse::<f64>()
                    .map_err(|err| bad(k + 2, format!("{s:?}: {err}")))
            };
            Ok(Label {
                file: file.to_string(),
                viewpoint: Viewpoint::from_deg(deg(a)?, deg(e)?, deg(t)?),
            })
        })
        .collect()
}

/// `rgb` with each channel moved by up to `amount` (clamped to [0, 1]).
fn jitter(rng: &mut impl Rng, rgb: [f32; 3], amount: f32) -> [f32; 3] {
    rgb.map(|c| (c + rng.random_range(-amount..=amount)).clamp(0.0, 1.0))
}

fn random_colour(rng: &mut impl Rng) -> [f32; 3] {
    std::array::from_fn(|_| rng.random_range(0.05f32..0.95))
}

fn lerp3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    std::array::from_fn(|k| a[k] + (b[k] - a[k]) * t)
}

fn pick<T: Copy>(rng: &mut impl Rng, items: &[T]) -> T {
    items[rng.random_range(0..items.len())]
}
