//! Bindings of `pm_apr::model` (NeRF-P models), `pm_apr::render` settings and the NeRF-H
//! helpers (luminance histogram, NeRF-W loss). Documentation: `pmrs.nerf`.

use crate::convert::{named_dict, named_tensors_arg, opt_tensor_arg, tensor_arg, to_py};
use crate::errors::{lock, raise, run_released, BindError};
use crate::py_render::PyIntrinsics;
use pm_apr::{
    FieldConfig, Group, HashConfig, HashField, NerfHConfig, NerfModel, OccupancyUpdate,
    RenderSettings,
};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::{Mutex, MutexGuard};
use tch::{Device, Kind, Tensor};

fn group_arg(py: Python<'_>, group: &str) -> PyResult<Group> {
    match group {
        "color" => Ok(Group::Color),
        "pose" => Ok(Group::Pose),
        "state" => Ok(Group::State),
        other => Err(raise(
            py,
            "ConfigError",
            format!("group: expected \"color\", \"pose\" or \"state\", got {other:?}"),
        )),
    }
}

/// `"cpu"`, `"cuda"`, `"cuda:N"`.
pub fn device_arg(py: Python<'_>, device: &str) -> PyResult<Device> {
    let bad = || {
        raise(
            py,
            "DeviceError",
            format!("device: expected \"cpu\", \"cuda\" or \"cuda:N\", got {device:?}"),
        )
    };
    let dev = match device {
        "cpu" => Device::Cpu,
        "cuda" => Device::Cuda(0),
        s => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(i)) => Device::Cuda(i),
            _ => return Err(bad()),
        },
    };
    if let Device::Cuda(i) = dev {
        let n = tch::Cuda::device_count();
        if i as i64 >= n {
            return Err(raise(
                py,
                "DeviceError",
                format!("device: {device:?} asked for, but {n} CUDA device(s) are visible"),
            ));
        }
    }
    Ok(dev)
}

/// `"float32"` / `"float64"` -> the tch kind.
pub fn dtype_arg(py: Python<'_>, dtype: &str) -> PyResult<Kind> {
    match dtype {
        "float32" => Ok(Kind::Float),
        "float64" => Ok(Kind::Double),
        other => Err(raise(
            py,
            "DTypeError",
            format!("dtype: expected \"float32\" or \"float64\", got {other:?}"),
        )),
    }
}

/// The dtype name of a model's variables: `"float64"` or `"float32"`.
pub fn dtype_name(kind: Kind) -> &'static str {
    if kind == Kind::Double {
        "float64"
    } else {
        "float32"
    }
}

/// The device name as torch writes it: `"cpu"` or `"cuda:N"`.
pub fn device_name(device: Device) -> String {
    match device {
        Device::Cuda(i) => format!("cuda:{i}"),
        _ => "cpu".to_owned(),
    }
}

/// Read a `pmrs.nerf.RenderSettings` (any object with those attributes).
pub(crate) fn settings_arg(obj: &Bound<'_, PyAny>) -> PyResult<RenderSettings> {
    let py = obj.py();
    let get = |name: &str| -> PyResult<Bound<'_, PyAny>> {
        obj.getattr(name).map_err(|_| {
            raise(
                py,
                "ArgumentTypeError",
                format!("settings: expected a pmrs.nerf.RenderSettings, it has no {name:?}"),
            )
        })
    };
    let typed = |name: &str, e: PyErr| {
        raise(
            py,
            "ArgumentTypeError",
            format!("settings.{name}: wrong type: {e}"),
        )
    };
    macro_rules! field {
        ($name:literal, $t:ty) => {
            get($name)?.extract::<$t>().map_err(|e| typed($name, e))?
        };
    }
    Ok(RenderSettings {
        near: field!("near", f64),
        far: field!("far", f64),
        n_coarse: field!("n_coarse", i64),
        n_fine: field!("n_fine", i64),
        seed: field!("seed", Option<u64>),
        background: field!("background", Option<f64>),
        last_delta: field!("last_delta", f64),
        detach_weights: field!("detach_weights", bool),
        transient: field!("transient", bool),
        march_steps: opt_field(obj, "march_steps", 0i64)?,
        min_transmittance: opt_field(obj, "min_transmittance", 1e-4f64)?,
        first_ray: opt_field(obj, "first_ray", 0u64)?,
        // Colour always (NerfModel.render_posemap leaves it out on its own).
        colour: true,
    })
}

/// An optional attribute of a settings object (absent: `default`).
fn opt_field<'py, T: FromPyObject<'py>>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    default: T,
) -> PyResult<T> {
    match obj.getattr(name) {
        Ok(v) => v.extract::<T>().map_err(|e| {
            raise(
                obj.py(),
                "ArgumentTypeError",
                format!("settings.{name}: wrong type: {e}"),
            )
        }),
        Err(_) => Ok(default),
    }
}

/// A NeRF-P model (see `pmrs.nerf.NerfModel`).
#[pyclass(name = "NerfModel", module = "pmrs.nerf", frozen)]
#[derive(Debug)]
pub struct PyNerfModel {
    inner: Mutex<NerfModel>,
}

impl PyNerfModel {
    /// Apply `f` to the hash field, or raise `ConfigError` for the MLP field.
    fn with_hash_field(&self, py: Python<'_>, f: impl FnOnce(&HashField)) -> PyResult<()> {
        let m = self.lock().map_err(|e| e.into_py_err(py))?;
        match m.hash_field() {
            Some((field, _)) => {
                f(field);
                Ok(())
            }
            None => Err(raise(
                py,
                "ConfigError",
                "field: the MLP field has no hash table",
            )),
        }
    }

    pub(crate) fn lock(&self) -> Result<MutexGuard<'_, NerfModel>, BindError> {
        lock(&self.inner, "model")
    }
}

fn opt_py(py: Python<'_>, t: Option<Tensor>) -> PyResult<PyObject> {
    match t {
        Some(t) => to_py(py, t),
        None => Ok(py.None()),
    }
}

#[pymethods]
impl PyNerfModel {
    #[new]
    #[pyo3(signature = (*, width = 128, depth = 8, skip = 4, pos_freqs = 10, dir_freqs = 4,
        appearance_dim = 48, histogram_bins = 10, transient = true, transient_dim = 16,
        pose_feature_dim = 256, field = "mlp", hash_levels = 16, hash_log2_table_size = 19,
        hash_features_per_level = 2, hash_base_resolution = 16, hash_max_resolution = 2048,
        hash_bound = 1.0, occupancy_resolution = 64, hash_pose_freqs = 3, dtype = "float32",
        device = "cpu"))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        width: i64,
        depth: i64,
        skip: i64,
        pos_freqs: i64,
        dir_freqs: i64,
        appearance_dim: i64,
        histogram_bins: i64,
        transient: bool,
        transient_dim: i64,
        pose_feature_dim: i64,
        field: &str,
        hash_levels: i64,
        hash_log2_table_size: i64,
        hash_features_per_level: i64,
        hash_base_resolution: i64,
        hash_max_resolution: i64,
        hash_bound: f64,
        occupancy_resolution: i64,
        hash_pose_freqs: i64,
        dtype: &str,
        device: &str,
    ) -> PyResult<Self> {
        let field = match field {
            "mlp" => FieldConfig::Mlp,
            "hash" => FieldConfig::Hash(HashConfig {
                levels: hash_levels,
                log2_table_size: hash_log2_table_size,
                features_per_level: hash_features_per_level,
                base_resolution: hash_base_resolution,
                max_resolution: hash_max_resolution,
                bound: hash_bound,
                occupancy_resolution,
                pose_freqs: hash_pose_freqs,
            }),
            other => {
                return Err(raise(
                    py,
                    "ConfigError",
                    format!("field: expected \"mlp\" or \"hash\", got {other:?}"),
                ))
            }
        };
        let config = NerfHConfig {
            width,
            depth,
            skip,
            pos_freqs,
            dir_freqs,
            appearance_dim,
            histogram_bins,
            transient,
            transient_dim,
            pose_feature_dim,
        };
        let kind = dtype_arg(py, dtype)?;
        let device = device_arg(py, device)?;
        let model = run_released(py, move || {
            Ok(NerfModel::with_field(config, field, kind, device)?)
        })?;
        Ok(Self {
            inner: Mutex::new(model),
        })
    }

    /// The configuration as a dict (the constructor's keyword arguments but dtype/device).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (c, field) = {
            let m = self.lock().map_err(|e| e.into_py_err(py))?;
            (*m.config(), *m.field_config())
        };
        let d = PyDict::new(py);
        d.set_item("width", c.width)?;
        d.set_item("depth", c.depth)?;
        d.set_item("skip", c.skip)?;
        d.set_item("pos_freqs", c.pos_freqs)?;
        d.set_item("dir_freqs", c.dir_freqs)?;
        d.set_item("appearance_dim", c.appearance_dim)?;
        d.set_item("histogram_bins", c.histogram_bins)?;
        d.set_item("transient", c.transient)?;
        d.set_item("transient_dim", c.transient_dim)?;
        d.set_item("pose_feature_dim", c.pose_feature_dim)?;
        match field {
            FieldConfig::Mlp => d.set_item("field", "mlp")?,
            FieldConfig::Hash(h) => {
                d.set_item("field", "hash")?;
                d.set_item("hash_levels", h.levels)?;
                d.set_item("hash_log2_table_size", h.log2_table_size)?;
                d.set_item("hash_features_per_level", h.features_per_level)?;
                d.set_item("hash_base_resolution", h.base_resolution)?;
                d.set_item("hash_max_resolution", h.max_resolution)?;
                d.set_item("hash_bound", h.bound)?;
                d.set_item("occupancy_resolution", h.occupancy_resolution)?;
                d.set_item("hash_pose_freqs", h.pose_freqs)?;
            }
        }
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

    /// The variables of `group` ("color" or "pose") by name; the tensors alias the model's.
    fn variables<'py>(&self, py: Python<'py>, group: &str) -> PyResult<Bound<'py, PyDict>> {
        let g = group_arg(py, group)?;
        let vars = self.lock().map_err(|e| e.into_py_err(py))?.variables(g);
        named_dict(py, vars)
    }

    /// Number of scalar parameters of `group`.
    fn parameter_count(&self, py: Python<'_>, group: &str) -> PyResult<i64> {
        let g = group_arg(py, group)?;
        Ok(self
            .lock()
            .map_err(|e| e.into_py_err(py))?
            .parameter_count(g))
    }

    /// Freeze (`False`) or unfreeze (`True`) the variables of `group`.
    fn set_trainable(&self, py: Python<'_>, group: &str, trainable: bool) -> PyResult<()> {
        let g = group_arg(py, group)?;
        self.lock()
            .map_err(|e| e.into_py_err(py))?
            .set_trainable(g, trainable);
        Ok(())
    }

    /// Copy named tensors (every variable of both groups) into the model, in place.
    fn load_variables(&self, py: Python<'_>, tensors: &Bound<'_, PyDict>) -> PyResult<()> {
        let named = named_tensors_arg("tensors", tensors)?;
        run_released(py, move || Ok(self.lock()?.load_variables(&named)?))
    }

    /// Render rays; returns a dict (see `pmrs.nerf.NerfModel.render_rays`).
    #[pyo3(signature = (origins, directions, histogram, settings, *, pose = false))]
    fn render_rays<'py>(
        &self,
        py: Python<'py>,
        origins: &Bound<'_, PyAny>,
        directions: &Bound<'_, PyAny>,
        histogram: &Bound<'_, PyAny>,
        settings: &Bound<'_, PyAny>,
        pose: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let o = tensor_arg("origins", origins)?;
        let d = tensor_arg("directions", directions)?;
        let h = tensor_arg("histogram", histogram)?;
        let s = settings_arg(settings)?;
        let out = run_released(py, move || {
            Ok(self.lock()?.render_rays(&o, &d, &h, &s, pose)?)
        })?;
        let dict = PyDict::new(py);
        dict.set_item("rgb", to_py(py, out.rgb)?)?;
        dict.set_item("rgb_coarse", to_py(py, out.rgb_coarse)?)?;
        dict.set_item("depth", to_py(py, out.depth)?)?;
        dict.set_item("opacity", to_py(py, out.opacity)?)?;
        dict.set_item("pose_features", opt_py(py, out.pose_features)?)?;
        dict.set_item("samples", out.samples)?;
        match out.transient {
            Some(t) => {
                dict.set_item("rgb_transient", to_py(py, t.rgb)?)?;
                dict.set_item("beta", to_py(py, t.beta)?)?;
                dict.set_item("transient_sigma", to_py(py, t.sigma)?)?;
            }
            None => {
                for k in ["rgb_transient", "beta", "transient_sigma"] {
                    dict.set_item(k, py.None())?;
                }
            }
        }
        Ok(dict)
    }

    /// Render a whole image without gradients; returns `(rgb, depth, opacity)`.
    #[pyo3(signature = (c2w, intrinsics, histogram, settings, *, chunk = 8192))]
    fn render_image(
        &self,
        py: Python<'_>,
        c2w: &Bound<'_, PyAny>,
        intrinsics: PyIntrinsics,
        histogram: &Bound<'_, PyAny>,
        settings: &Bound<'_, PyAny>,
        chunk: i64,
    ) -> PyResult<(PyObject, PyObject, PyObject)> {
        let c = tensor_arg("c2w", c2w)?;
        let h = tensor_arg("histogram", histogram)?;
        let s = settings_arg(settings)?;
        let out = run_released(py, move || {
            Ok(self
                .lock()?
                .render_image(&c, &intrinsics.0, &h, &s, chunk)?)
        })?;
        Ok((
            to_py(py, out.rgb)?,
            to_py(py, out.depth)?,
            to_py(py, out.opacity)?,
        ))
    }

    /// PoseMaps `[B, H/stride, W/stride, C]` at poses `c2w` `[B, 3|4, 4]`.
    #[pyo3(signature = (c2w, intrinsics, histogram, settings, *, stride = 16))]
    fn render_posemap(
        &self,
        py: Python<'_>,
        c2w: &Bound<'_, PyAny>,
        intrinsics: PyIntrinsics,
        histogram: &Bound<'_, PyAny>,
        settings: &Bound<'_, PyAny>,
        stride: i64,
    ) -> PyResult<PyObject> {
        let c = tensor_arg("c2w", c2w)?;
        let h = tensor_arg("histogram", histogram)?;
        let s = settings_arg(settings)?;
        let out = run_released(py, move || {
            Ok(self
                .lock()?
                .render_posemap(&c, &intrinsics.0, &h, &s, stride)?)
        })?;
        to_py(py, out)
    }

    /// Hash field: switch the fused backward scatter of the table gradient on or off (see
    /// `HashField::set_deferred_table_grad`); an error for the MLP field.
    fn set_deferred_table_grad(&self, py: Python<'_>, on: bool) -> PyResult<()> {
        self.with_hash_field(py, |f| f.set_deferred_table_grad(on))
    }

    /// Hash field: the fused encoding Jacobian for renders differentiated with respect to the
    /// positions, on (default) or off (see `HashField::set_fused_position_grad`); an error for
    /// the MLP field.
    fn set_fused_position_grad(&self, py: Python<'_>, on: bool) -> PyResult<()> {
        self.with_hash_field(py, |f| f.set_fused_position_grad(on))
    }

    /// Samples per block of the pose branch's composites (0: one piece; see
    /// `PoseBranch::set_composite_block`).
    fn set_pose_composite_block(&self, py: Python<'_>, samples: i64) -> PyResult<()> {
        let m = self.lock().map_err(|e| e.into_py_err(py))?;
        m.pose_branch()
            .set_composite_block(samples)
            .map_err(|e| BindError::from(e).into_py_err(py))
    }

    /// The current block size of the pose branch's composites (0: one piece).
    fn pose_composite_block(&self, py: Python<'_>) -> PyResult<i64> {
        let m = self.lock().map_err(|e| e.into_py_err(py))?;
        Ok(m.pose_branch().composite_block())
    }

    /// Hash field: the `(x01, leaf)` pairs of the renders since the last call.
    fn take_pending<'py>(&self, py: Python<'py>) -> PyResult<Vec<(PyObject, PyObject)>> {
        let pending = {
            let m = self.lock().map_err(|e| e.into_py_err(py))?;
            match m.hash_field() {
                Some((f, _)) => f
                    .take_pending()
                    .map_err(|e| BindError::from(e).into_py_err(py))?,
                None => Vec::new(),
            }
        };
        pending
            .into_iter()
            .map(|(x, leaf)| Ok((to_py(py, x)?, to_py(py, leaf)?)))
            .collect()
    }

    /// Hash field: the table gradient `[entries, F]` of `sum(encode(x01) * grad)` (the fused
    /// backward scatter).
    fn table_gradient(
        &self,
        py: Python<'_>,
        x01: &Bound<'_, PyAny>,
        grad: &Bound<'_, PyAny>,
    ) -> PyResult<PyObject> {
        let x = tensor_arg("x01", x01)?;
        let g = tensor_arg("grad", grad)?;
        let out = run_released(py, move || {
            let m = self.lock()?;
            match m.hash_field() {
                Some((f, _)) => Ok(f.encoding().table_gradient_fused(&x, &g)?),
                None => Err(BindError::from(pm_apr::AprError::Config {
                    arg: "field".into(),
                    message: "the MLP field has no hash table".into(),
                })),
            }
        })?;
        to_py(py, out)
    }

    /// Refresh the hash field's occupancy grid; returns the fraction of occupied cells.
    #[pyo3(signature = (*, step, decay = 0.95, alpha_threshold = 0.01, fraction = 1.0, seed = 0))]
    fn update_occupancy(
        &self,
        py: Python<'_>,
        step: f64,
        decay: f64,
        alpha_threshold: f64,
        fraction: f64,
        seed: u64,
    ) -> PyResult<f64> {
        let u = OccupancyUpdate {
            decay,
            alpha_threshold,
            step,
            fraction,
            seed,
        };
        run_released(py, || {
            let m = self.lock()?;
            Ok(m.update_occupancy(&u)?)
        })
    }

    fn decode_pose(&self, py: Python<'_>, posemap: &Bound<'_, PyAny>) -> PyResult<PyObject> {
        let p = tensor_arg("posemap", posemap)?;
        let out = run_released(py, move || Ok(self.lock()?.decode_pose(&p)?))?;
        to_py(py, out)
    }

    fn __repr__(&self) -> String {
        match self.inner.lock() {
            Ok(m) => {
                let c = m.config();
                format!(
                    "NerfModel(width={}, depth={}, transient={}, pose_feature_dim={}, \
                     color_parameters={}, pose_parameters={})",
                    c.width,
                    c.depth,
                    c.transient,
                    c.pose_feature_dim,
                    m.parameter_count(Group::Color),
                    m.parameter_count(Group::Pose)
                )
            }
            Err(_) => "NerfModel(<poisoned>)".to_owned(),
        }
    }
}

/// Luminance histograms `[B, bins]` of images `[H, W, 3]` / `[B, H, W, 3]` in `[0, 1]`.
#[pyfunction]
#[pyo3(signature = (image, bins = 10))]
fn nerf_luminance_histogram(
    py: Python<'_>,
    image: &Bound<'_, PyAny>,
    bins: i64,
) -> PyResult<PyObject> {
    let image = tensor_arg("image", image)?;
    let out = run_released(py, move || Ok(pm_apr::luminance_histogram(&image, bins)?))?;
    to_py(py, out)
}

/// NeRF-W's loss (see `pmrs.nerf.nerfw_loss`).
#[pyfunction]
#[pyo3(signature = (rgb_pred, rgb_target, *, beta = None, transient_sigma = None, lambda_u = 0.01))]
fn nerf_nerfw_loss(
    py: Python<'_>,
    rgb_pred: &Bound<'_, PyAny>,
    rgb_target: &Bound<'_, PyAny>,
    beta: Option<&Bound<'_, PyAny>>,
    transient_sigma: Option<&Bound<'_, PyAny>>,
    lambda_u: f64,
) -> PyResult<PyObject> {
    let p = tensor_arg("rgb_pred", rgb_pred)?;
    let t = tensor_arg("rgb_target", rgb_target)?;
    let b = opt_tensor_arg("beta", beta)?;
    let s = opt_tensor_arg("transient_sigma", transient_sigma)?;
    let out = run_released(py, move || {
        Ok(pm_apr::nerfw_loss(
            &p,
            b.as_ref(),
            s.as_ref(),
            &t,
            lambda_u,
        )?)
    })?;
    to_py(py, out)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyNerfModel>()?;
    m.add("NERF_BETA_MIN", pm_apr::nerf::BETA_MIN)?;
    m.add_function(wrap_pyfunction!(nerf_luminance_histogram, m)?)?;
    m.add_function(wrap_pyfunction!(nerf_nerfw_loss, m)?)?;
    Ok(())
}
