//! Bindings of `pm_apr::refine` (function `refine_poses`). The documented public API is
//! `pmrs.refine` in `python/pmrs`.

use crate::convert::{opt_tensor_arg, tensor_arg, to_py};
use crate::errors::run_released;
use crate::py_apr::PyAprNet;
use crate::py_nerf::{settings_arg, PyNerfModel};
use crate::py_render::PyIntrinsics;
use pm_apr::{refine, Method, RefineConfig, Robust};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Refine poses against a NeRF-P; returns a dict (`c2w`, `twist`, `losses`, `iterations`,
/// `converged`). See `pmrs.refine.refine`.
#[pyfunction]
#[pyo3(signature = (model, images, intrinsics, c2w, settings, *, histograms = None, apr = None,
    method = "lm", iterations = 100, levels = 2, lr = 0.02, lr_final = 0.002, pixels = 512, blur_sigma = 1.0,
    robust = "huber", robust_scale = 0.1, seed = 0, resample = true, tol_t = 2e-4, tol_r_deg = 0.01,
    patience = 8, chunk = 16384, feature_weight = 0.0))]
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
    iterations: i64,
    levels: i64,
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
) -> PyResult<Bound<'py, PyDict>> {
    let images = tensor_arg("images", images)?;
    let c2w = tensor_arg("c2w", c2w)?;
    let hist = opt_tensor_arg("histograms", histograms)?;
    let s = settings_arg(settings)?;
    let out = run_released(py, move || {
        let cfg = RefineConfig {
            method: Method::from_name(method)?,
            iterations,
            levels,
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

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(refine_poses, m)?)?;
    Ok(())
}
