//! Errors of the rendering core. Every variant names the offending argument so that callers
//! (the Python bindings, `pm-eval`) can report it without guessing.

use std::path::{Path, PathBuf};
use thiserror::Error;

/// Result alias used throughout `pm-render`.
pub type Result<T, E = RenderError> = std::result::Result<T, E>;

/// Everything that can go wrong in `pm-render`.
#[derive(Debug, Error)]
pub enum RenderError {
    /// A tensor has the wrong number of dimensions or wrong sizes.
    #[error("{arg}: expected {expected}, got shape {got:?}")]
    Shape {
        /// Name of the argument.
        arg: String,
        /// What was expected, in words (e.g. "shape [R, N] matching sigma").
        expected: String,
        /// The shape that was passed.
        got: Vec<i64>,
    },
    /// A tensor has an unsupported or mismatched element type.
    #[error("{arg}: expected dtype {expected}, got {got}")]
    DType {
        /// Name of the argument.
        arg: String,
        /// What was expected.
        expected: String,
        /// The dtype that was passed.
        got: String,
    },
    /// Tensors live on different devices, or on an unsupported one.
    #[error("{arg}: expected a tensor on {expected}, got one on {got}")]
    Device {
        /// Name of the argument.
        arg: String,
        /// Where it should be.
        expected: String,
        /// Where it is.
        got: String,
    },
    /// A value is out of its domain (NaN, inf, negative density, ...).
    #[error("{arg}: {message}")]
    Value {
        /// Name of the argument.
        arg: String,
        /// What is wrong with it.
        message: String,
    },
    /// An error reported by libtorch itself.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// A file that is needed does not exist.
    #[error("{}: file not found", path.display())]
    NotFound {
        /// The missing file.
        path: PathBuf,
    },
    /// A dataset file is malformed: names the file and, where it applies, the line (1-based).
    #[error("{}{}: {message}", path.display(), line.map(|l| format!(":{l}")).unwrap_or_default())]
    Dataset {
        /// The offending file (or folder).
        path: PathBuf,
        /// 1-based line number, for text formats.
        line: Option<usize>,
        /// What is wrong.
        message: String,
    },
    /// Reading or writing a file failed for another reason.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
}

impl RenderError {
    /// [`RenderError::Dataset`] for `path` at 1-based `line` (or none).
    pub fn dataset(path: &Path, line: Option<usize>, message: impl Into<String>) -> Self {
        Self::Dataset {
            path: path.to_path_buf(),
            line,
            message: message.into(),
        }
    }

    /// Map an I/O error on `path`: "not found" becomes [`RenderError::NotFound`].
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound {
            Self::NotFound {
                path: path.to_path_buf(),
            }
        } else {
            Self::Io {
                path: path.to_path_buf(),
                source,
            }
        }
    }

    /// Shorthand for [`RenderError::Value`].
    pub fn value(arg: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Value {
            arg: arg.into(),
            message: message.into(),
        }
    }
}
