//! Pose metrics of camera localization, on the host in `f64` (nalgebra).
//!
//! # Errors of one pose
//!
//! Poses are camera-to-world (`c2w`) `[R | t]`, so the camera centre is `t`.
//!
//! - **Translation error** `t_err_m`: the Euclidean distance between the predicted and the true
//!   camera centres, in metres (scene units).
//! - **Rotation error** `r_err_deg`: the angle of the relative rotation `R_pred R_gt^T`, in
//!   degrees, in `[0, 180]`. It is computed as
//!   `atan2(|vee(R - R^T)| / 2, (trace(R) - 1) / 2)`, which stays accurate near 0 and near
//!   180 degrees (unlike `acos((trace(R) - 1) / 2)`, which loses half the digits there).
//!
//! Both rotations are first projected onto SO(3) (the nearest rotation in the Frobenius norm,
//! by SVD with a determinant correction): regressed rotations (APR output) are not exactly
//! orthonormal. A ground-truth rotation whose determinant is not positive is rejected.
//!
//! # Summary
//!
//! [`summarize`] gives the median and mean of both errors and the recall (the fraction of
//! poses whose translation error **and** rotation error are both within a threshold) at
//! [`DEFAULT_THRESHOLDS`] (5 cm / 5 deg, 2 cm / 2 deg, 10 cm / 5 deg) and at any further
//! thresholds given. A median of an even count is the mean of the two middle values.
//!
//! # Outlier analysis (PoseMap, Sec. 4)
//!
//! [`outlier_analysis`] clusters the training camera positions with k-means ([`kmeans`]:
//! k-means++ initialisation from a seeded [`ChaCha8Rng`], then Lloyd iterations; deterministic
//! and platform-independent for a given seed), measures for each test pose the distance of its
//! true camera centre to the nearest cluster centre, and averages the errors of the `top_k`
//! test poses farthest from the clusters (all of them when there are fewer).
//!
//! # Tensors
//!
//! [`poses_from_tensor`], [`positions_from_tensor`], [`pose_errors_tensor`] and
//! [`PoseErrors::from_tensors`] copy tch tensors (any floating dtype, any device) to the host;
//! [`PoseErrors::to_tensors`] hands the errors back as `float64` CPU tensors.

use crate::check;
use crate::error::{RenderError, Result};
use nalgebra::{Matrix3, Matrix3x4, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

/// A host pose `[R | t]` (3x4, row-major when flattened), camera-to-world unless named `w2c`.
pub type HostPose = Matrix3x4<f64>;

/// A recall threshold: a pose counts when `t_err_m <= t_m` and `r_err_deg <= r_deg`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Threshold {
    /// Translation threshold in metres.
    pub t_m: f64,
    /// Rotation threshold in degrees.
    pub r_deg: f64,
}

/// The thresholds every [`summarize`] reports: 5 cm / 5 deg, 2 cm / 2 deg, 10 cm / 5 deg.
pub const DEFAULT_THRESHOLDS: [Threshold; 3] = [
    Threshold {
        t_m: 0.05,
        r_deg: 5.0,
    },
    Threshold {
        t_m: 0.02,
        r_deg: 2.0,
    },
    Threshold {
        t_m: 0.10,
        r_deg: 5.0,
    },
];

impl Threshold {
    /// A threshold; both values must be finite and positive (errors name `thresholds`).
    pub fn new(t_m: f64, r_deg: f64) -> Result<Self> {
        let th = Self { t_m, r_deg };
        th.validate("thresholds")?;
        Ok(th)
    }

    fn validate(&self, arg: &str) -> Result<()> {
        for (what, v) in [("translation", self.t_m), ("rotation", self.r_deg)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(RenderError::value(
                    arg,
                    format!("expected positive finite thresholds, got {what} threshold {v}"),
                ));
            }
        }
        Ok(())
    }

    /// The name of this threshold in reports, e.g. `"5cm_5deg"`, `"2.5cm_0.5deg"`.
    pub fn key(&self) -> String {
        format!(
            "{}cm_{}deg",
            short_number(self.t_m * 100.0),
            short_number(self.r_deg)
        )
    }
}

/// A number with at most 6 decimals and no trailing zeros: 5 -> "5", 2.50 -> "2.5".
fn short_number(x: f64) -> String {
    let s = format!("{x:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_owned()
    } else {
        s.to_owned()
    }
}

/// Per-pose errors of a batch, index `i` for pose `i`.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseErrors {
    /// Translation errors in metres (distance between camera centres).
    pub t_err_m: Vec<f64>,
    /// Rotation errors in degrees, in `[0, 180]`.
    pub r_err_deg: Vec<f64>,
}

impl PoseErrors {
    /// Validated errors: non-empty, of one length, finite and non-negative.
    pub fn new(t_err_m: Vec<f64>, r_err_deg: Vec<f64>) -> Result<Self> {
        let e = Self { t_err_m, r_err_deg };
        e.validate()?;
        Ok(e)
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.t_err_m.len()
    }

    /// Whether there are no poses (never true for validated errors).
    pub fn is_empty(&self) -> bool {
        self.t_err_m.is_empty()
    }

    fn validate(&self) -> Result<()> {
        if self.t_err_m.is_empty() {
            return Err(RenderError::Shape {
                arg: "t_err_m".into(),
                expected: "a non-empty list of errors [N]".into(),
                got: vec![0],
            });
        }
        if self.r_err_deg.len() != self.t_err_m.len() {
            return Err(RenderError::Shape {
                arg: "r_err_deg".into(),
                expected: format!("{} errors (the length of t_err_m)", self.t_err_m.len()),
                got: vec![len_i64(self.r_err_deg.len())],
            });
        }
        for (arg, xs) in [("t_err_m", &self.t_err_m), ("r_err_deg", &self.r_err_deg)] {
            if let Some((i, x)) = xs
                .iter()
                .enumerate()
                .find(|(_, x)| !(x.is_finite() && **x >= 0.0))
            {
                return Err(RenderError::value(
                    arg,
                    format!("expected finite non-negative errors, got {x} at index {i}"),
                ));
            }
        }
        Ok(())
    }

    /// Errors from two 1-d tensors `[N]` (any floating dtype, any device; copied to the host).
    pub fn from_tensors(t_err_m: &Tensor, r_err_deg: &Tensor) -> Result<Self> {
        let t = vector_from_tensor("t_err_m", t_err_m)?;
        let r = vector_from_tensor("r_err_deg", r_err_deg)?;
        Self::new(t, r)
    }

    /// The errors as `float64` CPU tensors `(t_err_m [N], r_err_deg [N])`.
    pub fn to_tensors(&self) -> Result<(Tensor, Tensor)> {
        Ok((
            Tensor::f_from_slice(&self.t_err_m)?,
            Tensor::f_from_slice(&self.r_err_deg)?,
        ))
    }
}

fn len_i64(n: usize) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

/// Rotation angle in radians, in `[0, pi]`, of a rotation matrix (assumed orthonormal):
/// `atan2(|vee(R - R^T)| / 2, (trace(R) - 1) / 2)`, accurate near 0 and pi.
pub fn rotation_angle_rad(r: &Matrix3<f64>) -> f64 {
    let v = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    );
    let sin = 0.5 * v.norm();
    let cos = 0.5 * (r.trace() - 1.0);
    sin.atan2(cos)
}

/// Rotation angle in degrees, in `[0, 180]`; see [`rotation_angle_rad`].
pub fn rotation_angle_deg(r: &Matrix3<f64>) -> f64 {
    rotation_angle_rad(r).to_degrees()
}

/// Angle in degrees of `R_pred R_gt^T` after projecting both onto SO(3) (see the module docs).
///
/// Errors: non-finite entries (`r_pred`, `r_gt`), a ground truth with `det <= 0` (`r_gt`).
pub fn rotation_error_deg(r_pred: &Matrix3<f64>, r_gt: &Matrix3<f64>) -> Result<f64> {
    let p = project_checked("r_pred", r_pred, false)?;
    let g = project_checked("r_gt", r_gt, true)?;
    Ok(rotation_angle_deg(&(p * g.transpose())))
}

fn project_checked(arg: &str, r: &Matrix3<f64>, require_rotation: bool) -> Result<Matrix3<f64>> {
    if !r.iter().all(|x| x.is_finite()) {
        return Err(RenderError::value(arg, "contains NaN or inf"));
    }
    if require_rotation {
        let det = r.determinant();
        if det.is_nan() || det <= 0.0 {
            return Err(RenderError::value(
                arg,
                format!("rotation part has det(R) = {det} <= 0, not a rotation"),
            ));
        }
    }
    crate::se3::host::project_to_so3(r)
        .map_err(|_| RenderError::value(arg, "the SVD of the rotation part did not converge"))
}

/// Distance in metres between two camera centres.
pub fn translation_error_m(c_pred: &Vector3<f64>, c_gt: &Vector3<f64>) -> f64 {
    (c_pred - c_gt).norm()
}

/// Per-pose translation and rotation errors of `pred` against `gt` (both `c2w`).
///
/// Errors name the argument: empty `pred`, `gt` of another length, NaN/inf in either, a
/// ground-truth rotation with `det(R) <= 0`.
pub fn pose_errors(pred: &[HostPose], gt: &[HostPose]) -> Result<PoseErrors> {
    check_pose_list("pred", pred, None)?;
    check_pose_list("gt", gt, Some(("pred", pred.len())))?;
    let mut t_err_m = Vec::with_capacity(pred.len());
    let mut r_err_deg = Vec::with_capacity(pred.len());
    for (i, (p, g)) in pred.iter().zip(gt).enumerate() {
        let rp: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into_owned();
        let rg: Matrix3<f64> = g.fixed_view::<3, 3>(0, 0).into_owned();
        let rp = project_checked("pred", &rp, false).map_err(|e| at_pose(e, i))?;
        let rg = project_checked("gt", &rg, true).map_err(|e| at_pose(e, i))?;
        r_err_deg.push(rotation_angle_deg(&(rp * rg.transpose())));
        t_err_m.push(translation_error_m(
            &p.column(3).into_owned(),
            &g.column(3).into_owned(),
        ));
    }
    Ok(PoseErrors { t_err_m, r_err_deg })
}

/// Prefix the message of a `Value` error with the pose index.
fn at_pose(e: RenderError, i: usize) -> RenderError {
    match e {
        RenderError::Value { arg, message } => RenderError::Value {
            arg,
            message: format!("pose {i}: {message}"),
        },
        other => other,
    }
}

fn check_pose_list(arg: &str, poses: &[HostPose], like: Option<(&str, usize)>) -> Result<()> {
    match like {
        None if poses.is_empty() => {
            return Err(RenderError::Shape {
                arg: arg.into(),
                expected: "a non-empty list of poses".into(),
                got: vec![0],
            })
        }
        Some((ref_arg, n)) if poses.len() != n => {
            return Err(RenderError::Shape {
                arg: arg.into(),
                expected: format!("{n} poses (the number of poses in {ref_arg})"),
                got: vec![len_i64(poses.len())],
            })
        }
        _ => {}
    }
    if let Some(i) = poses.iter().position(|p| !p.iter().all(|x| x.is_finite())) {
        return Err(RenderError::value(
            arg,
            format!("pose {i} contains NaN or inf"),
        ));
    }
    Ok(())
}

/// [`pose_errors`] of two pose tensors (see [`poses_from_tensor`] for the layouts; the two may
/// differ in layout, dtype and device).
pub fn pose_errors_tensor(pred: &Tensor, gt: &Tensor) -> Result<PoseErrors> {
    let p = poses_from_tensor("pred", pred)?;
    let g = poses_from_tensor("gt", gt)?;
    pose_errors(&p, &g)
}

/// Copy a tensor to the host as a flat `Vec<f64>` (detached, row-major).
fn host_f64(t: &Tensor) -> Result<Vec<f64>> {
    let flat = tch::no_grad(|| -> Result<Tensor> {
        Ok(t.f_detach()?
            .f_to_device(Device::Cpu)?
            .f_to_kind(Kind::Double)?
            .f_contiguous()?
            .f_reshape([-1])?)
    })?;
    Ok(Vec::<f64>::try_from(&flat)?)
}

const POSE_LAYOUTS: &str = "[B, 3, 4], [B, 4, 4] or [B, 12]";

/// Poses `[B, 3, 4]` or `[B, 4, 4]` (the last row is ignored), or `[B, 12]` (each row the
/// row-major flattening of `[R | t]`, as regressed by PoseNet-style APRs), in any floating
/// dtype on any device, copied to the host. Errors name `arg`: another shape, an empty batch,
/// a non-floating dtype, NaN/inf (with the pose index).
pub fn poses_from_tensor(arg: &str, poses: &Tensor) -> Result<Vec<HostPose>> {
    let size = poses.size();
    if !matches!(size.as_slice(), [_, 3, 4] | [_, 4, 4] | [_, 12]) {
        return Err(RenderError::Shape {
            arg: arg.into(),
            expected: format!("a tensor of poses of shape {POSE_LAYOUTS}"),
            got: size,
        });
    }
    check::non_empty(arg, &size, POSE_LAYOUTS)?;
    check::floating(arg, poses)?;
    let top = if size.len() == 3 {
        poses.f_narrow(1, 0, 3)?
    } else {
        poses.shallow_clone()
    };
    let flat = host_f64(&top)?;
    let out: Vec<HostPose> = flat
        .chunks_exact(12)
        .map(HostPose::from_row_slice)
        .collect();
    check_pose_list(arg, &out, None)?;
    Ok(out)
}

/// Camera positions from positions `[N, 3]` or from `c2w` poses (any layout of
/// [`poses_from_tensor`]; the position is the translation column), copied to the host.
pub fn positions_from_tensor(arg: &str, t: &Tensor) -> Result<Vec<Vector3<f64>>> {
    let size = t.size();
    if size.len() == 2 && size[1] == 3 {
        check::non_empty(arg, &size, "[N, 3]")?;
        check::floating(arg, t)?;
        let flat = host_f64(t)?;
        let out: Vec<Vector3<f64>> = flat.chunks_exact(3).map(Vector3::from_row_slice).collect();
        if let Some(i) = out.iter().position(|p| !p.iter().all(|x| x.is_finite())) {
            return Err(RenderError::value(
                arg,
                format!("position {i} contains NaN or inf"),
            ));
        }
        return Ok(out);
    }
    if !matches!(size.as_slice(), [_, 3, 4] | [_, 4, 4] | [_, 12]) {
        return Err(RenderError::Shape {
            arg: arg.into(),
            expected: format!("positions [N, 3] or poses {POSE_LAYOUTS}"),
            got: size,
        });
    }
    Ok(poses_from_tensor(arg, t)?
        .iter()
        .map(|p| p.column(3).into_owned())
        .collect())
}

/// Positions as a `float64` CPU tensor `[N, 3]`.
pub fn positions_to_tensor(points: &[Vector3<f64>]) -> Result<Tensor> {
    let flat: Vec<f64> = points.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
    Ok(Tensor::f_from_slice(&flat)?.f_view([len_i64(points.len()), 3])?)
}

/// Indices as an `int64` CPU tensor `[N]`.
pub fn indices_to_tensor(indices: &[usize]) -> Result<Tensor> {
    let v: Vec<i64> = indices.iter().map(|&i| len_i64(i)).collect();
    Ok(Tensor::f_from_slice(&v)?)
}

fn vector_from_tensor(arg: &str, t: &Tensor) -> Result<Vec<f64>> {
    let size = check::ndim(arg, t, 1, "[N]")?;
    check::non_empty(arg, &size, "[N]")?;
    check::floating(arg, t)?;
    host_f64(t)
}

/// Recall at one threshold.
#[derive(Debug, Clone, PartialEq)]
pub struct Recall {
    /// The threshold.
    pub threshold: Threshold,
    /// Number of poses within both thresholds.
    pub count: usize,
    /// `count / n`, in `[0, 1]`.
    pub fraction: f64,
}

impl Recall {
    /// The report name of the threshold, e.g. `"5cm_5deg"`.
    pub fn key(&self) -> String {
        self.threshold.key()
    }
}

/// Summary statistics of a batch of pose errors.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseSummary {
    /// Number of poses.
    pub n: usize,
    /// Median translation error in metres.
    pub median_t_err_m: f64,
    /// Mean translation error in metres.
    pub mean_t_err_m: f64,
    /// Median rotation error in degrees.
    pub median_r_err_deg: f64,
    /// Mean rotation error in degrees.
    pub mean_r_err_deg: f64,
    /// Recalls at [`DEFAULT_THRESHOLDS`], then at each further threshold given (duplicates
    /// of earlier ones are left out).
    pub recalls: Vec<Recall>,
}

/// Median (the mean of the two middle values for an even count); `xs` must be non-empty.
fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => v[n / 2],
        _ => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// Number of poses with `t_err_m <= th.t_m` and `r_err_deg <= th.r_deg`.
pub fn recall_count(errors: &PoseErrors, th: &Threshold) -> usize {
    errors
        .t_err_m
        .iter()
        .zip(&errors.r_err_deg)
        .filter(|(t, r)| **t <= th.t_m && **r <= th.r_deg)
        .count()
}

/// Median, mean and recalls of `errors` (see the module docs). `extra` thresholds are
/// reported after [`DEFAULT_THRESHOLDS`].
///
/// Errors: invalid errors (`t_err_m`, `r_err_deg`: empty, mismatched, negative, NaN/inf) or a
/// non-positive / non-finite threshold (`thresholds`).
pub fn summarize(errors: &PoseErrors, extra: &[Threshold]) -> Result<PoseSummary> {
    errors.validate()?;
    let mut thresholds: Vec<Threshold> = DEFAULT_THRESHOLDS.to_vec();
    for th in extra {
        th.validate("thresholds")?;
        if !thresholds.iter().any(|t| t.key() == th.key()) {
            thresholds.push(*th);
        }
    }
    let n = errors.len();
    let recalls = thresholds
        .into_iter()
        .map(|threshold| {
            let count = recall_count(errors, &threshold);
            Recall {
                threshold,
                count,
                fraction: count as f64 / n as f64,
            }
        })
        .collect();
    Ok(PoseSummary {
        n,
        median_t_err_m: median(&errors.t_err_m),
        mean_t_err_m: mean(&errors.t_err_m),
        median_r_err_deg: median(&errors.r_err_deg),
        mean_r_err_deg: mean(&errors.r_err_deg),
        recalls,
    })
}

/// Options of [`kmeans`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KMeansOptions {
    /// Number of clusters (at least 1; `min(k, n)` are used for `n` points). Default 10.
    pub k: usize,
    /// Seed of the k-means++ initialisation. Default 0.
    pub seed: u64,
    /// Maximum number of Lloyd iterations (at least 1). Default 100.
    pub max_iter: usize,
}

impl Default for KMeansOptions {
    fn default() -> Self {
        Self {
            k: 10,
            seed: 0,
            max_iter: 100,
        }
    }
}

/// Result of [`kmeans`].
#[derive(Debug, Clone, PartialEq)]
pub struct KMeans {
    /// Cluster centres, `min(k, n)` of them.
    pub centres: Vec<Vector3<f64>>,
    /// Index of the nearest centre of every point (ties go to the lower index).
    pub labels: Vec<usize>,
    /// Lloyd iterations run.
    pub iterations: usize,
    /// Whether the assignment stopped changing before `max_iter`.
    pub converged: bool,
}

/// Index of and squared distance to the nearest centre (ties: lowest index).
fn nearest(p: &Vector3<f64>, centres: &[Vector3<f64>]) -> (usize, f64) {
    let mut best = (0, f64::INFINITY);
    for (j, c) in centres.iter().enumerate() {
        let d = (p - c).norm_squared();
        if d < best.1 {
            best = (j, d);
        }
    }
    best
}

/// Uniform index in `0..n` from 64-bit draws (platform-independent, unlike `usize` ranges).
fn uniform_index(rng: &mut ChaCha8Rng, n: usize) -> usize {
    let n64 = u64::try_from(n).unwrap_or(u64::MAX);
    usize::try_from(rng.gen_range(0..n64)).unwrap_or(0)
}

/// k-means++ initial centres.
fn kmeanspp_init(points: &[Vector3<f64>], k: usize, rng: &mut ChaCha8Rng) -> Vec<Vector3<f64>> {
    let n = points.len();
    let mut centres = Vec::with_capacity(k);
    centres.push(points[uniform_index(rng, n)]);
    let mut d2: Vec<f64> = points
        .iter()
        .map(|p| (p - centres[0]).norm_squared())
        .collect();
    while centres.len() < k {
        let total: f64 = d2.iter().sum();
        let next = if total > 0.0 && total.is_finite() {
            let target = rng.gen::<f64>() * total;
            let mut acc = 0.0;
            let mut chosen = None;
            for (i, d) in d2.iter().enumerate() {
                acc += d;
                if *d > 0.0 && acc > target {
                    chosen = Some(i);
                    break;
                }
            }
            // Rounding can leave `acc <= target` at the end: take the last point with d2 > 0.
            chosen
                .or_else(|| d2.iter().rposition(|d| *d > 0.0))
                .unwrap_or(0)
        } else {
            // Fewer distinct points than clusters: every point is already a centre.
            uniform_index(rng, n)
        };
        let c = points[next];
        centres.push(c);
        for (p, d) in points.iter().zip(d2.iter_mut()) {
            *d = d.min((p - c).norm_squared());
        }
    }
    centres
}

/// k-means clustering of 3-d points (k-means++ initialisation, then Lloyd iterations until the
/// assignment no longer changes or `max_iter` is reached; an empty cluster keeps its centre).
/// Deterministic for a given seed. Errors: empty `points`, NaN/inf, `k = 0`, `max_iter = 0`.
pub fn kmeans(points: &[Vector3<f64>], opts: &KMeansOptions) -> Result<KMeans> {
    kmeans_named("points", points, opts)
}

fn kmeans_named(arg: &str, points: &[Vector3<f64>], opts: &KMeansOptions) -> Result<KMeans> {
    if points.is_empty() {
        return Err(RenderError::Shape {
            arg: arg.into(),
            expected: "a non-empty list of positions [N, 3]".into(),
            got: vec![0, 3],
        });
    }
    if let Some(i) = points.iter().position(|p| !p.iter().all(|x| x.is_finite())) {
        return Err(RenderError::value(
            arg,
            format!("position {i} contains NaN or inf"),
        ));
    }
    if opts.k == 0 {
        return Err(RenderError::value(
            "k",
            "expected at least 1 cluster, got 0",
        ));
    }
    if opts.max_iter == 0 {
        return Err(RenderError::value(
            "max_iter",
            "expected at least 1 iteration, got 0",
        ));
    }
    let k = opts.k.min(points.len());
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut centres = kmeanspp_init(points, k, &mut rng);
    let mut labels: Vec<usize> = points.iter().map(|p| nearest(p, &centres).0).collect();
    let mut iterations = 0;
    let mut converged = false;
    while iterations < opts.max_iter {
        iterations += 1;
        let mut sums = vec![Vector3::zeros(); k];
        let mut counts = vec![0usize; k];
        for (p, &l) in points.iter().zip(&labels) {
            sums[l] += p;
            counts[l] += 1;
        }
        for ((c, s), &m) in centres.iter_mut().zip(&sums).zip(&counts) {
            if m > 0 {
                *c = s / m as f64;
            }
        }
        let new_labels: Vec<usize> = points.iter().map(|p| nearest(p, &centres).0).collect();
        let unchanged = new_labels == labels;
        labels = new_labels;
        if unchanged {
            converged = true;
            break;
        }
    }
    Ok(KMeans {
        centres,
        labels,
        iterations,
        converged,
    })
}

/// Options of [`outlier_analysis`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutlierOptions {
    /// Number of k-means clusters of the training positions (`min(k, n_train)` are used).
    /// Default 10.
    pub k: usize,
    /// Number of test poses farthest from the clusters to average (all when fewer). Default 30.
    pub top_k: usize,
    /// Seed of the k-means++ initialisation. Default 0.
    pub seed: u64,
    /// Maximum number of Lloyd iterations. Default 100.
    pub max_iter: usize,
}

impl Default for OutlierOptions {
    fn default() -> Self {
        Self {
            k: 10,
            top_k: 30,
            seed: 0,
            max_iter: 100,
        }
    }
}

/// Result of [`outlier_analysis`].
#[derive(Debug, Clone, PartialEq)]
pub struct OutlierAnalysis {
    /// k-means centres of the training positions.
    pub centres: Vec<Vector3<f64>>,
    /// For every test pose, the distance in metres of its true camera centre to the nearest
    /// cluster centre.
    pub distance_m: Vec<f64>,
    /// Indices of the `min(top_k, n_test)` test poses farthest from the clusters, farthest
    /// first (ties: lower index first).
    pub indices: Vec<usize>,
    /// Mean translation error (metres) over `indices`.
    pub mean_t_err_m: f64,
    /// Mean rotation error (degrees) over `indices`.
    pub mean_r_err_deg: f64,
}

/// The paper's outlier analysis (see the module docs): cluster `train_positions`, rank the test
/// poses (true camera centres `test_positions`, errors `errors`, one per test pose) by their
/// distance to the nearest cluster centre and average the errors of the `top_k` farthest.
///
/// Errors name the argument: empty or non-finite `train_positions` / `test_positions`,
/// `errors` of another length (`t_err_m`), `k = 0`, `top_k = 0`, `max_iter = 0`.
pub fn outlier_analysis(
    train_positions: &[Vector3<f64>],
    test_positions: &[Vector3<f64>],
    errors: &PoseErrors,
    opts: &OutlierOptions,
) -> Result<OutlierAnalysis> {
    if test_positions.is_empty() {
        return Err(RenderError::Shape {
            arg: "test_positions".into(),
            expected: "a non-empty list of positions [N, 3]".into(),
            got: vec![0, 3],
        });
    }
    if let Some(i) = test_positions
        .iter()
        .position(|p| !p.iter().all(|x| x.is_finite()))
    {
        return Err(RenderError::value(
            "test_positions",
            format!("position {i} contains NaN or inf"),
        ));
    }
    errors.validate()?;
    if errors.len() != test_positions.len() {
        return Err(RenderError::Shape {
            arg: "t_err_m".into(),
            expected: format!(
                "{} errors (one per test pose in test_positions)",
                test_positions.len()
            ),
            got: vec![len_i64(errors.len())],
        });
    }
    if opts.top_k == 0 {
        return Err(RenderError::value(
            "top_k",
            "expected at least 1 test pose, got 0",
        ));
    }
    let km = kmeans_named(
        "train_positions",
        train_positions,
        &KMeansOptions {
            k: opts.k,
            seed: opts.seed,
            max_iter: opts.max_iter,
        },
    )?;
    let distance_m: Vec<f64> = test_positions
        .iter()
        .map(|p| nearest(p, &km.centres).1.sqrt())
        .collect();
    let mut order: Vec<usize> = (0..distance_m.len()).collect();
    // Stable: equal distances keep the lower index first.
    order.sort_by(|&a, &b| distance_m[b].total_cmp(&distance_m[a]));
    order.truncate(opts.top_k.min(order.len()));
    let m = order.len() as f64;
    let mean_t_err_m = order.iter().map(|&i| errors.t_err_m[i]).sum::<f64>() / m;
    let mean_r_err_deg = order.iter().map(|&i| errors.r_err_deg[i]).sum::<f64>() / m;
    Ok(OutlierAnalysis {
        centres: km.centres,
        distance_m,
        indices: order,
        mean_t_err_m,
        mean_r_err_deg,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::{assert_abs_diff_eq, assert_relative_eq};
    use nalgebra::{Rotation3, Unit, UnitQuaternion};
    use proptest::prelude::*;
    use rand::Rng;

    fn pose(r: &Matrix3<f64>, t: Vector3<f64>) -> HostPose {
        let mut p = HostPose::zeros();
        p.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
        p.set_column(3, &t);
        p
    }

    fn rot(axis: [f64; 3], angle_rad: f64) -> Matrix3<f64> {
        Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::from(axis)), angle_rad)
            .into_inner()
    }

    /// Independent reference: the angle of the relative quaternion, 2 atan2(|v|, |w|).
    fn quat_angle_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
        let qa = UnitQuaternion::from_matrix(a);
        let qb = UnitQuaternion::from_matrix(b);
        let q = qa * qb.inverse();
        (2.0 * q.imag().norm().atan2(q.w.abs())).to_degrees()
    }

    #[test]
    fn identical_poses_have_zero_error() {
        let r = rot([0.3, -1.0, 0.2], 1.1);
        let p = pose(&r, Vector3::new(1.0, 2.0, 3.0));
        let e = pose_errors(&[p, p], &[p, p]).expect("errors");
        assert_eq!(e.t_err_m, vec![0.0, 0.0]);
        for r in e.r_err_deg {
            assert_abs_diff_eq!(r, 0.0, epsilon = 1e-6);
        }
    }

    #[test]
    fn known_angles_and_translation() {
        let i = Matrix3::identity();
        for (angle_deg, axis) in [
            (90.0, [0.0, 0.0, 1.0]),
            (180.0, [1.0, 0.0, 0.0]),
            (180.0, [1.0, 1.0, 0.0]),
            (45.0, [1.0, 2.0, 3.0]),
        ] {
            let r = rot(axis, f64::to_radians(angle_deg));
            let got = rotation_error_deg(&r, &i).expect("angle");
            assert_abs_diff_eq!(got, angle_deg, epsilon = 1e-10);
            // Symmetric, and relative to a non-trivial ground truth.
            let g = rot([0.2, 0.5, -0.1], 0.7);
            let got = rotation_error_deg(&(r * g), &g).expect("angle");
            assert_abs_diff_eq!(got, angle_deg, epsilon = 1e-9);
        }
        let e = pose_errors(
            &[pose(&i, Vector3::new(3.0, 4.0, 0.0))],
            &[pose(&i, Vector3::zeros())],
        )
        .expect("errors");
        assert_abs_diff_eq!(e.t_err_m[0], 5.0, epsilon = 1e-15);
    }

    #[test]
    fn near_0_and_near_180_stay_accurate() {
        let g = rot([0.1, 0.9, 0.4], 0.3);
        for axis in [[0.0, 0.0, 1.0], [1.0, -2.0, 0.5]] {
            let tiny = rot(axis, f64::to_radians(1e-7));
            let got = rotation_error_deg(&(tiny * g), &g).expect("angle");
            assert_relative_eq!(got, 1e-7, max_relative = 1e-5);
            let big = rot(axis, f64::to_radians(179.999));
            let got = rotation_error_deg(&(big * g), &g).expect("angle");
            assert_abs_diff_eq!(got, 179.999, epsilon = 1e-9);
            assert_abs_diff_eq!(got, quat_angle_deg(&(big * g), &g), epsilon = 1e-9);
        }
    }

    #[test]
    fn non_orthonormal_predictions_are_projected() {
        let g = rot([1.0, 2.0, -1.0], 0.4);
        // A uniformly scaled rotation projects onto itself.
        let got = rotation_error_deg(&(g * 1.3), &g).expect("angle");
        assert_abs_diff_eq!(got, 0.0, epsilon = 1e-6);
        // A reflection projects onto a proper rotation (det correction): angle is finite.
        let refl = g * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let got = rotation_error_deg(&refl, &g).expect("angle");
        assert!((0.0..=180.0).contains(&got), "{got}");
        // A slightly perturbed rotation stays close.
        let noisy = g + Matrix3::from_element(1e-4);
        let got = rotation_error_deg(&noisy, &g).expect("angle");
        assert!(got < 0.05, "{got}");
        // A degenerate (all-zero) prediction still gives an angle, no panic.
        let got = rotation_error_deg(&Matrix3::zeros(), &g).expect("angle");
        assert!((0.0..=180.0).contains(&got), "{got}");
        // A ground truth reflection is rejected.
        let err = rotation_error_deg(&g, &refl).expect_err("reflection gt");
        assert!(err.to_string().starts_with("r_gt:"), "{err}");
    }

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&[7.0]), 7.0);
        assert_eq!(median(&[1.0, 9.0]), 5.0);
    }

    #[test]
    fn recall_counts_both_thresholds() {
        let errors = PoseErrors::new(
            vec![0.01, 0.04, 0.04, 0.08, 0.20, 0.05],
            vec![1.0, 1.0, 6.0, 4.0, 1.0, 5.0],
        )
        .expect("errors");
        let s = summarize(&errors, &[Threshold::new(0.25, 10.0).expect("th")]).expect("summary");
        let keys: Vec<String> = s.recalls.iter().map(Recall::key).collect();
        assert_eq!(keys, ["5cm_5deg", "2cm_2deg", "10cm_5deg", "25cm_10deg"]);
        let counts: Vec<usize> = s.recalls.iter().map(|r| r.count).collect();
        // 5cm/5deg: 0.01/1, 0.04/1, 0.05/5 (bounds inclusive); 2cm/2deg: 0.01/1;
        // 10cm/5deg: + 0.08/4; 25cm/10deg: all six.
        assert_eq!(counts, [3, 1, 4, 6]);
        assert_abs_diff_eq!(s.recalls[0].fraction, 0.5);
        assert_eq!(s.n, 6);
        assert_abs_diff_eq!(s.median_t_err_m, 0.045, epsilon = 1e-15);
        assert_abs_diff_eq!(s.median_r_err_deg, 2.5, epsilon = 1e-15);
        assert_abs_diff_eq!(s.mean_t_err_m, 0.42 / 6.0, epsilon = 1e-15);
        assert_abs_diff_eq!(s.mean_r_err_deg, 3.0, epsilon = 1e-15);
        // A duplicate of a default threshold is not repeated.
        let s = summarize(&errors, &[Threshold::new(0.05, 5.0).expect("th")]).expect("summary");
        assert_eq!(s.recalls.len(), 3);
        assert_eq!(
            Threshold::new(0.025, 0.5).expect("th").key(),
            "2.5cm_0.5deg"
        );
    }

    #[test]
    fn bad_input_names_the_argument() {
        let i = Matrix3::identity();
        let p = pose(&i, Vector3::zeros());
        let mut nan = p;
        nan[(0, 3)] = f64::NAN;
        let refl = pose(
            &Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)),
            Vector3::zeros(),
        );
        let cases: Vec<(Vec<HostPose>, Vec<HostPose>, &str)> = vec![
            (vec![], vec![], "pred"),
            (vec![p], vec![p, p], "gt"),
            (vec![nan], vec![p], "pred"),
            (vec![p], vec![nan], "gt"),
            (vec![p], vec![refl], "gt"),
        ];
        for (a, b, arg) in cases {
            let err = pose_errors(&a, &b).expect_err("bad input");
            assert!(err.to_string().starts_with(&format!("{arg}:")), "{err}");
        }
        let bad_errors = [
            (vec![], vec![], "t_err_m"),
            (vec![0.1], vec![1.0, 2.0], "r_err_deg"),
            (vec![-0.1], vec![1.0], "t_err_m"),
            (vec![0.1], vec![f64::NAN], "r_err_deg"),
        ];
        for (t, r, arg) in bad_errors {
            let err = PoseErrors::new(t, r).expect_err("bad errors");
            assert!(err.to_string().starts_with(&format!("{arg}:")), "{err}");
        }
        for (t, r) in [
            (0.0, 1.0),
            (0.1, -1.0),
            (f64::NAN, 1.0),
            (0.1, f64::INFINITY),
        ] {
            let err = Threshold::new(t, r).expect_err("bad threshold");
            assert!(err.to_string().starts_with("thresholds:"), "{err}");
        }
        let errors = PoseErrors::new(vec![0.1], vec![1.0]).expect("errors");
        let bad = Threshold {
            t_m: -1.0,
            r_deg: 1.0,
        };
        let err = summarize(&errors, &[bad]).expect_err("bad threshold");
        assert!(err.to_string().starts_with("thresholds:"), "{err}");
        let pts = [Vector3::zeros()];
        let err = kmeans(
            &pts,
            &KMeansOptions {
                k: 0,
                ..Default::default()
            },
        )
        .expect_err("k=0");
        assert!(err.to_string().starts_with("k:"), "{err}");
        let err = kmeans(&[], &KMeansOptions::default()).expect_err("empty");
        assert!(err.to_string().starts_with("points:"), "{err}");
        let opts = OutlierOptions {
            top_k: 0,
            ..Default::default()
        };
        let err = outlier_analysis(&pts, &pts, &errors, &opts).expect_err("top_k=0");
        assert!(err.to_string().starts_with("top_k:"), "{err}");
        let err =
            outlier_analysis(&[], &pts, &errors, &OutlierOptions::default()).expect_err("no train");
        assert!(err.to_string().starts_with("train_positions:"), "{err}");
        let err = outlier_analysis(&pts, &[pts[0], pts[0]], &errors, &OutlierOptions::default())
            .expect_err("length");
        assert!(err.to_string().starts_with("t_err_m:"), "{err}");
    }

    /// Three tight blobs far apart, `per` points each.
    fn blobs(per: usize) -> (Vec<Vector3<f64>>, [Vector3<f64>; 3]) {
        let centres = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(10.0, 0.0, 0.0),
            Vector3::new(0.0, 10.0, 5.0),
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut pts = Vec::new();
        for c in &centres {
            for _ in 0..per {
                let jitter = Vector3::from_fn(|_, _| rng.gen::<f64>() - 0.5) * 0.2;
                pts.push(c + jitter);
            }
        }
        (pts, centres)
    }

    #[test]
    fn kmeans_finds_well_separated_clusters() {
        let (pts, truth) = blobs(20);
        for seed in 0..5 {
            let km = kmeans(
                &pts,
                &KMeansOptions {
                    k: 3,
                    seed,
                    max_iter: 100,
                },
            )
            .expect("kmeans");
            assert!(km.converged);
            for t in &truth {
                let (_, d2) = nearest(t, &km.centres);
                assert!(d2.sqrt() < 0.1, "seed {seed}: no centre near {t:?}");
            }
            // Points of one blob share a label, different blobs differ.
            for b in 0..3 {
                let l = km.labels[b * 20];
                assert!(km.labels[b * 20..(b + 1) * 20].iter().all(|&x| x == l));
            }
            assert_ne!(km.labels[0], km.labels[20]);
            assert_ne!(km.labels[20], km.labels[40]);
            assert_ne!(km.labels[0], km.labels[40]);
            // Deterministic.
            let again = kmeans(
                &pts,
                &KMeansOptions {
                    k: 3,
                    seed,
                    max_iter: 100,
                },
            )
            .expect("kmeans");
            assert_eq!(km, again);
        }
        // k larger than the number of (distinct) points.
        let few = [
            Vector3::zeros(),
            Vector3::zeros(),
            Vector3::new(1.0, 0.0, 0.0),
        ];
        let km = kmeans(&few, &KMeansOptions::default()).expect("kmeans");
        assert_eq!(km.centres.len(), 3);
        assert!(km.centres.iter().all(|c| c.iter().all(|x| x.is_finite())));
    }

    #[test]
    fn outlier_analysis_picks_the_farthest_test_poses() {
        let (train, _) = blobs(10);
        // Test poses: 4 near the blobs, 3 far away at known distances from blob 0.
        let test = vec![
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.0, 0.0, -4.0), // 4 m from blob 0
            Vector3::new(10.0, 0.0, 0.0),
            Vector3::new(0.0, 0.0, -7.0), // 7 m
            Vector3::new(0.0, 10.0, 5.0),
            Vector3::new(0.0, 0.0, -2.0), // 2 m
            Vector3::new(10.0, 0.0, 0.0),
        ];
        let errors = PoseErrors::new(
            vec![0.0, 4.0, 0.0, 7.0, 0.0, 2.0, 0.0],
            vec![0.0, 40.0, 0.0, 70.0, 0.0, 20.0, 0.0],
        )
        .expect("errors");
        let opts = OutlierOptions {
            k: 3,
            top_k: 2,
            ..Default::default()
        };
        let out = outlier_analysis(&train, &test, &errors, &opts).expect("analysis");
        assert_eq!(out.indices, vec![3, 1]);
        assert_abs_diff_eq!(out.mean_t_err_m, 5.5);
        assert_abs_diff_eq!(out.mean_r_err_deg, 55.0);
        assert_abs_diff_eq!(out.distance_m[3], 7.0, epsilon = 0.15);
        assert_eq!(out.distance_m.len(), 7);
        // top_k above the number of test poses takes them all.
        let all = outlier_analysis(
            &train,
            &test,
            &errors,
            &OutlierOptions {
                k: 3,
                ..Default::default()
            },
        )
        .expect("analysis");
        assert_eq!(all.indices.len(), 7);
        assert_eq!(&all.indices[..3], &[3, 1, 5]);
        assert_abs_diff_eq!(all.mean_t_err_m, 13.0 / 7.0, epsilon = 1e-12);
    }

    #[test]
    fn tensor_layouts_agree() {
        let r = rot([0.3, 0.1, -0.5], 0.8);
        let p = pose(&r, Vector3::new(0.5, -1.0, 2.0));
        let g = pose(&Matrix3::identity(), Vector3::zeros());
        let p_rows: Vec<f64> = p.transpose().iter().copied().collect();
        let g_rows: Vec<f64> = g.transpose().iter().copied().collect();
        let p34 = Tensor::from_slice(&p_rows).view([1, 3, 4]);
        let g34 = Tensor::from_slice(&g_rows).view([1, 3, 4]);
        let want = pose_errors(&[p], &[g]).expect("host");
        let bottom = Tensor::from_slice(&[0.0f64, 0.0, 0.0, 1.0]).view([1, 1, 4]);
        let p44 = Tensor::cat(&[&p34, &bottom], 1);
        for (a, b) in [
            (p34.shallow_clone(), g34.shallow_clone()),
            (p44.to_kind(Kind::Float), g34.view([1, 12])),
            (p34.view([1, 12]), g34.to_kind(Kind::Float)),
        ] {
            let got = pose_errors_tensor(&a, &b).expect("tensor");
            assert_abs_diff_eq!(got.t_err_m[0], want.t_err_m[0], epsilon = 1e-6);
            assert_abs_diff_eq!(got.r_err_deg[0], want.r_err_deg[0], epsilon = 1e-4);
        }
        assert_abs_diff_eq!(want.r_err_deg[0], 0.8f64.to_degrees(), epsilon = 1e-10);
        let pos = positions_from_tensor("x", &p44).expect("positions");
        assert_eq!(pos, vec![Vector3::new(0.5, -1.0, 2.0)]);
        for (t, arg) in [
            (Tensor::ones([2, 3, 3], (Kind::Double, Device::Cpu)), "pred"),
            (Tensor::ones([0, 3, 4], (Kind::Double, Device::Cpu)), "pred"),
            (Tensor::ones([2, 12], (Kind::Int64, Device::Cpu)), "pred"),
            (
                Tensor::full([1, 12], f64::NAN, (Kind::Double, Device::Cpu)),
                "pred",
            ),
        ] {
            let err = pose_errors_tensor(&t, &g34).expect_err("bad tensor");
            assert!(err.to_string().starts_with(&format!("{arg}:")), "{err}");
        }
    }

    proptest! {
        #[test]
        fn angle_of_axis_angle_is_recovered(
            x in -1.0f64..1.0, y in -1.0f64..1.0, z in -1.0f64..1.0,
            angle in 0.0f64..std::f64::consts::PI,
        ) {
            prop_assume!(x * x + y * y + z * z > 1e-4);
            let r = rot([x, y, z], angle);
            let got = rotation_angle_rad(&r);
            prop_assert!((got - angle).abs() < 1e-12, "{got} vs {angle}");
        }

        #[test]
        fn rotation_error_is_symmetric_and_invariant(
            a in proptest::array::uniform3(-3.0f64..3.0),
            b in proptest::array::uniform3(-3.0f64..3.0),
            q in proptest::array::uniform3(-3.0f64..3.0),
        ) {
            let ra = Rotation3::new(Vector3::from(a)).into_inner();
            let rb = Rotation3::new(Vector3::from(b)).into_inner();
            let rq = Rotation3::new(Vector3::from(q)).into_inner();
            let e = rotation_error_deg(&ra, &rb).expect("angle");
            let sym = rotation_error_deg(&rb, &ra).expect("angle");
            let right = rotation_error_deg(&(ra * rq), &(rb * rq)).expect("angle");
            let left = rotation_error_deg(&(rq * ra), &(rq * rb)).expect("angle");
            prop_assert!((e - sym).abs() < 1e-9);
            prop_assert!((e - right).abs() < 1e-9);
            prop_assert!((e - left).abs() < 1e-9);
            prop_assert!((e - quat_angle_deg(&ra, &rb)).abs() < 1e-6);
        }

        #[test]
        fn recall_is_monotone_in_the_threshold(
            errs in proptest::collection::vec((0.0f64..0.3, 0.0f64..20.0), 1..40),
            t1 in 0.001f64..0.3, r1 in 0.1f64..20.0,
        ) {
            let (t, r): (Vec<f64>, Vec<f64>) = errs.into_iter().unzip();
            let e = PoseErrors::new(t, r).expect("errors");
            let small = Threshold::new(t1, r1).expect("th");
            let big = Threshold::new(t1 * 2.0, r1 * 2.0).expect("th");
            prop_assert!(recall_count(&e, &small) <= recall_count(&e, &big));
        }
    }
}
