//! (bindings under construction)
use pyo3::prelude::*;

/// Add this module's functions to `pmrs._core`.
pub fn register(_m: &Bound<'_, PyModule>) -> PyResult<()> {
    Ok(())
}
