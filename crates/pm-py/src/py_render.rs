//! Bindings of `pm_render::camera` and `pm_render::sampling`.

use crate::convert::{tensor_arg, to_py};
use crate::errors::{run_released, BindError};
use pm_render::camera::{self, Intrinsics};
use pm_render::sampling;
use pyo3::prelude::*;

/// Pinhole intrinsics (see `pmrs.camera.Intrinsics`).
#[pyclass(name = "Intrinsics", module = "pmrs.camera", frozen, eq)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PyIntrinsics(pub Intrinsics);

fn err(py: Python<'_>, e: impl Into<BindError>) -> PyErr {
    e.into().into_py_err(py)
}

#[pymethods]
impl PyIntrinsics {
    #[new]
    #[pyo3(signature = (fx, fy, cx, cy, width, height))]
    fn new(
        py: Python<'_>,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: i64,
        height: i64,
    ) -> PyResult<Self> {
        Intrinsics::new(fx, fy, cx, cy, width, height)
            .map(Self)
            .map_err(|e| err(py, e))
    }

    /// Square pixels from the horizontal field of view (radians), principal point centred.
    #[staticmethod]
    fn from_fov_x(py: Python<'_>, width: i64, height: i64, fov_x_rad: f64) -> PyResult<Self> {
        Intrinsics::from_fov_x(width, height, fov_x_rad)
            .map(Self)
            .map_err(|e| err(py, e))
    }

    /// Intrinsics of the image downsampled by `factor` (floor of the size).
    fn scaled(&self, py: Python<'_>, factor: f64) -> PyResult<Self> {
        self.0.scaled(factor).map(Self).map_err(|e| err(py, e))
    }

    /// The 3x3 calibration matrix K as nested lists (row-major).
    fn matrix(&self) -> Vec<Vec<f64>> {
        let k = self.0.matrix();
        (0..3)
            .map(|i| (0..3).map(|j| k[(i, j)]).collect())
            .collect()
    }

    #[getter]
    fn fx(&self) -> f64 {
        self.0.fx
    }
    #[getter]
    fn fy(&self) -> f64 {
        self.0.fy
    }
    #[getter]
    fn cx(&self) -> f64 {
        self.0.cx
    }
    #[getter]
    fn cy(&self) -> f64 {
        self.0.cy
    }
    #[getter]
    fn width(&self) -> i64 {
        self.0.width
    }
    #[getter]
    fn height(&self) -> i64 {
        self.0.height
    }

    fn __repr__(&self) -> String {
        let i = &self.0;
        format!(
            "Intrinsics(fx={}, fy={}, cx={}, cy={}, width={}, height={})",
            i.fx, i.fy, i.cx, i.cy, i.width, i.height
        )
    }
}

type Rays3 = (PyObject, PyObject, PyObject);

fn rays_to_py(py: Python<'_>, r: camera::Rays) -> PyResult<Rays3> {
    Ok((
        to_py(py, r.origins)?,
        to_py(py, r.directions)?,
        to_py(py, r.directions_raw)?,
    ))
}

#[pyfunction]
fn rays_image(py: Python<'_>, c2w: &Bound<'_, PyAny>, intrinsics: PyIntrinsics) -> PyResult<Rays3> {
    let c2w = tensor_arg("c2w", c2w)?;
    let r = run_released(py, move || Ok(camera::image_rays(&c2w, &intrinsics.0)?))?;
    rays_to_py(py, r)
}

#[pyfunction]
#[pyo3(signature = (c2w, intrinsics, stride = 16))]
fn rays_posemap(
    py: Python<'_>,
    c2w: &Bound<'_, PyAny>,
    intrinsics: PyIntrinsics,
    stride: i64,
) -> PyResult<Rays3> {
    let c2w = tensor_arg("c2w", c2w)?;
    let r = run_released(py, move || {
        Ok(camera::posemap_rays(&c2w, &intrinsics.0, stride)?)
    })?;
    rays_to_py(py, r)
}

#[pyfunction]
fn rays_random(
    py: Python<'_>,
    c2w: &Bound<'_, PyAny>,
    intrinsics: PyIntrinsics,
    n: i64,
    seed: u64,
) -> PyResult<(PyObject, PyObject, PyObject, PyObject)> {
    let c2w = tensor_arg("c2w", c2w)?;
    let (r, idx) = run_released(py, move || {
        Ok(camera::random_rays(&c2w, &intrinsics.0, n, seed)?)
    })?;
    let (o, d, raw) = rays_to_py(py, r)?;
    Ok((o, d, raw, to_py(py, idx)?))
}

#[pyfunction]
fn opengl_to_opencv(py: Python<'_>, c2w: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    let c2w = tensor_arg("c2w", c2w)?;
    let out = run_released(py, move || Ok(camera::opengl_to_opencv(&c2w)?))?;
    to_py(py, out)
}

#[pyfunction]
#[pyo3(signature = (near, far, n, *, lindisp = false, seed = None))]
fn sample_stratified(
    py: Python<'_>,
    near: &Bound<'_, PyAny>,
    far: &Bound<'_, PyAny>,
    n: i64,
    lindisp: bool,
    seed: Option<u64>,
) -> PyResult<PyObject> {
    let near = tensor_arg("near", near)?;
    let far = tensor_arg("far", far)?;
    let t = run_released(py, move || {
        Ok(sampling::stratified(&near, &far, n, lindisp, seed)?)
    })?;
    to_py(py, t)
}

#[pyfunction]
#[pyo3(signature = (t, last = sampling::NERFW_LAST_DELTA))]
fn sample_deltas(py: Python<'_>, t: &Bound<'_, PyAny>, last: f64) -> PyResult<PyObject> {
    let t = tensor_arg("t", t)?;
    let d = run_released(py, move || Ok(sampling::deltas(&t, last)?))?;
    to_py(py, d)
}

#[pyfunction]
fn sample_points(
    py: Python<'_>,
    origins: &Bound<'_, PyAny>,
    directions: &Bound<'_, PyAny>,
    t: &Bound<'_, PyAny>,
) -> PyResult<PyObject> {
    let o = tensor_arg("origins", origins)?;
    let d = tensor_arg("directions", directions)?;
    let t = tensor_arg("t", t)?;
    let p = run_released(py, move || Ok(sampling::points(&o, &d, &t)?))?;
    to_py(py, p)
}

#[pyfunction]
#[pyo3(signature = (bins, weights, n, *, seed = None))]
fn sample_pdf(
    py: Python<'_>,
    bins: &Bound<'_, PyAny>,
    weights: &Bound<'_, PyAny>,
    n: i64,
    seed: Option<u64>,
) -> PyResult<PyObject> {
    let b = tensor_arg("bins", bins)?;
    let w = tensor_arg("weights", weights)?;
    let s = run_released(py, move || Ok(sampling::sample_pdf(&b, &w, n, seed)?))?;
    to_py(py, s)
}

#[pyfunction]
#[pyo3(signature = (t_coarse, weights, n_fine, *, seed = None))]
fn sample_importance(
    py: Python<'_>,
    t_coarse: &Bound<'_, PyAny>,
    weights: &Bound<'_, PyAny>,
    n_fine: i64,
    seed: Option<u64>,
) -> PyResult<PyObject> {
    let t = tensor_arg("t_coarse", t_coarse)?;
    let w = tensor_arg("weights", weights)?;
    let s = run_released(py, move || Ok(sampling::importance(&t, &w, n_fine, seed)?))?;
    to_py(py, s)
}

#[pyfunction]
#[pyo3(signature = (origins, directions, lo, hi, *, min_near = 0.0))]
fn near_far_aabb(
    py: Python<'_>,
    origins: &Bound<'_, PyAny>,
    directions: &Bound<'_, PyAny>,
    lo: [f64; 3],
    hi: [f64; 3],
    min_near: f64,
) -> PyResult<(PyObject, PyObject)> {
    let o = tensor_arg("origins", origins)?;
    let d = tensor_arg("directions", directions)?;
    let (n, f) = run_released(py, move || {
        Ok(sampling::near_far_aabb(&o, &d, lo, hi, min_near)?)
    })?;
    Ok((to_py(py, n)?, to_py(py, f)?))
}

/// Add this module's classes and functions to `pmrs._core`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyIntrinsics>()?;
    m.add("NERFW_LAST_DELTA", sampling::NERFW_LAST_DELTA)?;
    m.add_function(wrap_pyfunction!(rays_image, m)?)?;
    m.add_function(wrap_pyfunction!(rays_posemap, m)?)?;
    m.add_function(wrap_pyfunction!(rays_random, m)?)?;
    m.add_function(wrap_pyfunction!(opengl_to_opencv, m)?)?;
    m.add_function(wrap_pyfunction!(sample_stratified, m)?)?;
    m.add_function(wrap_pyfunction!(sample_deltas, m)?)?;
    m.add_function(wrap_pyfunction!(sample_points, m)?)?;
    m.add_function(wrap_pyfunction!(sample_pdf, m)?)?;
    m.add_function(wrap_pyfunction!(sample_importance, m)?)?;
    m.add_function(wrap_pyfunction!(near_far_aabb, m)?)?;
    Ok(())
}
