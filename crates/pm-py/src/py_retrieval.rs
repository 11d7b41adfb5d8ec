//! Bindings of `pm_render::retrieval` (functions `retrieval_*`, class `RetrievalIndex`).
//! The documented public API is `pmrs.retrieval` in `python/pmrs`.

use crate::convert::{tensor_arg, to_py};
use crate::errors::{run_released, BindError};
use pm_render::retrieval::{self, RetrievalIndex};
use pyo3::prelude::*;
use std::sync::Mutex;

/// Thumbnail descriptors `[B, 3 * size * size]`; see `pmrs.retrieval.thumbnail_descriptors`.
#[pyfunction]
#[pyo3(signature = (images, size = retrieval::DEFAULT_THUMBNAIL_SIZE))]
fn retrieval_thumbnail_descriptors(
    py: Python<'_>,
    images: &Bound<'_, PyAny>,
    size: i64,
) -> PyResult<PyObject> {
    let images = tensor_arg("images", images)?;
    let d = run_released(py, move || {
        Ok(retrieval::thumbnail_descriptors(&images, size)?)
    })?;
    to_py(py, d)
}

/// `(scores [Q, k], indices [Q, k] int64)`; see `pmrs.retrieval.nearest`.
#[pyfunction]
#[pyo3(signature = (query, database, k = 1))]
fn retrieval_nearest(
    py: Python<'_>,
    query: &Bound<'_, PyAny>,
    database: &Bound<'_, PyAny>,
    k: i64,
) -> PyResult<(PyObject, PyObject)> {
    let query = tensor_arg("query", query)?;
    let database = tensor_arg("database", database)?;
    let (s, i) = run_released(py, move || Ok(retrieval::nearest(&query, &database, k)?))?;
    Ok((to_py(py, s)?, to_py(py, i)?))
}

/// `pm_render::retrieval::RetrievalIndex`; see `pmrs.retrieval.RetrievalIndex`.
#[pyclass(name = "RetrievalIndex", module = "pmrs.retrieval", frozen)]
#[derive(Debug)]
pub struct PyRetrievalIndex {
    inner: Mutex<RetrievalIndex>,
}

#[pymethods]
impl PyRetrievalIndex {
    #[new]
    #[pyo3(signature = (train_images, train_c2w, size = retrieval::DEFAULT_THUMBNAIL_SIZE))]
    fn new(
        py: Python<'_>,
        train_images: &Bound<'_, PyAny>,
        train_c2w: &Bound<'_, PyAny>,
        size: i64,
    ) -> PyResult<Self> {
        let images = tensor_arg("train_images", train_images)?;
        let c2w = tensor_arg("train_c2w", train_c2w)?;
        let index = run_released(py, move || Ok(RetrievalIndex::new(&images, &c2w, size)?))?;
        Ok(Self {
            inner: Mutex::new(index),
        })
    }

    /// Number of database images.
    fn __len__(&self, py: Python<'_>) -> PyResult<usize> {
        let index =
            crate::errors::lock(&self.inner, "retrieval index").map_err(|e| e.into_py_err(py))?;
        Ok(index.len())
    }

    /// Thumbnail side.
    #[getter]
    fn size(&self, py: Python<'_>) -> PyResult<i64> {
        let index =
            crate::errors::lock(&self.inner, "retrieval index").map_err(|e| e.into_py_err(py))?;
        Ok(index.size())
    }

    /// The database descriptors `[N, D]` (aliasing the index's).
    fn descriptors(&self, py: Python<'_>) -> PyResult<PyObject> {
        let d = crate::errors::lock(&self.inner, "retrieval index")
            .map_err(|e| e.into_py_err(py))?
            .descriptors()
            .shallow_clone();
        to_py(py, d)
    }

    /// `(c2w [Q, 4, 4] float64, indices [Q] int64, scores [Q] float64)`, CPU tensors.
    fn localize(
        &self,
        py: Python<'_>,
        query_images: &Bound<'_, PyAny>,
    ) -> PyResult<(PyObject, PyObject, PyObject)> {
        let images = tensor_arg("query_images", query_images)?;
        let (c2w, idx, scores) = run_released(py, move || {
            let index = crate::errors::lock(&self.inner, "retrieval index")?;
            let out = index.localize(&images).map_err(BindError::from)?;
            Ok(out.to_tensors()?)
        })?;
        Ok((to_py(py, c2w)?, to_py(py, idx)?, to_py(py, scores)?))
    }
}

/// Add this module's functions and class to `pmrs._core`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(retrieval_thumbnail_descriptors, m)?)?;
    m.add_function(wrap_pyfunction!(retrieval_nearest, m)?)?;
    m.add_class::<PyRetrievalIndex>()?;
    Ok(())
}
