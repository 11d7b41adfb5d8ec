//! Python module `pmrs._core`: thin bindings over `pm-render` and `pm-apr`.
//! Argument conversion, the GIL released around heavy work, errors mapped onto `pmrs.errors`;
//! no logic of its own. The public API (with docs) is the `pmrs` package in `python/pmrs`.

pub(crate) mod convert;
pub(crate) mod errors;
mod py_metrics;
mod py_se3;

use convert::{opt_tensor_arg, tensor_arg, to_py};
use errors::run_released;
use pm_render::CompositeOptions;
use pyo3::prelude::*;

/// Volumetric compositing; see `pmrs.composite` for the documentation.
/// Returns `(values, weights, transmittance, opacity, depth)`.
#[pyfunction]
#[pyo3(signature = (sigma, deltas, values, *, t = None, background = None))]
fn composite(
    py: Python<'_>,
    sigma: &Bound<'_, PyAny>,
    deltas: &Bound<'_, PyAny>,
    values: &Bound<'_, PyAny>,
    t: Option<&Bound<'_, PyAny>>,
    background: Option<&Bound<'_, PyAny>>,
) -> PyResult<(PyObject, PyObject, PyObject, PyObject, PyObject)> {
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
        Ok(pm_render::composite(&sigma, &deltas, &values, &opts)?)
    })?;
    Ok((
        to_py(py, out.values)?,
        to_py(py, out.weights)?,
        to_py(py, out.transmittance)?,
        to_py(py, out.opacity)?,
        to_py(py, out.depth)?,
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
    m.add_function(wrap_pyfunction!(composite, m)?)?;
    m.add_function(wrap_pyfunction!(positional_encoding, m)?)?;
    m.add_function(wrap_pyfunction!(_bridge_identity, m)?)?;
    m.add_function(wrap_pyfunction!(_panic_for_test, m)?)?;
    py_se3::register(m)?;
    py_metrics::register(m)?;
    Ok(())
}
