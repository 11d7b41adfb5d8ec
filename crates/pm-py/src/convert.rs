//! Zero-copy conversion between `torch.Tensor` and `tch::Tensor` (both share one libtorch
//! `TensorImpl`, so the autograd graph survives the round trip), with argument checks that
//! name the argument.

use crate::errors::raise;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use pyo3_tch::PyTensor;
use tch::Tensor;

/// Extract argument `name` as a tensor: it must be a strided `torch.Tensor` on cpu or cuda.
pub fn tensor_arg(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<Tensor> {
    let py = obj.py();
    let torch = py.import("torch")?;
    if !obj.is_instance(&torch.getattr("Tensor")?)? {
        let got = obj.get_type().name()?;
        return Err(raise(
            py,
            "ArgumentTypeError",
            format!("{name}: expected a torch.Tensor, got {got}"),
        ));
    }
    if !obj.getattr("layout")?.eq(torch.getattr("strided")?)? {
        let layout = obj.getattr("layout")?.str()?;
        return Err(raise(
            py,
            "ArgumentTypeError",
            format!("{name}: expected a dense (torch.strided) tensor, got layout {layout}"),
        ));
    }
    let device = obj.getattr("device")?;
    let device_type: String = device.getattr("type")?.extract()?;
    if device_type != "cpu" && device_type != "cuda" {
        return Err(raise(
            py,
            "DeviceError",
            format!("{name}: expected a tensor on cpu or cuda, got one on {device_type}"),
        ));
    }
    let tensor: PyTensor = obj.extract().map_err(|e| {
        raise(
            py,
            "ArgumentTypeError",
            format!("{name}: could not read the tensor: {e}"),
        )
    })?;
    Ok(tensor.0)
}

/// Extract an optional tensor argument (`None` stays `None`).
pub fn opt_tensor_arg(name: &str, obj: Option<&Bound<'_, PyAny>>) -> PyResult<Option<Tensor>> {
    match obj {
        Some(o) if !o.is_none() => tensor_arg(name, o).map(Some),
        _ => Ok(None),
    }
}

/// Hand a tensor back to Python (zero-copy).
pub fn to_py(py: Python<'_>, t: Tensor) -> PyResult<PyObject> {
    let ptr = t
        .pyobject_wrap()
        .map_err(|e| raise(py, "TorchError", format!("could not wrap a tensor: {e}")))?;
    // SAFETY: pyobject_wrap returns a new (owned) reference to a torch.Tensor.
    Ok(unsafe { PyObject::from_owned_ptr(py, ptr as *mut pyo3::ffi::PyObject) })
}

/// Named tensors to Python: a dict `name -> torch.Tensor` (zero-copy, aliasing).
pub fn named_dict<'py>(
    py: Python<'py>,
    named: Vec<(String, Tensor)>,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (name, t) in named {
        d.set_item(name, to_py(py, t)?)?;
    }
    Ok(d)
}

/// A dict `str -> torch.Tensor` argument `arg` as named tensors (each checked by
/// [`tensor_arg`] under its own name).
pub fn named_tensors_arg(arg: &str, dict: &Bound<'_, PyDict>) -> PyResult<Vec<(String, Tensor)>> {
    let py = dict.py();
    let mut named = Vec::with_capacity(dict.len());
    for (k, v) in dict.iter() {
        let name: String = k.extract().map_err(|_| {
            raise(
                py,
                "ArgumentTypeError",
                format!("{arg}: expected a dict with str keys"),
            )
        })?;
        let t = tensor_arg(&name, &v)?;
        named.push((name, t));
    }
    Ok(named)
}
