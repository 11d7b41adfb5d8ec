//! Helpers for line-based text formats: reading a file with a clear error, and parsing
//! numbers with the file and line in the message.

use pm_render::error::{RenderError, Result};
use std::path::Path;

/// Read a whole text file; a missing file is [`RenderError::NotFound`].
pub fn read(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| RenderError::io(path, e))
}

/// Parse whitespace-separated floats of one line, requiring exactly `n` of them
/// (`n = None`: any count). `line` is 1-based.
pub fn floats(path: &Path, line: usize, text: &str, n: Option<usize>) -> Result<Vec<f64>> {
    let mut out = Vec::new();
    for tok in text.split_whitespace() {
        let v: f64 = tok.parse().map_err(|_| {
            RenderError::dataset(path, Some(line), format!("expected a number, got {tok:?}"))
        })?;
        if !v.is_finite() {
            return Err(RenderError::dataset(
                path,
                Some(line),
                format!("non-finite number {tok:?}"),
            ));
        }
        out.push(v);
    }
    if let Some(n) = n {
        if out.len() != n {
            return Err(RenderError::dataset(
                path,
                Some(line),
                format!("expected {n} numbers, got {}", out.len()),
            ));
        }
    }
    Ok(out)
}
