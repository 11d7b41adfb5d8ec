//! Bindings of `pm_render::se3` (the batched tch versions) as `pmrs._core.se3_*`. The
//! documented public names are in `python/pmrs/se3.py`.

use crate::convert::{tensor_arg, to_py};
use crate::errors::run_released;
use pm_render::se3;
use pyo3::prelude::*;
use tch::Tensor;

/// One tensor in, one out: extract `obj` as argument `name`, run `f` with the GIL released.
fn unary(
    py: Python<'_>,
    name: &str,
    obj: &Bound<'_, PyAny>,
    f: fn(&Tensor) -> pm_render::Result<Tensor>,
) -> PyResult<PyObject> {
    let x = tensor_arg(name, obj)?;
    let y = run_released(py, move || Ok(f(&x)?))?;
    to_py(py, y)
}

/// Two tensors `a`, `b` in, one out.
fn binary(
    py: Python<'_>,
    a: &Bound<'_, PyAny>,
    b: &Bound<'_, PyAny>,
    f: fn(&Tensor, &Tensor) -> pm_render::Result<Tensor>,
) -> PyResult<PyObject> {
    let a = tensor_arg("a", a)?;
    let b = tensor_arg("b", b)?;
    let y = run_released(py, move || Ok(f(&a, &b)?))?;
    to_py(py, y)
}

/// `[B, 4]` wxyz quaternions to `[B, 3, 3]` rotations; see `pmrs.se3.quat_to_matrix`.
#[pyfunction]
fn se3_quat_to_matrix(py: Python<'_>, quat: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    unary(py, "quat", quat, se3::quat_to_matrix)
}

/// `[B, 3, 3]` rotations to `[B, 4]` wxyz quaternions; see `pmrs.se3.matrix_to_quat`.
#[pyfunction]
fn se3_matrix_to_quat(py: Python<'_>, rot: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    unary(py, "rot", rot, se3::matrix_to_quat)
}

/// `[B, 3]` rotation vectors to `[B, 3, 3]`; see `pmrs.se3.axis_angle_to_matrix`.
#[pyfunction]
fn se3_axis_angle_to_matrix(py: Python<'_>, axis_angle: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    unary(py, "axis_angle", axis_angle, se3::axis_angle_to_matrix)
}

/// `[B, 3, 3]` rotations to `[B, 3]` rotation vectors; see `pmrs.se3.matrix_to_axis_angle`.
#[pyfunction]
fn se3_matrix_to_axis_angle(py: Python<'_>, rot: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    unary(py, "rot", rot, se3::matrix_to_axis_angle)
}

/// Inverse poses `[B, 3, 4]` / `[B, 4, 4]`; see `pmrs.se3.se3_inverse`.
#[pyfunction]
fn se3_inverse(py: Python<'_>, pose: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    unary(py, "pose", pose, se3::se3_inverse)
}

/// Composition `a ∘ b`; see `pmrs.se3.se3_compose`.
#[pyfunction]
fn se3_compose(py: Python<'_>, a: &Bound<'_, PyAny>, b: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    binary(py, a, b, se3::se3_compose)
}

/// Nearest rotations by SVD; see `pmrs.se3.project_to_so3`.
#[pyfunction]
fn se3_project_to_so3(py: Python<'_>, m: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    unary(py, "m", m, se3::project_to_so3)
}

/// `[B, 12]` row-major `[R | t]` to `[B, 3, 4]`; see `pmrs.se3.pose12_to_matrix`.
#[pyfunction]
fn se3_pose12_to_matrix(py: Python<'_>, pose12: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    unary(py, "pose12", pose12, se3::pose12_to_matrix)
}

/// SE(3) exponential `[B, 6] -> [B, 4, 4]`; see `pmrs.se3.se3_exp`.
#[pyfunction]
fn se3_exp(py: Python<'_>, twist: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    unary(py, "twist", twist, se3::se3_exp)
}

/// SE(3) logarithm `[B, 3, 4] / [B, 4, 4] -> [B, 6]`; see `pmrs.se3.se3_log`.
#[pyfunction]
fn se3_log(py: Python<'_>, pose: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    unary(py, "pose", pose, se3::se3_log)
}

/// Pose interpolation (slerp + linear); see `pmrs.se3.interpolate`. `s` is a tensor here.
#[pyfunction]
fn se3_interpolate(
    py: Python<'_>,
    a: &Bound<'_, PyAny>,
    b: &Bound<'_, PyAny>,
    s: &Bound<'_, PyAny>,
) -> PyResult<PyObject> {
    let a = tensor_arg("a", a)?;
    let b = tensor_arg("b", b)?;
    let s = tensor_arg("s", s)?;
    let y = run_released(py, move || Ok(se3::interpolate(&a, &b, &s)?))?;
    to_py(py, y)
}

/// Add this module's functions to `pmrs._core`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(se3_quat_to_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(se3_matrix_to_quat, m)?)?;
    m.add_function(wrap_pyfunction!(se3_axis_angle_to_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(se3_matrix_to_axis_angle, m)?)?;
    m.add_function(wrap_pyfunction!(se3_inverse, m)?)?;
    m.add_function(wrap_pyfunction!(se3_compose, m)?)?;
    m.add_function(wrap_pyfunction!(se3_project_to_so3, m)?)?;
    m.add_function(wrap_pyfunction!(se3_pose12_to_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(se3_exp, m)?)?;
    m.add_function(wrap_pyfunction!(se3_log, m)?)?;
    m.add_function(wrap_pyfunction!(se3_interpolate, m)?)?;
    Ok(())
}
