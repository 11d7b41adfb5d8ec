//! The built-in synthetic scene: a textured room rendered exactly by analytic ray tracing, and
//! seeded camera trajectories through it written out in the 7-Scenes on-disk format. It is the
//! embedded default of `make demo` and the ground truth of tests: every pixel's colour and
//! depth are known in closed form (no NeRF, no sampling, no randomness in the renderer).
//!
//! **Scene** ([`SyntheticScene::default_room`], metres, world y up, floor at `y = 0`): the inside
//! of the axis-aligned box `[-2, 2] x [0, 2.5] x [-1.5, 1.5]` (4 m wide along x, 2.5 m high,
//! 3 m deep along z). Each of its six faces carries its own texture, none symmetric to another,
//! so that an image-based regressor can tell the walls apart:
//!
//! | id | surface | texture |
//! | -- | ------- | ------- |
//! | 0 | floor `y = 0` | brown/cream checkerboard, 0.5 m cells, darkening towards `-x` |
//! | 1 | ceiling `y = 2.5` | grey/slate-blue rings 0.25 m wide about `(0.6, 2.5, -0.4)` |
//! | 2 | west wall `x = -2` | red/white vertical stripes, period 0.4 m along z, darker low down |
//! | 3 | east wall `x = 2` | blue/yellow checkerboard, 0.3 m cells |
//! | 4 | north wall `z = -1.5` | green/magenta diagonal stripes, period 0.5 m along `x + y` |
//! | 5 | south wall `z = 1.5` | cyan/charcoal horizontal bands, period 0.5 m, fading towards `+x` |
//! | 6 | crate: box `[1.2, 1.8] x [0, 0.8] x [-1.35, -0.75]` | orange/black 3-d checker, 0.2 m |
//! | 7 | bench: box `[-1.85, -1.25] x [0, 0.5] x [0.7, 1.3]` | teal/white bands, period 0.25 m |
//! | 8 | cabinet: box `[-1.95, -1.45] x [0, 1.6] x [-1.45, -0.85]` | purple/lavender, 0.4 m |
//! | 9 | ball: sphere `(-0.3, 0.35, 0.85)`, r 0.35, on the floor | yellow/navy 8 x 4 lat-long checker |
//! | 10 | globe: sphere `(1.5, 1.1, -1.05)`, r 0.3, on the crate | normal colours `0.5 + 0.5 n` |
//!
//! **Colour** of a hit is its texture colour (the *albedo*, [`Texture::eval`] at the hit point)
//! times one fixed, deterministic shading factor `ambient + (1 - ambient) (1 + n . l) / 2`
//! (half-Lambert) with `ambient = 0.6` and `l` the unit light direction `(0.3, 1, 0.5) / |.|`
//! and `n` the surface normal facing the viewer: faces towards the light are brighter, no face
//! is darker than 0.6 of its albedo; there are no shadows. Values lie in `[0, 1]`.
//!
//! **Depth** is the Euclidean distance along the unit ray to the first hit ([`Rendered::depth`]);
//! z-depth (distance along the optical axis, what a depth camera and 7-Scenes' depth images
//! report) is [`Rendered::z_depth`]. Pixels whose ray hits nothing (only possible with a
//! camera outside the room) have colour 0 and depth 0 (like an invalid depth reading).
//!
//! **Cameras** follow [`pm_render::camera`]: `c2w` with OpenGL axes, pixel `(i, j)` through its
//! centre `(j + 0.5, i + 0.5)`, ray `d_cam = ((u - cx) / fx, -(v - cy) / fy, -1)`.
//!
//! **Speed.** Rendering is rayon-parallel over rows; each ray tests the room and five objects
//! in closed form. A 160 x 120 frame takes about 2 ms on one core of the development machine
//! (measured by hand with `RAYON_NUM_THREADS=1 cargo test --release -p pm-render --
//! synthetic::tests::render_runs --nocapture`, which prints the time; timings are never
//! asserted).
//!
//! **Trajectories** ([`SyntheticScene::generate`], deterministic from [`TrajectoryOptions::seed`]):
//! training sequence `k` of `n` is one loop round an ellipse about the room's vertical axis,
//! semi-axes `rho_k (0.9, 0.6)` m with `rho_k` from 0.5 (innermost) to 1.0 (outermost), at a
//! height from 1.05 m to 1.55 m (plus `0.08 sin 2 theta`), alternately counter-clockwise and
//! clockwise, from a seeded starting angle. The camera looks roughly at the room centre: at a
//! point 1 m beyond the room's vertical axis (horizontally, seen from the camera) at a height
//! of 1.0 m, offset by a slowly wandering 0.25 m, so it sees the far side of the room, the
//! floor and the objects, slightly from above. Test sequences are a *different* path, as
//! 7-Scenes' separate test sequences: a three-lobed loop with radius
//! `0.75 + 0.2 cos(3 theta + phase)` times the same semi-axes, at 1.2 m to 1.4 m (plus
//! `0.12 sin(2 theta + 0.5)`), looking 0.8 m beyond the axis with another wandering offset.
//! Every path carries smooth seeded jitter: position offsets of at most `jitter_m` per axis and
//! roll/pitch/yaw of at most `jitter_deg`, each a sum of three sinusoids of 1 to 3 cycles per
//! loop with seeded amplitudes and phases (so consecutive frames stay close: with 100 frames
//! per loop, steps are below 0.1 m and 10 degrees). With `jitter_m <= 0.1` every camera stays
//! at least 0.3 m from every surface (checked by the tests through
//! [`SyntheticScene::clearance`]).
//!
//! **On disk** ([`SyntheticScene::write_dataset`]): exactly the 7-Scenes layout, plus a
//! `scene.json` with the intrinsics (which differ from 7-Scenes' 585 px / 640 x 480):
//!
//! ```text
//! dir/TrainSplit.txt              sequence1\nsequence2\n...   (training sequences, 1-based)
//! dir/TestSplit.txt               sequenceN\n...              (test sequences follow them)
//! dir/scene.json                  {"fx", "fy", "cx", "cy", "width", "height", ...}
//! dir/seq-01/frame-000000.color.png   8-bit RGB
//! dir/seq-01/frame-000000.depth.png   16-bit grey, z-depth in millimetres, 65535 = no hit
//! dir/seq-01/frame-000000.pose.txt    4 lines of 4 numbers: c2w with OpenCV camera axes
//! ```
//!
//! Unlike 7-Scenes (whose depth camera is not registered with the colour camera) the depth
//! image here is rendered from the colour camera itself.

use crate::{Frame, SceneFrames};
use image::ImageEncoder;
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use pm_render::camera::{opengl_to_opencv_host, Intrinsics};
use pm_render::error::{RenderError, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::f64::consts::{PI, TAU};
use std::io::Write;
use std::path::{Path, PathBuf};

/// A linear RGB colour with components in `[0, 1]`.
pub type Rgb = [f32; 3];

/// Number of room faces; object surface ids start here.
pub const ROOM_FACES: usize = 6;

/// Names of the six room faces, in surface-id order.
pub const ROOM_FACE_NAMES: [&str; ROOM_FACES] = [
    "floor",
    "ceiling",
    "wall_west",
    "wall_east",
    "wall_north",
    "wall_south",
];

/// Depth value written for pixels without a hit (or beyond 65.534 m), as in 7-Scenes.
pub const DEPTH_INVALID: u16 = 65535;

/// Smallest ray parameter accepted as a hit (metres): avoids self-intersection at the origin.
const T_MIN: f64 = 1e-9;

/// A brightness ramp: the colour is multiplied by a factor going linearly from `lo` (where
/// `p . axis <= from_m`) to `hi` (where `p . axis >= to_m`).
#[derive(Debug, Clone, PartialEq)]
pub struct Ramp {
    /// Unit direction along which the ramp varies.
    pub axis: Vector3<f64>,
    /// Coordinate (metres along `axis`) where the factor is `lo`.
    pub from_m: f64,
    /// Coordinate (metres along `axis`) where the factor is `hi`.
    pub to_m: f64,
    /// Factor at `from_m` and below.
    pub lo: f32,
    /// Factor at `to_m` and above.
    pub hi: f32,
}

/// A procedural two-colour pattern, evaluated on world points.
#[derive(Debug, Clone, PartialEq)]
pub enum Pattern {
    /// One colour.
    Solid(Rgb),
    /// 3-d checkerboard: `a` where `sum_k floor(p_k / cell_m)` is even, else `b`. On an
    /// axis-aligned face the coordinate along the normal is constant, so it is a 2-d checker.
    Checker {
        /// Cell size (metres).
        cell_m: f64,
        /// First colour.
        a: Rgb,
        /// Second colour.
        b: Rgb,
    },
    /// Parallel stripes: `a` where `fract(p . axis / period_m) < 0.5`, else `b`.
    Stripes {
        /// Unit direction across the stripes.
        axis: Vector3<f64>,
        /// Period (metres): one `a` and one `b` stripe.
        period_m: f64,
        /// First colour.
        a: Rgb,
        /// Second colour.
        b: Rgb,
    },
    /// Concentric spherical shells: `a` where `floor(|p - centre| / width_m)` is even, else `b`
    /// (rings where they cut a plane).
    Rings {
        /// Centre of the rings.
        centre: Vector3<f64>,
        /// Width of one ring (metres).
        width_m: f64,
        /// First colour.
        a: Rgb,
        /// Second colour.
        b: Rgb,
    },
    /// Latitude-longitude checker about `centre` (for spheres): with `n = (p - c) / |p - c|`,
    /// sector `floor((atan2(n_z, n_x) + pi) / 2 pi * sectors)`, band
    /// `floor((asin(n_y) + pi / 2) / pi * bands)`; `a` where their sum is even, else `b`.
    LatLong {
        /// Centre (the sphere's).
        centre: Vector3<f64>,
        /// Number of longitude sectors.
        sectors: u32,
        /// Number of latitude bands.
        bands: u32,
        /// First colour.
        a: Rgb,
        /// Second colour.
        b: Rgb,
    },
    /// Normal colours about `centre`: `0.5 + 0.5 (p - c) / |p - c|`.
    NormalColours {
        /// Centre (the sphere's).
        centre: Vector3<f64>,
    },
}

/// A pattern with an optional brightness ramp.
#[derive(Debug, Clone, PartialEq)]
pub struct Texture {
    /// The pattern.
    pub pattern: Pattern,
    /// Brightness ramp applied on top of the pattern.
    pub ramp: Option<Ramp>,
}

fn pick(even: bool, a: &Rgb, b: &Rgb) -> Rgb {
    if even {
        *a
    } else {
        *b
    }
}

fn unit_or_up(v: Vector3<f64>) -> Vector3<f64> {
    let n = v.norm();
    if n > 0.0 && n.is_finite() {
        v / n
    } else {
        Vector3::y()
    }
}

impl Texture {
    /// A texture without a ramp.
    pub fn plain(pattern: Pattern) -> Self {
        Self {
            pattern,
            ramp: None,
        }
    }

    /// The texture colour (albedo) at world point `p`, components in `[0, 1]`.
    pub fn eval(&self, p: &Vector3<f64>) -> Rgb {
        let base = match &self.pattern {
            Pattern::Solid(c) => *c,
            Pattern::Checker { cell_m, a, b } => {
                let k: i64 = (0..3).map(|i| (p[i] / cell_m).floor() as i64).sum();
                pick(k.rem_euclid(2) == 0, a, b)
            }
            Pattern::Stripes {
                axis,
                period_m,
                a,
                b,
            } => {
                let s = p.dot(axis) / period_m;
                pick(s - s.floor() < 0.5, a, b)
            }
            Pattern::Rings {
                centre,
                width_m,
                a,
                b,
            } => {
                let k = ((p - centre).norm() / width_m).floor() as i64;
                pick(k.rem_euclid(2) == 0, a, b)
            }
            Pattern::LatLong {
                centre,
                sectors,
                bands,
                a,
                b,
            } => {
                let n = unit_or_up(p - centre);
                let lon = n.z.atan2(n.x) + PI; // [0, 2 pi]
                let lat = n.y.clamp(-1.0, 1.0).asin() + 0.5 * PI; // [0, pi]
                let i =
                    ((lon / TAU * f64::from(*sectors)).floor() as i64).min(i64::from(*sectors) - 1);
                let j = ((lat / PI * f64::from(*bands)).floor() as i64).min(i64::from(*bands) - 1);
                pick((i + j).rem_euclid(2) == 0, a, b)
            }
            Pattern::NormalColours { centre } => {
                let n = unit_or_up(p - centre);
                [
                    (0.5 + 0.5 * n.x) as f32,
                    (0.5 + 0.5 * n.y) as f32,
                    (0.5 + 0.5 * n.z) as f32,
                ]
            }
        };
        match &self.ramp {
            None => base,
            Some(r) => {
                let span = r.to_m - r.from_m;
                let u = if span != 0.0 {
                    ((p.dot(&r.axis) - r.from_m) / span).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                let f = r.lo + (r.hi - r.lo) * u as f32;
                base.map(|c| (c * f).clamp(0.0, 1.0))
            }
        }
    }
}

/// The geometry of an object inside the room.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// A solid axis-aligned box `[min, max]`.
    Cuboid {
        /// Lower corner.
        min: Vector3<f64>,
        /// Upper corner.
        max: Vector3<f64>,
    },
    /// A solid sphere.
    Sphere {
        /// Centre.
        centre: Vector3<f64>,
        /// Radius (metres).
        radius: f64,
    },
}

/// An object inside the room: a shape with a name and a texture.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    /// Name (e.g. `"crate"`).
    pub name: String,
    /// Geometry.
    pub shape: Shape,
    /// Texture.
    pub texture: Texture,
}

/// The first surface a ray meets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Euclidean distance along the unit ray (metres).
    pub t: f64,
    /// World point of the hit (on an axis-aligned face, its coordinate along the normal is
    /// exactly the face's).
    pub point: Vector3<f64>,
    /// Unit surface normal, facing the ray's origin.
    pub normal: Vector3<f64>,
    /// Texture colour at the hit ([`Texture::eval`] of the surface at `point`).
    pub albedo: Rgb,
    /// Shaded colour: `albedo` times [`SyntheticScene::shade`] of `normal`.
    pub colour: Rgb,
    /// Which surface: `0..6` the room faces ([`ROOM_FACE_NAMES`]), `6 + k` object `k`.
    pub surface_id: usize,
}

/// An image rendered by [`SyntheticScene::render`], row-major (row 0 at the top).
#[derive(Debug, Clone, PartialEq)]
pub struct Rendered {
    /// Image width (pixels).
    pub width: usize,
    /// Image height (pixels).
    pub height: usize,
    /// Shaded colour, `H * W * 3` values in `[0, 1]` (0 where the ray hits nothing).
    pub rgb: Vec<f32>,
    /// Euclidean distance from the camera centre to the hit along the pixel's ray, `H * W`
    /// metres (0 where the ray hits nothing).
    pub depth: Vec<f32>,
    /// Distance along the optical axis (z-depth), `H * W` metres (0 where nothing is hit).
    pub z_depth: Vec<f32>,
}

/// The procedural scene: the inside of an axis-aligned room with textured faces, and objects.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticScene {
    /// Lower corner of the room (metres).
    pub room_min: Vector3<f64>,
    /// Upper corner of the room (metres).
    pub room_max: Vector3<f64>,
    /// Textures of the room faces, in surface-id order ([`ROOM_FACE_NAMES`]).
    pub room_textures: [Texture; ROOM_FACES],
    /// Objects inside the room; object `k` has surface id `ROOM_FACES + k`.
    pub objects: Vec<Object>,
    /// Unit direction towards the light (shading only; no shadows).
    pub light_dir: Vector3<f64>,
    /// Shading floor: faces turned away from the light keep this fraction of their albedo.
    pub ambient: f32,
}

/// A hit candidate: `(t, surface id, axis-aligned face (axis, plane coordinate) or None for a
/// sphere)`.
type Candidate = (f64, usize, Option<(usize, f64)>);

/// Slab test of a ray against the box `[min, max]`: `(t_near, axis_near, t_far, axis_far)`.
fn slab(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    min: &Vector3<f64>,
    max: &Vector3<f64>,
) -> Option<(f64, usize, f64, usize)> {
    let (mut t0, mut a0, mut t1, mut a1) = (f64::NEG_INFINITY, 0, f64::INFINITY, 0);
    for k in 0..3 {
        if d[k] == 0.0 {
            if o[k] < min[k] || o[k] > max[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[k];
        let (mut ta, mut tb) = ((min[k] - o[k]) * inv, (max[k] - o[k]) * inv);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        if ta > t0 {
            t0 = ta;
            a0 = k;
        }
        if tb < t1 {
            t1 = tb;
            a1 = k;
        }
    }
    (t0 <= t1).then_some((t0, a0, t1, a1))
}

/// The first hit of a ray with a box (from outside: the near face; from inside: the far face):
/// `(t, axis, is_max_face)`.
fn box_hit(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    min: &Vector3<f64>,
    max: &Vector3<f64>,
) -> Option<(f64, usize, bool)> {
    let (t0, a0, t1, a1) = slab(o, d, min, max)?;
    if t0 > T_MIN {
        Some((t0, a0, d[a0] < 0.0))
    } else if t1 > T_MIN {
        Some((t1, a1, d[a1] > 0.0))
    } else {
        None
    }
}

/// The first hit of a unit ray with a sphere: `t`.
fn sphere_hit(o: &Vector3<f64>, d: &Vector3<f64>, c: &Vector3<f64>, r: f64) -> Option<f64> {
    let oc = o - c;
    let b = oc.dot(d);
    let disc = b * b - (oc.norm_squared() - r * r);
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    [-b - s, -b + s].into_iter().find(|&t| t > T_MIN)
}

/// Surface id of a room face from its axis and side.
fn room_face_id(axis: usize, is_max: bool) -> usize {
    let base = match axis {
        0 => 2,
        1 => 0,
        _ => 4,
    };
    base + usize::from(is_max)
}

fn rgb(r: f32, g: f32, b: f32) -> Rgb {
    [r, g, b]
}

impl SyntheticScene {
    /// The built-in scene (fixed; described in the module documentation).
    pub fn default_room() -> Self {
        let v = Vector3::new;
        let textures = [
            // 0 floor
            Texture {
                pattern: Pattern::Checker {
                    cell_m: 0.5,
                    a: rgb(0.55, 0.36, 0.22),
                    b: rgb(0.88, 0.78, 0.60),
                },
                ramp: Some(Ramp {
                    axis: Vector3::x(),
                    from_m: -2.0,
                    to_m: 2.0,
                    lo: 0.7,
                    hi: 1.0,
                }),
            },
            // 1 ceiling
            Texture::plain(Pattern::Rings {
                centre: v(0.6, 2.5, -0.4),
                width_m: 0.25,
                a: rgb(0.92, 0.92, 0.95),
                b: rgb(0.35, 0.42, 0.62),
            }),
            // 2 west wall (x = -2)
            Texture {
                pattern: Pattern::Stripes {
                    axis: Vector3::z(),
                    period_m: 0.4,
                    a: rgb(0.82, 0.16, 0.14),
                    b: rgb(0.95, 0.95, 0.93),
                },
                ramp: Some(Ramp {
                    axis: Vector3::y(),
                    from_m: 0.0,
                    to_m: 2.5,
                    lo: 0.65,
                    hi: 1.0,
                }),
            },
            // 3 east wall (x = 2)
            Texture::plain(Pattern::Checker {
                cell_m: 0.3,
                a: rgb(0.14, 0.28, 0.80),
                b: rgb(0.96, 0.86, 0.22),
            }),
            // 4 north wall (z = -1.5)
            Texture::plain(Pattern::Stripes {
                axis: v(1.0, 1.0, 0.0).normalize(),
                period_m: 0.5,
                a: rgb(0.18, 0.68, 0.30),
                b: rgb(0.78, 0.22, 0.70),
            }),
            // 5 south wall (z = 1.5)
            Texture {
                pattern: Pattern::Stripes {
                    axis: Vector3::y(),
                    period_m: 0.5,
                    a: rgb(0.12, 0.74, 0.80),
                    b: rgb(0.22, 0.20, 0.24),
                },
                ramp: Some(Ramp {
                    axis: Vector3::x(),
                    from_m: -2.0,
                    to_m: 2.0,
                    lo: 1.0,
                    hi: 0.45,
                }),
            },
        ];
        let objects = vec![
            Object {
                name: "crate".into(),
                shape: Shape::Cuboid {
                    min: v(1.2, 0.0, -1.35),
                    max: v(1.8, 0.8, -0.75),
                },
                texture: Texture::plain(Pattern::Checker {
                    cell_m: 0.2,
                    a: rgb(1.0, 0.55, 0.05),
                    b: rgb(0.10, 0.10, 0.10),
                }),
            },
            Object {
                name: "bench".into(),
                shape: Shape::Cuboid {
                    min: v(-1.85, 0.0, 0.7),
                    max: v(-1.25, 0.5, 1.3),
                },
                texture: Texture::plain(Pattern::Stripes {
                    axis: Vector3::y(),
                    period_m: 0.25,
                    a: rgb(0.0, 0.55, 0.55),
                    b: rgb(0.92, 0.95, 0.95),
                }),
            },
            Object {
                name: "cabinet".into(),
                shape: Shape::Cuboid {
                    min: v(-1.95, 0.0, -1.45),
                    max: v(-1.45, 1.6, -0.85),
                },
                texture: Texture::plain(Pattern::Stripes {
                    axis: Vector3::y(),
                    period_m: 0.4,
                    a: rgb(0.45, 0.20, 0.60),
                    b: rgb(0.78, 0.68, 0.92),
                }),
            },
            Object {
                name: "ball".into(),
                shape: Shape::Sphere {
                    centre: v(-0.3, 0.35, 0.85),
                    radius: 0.35,
                },
                texture: Texture::plain(Pattern::LatLong {
                    centre: v(-0.3, 0.35, 0.85),
                    sectors: 8,
                    bands: 4,
                    a: rgb(0.96, 0.90, 0.30),
                    b: rgb(0.10, 0.12, 0.42),
                }),
            },
            Object {
                name: "globe".into(),
                shape: Shape::Sphere {
                    centre: v(1.5, 1.1, -1.05),
                    radius: 0.3,
                },
                texture: Texture::plain(Pattern::NormalColours {
                    centre: v(1.5, 1.1, -1.05),
                }),
            },
        ];
        Self {
            room_min: v(-2.0, 0.0, -1.5),
            room_max: v(2.0, 2.5, 1.5),
            room_textures: textures,
            objects,
            light_dir: v(0.3, 1.0, 0.5).normalize(),
            ambient: 0.6,
        }
    }

    /// The centre of the room box.
    pub fn room_centre(&self) -> Vector3<f64> {
        0.5 * (self.room_min + self.room_max)
    }

    /// Number of surfaces (room faces and objects); surface ids are `0..surface_count()`.
    pub fn surface_count(&self) -> usize {
        ROOM_FACES + self.objects.len()
    }

    /// Name of surface `id` ([`ROOM_FACE_NAMES`], then the objects' names).
    pub fn surface_name(&self, id: usize) -> Option<&str> {
        if id < ROOM_FACES {
            ROOM_FACE_NAMES.get(id).copied()
        } else {
            self.objects.get(id - ROOM_FACES).map(|o| o.name.as_str())
        }
    }

    /// Texture of surface `id`.
    pub fn texture(&self, id: usize) -> Option<&Texture> {
        if id < ROOM_FACES {
            self.room_textures.get(id)
        } else {
            self.objects.get(id - ROOM_FACES).map(|o| &o.texture)
        }
    }

    /// The fixed shading factor of a unit normal `n` (facing the viewer):
    /// `ambient + (1 - ambient) (1 + n . l) / 2`, in `[ambient, 1]`.
    pub fn shade(&self, n: &Vector3<f64>) -> f32 {
        let lambert = (0.5 * (1.0 + n.dot(&self.light_dir))).clamp(0.0, 1.0) as f32;
        self.ambient + (1.0 - self.ambient) * lambert
    }

    /// The first surface hit by the ray from `origin` along `dir` (any non-zero length; it is
    /// normalised, so [`Hit::t`] is Euclidean distance). `None` when the ray misses everything
    /// (only from outside the room) or when `origin`/`dir` are not finite or `dir` is zero.
    pub fn trace(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<Hit> {
        let len = dir.norm();
        if !(len > 0.0 && len.is_finite() && origin.iter().all(|v| v.is_finite())) {
            return None;
        }
        let d = dir / len;
        let o = origin;
        let mut best: Option<Candidate> = None;
        let mut consider = |t: f64, id: usize, face: Option<(usize, f64)>| {
            if t.is_finite() && best.is_none_or(|(bt, _, _)| t < bt) {
                best = Some((t, id, face));
            }
        };
        if let Some((t, axis, is_max)) = box_hit(o, &d, &self.room_min, &self.room_max) {
            let plane = if is_max {
                self.room_max[axis]
            } else {
                self.room_min[axis]
            };
            consider(t, room_face_id(axis, is_max), Some((axis, plane)));
        }
        for (k, obj) in self.objects.iter().enumerate() {
            match &obj.shape {
                Shape::Cuboid { min, max } => {
                    if let Some((t, axis, is_max)) = box_hit(o, &d, min, max) {
                        let plane = if is_max { max[axis] } else { min[axis] };
                        consider(t, ROOM_FACES + k, Some((axis, plane)));
                    }
                }
                Shape::Sphere { centre, radius } => {
                    if let Some(t) = sphere_hit(o, &d, centre, *radius) {
                        consider(t, ROOM_FACES + k, None);
                    }
                }
            }
        }
        let (t, surface_id, face) = best?;
        let mut point = o + t * d;
        let normal = match face {
            Some((axis, plane)) => {
                point[axis] = plane;
                let mut n = Vector3::zeros();
                n[axis] = if d[axis] > 0.0 { -1.0 } else { 1.0 };
                n
            }
            None => {
                let centre = match self.objects.get(surface_id - ROOM_FACES).map(|o| &o.shape) {
                    Some(Shape::Sphere { centre, .. }) => *centre,
                    _ => return None,
                };
                let n = unit_or_up(point - centre);
                if n.dot(&d) > 0.0 {
                    -n
                } else {
                    n
                }
            }
        };
        let albedo = self.texture(surface_id)?.eval(&point);
        let s = self.shade(&normal);
        Some(Hit {
            t,
            point,
            normal,
            albedo,
            colour: albedo.map(|c| (c * s).clamp(0.0, 1.0)),
            surface_id,
        })
    }

    /// Signed clearance of a point: the distance to the nearest surface when it lies inside
    /// the room and outside every object, negative (minus the penetration depth, roughly)
    /// otherwise. Used to check that cameras stay clear of the geometry.
    pub fn clearance(&self, p: &Vector3<f64>) -> f64 {
        let mut c = f64::INFINITY;
        for k in 0..3 {
            c = c.min(p[k] - self.room_min[k]).min(self.room_max[k] - p[k]);
        }
        for obj in &self.objects {
            let d = match &obj.shape {
                Shape::Cuboid { min, max } => {
                    let q = Vector3::from_fn(|k, _| (min[k] - p[k]).max(p[k] - max[k]));
                    let outside = q.map(|v| v.max(0.0)).norm();
                    outside + q.max().min(0.0)
                }
                Shape::Sphere { centre, radius } => (p - centre).norm() - radius,
            };
            c = c.min(d);
        }
        c
    }

    /// Render the image of `intr` seen from `c2w` (camera-to-world, OpenGL camera axes): one
    /// ray through each pixel centre, traced exactly. Rows are rendered in parallel (rayon).
    /// The rotation block of `c2w` is used as given (ray directions are normalised; z-depth
    /// assumes it is a rotation). Non-finite poses give an all-miss image; intrinsics with a
    /// non-positive size give an empty one.
    pub fn render(&self, c2w: &Matrix4<f64>, intr: &Intrinsics) -> Rendered {
        let w = usize::try_from(intr.width).unwrap_or(0);
        let h = usize::try_from(intr.height).unwrap_or(0);
        let mut out = Rendered {
            width: w,
            height: h,
            rgb: vec![0.0; w * h * 3],
            depth: vec![0.0; w * h],
            z_depth: vec![0.0; w * h],
        };
        if w == 0 || h == 0 {
            return out;
        }
        let rot: Matrix3<f64> = c2w.fixed_view::<3, 3>(0, 0).into_owned();
        let origin: Vector3<f64> = c2w.fixed_view::<3, 1>(0, 3).into_owned();
        out.rgb
            .par_chunks_mut(w * 3)
            .zip(out.depth.par_chunks_mut(w))
            .zip(out.z_depth.par_chunks_mut(w))
            .enumerate()
            .for_each(|(i, ((rgb_row, depth_row), z_row))| {
                let y = -((i as f64 + 0.5) - intr.cy) / intr.fy;
                for j in 0..w {
                    let x = ((j as f64 + 0.5) - intr.cx) / intr.fx;
                    let d_cam = Vector3::new(x, y, -1.0);
                    if let Some(hit) = self.trace(&origin, &(rot * d_cam)) {
                        rgb_row[3 * j..3 * j + 3].copy_from_slice(&hit.colour);
                        depth_row[j] = hit.t as f32;
                        z_row[j] = (hit.t / d_cam.norm()) as f32;
                    }
                }
            });
        out
    }

    /// Camera trajectories through the room (see the module documentation), deterministic
    /// from `opts.seed`. Frames' `image_path`s are relative to the dataset's root (where
    /// [`SyntheticDataset::write`] puts the colour images).
    pub fn generate(&self, opts: &TrajectoryOptions) -> Result<SyntheticDataset> {
        opts.validate()?;
        let intr = opts.intrinsics;
        let n_train = opts.train_sequences;
        let n_test = opts.test_sequences;
        let mut frames = SceneFrames::default();
        let mut train_sequences = Vec::with_capacity(n_train);
        let mut test_sequences = Vec::with_capacity(n_test);
        for k in 0..n_train + n_test {
            let seq = format!("seq-{:02}", k + 1);
            let is_train = k < n_train;
            let poses = if is_train {
                train_path(self, opts, k, n_train)
            } else {
                test_path(self, opts, k - n_train, n_test)
            };
            let list = if is_train {
                train_sequences.push(seq.clone());
                &mut frames.train
            } else {
                test_sequences.push(seq.clone());
                &mut frames.test
            };
            for (i, c2w) in poses.into_iter().enumerate() {
                let name = format!("{seq}/frame-{i:06}");
                list.push(Frame {
                    image_path: PathBuf::from(format!("{name}.color.png")),
                    name,
                    c2w,
                    intrinsics: intr,
                    distortion: None,
                    sequence: Some(seq.clone()),
                });
            }
        }
        Ok(SyntheticDataset {
            scene: self.clone(),
            options: opts.clone(),
            frames,
            train_sequences,
            test_sequences,
        })
    }

    /// Generate the dataset of `opts` and write it to `dir` in the 7-Scenes format (see the
    /// module documentation); returns its frames with `image_path`s under `dir`.
    pub fn write_dataset(&self, dir: &Path, opts: &TrajectoryOptions) -> Result<SceneFrames> {
        self.generate(opts)?.write(dir)
    }
}

impl Default for SyntheticScene {
    fn default() -> Self {
        Self::default_room()
    }
}

/// The default intrinsics of the synthetic dataset: 160 x 120 pixels, 60 degree horizontal
/// field of view (`fx = fy = 80 / tan 30 deg ~ 138.56`), principal point centred.
pub fn default_intrinsics() -> Intrinsics {
    let f = 80.0 / (30.0f64).to_radians().tan();
    Intrinsics {
        fx: f,
        fy: f,
        cx: 80.0,
        cy: 60.0,
        width: 160,
        height: 120,
    }
}

/// Intrinsics of a `width x height` image with square pixels, a centred principal point and a
/// horizontal field of view of `fov_x_deg` degrees (errors name `width`, `height`, `fov_x_deg`).
pub fn intrinsics_from_fov_deg(width: i64, height: i64, fov_x_deg: f64) -> Result<Intrinsics> {
    for (arg, v) in [("width", width), ("height", height)] {
        if v <= 0 {
            return Err(RenderError::value(
                arg,
                format!("expected >= 1 pixel, got {v}"),
            ));
        }
    }
    if !(fov_x_deg.is_finite() && fov_x_deg > 0.0 && fov_x_deg < 180.0) {
        return Err(RenderError::value(
            "fov_x_deg",
            format!("expected an angle in (0, 180) degrees, got {fov_x_deg}"),
        ));
    }
    Intrinsics::from_fov_x(width, height, fov_x_deg.to_radians())
}

mod trajectory;
mod writer;

pub use trajectory::TrajectoryOptions;
use trajectory::{test_path, train_path};
pub use writer::{pose_text, SyntheticDataset};

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    fn scene() -> SyntheticScene {
        SyntheticScene::default_room()
    }

    /// Camera at `eye` with rotation columns (right, up, back).
    fn camera(eye: Vector3<f64>, rot: Matrix3<f64>) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&rot);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&eye);
        m
    }

    fn odd_intrinsics() -> Intrinsics {
        // Odd size: the centre pixel (60, 80) has its centre exactly on the principal point.
        Intrinsics::new(140.0, 140.0, 80.5, 60.5, 161, 121).expect("intr")
    }

    #[test]
    fn rays_from_near_the_centre_hit_each_wall_in_closed_form() {
        let s = scene();
        let o = Vector3::new(0.1, 1.3, 0.1);
        // (direction, surface id, analytic point, analytic distance)
        let cases = [
            (
                Vector3::new(1.0, 0.0, 0.0),
                3,
                Vector3::new(2.0, 1.3, 0.1),
                1.9,
            ),
            (
                Vector3::new(-1.0, 0.0, 0.0),
                2,
                Vector3::new(-2.0, 1.3, 0.1),
                2.1,
            ),
            (
                Vector3::new(0.0, -1.0, 0.0),
                0,
                Vector3::new(0.1, 0.0, 0.1),
                1.3,
            ),
            (
                Vector3::new(0.0, 1.0, 0.0),
                1,
                Vector3::new(0.1, 2.5, 0.1),
                1.2,
            ),
            (
                Vector3::new(0.0, 0.0, -1.0),
                4,
                Vector3::new(0.1, 1.3, -1.5),
                1.6,
            ),
            (
                Vector3::new(0.0, 0.0, 1.0),
                5,
                Vector3::new(0.1, 1.3, 1.5),
                1.4,
            ),
        ];
        for (d, id, p, t) in cases {
            // A non-unit direction: t is still the Euclidean distance.
            let hit = s.trace(&o, &(3.0 * d)).expect("hit");
            assert_eq!(hit.surface_id, id, "{d:?}");
            assert_abs_diff_eq!(hit.t, t, epsilon = 1e-12);
            assert_abs_diff_eq!(hit.point, p, epsilon = 1e-12);
            assert_eq!(hit.normal, -d);
            let want = s.texture(id).expect("texture").eval(&p);
            assert_eq!(hit.albedo, want);
            let k = s.shade(&-d);
            assert_eq!(hit.colour, want.map(|c| (c * k).clamp(0.0, 1.0)));
        }
        assert_eq!(s.surface_name(3), Some("wall_east"));
        assert_eq!(s.surface_count(), 11);
    }

    #[test]
    fn texture_functions_have_their_documented_values() {
        let s = scene();
        // East wall checker, 0.3 m cells: cell sums decide the colour (6+0+0 even, 6+1+0 odd).
        let east = s.texture(3).expect("t");
        assert_eq!(east.eval(&Vector3::new(2.0, 0.1, 0.1)), [0.14, 0.28, 0.80]);
        assert_eq!(east.eval(&Vector3::new(2.0, 0.4, 0.1)), [0.96, 0.86, 0.22]);
        // Floor ramp: at x = -2 the factor is 0.7.
        let floor = s.texture(0).expect("t");
        let c = floor.eval(&Vector3::new(-2.0, 0.0, 0.25)); // -4 + 0 + 0 even -> a
        assert_abs_diff_eq!(
            c.as_slice(),
            [0.385f32, 0.252, 0.154].as_slice(),
            epsilon = 1e-6
        );
        // Ceiling rings, 0.25 m wide about (0.6, 2.5, -0.4): 0.3 m out is the second ring.
        let ceiling = s.texture(1).expect("t");
        assert_eq!(
            ceiling.eval(&Vector3::new(0.7, 2.5, -0.4)),
            [0.92, 0.92, 0.95]
        );
        assert_eq!(
            ceiling.eval(&Vector3::new(0.9, 2.5, -0.4)),
            [0.35, 0.42, 0.62]
        );
    }

    #[test]
    fn rays_hit_spheres_and_boxes_at_the_analytic_distance() {
        let s = scene();
        // Globe: centre (1.5, 1.1, -1.05), r 0.3; from (1.5, 1.1, 0) along -z.
        let hit = s
            .trace(&Vector3::new(1.5, 1.1, 0.0), &Vector3::new(0.0, 0.0, -1.0))
            .expect("hit");
        assert_eq!(s.surface_name(hit.surface_id), Some("globe"));
        assert_abs_diff_eq!(hit.t, 0.75, epsilon = 1e-12);
        assert_abs_diff_eq!(hit.normal, Vector3::new(0.0, 0.0, 1.0), epsilon = 1e-12);
        // Normal colours: n = +z -> (0.5, 0.5, 1).
        assert_abs_diff_eq!(
            hit.albedo.as_slice(),
            [0.5f32, 0.5, 1.0].as_slice(),
            epsilon = 1e-6
        );
        // Oblique ray from the room centre towards the ball's centre: t = |c - o| - r.
        let o = s.room_centre();
        let c = Vector3::new(-0.3, 0.35, 0.85);
        let hit = s.trace(&o, &(c - o)).expect("hit");
        assert_eq!(s.surface_name(hit.surface_id), Some("ball"));
        assert_abs_diff_eq!(hit.t, (c - o).norm() - 0.35, epsilon = 1e-12);
        assert_abs_diff_eq!((hit.point - c).norm(), 0.35, epsilon = 1e-12);
        // Crate top face from above, at a point outside the globe's footprint.
        let hit = s
            .trace(
                &Vector3::new(1.25, 2.0, -0.8),
                &Vector3::new(0.0, -1.0, 0.0),
            )
            .expect("hit");
        assert_eq!(s.surface_name(hit.surface_id), Some("crate"));
        assert_abs_diff_eq!(hit.t, 1.2, epsilon = 1e-12);
        assert_eq!(hit.point, Vector3::new(1.25, 0.8, -0.8));
        // Crate side face from the west.
        let hit = s
            .trace(&Vector3::new(0.0, 0.4, -1.0), &Vector3::new(1.0, 0.0, 0.0))
            .expect("hit");
        assert_eq!(s.surface_name(hit.surface_id), Some("crate"));
        assert_abs_diff_eq!(hit.t, 1.2, epsilon = 1e-12);
        assert_eq!(hit.normal, Vector3::new(-1.0, 0.0, 0.0));
    }

    #[test]
    fn outside_the_room_rays_can_miss_and_bad_rays_are_none() {
        let s = scene();
        let o = Vector3::new(0.0, 1.0, 10.0);
        assert!(s.trace(&o, &Vector3::new(0.0, 0.0, 1.0)).is_none());
        // Looking back in, the outside of the south wall is hit at 8.5 m.
        let hit = s.trace(&o, &Vector3::new(0.0, 0.0, -1.0)).expect("hit");
        assert_eq!(hit.surface_id, 5);
        assert_abs_diff_eq!(hit.t, 8.5, epsilon = 1e-12);
        assert!(s.trace(&o, &Vector3::zeros()).is_none());
        assert!(s
            .trace(&Vector3::new(f64::NAN, 0.0, 0.0), &Vector3::x())
            .is_none());
        // An all-miss image has zero colour and depth.
        let away = camera(o, Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, -1.0)));
        let img = s.render(&away, &odd_intrinsics());
        assert!(img.depth.iter().all(|&d| d == 0.0));
        assert!(img.rgb.iter().all(|&c| c == 0.0));
    }

    #[test]
    fn render_centre_pixel_depth_is_the_wall_distance_head_on() {
        let s = scene();
        let intr = odd_intrinsics();
        // At (0.1, 1.3, 0.1) looking along -z (identity rotation) at the north wall, 1.6 m away.
        let c2w = camera(Vector3::new(0.1, 1.3, 0.1), Matrix3::identity());
        let img = s.render(&c2w, &intr);
        assert_eq!((img.width, img.height), (161, 121));
        assert_eq!(img.rgb.len(), 161 * 121 * 3);
        let centre = 60 * 161 + 80;
        assert_abs_diff_eq!(img.depth[centre], 1.6, epsilon = 1e-6);
        assert_abs_diff_eq!(img.z_depth[centre], 1.6, epsilon = 1e-6);
        let hit = s
            .trace(&Vector3::new(0.1, 1.3, 0.1), &-Vector3::z())
            .expect("hit");
        assert_eq!(&img.rgb[3 * centre..3 * centre + 3], hit.colour.as_slice());
        // Off-centre pixels on the same wall: z-depth is 1.6, depth 1.6 |d_cam|.
        for (i, j) in [(50usize, 70usize), (70, 95)] {
            let d_cam = Vector3::new(
                (j as f64 + 0.5 - intr.cx) / intr.fx,
                -(i as f64 + 0.5 - intr.cy) / intr.fy,
                -1.0,
            );
            let k = i * 161 + j;
            assert_abs_diff_eq!(img.z_depth[k], 1.6, epsilon = 1e-5);
            assert_abs_diff_eq!(img.depth[k] as f64, 1.6 * d_cam.norm(), epsilon = 1e-5);
        }
        // Camera turned to face the east wall (its -z along world +x): 1.9 m.
        let rot = Matrix3::from_columns(&[Vector3::z(), Vector3::y(), -Vector3::x()]);
        let img = s.render(&camera(Vector3::new(0.1, 1.3, 0.1), rot), &intr);
        assert_abs_diff_eq!(img.depth[centre], 1.9, epsilon = 1e-6);
    }

    #[test]
    fn render_runs_at_the_default_size() {
        let s = scene();
        let intr = default_intrinsics();
        let c2w = camera(s.room_centre(), Matrix3::identity());
        let start = std::time::Instant::now();
        let img = s.render(&c2w, &intr);
        // Not asserted: printed for the note in the module documentation.
        println!("160x120 render: {:?}", start.elapsed());
        assert_eq!(img.rgb.len(), 160 * 120 * 3);
        assert!(img.rgb.iter().all(|c| (0.0..=1.0).contains(c)));
        assert!(img.depth.iter().all(|d| d.is_finite() && *d > 0.0));
        assert!(img.depth.iter().zip(&img.z_depth).all(|(d, z)| z <= d));
    }

    #[test]
    fn the_four_walls_look_different() {
        let s = scene();
        let intr = default_intrinsics();
        let eye = s.room_centre();
        let views: Vec<Vec<f32>> = [0.0f64, 90.0, 180.0, 270.0]
            .iter()
            .map(|deg| {
                let r = Rotation3::from_axis_angle(&Vector3::y_axis(), deg.to_radians());
                s.render(&camera(eye, *r.matrix()), &intr).rgb
            })
            .collect();
        for a in 0..4 {
            for b in a + 1..4 {
                let diff: f32 = views[a]
                    .iter()
                    .zip(&views[b])
                    .map(|(x, y)| (x - y).abs())
                    .sum::<f32>()
                    / views[a].len() as f32;
                assert!(diff > 0.1, "views {a} and {b} differ by only {diff}");
            }
        }
    }

    fn small_opts(seed: u64) -> TrajectoryOptions {
        TrajectoryOptions {
            seed,
            frames_per_sequence: 40,
            ..TrajectoryOptions::default()
        }
    }

    #[test]
    fn generation_is_deterministic_per_seed() {
        let s = scene();
        let a = s.generate(&small_opts(3)).expect("a");
        let b = s.generate(&small_opts(3)).expect("b");
        let c = s.generate(&small_opts(4)).expect("c");
        assert_eq!(a, b);
        assert_eq!(a.frames.train.len(), 3 * 40);
        assert_eq!(a.frames.test.len(), 40);
        for (x, y) in a.frames.train.iter().zip(&c.frames.train) {
            assert_eq!(x.name, y.name);
            assert!((x.c2w - y.c2w).abs().max() > 1e-6, "{}", x.name);
        }
        assert_eq!(a.train_sequences, vec!["seq-01", "seq-02", "seq-03"]);
        assert_eq!(a.test_sequences, vec!["seq-04"]);
        let f = &a.frames.test[7];
        assert_eq!(f.name, "seq-04/frame-000007");
        assert_eq!(f.image_path, PathBuf::from("seq-04/frame-000007.color.png"));
        assert_eq!(f.sequence.as_deref(), Some("seq-04"));
        assert_eq!(f.intrinsics, default_intrinsics());
        // The test split does not depend on how many training sequences there are.
        let more = s
            .generate(&TrajectoryOptions {
                train_sequences: 5,
                ..small_opts(3)
            })
            .expect("more");
        for (x, y) in a.frames.test.iter().zip(&more.frames.test) {
            assert_eq!(x.c2w, y.c2w);
        }
    }

    fn rot_deg(a: &Matrix4<f64>, b: &Matrix4<f64>) -> f64 {
        let ra = a.fixed_view::<3, 3>(0, 0);
        let rb = b.fixed_view::<3, 3>(0, 0);
        let c = (((ra.transpose() * rb).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
        c.acos().to_degrees()
    }

    fn trans_m(a: &Matrix4<f64>, b: &Matrix4<f64>) -> f64 {
        (a.fixed_view::<3, 1>(0, 3) - b.fixed_view::<3, 1>(0, 3)).norm()
    }

    #[test]
    fn poses_are_rigid_clear_of_the_geometry_and_smooth() {
        let s = scene();
        for seed in 0..6 {
            let opts = TrajectoryOptions {
                seed,
                jitter_m: if seed % 2 == 0 { 0.05 } else { 0.1 },
                jitter_deg: if seed % 2 == 0 { 3.0 } else { 10.0 },
                ..TrajectoryOptions::default()
            };
            let ds = s.generate(&opts).expect("ds");
            for f in ds.frames.train.iter().chain(&ds.frames.test) {
                crate::check_pose(Path::new(&f.name), None, &f.c2w).expect("rigid");
                let eye: Vector3<f64> = f.c2w.fixed_view::<3, 1>(0, 3).into_owned();
                let c = s.clearance(&eye);
                assert!(c >= 0.3, "{} is {c} m from a surface", f.name);
            }
            for list in [&ds.frames.train, &ds.frames.test] {
                for w in list.windows(2) {
                    if w[0].sequence == w[1].sequence {
                        assert!(trans_m(&w[0].c2w, &w[1].c2w) < 0.1, "{}", w[1].name);
                        assert!(rot_deg(&w[0].c2w, &w[1].c2w) < 10.0, "{}", w[1].name);
                    }
                }
            }
        }
        // The clearance helper itself.
        assert_abs_diff_eq!(
            s.clearance(&Vector3::new(0.0, 1.0, -0.5)),
            1.0,
            epsilon = 1e-12
        );
        assert!(s.clearance(&Vector3::new(1.5, 0.4, -1.0)) < 0.0); // inside the crate
        assert!(s.clearance(&Vector3::new(0.0, 1.0, 5.0)) < 0.0); // outside the room
    }

    #[test]
    fn the_test_trajectory_is_not_among_the_training_frames() {
        let s = scene();
        for seed in [0u64, 1, 3, 4, 7] {
            let ds = s
                .generate(&TrajectoryOptions {
                    seed,
                    ..TrajectoryOptions::default()
                })
                .expect("ds");
            let mut closest = f64::INFINITY;
            for t in &ds.frames.test {
                for r in &ds.frames.train {
                    // Distance in metres, with 10 degrees counted as 0.1 m.
                    let d = trans_m(&t.c2w, &r.c2w) + 0.01 * rot_deg(&t.c2w, &r.c2w);
                    closest = closest.min(d);
                }
            }
            assert!(
                closest > 0.02,
                "seed {seed}: a test frame is within {closest}"
            );
        }
    }

    #[test]
    fn bad_options_name_the_field() {
        let s = scene();
        let cases: [(TrajectoryOptions, &str); 6] = [
            (
                TrajectoryOptions {
                    train_sequences: 0,
                    ..Default::default()
                },
                "train_sequences:",
            ),
            (
                TrajectoryOptions {
                    test_sequences: 0,
                    ..Default::default()
                },
                "test_sequences:",
            ),
            (
                TrajectoryOptions {
                    frames_per_sequence: 0,
                    ..Default::default()
                },
                "frames_per_sequence:",
            ),
            (
                TrajectoryOptions {
                    jitter_m: 0.5,
                    ..Default::default()
                },
                "jitter_m:",
            ),
            (
                TrajectoryOptions {
                    jitter_deg: f64::NAN,
                    ..Default::default()
                },
                "jitter_deg:",
            ),
            (
                TrajectoryOptions {
                    intrinsics: Intrinsics {
                        width: 0,
                        ..default_intrinsics()
                    },
                    ..Default::default()
                },
                "width:",
            ),
        ];
        for (opts, prefix) in cases {
            let e = s.generate(&opts).expect_err(prefix);
            assert!(e.to_string().starts_with(prefix), "{e}");
        }
        let e = intrinsics_from_fov_deg(160, 120, 200.0).expect_err("fov");
        assert!(e.to_string().starts_with("fov_x_deg:"));
        let e = intrinsics_from_fov_deg(160, 0, 60.0).expect_err("height");
        assert!(e.to_string().starts_with("height:"));
        let i = intrinsics_from_fov_deg(160, 120, 60.0).expect("fov");
        assert_abs_diff_eq!(i.fx, default_intrinsics().fx, epsilon = 1e-9);
        assert_abs_diff_eq!(i.fx, 138.5640646055102, epsilon = 1e-9);
    }

    /// 7-Scenes pose file -> OpenCV c2w (a tiny parser independent of the loader).
    fn parse_pose(text: &str) -> Matrix4<f64> {
        let v: Vec<f64> = text
            .split_whitespace()
            .map(|t| t.parse().expect("number"))
            .collect();
        assert_eq!(v.len(), 16);
        Matrix4::from_row_slice(&v)
    }

    #[test]
    fn write_dataset_produces_the_7scenes_layout() {
        let s = scene();
        let tmp = tempfile::tempdir().expect("tmp");
        let dir = tmp.path().join("synthetic");
        let opts = TrajectoryOptions {
            seed: 5,
            train_sequences: 2,
            test_sequences: 1,
            frames_per_sequence: 4,
            intrinsics: Intrinsics::new(40.0, 40.0, 24.0, 16.0, 48, 32).expect("intr"),
            ..Default::default()
        };
        let frames = s.write_dataset(&dir, &opts).expect("write");
        let ds = s.generate(&opts).expect("ds");
        assert_eq!(frames, ds.rooted(&dir));
        assert_eq!(frames.train.len(), 8);
        assert_eq!(frames.test.len(), 4);
        let read = |p: &str| std::fs::read_to_string(dir.join(p)).expect(p);
        assert_eq!(read("TrainSplit.txt"), "sequence1\nsequence2\n");
        assert_eq!(read("TestSplit.txt"), "sequence3\n");
        let meta: serde_json::Value = serde_json::from_str(&read("scene.json")).expect("json");
        assert_eq!(meta["fx"], 40.0);
        assert_eq!(meta["cx"], 24.0);
        assert_eq!(meta["width"], 48);
        assert_eq!(meta["height"], 32);
        // Exactly the expected files.
        let mut names: Vec<String> = Vec::new();
        for seq in ["seq-01", "seq-02", "seq-03"] {
            for e in std::fs::read_dir(dir.join(seq)).expect("seq dir") {
                let e = e.expect("entry");
                names.push(format!("{seq}/{}", e.file_name().to_string_lossy()));
            }
        }
        names.sort();
        let mut want: Vec<String> = Vec::new();
        for seq in ["seq-01", "seq-02", "seq-03"] {
            for i in 0..4 {
                for kind in ["color.png", "depth.png", "pose.txt"] {
                    want.push(format!("{seq}/frame-{i:06}.{kind}"));
                }
            }
        }
        want.sort();
        assert_eq!(names, want);
        for f in frames.train.iter().chain(&frames.test) {
            assert!(f.image_path.is_file(), "{}", f.image_path.display());
            let pose_path = dir.join(format!("{}.pose.txt", f.name));
            let cv = parse_pose(&std::fs::read_to_string(&pose_path).expect("pose"));
            let gl = opengl_to_opencv_host(&cv);
            assert!((gl - f.c2w).abs().max() < 1e-11, "{}", f.name);
            // OpenCV axes: the camera looks along +z of its frame, OpenGL's -z.
            let z_cv: Vector3<f64> = cv.fixed_view::<3, 1>(0, 2).into_owned();
            let z_gl: Vector3<f64> = f.c2w.fixed_view::<3, 1>(0, 2).into_owned();
            assert_abs_diff_eq!(z_cv, -z_gl, epsilon = 1e-11);
        }
        // Colour and depth images decode back to the rendered frame.
        let f = &frames.test[2];
        let img = s.render(&f.c2w, &f.intrinsics);
        let colour = image::open(&f.image_path).expect("png").into_rgb8();
        assert_eq!(colour.dimensions(), (48, 32));
        for (a, b) in colour.as_raw().iter().zip(&img.rgb) {
            assert!((f32::from(*a) / 255.0 - b).abs() <= 0.5 / 255.0 + 1e-6);
        }
        let depth_path = dir.join(format!("{}.depth.png", f.name));
        let depth = image::open(&depth_path).expect("png");
        let depth = depth.as_luma16().expect("16-bit grey");
        for (mm, z) in depth.as_raw().iter().zip(&img.z_depth) {
            assert!((f64::from(*mm) - f64::from(*z) * 1000.0).abs() <= 0.5 + 1e-3);
        }
    }

    #[test]
    fn depth_millimetres_and_split_names() {
        use super::writer::{depth_mm, split_name};
        assert_eq!(depth_mm(1.2344), 1234);
        assert_eq!(depth_mm(0.0), DEPTH_INVALID);
        assert_eq!(depth_mm(100.0), DEPTH_INVALID);
        assert_eq!(split_name("seq-01"), "sequence1");
        assert_eq!(split_name("seq-12"), "sequence12");
    }
}
