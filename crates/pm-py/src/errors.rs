//! Mapping of Rust errors onto the `pmrs` exception hierarchy (defined in
//! `python/pmrs/errors.py`, so that classes can also derive from the matching built-in:
//! `ShapeError(PmError, ValueError)`, `DTypeError(PmError, TypeError)`, ...).

use pm_apr::AprError;
use pm_render::RenderError;
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyType;

/// Every error that can leave a binding, before it becomes a Python exception.
#[derive(Debug)]
pub enum BindError {
    /// From the rendering core.
    Render(RenderError),
    /// From the network crate.
    Apr(AprError),
    /// Raised by the binding layer itself: (exception class name in `pmrs.errors`, message).
    Raise(&'static str, String),
    /// A Rust panic caught at the boundary; it never unwinds into Python.
    Panic(String),
}

impl From<RenderError> for BindError {
    fn from(e: RenderError) -> Self {
        Self::Render(e)
    }
}

impl From<AprError> for BindError {
    fn from(e: AprError) -> Self {
        Self::Apr(e)
    }
}

fn render_class(e: &RenderError) -> &'static str {
    match e {
        RenderError::Shape { .. } => "ShapeError",
        RenderError::DType { .. } => "DTypeError",
        RenderError::Device { .. } => "DeviceError",
        RenderError::Value { .. } => "InvalidValueError",
        RenderError::Torch(_) => "TorchError",
        RenderError::NotFound { .. } => "PmFileNotFoundError",
        RenderError::Dataset { .. } | RenderError::Io { .. } => "DatasetError",
    }
}

impl BindError {
    /// The `pmrs.errors` class name and message of this error.
    fn parts(&self) -> (&'static str, String) {
        match self {
            Self::Render(e) => (render_class(e), e.to_string()),
            Self::Apr(AprError::Render(e)) => (render_class(e), e.to_string()),
            Self::Apr(e @ AprError::Config { .. }) => ("ConfigError", e.to_string()),
            Self::Apr(e @ AprError::Torch(_)) => ("TorchError", e.to_string()),
            Self::Raise(class, msg) => (class, msg.clone()),
            Self::Panic(msg) => (
                "InternalError",
                format!("internal error (a bug in pmrs, please report it): {msg}"),
            ),
        }
    }

    /// The missing file, for errors that are a `FileNotFoundError`.
    fn missing_path(&self) -> Option<String> {
        match self {
            Self::Render(RenderError::NotFound { path })
            | Self::Apr(AprError::Render(RenderError::NotFound { path })) => {
                Some(path.display().to_string())
            }
            _ => None,
        }
    }

    /// Build the Python exception (needs the GIL).
    pub fn into_py_err(self, py: Python<'_>) -> PyErr {
        let (class, msg) = self.parts();
        let missing = self.missing_path();
        match exception_class(py, class) {
            // FileNotFoundError(errno, strerror, filename): `.filename` is set for callers.
            Ok(cls) => match missing {
                Some(path) => PyErr::from_type(cls, (2, msg, path)),
                None => PyErr::from_type(cls, msg),
            },
            Err(_) => PyRuntimeError::new_err(format!("{class}: {msg}")),
        }
    }
}

/// Look up an exception class of `pmrs.errors`.
pub fn exception_class<'py>(py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyType>> {
    let cls = py.import("pmrs.errors")?.getattr(name)?;
    Ok(cls.downcast_into::<PyType>()?)
}

/// Raise `pmrs.errors.<class>(msg)` from the binding layer.
pub fn raise(py: Python<'_>, class: &'static str, msg: impl Into<String>) -> PyErr {
    BindError::Raise(class, msg.into()).into_py_err(py)
}

/// Run `f`, turning a panic into [`BindError::Panic`] so that it never crosses into Python.
pub fn guard<T>(f: impl FnOnce() -> Result<T, BindError>) -> Result<T, BindError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic without a message".to_owned());
            Err(BindError::Panic(msg))
        }
    }
}

/// Run heavy work with the GIL released and panics caught; map errors to `pmrs` exceptions.
pub fn run_released<T: Send>(
    py: Python<'_>,
    f: impl FnOnce() -> Result<T, BindError> + Send,
) -> PyResult<T> {
    py.allow_threads(|| guard(f)).map_err(|e| e.into_py_err(py))
}

/// Lock a model held by a pyclass; a lock poisoned by an earlier panic becomes
/// `pmrs.InternalError` naming `what`.
pub fn lock<'a, T>(
    m: &'a std::sync::Mutex<T>,
    what: &str,
) -> Result<std::sync::MutexGuard<'a, T>, BindError> {
    m.lock().map_err(|_| {
        BindError::Raise(
            "InternalError",
            format!("the {what}'s lock is poisoned (an earlier call panicked)"),
        )
    })
}
