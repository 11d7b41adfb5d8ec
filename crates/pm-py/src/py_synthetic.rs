//! Bindings of `pm_data::synthetic`: the built-in synthetic room (exact rendering,
//! seeded trajectories, the 7-Scenes-format writer). Documented in `pmrs.synthetic`.

use crate::convert::{tensor_arg, to_py};
use crate::errors::{run_released, BindError};
use crate::py_render::PyIntrinsics;
use pm_data::synthetic::{
    self, SyntheticDataset, SyntheticScene, TrajectoryOptions, ROOM_FACE_NAMES,
};
use pm_data::Frame;
use pm_render::camera::{self, Intrinsics};
use pm_render::RenderError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;
use tch::{Device, Kind, Tensor};

/// `c2w` `[B, 3, 4]` / `[B, 4, 4]` (validated) as host 4x4 matrices.
fn host_poses(c2w: &Tensor) -> Result<Vec<nalgebra::Matrix4<f64>>, RenderError> {
    let b = camera::check_c2w("c2w", c2w)?;
    let rows = c2w.size()[1];
    let host = c2w
        .f_detach()?
        .f_to_device(Device::Cpu)?
        .f_to_kind(Kind::Double)?
        .f_contiguous()?;
    let flat = Vec::<f64>::try_from(&host.f_reshape([-1])?)?;
    let per = (rows * 4) as usize;
    let poses: Vec<nalgebra::Matrix4<f64>> = flat
        .chunks_exact(per)
        .map(|p| {
            let mut m = nalgebra::Matrix4::identity();
            for (k, v) in p.iter().enumerate() {
                m[(k / 4, k % 4)] = *v;
            }
            m
        })
        .collect();
    if poses.len() as i64 != b {
        return Err(RenderError::value("c2w", "could not read the poses"));
    }
    Ok(poses)
}

/// A libtorch error as a [`BindError`].
fn torch_err(e: tch::TchError) -> BindError {
    RenderError::from(e).into()
}

/// Render `c2w` poses with `intrinsics`: `(rgb [B, H, W, 3], depth [B, H, W], z_depth
/// [B, H, W])`, float32, on `c2w`'s device.
#[pyfunction]
fn synthetic_render(
    py: Python<'_>,
    c2w: &Bound<'_, PyAny>,
    intrinsics: PyIntrinsics,
) -> PyResult<(PyObject, PyObject, PyObject)> {
    let c2w = tensor_arg("c2w", c2w)?;
    let intr = intrinsics.0;
    let (rgb, depth, z) = run_released(py, move || {
        let poses = host_poses(&c2w)?;
        let scene = SyntheticScene::default_room();
        let (h, w) = (intr.height, intr.width);
        let n = (h * w) as usize;
        let mut rgb = Vec::with_capacity(poses.len() * n * 3);
        let mut depth = Vec::with_capacity(poses.len() * n);
        let mut z = Vec::with_capacity(poses.len() * n);
        for p in &poses {
            let img = scene.render(p, &intr);
            rgb.extend_from_slice(&img.rgb);
            depth.extend_from_slice(&img.depth);
            z.extend_from_slice(&img.z_depth);
        }
        let b = poses.len() as i64;
        let device = c2w.device();
        let out = |v: &[f32], shape: &[i64]| -> Result<Tensor, BindError> {
            Tensor::f_from_slice(v)
                .and_then(|t| t.f_view(shape))
                .and_then(|t| t.f_to_device(device))
                .map_err(torch_err)
        };
        Ok((
            out(&rgb, &[b, h, w, 3])?,
            out(&depth, &[b, h, w])?,
            out(&z, &[b, h, w])?,
        ))
    })?;
    Ok((to_py(py, rgb)?, to_py(py, depth)?, to_py(py, z)?))
}

/// Intrinsics with square pixels, centred principal point and a horizontal field of view in
/// degrees (the synthetic dataset's default: 160 x 120, 60 degrees).
#[pyfunction]
#[pyo3(signature = (width = 160, height = 120, fov_x_deg = 60.0))]
fn synthetic_intrinsics(
    py: Python<'_>,
    width: i64,
    height: i64,
    fov_x_deg: f64,
) -> PyResult<PyIntrinsics> {
    synthetic::intrinsics_from_fov_deg(width, height, fov_x_deg)
        .map(PyIntrinsics)
        .map_err(|e| BindError::from(e).into_py_err(py))
}

/// The room's bounds and the surface names: `{"room_min", "room_max", "surfaces"}`.
#[pyfunction]
fn synthetic_room(py: Python<'_>) -> PyResult<PyObject> {
    let s = SyntheticScene::default_room();
    let d = PyDict::new(py);
    d.set_item("room_min", [s.room_min.x, s.room_min.y, s.room_min.z])?;
    d.set_item("room_max", [s.room_max.x, s.room_max.y, s.room_max.z])?;
    let names: Vec<String> = (0..s.surface_count())
        .map(|i| s.surface_name(i).unwrap_or_default().to_owned())
        .collect();
    d.set_item("surfaces", names)?;
    d.set_item("room_faces", ROOM_FACE_NAMES.len())?;
    Ok(d.into_any().unbind())
}

/// A count argument: a non-negative integer (validated further by `TrajectoryOptions`).
fn count(name: &str, v: i64) -> Result<usize, BindError> {
    usize::try_from(v).map_err(|_| {
        BindError::from(RenderError::value(
            name,
            format!("expected a non-negative count, got {v}"),
        ))
    })
}

#[allow(clippy::too_many_arguments)]
fn options(
    seed: u64,
    intrinsics: Option<PyIntrinsics>,
    width: i64,
    height: i64,
    fov_x_deg: f64,
    train_sequences: i64,
    test_sequences: i64,
    frames_per_sequence: i64,
    jitter_m: f64,
    jitter_deg: f64,
) -> Result<TrajectoryOptions, BindError> {
    let intrinsics: Intrinsics = match intrinsics {
        Some(i) => i.0,
        None => synthetic::intrinsics_from_fov_deg(width, height, fov_x_deg)?,
    };
    let opts = TrajectoryOptions {
        seed,
        intrinsics,
        train_sequences: count("train_sequences", train_sequences)?,
        test_sequences: count("test_sequences", test_sequences)?,
        frames_per_sequence: count("frames_per_sequence", frames_per_sequence)?,
        jitter_m,
        jitter_deg,
    };
    opts.validate()?;
    Ok(opts)
}

/// Stack the frames' 4x4 `c2w` into a `[N, 4, 4]` float64 tensor.
fn poses_tensor(frames: &[Frame]) -> Result<Tensor, BindError> {
    let mut v = Vec::with_capacity(frames.len() * 16);
    for f in frames {
        for r in 0..4 {
            for c in 0..4 {
                v.push(f.c2w[(r, c)]);
            }
        }
    }
    Tensor::f_from_slice(&v)
        .and_then(|t| t.f_view([frames.len() as i64, 4, 4]))
        .map_err(torch_err)
}

/// The summary dict of a generated (or written) dataset.
fn summary(py: Python<'_>, ds: &SyntheticDataset, root: Option<PathBuf>) -> PyResult<PyObject> {
    let d = PyDict::new(py);
    let frames = match &root {
        Some(dir) => ds.rooted(dir),
        None => ds.frames.clone(),
    };
    d.set_item("root", root.map(|p| p.display().to_string()))?;
    d.set_item("intrinsics", PyIntrinsics(ds.options.intrinsics))?;
    d.set_item("seed", ds.options.seed)?;
    d.set_item("frames_per_sequence", ds.options.frames_per_sequence)?;
    d.set_item("train_sequences", ds.train_sequences.clone())?;
    d.set_item("test_sequences", ds.test_sequences.clone())?;
    for (split, list) in [("train", &frames.train), ("test", &frames.test)] {
        let names: Vec<&str> = list.iter().map(|f| f.name.as_str()).collect();
        let paths: Vec<String> = list
            .iter()
            .map(|f| f.image_path.display().to_string())
            .collect();
        let c2w = poses_tensor(list).map_err(|e| e.into_py_err(py))?;
        d.set_item(format!("{split}_names"), names)?;
        d.set_item(format!("{split}_image_paths"), paths)?;
        d.set_item(format!("{split}_c2w"), to_py(py, c2w)?)?;
    }
    Ok(d.into_any().unbind())
}

/// Generate the trajectories without rendering: a summary dict (see `pmrs.synthetic`).
#[pyfunction]
#[pyo3(signature = (*, seed = 0, intrinsics = None, width = 160, height = 120, fov_x_deg = 60.0,
    train_sequences = 3, test_sequences = 1, frames_per_sequence = 100, jitter_m = 0.05,
    jitter_deg = 3.0))]
#[allow(clippy::too_many_arguments)]
fn synthetic_generate(
    py: Python<'_>,
    seed: u64,
    intrinsics: Option<PyIntrinsics>,
    width: i64,
    height: i64,
    fov_x_deg: f64,
    train_sequences: i64,
    test_sequences: i64,
    frames_per_sequence: i64,
    jitter_m: f64,
    jitter_deg: f64,
) -> PyResult<PyObject> {
    let ds = run_released(py, move || {
        let opts = options(
            seed,
            intrinsics,
            width,
            height,
            fov_x_deg,
            train_sequences,
            test_sequences,
            frames_per_sequence,
            jitter_m,
            jitter_deg,
        )?;
        Ok(SyntheticScene::default_room().generate(&opts)?)
    })?;
    summary(py, &ds, None)
}

/// Generate, render and write the dataset to `dir` in the 7-Scenes format; a summary dict.
#[pyfunction]
#[pyo3(signature = (dir, *, seed = 0, intrinsics = None, width = 160, height = 120,
    fov_x_deg = 60.0, train_sequences = 3, test_sequences = 1, frames_per_sequence = 100,
    jitter_m = 0.05, jitter_deg = 3.0))]
#[allow(clippy::too_many_arguments)]
fn synthetic_write_dataset(
    py: Python<'_>,
    dir: PathBuf,
    seed: u64,
    intrinsics: Option<PyIntrinsics>,
    width: i64,
    height: i64,
    fov_x_deg: f64,
    train_sequences: i64,
    test_sequences: i64,
    frames_per_sequence: i64,
    jitter_m: f64,
    jitter_deg: f64,
) -> PyResult<PyObject> {
    let root = dir.clone();
    let ds = run_released(py, move || {
        let opts = options(
            seed,
            intrinsics,
            width,
            height,
            fov_x_deg,
            train_sequences,
            test_sequences,
            frames_per_sequence,
            jitter_m,
            jitter_deg,
        )?;
        let ds = SyntheticScene::default_room().generate(&opts)?;
        ds.write(&dir)?;
        Ok(ds)
    })?;
    summary(py, &ds, Some(root))
}

/// Add this module's functions to `pmrs._core`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(synthetic_render, m)?)?;
    m.add_function(wrap_pyfunction!(synthetic_intrinsics, m)?)?;
    m.add_function(wrap_pyfunction!(synthetic_room, m)?)?;
    m.add_function(wrap_pyfunction!(synthetic_generate, m)?)?;
    m.add_function(wrap_pyfunction!(synthetic_write_dataset, m)?)?;
    Ok(())
}
