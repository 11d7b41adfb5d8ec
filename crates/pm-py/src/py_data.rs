//! Bindings of `pm_data`: map-style datasets that decode images on demand (in Rust,
//! in parallel for batches) and yield torch tensors; the unlabelled split holds no poses.

use crate::convert::to_py;
use crate::errors::{run_released, BindError};
use crate::py_render::PyIntrinsics;
use pm_data::image::{self as img, ImageOptions, RgbImage};
use pm_data::world::WorldSetup;
use pm_data::{self as data, Frame, UnposedFrame};
use pm_render::RenderError;
use pyo3::exceptions::PyIndexError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

fn err(py: Python<'_>, e: impl Into<BindError>) -> PyErr {
    e.into().into_py_err(py)
}

/// Decoded images kept in memory, up to a number of entries (0: no cache).
#[derive(Debug, Default)]
struct Cache {
    limit: usize,
    items: Mutex<HashMap<usize, Arc<RgbImage>>>,
}

impl Cache {
    fn get(&self, i: usize) -> Option<Arc<RgbImage>> {
        self.items.lock().ok()?.get(&i).cloned()
    }
    fn put(&self, i: usize, im: Arc<RgbImage>) {
        if self.limit == 0 {
            return;
        }
        if let Ok(mut m) = self.items.lock() {
            if m.len() < self.limit {
                m.insert(i, im);
            }
        }
    }
}

fn index(i: isize, len: usize) -> PyResult<usize> {
    let j = if i < 0 { i + len as isize } else { i };
    if j < 0 || j as usize >= len {
        return Err(PyIndexError::new_err(format!(
            "index {i} out of range for a dataset of {len} images"
        )));
    }
    Ok(j as usize)
}

fn matrix_tensor(m: &nalgebra::Matrix4<f64>) -> tch::Tensor {
    let v: Vec<f64> = (0..4)
        .flat_map(|i| (0..4).map(move |j| (i, j)))
        .map(|(i, j)| m[(i, j)])
        .collect();
    tch::Tensor::from_slice(&v).view([4, 4])
}

/// Posed images of one split. `ds[i]` is a dict with `image` (`[H, W, 3]` float32 in [0, 1]),
/// `c2w` (`[4, 4]` float32, NeRF world when a world set-up is attached, else dataset units),
/// `c2w_dataset` (`[4, 4]` float64, dataset units, OpenGL axes), `intrinsics` (of the decoded
/// image, i.e. after downsampling) and `name`.
#[pyclass(name = "PosedImages", module = "pmrs.data", frozen)]
#[derive(Debug)]
pub struct PyPosedImages {
    frames: Vec<Frame>,
    opts: ImageOptions,
    world: Option<WorldSetup>,
    cache: Cache,
}

impl PyPosedImages {
    fn decode(&self, i: usize) -> Result<Arc<RgbImage>, BindError> {
        if let Some(im) = self.cache.get(i) {
            return Ok(im);
        }
        let f = &self.frames[i];
        let im = Arc::new(img::load(
            &f.image_path,
            &self.opts,
            Some(&f.intrinsics),
            f.distortion.as_ref(),
        )?);
        self.cache.put(i, im.clone());
        Ok(im)
    }

    fn pose(&self, f: &Frame) -> nalgebra::Matrix4<f64> {
        match &self.world {
            Some(w) => w.to_nerf(&f.c2w),
            None => f.c2w,
        }
    }

    fn scaled_intrinsics(&self, f: &Frame) -> Result<PyIntrinsics, BindError> {
        Ok(PyIntrinsics(
            f.intrinsics.scaled(self.opts.downsample as f64)?,
        ))
    }
}

#[pymethods]
impl PyPosedImages {
    fn __len__(&self) -> usize {
        self.frames.len()
    }

    fn __getitem__<'py>(&self, py: Python<'py>, i: isize) -> PyResult<Bound<'py, PyDict>> {
        let i = index(i, self.frames.len())?;
        let im = py
            .allow_threads(|| crate::errors::guard(|| self.decode(i)))
            .map_err(|e| e.into_py_err(py))?;
        let f = &self.frames[i];
        let d = PyDict::new(py);
        let image = im.to_tensor().map_err(|e| err(py, e))?;
        d.set_item("image", to_py(py, image)?)?;
        let c2w = matrix_tensor(&self.pose(f)).to_kind(tch::Kind::Float);
        d.set_item("c2w", to_py(py, c2w)?)?;
        d.set_item("c2w_dataset", to_py(py, matrix_tensor(&f.c2w))?)?;
        d.set_item(
            "intrinsics",
            self.scaled_intrinsics(f).map_err(|e| e.into_py_err(py))?,
        )?;
        d.set_item("name", &f.name)?;
        d.set_item("index", i)?;
        Ok(d)
    }

    /// All poses `[N, 4, 4]` float64: NeRF world (`world=True`, when a set-up is attached) or
    /// dataset units.
    #[pyo3(signature = (world = true))]
    fn poses(&self, py: Python<'_>, world: bool) -> PyResult<PyObject> {
        let mats: Vec<tch::Tensor> = self
            .frames
            .iter()
            .map(|f| matrix_tensor(&if world { self.pose(f) } else { f.c2w }))
            .collect();
        let t = tch::Tensor::f_stack(&mats, 0).map_err(|e| err(py, RenderError::from(e)))?;
        to_py(py, t)
    }

    /// Decode the images at `indices` in parallel: `[B, H, W, 3]` float32 (same size needed).
    fn images(&self, py: Python<'_>, indices: Vec<isize>) -> PyResult<PyObject> {
        let idx: Vec<usize> = indices
            .iter()
            .map(|&i| index(i, self.frames.len()))
            .collect::<PyResult<_>>()?;
        let frames: Vec<&Frame> = idx.iter().map(|&i| &self.frames[i]).collect();
        let opts = self.opts;
        let paths: Vec<PathBuf> = frames.iter().map(|f| f.image_path.clone()).collect();
        let intr: Vec<_> = frames.iter().map(|f| Some(f.intrinsics)).collect();
        let dist: Vec<_> = frames.iter().map(|f| f.distortion).collect();
        let t = run_released(py, move || {
            let ims = img::load_many(&paths, &opts, &intr, &dist)?;
            let tensors: Vec<tch::Tensor> = ims
                .iter()
                .map(|im| im.to_tensor())
                .collect::<Result<_, _>>()?;
            Ok(tch::Tensor::f_stack(&tensors, 0).map_err(RenderError::from)?)
        })?;
        to_py(py, t)
    }

    /// Frame names, in order.
    #[getter]
    fn names(&self) -> Vec<String> {
        self.frames.iter().map(|f| f.name.clone()).collect()
    }

    /// Image paths, in order.
    #[getter]
    fn paths(&self) -> Vec<String> {
        self.frames
            .iter()
            .map(|f| f.image_path.display().to_string())
            .collect()
    }

    /// Intrinsics of frame `i` after downsampling.
    fn intrinsics(&self, py: Python<'_>, i: isize) -> PyResult<PyIntrinsics> {
        let i = index(i, self.frames.len())?;
        self.scaled_intrinsics(&self.frames[i])
            .map_err(|e| e.into_py_err(py))
    }

    /// The world set-up attached (a dict), or None.
    #[getter]
    fn world<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        world_dict(py, self.world.as_ref())
    }

    fn __repr__(&self) -> String {
        format!(
            "PosedImages({} images, downsample={}, world={})",
            self.frames.len(),
            self.opts.downsample,
            self.world.is_some()
        )
    }
}

fn world_dict<'py>(
    py: Python<'py>,
    w: Option<&WorldSetup>,
) -> PyResult<Option<Bound<'py, PyDict>>> {
    let Some(w) = w else { return Ok(None) };
    let d = PyDict::new(py);
    d.set_item(
        "average_c2w",
        w.average_c2w.iter().map(|r| r.to_vec()).collect::<Vec<_>>(),
    )?;
    d.set_item("scale", w.scale)?;
    d.set_item("near", w.near)?;
    d.set_item("far", w.far)?;
    d.set_item("n_train", w.n_train)?;
    Ok(Some(d))
}

/// Images whose poses are withheld (PMNet_ud's unlabelled split): `ds[i]` has `image`,
/// `intrinsics` and `name`, and there is no pose anywhere in this object.
#[pyclass(name = "UnlabelledImages", module = "pmrs.data", frozen)]
#[derive(Debug)]
pub struct PyUnlabelledImages {
    frames: Vec<UnposedFrame>,
    opts: ImageOptions,
}

#[pymethods]
impl PyUnlabelledImages {
    fn __len__(&self) -> usize {
        self.frames.len()
    }

    fn __getitem__<'py>(&self, py: Python<'py>, i: isize) -> PyResult<Bound<'py, PyDict>> {
        let i = index(i, self.frames.len())?;
        let f = self.frames[i].clone();
        let opts = self.opts;
        let im = run_released(py, move || {
            Ok(img::load(
                &f.image_path,
                &opts,
                Some(&f.intrinsics),
                f.distortion.as_ref(),
            )?)
        })?;
        let f = &self.frames[i];
        let d = PyDict::new(py);
        d.set_item("image", to_py(py, im.to_tensor().map_err(|e| err(py, e))?)?)?;
        let k = f
            .intrinsics
            .scaled(opts.downsample as f64)
            .map_err(|e| err(py, e))?;
        d.set_item("intrinsics", PyIntrinsics(k))?;
        d.set_item("name", &f.name)?;
        Ok(d)
    }

    /// Frame names, in order.
    #[getter]
    fn names(&self) -> Vec<String> {
        self.frames.iter().map(|f| f.name.clone()).collect()
    }

    fn __repr__(&self) -> String {
        format!("UnlabelledImages({} images, no poses)", self.frames.len())
    }
}

/// Load a scene: returns `(train, test, world_file)` as `PosedImages` and the path of the
/// world set-up file used (or None). See `pmrs.data.load_scene`.
/// The dataset kinds of `load_scene` (`pm_data::KINDS`, without aliases).
#[pyfunction]
fn data_kinds() -> Vec<&'static str> {
    data::KINDS.to_vec()
}

#[pyfunction]
#[pyo3(signature = (kind, root, *, downsample = 1, white_background = true, world = true,
    world_file = None, world_dir = None, eval_split = "test_or_val", cache = 0,
    train_every = None, test_every = None, images_dir = None, holdout_every = None))]
#[allow(clippy::too_many_arguments)]
fn data_load_scene(
    py: Python<'_>,
    kind: &str,
    root: PathBuf,
    downsample: usize,
    white_background: bool,
    world: bool,
    world_file: Option<PathBuf>,
    world_dir: Option<PathBuf>,
    eval_split: &str,
    cache: usize,
    train_every: Option<usize>,
    test_every: Option<usize>,
    images_dir: Option<PathBuf>,
    holdout_every: Option<usize>,
) -> PyResult<(PyPosedImages, PyPosedImages, Option<String>)> {
    if downsample == 0 {
        return Err(err(
            py,
            RenderError::value("downsample", "expected a factor >= 1, got 0"),
        ));
    }
    let kind = kind.to_owned();
    let o = data::LoadOptions {
        eval_split: data::parse_eval_split(eval_split).map_err(|e| err(py, e))?,
        train_every,
        test_every,
        images_dir,
        holdout_every,
    };
    let root2 = root.clone();
    let (scene, points) = run_released(py, move || {
        let loaded = data::load_scene(&kind, &root2, &o)?;
        Ok::<_, BindError>((loaded.frames, loaded.points))
    })?;
    let (setup, file) = if world {
        let train = scene.train.clone();
        let store = world_dir.unwrap_or(root);
        let (s, f) = run_released(py, move || {
            Ok(WorldSetup::resolve(
                &store,
                &train,
                points.as_deref(),
                world_file.as_deref(),
            )?)
        })?;
        (Some(s), f.map(|p| p.display().to_string()))
    } else {
        (None, None)
    };
    let opts = ImageOptions {
        downsample,
        white_background,
    };
    let make = |frames: Vec<Frame>| PyPosedImages {
        frames,
        opts,
        world: setup.clone(),
        cache: Cache {
            limit: cache,
            items: Mutex::new(HashMap::new()),
        },
    };
    Ok((make(scene.train), make(scene.test), file))
}

/// Split `test` into (unlabelled images without poses, remaining labelled images).
#[pyfunction]
#[pyo3(signature = (test, fraction, seed = 0))]
fn data_split_unlabelled(
    py: Python<'_>,
    test: &PyPosedImages,
    fraction: f64,
    seed: u64,
) -> PyResult<(PyUnlabelledImages, PyPosedImages)> {
    let (u, l) = data::split_unlabelled(&test.frames, fraction, seed).map_err(|e| err(py, e))?;
    Ok((
        PyUnlabelledImages {
            frames: u,
            opts: test.opts,
        },
        PyPosedImages {
            frames: l,
            opts: test.opts,
            world: test.world.clone(),
            cache: Cache {
                limit: test.cache.limit,
                items: Mutex::new(HashMap::new()),
            },
        },
    ))
}

/// Map poses between the NeRF world and dataset units with a world set-up given by its
/// `average_c2w` (4x4) and `scale`: `to_dataset=True` maps NeRF -> dataset, else dataset ->
/// NeRF. `c2w` is `[B, 3, 4]` or `[B, 4, 4]` (any float dtype); returns float64 `[B, 4, 4]`.
#[pyfunction]
#[pyo3(signature = (c2w, average_c2w, scale, *, to_dataset = true))]
fn data_world_map(
    py: Python<'_>,
    c2w: &Bound<'_, PyAny>,
    average_c2w: [[f64; 4]; 4],
    scale: f64,
    to_dataset: bool,
) -> PyResult<PyObject> {
    let c2w = crate::convert::tensor_arg("c2w", c2w)?;
    let out = run_released(py, move || {
        let b = pm_render::camera::check_c2w("c2w", &c2w)?;
        if !(scale.is_finite() && scale > 0.0) {
            return Err(RenderError::value("scale", format!("expected > 0, got {scale}")).into());
        }
        let setup = WorldSetup {
            average_c2w,
            scale,
            near: 0.0,
            far: 1.0,
            n_train: 0,
            key: None,
        };
        let host = c2w
            .f_to_kind(tch::Kind::Double)
            .and_then(|t| t.f_to_device(tch::Device::Cpu))
            .and_then(|t| t.f_contiguous())
            .map_err(RenderError::from)?;
        let rows = host.size()[1] as usize;
        let flat: Vec<f64> = Vec::try_from(host.f_view([-1]).map_err(RenderError::from)?)
            .map_err(RenderError::from)?;
        let mut out = Vec::with_capacity(b as usize * 16);
        for k in 0..b as usize {
            let mut m = nalgebra::Matrix4::identity();
            for i in 0..rows.min(3) {
                for j in 0..4 {
                    m[(i, j)] = flat[k * rows * 4 + i * 4 + j];
                }
            }
            let r = if to_dataset {
                setup.to_dataset(&m)
            } else {
                setup.to_nerf(&m)
            };
            for i in 0..4 {
                for j in 0..4 {
                    out.push(r[(i, j)]);
                }
            }
        }
        Ok(tch::Tensor::from_slice(&out)
            .f_view([b, 4, 4])
            .map_err(RenderError::from)?)
    })?;
    to_py(py, out)
}

/// Add this module's classes and functions to `pmrs._core`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPosedImages>()?;
    m.add_class::<PyUnlabelledImages>()?;
    m.add_function(wrap_pyfunction!(data_load_scene, m)?)?;
    m.add_function(wrap_pyfunction!(data_kinds, m)?)?;
    m.add_function(wrap_pyfunction!(data_split_unlabelled, m)?)?;
    m.add_function(wrap_pyfunction!(data_world_map, m)?)?;
    Ok(())
}
