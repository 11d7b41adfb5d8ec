//! Bindings of `pm_apr::apr` (APRNet: pose regressor on a VGG-16, VGG-16-BN or compact
//! backbone, and DFNet feature extractor).

use crate::convert::{named_dict, named_tensors_arg, tensor_arg, to_py};
use crate::errors::{lock, run_released, BindError};
use crate::py_nerf::{device_arg, device_name, dtype_arg, dtype_name};
use pm_apr::apr::Backbone;
use pm_apr::checkpoint::{AprState, APR_FORMAT};
use pm_apr::{AprConfig, AprNet};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::{Mutex, MutexGuard};

/// APRNet (`pm_apr::AprNet`): images `[B, H, W, 3]` in `[0, 1]` -> pose `[B, 12]` and DFNet
/// features `[B, 3, feature_dim, h, w]`.
#[pyclass(name = "AprNet", module = "pmrs.apr", frozen)]
#[derive(Debug)]
pub struct PyAprNet {
    inner: Mutex<AprNet>,
}

impl PyAprNet {
    pub(crate) fn lock(&self) -> Result<MutexGuard<'_, AprNet>, BindError> {
        lock(&self.inner, "network")
    }
}

#[pymethods]
impl PyAprNet {
    #[new]
    #[pyo3(signature = (*, feature_dim = 128, adapt_hidden = 64, feature_stride = 2,
        backbone = "vgg16", dtype = "float32", device = "cpu"))]
    fn new(
        py: Python<'_>,
        feature_dim: i64,
        adapt_hidden: i64,
        feature_stride: i64,
        backbone: &str,
        dtype: &str,
        device: &str,
    ) -> PyResult<Self> {
        let backbone: Backbone = backbone
            .parse()
            .map_err(|e| BindError::from(e).into_py_err(py))?;
        let config = AprConfig {
            feature_dim,
            adapt_hidden,
            feature_stride,
            backbone,
        };
        let kind = dtype_arg(py, dtype)?;
        let device = device_arg(py, device)?;
        let net = run_released(py, move || Ok(AprNet::new(config, kind, device)?))?;
        Ok(Self {
            inner: Mutex::new(net),
        })
    }

    /// The configuration as a dict (the constructor's keyword arguments but dtype/device).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = *self.lock().map_err(|e| e.into_py_err(py))?.config();
        let d = PyDict::new(py);
        d.set_item("feature_dim", c.feature_dim)?;
        d.set_item("adapt_hidden", c.adapt_hidden)?;
        d.set_item("feature_stride", c.feature_stride)?;
        d.set_item("backbone", c.backbone.as_str())?;
        Ok(d)
    }

    /// `"float32"` or `"float64"`.
    #[getter]
    fn dtype(&self, py: Python<'_>) -> PyResult<&'static str> {
        Ok(dtype_name(
            self.lock().map_err(|e| e.into_py_err(py))?.kind(),
        ))
    }

    /// `"cpu"` or `"cuda:N"`.
    #[getter]
    fn device(&self, py: Python<'_>) -> PyResult<String> {
        Ok(device_name(
            self.lock().map_err(|e| e.into_py_err(py))?.device(),
        ))
    }

    /// Every variable (running statistics included) by name, sorted; the tensors alias the
    /// network's.
    fn variables<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let vars = self.lock().map_err(|e| e.into_py_err(py))?.variables();
        named_dict(py, vars)
    }

    /// The trainable variables (no batch-norm running statistics) by name, aliasing.
    fn trainable_variables<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let vars = self
            .lock()
            .map_err(|e| e.into_py_err(py))?
            .trainable_variables();
        named_dict(py, vars)
    }

    /// Number of scalar parameters (running statistics not counted).
    fn parameter_count(&self, py: Python<'_>) -> PyResult<i64> {
        Ok(self
            .lock()
            .map_err(|e| e.into_py_err(py))?
            .parameter_count())
    }

    /// Freeze (`False`) or unfreeze (`True`) every parameter.
    fn set_trainable(&self, py: Python<'_>, trainable: bool) -> PyResult<()> {
        self.lock()
            .map_err(|e| e.into_py_err(py))?
            .set_trainable(trainable);
        Ok(())
    }

    /// Copy named tensors (every variable, running statistics included) into the network, in
    /// place.
    fn load_variables(&self, py: Python<'_>, tensors: &Bound<'_, PyDict>) -> PyResult<()> {
        let named = named_tensors_arg("tensors", tensors)?;
        run_released(py, move || Ok(self.lock()?.load_variables(&named)?))
    }

    /// `(pose [B, 12], features [B, 3, feature_dim, h, w] or None)` of `images`
    /// `[B, H, W, 3]`; `train` selects the batch norms' mode, or `train_rows` (not with
    /// `train`) puts the first `train_rows` images in train mode and the rest in eval mode.
    #[pyo3(signature = (images, *, train = false, features = false, train_rows = None))]
    fn forward(
        &self,
        py: Python<'_>,
        images: &Bound<'_, PyAny>,
        train: bool,
        features: bool,
        train_rows: Option<i64>,
    ) -> PyResult<(PyObject, PyObject)> {
        let x = tensor_arg("images", images)?;
        if let (true, Some(k)) = (train, train_rows) {
            return Err(crate::errors::raise(
                py,
                "ConfigError",
                format!(
                    "train_rows: {k} with train=True: give either train=True or train_rows \
                     (the images in train mode), not both"
                ),
            ));
        }
        let out = run_released(py, move || {
            let net = self.lock()?;
            Ok(match train_rows {
                Some(k) => net.forward_split(&x, k, features)?,
                None => net.forward(&x, train, features)?,
            })
        })?;
        let f = match out.features {
            Some(t) => to_py(py, t)?,
            None => py.None(),
        };
        Ok((to_py(py, out.pose)?, f))
    }

    fn __repr__(&self) -> String {
        match self.inner.lock() {
            Ok(m) => {
                let c = m.config();
                format!(
                    "AprNet(feature_dim={}, adapt_hidden={}, feature_stride={}, backbone={}, \
                     dtype={}, parameters={})",
                    c.feature_dim,
                    c.adapt_hidden,
                    c.feature_stride,
                    c.backbone,
                    dtype_name(m.kind()),
                    m.parameter_count()
                )
            }
            Err(_) => "AprNet(<poisoned>)".to_owned(),
        }
    }
}

/// The APR checkpoint state `state_json` read through `pm_apr::checkpoint` (the schema's one
/// owner): returns the network configuration it gives (`adapt1_channels`: the output channels
/// of the checkpoint's `adapt1.conv1.weight`, where it has one). Raises `pmrs.CheckpointError`
/// naming `source`.
#[pyfunction]
#[pyo3(signature = (state_json, source, adapt1_channels = None))]
fn apr_checkpoint_state<'py>(
    py: Python<'py>,
    state_json: &str,
    source: &str,
    adapt1_channels: Option<i64>,
) -> PyResult<Bound<'py, PyDict>> {
    let fail = |msg: String| crate::errors::raise(py, "CheckpointError", msg);
    let value: serde_json::Value = serde_json::from_str(state_json)
        .map_err(|e| fail(format!("{source}: its state is not JSON: {e}")))?;
    let state = AprState::from_state(&value, source).map_err(|e| fail(format!("{e:#}")))?;
    let net = state.network(adapt1_channels);
    let d = PyDict::new(py);
    d.set_item("feature_dim", net.feature_dim)?;
    d.set_item("feature_stride", net.feature_stride)?;
    d.set_item("adapt_hidden", net.adapt_hidden)?;
    d.set_item("backbone", net.backbone.as_str())?;
    Ok(d)
}

/// The value of `state.format` in APR checkpoints (`pm_apr::checkpoint::APR_FORMAT`).
#[pyfunction]
fn apr_checkpoint_format() -> &'static str {
    APR_FORMAT
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyAprNet>()?;
    m.add_function(wrap_pyfunction!(apr_checkpoint_state, m)?)?;
    m.add_function(wrap_pyfunction!(apr_checkpoint_format, m)?)?;
    Ok(())
}
