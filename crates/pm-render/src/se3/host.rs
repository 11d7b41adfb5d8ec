//! SO(3)/SE(3) on the host with nalgebra in `f64`: one rotation or pose at a time.
//!
//! Rotations are [`Matrix3`](nalgebra::Matrix3) (validated with [`is_rotation`] where the
//! result would otherwise be meaningless), poses are [`Isometry3`](nalgebra::Isometry3)
//! (`to_homogeneous()` gives the 4x4 matrix, [`isometry_from_matrix`] goes back), quaternions
//! are `[w, x, y, z]` arrays (beware: nalgebra's own `coords` are `[x, y, z, w]`; use
//! [`unit_quaternion`] and [`quat_wxyz`] to convert).

use super::{
    series, MIN_QUAT_NORM_SQ, SERIES_A, SERIES_ATAN, SERIES_B, SERIES_C, SERIES_D, SERIES_HALF,
    SMALL_SQ_F64,
};
use crate::error::{RenderError, Result};
use nalgebra::{
    Isometry3, Matrix3, Matrix4, Quaternion, Translation3, UnitQuaternion, Vector3, Vector6,
};

/// Tolerance of the rotation checks of this module: `max |R^T R - I| <= ROTATION_TOL` and
/// `|det R - 1| <= ROTATION_TOL`.
pub const ROTATION_TOL: f64 = 1e-6;

/// Check a rotation vector: finite, angle at most [`super::MAX_ANGLE_RAD`].
fn require_angle(arg: &str, omega: &Vector3<f64>) -> Result<()> {
    require_finite(arg, omega.iter())?;
    let angle = omega.norm();
    if angle > super::MAX_ANGLE_RAD {
        return Err(RenderError::value(
            arg,
            format!(
                "rotation angle {angle:e} rad exceeds {:e} rad (a unit error: radians \
                 expected)",
                super::MAX_ANGLE_RAD
            ),
        ));
    }
    Ok(())
}

fn require_finite<'a>(arg: &str, values: impl IntoIterator<Item = &'a f64>) -> Result<()> {
    if values.into_iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(RenderError::value(arg, "contains NaN or inf"))
    }
}

/// `exact(theta)` above the small-angle threshold, the Taylor series below it.
fn coefficient(theta2: f64, exact: impl FnOnce(f64) -> f64, coeffs: &[f64]) -> f64 {
    if theta2 < SMALL_SQ_F64 {
        series(theta2, coeffs)
    } else {
        exact(theta2.sqrt())
    }
}

/// The cross-product matrix `hat(v)`, with `hat(v) x = v x x`.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Whether `m` is a proper rotation: finite, `max |m^T m - I| <= tol` and
/// `|det m - 1| <= tol`. A negative or NaN `tol` accepts nothing.
pub fn is_rotation(m: &Matrix3<f64>, tol: f64) -> bool {
    if tol.is_nan() || tol < 0.0 || m.iter().any(|v| !v.is_finite()) {
        return false;
    }
    let orth = (m.transpose() * m - Matrix3::identity()).abs().max();
    orth <= tol && (m.determinant() - 1.0).abs() <= tol
}

fn require_rotation(arg: &str, m: &Matrix3<f64>) -> Result<()> {
    require_finite(arg, m.iter())?;
    if is_rotation(m, ROTATION_TOL) {
        return Ok(());
    }
    let orth = (m.transpose() * m - Matrix3::identity()).abs().max();
    Err(RenderError::value(
        arg,
        format!(
            "not a rotation matrix (max |R^T R - I| = {orth:.3e}, det = {:.6}, tolerance \
             {ROTATION_TOL:e}); project_to_so3 turns a near-rotation into one",
            m.determinant()
        ),
    ))
}

fn normalized_quat(arg: &str, quat: [f64; 4]) -> Result<[f64; 4]> {
    require_finite(arg, quat.iter())?;
    let n2: f64 = quat.iter().map(|v| v * v).sum();
    if n2 < MIN_QUAT_NORM_SQ {
        return Err(RenderError::value(
            arg,
            format!(
                "quaternion of norm {:e} cannot be normalised (expected norm > 1e-12)",
                n2.sqrt()
            ),
        ));
    }
    let n = n2.sqrt();
    Ok(quat.map(|v| v / n))
}

/// Flip `q` to the hemisphere `w >= 0`.
fn canonical(q: [f64; 4]) -> [f64; 4] {
    if q[0] < 0.0 {
        q.map(|v| -v)
    } else {
        q
    }
}

fn quat_to_matrix_unit([w, x, y, z]: [f64; 4]) -> Matrix3<f64> {
    Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )
}

/// Shepperd's method: the branch with the largest denominator, then normalised, `w >= 0`.
fn matrix_to_quat_unchecked(m: &Matrix3<f64>) -> [f64; 4] {
    let (m00, m01, m02) = (m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let (m10, m11, m12) = (m[(1, 0)], m[(1, 1)], m[(1, 2)]);
    let (m20, m21, m22) = (m[(2, 0)], m[(2, 1)], m[(2, 2)]);
    let cand = [
        1.0 + m00 + m11 + m22,
        1.0 + m00 - m11 - m22,
        1.0 - m00 + m11 - m22,
        1.0 - m00 - m11 + m22,
    ];
    let mut k = 0;
    for i in 1..4 {
        if cand[i] > cand[k] {
            k = i;
        }
    }
    // s = 4 |q_k|
    let s = 2.0 * cand[k].max(0.0).sqrt();
    let q = match k {
        0 => [s / 4.0, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s],
        1 => [(m21 - m12) / s, s / 4.0, (m01 + m10) / s, (m02 + m20) / s],
        2 => [(m02 - m20) / s, (m01 + m10) / s, s / 4.0, (m12 + m21) / s],
        _ => [(m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, s / 4.0],
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    canonical(q.map(|v| v / n))
}

/// Rotation vector of a unit quaternion (any sign): `2 atan2(|v|, w) v / |v|`, angle in
/// `[0, pi]`.
fn quat_log(q: [f64; 4]) -> Vector3<f64> {
    let [w, x, y, z] = canonical(q);
    let v = Vector3::new(x, y, z);
    let n2 = v.norm_squared();
    let factor = if n2 < SMALL_SQ_F64 {
        2.0 / w * series(n2 / (w * w), &SERIES_ATAN)
    } else {
        let n = n2.sqrt();
        2.0 * n.atan2(w) / n
    };
    v * factor
}

/// Unit quaternion `[cos(theta / 2), sin(theta / 2) omega / theta]` of a rotation vector.
fn quat_exp(omega: &Vector3<f64>) -> [f64; 4] {
    let theta2 = omega.norm_squared();
    let half = coefficient(theta2, |t| (t / 2.0).sin() / t, &SERIES_HALF);
    let w = (theta2.sqrt() / 2.0).cos();
    [w, half * omega.x, half * omega.y, half * omega.z]
}

/// nalgebra's unit quaternion of a wxyz quaternion (normalised).
///
/// Errors: `quat` non-finite or of norm below 1e-12.
pub fn unit_quaternion(quat: [f64; 4]) -> Result<UnitQuaternion<f64>> {
    let [w, x, y, z] = normalized_quat("quat", quat)?;
    Ok(UnitQuaternion::new_unchecked(Quaternion::new(w, x, y, z)))
}

/// The wxyz quaternion of a nalgebra unit quaternion, with `w >= 0`.
pub fn quat_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    let q = q.quaternion();
    canonical([q.w, q.i, q.j, q.k])
}

/// Rotation matrix of the wxyz quaternion `quat` (normalised first).
///
/// Errors: `quat` non-finite or of norm below 1e-12.
pub fn quat_to_matrix(quat: [f64; 4]) -> Result<Matrix3<f64>> {
    Ok(quat_to_matrix_unit(normalized_quat("quat", quat)?))
}

/// Unit wxyz quaternion of the rotation `rot`, with `w >= 0` (for half turns, `w = 0`,
/// either of the two opposite quaternions may come back).
///
/// Errors: `rot` not a rotation within [`ROTATION_TOL`].
pub fn matrix_to_quat(rot: &Matrix3<f64>) -> Result<[f64; 4]> {
    require_rotation("rot", rot)?;
    Ok(matrix_to_quat_unchecked(rot))
}

/// SO(3) exponential: the rotation of angle `|axis_angle|` about `axis_angle / |axis_angle|`
/// (Rodrigues; exact at and near zero).
///
/// Errors: `axis_angle` non-finite.
pub fn axis_angle_to_matrix(axis_angle: &Vector3<f64>) -> Result<Matrix3<f64>> {
    require_angle("axis_angle", axis_angle)?;
    Ok(so3_exp(axis_angle))
}

fn so3_exp(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let a = coefficient(theta2, |t| t.sin() / t, &SERIES_A);
    let b = coefficient(
        theta2,
        |t| 2.0 * (t / 2.0).sin().powi(2) / (t * t),
        &SERIES_B,
    );
    let k = hat(omega);
    Matrix3::identity() + k * a + k * k * b
}

/// SO(3) logarithm: the rotation vector of `rot`, angle in `[0, pi]` (at exactly `pi`
/// either of the two opposite vectors may come back). Accurate near 0 and near `pi`.
///
/// Errors: `rot` not a rotation within [`ROTATION_TOL`].
pub fn matrix_to_axis_angle(rot: &Matrix3<f64>) -> Result<Vector3<f64>> {
    require_rotation("rot", rot)?;
    Ok(quat_log(matrix_to_quat_unchecked(rot)))
}

/// The rotation nearest to `m` in the Frobenius norm: `U diag(1, 1, det(U V^T)) V^T` from
/// the SVD `m = U S V^T` (the determinant correction makes it proper, `det = +1`).
/// The result is unique when the two smallest singular values are not both zero.
///
/// Errors: `m` non-finite.
pub fn project_to_so3(m: &Matrix3<f64>) -> Result<Matrix3<f64>> {
    require_finite("m", m.iter())?;
    // Sorted: the last singular value is the smallest.
    let svd = m.svd(true, true);
    let (Some(mut u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(RenderError::value("m", "the SVD did not converge"));
    };
    if (u * v_t).determinant() < 0.0 {
        u.column_mut(2).neg_mut();
    }
    Ok(u * v_t)
}

/// A pose from a rotation matrix and a translation.
///
/// Errors: `rot` not a rotation within [`ROTATION_TOL`] (it is then re-orthonormalised
/// through its quaternion), `t` non-finite.
pub fn isometry_from_parts(rot: &Matrix3<f64>, t: &Vector3<f64>) -> Result<Isometry3<f64>> {
    require_rotation("rot", rot)?;
    require_finite("t", t.iter())?;
    let [w, x, y, z] = matrix_to_quat_unchecked(rot);
    Ok(Isometry3::from_parts(
        Translation3::from(*t),
        UnitQuaternion::new_unchecked(Quaternion::new(w, x, y, z)),
    ))
}

/// A pose from its homogeneous 4x4 matrix `[[R, t], [0, 0, 0, 1]]`.
///
/// Errors: `pose` non-finite, its bottom row not `[0, 0, 0, 1]` within [`ROTATION_TOL`], or
/// its rotation block not a rotation.
pub fn isometry_from_matrix(pose: &Matrix4<f64>) -> Result<Isometry3<f64>> {
    require_finite("pose", pose.iter())?;
    let bottom = [pose[(3, 0)], pose[(3, 1)], pose[(3, 2)], pose[(3, 3)] - 1.0];
    if bottom.iter().any(|v| v.abs() > ROTATION_TOL) {
        return Err(RenderError::value(
            "pose",
            format!(
                "bottom row must be [0, 0, 0, 1], got [{}, {}, {}, {}]",
                pose[(3, 0)],
                pose[(3, 1)],
                pose[(3, 2)],
                pose[(3, 3)]
            ),
        ));
    }
    let rot: Matrix3<f64> = pose.fixed_view::<3, 3>(0, 0).into_owned();
    let t: Vector3<f64> = pose.fixed_view::<3, 1>(0, 3).into_owned();
    isometry_from_parts(&rot, &t).map_err(|e| match e {
        RenderError::Value { message, .. } => {
            RenderError::value("pose", format!("rotation block: {message}"))
        }
        other => other,
    })
}

fn require_finite_pose(arg: &str, pose: &Isometry3<f64>) -> Result<()> {
    require_finite(
        arg,
        pose.translation
            .vector
            .iter()
            .chain(pose.rotation.coords.iter()),
    )
}

/// SE(3) exponential of the twist `[rho, omega]`: rotation `exp(omega)`, translation
/// `V rho` with `V` the left Jacobian of SO(3) (see the module documentation).
///
/// Errors: `twist` non-finite.
pub fn se3_exp(twist: &Vector6<f64>) -> Result<Isometry3<f64>> {
    require_finite("twist", twist.iter())?;
    let rho: Vector3<f64> = twist.fixed_rows::<3>(0).into_owned();
    let omega: Vector3<f64> = twist.fixed_rows::<3>(3).into_owned();
    require_angle("twist", &omega)?;
    let theta2 = omega.norm_squared();
    let b = coefficient(
        theta2,
        |t| 2.0 * (t / 2.0).sin().powi(2) / (t * t),
        &SERIES_B,
    );
    let c = coefficient(theta2, |t| (t - t.sin()) / (t * t * t), &SERIES_C);
    let k = hat(&omega);
    let v = Matrix3::identity() + k * b + k * k * c;
    let [w, x, y, z] = quat_exp(&omega);
    Ok(Isometry3::from_parts(
        Translation3::from(v * rho),
        UnitQuaternion::new_normalize(Quaternion::new(w, x, y, z)),
    ))
}

/// SE(3) logarithm: the twist `[rho, omega]` with `|omega|` in `[0, pi]` and
/// `rho = V^-1 t`; the inverse of [`se3_exp`].
///
/// Errors: `pose` non-finite.
pub fn se3_log(pose: &Isometry3<f64>) -> Result<Vector6<f64>> {
    require_finite_pose("pose", pose)?;
    let omega = quat_log(quat_wxyz(&pose.rotation));
    let theta2 = omega.norm_squared();
    let d = coefficient(
        theta2,
        |t| 1.0 / (t * t) - (t / 2.0).cos() / (2.0 * t * (t / 2.0).sin()),
        &SERIES_D,
    );
    let k = hat(&omega);
    let v_inv = Matrix3::identity() - k * 0.5 + k * k * d;
    let rho = v_inv * pose.translation.vector;
    Ok(Vector6::new(rho.x, rho.y, rho.z, omega.x, omega.y, omega.z))
}

/// The inverse pose: `c2w` to `w2c` and back (`[R^T | -R^T t]`).
pub fn se3_inverse(pose: &Isometry3<f64>) -> Isometry3<f64> {
    pose.inverse()
}

/// Composition `a ∘ b` (apply `b` first): `[R_a R_b | R_a t_b + t_a]`.
pub fn se3_compose(a: &Isometry3<f64>, b: &Isometry3<f64>) -> Isometry3<f64> {
    a * b
}

/// Interpolation between poses `a` (`s = 0`) and `b` (`s = 1`): the rotation along the
/// shortest geodesic, `R_a exp(s log(R_a^T R_b))` (slerp), the translation linearly,
/// `(1 - s) t_a + s t_b`.
///
/// Errors: `a` or `b` non-finite, `s` outside `[0, 1]`.
pub fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Result<Isometry3<f64>> {
    require_finite_pose("a", a)?;
    require_finite_pose("b", b)?;
    if !(0.0..=1.0).contains(&s) {
        return Err(RenderError::value(
            "s",
            format!("expected a number in [0, 1], got {s}"),
        ));
    }
    let rel = quat_wxyz(&(a.rotation.inverse() * b.rotation));
    let [w, x, y, z] = quat_exp(&(quat_log(rel) * s));
    let step = UnitQuaternion::new_normalize(Quaternion::new(w, x, y, z));
    let t = a.translation.vector * (1.0 - s) + b.translation.vector * s;
    Ok(Isometry3::from_parts(
        Translation3::from(t),
        a.rotation * step,
    ))
}
