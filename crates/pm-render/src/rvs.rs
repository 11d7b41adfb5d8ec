//! Random view synthesis (RVS): seeded random perturbation of camera poses, used by DFNet and
//! PoseMap to render extra training views around the training cameras.
//!
//! # Convention
//!
//! For a camera-to-world pose `[R | t]` (camera centre `t`) and per-axis bounds `b_rot`
//! (degrees) and `b_t` (metres), one perturbation draws
//!
//! ```text
//! alpha ~ U(-b_rot_x, b_rot_x), beta ~ U(-b_rot_y, b_rot_y), gamma ~ U(-b_rot_z, b_rot_z)
//! delta_i ~ U(-b_t_i, b_t_i)                    (i = x, y, z)
//! R_delta = Rz(gamma) * Ry(beta) * Rx(alpha)     (nalgebra's Rotation3::from_euler_angles)
//! R' = R * R_delta                              (rotation about the camera's own axes)
//! t' = t + delta                                (translation along the WORLD axes)
//! t' = clamp(t', box_min - margin, box_max + margin)    (optional)
//! ```
//!
//! Right-multiplying by `R_delta` rotates the camera about its own centre and its own x, y, z
//! axes (OpenGL camera axes: x right, y up, looking along -z): in camera coordinates the
//! delta rotates first about x by `alpha`, then about (the fixed) y by `beta`, then about z by
//! `gamma`. A pure rotation perturbation leaves the camera centre where it is. The angle of
//! `R_delta` is at most `|alpha| + |beta| + |gamma|`; note that it can slightly exceed
//! `sqrt(3) * max(b_rot)` (which holds only to first order): with 10 degree bounds on every
//! axis it reaches about 17.8 degrees against `sqrt(3) * 10 = 17.3`.
//!
//! The paper's bounds are 0.2 m / 10 deg indoors ([`RvsBounds::INDOOR`]) and
//! 3 m / 7.5 deg outdoors ([`RvsBounds::OUTDOOR`]).
//!
//! # Randomness
//!
//! One [`ChaCha8Rng`] seeded with `ChaCha8Rng::seed_from_u64(seed)` (platform-independent).
//! For pose `0, 1, ...` in order it draws six `u = rng.gen::<f64>()` in `[0, 1)`: `alpha`,
//! `beta`, `gamma`, `delta_x`, `delta_y`, `delta_z`, each `b * (2u - 1)`. So the same seed
//! gives the same output, the first `n` perturbations do not depend on the batch size, and
//! the tensor and host versions agree. Clamping draws nothing.

use crate::check;
use crate::error::{RenderError, Result};
use crate::metrics::positions_from_tensor;
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Kind, Tensor};

/// Per-axis bounds of the perturbation: `U(-b, b)` on each axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RvsBounds {
    /// Translation bounds in metres along the world x, y, z axes (each `>= 0`).
    pub trans_m: [f64; 3],
    /// Rotation bounds in degrees about the camera's x, y, z axes (each in `[0, 180]`).
    pub rot_deg: [f64; 3],
}

impl RvsBounds {
    /// The paper's indoor bounds (7-Scenes): 0.2 m and 10 deg on every axis.
    pub const INDOOR: Self = Self {
        trans_m: [0.2; 3],
        rot_deg: [10.0; 3],
    };
    /// The paper's outdoor bounds (Cambridge Landmarks): 3 m and 7.5 deg on every axis.
    pub const OUTDOOR: Self = Self {
        trans_m: [3.0; 3],
        rot_deg: [7.5; 3],
    };

    /// Bounds from one value for all axes or three per-axis values each (errors name
    /// `trans_m` / `rot_deg`: another count, negative, NaN/inf, a rotation above 180 deg).
    pub fn new(trans_m: &[f64], rot_deg: &[f64]) -> Result<Self> {
        let b = Self {
            trans_m: three("trans_m", trans_m)?,
            rot_deg: three("rot_deg", rot_deg)?,
        };
        b.validate()?;
        Ok(b)
    }

    /// The same bounds on every axis.
    pub fn uniform(trans_m: f64, rot_deg: f64) -> Result<Self> {
        Self::new(&[trans_m], &[rot_deg])
    }

    /// Check every bound (see [`RvsBounds::new`]).
    pub fn validate(&self) -> Result<()> {
        for (arg, vals, max) in [
            ("trans_m", self.trans_m, f64::INFINITY),
            ("rot_deg", self.rot_deg, 180.0),
        ] {
            for (axis, v) in ["x", "y", "z"].iter().zip(vals) {
                if !(v.is_finite() && (0.0..=max).contains(&v)) {
                    let range = if max.is_finite() {
                        format!("in [0, {max}]")
                    } else {
                        "finite and >= 0".to_owned()
                    };
                    return Err(RenderError::value(
                        arg,
                        format!("expected bounds {range}, got {v} for axis {axis}"),
                    ));
                }
            }
        }
        Ok(())
    }
}

fn three(arg: &str, v: &[f64]) -> Result<[f64; 3]> {
    match v {
        [a] => Ok([*a; 3]),
        [a, b, c] => Ok([*a, *b, *c]),
        _ => Err(RenderError::value(
            arg,
            format!(
                "expected one value for all axes or 3 per-axis values, got {}",
                v.len()
            ),
        )),
    }
}

/// An axis-aligned box of allowed camera positions (world frame, metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionBox {
    /// Lower corner.
    pub min_m: Vector3<f64>,
    /// Upper corner.
    pub max_m: Vector3<f64>,
}

impl PositionBox {
    /// A box from its corners (finite, `min_m <= max_m` on every axis).
    pub fn new(min_m: Vector3<f64>, max_m: Vector3<f64>) -> Result<Self> {
        let b = Self { min_m, max_m };
        b.validate()?;
        Ok(b)
    }

    /// The bounding box of `positions` grown by `margin_m >= 0` on every side. Errors name
    /// `clamp_positions` (empty, NaN/inf) or `margin_m` (negative, NaN/inf).
    pub fn around(positions: &[Vector3<f64>], margin_m: f64) -> Result<Self> {
        if !(margin_m.is_finite() && margin_m >= 0.0) {
            return Err(RenderError::value(
                "margin_m",
                format!("expected a finite margin >= 0, got {margin_m}"),
            ));
        }
        let Some(first) = positions.first() else {
            return Err(RenderError::Shape {
                arg: "clamp_positions".into(),
                expected: "a non-empty list of positions [N, 3]".into(),
                got: vec![0, 3],
            });
        };
        if let Some(i) = positions
            .iter()
            .position(|p| !p.iter().all(|x| x.is_finite()))
        {
            return Err(RenderError::value(
                "clamp_positions",
                format!("position {i} contains NaN or inf"),
            ));
        }
        let (mut lo, mut hi) = (*first, *first);
        for p in positions {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let m = Vector3::repeat(margin_m);
        Self::new(lo - m, hi + m)
    }

    /// [`PositionBox::around`] the positions `[N, 3]` or the centres of the `c2w` poses
    /// (`[N, 3, 4]`, `[N, 4, 4]`, `[N, 12]`) in `positions` (named `clamp_positions`).
    pub fn from_tensor(positions: &Tensor, margin_m: f64) -> Result<Self> {
        Self::around(
            &positions_from_tensor("clamp_positions", positions)?,
            margin_m,
        )
    }

    fn validate(&self) -> Result<()> {
        let ok = self
            .min_m
            .iter()
            .chain(self.max_m.iter())
            .all(|x| x.is_finite())
            && self
                .min_m
                .iter()
                .zip(self.max_m.iter())
                .all(|(a, b)| a <= b);
        if ok {
            Ok(())
        } else {
            Err(RenderError::value(
                "clamp",
                format!(
                    "expected a finite box with min <= max, got min {:?}, max {:?}",
                    self.min_m.as_slice(),
                    self.max_m.as_slice()
                ),
            ))
        }
    }

    /// Whether `p` lies in the box (boundary included).
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        (0..3).all(|i| self.min_m[i] <= p[i] && p[i] <= self.max_m[i])
    }

    /// `p` clamped into the box, axis by axis.
    pub fn clamp(&self, p: &Vector3<f64>) -> Vector3<f64> {
        p.sup(&self.min_m).inf(&self.max_m)
    }
}

/// Options of the perturbation functions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RvsOptions {
    /// Per-axis bounds.
    pub bounds: RvsBounds,
    /// Seed of the random stream (see the module docs).
    pub seed: u64,
    /// Clamp the perturbed camera centres into this box.
    pub clamp: Option<PositionBox>,
}

impl RvsOptions {
    fn validate(&self) -> Result<()> {
        self.bounds.validate()?;
        if let Some(b) = &self.clamp {
            b.validate()?;
        }
        Ok(())
    }
}

/// One drawn perturbation (before clamping).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Perturbation {
    /// `(alpha, beta, gamma)`: angles in radians about the camera's x, y, z axes.
    pub angles_rad: Vector3<f64>,
    /// Translation in metres along the world x, y, z axes.
    pub delta_t_m: Vector3<f64>,
}

impl Perturbation {
    /// `R_delta = Rz(gamma) * Ry(beta) * Rx(alpha)`.
    pub fn rotation(&self) -> Rotation3<f64> {
        Rotation3::from_euler_angles(self.angles_rad.x, self.angles_rad.y, self.angles_rad.z)
    }
}

/// The first `n` perturbations of the stream of `seed` (see the module docs). The bounds are
/// used as given; validate them with [`RvsBounds::validate`] first.
pub fn draw_perturbations(n: usize, bounds: &RvsBounds, seed: u64) -> Vec<Perturbation> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut sym = |b: f64| b * (2.0 * rng.gen::<f64>() - 1.0);
    (0..n)
        .map(|_| {
            let angles_rad = Vector3::new(
                sym(bounds.rot_deg[0].to_radians()),
                sym(bounds.rot_deg[1].to_radians()),
                sym(bounds.rot_deg[2].to_radians()),
            );
            let delta_t_m = Vector3::new(
                sym(bounds.trans_m[0]),
                sym(bounds.trans_m[1]),
                sym(bounds.trans_m[2]),
            );
            Perturbation {
                angles_rad,
                delta_t_m,
            }
        })
        .collect()
}

fn new_centre(t: &Vector3<f64>, p: &Perturbation, clamp: &Option<PositionBox>) -> Vector3<f64> {
    let moved = t + p.delta_t_m;
    match clamp {
        Some(b) => b.clamp(&moved),
        None => moved,
    }
}

fn non_empty_list(n: usize) -> Result<()> {
    if n == 0 {
        return Err(RenderError::Shape {
            arg: "c2w".into(),
            expected: "a non-empty list of poses".into(),
            got: vec![0],
        });
    }
    Ok(())
}

/// Perturb host `c2w` poses (see the module docs). Errors: empty or non-finite `c2w`, bad
/// bounds (`trans_m`, `rot_deg`) or box (`clamp`).
pub fn perturb_isometries(
    c2w: &[Isometry3<f64>],
    opts: &RvsOptions,
) -> Result<Vec<Isometry3<f64>>> {
    opts.validate()?;
    non_empty_list(c2w.len())?;
    if let Some(i) = c2w.iter().position(|p| {
        !(p.translation.vector.iter().all(|x| x.is_finite())
            && p.rotation.coords.iter().all(|x| x.is_finite()))
    }) {
        return Err(RenderError::value(
            "c2w",
            format!("pose {i} contains NaN or inf"),
        ));
    }
    let draws = draw_perturbations(c2w.len(), &opts.bounds, opts.seed);
    Ok(c2w
        .iter()
        .zip(&draws)
        .map(|(pose, d)| {
            let rotation = pose.rotation * UnitQuaternion::from_rotation_matrix(&d.rotation());
            let t = new_centre(&pose.translation.vector, d, &opts.clamp);
            Isometry3::from_parts(Translation3::from(t), rotation)
        })
        .collect())
}

/// Perturb host `c2w` 4x4 matrices `[R | t; 0 0 0 1]` (the last row is kept as given).
/// Errors as [`perturb_isometries`].
pub fn perturb_matrices(c2w: &[Matrix4<f64>], opts: &RvsOptions) -> Result<Vec<Matrix4<f64>>> {
    opts.validate()?;
    non_empty_list(c2w.len())?;
    if let Some(i) = c2w.iter().position(|p| !p.iter().all(|x| x.is_finite())) {
        return Err(RenderError::value(
            "c2w",
            format!("pose {i} contains NaN or inf"),
        ));
    }
    let draws = draw_perturbations(c2w.len(), &opts.bounds, opts.seed);
    Ok(c2w
        .iter()
        .zip(&draws)
        .map(|(pose, d)| {
            let r: Matrix3<f64> = pose.fixed_view::<3, 3>(0, 0).into_owned();
            let t: Vector3<f64> = pose.fixed_view::<3, 1>(0, 3).into_owned();
            let mut out = *pose;
            out.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&(r * d.rotation().matrix()));
            out.fixed_view_mut::<3, 1>(0, 3)
                .copy_from(&new_centre(&t, d, &opts.clamp));
            out
        })
        .collect())
}

/// Perturb a batch of `c2w` poses `[B, 3, 4]` or `[B, 4, 4]` (any floating dtype, any device;
/// the result has the same shape, dtype and device; a 4x4 last row is kept as given).
/// float64 input is computed in float64, every other dtype in float32. Differentiable with
/// respect to `c2w`. Same perturbations as [`perturb_matrices`] for the same options.
///
/// Errors name the argument: `c2w` (shape, empty batch, dtype, NaN/inf), `trans_m` /
/// `rot_deg` (bounds), `clamp` (box).
pub fn perturb_poses(c2w: &Tensor, opts: &RvsOptions) -> Result<Tensor> {
    opts.validate()?;
    let size = c2w.size();
    if !matches!(size.as_slice(), [_, 3, 4] | [_, 4, 4]) {
        return Err(RenderError::Shape {
            arg: "c2w".into(),
            expected: "a tensor of poses of shape [B, 3, 4] or [B, 4, 4]".into(),
            got: size,
        });
    }
    check::non_empty("c2w", &size, "[B, 3, 4] or [B, 4, 4]")?;
    let kind = check::floating("c2w", c2w)?;
    let work_kind = if kind == Kind::Double {
        Kind::Double
    } else {
        Kind::Float
    };
    let device = c2w.device();
    let x = c2w.f_to_kind(work_kind)?;
    check::finite("c2w", &x, None)?;

    let b = size[0];
    let n = usize::try_from(b).map_err(|_| RenderError::Shape {
        arg: "c2w".into(),
        expected: "a non-negative batch size".into(),
        got: size.clone(),
    })?;
    let draws = draw_perturbations(n, &opts.bounds, opts.seed);
    let mut rot_rows = Vec::with_capacity(9 * n);
    let mut deltas = Vec::with_capacity(3 * n);
    for d in &draws {
        // Row-major: nalgebra stores column-major, so read the transpose's storage.
        rot_rows.extend_from_slice(d.rotation().matrix().transpose().as_slice());
        deltas.extend_from_slice(d.delta_t_m.as_slice());
    }
    let r_delta = Tensor::f_from_slice(&rot_rows)?
        .f_view([b, 3, 3])?
        .f_to_kind(work_kind)?
        .f_to_device(device)?;
    let delta = Tensor::f_from_slice(&deltas)?
        .f_view([b, 3])?
        .f_to_kind(work_kind)?
        .f_to_device(device)?;

    let r = x.f_narrow(1, 0, 3)?.f_narrow(2, 0, 3)?;
    let t = x.f_narrow(1, 0, 3)?.f_select(2, 3)?;
    let r_new = r.f_matmul(&r_delta)?;
    let mut t_new = t.f_add(&delta)?;
    if let Some(bx) = &opts.clamp {
        let lo = Tensor::f_from_slice(bx.min_m.as_slice())?
            .f_to_kind(work_kind)?
            .f_to_device(device)?;
        let hi = Tensor::f_from_slice(bx.max_m.as_slice())?
            .f_to_kind(work_kind)?
            .f_to_device(device)?;
        t_new = t_new.f_maximum(&lo)?.f_minimum(&hi)?;
    }
    let mut out = Tensor::f_cat(&[r_new, t_new.f_unsqueeze(2)?], 2)?;
    if size[1] == 4 {
        out = Tensor::f_cat(&[out, x.f_narrow(1, 3, 1)?], 1)?;
    }
    Ok(out.f_to_kind(kind)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::rotation_angle_rad;
    use approx::assert_abs_diff_eq;
    use proptest::prelude::*;
    use rand::Rng;
    use tch::Device;

    fn poses(n: usize, seed: u64) -> Vec<Matrix4<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let axis = Vector3::from_fn(|_, _| rng.gen::<f64>() * 4.0 - 2.0);
                let t = Vector3::from_fn(|_, _| rng.gen::<f64>() * 10.0 - 5.0);
                Isometry3::new(t, axis).to_homogeneous()
            })
            .collect()
    }

    fn opts(trans_m: [f64; 3], rot_deg: [f64; 3], seed: u64) -> RvsOptions {
        RvsOptions {
            bounds: RvsBounds::new(&trans_m, &rot_deg).expect("bounds"),
            seed,
            clamp: None,
        }
    }

    fn to_tensor(m: &[Matrix4<f64>]) -> Tensor {
        let rows: Vec<f64> = m
            .iter()
            .flat_map(|p| p.transpose().as_slice().to_vec())
            .collect();
        Tensor::from_slice(&rows).view([m.len() as i64, 4, 4])
    }

    fn from_tensor(t: &Tensor) -> Vec<Matrix4<f64>> {
        let n = t.size()[0];
        let flat: Vec<f64> = Vec::try_from(t.to_kind(Kind::Double).reshape([-1])).expect("vec");
        (0..n as usize)
            .map(|i| Matrix4::from_row_slice(&flat[16 * i..16 * (i + 1)]))
            .collect()
    }

    /// Check every sample: the delta of each pose lies within the bounds, and the relative
    /// rotation equals the drawn one.
    fn check_within(before: &[Matrix4<f64>], after: &[Matrix4<f64>], o: &RvsOptions) {
        let draws = draw_perturbations(before.len(), &o.bounds, o.seed);
        for ((a, b), d) in before.iter().zip(after).zip(&draws) {
            for i in 0..3 {
                assert!(d.angles_rad[i].abs() <= o.bounds.rot_deg[i].to_radians());
                assert!(d.delta_t_m[i].abs() <= o.bounds.trans_m[i]);
                let moved = b[(i, 3)] - a[(i, 3)];
                assert!(moved.abs() <= o.bounds.trans_m[i] + 1e-12, "{moved}");
            }
            let ra: Matrix3<f64> = a.fixed_view::<3, 3>(0, 0).into_owned();
            let rb: Matrix3<f64> = b.fixed_view::<3, 3>(0, 0).into_owned();
            let rel = ra.transpose() * rb;
            assert!((rel - d.rotation().matrix()).amax() < 1e-12);
            let angle = rotation_angle_rad(&rel);
            assert!(angle <= d.angles_rad.abs().sum() + 1e-12, "{angle}");
            let sum_bounds: f64 = o.bounds.rot_deg.iter().map(|x| x.to_radians()).sum();
            assert!(angle <= sum_bounds + 1e-12);
        }
    }

    #[test]
    fn every_sample_respects_the_bounds() {
        let before = poses(200, 1);
        let o = opts([0.2, 0.0, 3.0], [10.0, 2.5, 0.0], 42);
        let after = perturb_matrices(&before, &o).expect("perturb");
        check_within(&before, &after, &o);
        // A zero bound leaves that axis exactly alone.
        let draws = draw_perturbations(200, &o.bounds, 42);
        assert!(draws
            .iter()
            .all(|d| d.delta_t_m.y == 0.0 && d.angles_rad.z == 0.0));
        // The samples fill the range (not all tiny).
        let max_x = draws
            .iter()
            .map(|d| d.delta_t_m.x.abs())
            .fold(0.0, f64::max);
        assert!(max_x > 0.18, "{max_x}");
    }

    #[test]
    fn pure_rotation_keeps_the_camera_centre() {
        let before = poses(50, 2);
        let o = opts([0.0; 3], [10.0; 3], 3);
        let after = perturb_matrices(&before, &o).expect("perturb");
        for (a, b) in before.iter().zip(&after) {
            assert_eq!(a.column(3), b.column(3));
            let ra: Matrix3<f64> = a.fixed_view::<3, 3>(0, 0).into_owned();
            let rb: Matrix3<f64> = b.fixed_view::<3, 3>(0, 0).into_owned();
            assert!(rotation_angle_rad(&(ra.transpose() * rb)) > 0.0);
            // Still a rotation.
            assert!((rb.transpose() * rb - Matrix3::identity()).amax() < 1e-12);
        }
        let isos: Vec<Isometry3<f64>> = before
            .iter()
            .map(|m| {
                let r = Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
                Isometry3::from_parts(
                    Translation3::from(m.fixed_view::<3, 1>(0, 3).into_owned()),
                    UnitQuaternion::from_rotation_matrix(&r),
                )
            })
            .collect();
        let out = perturb_isometries(&isos, &o).expect("perturb");
        for ((a, b), m) in isos.iter().zip(&out).zip(&after) {
            assert_eq!(a.translation, b.translation);
            assert!((b.to_homogeneous() - m).amax() < 1e-12);
        }
    }

    #[test]
    fn rotation_is_about_the_camera_axes() {
        // Only alpha (about the camera x axis): R' = R Rx(alpha), so the camera's x axis
        // (first column of R) is unchanged.
        let before = poses(20, 4);
        let o = opts([0.0; 3], [30.0, 0.0, 0.0], 5);
        let after = perturb_matrices(&before, &o).expect("perturb");
        for (a, b) in before.iter().zip(&after) {
            assert!((a.column(0) - b.column(0)).amax() < 1e-12);
        }
        // The composition order: Rz(gamma) Ry(beta) Rx(alpha).
        let d = draw_perturbations(1, &RvsBounds::uniform(1.0, 20.0).expect("b"), 9)[0];
        let (x, y, z) = (Vector3::x_axis(), Vector3::y_axis(), Vector3::z_axis());
        let want = Rotation3::from_axis_angle(&z, d.angles_rad.z)
            * Rotation3::from_axis_angle(&y, d.angles_rad.y)
            * Rotation3::from_axis_angle(&x, d.angles_rad.x);
        assert!((d.rotation().matrix() - want.matrix()).amax() < 1e-12);
    }

    #[test]
    fn same_seed_same_output() {
        let before = poses(30, 6);
        let o = RvsOptions {
            bounds: RvsBounds::INDOOR,
            seed: 11,
            clamp: None,
        };
        let a = perturb_matrices(&before, &o).expect("a");
        let b = perturb_matrices(&before, &o).expect("b");
        assert_eq!(a, b);
        let c = perturb_matrices(&before, &RvsOptions { seed: 12, ..o }).expect("c");
        assert_ne!(a, c);
        // Prefix property: the first poses do not depend on the batch size.
        let short = perturb_matrices(&before[..7], &o).expect("short");
        assert_eq!(&a[..7], &short[..]);
        // Pinned values guard the documented stream (ChaCha8, six f64 draws per pose).
        let d = draw_perturbations(2, &RvsBounds::uniform(1.0, 90.0).expect("b"), 0);
        let again = draw_perturbations(2, &RvsBounds::uniform(1.0, 90.0).expect("b"), 0);
        assert_eq!(d, again);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let u: Vec<f64> = (0..12).map(|_| rng.gen::<f64>()).collect();
        assert_eq!(d[0].angles_rad.x, 90f64.to_radians() * (2.0 * u[0] - 1.0));
        assert_eq!(d[0].delta_t_m.z, 2.0 * u[5] - 1.0);
        assert_eq!(d[1].angles_rad.x, 90f64.to_radians() * (2.0 * u[6] - 1.0));
    }

    #[test]
    fn clamp_keeps_positions_in_the_box() {
        let before = poses(100, 7);
        let train: Vec<Vector3<f64>> = before
            .iter()
            .map(|m| m.fixed_view::<3, 1>(0, 3).into_owned())
            .collect();
        let bx = PositionBox::around(&train, 0.5).expect("box");
        let o = RvsOptions {
            bounds: RvsBounds::uniform(20.0, 5.0).expect("b"),
            seed: 1,
            clamp: Some(bx),
        };
        let after = perturb_matrices(&before, &o).expect("perturb");
        let draws = draw_perturbations(before.len(), &o.bounds, o.seed);
        let mut clamped = 0;
        for ((a, b), d) in before.iter().zip(&after).zip(&draws) {
            let c: Vector3<f64> = b.fixed_view::<3, 1>(0, 3).into_owned();
            assert!(bx.contains(&c), "{c:?}");
            let unclamped = a.fixed_view::<3, 1>(0, 3) + d.delta_t_m;
            if c != unclamped {
                clamped += 1;
                assert!(!bx.contains(&unclamped));
            }
        }
        assert!(clamped > 0);
        // The tensor path clamps the same way.
        let t = perturb_poses(&to_tensor(&before), &o).expect("tensor");
        for (m, h) in from_tensor(&t).iter().zip(&after) {
            assert!((m - h).amax() < 1e-12);
        }
        let bx2 = PositionBox::from_tensor(&to_tensor(&before), 0.5).expect("box");
        assert!((bx2.min_m - bx.min_m).amax() < 1e-12);
    }

    #[test]
    fn tensor_matches_host_and_keeps_shape_dtype_device() {
        let before = poses(16, 8);
        let o = opts([0.3, 0.2, 0.1], [5.0, 10.0, 15.0], 99);
        let host = perturb_matrices(&before, &o).expect("host");
        let t44 = to_tensor(&before);
        let out = perturb_poses(&t44, &o).expect("tensor");
        assert_eq!(out.size(), vec![16, 4, 4]);
        assert_eq!(out.kind(), Kind::Double);
        assert_eq!(out.device(), Device::Cpu);
        for (m, h) in from_tensor(&out).iter().zip(&host) {
            assert!((m - h).amax() < 1e-12);
        }
        let t34 = t44.narrow(1, 0, 3).to_kind(Kind::Float);
        let out = perturb_poses(&t34, &o).expect("tensor");
        assert_eq!(out.size(), vec![16, 3, 4]);
        assert_eq!(out.kind(), Kind::Float);
        let got = perturb_poses(&t44, &o).expect("tensor").narrow(1, 0, 3);
        let diff = (out.to_kind(Kind::Double) - got)
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 1e-5, "{diff}");
        let half = perturb_poses(&t34.to_kind(Kind::Half), &o).expect("half");
        assert_eq!(half.kind(), Kind::Half);
    }

    #[test]
    fn bad_input_names_the_argument() {
        for (t, r, arg) in [
            (vec![-0.1], vec![1.0], "trans_m"),
            (vec![f64::NAN], vec![1.0], "trans_m"),
            (vec![0.1, 0.2], vec![1.0], "trans_m"),
            (vec![0.1], vec![1.0, f64::INFINITY, 1.0], "rot_deg"),
            (vec![0.1], vec![-1.0], "rot_deg"),
            (vec![0.1], vec![181.0], "rot_deg"),
            (vec![0.1], vec![], "rot_deg"),
        ] {
            let err = RvsBounds::new(&t, &r).expect_err("bad bounds");
            assert!(err.to_string().starts_with(&format!("{arg}:")), "{err}");
        }
        let o = RvsOptions {
            bounds: RvsBounds::INDOOR,
            seed: 0,
            clamp: None,
        };
        let f64s = (Kind::Double, Device::Cpu);
        for (t, arg) in [
            (Tensor::ones([2, 3, 3], f64s), "c2w"),
            (Tensor::ones([2, 12], f64s), "c2w"),
            (Tensor::ones([0, 3, 4], f64s), "c2w"),
            (Tensor::ones([2, 3, 4], (Kind::Int64, Device::Cpu)), "c2w"),
            (Tensor::full([2, 3, 4], f64::NAN, f64s), "c2w"),
        ] {
            let err = perturb_poses(&t, &o).expect_err("bad c2w");
            assert!(err.to_string().starts_with(&format!("{arg}:")), "{err}");
        }
        let bad = RvsOptions {
            bounds: RvsBounds {
                trans_m: [0.1, -1.0, 0.1],
                rot_deg: [1.0; 3],
            },
            ..o
        };
        let err = perturb_matrices(&poses(1, 0), &bad).expect_err("bad bounds");
        assert!(err.to_string().starts_with("trans_m:"), "{err}");
        let err = perturb_matrices(&[], &o).expect_err("empty");
        assert!(err.to_string().starts_with("c2w:"), "{err}");
        let pts = [Vector3::zeros()];
        let err = PositionBox::around(&pts, -1.0).expect_err("margin");
        assert!(err.to_string().starts_with("margin_m:"), "{err}");
        let err = PositionBox::around(&[], 0.0).expect_err("no positions");
        assert!(err.to_string().starts_with("clamp_positions:"), "{err}");
        let err = PositionBox::new(Vector3::repeat(1.0), Vector3::zeros()).expect_err("box");
        assert!(err.to_string().starts_with("clamp:"), "{err}");
    }

    proptest! {
        #[test]
        fn bounds_hold_for_any_bounds_and_seed(
            tb in proptest::array::uniform3(0.0f64..5.0),
            rb in proptest::array::uniform3(0.0f64..180.0),
            seed in any::<u64>(),
        ) {
            let before = poses(8, seed ^ 0x5eed);
            let o = opts(tb, rb, seed);
            let after = perturb_matrices(&before, &o).expect("perturb");
            check_within(&before, &after, &o);
        }

        #[test]
        fn rotation_only_never_moves_the_centre(
            rb in proptest::array::uniform3(0.0f64..180.0),
            seed in any::<u64>(),
        ) {
            let before = poses(4, seed);
            let after = perturb_matrices(&before, &opts([0.0; 3], rb, seed)).expect("perturb");
            for (a, b) in before.iter().zip(&after) {
                prop_assert_eq!(a.column(3), b.column(3));
            }
        }
    }

    #[test]
    fn small_bounds_stay_within_sqrt3_to_first_order() {
        // The angle of Rz Ry Rx is sqrt(3) * b to first order in b (see the module docs).
        let b_deg = 1e-3;
        let o = opts([0.0; 3], [b_deg; 3], 13);
        let before = poses(200, 13);
        let after = perturb_matrices(&before, &o).expect("perturb");
        for (a, b) in before.iter().zip(&after) {
            let ra: Matrix3<f64> = a.fixed_view::<3, 3>(0, 0).into_owned();
            let rb: Matrix3<f64> = b.fixed_view::<3, 3>(0, 0).into_owned();
            let angle = rotation_angle_rad(&(ra.transpose() * rb)).to_degrees();
            assert!(angle <= 3f64.sqrt() * b_deg * (1.0 + 1e-4), "{angle}");
        }
        assert_abs_diff_eq!(RvsBounds::OUTDOOR.trans_m[2], 3.0);
    }
}
