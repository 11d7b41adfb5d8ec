//! Bindings of `pm_render::metrics` (functions `metrics_*`) and `pm_render::rvs` (`rvs_*`).
//! The documented public API is `pmrs.metrics` and `pmrs.rvs` in `python/pmrs`.

use crate::convert::{opt_tensor_arg, tensor_arg, to_py};
use crate::errors::{raise, run_released};
use pm_render::metrics::{self, KMeansOptions, OutlierOptions, PoseErrors, Threshold};
use pm_render::rvs::{self, PositionBox, RvsBounds, RvsOptions};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyInt, PyString};
use tch::Tensor;

/// The Python type name of `obj`, for messages.
fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "an unknown type".to_owned())
}

/// A Python `int` argument (bools included, as Python does).
fn int_arg(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<i128> {
    let py = obj.py();
    if !obj.is_instance_of::<PyInt>() {
        return Err(raise(
            py,
            "ArgumentTypeError",
            format!("{name}: expected an int, got {}", type_name(obj)),
        ));
    }
    obj.extract::<i128>().map_err(|_| {
        raise(
            py,
            "InvalidValueError",
            format!("{name}: integer out of range"),
        )
    })
}

/// A non-negative count (`k`, `top_k`, `max_iter`); zero is left to the Rust checks.
fn count_arg(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<usize> {
    let v = int_arg(name, obj)?;
    usize::try_from(v).map_err(|_| {
        raise(
            obj.py(),
            "InvalidValueError",
            format!("{name}: expected a non-negative integer, got {v}"),
        )
    })
}

/// A seed in `[0, 2**64)`.
fn seed_arg(obj: &Bound<'_, PyAny>) -> PyResult<u64> {
    let v = int_arg("seed", obj)?;
    u64::try_from(v).map_err(|_| {
        raise(
            obj.py(),
            "InvalidValueError",
            format!("seed: expected an integer in [0, 2**64), got {v}"),
        )
    })
}

/// A real number (anything with `__float__`, strings excluded).
fn float_arg(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<f64> {
    if obj.is_instance_of::<PyString>() {
        return Err(raise(
            obj.py(),
            "ArgumentTypeError",
            format!("{name}: expected a number, got str"),
        ));
    }
    obj.extract::<f64>().map_err(|_| {
        raise(
            obj.py(),
            "ArgumentTypeError",
            format!("{name}: expected a number, got {}", type_name(obj)),
        )
    })
}

/// One number or a sequence of numbers (the count is checked in Rust).
fn floats_arg(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    let py = obj.py();
    let bad = || {
        raise(
            py,
            "ArgumentTypeError",
            format!(
                "{name}: expected a number or a sequence of 3 numbers, got {}",
                type_name(obj)
            ),
        )
    };
    if obj.is_instance_of::<PyString>() {
        return Err(bad());
    }
    if let Ok(v) = obj.extract::<f64>() {
        return Ok(vec![v]);
    }
    let iter = obj.try_iter().map_err(|_| bad())?;
    let mut out = Vec::new();
    for item in iter {
        let item = item?;
        if item.is_instance_of::<PyString>() {
            return Err(bad());
        }
        out.push(item.extract::<f64>().map_err(|_| bad())?);
    }
    Ok(out)
}

/// `thresholds`: `None` or a sequence of `(t_m, r_deg)` pairs (validated in Rust).
fn thresholds_arg(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Vec<Threshold>> {
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(Vec::new());
    };
    let py = obj.py();
    let bad = || {
        raise(
            py,
            "ArgumentTypeError",
            format!(
                "thresholds: expected a sequence of (t_m, r_deg) pairs, got {}",
                type_name(obj)
            ),
        )
    };
    let iter = obj.try_iter().map_err(|_| bad())?;
    let mut out = Vec::new();
    for item in iter {
        let (t_m, r_deg) = item?.extract::<(f64, f64)>().map_err(|_| bad())?;
        out.push(Threshold { t_m, r_deg });
    }
    Ok(out)
}

/// Per-pose errors; see `pmrs.metrics.pose_errors`. Returns `(t_err_m, r_err_deg)`, float64
/// CPU tensors `[B]`.
#[pyfunction]
fn metrics_pose_errors(
    py: Python<'_>,
    pred: &Bound<'_, PyAny>,
    gt: &Bound<'_, PyAny>,
) -> PyResult<(PyObject, PyObject)> {
    let pred = tensor_arg("pred", pred)?;
    let gt = tensor_arg("gt", gt)?;
    let (t, r) = run_released(py, move || {
        Ok(metrics::pose_errors_tensor(&pred, &gt)?.to_tensors()?)
    })?;
    Ok((to_py(py, t)?, to_py(py, r)?))
}

/// Summary statistics; see `pmrs.metrics.summarize`. Returns a dict with `n`,
/// `median_t_err_m`, `mean_t_err_m`, `median_r_err_deg`, `mean_r_err_deg`, `recalls`
/// (key -> fraction) and `recall_counts` (key -> count).
#[pyfunction]
#[pyo3(signature = (t_err_m, r_err_deg, thresholds = None))]
fn metrics_summarize(
    py: Python<'_>,
    t_err_m: &Bound<'_, PyAny>,
    r_err_deg: &Bound<'_, PyAny>,
    thresholds: Option<&Bound<'_, PyAny>>,
) -> PyResult<PyObject> {
    let t = tensor_arg("t_err_m", t_err_m)?;
    let r = tensor_arg("r_err_deg", r_err_deg)?;
    let extra = thresholds_arg(thresholds)?;
    let s = run_released(py, move || {
        let errors = PoseErrors::from_tensors(&t, &r)?;
        Ok(metrics::summarize(&errors, &extra)?)
    })?;
    let out = PyDict::new(py);
    out.set_item("n", s.n)?;
    out.set_item("median_t_err_m", s.median_t_err_m)?;
    out.set_item("mean_t_err_m", s.mean_t_err_m)?;
    out.set_item("median_r_err_deg", s.median_r_err_deg)?;
    out.set_item("mean_r_err_deg", s.mean_r_err_deg)?;
    let recalls = PyDict::new(py);
    let counts = PyDict::new(py);
    for rc in &s.recalls {
        recalls.set_item(rc.key(), rc.fraction)?;
        counts.set_item(rc.key(), rc.count)?;
    }
    out.set_item("recalls", recalls)?;
    out.set_item("recall_counts", counts)?;
    Ok(out.into_any().unbind())
}

/// k-means of 3-d positions; see `pmrs.metrics.kmeans`. Returns
/// `(centres [k, 3] float64, labels [N] int64, iterations, converged)`.
#[pyfunction]
fn metrics_kmeans(
    py: Python<'_>,
    points: &Bound<'_, PyAny>,
    k: &Bound<'_, PyAny>,
    seed: &Bound<'_, PyAny>,
    max_iter: &Bound<'_, PyAny>,
) -> PyResult<(PyObject, PyObject, usize, bool)> {
    let points = tensor_arg("points", points)?;
    let opts = KMeansOptions {
        k: count_arg("k", k)?,
        seed: seed_arg(seed)?,
        max_iter: count_arg("max_iter", max_iter)?,
    };
    let (centres, labels, iterations, converged) = run_released(py, move || {
        let pts = metrics::positions_from_tensor("points", &points)?;
        let km = metrics::kmeans(&pts, &opts)?;
        Ok((
            metrics::positions_to_tensor(&km.centres)?,
            metrics::indices_to_tensor(&km.labels)?,
            km.iterations,
            km.converged,
        ))
    })?;
    Ok((
        to_py(py, centres)?,
        to_py(py, labels)?,
        iterations,
        converged,
    ))
}

/// The paper's outlier analysis; see `pmrs.metrics.outlier_analysis`. Returns a dict with
/// `centres` `[k, 3]`, `distance_m` `[N]` (float64), `indices` `[K]` (int64, farthest first),
/// `mean_t_err_m` and `mean_r_err_deg`.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn metrics_outlier_analysis(
    py: Python<'_>,
    train_c2w: &Bound<'_, PyAny>,
    test_c2w: &Bound<'_, PyAny>,
    t_err_m: &Bound<'_, PyAny>,
    r_err_deg: &Bound<'_, PyAny>,
    k: &Bound<'_, PyAny>,
    top_k: &Bound<'_, PyAny>,
    seed: &Bound<'_, PyAny>,
    max_iter: &Bound<'_, PyAny>,
) -> PyResult<PyObject> {
    let train = tensor_arg("train_c2w", train_c2w)?;
    let test = tensor_arg("test_c2w", test_c2w)?;
    let t = tensor_arg("t_err_m", t_err_m)?;
    let r = tensor_arg("r_err_deg", r_err_deg)?;
    let opts = OutlierOptions {
        k: count_arg("k", k)?,
        top_k: count_arg("top_k", top_k)?,
        seed: seed_arg(seed)?,
        max_iter: count_arg("max_iter", max_iter)?,
    };
    let (a, centres, distance, indices) = run_released(py, move || {
        let train = metrics::positions_from_tensor("train_c2w", &train)?;
        let test = metrics::positions_from_tensor("test_c2w", &test)?;
        let errors = PoseErrors::from_tensors(&t, &r)?;
        let a = metrics::outlier_analysis(&train, &test, &errors, &opts)?;
        let centres = metrics::positions_to_tensor(&a.centres)?;
        let distance = Tensor::f_from_slice(&a.distance_m).map_err(pm_render::RenderError::from)?;
        let indices = metrics::indices_to_tensor(&a.indices)?;
        Ok((a, centres, distance, indices))
    })?;
    let out = PyDict::new(py);
    out.set_item("centres", to_py(py, centres)?)?;
    out.set_item("distance_m", to_py(py, distance)?)?;
    out.set_item("indices", to_py(py, indices)?)?;
    out.set_item("mean_t_err_m", a.mean_t_err_m)?;
    out.set_item("mean_r_err_deg", a.mean_r_err_deg)?;
    Ok(out.into_any().unbind())
}

/// Random view synthesis perturbation; see `pmrs.rvs.perturb_poses`. Returns a tensor of the
/// shape, dtype and device of `c2w`.
#[pyfunction]
#[pyo3(signature = (c2w, trans_m, rot_deg, seed, clamp_positions = None, margin_m = None))]
fn rvs_perturb_poses(
    py: Python<'_>,
    c2w: &Bound<'_, PyAny>,
    trans_m: &Bound<'_, PyAny>,
    rot_deg: &Bound<'_, PyAny>,
    seed: &Bound<'_, PyAny>,
    clamp_positions: Option<&Bound<'_, PyAny>>,
    margin_m: Option<&Bound<'_, PyAny>>,
) -> PyResult<PyObject> {
    let c2w = tensor_arg("c2w", c2w)?;
    let trans_m = floats_arg("trans_m", trans_m)?;
    let rot_deg = floats_arg("rot_deg", rot_deg)?;
    let seed = seed_arg(seed)?;
    let clamp_positions = opt_tensor_arg("clamp_positions", clamp_positions)?;
    let margin_m = match margin_m.filter(|m| !m.is_none()) {
        Some(m) => float_arg("margin_m", m)?,
        None => 0.0,
    };
    let out = run_released(py, move || {
        let bounds = RvsBounds::new(&trans_m, &rot_deg)?;
        let clamp = match &clamp_positions {
            Some(p) => Some(PositionBox::from_tensor(p, margin_m)?),
            None => None,
        };
        let opts = RvsOptions {
            bounds,
            seed,
            clamp,
        };
        Ok(rvs::perturb_poses(&c2w, &opts)?)
    })?;
    to_py(py, out)
}

/// Add this module's functions to `pmrs._core`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(metrics_pose_errors, m)?)?;
    m.add_function(wrap_pyfunction!(metrics_summarize, m)?)?;
    m.add_function(wrap_pyfunction!(metrics_kmeans, m)?)?;
    m.add_function(wrap_pyfunction!(metrics_outlier_analysis, m)?)?;
    m.add_function(wrap_pyfunction!(rvs_perturb_poses, m)?)?;
    Ok(())
}
