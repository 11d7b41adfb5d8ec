//! Python module `pmrs._core`: thin bindings over `pm-render` and `pm-apr`.
//! Argument conversion, the GIL released around heavy work, errors mapped onto `pmrs.errors`;
//! no logic of its own. The public API (with docs) is the `pmrs` package in `python/pmrs`.

pub(crate) mod convert;
pub(crate) mod errors;
mod py_apr;
mod py_data;
mod py_metrics;
mod py_nerf;
mod py_refine;
mod py_render;
mod py_retrieval;
mod py_se3;
mod py_synthetic;

use convert::{opt_tensor_arg, tensor_arg, to_py};
use errors::{run_released, BindError};
use pm_render::fused::OutputGrads;
use pm_render::{Backend, CompositeOptions};
use pyo3::prelude::*;

/// Volumetric compositing; see `pmrs.composite` for the documentation.
/// `backend` is "torch" (tch ops, autograd) or "fused" (the Rust CPU kernel, no graph: the
/// Python side wraps it in a `torch.autograd.Function`), or "auto" (as `pm_render::Backend`).
/// Returns `(values, weights, transmittance, opacity, depth)`.
#[pyfunction]
#[pyo3(signature = (sigma, deltas, values, *, t = None, background = None, backend = "torch"))]
fn composite(
    py: Python<'_>,
    sigma: &Bound<'_, PyAny>,
    deltas: &Bound<'_, PyAny>,
    values: &Bound<'_, PyAny>,
    t: Option<&Bound<'_, PyAny>>,
    background: Option<&Bound<'_, PyAny>>,
    backend: &str,
) -> PyResult<Tensors5> {
    let backend: Backend = backend
        .parse()
        .map_err(|e| BindError::from(e).into_py_err(py))?;
    let sigma = tensor_arg("sigma", sigma)?;
    let deltas = tensor_arg("deltas", deltas)?;
    let values = tensor_arg("values", values)?;
    let t = opt_tensor_arg("t", t)?;
    let background = opt_tensor_arg("background", background)?;
    let out = run_released(py, move || {
        let opts = CompositeOptions {
            t: t.as_ref(),
            background: background.as_ref(),
        };
        Ok(pm_render::composite_with(
            &sigma, &deltas, &values, &opts, backend,
        )?)
    })?;
    Ok((
        to_py(py, out.values)?,
        to_py(py, out.weights)?,
        to_py(py, out.transmittance)?,
        to_py(py, out.opacity)?,
        to_py(py, out.depth)?,
    ))
}

/// Five tensors (or `None`s) returned to Python.
type Tensors5 = (PyObject, PyObject, PyObject, PyObject, PyObject);

/// Backward pass of the fused compositing kernel: gradients with respect to
/// `(sigma, deltas, values, t, background)`, `None` where an input was absent or not needed.
#[pyfunction]
#[pyo3(signature = (sigma, deltas, values, weights, transmittance, *, t = None, background = None,
    grad_values = None, grad_weights = None, grad_transmittance = None, grad_opacity = None,
    grad_depth = None, need_values = true))]
#[allow(clippy::too_many_arguments)]
fn composite_fused_backward(
    py: Python<'_>,
    sigma: &Bound<'_, PyAny>,
    deltas: &Bound<'_, PyAny>,
    values: &Bound<'_, PyAny>,
    weights: &Bound<'_, PyAny>,
    transmittance: &Bound<'_, PyAny>,
    t: Option<&Bound<'_, PyAny>>,
    background: Option<&Bound<'_, PyAny>>,
    grad_values: Option<&Bound<'_, PyAny>>,
    grad_weights: Option<&Bound<'_, PyAny>>,
    grad_transmittance: Option<&Bound<'_, PyAny>>,
    grad_opacity: Option<&Bound<'_, PyAny>>,
    grad_depth: Option<&Bound<'_, PyAny>>,
    need_values: bool,
) -> PyResult<Tensors5> {
    let sigma = tensor_arg("sigma", sigma)?;
    let deltas = tensor_arg("deltas", deltas)?;
    let values = tensor_arg("values", values)?;
    let weights = tensor_arg("weights", weights)?;
    let transmittance = tensor_arg("transmittance", transmittance)?;
    let t = opt_tensor_arg("t", t)?;
    let background = opt_tensor_arg("background", background)?;
    let gv = opt_tensor_arg("grad_values", grad_values)?;
    let gw = opt_tensor_arg("grad_weights", grad_weights)?;
    let gtr = opt_tensor_arg("grad_transmittance", grad_transmittance)?;
    let gop = opt_tensor_arg("grad_opacity", grad_opacity)?;
    let gd = opt_tensor_arg("grad_depth", grad_depth)?;
    let g = run_released(py, move || {
        let opts = CompositeOptions {
            t: t.as_ref(),
            background: background.as_ref(),
        };
        let grads = OutputGrads {
            values: gv.as_ref(),
            weights: gw.as_ref(),
            transmittance: gtr.as_ref(),
            opacity: gop.as_ref(),
            depth: gd.as_ref(),
        };
        Ok(pm_render::fused::composite_backward(
            &sigma,
            &deltas,
            &values,
            &opts,
            &weights,
            &transmittance,
            &grads,
            need_values,
        )?)
    })?;
    let opt = |t: Option<tch::Tensor>| -> PyResult<PyObject> {
        match t {
            Some(t) => to_py(py, t),
            None => Ok(py.None()),
        }
    };
    Ok((
        to_py(py, g.sigma)?,
        to_py(py, g.deltas)?,
        opt(g.values)?,
        opt(g.t)?,
        opt(g.background)?,
    ))
}

/// NeRF positional encoding; see `pmrs.positional_encoding`.
#[pyfunction]
#[pyo3(signature = (x, n_freqs, include_input = true))]
fn positional_encoding(
    py: Python<'_>,
    x: &Bound<'_, PyAny>,
    n_freqs: i64,
    include_input: bool,
) -> PyResult<PyObject> {
    let x = tensor_arg("x", x)?;
    let y = run_released(py, move || {
        Ok(pm_apr::positional_encoding(&x, n_freqs, include_input)?)
    })?;
    to_py(py, y)
}

/// Return the very tensor that was passed (a shallow handle on the same storage and autograd
/// node): lets the tests prove that the bridge copies nothing and keeps the graph.
#[pyfunction]
fn _bridge_identity(py: Python<'_>, x: &Bound<'_, PyAny>) -> PyResult<PyObject> {
    let x = tensor_arg("x", x)?;
    to_py(py, x)
}

/// Trigger a Rust panic inside a binding, to prove it arrives as `pmrs.InternalError`.
#[pyfunction]
fn _panic_for_test(py: Python<'_>) -> PyResult<()> {
    run_released(py, || -> Result<(), errors::BindError> {
        panic!("deliberate panic from pmrs._core._panic_for_test")
    })
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add(
        "FUSED_MAX_AUTO_CHANNELS",
        pm_render::composite::FUSED_MAX_AUTO_CHANNELS,
    )?;
    m.add_function(wrap_pyfunction!(composite, m)?)?;
    m.add_function(wrap_pyfunction!(composite_fused_backward, m)?)?;
    m.add_function(wrap_pyfunction!(positional_encoding, m)?)?;
    m.add_function(wrap_pyfunction!(_bridge_identity, m)?)?;
    m.add_function(wrap_pyfunction!(_panic_for_test, m)?)?;
    py_render::register(m)?;
    py_data::register(m)?;
    py_se3::register(m)?;
    py_metrics::register(m)?;
    py_synthetic::register(m)?;
    py_nerf::register(m)?;
    py_apr::register(m)?;
    py_retrieval::register(m)?;
    py_refine::register(m)?;
    Ok(())
}
