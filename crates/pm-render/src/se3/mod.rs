//! SO(3) and SE(3): rotations, rigid poses and their Lie-group maps.
//!
//! Two faces of the same mathematics:
//!
//! - [`host`]: single poses on the CPU with nalgebra in `f64` (datasets, evaluation, tests).
//! - the functions of this module: batched tch versions that run on any device, in float32 or
//!   float64, and are differentiable through libtorch's autograd (training, evaluation of the
//!   regressed poses).
//!
//! Conventions (as everywhere in pmrs): poses are camera-to-world (`c2w`) unless named `w2c`;
//! quaternions are **wxyz** (scalar first) and unit quaternions are returned with `w >= 0`;
//! angles are in radians; a twist is `[rho, omega]` (translational part first). A batched pose
//! is `[B, 3, 4]` (`[R | t]`) or `[B, 4, 4]` (homogeneous, bottom row `[0, 0, 0, 1]`).
//!
//! Formulas, with `theta = |omega|` and `K = hat(omega)` (the cross-product matrix):
//!
//! ```text
//! exp(omega) = I + A K + B K^2                  (Rodrigues)
//! V          = I + B K + C K^2                  (left Jacobian of SO(3))
//! exp([rho, omega]) = [exp(omega) | V rho]
//! V^-1       = I - K / 2 + D K^2
//! A = sin(theta) / theta          B = (1 - cos(theta)) / theta^2
//! C = (theta - sin(theta)) / theta^3
//! D = 1 / theta^2 - cot(theta / 2) / (2 theta)  (finite up to theta = pi)
//! ```
//!
//! Each coefficient switches to its Taylor series below a small angle, so that values and
//! gradients stay finite and accurate at `theta = 0`. The logarithm of a rotation goes through
//! its quaternion, `omega = 2 atan2(|v|, w) v / |v|`, which is well conditioned everywhere,
//! including near `theta = pi`.

use crate::check;
use crate::error::{RenderError, Result};
use tch::{Kind, Tensor};

/// Taylor coefficients (in powers of `theta^2`) of `A = sin(theta) / theta`.
const SERIES_A: [f64; 4] = [1.0, -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0];
/// Taylor coefficients of `B = (1 - cos(theta)) / theta^2`.
const SERIES_B: [f64; 4] = [0.5, -1.0 / 24.0, 1.0 / 720.0, -1.0 / 40320.0];
/// Taylor coefficients of `C = (theta - sin(theta)) / theta^3`.
const SERIES_C: [f64; 4] = [1.0 / 6.0, -1.0 / 120.0, 1.0 / 5040.0, -1.0 / 362880.0];
/// Taylor coefficients of `D = 1 / theta^2 - cot(theta / 2) / (2 theta)`.
const SERIES_D: [f64; 4] = [1.0 / 12.0, 1.0 / 720.0, 1.0 / 30240.0, 1.0 / 1209600.0];
/// Taylor coefficients of `atan(u) / u` in powers of `u^2`.
const SERIES_ATAN: [f64; 5] = [1.0, -1.0 / 3.0, 1.0 / 5.0, -1.0 / 7.0, 1.0 / 9.0];
/// Taylor coefficients of `sin(theta / 2) / theta` (host quaternion exponential).
const SERIES_HALF: [f64; 4] = [0.5, -1.0 / 48.0, 1.0 / 3840.0, -1.0 / 645120.0];

/// Below this squared angle (float64) the Taylor branches are used. The series are truncated
/// after `theta^6` (error below 1e-20 there); the closed forms lose at most ~1e-12 above it.
const SMALL_SQ_F64: f64 = 1e-3;
/// The same threshold for float32, where the closed forms' cancellation is felt earlier.
const SMALL_SQ_F32: f64 = 1e-2;
/// Quaternions whose squared norm is below this cannot be normalised.
const MIN_QUAT_NORM_SQ: f64 = 1e-24;

/// Horner evaluation of `sum_k coeffs[k] x^k`.
fn series(x: f64, coeffs: &[f64]) -> f64 {
    coeffs.iter().rev().fold(0.0, |acc, c| acc * x + c)
}

// Host side (nalgebra, f64): `se3/host.rs`.
pub mod host;

// ------------------------------------------------------------------------------------------
// Batched tch versions
// ------------------------------------------------------------------------------------------

/// Which of the two batched pose layouts a tensor has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layout {
    /// `[B, 3, 4]`: `[R | t]`.
    Rt,
    /// `[B, 4, 4]`: homogeneous.
    Homogeneous,
}

impl Layout {
    fn what(self) -> &'static str {
        match self {
            Layout::Rt => "[B, 3, 4]",
            Layout::Homogeneous => "[B, 4, 4]",
        }
    }
}

fn small_sq(kind: Kind) -> f64 {
    if kind == Kind::Double {
        SMALL_SQ_F64
    } else {
        SMALL_SQ_F32
    }
}

/// Require float32 or float64 (what every op here, SVD included, supports on every device).
fn real(arg: &str, t: &Tensor) -> Result<Kind> {
    match check::kind_of(arg, t)? {
        kind @ (Kind::Float | Kind::Double) => Ok(kind),
        other => Err(RenderError::DType {
            arg: arg.to_owned(),
            expected: "torch.float32 or torch.float64".to_owned(),
            got: check::kind_name(other).to_owned(),
        }),
    }
}

/// Validate a non-empty float tensor of shape `[B, *tail]`; returns `B` and its dtype.
fn batch_arg(arg: &str, t: &Tensor, tail: &[i64], what: &str) -> Result<(i64, Kind)> {
    let size = check::ndim(arg, t, tail.len() + 1, what)?;
    if size[1..] != *tail {
        return Err(RenderError::Shape {
            arg: arg.to_owned(),
            expected: format!("shape {what}"),
            got: size,
        });
    }
    check::non_empty(arg, &size, what)?;
    Ok((size[0], real(arg, t)?))
}

/// Validate a batched pose, `[B, 3, 4]` or `[B, 4, 4]`.
fn pose_arg(arg: &str, t: &Tensor) -> Result<(i64, Kind, Layout)> {
    let what = "[B, 3, 4] or [B, 4, 4]";
    let size = check::ndim(arg, t, 3, what)?;
    let layout = match (size[1], size[2]) {
        (3, 4) => Layout::Rt,
        (4, 4) => Layout::Homogeneous,
        _ => {
            return Err(RenderError::Shape {
                arg: arg.to_owned(),
                expected: format!("shape {what}"),
                got: size,
            })
        }
    };
    check::non_empty(arg, &size, what)?;
    Ok((size[0], real(arg, t)?, layout))
}

/// Validate the second pose of a binary op against the first: same layout, dtype and device,
/// batch size equal or one of them 1 (broadcast). Returns the output batch size.
fn second_pose_arg(
    arg: &str,
    t: &Tensor,
    ref_arg: &str,
    ref_t: &Tensor,
    ref_batch: i64,
    ref_layout: Layout,
) -> Result<i64> {
    let (batch, _, layout) = pose_arg(arg, t)?;
    if layout != ref_layout {
        return Err(RenderError::Shape {
            arg: arg.to_owned(),
            expected: format!("shape {} (the layout of {ref_arg})", ref_layout.what()),
            got: t.size(),
        });
    }
    if !(batch == ref_batch || batch == 1 || ref_batch == 1) {
        let tail = if layout == Layout::Rt { "3, 4" } else { "4, 4" };
        return Err(RenderError::Shape {
            arg: arg.to_owned(),
            expected: format!(
                "shape [B, {tail}] with B = {ref_batch} (the batch size of {ref_arg}) or 1"
            ),
            got: t.size(),
        });
    }
    check::same_kind(arg, t, ref_arg, real(ref_arg, ref_t)?)?;
    check::same_device(arg, t, ref_arg, ref_t.device())?;
    Ok(batch.max(ref_batch))
}

/// Horner evaluation of a series in the tensor `x`.
fn series_t(x: &Tensor, coeffs: &[f64]) -> Result<Tensor> {
    let mut acc = x.f_zeros_like()?;
    for c in coeffs.iter().rev() {
        acc = acc.f_mul(x)?.f_add_scalar(*c)?;
    }
    Ok(acc)
}

/// A coefficient of `theta2`: `exact(theta, theta2)` above the small-angle threshold, the
/// Taylor series below it. Each branch only ever sees values from its own region (the other
/// entries replaced by harmless constants), so no NaN or inf leaks into values or gradients.
fn coefficient_t(
    theta2: &Tensor,
    kind: Kind,
    exact: impl FnOnce(&Tensor, &Tensor) -> Result<Tensor>,
    coeffs: &[f64],
) -> Result<Tensor> {
    let is_small = theta2.f_lt(small_sq(kind))?;
    let is_large = is_small.f_logical_not()?;
    let theta2_large = theta2.f_where_scalarother(&is_large, 1.0)?;
    let theta2_small = theta2.f_where_scalarother(&is_small, 0.0)?;
    let exact = exact(&theta2_large.f_sqrt()?, &theta2_large)?;
    Ok(series_t(&theta2_small, coeffs)?.f_where_self(&is_small, &exact)?)
}

/// `[B, 3, 3]` from nine `[B]` tensors in row-major order.
fn mat3(entries: &[&Tensor; 9]) -> Result<Tensor> {
    Ok(Tensor::f_stack(entries, 1)?.f_reshape([-1, 3, 3])?)
}

/// The nine `[B]` entries of `[B, 3, 3]`, row-major.
fn entries3(m: &Tensor) -> Result<Vec<Tensor>> {
    Ok(m.f_reshape([-1, 9])?.f_unbind(1)?)
}

/// Cross-product matrices `[B, 3, 3]` of vectors `[B, 3]`.
fn hat_t(v: &Tensor) -> Result<Tensor> {
    let c = v.f_unbind(1)?;
    let (x, y, z) = (&c[0], &c[1], &c[2]);
    let zero = x.f_zeros_like()?;
    let (nx, ny, nz) = (x.f_neg()?, y.f_neg()?, z.f_neg()?);
    mat3(&[&zero, &nz, y, z, &zero, &nx, &ny, x, &zero])
}

/// Squared norm along dim 1, keeping it: `[B, n] -> [B, 1]`.
fn norm2(v: &Tensor) -> Result<Tensor> {
    Ok(v.f_square()?.f_sum_dim_intlist(1, true, None)?)
}

fn eye3(kind: Kind, like: &Tensor) -> Result<Tensor> {
    Ok(Tensor::f_eye(3, (kind, like.device()))?)
}

/// Append the bottom row `[0, 0, 0, 1]`: `[B, 3, 4] -> [B, 4, 4]`.
fn homogeneous(rt: &Tensor, kind: Kind) -> Result<Tensor> {
    let batch = rt.size()[0];
    let row = Tensor::f_from_slice(&[0.0f64, 0.0, 0.0, 1.0])?
        .f_to_kind(kind)?
        .f_to_device(rt.device())?
        .f_view([1, 1, 4])?
        .f_expand([batch, 1, 4], false)?;
    Ok(Tensor::f_cat(&[rt, &row], 1)?)
}

/// Rotation block `[B, 3, 3]` and translation column `[B, 3, 1]` of a pose.
fn split_pose(pose: &Tensor) -> Result<(Tensor, Tensor)> {
    let top = pose.f_narrow(1, 0, 3)?;
    Ok((top.f_narrow(2, 0, 3)?, top.f_narrow(2, 3, 1)?))
}

/// `[R | t]` in the requested layout.
fn join_pose(rot: &Tensor, t: &Tensor, kind: Kind, layout: Layout) -> Result<Tensor> {
    let rt = Tensor::f_cat(&[rot, t], 2)?;
    match layout {
        Layout::Rt => Ok(rt),
        Layout::Homogeneous => homogeneous(&rt, kind),
    }
}

fn quat_to_matrix_unit(q: &Tensor) -> Result<Tensor> {
    let c = q.f_unbind(1)?;
    let (w, x, y, z) = (&c[0], &c[1], &c[2], &c[3]);
    let p = |a: &Tensor, b: &Tensor| -> Result<Tensor> { Ok(a.f_mul(b)?) };
    let (xx, yy, zz) = (p(x, x)?, p(y, y)?, p(z, z)?);
    let (xy, xz, yz) = (p(x, y)?, p(x, z)?, p(y, z)?);
    let (wx, wy, wz) = (p(w, x)?, p(w, y)?, p(w, z)?);
    // 1 - 2 (a + b)
    let diag = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
        Ok(a.f_add(b)?.f_mul_scalar(-2.0)?.f_add_scalar(1.0)?)
    };
    let off = |a: &Tensor, b: &Tensor, sign: f64| -> Result<Tensor> {
        Ok(a.f_add(&b.f_mul_scalar(sign)?)?.f_mul_scalar(2.0)?)
    };
    mat3(&[
        &diag(&yy, &zz)?,
        &off(&xy, &wz, -1.0)?,
        &off(&xz, &wy, 1.0)?,
        &off(&xy, &wz, 1.0)?,
        &diag(&xx, &zz)?,
        &off(&yz, &wx, -1.0)?,
        &off(&xz, &wy, -1.0)?,
        &off(&yz, &wx, 1.0)?,
        &diag(&xx, &yy)?,
    ])
}

/// Batched Shepperd's method, differentiable: all four branches, each divided by its own
/// (floored) denominator, and the one with the largest denominator picked per element.
fn matrix_to_quat_t(rot: &Tensor) -> Result<Tensor> {
    let e = entries3(rot)?;
    let [m00, m01, m02, m10, m11, m12, m20, m21, m22] = e.as_slice() else {
        return Err(RenderError::value("rot", "expected 9 entries per matrix"));
    };
    // 1 + s0 m00 + s1 m11 + s2 m22
    let lin = |s0: f64, s1: f64, s2: f64| -> Result<Tensor> {
        Ok(m00
            .f_mul_scalar(s0)?
            .f_add(&m11.f_mul_scalar(s1)?)?
            .f_add(&m22.f_mul_scalar(s2)?)?
            .f_add_scalar(1.0)?)
    };
    // x_k = 4 q_k^2
    let x = Tensor::f_stack(
        &[
            lin(1.0, 1.0, 1.0)?,
            lin(1.0, -1.0, -1.0)?,
            lin(-1.0, 1.0, -1.0)?,
            lin(-1.0, -1.0, 1.0)?,
        ],
        1,
    )?;
    // 2 |q_k| = sqrt(max(x_k, 0)), with a gradient that is finite (zero) where x_k <= 0.
    let positive = x.f_gt(0.0)?;
    let q_abs = x
        .f_where_scalarother(&positive, 1.0)?
        .f_sqrt()?
        .f_where_scalarother(&positive, 0.0)?;
    let sq = q_abs.f_square()?.f_unbind(1)?;
    let a = m21.f_sub(m12)?; // 4 w x
    let b = m02.f_sub(m20)?; // 4 w y
    let c = m10.f_sub(m01)?; // 4 w z
    let d = m10.f_add(m01)?; // 4 x y
    let f = m02.f_add(m20)?; // 4 x z
    let g = m12.f_add(m21)?; // 4 y z
    let row = |r: [&Tensor; 4]| -> Result<Tensor> { Ok(Tensor::f_stack(&r, 1)?) };
    // Row k is 4 q_k q.
    let by_k = Tensor::f_stack(
        &[
            row([&sq[0], &a, &b, &c])?,
            row([&a, &sq[1], &d, &f])?,
            row([&b, &d, &sq[2], &g])?,
            row([&c, &f, &g, &sq[3]])?,
        ],
        1,
    )?;
    let denom = q_abs.f_clamp_min(0.1)?.f_mul_scalar(2.0)?.f_unsqueeze(2)?;
    let candidates = by_k.f_div(&denom)?;
    let batch = rot.size()[0];
    let best = q_abs
        .f_argmax(1, true)?
        .f_view([batch, 1, 1])?
        .f_expand([batch, 1, 4], false)?;
    let q = candidates.f_gather(1, &best, false)?.f_squeeze_dim(1)?;
    let q = q.f_div(&norm2(&q)?.f_sqrt()?.f_clamp_min(1e-12)?)?;
    let w = q.f_narrow(1, 0, 1)?;
    let sign = w.f_ones_like()?.f_where_scalarother(&w.f_ge(0.0)?, -1.0)?;
    Ok(q.f_mul(&sign)?)
}

/// Rotation vectors `[B, 3]` of unit quaternions `[B, 4]` with `w >= 0`.
fn quat_log_t(q: &Tensor, kind: Kind) -> Result<Tensor> {
    let w = q.f_narrow(1, 0, 1)?;
    let v = q.f_narrow(1, 1, 3)?;
    let n2 = norm2(&v)?;
    let is_small = n2.f_lt(small_sq(kind))?;
    let is_large = is_small.f_logical_not()?;
    // 2 atan2(n, w) / n, exact where n is not small ...
    let n_large = n2.f_where_scalarother(&is_large, 1.0)?.f_sqrt()?;
    let exact = n_large.f_atan2(&w)?.f_mul_scalar(2.0)?.f_div(&n_large)?;
    // ... and (2 / w) atan(u) / u with u = n / w (w ~ 1) where it is.
    let w_small = w.f_where_scalarother(&is_small, 1.0)?;
    let u2 = n2
        .f_where_scalarother(&is_small, 0.0)?
        .f_div(&w_small.f_square()?)?;
    let taylor = series_t(&u2, &SERIES_ATAN)?
        .f_mul_scalar(2.0)?
        .f_div(&w_small)?;
    Ok(v.f_mul(&taylor.f_where_self(&is_small, &exact)?)?)
}

/// What [`so3_exp_t`] computes on the way, reused by the SE(3) exponential.
struct So3Exp {
    /// The rotations `[B, 3, 3]`.
    rot: Tensor,
    /// `hat(omega)`, `[B, 3, 3]`.
    k: Tensor,
    /// `hat(omega)^2`, `[B, 3, 3]`.
    k2: Tensor,
    /// `theta^2`, `[B, 1]`.
    theta2: Tensor,
    /// The coefficient `B`, `[B, 1]`.
    b: Tensor,
}

/// SO(3) exponential `[B, 3] -> [B, 3, 3]`, without validation.
fn so3_exp_t(omega: &Tensor, kind: Kind) -> Result<So3Exp> {
    let theta2 = norm2(omega)?;
    let a = coefficient_t(&theta2, kind, |t, _| Ok(t.f_sin()?.f_div(t)?), &SERIES_A)?;
    let b = coefficient_t(&theta2, kind, coefficient_b, &SERIES_B)?;
    let k = hat_t(omega)?;
    let k2 = k.f_matmul(&k)?;
    let a3 = a.f_unsqueeze(2)?;
    let b3 = b.f_unsqueeze(2)?;
    let rot = eye3(kind, omega)?
        .f_add(&k.f_mul(&a3)?)?
        .f_add(&k2.f_mul(&b3)?)?;
    Ok(So3Exp {
        rot,
        k,
        k2,
        theta2,
        b,
    })
}

/// `B = (1 - cos(theta)) / theta^2 = 2 sin(theta / 2)^2 / theta^2` (no cancellation).
fn coefficient_b(theta: &Tensor, theta2: &Tensor) -> Result<Tensor> {
    Ok(theta
        .f_mul_scalar(0.5)?
        .f_sin()?
        .f_square()?
        .f_mul_scalar(2.0)?
        .f_div(theta2)?)
}

/// Rotation matrices `[B, 3, 3]` of wxyz quaternions `quat` `[B, 4]` (normalised first, so any
/// non-zero scale is accepted; `q` and `-q` give the same rotation).
///
/// Differentiable; float32 or float64 on any device.
///
/// Errors: shape or dtype of `quat`, NaN or inf in it, or a quaternion of norm below 1e-12.
pub fn quat_to_matrix(quat: &Tensor) -> Result<Tensor> {
    batch_arg("quat", quat, &[4], "[B, 4]")?;
    check::finite("quat", quat, None)?;
    let n2 = norm2(quat)?;
    let min = tch::no_grad(|| n2.f_min())?.f_double_value(&[])?;
    if min < MIN_QUAT_NORM_SQ {
        return Err(RenderError::value(
            "quat",
            format!(
                "contains a quaternion of norm {:e}, which cannot be normalised (expected \
                 norm > 1e-12)",
                min.sqrt()
            ),
        ));
    }
    quat_to_matrix_unit(&quat.f_div(&n2.f_sqrt()?)?)
}

/// Unit wxyz quaternions `[B, 4]` of rotation matrices `rot` `[B, 3, 3]`, with `w >= 0` (for
/// half turns, `w = 0`, either of the two opposite quaternions may come back).
///
/// Robust everywhere (per element the Shepperd branch with the largest denominator) and
/// differentiable. `rot` is assumed to be a rotation; project arbitrary matrices with
/// [`project_to_so3`] first.
///
/// Errors: shape or dtype of `rot`.
pub fn matrix_to_quat(rot: &Tensor) -> Result<Tensor> {
    batch_arg("rot", rot, &[3, 3], "[B, 3, 3]")?;
    check::finite("rot", rot, None)?;
    matrix_to_quat_t(rot)
}

/// SO(3) exponential: rotation matrices `[B, 3, 3]` of rotation vectors `axis_angle` `[B, 3]`
/// (angle `|v|` in radians about `v / |v|`), by Rodrigues' formula with a Taylor branch at
/// small angles, so that values and gradients are exact and finite at zero.
///
/// Errors: shape or dtype of `axis_angle`.
pub fn axis_angle_to_matrix(axis_angle: &Tensor) -> Result<Tensor> {
    let (_, kind) = batch_arg("axis_angle", axis_angle, &[3], "[B, 3]")?;
    check_angles("axis_angle", axis_angle)?;
    Ok(so3_exp_t(axis_angle, kind)?.rot)
}

/// SO(3) logarithm: rotation vectors `[B, 3]` of rotation matrices `rot` `[B, 3, 3]`, angle in
/// `[0, pi]` (at exactly `pi` either of the two opposite vectors may come back). Goes through
/// the quaternion, so it is accurate near 0 and near `pi`; differentiable except at `pi`.
/// `rot` is assumed to be a rotation (see [`project_to_so3`]).
///
/// Errors: shape or dtype of `rot`.
pub fn matrix_to_axis_angle(rot: &Tensor) -> Result<Tensor> {
    let (_, kind) = batch_arg("rot", rot, &[3, 3], "[B, 3, 3]")?;
    quat_log_t(&matrix_to_quat_t(rot)?, kind)
}

/// Inverse poses, `[R | t] -> [R^T | -R^T t]`, for `pose` `[B, 3, 4]` or `[B, 4, 4]` (same
/// layout out; the bottom row of a 4x4 input is taken to be `[0, 0, 0, 1]` and written exactly).
/// Turns `c2w` into `w2c` and back. The rotation block is assumed to be a rotation.
///
/// Errors: shape or dtype of `pose`.
pub fn se3_inverse(pose: &Tensor) -> Result<Tensor> {
    let (_, kind, layout) = pose_arg("pose", pose)?;
    let (rot, t) = split_pose(pose)?;
    let rot_t = rot.f_transpose(1, 2)?;
    let t_inv = rot_t.f_matmul(&t)?.f_neg()?;
    join_pose(&rot_t, &t_inv, kind, layout)
}

/// Compositions `a ∘ b` (apply `b` first): `[R_a R_b | R_a t_b + t_a]`. `a` and `b` are both
/// `[B, 3, 4]` or both `[B, 4, 4]`; a batch of size 1 broadcasts against the other. The
/// output has their layout and the larger batch.
///
/// Errors: shapes, dtypes (alike) or devices (alike) of `a` and `b`.
pub fn se3_compose(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (batch_a, kind, layout) = pose_arg("a", a)?;
    second_pose_arg("b", b, "a", a, batch_a, layout)?;
    let (rot_a, t_a) = split_pose(a)?;
    let (rot_b, t_b) = split_pose(b)?;
    let rot = rot_a.f_matmul(&rot_b)?;
    let t = rot_a.f_matmul(&t_b)?.f_add(&t_a)?;
    join_pose(&rot, &t, kind, layout)
}

/// The rotations nearest to `m` `[B, 3, 3]` in the Frobenius norm: `U diag(1, 1, d) V^T` from
/// the SVD `m = U S V^T` (libtorch's, on the tensor's device), with `d = det(U V^T)` so that
/// the result is a proper rotation. This is how the 3x4 poses regressed by the APR are made
/// rigid for evaluation.
///
/// Differentiable where the singular values of `m` are distinct (libtorch's SVD backward is
/// undefined for repeated ones, e.g. at an exact rotation).
///
/// Errors: shape or dtype of `m`, NaN or inf in it.
pub fn project_to_so3(m: &Tensor) -> Result<Tensor> {
    let (batch, kind) = batch_arg("m", m, &[3, 3], "[B, 3, 3]")?;
    check::finite("m", m, None)?;
    let (u, _s, v) = m.f_svd(true, true)?;
    let v_t = v.f_transpose(1, 2)?;
    // det(U V^T) is +-1 and locally constant: no gradient through it.
    let d = tch::no_grad(|| -> Result<Tensor> {
        Ok(u.f_matmul(&v_t)?.f_det()?.f_sign()?.f_view([batch, 1, 1])?)
    })?;
    let ones = Tensor::f_ones([batch, 1, 2], (kind, m.device()))?;
    let scale = Tensor::f_cat(&[&ones, &d], 2)?;
    Ok(u.f_mul(&scale)?.f_matmul(&v_t)?)
}

/// `[B, 12] -> [B, 3, 4]`: the flat poses regressed by the APR, row-major `[R | t]`
/// (`[r00, r01, r02, t0, r10, r11, r12, t1, r20, r21, r22, t2]`). No projection is made: see
/// [`project_to_so3`].
///
/// Errors: shape or dtype of `pose12`.
pub fn pose12_to_matrix(pose12: &Tensor) -> Result<Tensor> {
    batch_arg("pose12", pose12, &[12], "[B, 12]")?;
    Ok(pose12.f_reshape([-1, 3, 4])?)
}

/// Largest rotation angle the exponentials accept (radians; about 1600 turns). Beyond it an
/// angle is a unit error (degrees, or a diverged optimiser), and in float32 its rotation would
/// be mostly rounding.
pub const MAX_ANGLE_RAD: f64 = 1e4;

/// Rotation vectors `[B, 3]`: finite, each angle at most [`MAX_ANGLE_RAD`].
fn check_angles(arg: &str, omega: &Tensor) -> Result<()> {
    check::finite(arg, omega, None)?;
    if omega.size()[0] == 0 {
        return Ok(());
    }
    let angle = tch::no_grad(|| {
        omega
            .f_to_kind(Kind::Double)?
            .f_square()?
            .f_sum_dim_intlist(1, false, Kind::Double)?
            .f_max()
    })?
    .f_double_value(&[])?
    .sqrt();
    if angle > MAX_ANGLE_RAD {
        return Err(RenderError::value(
            arg,
            format!(
                "rotation angle {angle:e} rad exceeds {MAX_ANGLE_RAD:e} rad (a unit error: \
                 radians expected)"
            ),
        ));
    }
    Ok(())
}

/// SE(3) exponential: homogeneous poses `[B, 4, 4]` of twists `twist` `[B, 6]` =
/// `[rho, omega]`: rotation `exp(omega)`, translation `V rho` with `V` the left Jacobian
/// (see the module documentation). Exact and differentiable at `omega = 0`.
///
/// Errors: shape or dtype of `twist`, NaN or inf in it, an angle above [`MAX_ANGLE_RAD`].
pub fn se3_exp(twist: &Tensor) -> Result<Tensor> {
    let (_, kind) = batch_arg("twist", twist, &[6], "[B, 6]")?;
    let rho = twist.f_narrow(1, 0, 3)?;
    let omega = twist.f_narrow(1, 3, 3)?;
    check::finite("twist", twist, None)?;
    check_angles("twist", &omega)?;
    let So3Exp {
        rot,
        k,
        k2,
        theta2,
        b,
    } = so3_exp_t(&omega, kind)?;
    let c = coefficient_t(
        &theta2,
        kind,
        |t, t2| Ok(t.f_sub(&t.f_sin()?)?.f_div(&t2.f_mul(t)?)?),
        &SERIES_C,
    )?;
    let v = eye3(kind, twist)?
        .f_add(&k.f_mul(&b.f_unsqueeze(2)?)?)?
        .f_add(&k2.f_mul(&c.f_unsqueeze(2)?)?)?;
    let t = v.f_matmul(&rho.f_unsqueeze(2)?)?;
    join_pose(&rot, &t, kind, Layout::Homogeneous)
}

/// SE(3) logarithm: twists `[B, 6]` = `[rho, omega]` of poses `pose` `[B, 3, 4]` or
/// `[B, 4, 4]`, with `|omega|` in `[0, pi]` and `rho = V^-1 t`; the inverse of [`se3_exp`].
/// The rotation block is assumed to be a rotation.
///
/// Errors: shape or dtype of `pose`.
pub fn se3_log(pose: &Tensor) -> Result<Tensor> {
    let (_, kind, _) = pose_arg("pose", pose)?;
    let (rot, t) = split_pose(pose)?;
    let omega = quat_log_t(&matrix_to_quat_t(&rot)?, kind)?;
    let theta2 = norm2(&omega)?;
    let d = coefficient_t(
        &theta2,
        kind,
        |t, t2| {
            let half = t.f_mul_scalar(0.5)?;
            let cot_term = half
                .f_cos()?
                .f_div(&half.f_sin()?.f_mul(t)?.f_mul_scalar(2.0)?)?;
            Ok(t2.f_reciprocal()?.f_sub(&cot_term)?)
        },
        &SERIES_D,
    )?;
    let k = hat_t(&omega)?;
    let k2 = k.f_matmul(&k)?;
    let v_inv = eye3(kind, pose)?
        .f_sub(&k.f_mul_scalar(0.5)?)?
        .f_add(&k2.f_mul(&d.f_unsqueeze(2)?)?)?;
    let rho = v_inv.f_matmul(&t)?.f_squeeze_dim(2)?;
    Ok(Tensor::f_cat(&[&rho, &omega], 1)?)
}

/// Interpolation between poses `a` (`s = 0`) and `b` (`s = 1`): the rotation along the
/// shortest geodesic, `R_a exp(s log(R_a^T R_b))` (slerp), the translation linearly,
/// `(1 - s) t_a + s t_b`. `a` and `b` are both `[B, 3, 4]` or both `[B, 4, 4]` (a batch of 1
/// broadcasts); `s` is a scalar tensor, `[1]` or `[B]`, each entry in `[0, 1]`.
/// Differentiable in `a`, `b` and `s` (except where the relative rotation is a half turn).
///
/// Errors: shapes, dtypes or devices of `a`, `b`, `s`; `s` outside `[0, 1]` or not finite.
pub fn interpolate(a: &Tensor, b: &Tensor, s: &Tensor) -> Result<Tensor> {
    let (batch_a, kind, layout) = pose_arg("a", a)?;
    let batch = second_pose_arg("b", b, "a", a, batch_a, layout)?;
    let s_size = s.size();
    let s_ok = s_size.is_empty() || s_size == [1] || s_size == [batch];
    if !s_ok {
        return Err(RenderError::Shape {
            arg: "s".to_owned(),
            expected: format!("a scalar, shape [1] or shape [{batch}] (the batch size)"),
            got: s_size,
        });
    }
    check::same_kind("s", s, "a", kind)?;
    check::same_device("s", s, "a", a.device())?;
    check::finite("s", s, Some(0.0))?;
    let hi = tch::no_grad(|| s.f_max())?.f_double_value(&[])?;
    if hi > 1.0 {
        return Err(RenderError::value(
            "s",
            format!("expected all entries <= 1, found {hi}"),
        ));
    }
    let s_col = s.f_reshape([-1, 1])?;
    let (rot_a, t_a) = split_pose(a)?;
    let (rot_b, t_b) = split_pose(b)?;
    let rel = rot_a.f_transpose(1, 2)?.f_matmul(&rot_b)?;
    let omega = quat_log_t(&matrix_to_quat_t(&rel)?, kind)?;
    let step = so3_exp_t(&omega.f_mul(&s_col)?, kind)?.rot;
    let rot = rot_a.f_matmul(&step)?;
    let t = t_a.f_add(&t_b.f_sub(&t_a)?.f_mul(&s_col.f_unsqueeze(2)?)?)?;
    join_pose(&rot, &t, kind, layout)
}

#[cfg(test)]
mod tests {
    use super::host;
    use super::*;
    use approx::assert_abs_diff_eq;
    use nalgebra::{Isometry3, Matrix3, Matrix4, Quaternion, UnitQuaternion, Vector3, Vector6};
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::{FRAC_PI_2, PI};
    use tch::Device;

    // ---------------------------------------------------------------- strategies, helpers

    fn quat_strategy() -> impl Strategy<Value = [f64; 4]> {
        prop::array::uniform4(-1.0f64..1.0).prop_filter("norm not too small", |q| {
            q.iter().map(|v| v * v).sum::<f64>() > 1e-2
        })
    }

    fn axis_strategy() -> impl Strategy<Value = Vector3<f64>> {
        prop::array::uniform3(-1.0f64..1.0)
            .prop_filter("norm not too small", |v| {
                v.iter().map(|x| x * x).sum::<f64>() > 1e-2
            })
            .prop_map(|v| Vector3::from(v).normalize())
    }

    /// Rotation vectors with angles in `[0, max)`, a third of them tiny.
    fn rotvec_strategy(max: f64) -> impl Strategy<Value = Vector3<f64>> {
        let angle = prop_oneof![0.0f64..1e-6, 0.0f64..max, 0.0f64..max];
        (axis_strategy(), angle).prop_map(|(axis, angle)| axis * angle)
    }

    fn pose_strategy() -> impl Strategy<Value = Isometry3<f64>> {
        (quat_strategy(), prop::array::uniform3(-10.0f64..10.0)).prop_map(|(q, t)| {
            let rot = host::unit_quaternion(q).expect("valid quaternion");
            Isometry3::from_parts(Vector3::from(t).into(), rot)
        })
    }

    fn nalgebra_rot(q: [f64; 4]) -> Matrix3<f64> {
        UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
            .to_rotation_matrix()
            .into_inner()
    }

    fn max_abs_diff_m3(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
        (a - b).abs().max()
    }

    fn max_abs_diff_m4(a: &Matrix4<f64>, b: &Matrix4<f64>) -> f64 {
        (a - b).abs().max()
    }

    /// Compare quaternions up to the sign (only ambiguous for w = 0).
    fn quat_close(a: [f64; 4], b: [f64; 4], eps: f64) -> bool {
        let same = a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= eps);
        let opposite = a.iter().zip(&b).all(|(x, y)| (x + y).abs() <= eps);
        same || opposite
    }

    fn rotz(angle: f64) -> Matrix3<f64> {
        let (s, c) = angle.sin_cos();
        Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
    }

    // ---------------------------------------------------------------- host: properties

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]

        #[test]
        fn quat_matrix_round_trip(q in quat_strategy()) {
            let r = host::quat_to_matrix(q).expect("quat_to_matrix");
            prop_assert!(host::is_rotation(&r, 1e-12));
            prop_assert!(max_abs_diff_m3(&r, &nalgebra_rot(q)) < 1e-12);
            let back = host::matrix_to_quat(&r).expect("matrix_to_quat");
            prop_assert!(back[0] >= 0.0);
            let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            prop_assert!(quat_close(back, q.map(|v| v / n), 1e-12), "{back:?} vs {q:?}");
            let r2 = host::quat_to_matrix(back).expect("quat_to_matrix");
            prop_assert!(max_abs_diff_m3(&r, &r2) < 1e-12);
        }

        #[test]
        fn axis_angle_round_trip(v in rotvec_strategy(PI - 1e-6)) {
            let r = host::axis_angle_to_matrix(&v).expect("axis_angle_to_matrix");
            let want = nalgebra::Rotation3::new(v).into_inner();
            prop_assert!(max_abs_diff_m3(&r, &want) < 1e-12);
            prop_assert!(host::is_rotation(&r, 1e-12));
            let back = host::matrix_to_axis_angle(&r).expect("matrix_to_axis_angle");
            prop_assert!((back - v).abs().max() < 1e-9, "{back:?} vs {v:?}");
        }

        #[test]
        fn quat_and_axis_angle_agree(q in quat_strategy()) {
            let r = host::quat_to_matrix(q).expect("quat_to_matrix");
            let v = host::matrix_to_axis_angle(&r).expect("log");
            prop_assert!(v.norm() <= PI + 1e-12);
            let r2 = host::axis_angle_to_matrix(&v).expect("exp");
            prop_assert!(max_abs_diff_m3(&r, &r2) < 1e-12);
            let want = host::unit_quaternion(q).expect("q").scaled_axis();
            // Equal unless the angle is pi (then +-).
            prop_assert!((v - want).abs().max() < 1e-9 || (v + want).abs().max() < 1e-9);
        }

        #[test]
        fn se3_exp_of_log_is_identity(pose in pose_strategy()) {
            let twist = host::se3_log(&pose).expect("log");
            let back = host::se3_exp(&twist).expect("exp");
            prop_assert!(
                max_abs_diff_m4(&back.to_homogeneous(), &pose.to_homogeneous()) < 1e-9
            );
        }

        #[test]
        fn se3_log_of_exp_is_identity(
            omega in rotvec_strategy(PI - 1e-3),
            rho in prop::array::uniform3(-5.0f64..5.0),
        ) {
            let twist = Vector6::new(rho[0], rho[1], rho[2], omega.x, omega.y, omega.z);
            let pose = host::se3_exp(&twist).expect("exp");
            let back = host::se3_log(&pose).expect("log");
            prop_assert!((back - twist).abs().max() < 1e-8, "{back:?} vs {twist:?}");
        }

        #[test]
        fn pose_times_inverse_is_identity(pose in pose_strategy()) {
            let inv = host::se3_inverse(&pose);
            let eye = Matrix4::identity();
            let left = host::se3_compose(&pose, &inv).to_homogeneous();
            let right = host::se3_compose(&inv, &pose).to_homogeneous();
            prop_assert!(max_abs_diff_m4(&left, &eye) < 1e-12);
            prop_assert!(max_abs_diff_m4(&right, &eye) < 1e-12);
            // Through the matrices as well.
            let m = pose.to_homogeneous();
            let minv = m.try_inverse().expect("invertible");
            prop_assert!(max_abs_diff_m4(&inv.to_homogeneous(), &minv) < 1e-10);
        }

        #[test]
        fn projection_fixes_rotations_and_repairs_noisy_ones(
            q in quat_strategy(),
            noise in prop::array::uniform9(-0.1f64..0.1),
        ) {
            let r = host::quat_to_matrix(q).expect("q");
            let p = host::project_to_so3(&r).expect("project");
            prop_assert!(max_abs_diff_m3(&p, &r) < 1e-12);
            let noisy = r + Matrix3::from_row_slice(&noise);
            let p = host::project_to_so3(&noisy).expect("project");
            prop_assert!(host::is_rotation(&p, 1e-12));
            // Nearest rotation: at least as close as the original one.
            prop_assert!((noisy - p).norm() <= (noisy - r).norm() + 1e-12);
            // An improper input still gives a proper rotation.
            let p = host::project_to_so3(&(-noisy)).expect("project");
            prop_assert!(host::is_rotation(&p, 1e-12));
        }

        #[test]
        fn interpolation_follows_the_geodesic(
            a in pose_strategy(),
            b in pose_strategy(),
            s in 0.0f64..1.0,
        ) {
            let at0 = host::interpolate(&a, &b, 0.0).expect("s = 0");
            let at1 = host::interpolate(&a, &b, 1.0).expect("s = 1");
            prop_assert!(max_abs_diff_m4(&at0.to_homogeneous(), &a.to_homogeneous()) < 1e-12);
            prop_assert!(max_abs_diff_m4(&at1.to_homogeneous(), &b.to_homogeneous()) < 1e-9);
            let mid = host::interpolate(&a, &b, s).expect("s");
            let total = a.rotation.angle_to(&b.rotation);
            prop_assert!((a.rotation.angle_to(&mid.rotation) - s * total).abs() < 1e-9);
            prop_assert!((mid.rotation.angle_to(&b.rotation) - (1.0 - s) * total).abs() < 1e-9);
            let t = a.translation.vector * (1.0 - s) + b.translation.vector * s;
            prop_assert!((mid.translation.vector - t).abs().max() < 1e-12);
        }
    }

    // ---------------------------------------------------------------- host: closed forms

    #[test]
    fn ninety_degrees_about_z() {
        let h = FRAC_PI_2 / 2.0;
        let q = [h.cos(), 0.0, 0.0, h.sin()];
        let want = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        let r = host::quat_to_matrix(q).expect("q");
        assert!(max_abs_diff_m3(&r, &want) < 1e-15);
        // Rotates x onto y (right-handed).
        assert_abs_diff_eq!(r * Vector3::x(), Vector3::y(), epsilon = 1e-15);
        let back = host::matrix_to_quat(&want).expect("quat");
        assert_abs_diff_eq!(back.as_slice(), q.as_slice(), epsilon = 1e-15);
        let v = host::matrix_to_axis_angle(&want).expect("log");
        assert_abs_diff_eq!(v, Vector3::new(0.0, 0.0, FRAC_PI_2), epsilon = 1e-15);
        let r = host::axis_angle_to_matrix(&Vector3::new(0.0, 0.0, FRAC_PI_2)).expect("exp");
        assert!(max_abs_diff_m3(&r, &want) < 1e-15);
    }

    #[test]
    fn half_turns() {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let cases: [(Vector3<f64>, Matrix3<f64>); 4] = [
            (
                Vector3::x(),
                Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)),
            ),
            (
                Vector3::y(),
                Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, -1.0)),
            ),
            (
                Vector3::z(),
                Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0)),
            ),
            // About (1, 1, 0) / sqrt 2: R = 2 a a^T - I.
            (
                Vector3::new(s, s, 0.0),
                Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0),
            ),
        ];
        for (axis, want) in cases {
            let r = host::axis_angle_to_matrix(&(axis * PI)).expect("exp");
            assert!(max_abs_diff_m3(&r, &want) < 1e-15, "{r} vs {want}");
            let q = host::matrix_to_quat(&want).expect("quat");
            assert!(quat_close(q, [0.0, axis.x, axis.y, axis.z], 1e-15), "{q:?}");
            let v = host::matrix_to_axis_angle(&want).expect("log");
            assert!(
                (v - axis * PI).abs().max() < 1e-12 || (v + axis * PI).abs().max() < 1e-12,
                "{v:?}"
            );
            // Just below pi the sign is determined.
            let near = axis * (PI - 1e-7);
            let r = host::axis_angle_to_matrix(&near).expect("exp");
            let v = host::matrix_to_axis_angle(&r).expect("log");
            assert!((v - near).abs().max() < 1e-12, "{v:?} vs {near:?}");
        }
    }

    #[test]
    fn tiny_and_zero_angles() {
        for angle in [0.0, 1e-300, 1e-12, 1e-6, 1e-3, 0.031, 0.032] {
            let v = Vector3::new(0.6, -0.8, 0.0) * angle;
            let r = host::axis_angle_to_matrix(&v).expect("exp");
            let want = nalgebra::Rotation3::new(v).into_inner();
            let err = max_abs_diff_m3(&r, &want);
            assert!(err < 1e-15, "angle {angle}: {err:e}");
            let back = host::matrix_to_axis_angle(&r).expect("log");
            assert!((back - v).abs().max() < 1e-15, "angle {angle}: {back:?}");
        }
    }

    #[test]
    fn se3_exp_closed_form_screw() {
        // omega = pi/2 about z, rho = x: t = V rho = (2/pi, 2/pi, 0).
        let twist = Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, FRAC_PI_2);
        let pose = host::se3_exp(&twist).expect("exp");
        let r = pose.rotation.to_rotation_matrix().into_inner();
        assert!(max_abs_diff_m3(&r, &rotz(FRAC_PI_2)) < 1e-15);
        let t = pose.translation.vector;
        assert_abs_diff_eq!(t, Vector3::new(2.0 / PI, 2.0 / PI, 0.0), epsilon = 1e-15);
        // Pure translation.
        let pose = host::se3_exp(&Vector6::new(1.0, 2.0, 3.0, 0.0, 0.0, 0.0)).expect("exp");
        assert_abs_diff_eq!(
            pose.translation.vector,
            Vector3::new(1.0, 2.0, 3.0),
            epsilon = 1e-15
        );
        assert_abs_diff_eq!(pose.rotation.angle(), 0.0, epsilon = 1e-15);
        // Against the matrix exponential of the 4x4 twist matrix.
        let twist = Vector6::new(0.3, -1.2, 0.7, 0.4, -2.0, 1.1);
        let mut xi = Matrix4::zeros();
        xi.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&host::hat(&Vector3::new(0.4, -2.0, 1.1)));
        xi.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&Vector3::new(0.3, -1.2, 0.7));
        let want = xi.exp();
        let got = host::se3_exp(&twist).expect("exp").to_homogeneous();
        assert!(max_abs_diff_m4(&got, &want) < 1e-12, "{got} vs {want}");
    }

    #[test]
    fn interpolation_midpoint_about_z() {
        let a = Isometry3::identity();
        let b = host::isometry_from_parts(&rotz(FRAC_PI_2), &Vector3::new(2.0, 0.0, 0.0))
            .expect("pose");
        let mid = host::interpolate(&a, &b, 0.5).expect("mid");
        let r = mid.rotation.to_rotation_matrix().into_inner();
        assert!(max_abs_diff_m3(&r, &rotz(FRAC_PI_2 / 2.0)) < 1e-15);
        assert_abs_diff_eq!(
            mid.translation.vector,
            Vector3::new(1.0, 0.0, 0.0),
            epsilon = 1e-15
        );
    }

    #[test]
    fn matrix_conversions() {
        let pose =
            host::isometry_from_parts(&rotz(0.3), &Vector3::new(1.0, 2.0, 3.0)).expect("pose");
        let m = pose.to_homogeneous();
        let back = host::isometry_from_matrix(&m).expect("from matrix");
        assert!(max_abs_diff_m4(&back.to_homogeneous(), &m) < 1e-15);
        let q = host::quat_wxyz(&pose.rotation);
        assert!(q[0] >= 0.0);
        let flipped = UnitQuaternion::new_unchecked(-*pose.rotation.quaternion());
        assert_eq!(host::quat_wxyz(&flipped), q);
        assert!(!host::is_rotation(&Matrix3::identity(), -1.0));
        assert!(!host::is_rotation(&Matrix3::identity(), f64::NAN));
        assert!(!host::is_rotation(&(-Matrix3::identity()), 1e-6));
        assert!(!host::is_rotation(&(Matrix3::identity() * 1.01), 1e-6));
        assert!(host::is_rotation(&(Matrix3::identity() * 1.001), 1e-2));
    }

    fn assert_names(err: RenderError, arg: &str) {
        let msg = err.to_string();
        assert!(msg.starts_with(&format!("{arg}: ")), "{msg}");
    }

    #[test]
    fn host_errors_name_the_argument() {
        let bad = Matrix3::identity() * 2.0;
        let nan = Matrix3::from_element(f64::NAN);
        assert_names(
            host::quat_to_matrix([f64::NAN, 0.0, 0.0, 1.0]).expect_err("nan"),
            "quat",
        );
        assert_names(host::quat_to_matrix([0.0; 4]).expect_err("zero"), "quat");
        assert_names(host::unit_quaternion([0.0; 4]).expect_err("zero"), "quat");
        assert_names(host::matrix_to_quat(&bad).expect_err("scaled"), "rot");
        assert_names(host::matrix_to_quat(&nan).expect_err("nan"), "rot");
        assert_names(
            host::matrix_to_axis_angle(&(-Matrix3::identity())).expect_err("det"),
            "rot",
        );
        let inf = Vector3::new(f64::INFINITY, 0.0, 0.0);
        assert_names(
            host::axis_angle_to_matrix(&inf).expect_err("inf"),
            "axis_angle",
        );
        assert_names(host::project_to_so3(&nan).expect_err("nan"), "m");
        assert_names(
            host::isometry_from_parts(&bad, &Vector3::zeros()).expect_err("r"),
            "rot",
        );
        assert_names(
            host::isometry_from_parts(&Matrix3::identity(), &inf).expect_err("t"),
            "t",
        );
        let mut m = Matrix4::identity();
        m[(3, 0)] = 0.5;
        assert_names(host::isometry_from_matrix(&m).expect_err("bottom"), "pose");
        let mut m = Matrix4::identity();
        m[(0, 1)] = 0.5;
        assert_names(
            host::isometry_from_matrix(&m).expect_err("rotation"),
            "pose",
        );
        let twist = Vector6::new(0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0);
        assert_names(host::se3_exp(&twist).expect_err("nan"), "twist");
        let twist = Vector6::new(0.0, 0.0, 0.0, 1e30, 0.0, 0.0);
        assert_names(host::se3_exp(&twist).expect_err("huge angle"), "twist");
        let huge = Vector3::new(0.0, -2e4, 0.0);
        assert_names(
            host::axis_angle_to_matrix(&huge).expect_err("huge angle"),
            "axis_angle",
        );
        let id = Isometry3::identity();
        for s in [-0.1, 1.5, f64::NAN] {
            assert_names(host::interpolate(&id, &id, s).expect_err("s"), "s");
        }
        let mut broken = id;
        broken.translation.vector.x = f64::NAN;
        assert_names(host::interpolate(&id, &broken, 0.5).expect_err("b"), "b");
        assert_names(host::se3_log(&broken).expect_err("pose"), "pose");
    }

    // ---------------------------------------------------------------- tch vs host

    const F64: (Kind, Device) = (Kind::Double, Device::Cpu);

    fn rng() -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(7)
    }

    fn random_quats(rng: &mut ChaCha8Rng, n: usize) -> Vec<[f64; 4]> {
        let mut out: Vec<[f64; 4]> = (0..n)
            .map(|_| std::array::from_fn(|_| rng.gen_range(-1.0..1.0)))
            .collect();
        // Edge cases: identity, tiny angles, half turns, near half turns, each sign of w.
        out.extend([
            [1.0, 0.0, 0.0, 0.0],
            [-1.0, 0.0, 0.0, 0.0],
            [1.0, 1e-9, -2e-9, 3e-9],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.6, 0.0, 0.8],
            [1e-8, 0.6, 0.0, -0.8],
            [-1e-8, 0.6, 0.0, 0.8],
            [3.0, 0.0, 0.0, 4.0],
        ]);
        out
    }

    fn random_rotvecs(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vector3<f64>> {
        let mut out = Vec::new();
        for i in 0..n {
            let axis = Vector3::<f64>::from_fn(|_, _| rng.gen_range(-1.0..1.0)).normalize();
            let angle = match i % 4 {
                0 => rng.gen_range(0.0..1e-6),
                1 => rng.gen_range(0.0..0.1),
                2 => PI - rng.gen_range(1e-9..1e-3),
                _ => rng.gen_range(0.0..PI),
            };
            out.push(axis * angle);
        }
        out.push(Vector3::zeros());
        out
    }

    fn to_tensor(rows: &[Vec<f64>], tail: &[i64]) -> Tensor {
        let flat: Vec<f64> = rows.iter().flatten().copied().collect();
        let mut shape = vec![rows.len() as i64];
        shape.extend_from_slice(tail);
        Tensor::from_slice(&flat).view(shape.as_slice())
    }

    fn m3_rows(ms: &[Matrix3<f64>]) -> Vec<Vec<f64>> {
        ms.iter()
            .map(|m| m.transpose().iter().copied().collect())
            .collect()
    }

    fn m4_rows(ms: &[Matrix4<f64>]) -> Vec<Vec<f64>> {
        ms.iter()
            .map(|m| m.transpose().iter().copied().collect())
            .collect()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        assert_eq!(a.size(), b.size());
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn tch_rotations_agree_with_host() {
        let mut rng = rng();
        let quats = random_quats(&mut rng, 64);
        let q = to_tensor(&quats.iter().map(|q| q.to_vec()).collect::<Vec<_>>(), &[4]);
        let rots: Vec<Matrix3<f64>> = quats
            .iter()
            .map(|q| host::quat_to_matrix(*q).expect("q"))
            .collect();
        let r = to_tensor(&m3_rows(&rots), &[3, 3]);
        assert!(max_diff(&quat_to_matrix(&q).expect("tch"), &r) < 1e-14);

        let got = matrix_to_quat(&r).expect("tch");
        for (i, rot) in rots.iter().enumerate() {
            let want = host::matrix_to_quat(rot).expect("host");
            let g: Vec<f64> = got.get(i as i64).try_into().expect("vec");
            assert!(g[0] >= 0.0);
            assert!(
                quat_close([g[0], g[1], g[2], g[3]], want, 1e-12),
                "{g:?} {want:?}"
            );
        }

        let vecs = random_rotvecs(&mut rng, 64);
        let v = to_tensor(
            &vecs
                .iter()
                .map(|v| v.as_slice().to_vec())
                .collect::<Vec<_>>(),
            &[3],
        );
        let rots: Vec<Matrix3<f64>> = vecs
            .iter()
            .map(|v| host::axis_angle_to_matrix(v).expect("host"))
            .collect();
        let r = to_tensor(&m3_rows(&rots), &[3, 3]);
        assert!(max_diff(&axis_angle_to_matrix(&v).expect("tch"), &r) < 1e-14);
        let back = matrix_to_axis_angle(&r).expect("tch");
        let want: Vec<Vector3<f64>> = rots
            .iter()
            .map(|r| host::matrix_to_axis_angle(r).expect("host"))
            .collect();
        let want = to_tensor(
            &want
                .iter()
                .map(|v| v.as_slice().to_vec())
                .collect::<Vec<_>>(),
            &[3],
        );
        assert!(max_diff(&back, &want) < 1e-10);
        assert!(max_diff(&back, &v) < 1e-8);

        // Seeded noise (the torch global generator is shared between parallel tests and
        // unseeded): 0.1 keeps every matrix well away from rank deficiency, where the
        // projection is ill-conditioned and two correct SVDs differ by far more than 1e-10.
        let noise: Vec<Vec<f64>> = (0..r.size()[0])
            .map(|_| (0..9).map(|_| rng.gen_range(-0.1..0.1)).collect())
            .collect();
        let noisy = &r + to_tensor(&noise, &[3, 3]);
        let got = project_to_so3(&noisy).expect("tch");
        let noisy_rows: Vec<Vec<f64>> =
            Vec::<Vec<f64>>::try_from(noisy.view([-1, 9])).expect("rows");
        for (i, row) in noisy_rows.iter().enumerate() {
            let m = Matrix3::from_row_slice(row);
            let want = host::project_to_so3(&m).expect("host");
            let g: Vec<f64> = got.get(i as i64).view([9]).try_into().expect("vec");
            let g = Matrix3::from_row_slice(&g);
            assert!(max_abs_diff_m3(&g, &want) < 1e-10, "{g} vs {want}");
        }
        // Improper inputs come out proper.
        let got = project_to_so3(&(-&noisy)).expect("tch");
        let det = got.det();
        assert!(max_diff(&det, &det.ones_like()) < 1e-10);
    }

    #[test]
    fn tch_poses_agree_with_host() {
        let mut rng = rng();
        let quats = random_quats(&mut rng, 48);
        let poses: Vec<Isometry3<f64>> = quats
            .iter()
            .map(|q| {
                let t = Vector3::<f64>::from_fn(|_, _| rng.gen_range(-5.0..5.0));
                Isometry3::from_parts(t.into(), host::unit_quaternion(*q).expect("q"))
            })
            .collect();
        let mats: Vec<Matrix4<f64>> = poses.iter().map(|p| p.to_homogeneous()).collect();
        let p44 = to_tensor(&m4_rows(&mats), &[4, 4]);
        let p34 = p44.narrow(1, 0, 3);

        let inv: Vec<Matrix4<f64>> = poses
            .iter()
            .map(|p| host::se3_inverse(p).to_homogeneous())
            .collect();
        let inv = to_tensor(&m4_rows(&inv), &[4, 4]);
        assert!(max_diff(&se3_inverse(&p44).expect("4x4"), &inv) < 1e-12);
        assert!(max_diff(&se3_inverse(&p34).expect("3x4"), &inv.narrow(1, 0, 3)) < 1e-12);

        let n = poses.len();
        let comp: Vec<Matrix4<f64>> = (0..n)
            .map(|i| host::se3_compose(&poses[i], &poses[n - 1 - i]).to_homogeneous())
            .collect();
        let comp = to_tensor(&m4_rows(&comp), &[4, 4]);
        let flipped = p44.flip([0]);
        assert!(max_diff(&se3_compose(&p44, &flipped).expect("4x4"), &comp) < 1e-12);
        let c34 = se3_compose(&p34, &flipped.narrow(1, 0, 3)).expect("3x4");
        assert!(max_diff(&c34, &comp.narrow(1, 0, 3)) < 1e-12);
        // Batch of one broadcasts.
        let first = p44.narrow(0, 0, 1);
        let bc = se3_compose(&first, &p44).expect("broadcast");
        assert_eq!(bc.size(), [n as i64, 4, 4]);
        let want: Vec<Matrix4<f64>> = poses
            .iter()
            .map(|p| host::se3_compose(&poses[0], p).to_homogeneous())
            .collect();
        assert!(max_diff(&bc, &to_tensor(&m4_rows(&want), &[4, 4])) < 1e-12);
        // T * T^-1 = I.
        let eye = se3_compose(&p44, &se3_inverse(&p44).expect("inv")).expect("compose");
        let id = Tensor::eye(4, F64).expand([n as i64, 4, 4], false);
        assert!(max_diff(&eye, &id) < 1e-12);

        let logs: Vec<Vec<f64>> = poses
            .iter()
            .map(|p| host::se3_log(p).expect("log").as_slice().to_vec())
            .collect();
        let logs = to_tensor(&logs, &[6]);
        let got = se3_log(&p44).expect("log 4x4");
        assert!(max_diff(&got, &logs) < 1e-10);
        assert!(max_diff(&se3_log(&p34).expect("log 3x4"), &logs) < 1e-10);
        let exps: Vec<Matrix4<f64>> = poses
            .iter()
            .map(|p| {
                host::se3_exp(&host::se3_log(p).expect("log"))
                    .expect("exp")
                    .to_homogeneous()
            })
            .collect();
        let exps = to_tensor(&m4_rows(&exps), &[4, 4]);
        let got = se3_exp(&logs).expect("exp");
        assert!(max_diff(&got, &exps) < 1e-10);
        assert!(max_diff(&got, &p44) < 1e-9);

        // Tiny and near-pi twists.
        let vecs = random_rotvecs(&mut rng, 32);
        let twists: Vec<Vec<f64>> = vecs
            .iter()
            .map(|w| {
                let rho = Vector3::<f64>::from_fn(|_, _| rng.gen_range(-3.0..3.0));
                vec![rho.x, rho.y, rho.z, w.x, w.y, w.z]
            })
            .collect();
        let want: Vec<Matrix4<f64>> = twists
            .iter()
            .map(|t| {
                host::se3_exp(&Vector6::from_row_slice(t))
                    .expect("exp")
                    .to_homogeneous()
            })
            .collect();
        let tw = to_tensor(&twists, &[6]);
        let got = se3_exp(&tw).expect("exp");
        assert!(max_diff(&got, &to_tensor(&m4_rows(&want), &[4, 4])) < 1e-12);
        assert!(max_diff(&se3_log(&got).expect("log"), &tw) < 1e-7);

        // Interpolation, with scalar and per-element s.
        let a = p44.narrow(0, 0, n as i64 / 2);
        let b = p44.narrow(0, n as i64 / 2, n as i64 / 2);
        let s_vals: Vec<f64> = (0..n / 2).map(|_| rng.gen_range(0.0..1.0)).collect();
        let s = Tensor::from_slice(&s_vals);
        let got = interpolate(&a, &b, &s).expect("interp");
        let want: Vec<Matrix4<f64>> = (0..n / 2)
            .map(|i| {
                host::interpolate(&poses[i], &poses[n / 2 + i], s_vals[i])
                    .expect("host")
                    .to_homogeneous()
            })
            .collect();
        assert!(max_diff(&got, &to_tensor(&m4_rows(&want), &[4, 4])) < 1e-10);
        let half = Tensor::from(0.5f64);
        let got = interpolate(&a.narrow(1, 0, 3), &b.narrow(1, 0, 3), &half).expect("interp");
        let want: Vec<Matrix4<f64>> = (0..n / 2)
            .map(|i| {
                host::interpolate(&poses[i], &poses[n / 2 + i], 0.5)
                    .expect("host")
                    .to_homogeneous()
            })
            .collect();
        let want = to_tensor(&m4_rows(&want), &[4, 4]).narrow(1, 0, 3);
        assert!(max_diff(&got, &want) < 1e-10);
    }

    #[test]
    fn pose12_is_row_major() {
        let flat = Tensor::arange(24, F64).view([2, 12]);
        let m = pose12_to_matrix(&flat).expect("pose12");
        assert_eq!(m.size(), [2, 3, 4]);
        assert_eq!(m.double_value(&[0, 0, 3]), 3.0); // t0
        assert_eq!(m.double_value(&[0, 1, 0]), 4.0); // r10
        assert_eq!(m.double_value(&[1, 2, 3]), 23.0); // t2 of the second pose
    }

    #[test]
    fn float32_matches_float64() {
        let mut rng = rng();
        let vecs = random_rotvecs(&mut rng, 32);
        let v = to_tensor(
            &vecs
                .iter()
                .map(|v| v.as_slice().to_vec())
                .collect::<Vec<_>>(),
            &[3],
        );
        let v32 = v.to_kind(Kind::Float);
        let r64 = axis_angle_to_matrix(&v).expect("f64");
        let r32 = axis_angle_to_matrix(&v32).expect("f32");
        assert_eq!(r32.kind(), Kind::Float);
        assert!(max_diff(&r32.to_kind(Kind::Double), &r64) < 1e-6);
        let q32 = matrix_to_quat(&r32).expect("f32");
        let q64 = matrix_to_quat(&r64).expect("f64");
        let r_back = quat_to_matrix(&q32).expect("f32").to_kind(Kind::Double);
        assert!(max_diff(&r_back, &quat_to_matrix(&q64).expect("f64")) < 1e-5);
        let tw32 = Tensor::cat(&[v32.shallow_clone(), v32.shallow_clone()], 1);
        let p32 = se3_exp(&tw32).expect("exp");
        assert_eq!(p32.kind(), Kind::Float);
        let p64 = se3_exp(&tw32.to_kind(Kind::Double)).expect("exp");
        assert!(max_diff(&p32.to_kind(Kind::Double), &p64) < 1e-5);
        let l32 = se3_log(&p32).expect("log").to_kind(Kind::Double);
        assert!(max_diff(&l32, &se3_log(&p64).expect("log")) < 1e-3);
        let proj = project_to_so3(&r32).expect("f32");
        assert!(max_diff(&proj.to_kind(Kind::Double), &r64) < 1e-5);
    }

    #[test]
    fn gradients_are_finite_at_zero_angle() {
        let v = Tensor::zeros([2, 3], F64).set_requires_grad(true);
        let r = axis_angle_to_matrix(&v).expect("exp");
        let w = Tensor::randn([2, 3, 3], F64);
        let g = Tensor::run_backward(&[(&r * &w).sum(Kind::Double)], &[&v], false, false);
        // d/dv of sum(W * (I + hat(v))) at 0 = vee(W - W^T) components.
        let g = &g[0];
        assert!(bool::try_from(g.isfinite().all()).expect("bool"));
        let w01 = w.double_value(&[0, 0, 1]);
        let w10 = w.double_value(&[0, 1, 0]);
        assert_abs_diff_eq!(g.double_value(&[0, 2]), w10 - w01, epsilon = 1e-12);

        let id = Tensor::eye(3, F64)
            .unsqueeze(0)
            .repeat([2, 1, 1])
            .set_requires_grad(true);
        let v = matrix_to_axis_angle(&id).expect("log");
        let g = Tensor::run_backward(&[v.sum(Kind::Double)], &[&id], false, false);
        assert!(bool::try_from(g[0].isfinite().all()).expect("bool"));
        let tw = Tensor::zeros([2, 6], F64).set_requires_grad(true);
        let p = se3_log(&se3_exp(&tw).expect("exp")).expect("log");
        let g = Tensor::run_backward(&[p.sum(Kind::Double)], &[&tw], false, false);
        assert!(max_diff(&g[0], &g[0].ones_like()) < 1e-12);
    }

    #[test]
    fn tch_errors_name_the_argument() {
        let ok3 = Tensor::eye(3, F64).unsqueeze(0);
        let ok34 = Tensor::eye(4, F64).narrow(0, 0, 3).unsqueeze(0);
        let cases: Vec<(Result<Tensor>, &str, &str)> = vec![
            (quat_to_matrix(&Tensor::ones([2, 3], F64)), "quat", "[B, 4]"),
            (quat_to_matrix(&Tensor::ones([4], F64)), "quat", "2-d"),
            (quat_to_matrix(&Tensor::zeros([2, 4], F64)), "quat", "norm"),
            (
                quat_to_matrix(&Tensor::full([1, 4], f64::NAN, F64)),
                "quat",
                "NaN",
            ),
            (
                quat_to_matrix(&Tensor::ones([1, 4], (Kind::Int64, Device::Cpu))),
                "quat",
                "torch.float32 or torch.float64",
            ),
            (
                quat_to_matrix(&Tensor::ones([1, 4], (Kind::Half, Device::Cpu))),
                "quat",
                "torch.float16",
            ),
            (
                quat_to_matrix(&Tensor::ones([0, 4], F64)),
                "quat",
                "non-empty",
            ),
            (
                matrix_to_quat(&Tensor::ones([2, 3, 4], F64)),
                "rot",
                "[B, 3, 3]",
            ),
            (matrix_to_axis_angle(&Tensor::ones([9], F64)), "rot", "3-d"),
            (
                axis_angle_to_matrix(&Tensor::ones([2, 4], F64)),
                "axis_angle",
                "[B, 3]",
            ),
            (se3_inverse(&ok3), "pose", "[B, 3, 4] or [B, 4, 4]"),
            (se3_log(&Tensor::ones([2, 12], F64)), "pose", "3-d"),
            (se3_exp(&Tensor::ones([2, 3], F64)), "twist", "[B, 6]"),
            (se3_compose(&ok3, &ok34), "a", "[B, 3, 4]"),
            (
                se3_compose(&ok34, &Tensor::eye(4, F64).unsqueeze(0)),
                "b",
                "layout of a",
            ),
            (
                se3_compose(&ok34.repeat([2, 1, 1]), &ok34.repeat([3, 1, 1])),
                "b",
                "B = 2",
            ),
            (
                se3_compose(&ok34, &ok34.to_kind(Kind::Float)),
                "b",
                "torch.float64",
            ),
            (project_to_so3(&ok34), "m", "[B, 3, 3]"),
            (
                project_to_so3(&ok3.full_like(f64::INFINITY)),
                "m",
                "NaN or inf",
            ),
            (
                pose12_to_matrix(&Tensor::ones([2, 3, 4], F64)),
                "pose12",
                "[B, 12]",
            ),
            (
                interpolate(&ok34, &ok34, &Tensor::from(1.5f64)),
                "s",
                "<= 1",
            ),
            (
                interpolate(&ok34, &ok34, &Tensor::from(-0.5f64)),
                "s",
                ">= 0",
            ),
            (
                interpolate(&ok34, &ok34, &Tensor::from(0.5f32)),
                "s",
                "torch.float64",
            ),
            (
                interpolate(&ok34, &ok34, &Tensor::ones([3], F64)),
                "s",
                "scalar",
            ),
            (
                se3_exp(&(Tensor::ones([1, 6], F64) * 1e30)),
                "twist",
                "exceeds",
            ),
            (
                se3_exp(&(Tensor::ones([1, 6], F64) * f64::NAN)),
                "twist",
                "NaN or inf",
            ),
            (
                axis_angle_to_matrix(&(Tensor::ones([2, 3], F64) * -1e5)),
                "axis_angle",
                "exceeds",
            ),
        ];
        for (result, arg, words) in cases {
            let msg = match result {
                Ok(_) => panic!("{arg}: bad input accepted"),
                Err(e) => e.to_string(),
            };
            assert!(msg.starts_with(&format!("{arg}: ")), "{msg}");
            assert!(msg.contains(words), "{msg} (expected {words:?})");
        }
    }
}
