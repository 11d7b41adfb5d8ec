//! Automatic world set-up for the NeRF: re-centre on the average training pose, scale so that
//! the cameras and the scene fit the sampling bounds, and derive near/far.
//!
//! **NeRF world** = `scale * inverse(average_pose) * dataset world`: a pose `T` (c2w, OpenGL
//! axes, dataset units) becomes `to_nerf(T)` with rotation `A_R^T R` and translation
//! `scale * A_R^T (t - A_t)`, where `A` is the average training pose. Rotations are unchanged
//! up to the fixed change of axes, so rotation errors are identical in both worlds and
//! translation errors scale by `scale`; [`WorldSetup::to_dataset`] maps predictions back, so
//! metrics are always reported in the dataset's own units (metres for 7-Scenes and Cambridge).
//!
//! **Scale**: the scene radius (with sparse points, the larger of the farthest camera and the
//! 99th percentile of point distances from the average centre; without, twice the farthest
//! camera, since the content lies beyond the cameras) maps to 1.
//! **Near/far** (NeRF units): with points, 0.9x the 1st and 1.1x the 99th percentile of the
//! points' depths in the training cameras; without, 0.05 and 2.5 (the unit scene sphere seen
//! from anywhere inside it).
//!
//! The set-up is stored next to the dataset as `pmrs_world.json` ([`WORLD_FILE`]); an explicit
//! file overrides it. A stored file made for another number of training frames is recomputed.

use crate::Frame;
use nalgebra::{Matrix3, Matrix4, Vector3};
use pm_render::error::{RenderError, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// File name of the stored set-up, next to the dataset.
pub const WORLD_FILE: &str = "pmrs_world.json";

/// The mapping between dataset units and the NeRF's world, with sampling bounds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldSetup {
    /// The average training pose `A` (c2w, OpenGL axes, dataset units), row-major 4x4.
    pub average_c2w: [[f64; 4]; 4],
    /// NeRF units per dataset unit.
    pub scale: f64,
    /// Near bound of the samples along unit rays, NeRF units.
    pub near: f64,
    /// Far bound, NeRF units.
    pub far: f64,
    /// Number of training frames it was computed from (0 for a hand-written file).
    #[serde(default)]
    pub n_train: usize,
    /// Fingerprint of the training frames it was computed from ([`fingerprint`]: their names,
    /// poses and intrinsics); a stored file is reused only when it matches (absent in
    /// hand-written files and in those written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
}

/// A 64-bit FNV-1a fingerprint (hex) of the training frames [`WorldSetup::compute`] reads:
/// every frame's name, pose and intrinsics, bit for bit. The scene points are left out: they
/// come from the same dataset files, and a loader that skips them (pm-eval) must still find
/// the stored set-up.
pub fn fingerprint(train: &[Frame]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    eat(&(train.len() as u64).to_le_bytes());
    for f in train {
        eat(f.name.as_bytes());
        eat(&[0]);
        for v in f.c2w.iter() {
            eat(&v.to_bits().to_le_bytes());
        }
        let k = &f.intrinsics;
        for v in [k.fx, k.fy, k.cx, k.cy] {
            eat(&v.to_bits().to_le_bytes());
        }
        eat(&k.width.to_le_bytes());
        eat(&k.height.to_le_bytes());
    }
    format!("{h:016x}")
}

fn to_rows(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    let mut r = [[0.0; 4]; 4];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    r
}

/// The average of camera poses: mean centre; forward = mean of the camera z axes, up = mean of
/// the y axes, orthonormalised (falls back to the world axis least aligned with forward when
/// the mean up is parallel to it).
pub fn average_pose(poses: &[Matrix4<f64>]) -> Result<Matrix4<f64>> {
    if poses.is_empty() {
        return Err(RenderError::value("poses", "expected at least one pose"));
    }
    let n = poses.len() as f64;
    let centre: Vector3<f64> = poses
        .iter()
        .map(|p| p.fixed_view::<3, 1>(0, 3).into_owned())
        .sum::<Vector3<f64>>()
        / n;
    let z_mean: Vector3<f64> = poses
        .iter()
        .map(|p| p.fixed_view::<3, 1>(0, 2).into_owned())
        .sum();
    let y_mean: Vector3<f64> = poses
        .iter()
        .map(|p| p.fixed_view::<3, 1>(0, 1).into_owned())
        .sum();
    let z = if z_mean.norm() > 1e-9 {
        z_mean.normalize()
    } else {
        Vector3::z()
    };
    let mut up = y_mean;
    if up.cross(&z).norm() < 1e-6 * up.norm().max(1.0) {
        let candidates = [Vector3::x(), Vector3::y(), Vector3::z()];
        up = candidates
            .into_iter()
            .min_by(|a, b| a.dot(&z).abs().total_cmp(&b.dot(&z).abs()))
            .unwrap_or_else(Vector3::y);
    }
    let x = up.cross(&z).normalize();
    let y = z.cross(&x);
    let rot = Matrix3::from_columns(&[x, y, z]);
    let mut out = Matrix4::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&rot);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&centre);
    Ok(out)
}

/// A camera this many times farther from the cameras' median position than the median
/// camera is (and farther than [`OUTLIER_MIN_DISTANCE`]) is taken for a corrupt pose.
pub const OUTLIER_FACTOR: f64 = 1e3;

/// Distances below this (dataset units) never count as outliers, so that a tight cluster of
/// cameras with one a little apart is accepted.
pub const OUTLIER_MIN_DISTANCE: f64 = 1e-6;

/// Reject a training camera far outside the others (a corrupt pose would otherwise set the
/// scene's scale and collapse every other camera to a point), naming the frame.
fn check_outliers(train: &[Frame]) -> Result<()> {
    if train.len() < 3 {
        return Ok(());
    }
    let median_of = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let centre = Vector3::from_fn(|i, _| median_of(train.iter().map(|f| f.c2w[(i, 3)]).collect()));
    let dist: Vec<f64> = train
        .iter()
        .map(|f| (f.c2w.fixed_view::<3, 1>(0, 3) - centre).norm())
        .collect();
    let typical = median_of(dist.clone());
    let (far, &d) = dist
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .expect("non-empty");
    if !d.is_finite() || (typical > 0.0 && d > OUTLIER_MIN_DISTANCE && d > OUTLIER_FACTOR * typical)
    {
        return Err(RenderError::value(
            "train",
            format!(
                "training frame {} ({}) lies {d:e} units from the cameras' median position, \
                 {OUTLIER_FACTOR}x more than the median camera ({typical:e}): a corrupt pose? \
                 (remove the frame or fix its pose)",
                far, train[far].name
            ),
        ));
    }
    Ok(())
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

impl WorldSetup {
    /// Compute the set-up from the training frames (and sparse points, dataset units).
    pub fn compute(train: &[Frame], points: Option<&[Vector3<f64>]>) -> Result<Self> {
        let poses: Vec<Matrix4<f64>> = train.iter().map(|f| f.c2w).collect();
        check_outliers(train)?;
        let avg = average_pose(&poses)?;
        let centre = avg.fixed_view::<3, 1>(0, 3).into_owned();
        let cam_radius = poses
            .iter()
            .map(|p| (p.fixed_view::<3, 1>(0, 3) - centre).norm())
            .fold(0.0, f64::max);
        let pts: Vec<Vector3<f64>> = points
            .unwrap_or(&[])
            .iter()
            .copied()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .collect();
        let radius = if pts.is_empty() {
            2.0 * cam_radius
        } else {
            let mut d: Vec<f64> = pts.iter().map(|p| (p - centre).norm()).collect();
            d.sort_by(f64::total_cmp);
            cam_radius.max(percentile(&d, 0.99))
        };
        if !(radius.is_finite() && radius > 1e-9) {
            return Err(RenderError::value(
                "train",
                "the training cameras do not spread (all at one point) and no scene points are given",
            ));
        }
        let scale = 1.0 / radius;
        let (near, far) = if pts.is_empty() {
            (0.05, 2.5)
        } else {
            let mut depths = Vec::new();
            for p in &poses {
                let r = p.fixed_view::<3, 3>(0, 0);
                let t = p.fixed_view::<3, 1>(0, 3);
                for x in &pts {
                    let z = -(r.transpose() * (x - t))[2]; // OpenGL: in front means -z
                    if z > 0.0 {
                        depths.push(z * scale);
                    }
                }
            }
            if depths.is_empty() {
                (0.05, 2.5)
            } else {
                depths.sort_by(f64::total_cmp);
                (
                    (0.9 * percentile(&depths, 0.01)).max(0.01),
                    1.1 * percentile(&depths, 0.99),
                )
            }
        };
        Ok(Self {
            average_c2w: to_rows(&avg),
            scale,
            near,
            far,
            n_train: train.len(),
            key: Some(fingerprint(train)),
        })
    }

    /// The average pose as a matrix.
    pub fn average(&self) -> Matrix4<f64> {
        Matrix4::from_fn(|i, j| self.average_c2w[i][j])
    }

    /// Dataset pose -> NeRF world pose.
    pub fn to_nerf(&self, c2w: &Matrix4<f64>) -> Matrix4<f64> {
        let a = self.average();
        let ar = a.fixed_view::<3, 3>(0, 0).into_owned();
        let at = a.fixed_view::<3, 1>(0, 3).into_owned();
        let mut out = Matrix4::identity();
        out.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(ar.transpose() * c2w.fixed_view::<3, 3>(0, 0)));
        let t = ar.transpose() * (c2w.fixed_view::<3, 1>(0, 3) - at) * self.scale;
        out.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        out
    }

    /// NeRF world pose -> dataset pose (the inverse of [`WorldSetup::to_nerf`]).
    pub fn to_dataset(&self, c2w: &Matrix4<f64>) -> Matrix4<f64> {
        let a = self.average();
        let ar = a.fixed_view::<3, 3>(0, 0).into_owned();
        let at = a.fixed_view::<3, 1>(0, 3).into_owned();
        let mut out = Matrix4::identity();
        out.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(ar * c2w.fixed_view::<3, 3>(0, 0)));
        let t = ar * c2w.fixed_view::<3, 1>(0, 3) / self.scale + at;
        out.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        out
    }

    /// Read a set-up file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = crate::text::read(path)?;
        let setup: Self = serde_json::from_str(&text).map_err(|e| {
            RenderError::dataset(path, Some(e.line()), format!("invalid world set-up: {e}"))
        })?;
        if !(setup.scale.is_finite() && setup.scale > 0.0) {
            return Err(RenderError::dataset(
                path,
                None,
                format!("scale must be > 0, got {}", setup.scale),
            ));
        }
        if !(setup.near >= 0.0 && setup.far > setup.near) {
            return Err(RenderError::dataset(
                path,
                None,
                format!(
                    "expected 0 <= near < far, got {} and {}",
                    setup.near, setup.far
                ),
            ));
        }
        let a = setup.average();
        crate::check_pose(path, None, &a)?;
        Ok(setup)
    }

    /// Write atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)
            .map_err(|e| RenderError::dataset(path, None, format!("cannot serialise: {e}")))?;
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, text).map_err(|e| RenderError::io(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| RenderError::io(path, e))
    }

    /// The set-up for a dataset at `root`: `explicit` if given; else the stored
    /// [`WORLD_FILE`] when it was made from the same training frames (its
    /// [`fingerprint`] matches: a pose, intrinsics or frame changed since is noticed); else
    /// computed and stored
    /// (best effort: a read-only dataset folder is fine). Returns the set-up and the file it was
    /// read from or written to, if any.
    pub fn resolve(
        root: &Path,
        train: &[Frame],
        points: Option<&[Vector3<f64>]>,
        explicit: Option<&Path>,
    ) -> Result<(Self, Option<PathBuf>)> {
        if let Some(p) = explicit {
            return Ok((Self::load(p)?, Some(p.to_path_buf())));
        }
        let stored = root.join(WORLD_FILE);
        if stored.is_file() {
            let s = Self::load(&stored)?;
            if s.n_train == train.len() && s.key.as_deref() == Some(&fingerprint(train)) {
                return Ok((s, Some(stored)));
            }
        }
        let s = Self::compute(train, points)?;
        let written = s.save(&stored).is_ok().then_some(stored);
        Ok((s, written))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pm_render::camera::Intrinsics;
    use pm_render::metrics;

    fn frame(c2w: Matrix4<f64>) -> Frame {
        Frame {
            name: "f".into(),
            image_path: PathBuf::from("f.png"),
            c2w,
            intrinsics: Intrinsics::new(10.0, 10.0, 5.0, 5.0, 10, 10).expect("k"),
            distortion: None,
            sequence: None,
        }
    }

    fn pose(angle: f64, t: [f64; 3]) -> Matrix4<f64> {
        let r = nalgebra::Rotation3::from_euler_angles(0.1 * angle, angle, 0.3);
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::from(t));
        m
    }

    fn as34(m: &Matrix4<f64>) -> metrics::HostPose {
        m.fixed_view::<3, 4>(0, 0).into_owned()
    }

    #[test]
    fn the_stored_setup_is_reused_only_for_the_same_inputs() {
        let dir = tempfile::tempdir().expect("tmp");
        let train: Vec<Frame> = (0..6)
            .map(|i| frame(pose(0.3 * i as f64, [i as f64, 0.5, -0.2 * i as f64])))
            .collect();
        let (a, file) = WorldSetup::resolve(dir.path(), &train, None, None).expect("a");
        assert!(file.is_some() && a.key.is_some());
        let (b, _) = WorldSetup::resolve(dir.path(), &train, None, None).expect("b");
        assert_eq!(a, b);
        // Every pose shifted by 100 units (the same frame count): recomputed, not reused.
        let moved: Vec<Frame> = train
            .iter()
            .map(|f| {
                let mut g = f.c2w;
                g[(0, 3)] += 100.0;
                frame(g)
            })
            .collect();
        let (c, _) = WorldSetup::resolve(dir.path(), &moved, None, None).expect("c");
        assert_ne!(c.key, a.key);
        assert!((c.average_c2w[0][3] - a.average_c2w[0][3] - 100.0).abs() < 1e-9);
        // Intrinsics count too; a file without a key (hand-written, older) is recomputed.
        let mut k = train.clone();
        k[0].intrinsics = Intrinsics::new(11.0, 10.0, 5.0, 5.0, 10, 10).expect("k");
        assert_ne!(fingerprint(&k), fingerprint(&train));
        let old = WorldSetup {
            key: None,
            ..a.clone()
        };
        old.save(&dir.path().join(WORLD_FILE)).expect("save");
        let (d, _) = WorldSetup::resolve(dir.path(), &train, None, None).expect("d");
        assert_eq!(d, a);
    }

    #[test]
    fn a_corrupt_camera_far_outside_the_others_is_named() {
        let mut train: Vec<Frame> = (0..10)
            .map(|i| frame(pose(i as f64 * 0.6, [i as f64, 1.0, 0.5])))
            .collect();
        WorldSetup::compute(&train, None).expect("spread cameras");
        for far in [1e200, 1e5, f64::INFINITY] {
            train[7].c2w[(0, 3)] = far;
            let msg = WorldSetup::compute(&train, None)
                .expect_err("outlier")
                .to_string();
            assert!(msg.contains("training frame 7"), "{far}: {msg}");
            assert!(msg.contains("corrupt pose"), "{far}: {msg}");
        }
        // 100x farther than the median camera is a wide capture, not an error.
        train[7].c2w[(0, 3)] = 300.0;
        WorldSetup::compute(&train, None).expect("wide capture");
    }

    #[test]
    fn round_trip_keeps_errors_in_dataset_units() {
        let train: Vec<Frame> = (0..10)
            .map(|i| {
                frame(pose(
                    i as f64 * 0.6,
                    [10.0 + i as f64, -3.0, 2.0 * (i as f64).sin()],
                ))
            })
            .collect();
        let setup = WorldSetup::compute(&train, None).expect("setup");
        // Cameras fit the unit sphere (half of it, content beyond them).
        for f in &train {
            let t = setup.to_nerf(&f.c2w).fixed_view::<3, 1>(0, 3).norm();
            assert!(t <= 0.5 + 1e-9, "{t}");
        }
        let gt: Vec<Matrix4<f64>> = (0..5)
            .map(|i| pose(i as f64, [11.0, -2.0, i as f64]))
            .collect();
        let pred: Vec<Matrix4<f64>> = (0..5)
            .map(|i| pose(i as f64 + 0.05, [11.2, -2.1, i as f64 + 0.3]))
            .collect();
        let direct = metrics::pose_errors(
            &pred.iter().map(as34).collect::<Vec<_>>(),
            &gt.iter().map(as34).collect::<Vec<_>>(),
        )
        .expect("errors");
        // Predict in the NeRF world, map back, evaluate in dataset units.
        let back: Vec<_> = pred
            .iter()
            .map(|p| as34(&setup.to_dataset(&setup.to_nerf(p))))
            .collect();
        let round =
            metrics::pose_errors(&back, &gt.iter().map(as34).collect::<Vec<_>>()).expect("errors");
        for (a, b) in direct.t_err_m.iter().zip(&round.t_err_m) {
            approx::assert_abs_diff_eq!(a, b, epsilon = 1e-9);
        }
        // In NeRF units translation errors scale by `scale`, rotation errors are unchanged.
        let nerf = metrics::pose_errors(
            &pred
                .iter()
                .map(|p| as34(&setup.to_nerf(p)))
                .collect::<Vec<_>>(),
            &gt.iter()
                .map(|p| as34(&setup.to_nerf(p)))
                .collect::<Vec<_>>(),
        )
        .expect("errors");
        for i in 0..5 {
            approx::assert_relative_eq!(
                nerf.t_err_m[i],
                direct.t_err_m[i] * setup.scale,
                max_relative = 1e-9
            );
            approx::assert_abs_diff_eq!(nerf.r_err_deg[i], direct.r_err_deg[i], epsilon = 1e-7);
        }
    }

    #[test]
    fn near_far_from_points_and_storage() {
        // Cameras on a ring looking at the origin (OpenGL: -z towards the origin).
        let train: Vec<Frame> = (0..8)
            .map(|i| {
                let a = i as f64 * std::f64::consts::TAU / 8.0;
                let c = Vector3::new(4.0 * a.cos(), 0.0, 4.0 * a.sin());
                let z = c.normalize();
                let x = Vector3::y().cross(&z).normalize();
                let y = z.cross(&x);
                let mut m = Matrix4::identity();
                m.fixed_view_mut::<3, 3>(0, 0)
                    .copy_from(&Matrix3::from_columns(&[x, y, z]));
                m.fixed_view_mut::<3, 1>(0, 3).copy_from(&c);
                frame(m)
            })
            .collect();
        let pts: Vec<Vector3<f64>> = (0..100)
            .map(|i| Vector3::new((i as f64 * 0.37).sin(), (i as f64 * 0.11).cos(), 0.0))
            .collect();
        let s = WorldSetup::compute(&train, Some(&pts)).expect("setup");
        assert!(s.near > 0.0 && s.far > s.near);
        // Points lie within ~1.42 of the origin, cameras 4 away: depths in [2.58, 5.42] dataset
        // units, the origin at depth 4; near/far are 0.9x / 1.1x of the 1st / 99th percentiles.
        let (lo, hi) = (0.9 * 2.58 * s.scale, 0.9 * 4.0 * s.scale);
        assert!(s.near >= lo && s.near <= hi, "{s:?}");
        assert!(
            s.far >= 1.1 * 4.0 * s.scale && s.far <= 1.1 * 5.42 * s.scale,
            "{s:?}"
        );
        let dir = tempfile::tempdir().expect("tmp");
        let (a, written) =
            WorldSetup::resolve(dir.path(), &train, Some(&pts), None).expect("resolve");
        assert_eq!(
            written.as_deref(),
            Some(dir.path().join(WORLD_FILE).as_path())
        );
        let (b, _) = WorldSetup::resolve(dir.path(), &train, None, None).expect("reuse");
        assert_eq!(a, b); // read back, not recomputed without points
        let mut hand = a.clone();
        hand.scale = 0.5;
        let file = dir.path().join("mine.json");
        hand.save(&file).expect("save");
        let (c, _) = WorldSetup::resolve(dir.path(), &train, None, Some(&file)).expect("explicit");
        assert_eq!(c.scale, 0.5);
        std::fs::write(&file, "{\"scale\": -1}").expect("w");
        assert!(WorldSetup::load(&file).is_err());
        assert!(WorldSetup::compute(&[frame(Matrix4::identity())], None).is_err());
    }
}
