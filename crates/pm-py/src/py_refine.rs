//! Bindings of `pm_apr::refine` (function `refine_poses`). The documented public API is
//! `pmrs.refine` in `python/pmrs`.

use crate::convert::{opt_tensor_arg, tensor_arg, to_py};
use crate::errors::run_released;
use crate::py_apr::PyAprNet;
use crate::py_nerf::{settings_arg, PyNerfModel};
use crate::py_render::PyIntrinsics;
use pm_apr::{refine, Jacobian, Method, RefineConfig, Robust};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Refine poses against a NeRF-P; returns a dict (`c2w`, `twist`, `losses`, `iterations`,
/// `converged`). See `pmrs.refine.refine`.
#[pyfunction]
#[pyo3(signature = (model, images, intrinsics, c2w, settings, *, histograms = None, apr = None,
    method, jacobian, iterations, levels, coarse_fraction, lr, lr_final, pixels, blur_sigma, robust,
    robust_scale, seed, resample, tol_t, tol_r_deg, patience, chunk, feature_weight, supersample))]
#[allow(clippy::too_many_arguments)]
fn refine_poses<'py>(
    py: Python<'py>,
    model: &PyNerfModel,
    images: &Bound<'py, PyAny>,
    intrinsics: PyIntrinsics,
    c2w: &Bound<'py, PyAny>,
    settings: &Bound<'py, PyAny>,
    histograms: Option<&Bound<'py, PyAny>>,
    apr: Option<&PyAprNet>,
    method: &str,
    jacobian: &str,
    iterations: i64,
    levels: i64,
    coarse_fraction: f64,
    lr: f64,
    lr_final: f64,
    pixels: i64,
    blur_sigma: f64,
    robust: &str,
    robust_scale: f64,
    seed: u64,
    resample: bool,
    tol_t: f64,
    tol_r_deg: f64,
    patience: i64,
    chunk: i64,
    feature_weight: f64,
    supersample: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let images = tensor_arg("images", images)?;
    let c2w = tensor_arg("c2w", c2w)?;
    let hist = opt_tensor_arg("histograms", histograms)?;
    let s = settings_arg(settings)?;
    let out = run_released(py, move || {
        let cfg = RefineConfig {
            method: Method::from_name(method)?,
            jacobian: Jacobian::from_name(jacobian)?,
            iterations,
            levels,
            coarse_fraction,
            lr,
            lr_final,
            pixels,
            blur_sigma,
            robust: Robust::from_name(robust, robust_scale)?,
            seed,
            resample,
            tol_t,
            tol_r_deg,
            patience,
            chunk,
            feature_weight,
            supersample,
        };
        let m = model.lock()?;
        let a = match apr {
            Some(a) => Some(a.lock()?),
            None => None,
        };
        Ok(refine(
            &m,
            &images,
            &intrinsics.0,
            &c2w,
            hist.as_ref(),
            &s,
            &cfg,
            a.as_deref(),
        )?)
    })?;
    let d = PyDict::new(py);
    d.set_item("c2w", to_py(py, out.c2w)?)?;
    d.set_item("twist", to_py(py, out.twist)?)?;
    d.set_item("losses", to_py(py, out.losses)?)?;
    d.set_item("iterations", out.iterations)?;
    d.set_item("converged", out.converged)?;
    Ok(d)
}

/// The defaults of `pm_apr::RefineConfig` by keyword of `refine_poses` (the one owner of
/// the defaults; `pmrs.refine.RefineOptions` takes its own from here).
#[pyfunction]
fn refine_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let c = RefineConfig::default();
    let (robust, scale) = match c.robust {
        Robust::Huber(s) => ("huber", s),
        Robust::Cauchy(s) => ("cauchy", s),
        Robust::L2 => ("l2", 0.1),
    };
    let d = PyDict::new(py);
    d.set_item("method", c.method.name())?;
    d.set_item("jacobian", c.jacobian.name())?;
    d.set_item("iterations", c.iterations)?;
    d.set_item("levels", c.levels)?;
    d.set_item("coarse_fraction", c.coarse_fraction)?;
    d.set_item("lr", c.lr)?;
    d.set_item("lr_final", c.lr_final)?;
    d.set_item("pixels", c.pixels)?;
    d.set_item("blur_sigma", c.blur_sigma)?;
    d.set_item("robust", robust)?;
    d.set_item("robust_scale", scale)?;
    d.set_item("seed", c.seed)?;
    d.set_item("resample", c.resample)?;
    d.set_item("tol_t", c.tol_t)?;
    d.set_item("tol_r_deg", c.tol_r_deg)?;
    d.set_item("patience", c.patience)?;
    d.set_item("chunk", c.chunk)?;
    d.set_item("feature_weight", c.feature_weight)?;
    d.set_item("supersample", c.supersample)?;
    Ok(d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(refine_poses, m)?)?;
    m.add_function(wrap_pyfunction!(refine_defaults, m)?)?;
    Ok(())
}
